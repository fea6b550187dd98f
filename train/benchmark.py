"""``fusion bench model`` and ``fusion bench train``: forward latency, training throughput, data-loader rate.

- Model latency: one image through the model (batch 1) in eval mode, fp32
  and bf16 autocast, per modality; median of the timed runs after warm-up.
  The paper's reference point: 322.58 ms for 512x512 on a Jetson Xavier NX.
- Training throughput: images per second of optimizer steps (forward, loss,
  backward, SGD step) on random inputs with a few boxes each, so it measures
  what the model consumes, not the loader.
- Loader rate: images per second the training DataLoader delivers (reading
  PNGs, augmenting, normalising) on a real dataset, with the same settings as
  ``fusion train``; the ratio to the training throughput says whether the
  loader keeps the model fed (it must be at least 3).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from fusion_train.config import MODALITY_CHANNELS, AugmentConfig, LossConfig, ModelConfig
from fusion_train.data import DetectionDataset, EpochSampler, Normalization, collate, read_split
from fusion_train.loss import GaussianYoloLoss
from fusion_train.model import build_model, count_flops, count_parameters
from fusion_train.predict import autocast

from fusion_data.bench import BenchReport
from fusion_data.dataset.reader import Dataset

PAPER_XAVIER_NX_MS = 322.58


@dataclass
class LatencyRow:
    """Forward latency of one configuration."""

    model: str
    modality: str
    precision: str
    imgsz: tuple[int, int]
    median_ms: float
    min_ms: float
    gflops: float
    parameters: int


@dataclass
class ThroughputRow:
    """Training or loading rate of one configuration."""

    what: str
    model: str
    imgsz: tuple[int, int]
    batch: int
    images_per_s: float
    steps: int


def _timed(fn: Callable[[], None], repeats: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def model_latency(model_cfg: ModelConfig, imgsz: tuple[int, int] = (512, 512),
                  modalities: tuple[str, ...] = ("fused", "rgb", "xyz"), precisions: tuple[str, ...] = ("fp32", "bf16"),
                  repeats: int = 5, warmup: int = 3, device: str = "cpu") -> list[LatencyRow]:
    """Batch-1 forward latency per modality and precision (medians of ``repeats``)."""
    rows = []
    w, h = imgsz
    dev = torch.device(device)
    for modality in modalities:
        model = build_model(model_cfg, modality, 1).to(dev).eval()
        x = torch.rand(1, len(MODALITY_CHANNELS[modality]), h, w, device=dev)
        gflops = count_flops(model, h, w) / 1e9
        for precision in precisions:
            def run(model: torch.nn.Module = model, x: torch.Tensor = x, bf16: bool = precision == "bf16") -> None:
                with torch.no_grad(), autocast(dev, bf16):
                    model(x)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
            times = _timed(run, repeats, warmup)
            rows.append(LatencyRow(model_cfg.name, modality, precision, imgsz, 1000 * statistics.median(times),
                                   1000 * min(times), gflops, count_parameters(model)))
    return rows


def onnx_latency(model_cfg: ModelConfig, imgsz: tuple[int, int] = (512, 512), modality: str = "fused",
                 repeats: int = 5, warmup: int = 3, threads: int = 2) -> LatencyRow:
    """Batch-1 latency of the model exported by ``fusion export`` (decoding in the graph) in ONNX Runtime."""
    import tempfile

    import onnxruntime as ort
    from fusion_train.checkpoint import save_checkpoint
    from fusion_train.data import Normalization
    from fusion_train.export import export

    w, h = imgsz
    model = build_model(model_cfg, modality, 1).eval()
    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "model.pt"
        save_checkpoint(ckpt, {"model": model_cfg.model_dump(mode="json"), "modality": modality,
                               "classes": ["target"], "normalization": Normalization().to_dict(),
                               "anchors": [list(a) for a in model_cfg.anchors], "imgsz": [w, h],
                               "state_dict": model.state_dict()})
        path = export(ckpt, "onnx", Path(tmp) / "model.onnx").path
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        x = {"images": torch.rand(1, len(MODALITY_CHANNELS[modality]), h, w).numpy()}
        times = _timed(lambda: session.run(None, x), repeats, warmup)
    return LatencyRow(model_cfg.name, modality, "onnxruntime fp32", imgsz, 1000 * statistics.median(times),
                      1000 * min(times), count_flops(model, h, w) / 1e9, count_parameters(model))


def train_throughput(model_cfg: ModelConfig, imgsz: tuple[int, int], batch: int, steps: int = 5, warmup: int = 1,
                     modality: str = "fused", device: str = "cpu", amp: bool = False,
                     channels_last: bool = False) -> ThroughputRow:
    """Images per second of full optimizer steps on random inputs (median step time), in the trainer's memory
    layout for ``channels_last``."""
    dev = torch.device(device)
    w, h = imgsz
    layout = torch.channels_last if channels_last else torch.contiguous_format
    model = build_model(model_cfg, modality, 1).to(dev, memory_format=layout).train()
    opt = torch.optim.SGD(model.parameters(), lr=1e-4, momentum=0.9)
    loss_fn = GaussianYoloLoss(model.anchors, 1, LossConfig())
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(batch, len(MODALITY_CHANNELS[modality]), h, w, generator=gen).to(dev, memory_format=layout)
    n = 3 * batch
    centres = torch.rand(n, 2, generator=gen) * torch.tensor([w, h])
    sizes = 8 + torch.rand(n, 2, generator=gen) * 64
    targets = torch.cat([torch.arange(n)[:, None] % batch, torch.zeros(n, 1), centres, sizes], 1).float()
    scaler = torch.amp.GradScaler("cuda", enabled=amp and dev.type == "cuda" and not torch.cuda.is_bf16_supported())

    def step() -> None:
        with autocast(dev, amp):
            parts = loss_fn(model(x), targets, (h, w))
        opt.zero_grad(set_to_none=True)
        scaler.scale(parts.total).backward()
        scaler.step(opt)
        scaler.update()
        if dev.type == "cuda":
            torch.cuda.synchronize()

    times = _timed(step, steps, warmup)
    what = "train" + (", bf16" if amp and dev.type == "cpu" else ", amp" if amp else "") + (
        ", channels-last" if channels_last else "")
    return ThroughputRow(what, model_cfg.name, imgsz, batch, batch / statistics.median(times), steps)


def loader_throughput(dataset: str | Path, imgsz: tuple[int, int], batch: int, workers: int,
                      modality: str = "fused", batches: int = 20, augment: AugmentConfig | None = None,
                      cached: bool = False) -> ThroughputRow:
    """Images per second the training loader delivers (after its first batch, which pays the start-up).

    ``cached``: samples preloaded into memory (``cache: ram``), else read from disk.
    """
    ds = Dataset(dataset)
    rows = read_split(ds, "train")
    data = DetectionDataset(ds, rows, modality, Normalization(), imgsz, augment or AugmentConfig())
    if cached:
        data.preload()
    sampler = EpochSampler(len(rows), 0)
    loader = torch.utils.data.DataLoader(data, batch_size=batch, sampler=sampler, num_workers=workers,
                                         collate_fn=collate, persistent_workers=workers > 0,
                                         prefetch_factor=4 if workers > 0 else None)
    seen, t0, epoch = 0, 0.0, 0
    started = False
    while seen < batches * batch:
        sampler.set_epoch(epoch)
        for images, _, _ in loader:
            if not started:
                t0, started = time.perf_counter(), True
                continue
            seen += len(images)
            if seen >= batches * batch:
                break
        epoch += 1
    rate = seen / (time.perf_counter() - t0)
    source = "memory" if cached else "disk"
    return ThroughputRow(f"loader ({source}, {workers} workers)", "-", imgsz, batch, rate, batches)


def format_latency_table(rows: list[LatencyRow]) -> str:
    """Markdown table with the paper's Xavier NX time beside each row."""
    lines = ["| model | modality | precision | input | GFLOPs | median ms | min ms | vs Xavier NX 322.58 ms |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.model} | {r.modality} | {r.precision} | {r.imgsz[0]}x{r.imgsz[1]} | {r.gflops:.1f} | "
                     f"{r.median_ms:.1f} | {r.min_ms:.1f} | {PAPER_XAVIER_NX_MS / r.median_ms:.2f}x |")
    return "\n".join(lines)


