"""Train several models with the same settings: on a CPU at the same time in spawned processes, on a GPU in turn.

A small model does not keep two threads busy (nano at 320x192 on 2 cores:
EXPERIMENTS.md), so on a CPU each model trains in its own process with an
equal share of the cores. The first job that fails, Ctrl-C or SIGTERM stops
the others at once and leaves no process behind; every run continues from its
last.pt when the same jobs are trained again. The processes are spawned, so a
script that calls :func:`train_jobs` needs the ``if __name__ == "__main__"``
guard.
"""

from __future__ import annotations

import os
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fusion_data.errors import Interrupted
from fusion_data.processes import sigterm_raises, stop_processes, worker_start

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

    from fusion_train.config import Modality, ModelConfig, TrainConfig
    from fusion_train.trainer import TrainSummary

Say = Callable[[str], None]

#: Seconds a stopped training process has to save what it keeps before it is killed.
STOP_GRACE_S = 30.0


@dataclass(frozen=True)
class TrainJob:
    """One model to train: a name for the terminal, its dataset, modality and run folder, and where its anchors
    come from (``config``: the model config's; ``auto``: k-means on the training labels)."""

    name: str
    dataset: Path
    modality: Modality
    run: Path
    anchors: str = "config"


@dataclass(frozen=True)
class JobResult:
    """How a job ended: the summary of its training, or None when its run had finished before."""

    job: TrainJob
    summary: TrainSummary | None

    @property
    def best(self) -> str:
        """Its best val mAP-50 in % with one decimal, ``-`` without a validation, ``done`` when done before."""
        if self.summary is None:
            return "done"
        value = self.summary.best_map50
        return f"{value * 100:.1f}" if value is not None else "-"


def train_jobs(jobs: list[TrainJob], model_cfg: ModelConfig, cfg: TrainConfig, device: str, progress: bool = False,
               say: Say = print) -> list[JobResult]:
    """Train (or finish) every job with the same configs; one result per job, in the order of ``jobs``.

    On a CPU the models train at the same time, one process each with an equal share of the cores (as many
    processes as jobs up to one more than the cores, else one per core; each holds its own sample cache). On a
    GPU the jobs train one after another in this process. Says a line per finished job.

    Raises:
        Interrupted: Ctrl-C or SIGTERM; every process is stopped, each run keeps its last epoch.
    """
    todo = [job for job in jobs if not _finished_before(job, cfg.epochs)]
    summaries: dict[TrainJob, TrainSummary] = {}
    try:
        with sigterm_raises():
            if device.startswith("cuda") or len(todo) < 2:
                for job in todo:
                    summaries[job] = _finished(job, _train_one(job, model_cfg, cfg, device, progress), say)
            else:
                summaries.update(_train_in_processes(todo, model_cfg, cfg, device, say))
    except (KeyboardInterrupt, Interrupted) as err:
        raise Interrupted("training stopped: each model's last finished epoch is kept in its run folder "
                          "(last.pt); train the same jobs again to continue") from err
    return [JobResult(job, summaries.get(job)) for job in jobs]


def _finished_before(job: TrainJob, epochs: int) -> bool:
    """Whether the job's run holds a last.pt of at least ``epochs`` epochs."""
    from fusion_train.checkpoint import load_checkpoint

    last = job.run / "last.pt"
    return last.is_file() and load_checkpoint(last)["epoch"] >= epochs


def _finished(job: TrainJob, summary: TrainSummary, say: Say) -> TrainSummary:
    """Say how ``job`` ended; returns its summary."""
    value = summary.best_map50
    say(f"      {job.name}: {summary.epochs} epochs in {summary.seconds:.0f} s, best val mAP-50 "
        + (f"{value * 100:.2f}" if value is not None else "-"))
    return summary


def _train_in_processes(todo: list[TrainJob], model_cfg: ModelConfig, cfg: TrainConfig, device: str,
                        say: Say) -> dict[TrainJob, TrainSummary]:
    """Train ``todo`` in a pool of spawned processes; the first failure or interrupt stops every process."""
    import multiprocessing
    from concurrent.futures import as_completed

    from fusion_train.trainer import available_cpus

    cpus = available_cpus()
    processes = len(todo) if len(todo) <= cpus + 1 else cpus
    threads = max(1, cpus // processes)
    say(f"      {len(todo)} models, {processes} at a time, {threads} thread{'s' * (threads > 1)} each")
    cpu_cfg = cfg.model_copy(update={"workers": 0})
    before = set(multiprocessing.active_children())
    pool = _pool(processes, threads)
    summaries: dict[TrainJob, TrainSummary] = {}
    try:
        futures = {pool.submit(_train_in_worker, job, model_cfg, cpu_cfg, device): job for job in todo}
        for future in as_completed(futures):
            summaries[futures[future]] = _finished(futures[future], future.result(), say)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        stop_processes(set(multiprocessing.active_children()) - before, grace_s=STOP_GRACE_S)
        raise
    pool.shutdown()
    return summaries


def _pool(processes: int, threads: int) -> ProcessPoolExecutor:
    """A pool of spawned training processes with ``threads`` threads each.

    A ProcessPoolExecutor, not a multiprocessing.Pool: a worker killed outright (out of memory) raises
    BrokenProcessPool in the parent instead of leaving the pool waiting for ever.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_training_process, initargs=(os.getpid(), threads))


def _training_process(parent: int, threads: int) -> None:
    """Set up a training process of the pool: its share of the cores; Ctrl-C is the parent's (it stops the
    pool), and the process stops as on SIGTERM when the parent dies (:func:`fusion_data.processes.worker_start`)."""
    worker_start(parent, on_parent_death=signal.SIGTERM)
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def _train_one(job: TrainJob, model_cfg: ModelConfig, cfg: TrainConfig, device: str,
               progress: bool) -> TrainSummary:
    """Train one job, continuing its run from last.pt when there is one."""
    from fusion_train.trainer import train

    return train(job.dataset, job.modality, model_cfg, cfg, job.run, device=device,
                 resume=(job.run / "last.pt").is_file(), anchors=job.anchors, progress=progress, say=lambda _: None)


def _train_in_worker(job: TrainJob, model_cfg: ModelConfig, cfg: TrainConfig, device: str) -> TrainSummary:
    """:func:`_train_one` in a pool process; stopped (SIGTERM from the parent), the process ends, not only the job.

    The trainer has saved what it keeps by the time it raises; a process that went back to the pool would wait
    for work that never comes, until the parent kills it.
    """
    try:
        return _train_one(job, model_cfg, cfg, device, False)
    except (KeyboardInterrupt, Interrupted):
        os._exit(128 + signal.SIGTERM)
