"""Where a run executes: the device from ``--device``, the cores this process may use, loader processes."""

from __future__ import annotations

import torch
from fusion_train.config import TrainConfig

from fusion_data.errors import ConfigError
from fusion_data.processes import usable_cpus as available_cpus

__all__ = ["auto_workers", "available_cpus", "mixed_precision", "resolve_device"]


def auto_workers(cfg: TrainConfig, device: torch.device, world: int) -> int:
    """Loader processes per training process: as many as keep a GPU fed; on a small CPU box none."""
    if cfg.workers >= 0:
        return cfg.workers
    per = available_cpus() // world
    if device.type == "cuda":
        return max(1, min(8, per - 1))
    return 0 if per <= 2 else min(4, per // 2)


def mixed_precision(cfg: TrainConfig, device: torch.device) -> bool:
    """Whether a run on ``device`` trains with autocast, by ``cfg.amp`` (see :class:`TrainConfig`)."""
    if cfg.amp in ("on", "off"):
        return cfg.amp == "on"
    return device.type == "cuda" or (cfg.amp == "native" and device.type == "cpu" and cpu_has_bf16())


def cpu_has_bf16() -> bool:
    """The CPU computes bf16 in hardware (AVX-512 BF16 or AMX tiles), where bf16 autocast was measured faster than
    float32; elsewhere bf16 has not been timed."""
    checks = (getattr(torch.cpu, "_is_avx512_bf16_supported", None), getattr(torch.cpu, "_is_amx_tile_supported", None))
    return any(check is not None and check() for check in checks)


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
