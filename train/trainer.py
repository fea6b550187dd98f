"""The training loop of ``fusion train``: one process or several under torchrun (DistributedDataParallel).

What a run does, in order: read the dataset's train and val splits; estimate
the XYZ normalisation (or take it from the checkpoint being resumed); pick the
anchors (config, or k-means on the training labels); build the model for the
modality and load initial weights; then per epoch train with SGD (or Adam),
darknet's burn-in and a step or cosine schedule, weight decay on the
convolution kernels, gradient clipping, optional EMA and mixed precision on
CUDA; validate mAP-50 on the val split; write ``last.pt`` and, when the
metric improved, ``best.pt`` (atomically), and a row of ``log.csv``.

Resuming (``resume=RUN``) reads ``RUN/last.pt`` and continues with the same
model, optimizer, schedule position, RNG states and metric history. A run
killed inside an epoch restarts that epoch; because the data order and the
augmentations are drawn from (seed, epoch, index), the restarted epoch is the
one the uninterrupted run would have trained.

Distributed: under torchrun (``WORLD_SIZE`` > 1) each process trains on its
shard of every epoch with ``batch / world`` images per step; gradients are
averaged by DDP (gloo on CPU, nccl on CUDA); rank 0 validates and writes.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from copy import deepcopy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from fusion_train.anchors import kmeans_anchors, mean_best_iou
from fusion_train.augment import letterbox_params
from fusion_train.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state
from fusion_train.config import MODALITY_CHANNELS, ModelConfig, TrainConfig
from fusion_train.data import (
    DetectionDataset,
    EpochSampler,
    Normalization,
    cache_fits,
    collate,
    estimate_xyz_scale,
    read_split,
)
from fusion_train.loss import GaussianYoloLoss
from fusion_train.metrics import mean_ap
from fusion_train.model import GaussianYOLOv3, build_model, count_parameters
from fusion_train.predict import autocast, model_rows, predict, truths
from fusion_train.weights import is_darknet_file, load_darknet_weights, load_shared_weights
from torch import nn

from fusion_data.dataset.format import write_atomic
from fusion_data.dataset.reader import Dataset
from fusion_data.errors import ConfigError, FusionError, InputError, StateError

LOG_COLUMNS = ("epoch", "iteration", "lr", "loss", "box", "obj", "cls", "val_map50", "images_per_s", "seconds")


@dataclass
class TrainSummary:
    """What a finished (or resumed and finished) run produced."""

    out: Path
    epochs: int
    best_map50: float | None
    last: Path
    best: Path
    seconds: float
    images_per_s: float
    parameters: int
    notes: list[str] = field(default_factory=list)
    rank: int = 0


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

    def __init__(self, model: nn.Module, decay: float, updates: int = 0) -> None:
        self.model = deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.updates = decay, updates

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / 2000))
        for ema_v, v in zip(self.model.state_dict().values(), model.state_dict().values()):
            if ema_v.dtype.is_floating_point:
                ema_v.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                ema_v.copy_(v)


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device: str) -> tuple[_Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return _Dist(), torch.device(device)
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return _Dist(rank, world, local), dev


def available_cpus() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _auto_workers(cfg: TrainConfig, device: torch.device, world: int) -> int:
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
    except RuntimeError:
        raise ConfigError(f"--device {device!r}: expected cpu, cuda, cuda:N or auto") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine (use --device cpu)")
    return device


def auto_anchors(ds: Dataset, rows: list, imgsz: tuple[int, int], seed: int) -> tuple[list[list[float]], float]:
    """k-means anchors of the training boxes as the letterbox scales them; and their mean best IoU."""
    scale, _ = letterbox_params((ds.width, ds.height), imgsz)
    wh = np.array([[b.width * scale, b.height * scale] for r in rows for b in ds.boxes(r)]).reshape(-1, 2)
    anchors = kmeans_anchors(wh, 9, seed=seed)
    return [[round(float(w), 2), round(float(h), 2)] for w, h in anchors], mean_best_iou(wh, anchors)


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (decay if p.ndim == 4 else no_decay).append(p)  # darknet decays kernels only, not BN or biases
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _dataset_identity(ds: Dataset) -> dict:
    return {"path": str(ds.root.resolve()), "fingerprint": str(ds.meta.get("fingerprint", "")),
            "classes": ds.classes, "channels": list(ds.meta.get("channels", [])),
            "image_size": [ds.width, ds.height]}


def _read_log(path: Path, upto_epoch: int) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="", encoding="utf-8") as f:
        return [r for r in csv.DictReader(f) if int(r["epoch"]) <= upto_epoch]


def _write_log(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, LOG_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def train(dataset: str | Path, modality: str, model_cfg: ModelConfig, cfg: TrainConfig, out: str | Path,
          device: str = "cpu", weights: str | Path | None = None, resume: bool = False, anchors: str = "config",
          progress: bool = False, say: Callable[[str], None] = print, tensorboard: bool = False,
          epochs: int | None = None) -> TrainSummary:
    """Train a Gaussian YOLOv3 of ``modality`` on a dataset; see the module docstring.

    Args:
        dataset: dataset folder (format version 1).
        modality: fused, rgb or xyz.
        model_cfg: the model family member (ignored when resuming: the run's own is used).
        cfg: the training settings (ignored when resuming, except ``epochs``).
        out: the run folder (``last.pt``, ``best.pt``, ``log.csv``, ``config.yaml``).
        device: cpu, cuda, cuda:N or auto.
        weights: initial weights: a darknet ``.weights`` / ``.conv.N`` file or a checkpoint (any modality).
        resume: continue the run in ``out`` from its ``last.pt``.
        anchors: ``config`` (the model config's) or ``auto`` (k-means on the training labels).
        progress: show tqdm bars (rank 0).
        say: where to print progress lines.
        tensorboard: also write TensorBoard scalars to ``out/tb``.
        epochs: with ``resume``, a new total number of epochs.

    Raises:
        InputError: bad dataset, weights or checkpoint.
        StateError: ``out`` already holds a run (and ``resume`` is off), or a
            resumed run's dataset differs.
    """
    out = Path(out)
    if tensorboard:
        _summary_writer()  # a missing package is an error before anything is written
    if weights is not None and not Path(weights).is_file():
        raise InputError(f"{weights}: no such weights file")
    dinfo, dev = _init_distributed(resolve_device(device))
    notes: list[str] = []
    ckpt = None
    if resume:
        ckpt = load_checkpoint(out / "last.pt")
        missing = [k for k in ("train_config", "optimizer", "schedule", "epoch", "iteration", "rng") if k not in ckpt]
        if missing:
            raise InputError(f"{out / 'last.pt'}: cannot resume from it, it lacks {', '.join(missing)}")
        model_cfg = ModelConfig.model_validate(ckpt["model"])
        cfg = TrainConfig.model_validate(ckpt["train_config"])
        if epochs is not None:
            cfg.epochs = epochs
        if cfg.epochs <= int(ckpt["epoch"]):
            raise StateError(f"{out}: the run has trained {ckpt['epoch']} of {cfg.epochs} epochs; nothing to resume "
                             f"(give a larger --epochs to train longer)")
        modality = ckpt["modality"]
    elif (out / "last.pt").exists():
        raise StateError(f"{out}: already holds a run (last.pt); continue it with --resume {out}, or choose "
                         f"another --out")
    if modality not in MODALITY_CHANNELS:
        raise ConfigError(f"modality {modality!r}: expected fused, rgb or xyz")

    ds = Dataset(dataset)
    if ckpt is not None:
        old = ckpt.get("dataset", {}).get("fingerprint")
        if old and ds.meta.get("fingerprint") and old != ds.meta.get("fingerprint"):
            raise StateError(f"{dataset}: not the dataset run {out} was trained on (fingerprint differs)")
    train_rows = read_split(ds, "train")
    val_rows = ds.select(split="val")
    for row in (*train_rows, *val_rows):  # bad label files fail now, not after an epoch
        ds.boxes(row)
    if not val_rows and dinfo.main:
        notes.append("no val split: no validation; best.pt is the last epoch")

    if ckpt is not None:
        norm = Normalization.from_dict(ckpt["normalization"])
        anchor_list = [list(a) for a in ckpt["anchors"]]
    else:
        xyz_scale = estimate_xyz_scale(ds, train_rows) if modality != "rgb" else (1.0, 1.0, 1.0)
        norm = Normalization(xyz_scale=xyz_scale)
        if anchors == "auto":
            anchor_list, fit = auto_anchors(ds, train_rows, cfg.imgsz, cfg.seed)
            notes.append(f"anchors from k-means on the training labels: mean best IoU {fit:.3f}")
        elif anchors == "config":
            anchor_list = [list(a) for a in model_cfg.anchors]
        else:
            raise ConfigError(f"--anchors {anchors!r}: expected config or auto")
        model_cfg = model_cfg.model_copy(update={"anchors": [tuple(a) for a in anchor_list]})

    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed % 2**32)
    model = build_model(model_cfg, modality, len(ds.classes)).to(dev)
    if ckpt is not None:
        model.load_state_dict(ckpt["state_dict"])
    elif weights is not None:
        notes.append(_load_initial(model, Path(weights), modality))
    n_params = count_parameters(model)

    if cfg.batch % dinfo.world:
        raise ConfigError(f"batch {cfg.batch} does not divide over {dinfo.world} processes")
    per_rank = cfg.batch // dinfo.world
    workers = _auto_workers(cfg, dev, dinfo.world)
    train_data = DetectionDataset(ds, train_rows, modality, norm, cfg.imgsz, cfg.augment, seed=cfg.seed)
    val_data = DetectionDataset(ds, val_rows, modality, norm, cfg.imgsz, None)
    if cfg.cache == "ram" or (cfg.cache == "auto" and cache_fits(ds, len(train_rows) + len(val_rows), dinfo.world)):
        train_data.preload(progress and dinfo.main)
        if dinfo.main:
            val_data.preload(progress)
    sampler = EpochSampler(len(train_rows), cfg.seed, True, dinfo.rank, dinfo.world)
    loader = torch.utils.data.DataLoader(train_data, batch_size=per_rank, sampler=sampler, num_workers=workers,
                                         collate_fn=collate, pin_memory=dev.type == "cuda",
                                         persistent_workers=workers > 0, drop_last=False,
                                         prefetch_factor=4 if workers > 0 else None)
    steps_per_epoch = len(loader)
    schedule = Schedule(cfg, cfg.epochs * steps_per_epoch,
                        int(ckpt["schedule"]["burn_in"]) if ckpt is not None else None)
    use_amp = cfg.amp == "on" or (cfg.amp == "auto" and dev.type == "cuda")
    scaler = torch.amp.GradScaler("cuda", enabled=use_amp and dev.type == "cuda"
                                  and not torch.cuda.is_bf16_supported())
    groups = _param_groups(model, cfg.weight_decay)
    optimizer = (torch.optim.SGD(groups, lr=cfg.lr, momentum=cfg.momentum, nesterov=False) if cfg.optimizer == "sgd"
                 else torch.optim.Adam(groups, lr=cfg.lr, betas=(cfg.momentum, 0.999)))
    ema = ModelEMA(model, cfg.ema_decay) if cfg.ema else None
    start_epoch, iteration, best = 0, 0, None
    history: list[dict] = []
    if ckpt is not None:
        optimizer.load_state_dict(ckpt["optimizer"])
        if ema is not None and ckpt.get("ema") is not None:
            ema.model.load_state_dict(ckpt["ema"])
            ema.updates = int(ckpt.get("ema_updates", 0))
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        start_epoch, iteration, best = int(ckpt["epoch"]), int(ckpt["iteration"]), ckpt.get("best_metric")
        set_rng_state(ckpt["rng"])
        history = _read_log(out / "log.csv", start_epoch)
        if dinfo.main:
            say(f"resuming {out} at epoch {start_epoch + 1} of {cfg.epochs}")
    net: nn.Module = nn.parallel.DistributedDataParallel(model, device_ids=[dev] if dev.type == "cuda" else None) \
        if dinfo.world > 1 else model
    loss_fn = GaussianYoloLoss(torch.tensor(anchor_list), len(ds.classes), cfg.loss)

    writer = None
    if dinfo.main:
        out.mkdir(parents=True, exist_ok=True)
        write_atomic(out / "config.yaml", yaml.safe_dump(
            {"modality": modality, "dataset": _dataset_identity(ds), "model": model_cfg.model_dump(mode="json"),
             "train": cfg.model_dump(mode="json"), "normalization": norm.to_dict(), "device": str(dev),
             "world_size": dinfo.world}, sort_keys=False).encode())
        if tensorboard:
            writer = _summary_writer()(str(out / "tb"))
        say(f"training {model_cfg.name} ({n_params:,} parameters, {modality}: "
            f"{','.join(MODALITY_CHANNELS[modality])}) on {len(train_rows)} samples ({len(val_rows)} val), "
            f"{cfg.imgsz[0]}x{cfg.imgsz[1]}, batch {cfg.batch}, {cfg.epochs} epoch{'s' if cfg.epochs != 1 else ''}, {dev}"
            + (f" x{dinfo.world}" if dinfo.world > 1 else "") + (", mixed precision" if use_amp else ""))
        for n in notes:
            say(f"  {n}")

    base = {"model": model_cfg.model_dump(mode="json"), "modality": modality,
            "channels": list(MODALITY_CHANNELS[modality]), "classes": ds.classes, "normalization": norm.to_dict(),
            "anchors": anchor_list, "imgsz": list(cfg.imgsz), "train_config": cfg.model_dump(mode="json"),
            "dataset": _dataset_identity(ds)}
    t_start, images_seen = time.perf_counter(), 0
    epoch = start_epoch
    for epoch in range(start_epoch, cfg.epochs):
        sampler.set_epoch(epoch)
        net.train()
        sums = {"loss": 0.0, "box": 0.0, "obj": 0.0, "cls": 0.0}
        t_epoch, n_epoch = time.perf_counter(), 0
        bar = None
        batches = loader
        if progress and dinfo.main:
            from tqdm import tqdm

            bar = tqdm(loader, total=steps_per_epoch, desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
                       leave=False, dynamic_ncols=True)
            batches = bar
        for images, targets, _ in _unwrap_worker_errors(batches):
            lr = schedule(iteration)
            for g in optimizer.param_groups:
                g["lr"] = lr
            images = images.to(dev, non_blocking=True)
            with autocast(dev, use_amp):
                outputs = net(images)
            parts = loss_fn(outputs, targets, tuple(images.shape[-2:]))
            optimizer.zero_grad(set_to_none=True)
            scaler.scale(parts.total).backward()
            if cfg.grad_clip:
                scaler.unscale_(optimizer)
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            scaler.step(optimizer)
            scaler.update()
            if ema is not None:
                ema.update(model)
            iteration += 1
            values = parts.items()
            if not all(math.isfinite(v) for v in values.values()):
                raise StateError(f"epoch {epoch + 1}, iteration {iteration}: the loss is not finite "
                                 f"({values}); lower the learning rate or turn mixed precision off")
            for k, v in values.items():
                sums[k] += v * len(images)
            n_epoch += len(images)
            if bar is not None:
                rate = n_epoch * dinfo.world / max(time.perf_counter() - t_epoch, 1e-9)
                bar.set_postfix_str(f"loss {values['loss']:.3f} (box {values['box']:.3f} obj {values['obj']:.3f} "
                                    f"cls {values['cls']:.3f}) lr {lr:.2e} {rate:.1f} img/s")
        if bar is not None:
            bar.close()
        n_total = n_epoch
        if dinfo.world > 1:  # the logged losses average over every process's images
            packed = torch.tensor([*sums.values(), n_epoch], dtype=torch.float64, device=dev)
            dist.all_reduce(packed)
            sums = dict(zip(sums, packed[:-1].tolist()))
            n_total = int(packed[-1])
        seconds = time.perf_counter() - t_epoch
        images_seen += n_total
        rate = n_total / max(seconds, 1e-9)
        val = None
        last_epoch = epoch + 1 == cfg.epochs
        if dinfo.main and val_rows and ((epoch + 1) % cfg.val_every == 0 or last_epoch):
            val = validate(ema.model if ema is not None else model, val_data, cfg, use_amp)
        if dinfo.main:
            improved = val is not None and (best is None or val > best)
            if improved:
                best = val
            row = {"epoch": epoch + 1, "iteration": iteration, "lr": f"{schedule(iteration - 1):.6g}",
                   **{k: f"{v / max(n_total, 1):.6g}" for k, v in sums.items()},
                   "val_map50": "" if val is None else f"{val:.6f}", "images_per_s": f"{rate:.2f}",
                   "seconds": f"{seconds:.2f}"}
            history.append(row)
            state = {**base, "state_dict": model.state_dict(),
                     "ema": ema.model.state_dict() if ema is not None else None,
                     "ema_updates": ema.updates if ema is not None else 0,
                     "optimizer": optimizer.state_dict(), "scaler": scaler.state_dict() if scaler.is_enabled() else {},
                     "schedule": {"iteration": iteration, "total": schedule.total, "burn_in": schedule.burn_in},
                     "epoch": epoch + 1, "iteration": iteration, "rng": rng_state(), "best_metric": best,
                     "val_map50": val}
            # best, log, then last: a kill between them leaves a last.pt whose epoch is fully recorded, and
            # resuming from the previous last.pt redoes this epoch with its best and its log row
            if improved or not val_rows:
                save_checkpoint(out / "best.pt", state)
            _write_log(out / "log.csv", history)
            save_checkpoint(out / "last.pt", state)
            if writer is not None:
                for k in ("loss", "box", "obj", "cls"):
                    writer.add_scalar(f"train/{k}", float(row[k]), epoch + 1)
                writer.add_scalar("train/lr", float(row["lr"]), epoch + 1)
                if val is not None:
                    writer.add_scalar("val/map50", val, epoch + 1)
            say(f"epoch {epoch + 1}/{cfg.epochs}: loss {row['loss']} (box {row['box']} obj {row['obj']} "
                f"cls {row['cls']})" + (f", val mAP-50 {val:.4f}" if val is not None else "")
                + f", {rate:.1f} img/s")
        if dinfo.world > 1:
            dist.barrier()
    total = time.perf_counter() - t_start
    if writer is not None:
        writer.close()
    if dinfo.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return TrainSummary(out, cfg.epochs, best, out / "last.pt", out / "best.pt", total,
                        images_seen / max(total, 1e-9), n_params, notes, dinfo.rank)


def validate(model: GaussianYOLOv3, data: DetectionDataset, cfg: TrainConfig, amp: bool = False) -> float:
    """mAP-50 (darknet all-point) of ``model`` on an evaluation dataset (no augmentation)."""
    was_training = model.training
    model.eval()
    try:
        dets = [det[:, :6] for _, det in predict(model_rows(model, amp), data, batch=max(1, min(cfg.batch, 16)),
                                                 conf=cfg.val_conf, nms=cfg.val_nms)]
    finally:
        model.train(was_training)
    return mean_ap(dets, [truths(data, i) for i in range(len(data))], len(data.ds.classes), 0.5)[0]


def _unwrap_worker_errors(batches: Iterable) -> Iterator:
    """The loader's batches; an error of ours raised in a loader process comes back as its one line.

    (torch re-raises it in the main process with the worker's whole traceback in the message.)
    """
    it = iter(batches)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except FusionError as err:
            text = str(err)
            if "Original Traceback" not in text:
                raise
            last = text.strip().splitlines()[-1]
            raise type(err)(last.split(": ", 1)[1] if ": " in last else last) from None
        yield batch


def _summary_writer() -> type:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise ConfigError("--tensorboard needs the tensorboard package (pip install tensorboard)") from None
    return SummaryWriter


def _load_initial(model: GaussianYOLOv3, path: Path, modality: str) -> str:
    """Initial weights from a darknet file or a checkpoint; a line saying what was loaded."""
    if is_darknet_file(path):
        n = load_darknet_weights(model, path, modality)
        return f"weights: {n} darknet layers from {path}"
    src = load_checkpoint(path)
    weights = src["ema"] if src.get("ema") is not None else src["state_dict"]  # the weights that were scored
    copied, skipped = load_shared_weights(model, weights, src["modality"], modality)
    return (f"weights: {copied} tensors from {path} ({src['modality']} -> {modality})"
            + (f", {len(skipped)} left at initialisation" if skipped else ""))
