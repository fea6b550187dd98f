"""Training: the loop learns, each modality trains and checkpoints, resume after kill -9, DDP, CLI errors."""

from __future__ import annotations

import csv
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from fusion_train import devices
from fusion_train.checkpoint import load_checkpoint
from fusion_train.config import AugmentConfig, ModelConfig, TrainConfig
from fusion_train.data import DetectionDataset, Normalization
from fusion_train.model import build_model
from fusion_train.trainer import train, validate

from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError, InputError, StateError

NANO = ModelConfig(name="nano", width=0.125, depth=0.1)
NO_AUGMENT = AugmentConfig(hflip=0, scale=0, translate=0, hue=0, saturation=1, exposure=1)
QUICK = TrainConfig(epochs=1, batch=4, imgsz=(96, 64), optimizer="adam", lr=0.002, burn_in=0)


def _quiet(_: str) -> None:
    pass


def _log(run: Path) -> list[dict]:
    with open(run / "log.csv", newline="") as f:
        return list(csv.DictReader(f))


def _cli(*args: str, env: dict | None = None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], capture_output=True, text=True, check=False,
                          env={**os.environ, **(env or {})}, **kw)


def _model_of(ckpt: dict) -> torch.nn.Module:
    model = build_model(ModelConfig.model_validate(ckpt["model"]), ckpt["modality"], len(ckpt["classes"]))
    model.load_state_dict(ckpt["state_dict"])
    return model


@pytest.mark.slow
def test_nano_model_overfits_a_handful_of_samples(eight_samples: Path, overfit_run: tuple[Path, float]) -> None:
    """The loop learns: 8 training samples, nano model, mAP-50 > 0.9 on them."""
    run, _ = overfit_run
    ckpt = load_checkpoint(run / "last.pt")
    data = Dataset(eight_samples)
    rows = data.select(split="train")
    assert sum(len(data.boxes(r)) for r in rows) >= 6
    cfg = TrainConfig.model_validate(ckpt["train_config"])
    m = validate(_model_of(ckpt), DetectionDataset(data, rows, "fused", Normalization.from_dict(ckpt["normalization"]),
                                                   cfg.imgsz), cfg)
    assert m > 0.9, f"mAP-50 {m:.3f} on the training samples"
    losses = [float(r["loss"]) for r in _log(run)]
    assert losses[-1] < 0.25 * losses[0]


@pytest.mark.parametrize("modality,channels", [("fused", 6), ("rgb", 3), ("xyz", 3)])
def test_short_run_of_each_modality_ends_with_a_loadable_checkpoint(small_dataset: Path, tmp_path: Path,
                                                                    modality: str, channels: int) -> None:
    summary = train(small_dataset, modality, NANO, QUICK, tmp_path / "run", say=_quiet)
    # the summary's best is the epoch's validation as logged and as best.pt records it
    assert summary.best_map50 == pytest.approx(float(_log(tmp_path / "run")[0]["val_map50"]), abs=1e-6)
    assert summary.best_map50 == load_checkpoint(tmp_path / "run" / "best.pt")["val_map50"]
    for name in ("last.pt", "best.pt"):
        ckpt = torch.load(tmp_path / "run" / name, map_location="cpu", weights_only=True)
        assert ckpt["modality"] == modality and ckpt["classes"] == ["target"]
        assert len(ckpt["channels"]) == channels and ckpt["epoch"] == 1
        assert ckpt["normalization"]["rgb_scale"] == 255.0
        model = _model_of(ckpt).eval()
        assert model.backbone.stem.conv.in_channels == channels
        outs = model(torch.zeros(1, channels, 64, 96))
        assert [o.shape[-2:] for o in outs] == [(2, 3), (4, 6), (8, 12)]
    xyz_scale = ckpt["normalization"]["xyz_scale"]
    assert (xyz_scale == [1.0, 1.0, 1.0]) == (modality == "rgb")
    assert (tmp_path / "run" / "config.yaml").is_file()
    assert len(_log(tmp_path / "run")) == 1


