"""The training loop of ``fusion train``: one process or several under torchrun (DistributedDataParallel).

What a run does, in order: check the run folder (before any data is read);
read the dataset's train and val splits; estimate the XYZ normalisation (or
take it from the checkpoint being resumed); pick the anchors (config, or
k-means on the training labels); build the model of the config's
architecture for the modality and load initial weights; then per epoch
train with SGD (or Adam), darknet's burn-in and a step or cosine schedule,
weight decay on the convolution kernels, gradient clipping, optional EMA and
mixed precision on CUDA; validate mAP-50 on the val split (with the EMA
weights when kept); write ``best.pt`` when the metric improved, a row of
``log.csv``, then ``last.pt`` (each atomically: a kill between them leaves a
``last.pt`` whose epoch is fully recorded).

Resuming (``resume=True``) reads ``RUN/last.pt`` and continues with the same
model, optimizer, schedule position (burn-in included), RNG states and
metric history; a finished run is refused. A run killed inside an epoch
restarts that epoch; because the data order and the augmentations are drawn
from (seed, epoch, index), the restarted epoch is the one the uninterrupted
run would have trained. Ctrl-C or SIGTERM stops the run with
:class:`~fusion_data.errors.Interrupted`, whose message says which epoch
``last.pt`` holds.

Distributed: see :mod:`fusion_train.distributed`; rank 0 validates and writes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from fusion_train.anchors import size_span
from fusion_train.checkpoint import Checkpoint, CheckpointMeta, fit_weights, read_checkpoint, save_checkpoint
from fusion_train.config import MODALITY_CHANNELS, Modality, ModelConfig, TrainConfig
from fusion_train.data import DetectionDataset
from fusion_train.detectors import get_detector
from fusion_train.devices import auto_workers, available_cpus, mixed_precision, resolve_device
from fusion_train.distributed import Dist, init_distributed
from fusion_train.metrics import mean_ap
from fusion_train.model import STRIDES, count_parameters
from fusion_train.predict import autocast, model_rows, predict, truths
from fusion_train.rng import rng_state, set_rng_state
from fusion_train.run_data import Loaders, RunData, make_loaders, unwrap_worker_errors
from fusion_train.run_log import LOSS_KEYS, EpochRecord, Scalars, read_log, summary_writer_class, write_log
from fusion_train.schedule import ModelEMA, Schedule, make_optimizer
from fusion_train.weights import is_darknet_file
from torch import nn

from fusion_data.errors import ConfigError, InputError, Interrupted, StateError
from fusion_data.files import atomic_write, check_out_dir, fs_error, yaml_dump
from fusion_data.processes import interrupts_deferred, sigterm_raises

__all__ = ["RunState", "TrainOptions", "TrainSummary", "Trainer", "available_cpus", "resolve_device", "train",
           "validate"]

#: Checkpoint keys a run needs to resume (besides the identity block).
RESUME_KEYS = ("train_config", "optimizer", "schedule", "epoch", "iteration", "rng")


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


@dataclass
class TrainOptions:
    """How to run, besides what to train (see :func:`train` for each)."""

    device: str = "cpu"
    weights: Path | None = None
    resume: bool = False
    anchors: str = "config"
    progress: bool = False
    say: Callable[[str], None] = print
    tensorboard: bool = False
    epochs: int | None = None


@dataclass
class RunState:
    """Where a run stands: what a checkpoint records for resuming besides weights, optimizer and RNG."""

    epoch: int = 0  # epochs finished
    iteration: int = 0
    best: float | None = None
    burn_in: int | None = None  # the schedule's, fixed when the run started
    total: int = 0  # the schedule's iterations

    def to_checkpoint(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "iteration": self.iteration, "best_metric": self.best,
                "schedule": {"iteration": self.iteration, "total": self.total, "burn_in": self.burn_in}}

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint) -> RunState:
        """The state of a checkpoint to resume from.

        Raises:
            InputError: the checkpoint lacks what resuming needs (e.g. it was not written by a run).
        """
        p = ckpt.payload
        missing = [k for k in RESUME_KEYS if k not in p]
        if missing:
            raise InputError(f"{ckpt.path}: cannot resume from it, it lacks {', '.join(missing)}")
        try:
            best = p.get("best_metric")
            return cls(int(p["epoch"]), int(p["iteration"]), None if best is None else float(best),
                       int(p["schedule"]["burn_in"]), int(p["schedule"]["total"]))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"{ckpt.path}: cannot resume from it: damaged run state ({err})") from err


class Trainer:
    """One training run (see the module docstring); :meth:`run` does it all."""

    def __init__(self, dataset: str | Path, modality: Modality, model_cfg: ModelConfig, cfg: TrainConfig,
                 out: str | Path, options: TrainOptions) -> None:
        self.dataset, self.modality, self.model_cfg, self.cfg = dataset, modality, model_cfg, cfg
        self.out, self.opts = Path(out), options
        self.notes: list[str] = []
        self.state = RunState()
        self.history: list[dict[str, str]] = []
        self.epoch_running: int | None = None
        self.saved_epoch: int | None = None  # the epoch last.pt holds
        self.scalars: Scalars | None = None
        self.dist = Dist()

    # -- the run -----------------------------------------------------------------------------------------------

    def run(self) -> TrainSummary:
        """Set up, train the remaining epochs, and say what was produced.

        Raises:
            Interrupted: Ctrl-C or SIGTERM; the message says what ``last.pt`` holds.
        """
        with sigterm_raises():
            try:
                self.setup()
                return self.fit()
            except KeyboardInterrupt as err:
                raise Interrupted(self._stopped()) from err
            finally:
                if self.scalars is not None:
                    self.scalars.close()

    def setup(self) -> None:
        """Everything before the first epoch; errors in the request come before any data is read."""
        self._check_request()
        self.dist, self.device = init_distributed(resolve_device(self.opts.device))
        resumed = self._resume_point()
        fingerprint = resumed.meta.dataset.get("fingerprint") if resumed and resumed.meta.dataset else None
        self.data = RunData.read(self.dataset, fingerprint, self.out)
        if not self.data.val_rows and self.dist.main:
            self.notes.append("no val split: no validation; best.pt is the last epoch")
        meta = resumed.meta if resumed is not None else self._new_identity()
        self.meta = replace(meta, train=self.cfg, dataset=self.data.identity())
        self.identity = self.meta.to_dict()  # the block every checkpoint of the run repeats
        self._build(resumed)
        if self.dist.main:
            self._announce()

    def fit(self) -> TrainSummary:
        """Train from the state's epoch to the config's last; rank 0 validates and saves after each."""
        t_start, images_seen = time.perf_counter(), 0
        for epoch in range(self.state.epoch, self.cfg.epochs):
            self.epoch_running = epoch
            losses, n_images, seconds = self.train_epoch(epoch)
            images_seen += n_images
            if self.dist.main:
                self.save(EpochRecord(epoch + 1, self.state.iteration, self.schedule(self.state.iteration - 1),
                                      losses, self.validate_epoch(epoch), n_images / max(seconds, 1e-9), seconds))
            self.dist.barrier()
        total = time.perf_counter() - t_start
        self.dist.close()
        return TrainSummary(self.out, self.cfg.epochs, self.state.best, self.out / "last.pt", self.out / "best.pt",
                            total, images_seen / max(total, 1e-9), count_parameters(self.model), self.notes,
                            self.dist.rank)

    def train_epoch(self, epoch: int) -> tuple[dict[str, float], int, float]:
        """One pass over this process's shard: the epoch's mean losses over every process, images, seconds."""
        self.loaders.sampler.set_epoch(epoch)
        self.net.train()
        sums = dict.fromkeys(LOSS_KEYS, 0.0)
        t_epoch, n_epoch = time.perf_counter(), 0
        bar = self._bar(epoch)
        for images, targets, _ in unwrap_worker_errors(bar if bar is not None else self.loaders.train):
            values = self.step(images, targets, epoch)
            for k, v in values.items():
                sums[k] += v * len(images)
            n_epoch += len(images)
            if bar is not None:
                rate = n_epoch * self.dist.world / max(time.perf_counter() - t_epoch, 1e-9)
                bar.set_postfix_str(f"loss {values['loss']:.3f} (box {values['box']:.3f} obj {values['obj']:.3f} "
                                    f"cls {values['cls']:.3f}) lr {self.schedule(self.state.iteration - 1):.2e} "
                                    f"{rate:.1f} img/s")
        if bar is not None:
            bar.close()
        *totals, n_total = self.dist.sum([*sums.values(), float(n_epoch)], self.device)
        return ({k: v / max(n_total, 1) for k, v in zip(LOSS_KEYS, totals, strict=True)}, int(n_total),
                time.perf_counter() - t_epoch)

    def step(self, images: torch.Tensor, targets: torch.Tensor, epoch: int) -> dict[str, float]:
        """One optimizer step; the loss parts as floats.

        Raises:
            StateError: the loss is not finite.
        """
        lr = self.schedule(self.state.iteration)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        images = images.to(self.device, non_blocking=True, memory_format=self.layout)
        with autocast(self.device, self.use_amp):
            outputs = self.net(images)
        parts = self.loss_fn(outputs, targets, (int(images.shape[-2]), int(images.shape[-1])))
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(parts.total).backward()
        if self.cfg.grad_clip:
            self.scaler.unscale_(self.optimizer)
            nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        if self.ema is not None:
            self.ema.update(self.model)
        self.state.iteration += 1
        values = parts.items()
        if not all(math.isfinite(v) for v in values.values()):
            raise StateError(f"epoch {epoch + 1}, iteration {self.state.iteration}: the loss is not finite "
                             f"({values}); lower the learning rate or turn mixed precision off")
        return values

    def validate_epoch(self, epoch: int) -> float | None:
        """mAP-50 on the val split every ``val_every`` epochs and after the last (None when not validated)."""
        last = epoch + 1 == self.cfg.epochs
        if not self.data.val_rows or not ((epoch + 1) % self.cfg.val_every == 0 or last):
            return None
        return validate(self.ema.model if self.ema is not None else self.model, self.loaders.val, self.cfg,
                        self.use_amp)

    def save(self, record: EpochRecord) -> None:
        """Record a finished epoch: ``best.pt`` when it improved (or without validation), ``log.csv``, ``last.pt``.

        In that order: a kill between them leaves a ``last.pt`` whose epoch is fully recorded, and resuming
        from the previous ``last.pt`` redoes this epoch with its best and its log row.
        """
        improved = record.val_map50 is not None and (self.state.best is None or record.val_map50 > self.state.best)
        if improved:
            self.state.best = record.val_map50
        self.state.epoch = record.epoch
        self.history.append(record.row())
        payload = {**self.identity, **self.state.to_checkpoint(), **self._weights(), "rng": rng_state(),
                   "val_map50": record.val_map50}
        with interrupts_deferred():  # a Ctrl-C here stops the run once the epoch is saved
            if improved or not self.data.val_rows:
                save_checkpoint(self.out / "best.pt", payload)
            write_log(self.out / "log.csv", self.history)
            save_checkpoint(self.out / "last.pt", payload)
            self.saved_epoch = record.epoch
        if self.scalars is not None:
            self.scalars.add(record)
        self.opts.say(record.line(self.cfg.epochs))

    # -- setup -------------------------------------------------------------------------------------------------

    def _check_request(self) -> None:
        """Refuse a bad run folder, option or missing file before anything is read or written."""
        check_out_dir(self.out, "run folder")
        if self.opts.tensorboard:
            summary_writer_class()  # a missing package is an error before anything is written
        if self.opts.weights is not None and not Path(self.opts.weights).is_file():
            raise InputError(f"{self.opts.weights}: no such weights file")
        if self.opts.anchors not in ("config", "auto"):
            raise ConfigError(f"--anchors {self.opts.anchors!r}: expected config or auto")
        if not self.opts.resume and (self.out / "last.pt").exists():
            raise StateError(f"{self.out}: already holds a run (last.pt); continue it with --resume {self.out}, "
                             "or choose another --out")
        if not self.opts.resume and self.modality not in MODALITY_CHANNELS:
            raise ConfigError(f"modality {self.modality!r}: expected fused, rgb or xyz")

    def _resume_point(self) -> Checkpoint | None:
        """The checkpoint to resume from (its configs replace the given ones), or None for a new run.

        Raises:
            StateError: the run has trained all its epochs.
        """
        if not self.opts.resume:
            return None
        ckpt = read_checkpoint(self.out / "last.pt")
        self.state = RunState.from_checkpoint(ckpt)
        assert ckpt.meta.train is not None  # RESUME_KEYS holds train_config
        self.model_cfg, self.modality = ckpt.meta.model, ckpt.meta.modality
        self.cfg = ckpt.meta.train.model_copy()
        if self.opts.epochs is not None:
            self.cfg.epochs = self.opts.epochs
        if self.cfg.epochs <= self.state.epoch:
            raise StateError(f"{self.out}: the run has trained {self.state.epoch} of {self.cfg.epochs} epochs; "
                             "nothing to resume (give a larger --epochs to train longer)")
        self.saved_epoch = self.state.epoch
        return ckpt

    def _new_identity(self) -> CheckpointMeta:
        """Normalisation and anchors of a new run from its training split."""
        norm = self.data.normalization(self.modality)
        model_cfg = self.model_cfg
        if self.opts.anchors == "auto":
            k = get_detector(model_cfg.architecture).anchor_count
            if not k:
                raise ConfigError(f"--anchors auto: architecture {model_cfg.architecture} uses no anchors")
            anchors, fit = self.data.anchors(self.cfg.imgsz, k, self.cfg.seed)
            self.notes.append(f"anchors from k-means on the training labels: mean best IoU {fit:.3f}")
            span, heads = size_span(np.array(anchors)), max(STRIDES) / min(STRIDES)
            if span < heads:  # the heads then divide one scale of boxes between them
                self.notes.append(f"warning: these anchors span a factor {span:.1f} in size, less than the factor "
                                  f"{heads:.0f} between the output heads' strides ({min(STRIDES)} to "
                                  f"{max(STRIDES)} px): the three heads divide one scale of boxes between them, "
                                  "which trained far worse than the model config's anchors on the demo's 10-24 px "
                                  "targets (docs/commands.md, fusion train); --anchors config may do better")
            model_cfg = model_cfg.model_copy(update={"anchors": [(a[0], a[1]) for a in anchors]})
        return CheckpointMeta(model_cfg, self.modality, tuple(self.data.ds.classes), norm, self.cfg.imgsz)

    def _build(self, resumed: Checkpoint | None) -> None:
        """Model, loaders, optimizer, schedule, EMA, loss; restored from ``resumed`` where there is one."""
        cfg, meta = self.cfg, self.meta
        if cfg.batch % self.dist.world:
            raise ConfigError(f"batch {cfg.batch} does not divide over {self.dist.world} processes")
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        detector = meta.detector
        self.model = detector.build(meta.model, len(meta.channels), len(meta.classes)).to(self.device)
        self.layout = torch.channels_last if cfg.channels_last else torch.contiguous_format
        self.model = self.model.to(memory_format=self.layout)
        if resumed is not None:
            fit_weights(self.model, resumed.payload["state_dict"], resumed.path, meta.model.name)
        elif self.opts.weights is not None:
            self.notes.append(self._load_initial(Path(self.opts.weights)))
        workers = auto_workers(cfg, self.device, self.dist.world)
        self.loaders: Loaders = make_loaders(self.data, meta.modality, meta.normalization, cfg, self.dist,
                                             self.device, workers, self.opts.progress)
        self.state.total = cfg.epochs * len(self.loaders.train)
        self.schedule = Schedule(cfg, self.state.total, self.state.burn_in)
        self.state.burn_in = self.schedule.burn_in
        self.use_amp = mixed_precision(cfg, self.device)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.device.type == "cuda"
                                           and not torch.cuda.is_bf16_supported())
        self.optimizer = make_optimizer(self.model, cfg)
        self.ema = ModelEMA(self.model, cfg.ema_decay, ramp=cfg.ema_ramp) if cfg.ema else None
        if resumed is not None:
            self._restore(resumed)
        self.net = self.dist.wrap(self.model, self.device)
        self.loss_fn = detector.loss(torch.tensor(meta.anchors), len(meta.classes), cfg.loss)

    def _restore(self, ckpt: Checkpoint) -> None:
        """Optimizer, EMA, scaler, RNG states and log rows of the run being resumed."""
        p = ckpt.payload
        try:
            self.optimizer.load_state_dict(p["optimizer"])
            if self.scaler.is_enabled() and p.get("scaler"):
                self.scaler.load_state_dict(p["scaler"])
            set_rng_state(p["rng"])
        except (KeyError, TypeError, ValueError, RuntimeError) as err:
            raise InputError(f"{ckpt.path}: cannot resume from it: damaged optimizer or RNG state") from err
        if self.ema is not None and p.get("ema") is not None:
            fit_weights(self.ema.model, p["ema"], ckpt.path, f"{self.meta.model.name} (EMA)")
            self.ema.updates = int(p.get("ema_updates", 0))
        self.history = read_log(self.out / "log.csv", self.state.epoch)
        if self.dist.main:
            self.opts.say(f"resuming {self.out} at epoch {self.state.epoch + 1} of {self.cfg.epochs}")

    def _load_initial(self, path: Path) -> str:
        """Initial weights from a darknet file or a checkpoint; a line saying what was loaded."""
        detector = self.meta.detector
        if is_darknet_file(path):
            n = detector.load_darknet(self.model, path, self.modality)
            return f"weights: {n} darknet layers from {path}"
        src = read_checkpoint(path)
        if src.meta.architecture != self.meta.architecture:
            raise ConfigError(f"{path}: a {src.meta.architecture} checkpoint cannot start a "
                              f"{self.meta.architecture} model")
        try:
            copied, skipped = detector.load_shared(self.model, src.scored_weights, src.meta.modality, self.modality)
        except InputError as err:
            raise InputError(f"{path}: {err}") from err
        return (f"weights: {copied} tensors from {path} ({src.meta.modality} -> {self.modality})"
                + (f", {len(skipped)} left at initialisation" if skipped else ""))

    def _announce(self) -> None:
        """Rank 0: the run folder, ``config.yaml``, TensorBoard, and the lines saying what trains."""
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            atomic_write(self.out / "config.yaml", yaml_dump(
                {"modality": self.modality, "dataset": self.identity["dataset"], "model": self.identity["model"],
                 "train": self.identity["train_config"], "normalization": self.identity["normalization"],
                 "device": str(self.device), "world_size": self.dist.world}))
        except OSError as err:
            raise fs_error(self.out, err, "cannot write the run folder") from err
        if self.opts.tensorboard:
            self.scalars = Scalars(self.out / "tb")
        cfg, d = self.cfg, self.data
        self.opts.say(f"training {self.meta.model.name} ({count_parameters(self.model):,} parameters, "
                      f"{self.modality}: {','.join(self.meta.channels)}) on {len(d.train_rows)} samples "
                      f"({len(d.val_rows)} val), {cfg.imgsz[0]}x{cfg.imgsz[1]}, batch {cfg.batch}, {cfg.epochs} "
                      f"epoch{'s' if cfg.epochs != 1 else ''}, {self.device}"
                      + (f" x{self.dist.world}" if self.dist.world > 1 else "")
                      + (", mixed precision" if self.use_amp else ""))
        for n in self.notes:
            self.opts.say(f"  {n}")

    # -- helpers -----------------------------------------------------------------------------------------------

    def _weights(self) -> dict[str, Any]:
        """The checkpoint's weights and optimizer part."""
        return {"state_dict": self.model.state_dict(),
                "ema": self.ema.model.state_dict() if self.ema is not None else None,
                "ema_updates": self.ema.updates if self.ema is not None else 0,
                "optimizer": self.optimizer.state_dict(),
                "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else {}}

    def _bar(self, epoch: int) -> Any:
        if not (self.opts.progress and self.dist.main):
            return None
        from tqdm import tqdm

        return tqdm(self.loaders.train, total=len(self.loaders.train), desc=f"epoch {epoch + 1}/{self.cfg.epochs}",
                    unit="batch", leave=False, dynamic_ncols=True)

    def _stopped(self) -> str:
        """What an interrupted run kept, and how to continue."""
        last = self.out / "last.pt"
        if self.saved_epoch is not None and self.saved_epoch >= self.cfg.epochs:
            return f"stopped after the last epoch: {last} holds all {self.saved_epoch} epochs; the run is complete"
        where = (f"stopped in epoch {self.epoch_running + 1}" if self.epoch_running is not None
                 else "stopped before training")
        if self.saved_epoch is None:
            return f"{where}: no checkpoint was written yet; run the same command again to start over"
        return f"{where}: {last} holds epoch {self.saved_epoch}; continue with --resume {self.out}"


def train(dataset: str | Path, modality: Modality, model_cfg: ModelConfig, cfg: TrainConfig, out: str | Path,
          device: str = "cpu", weights: str | Path | None = None, resume: bool = False, anchors: str = "config",
          progress: bool = False, say: Callable[[str], None] = print, tensorboard: bool = False,
          epochs: int | None = None) -> TrainSummary:
    """Train a detector of ``modality`` on a dataset; see the module docstring.

    Args:
        dataset: dataset folder (format version 1).
        modality: fused, rgb or xyz (ignored when resuming: the run's own is used).
        model_cfg: the model (architecture and family member; ignored when resuming: the run's own is used).
        cfg: the training settings (ignored when resuming, except ``epochs``).
        out: the run folder (``last.pt``, ``best.pt``, ``log.csv``, ``config.yaml``).
        device: cpu, cuda, cuda:N or auto.
        weights: initial weights: a darknet ``.weights`` / ``.conv.N`` file (Gaussian YOLOv3) or a checkpoint
            of the same architecture (any modality).
        resume: continue the run in ``out`` from its ``last.pt``.
        anchors: ``config`` (the model config's) or ``auto`` (k-means on the training labels).
        progress: show tqdm bars (rank 0).
        say: where to print progress lines.
        tensorboard: also write TensorBoard scalars to ``out/tb``.
        epochs: with ``resume``, a new total number of epochs.

    Raises:
        InputError: bad dataset, weights or checkpoint, or a file that cannot be written (a full disk).
        StateError: ``out`` is a file or already holds a run (and ``resume`` is off), a resumed run's
            dataset differs, or it has trained all its epochs.
        Interrupted: Ctrl-C or SIGTERM (``last.pt`` keeps the last finished epoch).
    """
    options = TrainOptions(device, Path(weights) if weights is not None else None, resume, anchors, progress, say,
                           tensorboard, epochs)
    return Trainer(dataset, modality, model_cfg, cfg, out, options).run()


def validate(model: nn.Module, data: DetectionDataset, cfg: TrainConfig, amp: bool = False) -> float:
    """mAP-50 (darknet all-point) of ``model`` on an evaluation dataset (no augmentation)."""
    was_training = model.training
    model.eval()
    try:
        dets = [det[:, :6] for _, det in predict(model_rows(model, amp), data, batch=max(1, min(cfg.batch, 16)),
                                                 conf=cfg.val_conf, nms=cfg.val_nms)]
    finally:
        model.train(was_training)
    return mean_ap(dets, [truths(data, i) for i in range(len(data))], len(data.ds.classes), 0.5)[0]
