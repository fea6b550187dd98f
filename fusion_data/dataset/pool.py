"""Running a build's jobs: in this process, or in worker processes that cannot outlive it.

Workers are forked where the system can (they start at once with the
compiled kernels loaded) and die with their parent
(:func:`fusion_data.processes.worker_start`), so a build killed outright
(``kill -9``, the OOM killer) leaves no worker writing into its folder. The first failing
job, Ctrl-C or SIGTERM stops every worker at once; what they had finished
stays in their part lists for ``--resume``.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures.process import BrokenProcessPool
from functools import partial
from pathlib import Path

from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.jobs import Job, JobResult
from fusion_data.dataset.runner import run_job
from fusion_data.errors import StateError
from fusion_data.processes import run_in_workers
from fusion_data.rig import Rig


def run_jobs(jobs: list[Job], rig: Rig, cfg: BuildConfig, out: Path, workers: int, progress: bool,
             say: Callable[[str], None]) -> list[JobResult]:
    """Build every job (``workers`` at a time); says a line per finished job, returns results in job order.

    Raises:
        StateError: a worker ended without a result (killed, out of memory); what it wrote is kept.
    """
    calls = [partial(run_job, job, rig, cfg, out, progress, i % max(workers, 1)) for i, job in enumerate(jobs)]
    try:
        return run_in_workers(calls, workers, lambda i, result: say(result.line()))
    except BrokenProcessPool as err:
        raise StateError(f"{out}: a build worker ended without a result (killed, or out of memory); what it had "
                         "written is kept: run the same command with --resume to continue") from err