def test_resume_after_kill_continues_the_same_run(small_dataset: Path, tmp_path: Path) -> None:
    """kill -9 inside epoch 2 of 3, --resume: the same epochs and losses as a run never interrupted."""
    args = ["train", str(small_dataset), "--model", "nano", "--config", "cpu", "--imgsz", "96x64", "--batch", "4",
            "--epochs", "3", "--device", "cpu"]
    env = {"OMP_NUM_THREADS": "1"}
    whole = _cli(*args, "-o", str(tmp_path / "whole"), env=env)
    assert whole.returncode == 0, whole.stderr
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "fusion_cli.cli", *args, "-o", str(run)],
                            env={**os.environ, **env}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (run / "log.csv").exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    time.sleep(0.2)  # well inside epoch 2
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    ckpt = load_checkpoint(run / "last.pt")
    assert ckpt["epoch"] == 1, "the kill should land in epoch 2"
    resumed = _cli("train", str(small_dataset), "--resume", str(run), env=env)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming" in resumed.stdout
    a, b = _log(tmp_path / "whole"), _log(run)
    assert [r["epoch"] for r in b] == ["1", "2", "3"]
    for ra, rb in zip(a, b):
        for key in ("iteration", "lr"):
            assert ra[key] == rb[key]
        for key in ("loss", "box", "obj", "cls", "val_map50"):
            assert float(ra[key]) == pytest.approx(float(rb[key]), rel=1e-4, abs=1e-6), (ra["epoch"], key)
    final_a = load_checkpoint(tmp_path / "whole" / "last.pt")["state_dict"]
    final_b = load_checkpoint(run / "last.pt")["state_dict"]
    for name, t in final_a.items():
        assert torch.allclose(t.float(), final_b[name].float(), rtol=1e-4, atol=1e-5), name


def test_damaged_checkpoint_gives_one_line_error(small_dataset: Path, tmp_path: Path) -> None:
    train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", say=_quiet)
    last = tmp_path / "run" / "last.pt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])
    r = _cli("train", str(small_dataset), "--resume", str(tmp_path / "run"))
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "last.pt" in r.stderr and "checkpoint" in r.stderr
    with pytest.raises(InputError, match="not a readable checkpoint"):
        load_checkpoint(last)


