"""Where a run executes: the device from ``--device``, the cores this process may use, loader processes."""

from __future__ import annotations

import torch
from fusion_train.config import TrainConfig

from fusion_data.errors import ConfigError
from fusion_data.processes import usable_cpus as available_cpus

__all__ = ["auto_workers", "available_cpus", "resolve_device"]


def auto_workers(cfg: TrainConfig, device: torch.device, world: int) -> int:
    """Loader processes per training process: as many as keep a GPU fed; on a small CPU box none."""
    if cfg.workers >= 0:
        return cfg.workers
    per = available_cpus() // world
    if device.type == "cuda":
        return max(1, min(8, per - 1))
    return 0 if per <= 2 else min(4, per // 2)


def resolve_device(device: str) -> str:
    """``auto`` becomes cuda when available; an unavailable CUDA device is a clear error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise ConfigError(f"--device {device!r}: expected cpu, cuda, cuda:N or auto") from err
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
    return device
