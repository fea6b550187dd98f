"""fusion_data.compiled: a Ctrl-C while numba compiles a kernel arrives when the kernel is ready."""

from __future__ import annotations

import signal

import numba
import numpy as np
import pytest
from numba.core import event

import fusion_data
from fusion_data.compiled import kernel


class _CtrlCWhenCompiling(event.Listener):
    """Sends this process SIGINT as numba starts compiling, the moment a user's Ctrl-C used to be lost."""

    def on_start(self, ev: event.Event) -> None:
        signal.raise_signal(signal.SIGINT)

    def on_end(self, ev: event.Event) -> None:
        pass


def test_ctrl_c_during_compilation_waits_for_the_kernel_and_then_stops():
    @kernel(cache=False)  # compiled here, not loaded from an earlier run's cache
    def add_one(a):
        return a + 1

    with event.install_listener("numba:compile", _CtrlCWhenCompiling()), pytest.raises(KeyboardInterrupt):
        add_one(np.int64(1))
    assert len(add_one.overloads) == 1  # compiled to the end before the interrupt was raised
    assert add_one(np.int64(41)) == 42


def test_plain_njit_is_cut_mid_compilation():
    """The baseline the kernel decorator changes: numba's own dispatcher lets the interrupt cut compilation."""

    @numba.njit
    def add_two(a):
        return a + 2

    with event.install_listener("numba:compile", _CtrlCWhenCompiling()), pytest.raises(KeyboardInterrupt):
        add_two(np.int64(1))
    assert len(add_two.overloads) == 0


def test_every_kernel_of_the_project_holds_interrupts():
    import importlib
    import pkgutil

    import fusion_train

    found = []
    for package in (fusion_data, fusion_train):
        for info in pkgutil.walk_packages(package.__path__, package.__name__ + "."):
            if info.name.endswith(("benchmark", "__main__")):
                continue
            module = importlib.import_module(info.name)
            for name, value in vars(module).items():
                if isinstance(value, numba.core.registry.CPUDispatcher) and value.__module__ == info.name:
                    found.append((info.name, name, value.compile.__name__))
    assert len(found) >= 20
    assert [f for f in found if f[2] != "compile_holding_interrupts"] == []
