"""fusion_train.pool: a failing job stops the pool with its own error, one job trains in this process, and
SIGTERM becomes an interrupt only while the pool runs."""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from pathlib import Path

import pytest
from fusion_train.config import AugmentConfig, ModelConfig, TrainConfig
from fusion_train.pool import JobResult, TrainJob, sigterm_raises, train_jobs
from fusion_train.trainer import available_cpus

from fusion_data.config import load_model, resolve_preset
from fusion_data.errors import InputError


def _settings(epochs: int) -> tuple[ModelConfig, TrainConfig]:
    """The nano model at a tiny input, without augmentation."""
    off = AugmentConfig(hflip=0.0, scale=0.0, translate=0.0, hue=0.0, saturation=1.0, exposure=1.0)
    return (load_model(ModelConfig, resolve_preset("model", "nano")),
            TrainConfig(epochs=epochs, batch=8, imgsz=(128, 96), optimizer="adam", lr=0.003, burn_in=50,
                        schedule="cosine", val_every=epochs, augment=off))


@pytest.mark.slow
def test_parallel_training_fails_fast_with_the_failing_jobs_error(tmp_path: Path, small_dataset: Path) -> None:
    """One job of a CPU pool fails: its one-line error comes back, the long job is stopped."""
    settings = _settings(epochs=200)  # the good job alone would train for minutes
    jobs = [TrainJob("good", small_dataset, "rgb", tmp_path / "good"),
            TrainJob("bad", tmp_path / "no-such-dataset", "fused", tmp_path / "bad")]
    lines: list[str] = []
    with pytest.raises(InputError, match="no-such-dataset"):
        train_jobs(jobs, *settings, "cpu", False, lines.append)
    threads = max(1, available_cpus() // 2)
    assert lines == [f"      2 models, 2 at a time, {threads} thread{'s' * (threads > 1)} each"]
    time.sleep(0.5)
    assert not multiprocessing.active_children(), "the other training process was left running"
    log = tmp_path / "good" / "log.csv"
    assert not log.is_file() or len(log.read_text().splitlines()) < 100


@pytest.mark.slow
def test_one_job_trains_in_this_process_and_is_done_the_next_time(tmp_path: Path, small_dataset: Path) -> None:
    settings = _settings(epochs=1)
    job = TrainJob("only", small_dataset, "xyz", tmp_path / "only")
    lines: list[str] = []
    [result] = train_jobs([job], *settings, "cpu", False, lines.append)
    assert result.job == job and result.summary is not None and result.summary.epochs == 1
    assert (job.run / "last.pt").is_file() and not multiprocessing.active_children()
    assert len(lines) == 1 and lines[0].startswith("      only: 1 epochs in ") and "best val mAP-50" in lines[0]
    again: list[str] = []
    assert train_jobs([job], *settings, "cpu", False, again.append) == [JobResult(job, None)]
    assert again == []


def test_a_job_result_shows_its_best_map_or_that_it_was_done_before(tmp_path: Path) -> None:
    from fusion_train.trainer import TrainSummary

    job = TrainJob("a", tmp_path, "fused", tmp_path / "a")

    def summary(best_map50: float | None) -> TrainSummary:
        return TrainSummary(out=job.run, epochs=3, best_map50=best_map50, last=job.run / "last.pt",
                            best=job.run / "best.pt", seconds=1.0, images_per_s=1.0, parameters=1)

    assert JobResult(job, None).best == "done"
    assert JobResult(job, summary(0.4567)).best == "45.7"
    assert JobResult(job, summary(None)).best == "-"


def test_sigterm_raises_keyboard_interrupt_within_and_the_old_handler_comes_back() -> None:
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"), sigterm_raises():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler runs at once; never reached
    assert signal.getsignal(signal.SIGTERM) is before


def test_the_pool_imports_nothing_above_fusion_train() -> None:
    """fusion_train sits below fusion_eval and fusion_pipeline: the pool must not import them (not even lazily)."""
    import ast

    import fusion_train.pool

    tree = ast.parse(Path(fusion_train.pool.__file__).read_text(encoding="utf-8"))
    imported = {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    tops = {name.split(".")[0] for name in imported}
    assert "fusion_train" in tops and not tops & {"fusion_eval", "fusion_pipeline", "fusion_cli"}