def format_throughput_table(rows: list[ThroughputRow]) -> str:
    """Markdown table; each loader row also shows its ratio to every training row."""
    lines = ["| what | model | input | batch | images/s |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.what} | {r.model} | {r.imgsz[0]}x{r.imgsz[1]} | {r.batch} | {r.images_per_s:.2f} |")
    trains = [r for r in rows if r.what.startswith("train")]
    ratios = [f"{loader.what} delivers {loader.images_per_s / t.images_per_s:.1f}x what {t.model} training "
              f"at {t.imgsz[0]}x{t.imgsz[1]} consumes" for loader in rows if loader.what.startswith("loader")
              for t in trains]
    if ratios:
        lines += ["", *ratios]
    return "\n".join(lines)


def _model_config(name: str) -> ModelConfig:
    """A model preset by name, or a model YAML file."""
    from fusion_data.config import load_model, resolve_preset

    return load_model(ModelConfig, resolve_preset("model", name))


def latency_report(model: str = "full", imgsz: tuple[int, int] = (512, 512),
                   modalities: Sequence[str] = ("fused", "rgb", "xyz"), repeats: int = 5, threads: int = 2,
                   device: str = "cpu", onnx: bool = True) -> BenchReport:
    """``fusion bench model``: :func:`model_latency` (and :func:`onnx_latency` per modality) with ``threads``
    torch threads, next to the paper's time on a Xavier NX."""
    from fusion_train.trainer import resolve_device

    torch.set_num_threads(threads)
    cfg = _model_config(model)
    rows = model_latency(cfg, imgsz, tuple(modalities), repeats=repeats, device=resolve_device(device))
    if onnx:
        rows += [onnx_latency(cfg, imgsz, m, repeats=repeats, threads=threads) for m in modalities]
    return BenchReport({"threads": threads, "repeats": repeats, "device": device}, rows, [
        f"batch-1 forward, {cfg.name} model, {device}, {threads} threads; median of {repeats} after 3 warm-ups",
        format_latency_table(rows)])


