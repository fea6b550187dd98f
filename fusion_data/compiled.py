"""Compiled loops (numba) that a Ctrl-C cannot break.

Every numba kernel of the project is declared with :func:`kernel` instead of
``numba.njit``. It compiles the same way (cached on disk, so a second run loads
the machine code), and holds Ctrl-C and SIGTERM back while numba compiles or
loads a kernel: numba's compiler calls back into Python through ctypes, and an
interrupt raised in such a callback is printed and dropped, so a Ctrl-C during
the first call of a kernel used to be lost and the job ran on. Held back, the
interrupt arrives a moment later, when the kernel is ready.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

from fusion_data.processes import interrupts_deferred

F = TypeVar("F", bound=Callable[..., Any])


def kernel(**options: Any) -> Callable[[F], F]:
    """``numba.njit(cache=True, **options)`` whose compilation holds interrupts until it is done."""
    options = {"cache": True, **options}

    def decorate(function: F) -> F:
        dispatcher = numba.njit(**options)(function)
        compile_now = dispatcher.compile

        def compile_holding_interrupts(signature: Any) -> Any:
            """Compile ``signature`` as numba does, with Ctrl-C and SIGTERM held until it is done."""
            with interrupts_deferred():
                return compile_now(signature)

        dispatcher.compile = compile_holding_interrupts  # numba compiles a call's signature through this
        return dispatcher

    return decorate
