"""Process lifetime for long jobs: SIGTERM as Ctrl-C, workers that die with their parent, stopping workers.

A build and a multi-model training both run worker processes. Two rules
keep a folder from being written by a process nobody controls: a worker
asks the kernel to signal it when its parent dies (Linux
``PR_SET_PDEATHSIG``) and leaves at once if the parent is already gone; and
a parent that stops (a failure, Ctrl-C, SIGTERM) stops its workers and waits
until they are gone. SIGTERM is turned into the KeyboardInterrupt of Ctrl-C
while a job runs, so both end the same way: one line saying what was kept.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from multiprocessing.process import BaseProcess

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def worker_start(parent: int, on_parent_death: int = signal.SIGKILL) -> None:
    """Set up a worker process: Ctrl-C is the parent's to handle, and the worker ends with its parent.

    ``parent`` is the pid of the process that started the pool; ``on_parent_death`` the signal the kernel
    sends when it dies (SIGKILL: stop now; SIGTERM: let the worker stop as on Ctrl-C).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, on_parent_death)
        if os.getppid() != parent:  # the parent died before the line above: nobody would stop this worker
            os._exit(1)


@contextmanager
def sigterm_raises() -> Iterator[None]:
    """Within, SIGTERM raises KeyboardInterrupt as Ctrl-C does; the previous handler comes back after.

    Only in the main thread (the only one that may set signal handlers); elsewhere nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


@contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Within, Ctrl-C and SIGTERM wait until the block is done (a second one does not), then stop as they would
    have: the handler they had is called, and where there was none they raise KeyboardInterrupt.

    For work that must not be cut in the middle: an epoch's checkpoints and log, written together; numba's
    compiler, which calls back into Python through ctypes, where a KeyboardInterrupt is printed and dropped.
    A signal that was ignored stays ignored. Only in the main thread; a nested block defers to the outermost.
    """
    global _pending
    if threading.current_thread() is not threading.main_thread() or _pending is not None:
        yield
        return
    _pending = []
    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for signum, handler in previous.items():
        if handler != signal.SIG_IGN:
            signal.signal(signum, _defer)
    try:
        yield
    finally:
        arrived, _pending = _pending, None
        for signum, handler in previous.items():
            signal.signal(signum, handler)
    if arrived:
        handler = previous[signal.Signals(arrived[0])]
        if callable(handler):
            handler(arrived[0], None)
        else:
            raise KeyboardInterrupt(f"signal {signal.Signals(arrived[0]).name}")


#: The signals that arrived in the current deferred block; None outside one.
_pending: list[int] | None = None


def _defer(signum: int, frame: object) -> None:
    if _pending:  # the second one: the user insists
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")
    if _pending is not None:
        _pending.append(signum)


def stop_processes(processes: Iterable[BaseProcess], grace_s: float = 0.0) -> None:
    """Stop ``processes`` and wait until they are gone.

    With ``grace_s`` 0 they are killed at once (a build's worker would keep writing). Otherwise each gets
    SIGTERM first (a trainer saves what it has and ends) and is killed if still alive after ``grace_s``.
    """
    procs = [p for p in processes if p.is_alive()]
    for p in procs:
        if grace_s > 0:
            p.terminate()
        else:
            p.kill()
    deadline = time.monotonic() + grace_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in procs:
        if p.is_alive():
            p.kill()
        p.join(10)
