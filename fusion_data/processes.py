"""Process lifetime for long jobs: SIGTERM as Ctrl-C, workers that die with their parent, stopping workers.

A build and a multi-model training both run worker processes. Two rules
keep a folder from being written by a process nobody controls: a worker
asks the kernel to signal it when its parent dies (Linux
``PR_SET_PDEATHSIG``) and leaves at once if the parent is already gone; and
a parent that stops (a failure, Ctrl-C, SIGTERM) stops its workers and waits
until they are gone. SIGTERM is turned into the KeyboardInterrupt of Ctrl-C
while a job runs, so both end the same way: one line saying what was kept.
:func:`run_in_workers` runs independent calls (a build's recordings, the
demo's synthetic flights) on every core under these rules.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from multiprocessing.process import BaseProcess
from typing import TypeVar

T = TypeVar("T")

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


def usable_cpus() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def run_in_workers(calls: Sequence[Callable[[], T]], workers: int,
                   done: Callable[[int, T], None] = lambda i, result: None, fork: bool = True) -> list[T]:
    """Run every call, ``workers`` at a time in worker processes; their results in the order of ``calls``.

    One worker (or one call) runs them in this process. Workers are forked where the system can (they start
    at once, with what this process imported), or spawned with ``fork=False``: a process that has run torch
    or OpenCV thread pools must spawn, as their state does not survive a fork. They die with this process
    (:func:`worker_start`). ``done`` sees each result as it comes, with the call's index. The first call that
    raises, Ctrl-C or SIGTERM kills every worker and waits until they are gone, then raises here, so no
    worker goes on writing.

    Raises:
        BrokenProcessPool: a worker ended without a result (killed outright, out of memory).
    """
    if workers <= 1 or len(calls) <= 1:
        results = []
        for i, call in enumerate(calls):
            results.append(call())
            done(i, results[-1])
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    method = "fork" if fork and "fork" in multiprocessing.get_all_start_methods() else "spawn"
    before: set[BaseProcess] = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=min(workers, len(calls)), mp_context=multiprocessing.get_context(method),
                               initializer=worker_start, initargs=(os.getpid(),))
    finished: dict[int, T] = {}
    try:
        with sigterm_raises():
            futures = {pool.submit(call): i for i, call in enumerate(calls)}
            for future in as_completed(futures):
                finished[futures[future]] = future.result()
                done(futures[future], finished[futures[future]])
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        stop_processes(set(multiprocessing.active_children()) - before)
        raise
    pool.shutdown()
    return [finished[i] for i in range(len(calls))]
