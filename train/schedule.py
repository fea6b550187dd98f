"""The optimiser side of a run: learning-rate schedule, EMA of the weights, parameter groups and the optimiser."""

from __future__ import annotations

import math
from copy import deepcopy

import torch
from fusion_train.config import TrainConfig
from torch import nn


class Schedule:
    """The learning rate at an iteration: darknet burn-in ``lr (i / n)^4``, then step or cosine.

    Burn-in lasts ``burn_in`` iterations or a tenth of the run, whichever is
    shorter (a short CPU run would otherwise never leave it). Step: x0.1 at
    each fraction of ``steps``; cosine: from ``lr`` down to ``lr / 100``.
    """

    def __init__(self, cfg: TrainConfig, total_iterations: int, burn_in: int | None = None) -> None:
        self.cfg, self.total = cfg, max(1, total_iterations)
        # a resumed run keeps its burn-in: a longer run must not go back into warm-up
        self.burn_in = min(cfg.burn_in, self.total // 10) if burn_in is None else burn_in

    def __call__(self, iteration: int) -> float:
        cfg = self.cfg
        if iteration < self.burn_in:
            return cfg.lr * ((iteration + 1) / self.burn_in) ** 4
        frac = iteration / self.total
        if cfg.schedule == "cosine":
            t = (iteration - self.burn_in) / max(1, self.total - self.burn_in)
            return cfg.lr * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))
        return cfg.lr * 0.1 ** sum(frac >= s for s in cfg.steps)


class ModelEMA:
    """Exponential moving average of the weights (and BN statistics), decay ramped up over the first updates."""

    def __init__(self, model: nn.Module, decay: float, updates: int = 0, ramp: int = 2000) -> None:
        self.model = deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.updates, self.ramp = decay, updates, ramp

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.ramp))
        for ema_v, v in zip(self.model.state_dict().values(), model.state_dict().values(), strict=True):
            if ema_v.dtype.is_floating_point:
                ema_v.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                ema_v.copy_(v)


def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on the convolution kernels only, not on BN or biases (as darknet)."""
    decay: list[nn.Parameter] = []
    no_decay: list[nn.Parameter] = []
    for p in model.parameters():
        (decay if p.ndim == 4 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def make_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    """SGD (darknet's, no Nesterov) or Adam with the config's momentum as beta1."""
    groups = param_groups(model, cfg.weight_decay)
    if cfg.optimizer == "sgd":
        return torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, nesterov=False)
    return torch.optim.Adam(groups, lr=cfg.lr, betas=(cfg.momentum, 0.999))