def synthetic_dataset(folder: Path, say: Callable[[str], None] | None = None) -> Path:
    """A dataset of one synthetic 4 s GL flight (k = 10) in ``folder/ds``, for the loader's rate."""
    from fusion_data.dataset.benchmark import synth_recordings
    from fusion_data.dataset.build import build_dataset
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.manifest import Entry
    from fusion_data.rig import load_rig

    if say is not None:
        say("writing a synthetic 4 s recording and its dataset for the loader ...")
    rec = synth_recordings(folder, 1, 4.0)[0]
    build_dataset([Entry([rec], "GL", "train", name="flight")], load_rig("bit-mid40-zed2"), BuildConfig(k=10),
                  folder / "ds")
    return folder / "ds"


def throughput_report(dataset: Path | None = None, models: Sequence[str] = ("nano", "full"),
                      imgsz: tuple[int, int] = (512, 512), batch: int = 4, steps: int = 3,
                      workers: Sequence[int] = (0, 1), threads: int = 2, device: str = "cpu", amp: bool = False,
                      say: Callable[[str], None] | None = None, channels_last: bool = False) -> BenchReport:
    """``fusion bench train``: training images/s per model on random inputs, and the loader's images/s on
    ``dataset`` (default: :func:`synthetic_dataset` in a temporary folder) per worker count and from memory."""
    import tempfile

    from fusion_train.trainer import resolve_device

    torch.set_num_threads(threads)
    dev = resolve_device(device)
    rows = [train_throughput(_model_config(m), imgsz, batch, steps, device=dev, amp=amp, channels_last=channels_last)
            for m in models]
    with tempfile.TemporaryDirectory() as tmp:
        data = dataset if dataset is not None else synthetic_dataset(Path(tmp), say)
        rows += [loader_throughput(data, imgsz, batch, w) for w in workers]
        rows.append(loader_throughput(data, imgsz, batch, 0, cached=True))
    return BenchReport({"threads": threads, "steps": steps, "device": device, "amp": amp,
                        "channels_last": channels_last}, rows, [
        f"training steps (forward, loss, backward, SGD) on random inputs, {device}, {threads} threads, "
        f"median of {steps}; loader: augmented training batches from {data.name}",
        format_throughput_table(rows)])
