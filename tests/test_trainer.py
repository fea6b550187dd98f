"""The Trainer's edges: its run state, a bad run folder, a full disk, Ctrl-C and SIGTERM, each leaving a run that
resumes."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fusion_train import trainer as trainer_module
from fusion_train.checkpoint import load_checkpoint, read_checkpoint
from fusion_train.config import ModelConfig, TrainConfig
from fusion_train.schedule import Schedule
from fusion_train.trainer import RunState, Trainer, train

from fusion_data.errors import InputError, Interrupted, StateError

NANO = ModelConfig(name="nano", width=0.125, depth=0.1)
QUICK = TrainConfig(epochs=1, batch=8, imgsz=(96, 64), optimizer="adam", lr=0.002, burn_in=0)


def _quiet(_: str) -> None:
    pass


@pytest.fixture
def one_epoch(small_dataset: Path, tmp_path: Path) -> Path:
    """A run folder holding one finished epoch (of a run that may go on)."""
    train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", say=_quiet)
    return tmp_path / "run"


def test_run_state_serialises_itself_into_the_checkpoint(one_epoch: Path) -> None:
    ckpt = read_checkpoint(one_epoch / "last.pt")
    state = RunState.from_checkpoint(ckpt)
    assert state.epoch == 1 and state.iteration == 4 and state.total == 4  # 29 samples in batches of 8
    assert state.to_checkpoint()["schedule"] == ckpt.payload["schedule"]
    assert state.best == ckpt.payload["best_metric"] == ckpt.payload["val_map50"]


def test_a_resumed_longer_run_keeps_its_burn_in() -> None:
    cfg = TrainConfig(epochs=10, burn_in=1000)
    first = Schedule(cfg, 100)
    longer = Schedule(cfg.model_copy(update={"epochs": 100}), 1000, first.burn_in)
    assert first.burn_in == 10 and longer.burn_in == 10 and longer(10) == cfg.lr


def test_a_finished_run_is_refused(one_epoch: Path, small_dataset: Path) -> None:
    with pytest.raises(StateError, match="has trained 1 of 1 epochs; nothing to resume"):
        train(small_dataset, "fused", NANO, QUICK, one_epoch, resume=True, say=_quiet)


def test_an_existing_file_as_run_folder_is_refused_before_the_data_is_read(tmp_path: Path) -> None:
    out = tmp_path / "taken"
    out.write_text("not a folder")
    with pytest.raises(StateError, match=f"{out}: the run folder is an existing file"):
        train(tmp_path / "no-such-dataset", "fused", NANO, QUICK, out, say=_quiet)


def _fail_fsync(monkeypatch: pytest.MonkeyPatch, code: int) -> None:
    def full(_fd: int) -> None:
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(os, "fsync", full)


@pytest.mark.parametrize("code,cause", [(errno.ENOSPC, "no space left on the device"),
                                        (errno.EROFS, "read-only file system")])
def test_a_failed_checkpoint_write_keeps_the_last_one_and_the_run_resumes(one_epoch: Path, small_dataset: Path,
                                                                          monkeypatch: pytest.MonkeyPatch,
                                                                          code: int, cause: str) -> None:
    before = {n: (one_epoch / n).read_bytes() for n in ("last.pt", "best.pt", "log.csv")}
    _fail_fsync(monkeypatch, code)  # checkpoints are flushed to the disk before they replace the old ones
    with pytest.raises(InputError) as err:
        train(small_dataset, "fused", NANO, QUICK, one_epoch, resume=True, epochs=2, say=_quiet)
    message = str(err.value)
    assert message.endswith(f"cannot write the checkpoint: {cause}") and str(one_epoch) in message
    assert "\n" not in message
    monkeypatch.undo()
    assert (one_epoch / "last.pt").read_bytes() == before["last.pt"]
    assert not list(one_epoch.glob(".*.tmp"))
    train(small_dataset, "fused", NANO, QUICK, one_epoch, resume=True, epochs=2, say=_quiet)
    assert load_checkpoint(one_epoch / "last.pt")["epoch"] == 2


def test_ctrl_c_in_an_epoch_says_what_last_pt_holds(one_epoch: Path, small_dataset: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    real_step = Trainer.step

    def step(self: Trainer, images, targets, epoch: int) -> dict:
        if self.state.iteration == 6:  # the third step of epoch 2
            raise KeyboardInterrupt
        return real_step(self, images, targets, epoch)

    monkeypatch.setattr(Trainer, "step", step)
    with pytest.raises(Interrupted) as err:
        train(small_dataset, "fused", NANO, QUICK, one_epoch, resume=True, epochs=3, say=_quiet)
    assert str(err.value) == (f"stopped in epoch 2: {one_epoch / 'last.pt'} holds epoch 1; "
                              f"continue with --resume {one_epoch}")
    monkeypatch.undo()
    assert load_checkpoint(one_epoch / "last.pt")["epoch"] == 1
    summary = train(small_dataset, "fused", NANO, QUICK, one_epoch, resume=True, epochs=3, say=_quiet)
    assert summary.epochs == 3


def test_ctrl_c_before_the_first_checkpoint_says_nothing_was_kept(small_dataset: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    def step(self: Trainer, images, targets, epoch: int) -> dict:
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "step", step)
    with pytest.raises(Interrupted, match="stopped in epoch 1: no checkpoint was written yet"):
        train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", say=_quiet)
    assert not (tmp_path / "run" / "last.pt").exists()


def test_sigterm_stops_the_cli_with_one_line_and_the_run_resumes(small_dataset: Path, tmp_path: Path) -> None:
    run = tmp_path / "run"
    args = [sys.executable, "-m", "fusion_cli.cli", "train", str(small_dataset), "--model", "nano", "--config", "cpu",
            "--imgsz", "96x64", "--batch", "4", "--epochs", "30", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*args, "-o", str(run)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 300
    while not (run / "log.csv").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGTERM)  # often while epoch 1 is being saved: the save completes first
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130 and stderr.count("\n") == 1 and "Traceback" not in stderr, stderr
    held = load_checkpoint(run / "last.pt")["epoch"]
    assert stderr.startswith("fusion: interrupted: stopped in epoch ")
    assert f"{run / 'last.pt'} holds epoch {held}; continue with --resume {run}" in stderr
    resumed = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "train", str(small_dataset), "--resume",
                              str(run), "--epochs", str(held + 1)], env=env, capture_output=True, text=True,
                             check=False)
    assert resumed.returncode == 0, resumed.stderr
    assert load_checkpoint(run / "last.pt")["epoch"] == held + 1


def test_the_cli_refuses_a_run_folder_that_is_a_file(small_dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "file"
    out.write_text("x")
    r = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "train", str(small_dataset), "--model", "nano",
                        "-o", str(out)], capture_output=True, text=True, check=False)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert f"{out}: the run folder is an existing file, not a folder" in r.stderr
    assert out.read_text() == "x"


def test_train_is_a_thin_function_over_the_trainer() -> None:
    import inspect

    params = list(inspect.signature(train).parameters)
    assert params == ["dataset", "modality", "model_cfg", "cfg", "out", "device", "weights", "resume", "anchors",
                      "progress", "say", "tensorboard", "epochs"]
    assert trainer_module.TrainSummary.__dataclass_fields__.keys() >= {"best_map50", "last", "best", "rank"}


@pytest.mark.parametrize("ramp", [1, 100, 2000])
def test_ema_decay_ramps_up_over_ema_ramp_updates(ramp: int) -> None:
    import math

    import torch
    from fusion_train.schedule import ModelEMA

    model = torch.nn.Linear(1, 1, bias=False)
    torch.nn.init.constant_(model.weight, 0.0)
    ema = ModelEMA(model, 0.99, ramp=ramp)
    torch.nn.init.constant_(model.weight, 1.0)
    expected = 0.0
    for n in range(1, 6):
        ema.update(model)
        d = 0.99 * (1 - math.exp(-n / ramp))
        expected = d * expected + (1 - d) * 1.0
        assert float(ema.model.weight) == pytest.approx(expected, rel=1e-6)
