"""Inconsistent or refused checkpoints: one-line InputErrors naming the file, in the library and the CLI."""

from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from fusion_train.checkpoint import CheckpointMeta, read_checkpoint, save_checkpoint
from fusion_train.config import ModelConfig, TrainConfig
from fusion_train.data import Normalization
from fusion_train.export import export
from fusion_train.model import build_model

from fusion_data.errors import InputError

NANO = ModelConfig(name="nano", width=0.125, depth=0.1)


def _payload(config: ModelConfig = NANO, weights_of: ModelConfig | None = None) -> dict:
    """A checkpoint dict of a nano fused model (weights of another config with ``weights_of``)."""
    meta = CheckpointMeta(config, "fused", ("target",), Normalization(xyz_scale=(12.0, 3.0, 1.5)), (96, 64))
    model = build_model(weights_of or config, "fused", 1)
    return {**meta.to_dict(), "state_dict": model.state_dict()}


def test_the_identity_block_round_trips(tmp_path: Path) -> None:
    meta = CheckpointMeta(NANO, "xyz", ("uav", "bird"), Normalization(xyz_scale=(2.0, 3.0, 4.0)), (128, 64),
                          TrainConfig(epochs=3), {"fingerprint": "abc"})
    save_checkpoint(tmp_path / "m.pt", {**meta.to_dict(), "state_dict": {}})
    back = read_checkpoint(tmp_path / "m.pt").meta
    assert back == meta and back.dataset == {"fingerprint": "abc"}
    assert back.channels == ("X", "Y", "Z") and back.anchors[0] == [7.0, 10.0]


def test_a_checkpoint_without_architecture_or_imgsz_is_gaussian_yolov3_at_512(tmp_path: Path) -> None:
    p = _payload()
    del p["model"]["architecture"], p["imgsz"]
    save_checkpoint(tmp_path / "old.pt", p)
    ckpt = read_checkpoint(tmp_path / "old.pt")
    assert ckpt.meta.architecture == "gaussian-yolov3" and ckpt.meta.imgsz == (512, 512)
    assert ckpt.model().backbone.stem.conv.in_channels == 6


def _bad(kind: str) -> dict:
    p = _payload()
    if kind == "weights":
        return _payload(weights_of=ModelConfig(name="nano", width=0.25, depth=0.1))
    if kind == "normalization":
        p["normalization"] = {**p["normalization"], "xyz_scale": [12.0, 0.0, 1.5]}
    elif kind == "normalization-keys":
        p["normalization"] = {"rgb_scale": 255.0}
    elif kind == "imgsz":
        p["imgsz"] = [-5, 0]
    elif kind == "anchors":
        p["anchors"] = [[1.0, 1.0]] * 9
    elif kind == "architecture":
        p["model"]["architecture"] = "yolov9"
    elif kind == "modality":
        p["modality"] = "thermal"
    elif kind == "classes":
        p["classes"] = []
    return p


BAD = {"weights": "weights do not fit the declared model gaussian-yolov3 nano (fused, 1 class): tensors",
       "normalization": "bad normalization block: xyz_scale y 0.0: a scale must be positive",
       "normalization-keys": "bad normalization block: lacks xyz_scale, rgb_pad, xyz_pad",
       "imgsz": "checkpoint imgsz [-5, 0]: expected [width, height], positive multiples of 32",
       "anchors": "checkpoint anchors differ from its model config's anchors",
       "architecture": "bad model config: (top level): Value error, architecture 'yolov9'",
       "modality": "checkpoint modality 'thermal'",
       "classes": "checkpoint classes []"}


@pytest.mark.parametrize("kind", list(BAD))
def test_an_inconsistent_checkpoint_is_one_line_naming_the_file(tmp_path: Path, kind: str) -> None:
    path = tmp_path / "bad.pt"
    save_checkpoint(path, _bad(kind))
    with pytest.raises(InputError) as err:
        read_checkpoint(path).model()
    message = str(err.value)
    assert message.startswith(f"{path}: ") and BAD[kind] in message and "\n" not in message


def test_weights_of_another_size_say_which_tensor(tmp_path: Path) -> None:
    save_checkpoint(tmp_path / "bad.pt", _bad("weights"))
    with pytest.raises(InputError) as err:
        read_checkpoint(tmp_path / "bad.pt").model()
    # width 0.25 against the declared 0.125: the first stage has twice the channels
    assert "tensors 178 of another shape (e.g. backbone.stages.0.0.conv.weight (16, 8, 3, 3), the model has " \
           "(8, 8, 3, 3))" in str(err.value)


def test_a_pickled_object_is_refused_without_advice_to_unpickle(tmp_path: Path) -> None:
    path = tmp_path / "evil.pt"
    torch.save({**_payload(), "hook": pathlib.PurePosixPath("x")}, path)
    with pytest.raises(InputError) as err:
        read_checkpoint(path)
    message = str(err.value)
    assert message.startswith(f"{path}: refused: the file holds objects that are not plain tensors and values")
    assert "PurePosixPath" in message and "weights_only" not in message and "\n" not in message


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], capture_output=True, text=True,
                          check=False, env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.mark.parametrize("kind", ["weights", "normalization", "imgsz"])
def test_eval_and_export_of_an_inconsistent_checkpoint_exit_2_with_one_line(tmp_path: Path, small_dataset: Path,
                                                                           kind: str) -> None:
    path = tmp_path / "bad.pt"
    save_checkpoint(path, _bad(kind))
    with pytest.raises(InputError, match=re.escape(BAD[kind])):
        export(path, "torchscript", tmp_path / "m.torchscript")
    for args in (["export", str(path), "--format", "torchscript"],
                 ["eval", str(path), "--data", str(small_dataset), "--split", "val", "-o", str(tmp_path / "ev")]):
        r = _cli(*args)
        assert r.returncode == 2, r.stderr
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
        assert r.stderr.startswith(f"fusion: error: {path}: ") and BAD[kind] in r.stderr
    assert not (tmp_path / "bad.torchscript").exists() and not (tmp_path / "ev" / "results.json").exists()
