"""Checkpoints: one dict per file, saved with ``torch.save`` and read back with ``torch.load(weights_only=True)``.

Contents (DESIGN.md section 6): ``format``, ``format_version``, the model
config, modality, channels, class names, input normalisation, anchors, input
size, ``state_dict`` (and ``ema`` when kept), and for resuming the optimizer
and schedule state, the epoch and iteration, the RNG states of torch, numpy
and Python, the best validation metric, the training config and the
dataset's identity. Only tensors and plain Python values are stored, so
``weights_only`` loading (no arbitrary code from a downloaded file) works.

Files are written under a temporary name and renamed: a kill at any moment
leaves either the old checkpoint or the new one, never half of one.
"""

from __future__ import annotations

import io
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fusion_data.errors import InputError

CHECKPOINT_FORMAT = "fusion-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write ``payload`` (format fields added) to ``path`` atomically."""
    path = Path(path)
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **payload}, buf)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(buf.getbuffer())
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's dict, on the CPU.

    Raises:
        InputError: the file is missing, truncated or damaged, not a fusion
            checkpoint, or of another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises RuntimeError, UnpicklingError, EOFError, zip errors
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"{path}: not a readable checkpoint (truncated or damaged?): {first[:200]}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(f"{path}: not a fusion checkpoint (no '{CHECKPOINT_FORMAT}' format field)")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise InputError(f"{path}: checkpoint format version {ckpt.get('format_version')}, this fusion reads "
                         f"version {CHECKPOINT_VERSION}")
    missing = [k for k in ("model", "modality", "classes", "normalization", "state_dict") if k not in ckpt]
    if missing:
        raise InputError(f"{path}: checkpoint lacks {', '.join(missing)}")
    return ckpt


def rng_state() -> dict[str, Any]:
    """The RNG states of torch (CPU and the current CUDA device), numpy's legacy global generator and Python's
    ``random``."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(),
            # the current device only: reading every GPU's state would open a context on each
            "cuda": [torch.cuda.get_rng_state()] if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
            "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                      "has_gauss": int(has_gauss), "gauss": float(gauss)},
            "python": random.getstate()}


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` saved (the CUDA state onto the current device, where there is one)."""
    torch.set_rng_state(state["torch"])
    if state.get("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"][0])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
