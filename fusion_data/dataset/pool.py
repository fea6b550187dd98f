"""Running a build's jobs: in this process, or in worker processes that cannot outlive it.

Workers are forked where the system can (they start at once with the
compiled kernels loaded) and die with their parent
(:func:`fusion_data.processes.worker_start`), so a build killed outright
(``kill -9``, the OOM killer) leaves no worker writing into its folder. The first failing
job, Ctrl-C or SIGTERM stops every worker at once; what they had finished
stays in their part lists for ``--resume``.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing.process import BaseProcess
from pathlib import Path

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.runner import run_job
from fusion_data.errors import StateError
from fusion_data.processes import stop_processes, worker_start
from fusion_data.rig import Rig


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
    before: set[BaseProcess] = set(multiprocessing.active_children())
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(method),
                               initializer=worker_start, initargs=(os.getpid(),))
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


def _stop(pool: ProcessPoolExecutor, before: set[BaseProcess]) -> None:
    """Kill the pool's workers now (a job in progress would keep writing) and wait until they are gone."""
    pool.shutdown(wait=False, cancel_futures=True)
    stop_processes(set(multiprocessing.active_children()) - before)
