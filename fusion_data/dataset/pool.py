"""Running a build's jobs: in this process, or in worker processes that cannot outlive it.

Workers are forked where the system can (they start at once with the
compiled kernels loaded). On Linux each worker asks the kernel to kill it when
its parent dies (``PR_SET_PDEATHSIG``), and checks right after that its parent
is still the process that started it, so a build killed outright (``kill -9``,
the OOM killer) leaves no worker writing into its folder. The first failing
job, Ctrl-C or SIGTERM stops every worker at once; what they had finished
stays in their part lists for ``--resume``.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from pathlib import Path

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.runner import run_job
from fusion_data.errors import StateError
from fusion_data.rig import Rig

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def run_jobs(jobs: list[Job], rig: Rig, cfg: BuildConfig, out: Path, workers: int, progress: bool,
             say: Callable[[str], None]) -> list[JobResult]:
    """Build every job (``workers`` at a time); says a line per finished job, returns results in job order."""
    if workers <= 1 or len(jobs) <= 1:
        results = []
        for job in jobs:
            results.append(run_job(job, rig, cfg, out, progress))
            say(results[-1].line())
        return results
    return _in_processes(jobs, rig, cfg, out, workers, progress, say)


def _in_processes(jobs: list[Job], rig: Rig, cfg: BuildConfig, out: Path, workers: int, progress: bool,
                  say: Callable[[str], None]) -> list[JobResult]:
    method = "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"
    before = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=_worker_start, initargs=(os.getpid(),))
    try:
        futures: dict[Future[JobResult], Job] = {
            pool.submit(run_job, job, rig, cfg, out, progress, i % workers): job for i, job in enumerate(jobs)}
        done: dict[str, JobResult] = {}
        for future in as_completed(futures):
            result = future.result()
            done[result.key] = result
            say(result.line())
    except BrokenProcessPool as err:
        _stop(pool, before)
        raise StateError(f"{out}: a build worker ended without a result (killed, or out of memory); what it had "
                         "written is kept: run the same command with --resume to continue") from err
    except BaseException:
        _stop(pool, before)
        raise
    pool.shutdown()
    return [done[job.key] for job in jobs]


def _stop(pool: ProcessPoolExecutor, before: set[multiprocessing.process.BaseProcess]) -> None:
    """Kill the pool's workers now (a job in progress would keep writing) and wait until they are gone."""
    pool.shutdown(wait=False, cancel_futures=True)
    for child in set(multiprocessing.active_children()) - before:
        child.kill()
        child.join(timeout=10)


def _worker_start(parent: int) -> None:
    """Set up a worker: Ctrl-C and SIGTERM are the parent's to handle; on Linux, die with the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:  # the parent died before the line above: nobody would stop this worker
            os._exit(1)


@contextmanager
def sigterm_interrupts() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt in the main thread while inside (so a build stops as on Ctrl-C)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")