def test_ddp_two_cpu_processes_and_one(small_dataset: Path, tmp_path: Path) -> None:
    """torchrun with 2 gloo processes; the same command on one process."""
    args = ["-m", "fusion_cli.cli", "train", str(small_dataset), "--model", "nano", "--config", "cpu",
            "--imgsz", "96x64", "--batch", "8", "--epochs", "2", "--device", "cpu"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", *args, "-o",
                          str(tmp_path / "ddp")], capture_output=True, text=True, env=env, timeout=300, check=False)
    assert ddp.returncode == 0, ddp.stderr[-2000:]
    assert "cpu x2" in ddp.stdout
    assert ddp.stdout.count("wrote ") == 1, "only rank 0 reports"
    one = subprocess.run([sys.executable, *args, "-o", str(tmp_path / "one")], capture_output=True, text=True,
                         env=env, timeout=300, check=False)
    assert one.returncode == 0, one.stderr[-2000:]
    n_train = len(Dataset(small_dataset).select(split="train"))
    # 2 processes x 4 images per step, 1 process x 8: the same number of optimizer steps per epoch
    log_ddp, log_one = _log(tmp_path / "ddp"), _log(tmp_path / "one")
    assert int(log_ddp[-1]["iteration"]) == int(log_one[-1]["iteration"]) == 2 * -(-n_train // 8)
    for run in ("ddp", "one"):
        ckpt = load_checkpoint(tmp_path / run / "last.pt")
        assert ckpt["epoch"] == 2
        assert not any(k.startswith("module.") for k in ckpt["state_dict"])
    assert not list((tmp_path / "ddp").glob(".*.tmp"))


def test_weights_from_a_checkpoint_of_another_modality(small_dataset: Path, tmp_path: Path) -> None:
    train(small_dataset, "rgb", NANO, QUICK, tmp_path / "rgb", say=_quiet)
    summary = train(small_dataset, "fused", NANO, QUICK.model_copy(update={"epochs": 1, "lr": 1e-9}),
                    tmp_path / "fused", weights=tmp_path / "rgb" / "last.pt", say=_quiet)
    assert any("rgb -> fused" in n for n in summary.notes)
    rgb = load_checkpoint(tmp_path / "rgb" / "last.pt")["state_dict"]
    # a layer deep in the network starts from the rgb run's values (one step of lr 1e-9 barely moves it)
    name = "head8.out.weight"
    fused = load_checkpoint(tmp_path / "fused" / "last.pt")["state_dict"]
    assert torch.allclose(rgb[name], fused[name], atol=1e-6)


def test_auto_anchors_fit_the_labels(small_dataset: Path, tmp_path: Path) -> None:
    summary = train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", anchors="auto", say=_quiet)
    note = next(n for n in summary.notes if "k-means" in n)
    assert float(note.rsplit(" ", 1)[1]) > 0.5
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    areas = [w * h for w, h in ckpt["anchors"]]
    assert areas == sorted(areas) and ckpt["model"]["anchors"] == [list(a) for a in ckpt["anchors"]]
    # the test data's boxes are of one scale: the anchors span less than the heads' strides (8 to 32), and the
    # run says so
    assert math.sqrt(areas[-1] / areas[0]) < 4
    assert any(n.startswith("warning: these anchors span a factor") for n in summary.notes)


def test_an_existing_run_is_not_overwritten(small_dataset: Path, tmp_path: Path) -> None:
    train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", say=_quiet)
    before = (tmp_path / "run" / "last.pt").read_bytes()
    with pytest.raises(StateError, match="--resume"):
        train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", say=_quiet)
    assert (tmp_path / "run" / "last.pt").read_bytes() == before


@pytest.mark.parametrize("args,message", [
    (["--model", "nano", "--imgsz", "100"], "multiples of 32"),
    (["--model", "nano", "--imgsz", "big"], "expected N or WxH"),
    (["--model", "tiny"], "no model preset"),
    (["--model", "nano", "--config", "fast"], "no train preset"),
    (["--model", "nano", "--device", "cuda:7"], "cuda"),
    (["--model", "nano", "--weights", "nothing.weights"], "no such weights file"),
])
def test_cli_bad_options_are_one_line_errors(small_dataset: Path, tmp_path: Path, args: list[str],
                                             message: str) -> None:
    r = _cli("train", str(small_dataset), "-o", str(tmp_path / "r"), *args, cwd=tmp_path)
    assert r.returncode == 2, r.stdout + r.stderr
    assert message in r.stderr and r.stderr.count("\n") == 1
    assert not (tmp_path / "r" / "last.pt").exists()


def test_cli_resume_refuses_new_settings_and_missing_splits(small_dataset: Path, tmp_path: Path) -> None:
    r = _cli("train", str(small_dataset), "--resume", str(tmp_path / "run"), "--batch", "2")
    assert r.returncode == 2 and "--batch" in r.stderr
    ds = tmp_path / "noval"
    shutil.copytree(small_dataset, ds)
    with open(ds / "samples.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["split"] == "val"]
    with open(ds / "samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    r = _cli("train", str(ds), "--model", "nano", "-o", str(tmp_path / "x"))
    assert r.returncode == 2 and "no samples in split 'train'" in r.stderr and "val" in r.stderr


def test_cli_train_end_to_end(small_dataset: Path, tmp_path: Path) -> None:
    r = _cli("train", str(small_dataset), "--model", "nano", "--config", "cpu", "--imgsz", "96x64", "--epochs", "1",
             "--modality", "xyz", "-o", str(tmp_path / "run"))
    assert r.returncode == 0, r.stderr
    assert "val mAP-50" in r.stdout and "wrote" in r.stdout
    assert load_checkpoint(tmp_path / "run" / "best.pt")["modality"] == "xyz"


def test_ema_and_cpu_mixed_precision_train_and_resume(small_dataset: Path, tmp_path: Path) -> None:
    """EMA weights are kept, validated and checkpointed; bf16 autocast on the CPU trains without NaN."""
    cfg = QUICK.model_copy(update={"ema": True, "amp": "on", "epochs": 1})
    train(small_dataset, "fused", NANO, cfg, tmp_path / "run", say=_quiet)
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["ema"] is not None and ckpt["ema_updates"] == ckpt["iteration"]
    assert any(not torch.equal(ckpt["ema"][k], ckpt["state_dict"][k]) for k in ckpt["state_dict"]
               if ckpt["state_dict"][k].dtype.is_floating_point)
    train(small_dataset, "fused", NANO, cfg, tmp_path / "run", resume=True, epochs=2, say=_quiet)
    again = load_checkpoint(tmp_path / "run" / "last.pt")
    assert again["epoch"] == 2 and again["ema_updates"] == again["iteration"]
    assert [r["epoch"] for r in _log(tmp_path / "run")] == ["1", "2"]


@pytest.mark.parametrize(("amp", "device", "bf16_cpu", "expected"), [
    ("auto", "cpu", True, False), ("auto", "cuda", False, True), ("native", "cpu", True, True),
    ("native", "cpu", False, False), ("native", "cuda", False, True), ("on", "cpu", False, True),
    ("off", "cuda", True, False)])
def test_mixed_precision_follows_amp_and_the_cpus_bf16(monkeypatch: pytest.MonkeyPatch, amp: str, device: str,
                                                       bf16_cpu: bool, expected: bool) -> None:
    """native turns bf16 on where the CPU computes it in hardware, and only there; auto leaves a CPU in float32."""
    monkeypatch.setattr(devices, "cpu_has_bf16", lambda: bf16_cpu)
    assert devices.mixed_precision(TrainConfig(amp=amp), torch.device(device)) is expected


def test_cpu_bf16_detection_reads_the_cpu_flags() -> None:
    """The check agrees with the kernel's CPU flags (Linux), the independent source."""
    flags = Path("/proc/cpuinfo")
    if not flags.is_file():
        pytest.skip("no /proc/cpuinfo")
    words = set(flags.read_text().split())
    assert devices.cpu_has_bf16() == bool(words & {"avx512_bf16", "amx_bf16"})


def test_channels_last_trains_the_same_model_and_resumes(small_dataset: Path, tmp_path: Path) -> None:
    """The NHWC layout trains the same network: a plain (contiguous) model loads its checkpoint and predicts
    what the channels-last model predicts; resuming keeps the layout."""
    cfg = QUICK.model_copy(update={"channels_last": True})
    train(small_dataset, "fused", NANO, cfg, tmp_path / "run", say=_quiet)
    ckpt = load_checkpoint(tmp_path / "run" / "last.pt")
    assert ckpt["train_config"]["channels_last"] is True
    plain = _model_of(ckpt).eval()
    assert all(p.is_contiguous() for p in plain.parameters())
    nhwc = _model_of(ckpt).to(memory_format=torch.channels_last).eval()
    x = torch.randn(2, 6, 64, 96)
    with torch.no_grad():
        for a, b in zip(plain(x), nhwc(x.contiguous(memory_format=torch.channels_last)), strict=True):
            torch.testing.assert_close(a, b.contiguous(), rtol=1e-4, atol=1e-4)
    train(small_dataset, "fused", NANO, cfg, tmp_path / "run", resume=True, epochs=2, say=_quiet)
    assert load_checkpoint(tmp_path / "run" / "last.pt")["epoch"] == 2


def test_tensorboard_scalars_or_a_clear_error(small_dataset: Path, tmp_path: Path) -> None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        with pytest.raises(ConfigError, match="pip install tensorboard"):
            train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", tensorboard=True, say=_quiet)
        assert not (tmp_path / "run").exists()
        return
    train(small_dataset, "fused", NANO, QUICK, tmp_path / "run", tensorboard=True, say=_quiet)
    assert list((tmp_path / "run" / "tb").glob("events.out.tfevents.*"))
