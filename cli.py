"""The ``fusion`` command line: argument parsing and printing only.

Each command turns its options into the library's config objects and calls
one library function that a user could call from Python with the same
arguments. Heavy modules (numpy, OpenCV, torch) are imported inside the
commands so that ``fusion --help`` stays fast.

Errors of the library (:class:`fusion_data.errors.FusionError`) are printed on
one line and exit with status 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import typer

from fusion_data import __version__


@dataclass
class _Settings:
    """Global options of this invocation (set by the app callback)."""

    quiet: bool = False
    debug: bool = False

    @property
    def progress(self) -> bool:
        """Progress bars only for a person watching a terminal."""
        return not self.quiet and sys.stdout.isatty()


_settings = _Settings()

app = typer.Typer(
    name="fusion",
    help="Camera + solid-state LiDAR datasets and early-fusion detectors for UAVs.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"fusion {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version and exit."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or summaries; errors only."),
    debug: bool = typer.Option(False, "--debug", help="Show the full traceback of an error."),
) -> None:
    _settings.quiet = quiet
    _settings.debug = debug
    if not debug:
        import warnings

        warnings.showwarning = _show_warning


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """Library warnings as one line, like errors (``--debug`` keeps Python's form with the source line)."""
    typer.echo(f"fusion: warning: {message}", err=True)


def _say(text: str) -> None:
    if not _settings.quiet:
        typer.echo(text)


def _human_bytes(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


@app.command()
def synth(
    out: Path | None = typer.Argument(
        None, help="Recording to write: NAME.bag, NAME.mcap (mcap-ros1) or a ROS2 bag folder. "
        "Default: data/<scenario>-<flight>-s<seed>[.bag]."),
    scenario: Literal["GL", "LL", "CD", "GL-D"] | None = typer.Option(None, "--scenario",
                                           help="Light: good light, low light, complete darkness, or GL with the "
                                           "distractor instead of the target.", show_default="GL"),
    flight: Literal["hover", "line", "square", "circle"] | None = typer.Option(None, "--flight",
                                         help="Detector flight.", show_default="hover"),
    duration: float | None = typer.Option(None, "--duration", help="Length in seconds.", show_default="10"),
    fmt: Literal["bag", "mcap", "db3", "mcap-ros1"] | None = typer.Option(None, "--format",
                                      help="bag: ROS1; mcap / db3: ROS2 bag folder (mcap or sqlite3 storage); "
                                      "mcap-ros1: bare MCAP file with the ros1 profile.", show_default="bag"),
    lidar_msg: Literal["custom", "pointcloud2"] | None = typer.Option(None, "--lidar-msg",
                                            help="Livox CustomMsg or PointCloud2 (PointXYZRTLT).", show_default="custom"),
    image: Literal["raw", "jpeg"] | None = typer.Option(None, "--image",
                                        help="Image bgra8 or CompressedImage jpeg.", show_default="raw"),
    seed: int | None = typer.Option(None, "--seed", help="World, flight and noise seed.", show_default="0"),
    rig: str | None = typer.Option(None, "--rig", help="Rig preset name or YAML.", show_default="bit-mid40-zed2"),
    layout: Literal["auto", "field", "street", "forest", "hangar"] | None = typer.Option(None, "--layout",
                                         help="Scene layout.", show_default="auto, from the seed"),
    config: Path | None = typer.Option(None, "--config", help="Synth YAML; options given here override it."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing recording."),
    show_config: bool = typer.Option(False, "--show-config", help="Print the resolved config as YAML and exit."),
) -> None:
    """Write one synthetic flight recording (and its ground-truth sidecar) with the rig's real topics."""
    from fusion_data.config import dump_yaml, load_model, validate
    from fusion_data.synth.config import SynthConfig
    from fusion_data.synth.recorder import default_output, synthesize

    base = load_model(SynthConfig, config) if config else SynthConfig()
    data = base.model_dump()
    given = {"scenario": scenario, "flight": flight, "duration_s": duration, "format": fmt, "lidar_msg": lidar_msg,
             "image": image, "seed": seed, "rig": rig}
    data.update({k: v for k, v in given.items() if v is not None})
    if layout is not None:
        data["world"]["layout"] = layout
    cfg = validate(SynthConfig, data, "command-line options")
    if show_config:
        typer.echo(dump_yaml(cfg), nl=False)
        return
    target = out if out is not None else default_output(cfg)
    summary = synthesize(cfg, target, overwrite=overwrite, progress=_settings.progress)
    rate = summary.duration_s / max(summary.wall_s, 1e-9)
    _say(f"wrote {summary.path} ({summary.format}, {summary.duration_s:g} s, {summary.layout} layout, "
         f"{_human_bytes(summary.bytes)}) in {summary.wall_s:.1f} s ({rate:.1f}x real time)")
    for topic, n in summary.counts.items():
        _say(f"  {topic}: {n} messages")
    _say(f"  ground truth: {summary.truth} ({summary.frames_with_target} of {summary.frames} frames show the target)")


@app.command("build-dataset")
def build_dataset(
    recordings: list[Path] | None = typer.Argument(None, help="Recordings (.bag, .mcap, ROS2 bag folders); each "
                                                     "one recording. Multi-file recordings: use --manifest."),
    out: Path = typer.Option(..., "--out", "-o", help="Dataset folder to write."),
    rig: str = typer.Option("bit-mid40-zed2", "--rig", help="Rig preset name or YAML."),
    config: Path | None = typer.Option(None, "--config", help="Build YAML; options given here override it."),
    manifest: Path | None = typer.Option(None, "--manifest", help="YAML or CSV: path, subset, split, notes."),
    subset: Literal["GL", "LL", "CD", "GL-D"] | None = typer.Option(None, "--subset",
                                                                       help="Subset of the recordings given here."),
    split: Literal["train", "val", "test"] | None = typer.Option(None, "--split",
                                                                    help="Split of the recordings given here."),
    k: int | None = typer.Option(None, "--k", help="Scans accumulated per frame.", show_default="40"),
    method: Literal["original", "reordered", "discretized"] | None = typer.Option(
        None, "--method", help="Up-sampling method.", show_default="discretized"),
    gamma: float | None = typer.Option(None, "--gamma", help="Discretisation (pixels).", show_default="0.1"),
    kernel: int | None = typer.Option(None, "--kernel", help="Up-sampling window l.", show_default="5"),
    labels: Path | None = typer.Option(None, "--labels", help="YOLO files named by sample id, or a COCO JSON."),
    auto_label: str | None = typer.Option(None, "--auto-label", help="Label from this target-pose topic."),
    truth: bool = typer.Option(False, "--truth", help="Labels from the synthetic sidecars (the default when all "
                               "recordings have one)."),
    no_labels: bool = typer.Option(False, "--no-labels", help="Write empty label files (label later)."),
    split_by_frame: bool = typer.Option(False, "--split-by-frame", help="Split frames, not recordings (leaks!)."),
    workers: int = typer.Option(1, "--workers", "-j", min=1, help="Recordings (or chunks) built in parallel."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted build in --out."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace the dataset in --out."),
    show_config: bool = typer.Option(False, "--show-config", help="Print the resolved build config and exit."),
) -> None:
    """Build the RGBXYZ dataset: accumulate, project and up-sample the LiDAR for every camera frame, label, split."""
    from fusion_data.config import dump_yaml, load_model, validate
    from fusion_data.dataset.build import SKIP_REASONS
    from fusion_data.dataset.build import build_dataset as build
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.manifest import Entry, read_manifest
    from fusion_data.errors import InputError
    from fusion_data.rig import load_rig

    data = (load_model(BuildConfig, config) if config else BuildConfig()).model_dump()
    data.update({key: v for key, v in {"k": k, "method": method, "gamma": gamma, "kernel": kernel}.items()
                 if v is not None})
    chosen = [n for n, on in (("--labels", labels is not None), ("--auto-label", auto_label is not None),
                              ("--truth", truth), ("--no-labels", no_labels)) if on]
    if len(chosen) > 1:
        raise InputError(f"choose one label source, not {' and '.join(chosen)}")
    if labels is not None:
        data["labels"].update(source="dir", path=str(labels))
    elif auto_label is not None:
        data["labels"].update(source="topic", topic=auto_label)
    elif truth:
        data["labels"]["source"] = "truth"
    elif no_labels:
        data["labels"]["source"] = "none"
    if split_by_frame:
        data["splits"]["by"] = "frame"
    cfg = validate(BuildConfig, data, "command-line options")
    if show_config:
        typer.echo(dump_yaml(cfg), nl=False)
        return
    entries = read_manifest(manifest) if manifest else []
    for path in recordings or []:
        if not path.exists():
            raise InputError(f"{path}: no such recording")
        entries.append(Entry([path], subset, split))
    if not entries:
        raise InputError("no recordings: give recording paths or --manifest")
    summary = build(entries, load_rig(rig), cfg, out, resume=resume, overwrite=overwrite, workers=workers,
                    progress=_settings.progress, say=_say)
    _say(f"wrote {summary.out}: {summary.samples} samples from {summary.frames} frames in {summary.seconds:.1f} s "
         f"({summary.rate:.1f} samples/s)")
    for reason, n in sorted(summary.skipped.items()):
        _say(f"  skipped {n}: {SKIP_REASONS.get(reason, reason)}")
    _say(f"  report: {summary.out / 'build_report.json'}")
    if summary.damage:
        for line in summary.damage:
            typer.echo(f"fusion: error: {line}", err=True)
        raise typer.Exit(2)


@app.command()
def inspect(
    dataset: Path = typer.Argument(..., help="Dataset folder."),
    preview: Path | None = typer.Option(None, "--preview", help="Write a mosaic of samples (RGB, XYZ, boxes)."),
) -> None:
    """Counts per subset and split, boxes, LiDAR coverage; optionally a preview mosaic."""
    from fusion_data.dataset.inspect import inspect_dataset
    from fusion_data.dataset.inspect import preview as make_preview
    from fusion_data.dataset.reader import Dataset

    ds = Dataset(dataset)
    typer.echo(inspect_dataset(ds).text())
    if preview is not None:
        _say(f"preview: {make_preview(ds, preview)}")


def yaml_dump(data: dict) -> str:
    """Plain YAML of a dict, in its own key order."""
    import yaml

    return yaml.safe_dump(data, sort_keys=False)


def _imgsz(text: str) -> tuple[int, int]:
    """``512`` or ``672x384`` -> (width, height)."""
    from fusion_data.errors import ConfigError

    try:
        parts = [int(v) for v in text.lower().split("x")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ConfigError(f"--imgsz {text!r}: expected N or WxH, e.g. 512 or 672x384")
    return (parts[0], parts[-1])


@app.command()
def train(
    dataset: Path = typer.Argument(..., help="Dataset folder (format version 1)."),
    modality: Literal["fused", "rgb", "xyz"] | None = typer.Option(None, "--modality", "-m",
                                                                   help="fused: RGBXYZ (6 channels); rgb: vision "
                                                                   "only; xyz: LiDAR only.", show_default="fused"),
    model: str = typer.Option("full", "--model", help="Model preset (full, small, nano) or YAML."),
    config: str = typer.Option("default", "--config", help="Training preset (default, cpu) or YAML."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Run folder.", show_default="runs/<modality>"),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Epochs (with --resume: a new total)."),
    imgsz: str | None = typer.Option(None, "--imgsz", help="Input size: N or WxH, multiples of 32."),
    batch: int | None = typer.Option(None, "--batch", min=1, help="Images per step over all processes."),
    workers: int | None = typer.Option(None, "--workers", min=0, help="Loader processes per training process."),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
    weights: Path | None = typer.Option(None, "--weights", help="Initial weights: darknet .weights / .conv.N, or "
                                        "a checkpoint of any modality."),
    anchors: Literal["config", "auto"] = typer.Option("config", "--anchors", help="config: the model's; auto: "
                                                      "k-means on the training labels."),
    resume: Path | None = typer.Option(None, "--resume", help="Continue the run in this folder from last.pt."),
    seed: int | None = typer.Option(None, "--seed", help="Data order, augmentation and initialisation seed."),
    tensorboard: bool = typer.Option(False, "--tensorboard", help="Also write TensorBoard scalars to RUN/tb."),
    show_config: bool = typer.Option(False, "--show-config", help="Print the resolved configs and exit."),
) -> None:
    """Train Gaussian YOLOv3 on the dataset's train split, validating mAP-50 on val every epoch."""
    from fusion_train.config import ModelConfig, TrainConfig

    from fusion_data.config import dump_yaml, load_model, resolve_preset, validate
    from fusion_data.errors import ConfigError

    if resume is not None:
        given = [name for name, v in (("--modality", modality), ("--model", model != "full"),
                                      ("--config", config != "default"),
                                      ("--imgsz", imgsz), ("--batch", batch), ("--weights", weights),
                                      ("--anchors", anchors != "config"), ("--seed", seed),
                                      ("--workers", workers)) if v]
        if given:
            raise ConfigError(f"--resume continues a run with its own settings; drop {', '.join(given)}")
        if out is not None and out.resolve() != resume.resolve():
            raise ConfigError("--resume RUN writes into RUN; drop --out or give the same folder")
        if show_config:
            from fusion_train.checkpoint import load_checkpoint

            ckpt = load_checkpoint(resume / "last.pt")
            typer.echo(yaml_dump({"model": ckpt["model"], "train": ckpt.get("train_config")}), nl=False)
            return
    model_cfg = load_model(ModelConfig, resolve_preset("model", model))
    data = load_model(TrainConfig, resolve_preset("train", config)).model_dump()
    data.update({k: v for k, v in {"epochs": epochs, "batch": batch, "workers": workers, "seed": seed}.items()
                 if v is not None})
    if imgsz is not None:
        data["imgsz"] = _imgsz(imgsz)
    cfg = validate(TrainConfig, data, "command-line options")
    if show_config:
        typer.echo(dump_yaml(model_cfg) + "---\n" + dump_yaml(cfg), nl=False)
        return
    from fusion_train.trainer import train as run

    modality = modality or "fused"
    run_dir = resume if resume is not None else (out if out is not None else Path("runs") / modality)
    summary = run(dataset, modality, model_cfg, cfg, run_dir, device=device, weights=weights,
                  resume=resume is not None, anchors=anchors, progress=_settings.progress, say=_say,
                  tensorboard=tensorboard, epochs=epochs if resume is not None else None)
    if summary.rank != 0:
        return
    best = "no validation" if summary.best_map50 is None else f"best val mAP-50 {summary.best_map50:.4f}"
    epochs_done = f"{summary.epochs} epoch" + ("s" if summary.epochs != 1 else "")
    _say(f"wrote {summary.best} and {summary.last}: {epochs_done} in {summary.seconds:.1f} s "
         f"({summary.images_per_s:.1f} img/s), {best}")


@app.command("eval")
def eval_(
    models: list[Path] = typer.Argument(..., help="Checkpoints (.pt), ONNX (.onnx) or TorchScript (.torchscript) "
                                        "files."),
    data: Path = typer.Option(..., "--data", "-d", help="Dataset folder."),
    split: str = typer.Option("test", "--split", help="Split to evaluate."),
    subsets: str = typer.Option("GL,LL,CD,GL-D", "--subsets", help="Subsets to include, comma separated."),
    iou: float = typer.Option(0.5, "--iou", min=0.0, max=1.0, help="IoU threshold of the headline AP."),
    conf: float = typer.Option(0.005, "--conf", min=0.0, max=1.0, help="Score threshold of kept detections."),
    nms: float = typer.Option(0.45, "--nms", min=0.0, max=1.0, help="NMS IoU threshold."),
    batch: int = typer.Option(8, "--batch", min=1, help="Images per inference batch."),
    examples: int = typer.Option(2, "--examples", min=0, help="Best and worst example images per subset."),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto (checkpoints, TorchScript)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Output folder.",
                                    show_default="runs/eval/<dataset>"),
) -> None:
    """AP per row of the paper's Table III (GL, LL, CD, SUM, GL-D+SUM) for each model; with several models,
    Table III itself."""
    from fusion_eval.evaluate import EvalSettings, evaluate
    from fusion_eval.table import table, to_csv, to_latex, to_markdown
    from fusion_train.trainer import resolve_device

    from fusion_data.errors import ConfigError

    chosen = tuple(s.strip() for s in subsets.split(",") if s.strip())
    unknown = [s for s in chosen if s not in ("GL", "LL", "CD", "GL-D")]
    if unknown or not chosen:
        raise ConfigError(f"--subsets {subsets!r}: choose from GL, LL, CD, GL-D")
    settings = EvalSettings(split=split, subsets=chosen, iou=iou, conf=conf, nms=nms, batch=batch, examples=examples)
    root = out if out is not None else Path("runs") / "eval" / data.name
    names = _unique_names(models)
    results = []
    for model, name in zip(models, names):
        folder = root / name if len(models) > 1 else root
        results.append(evaluate(model, data, settings, folder, device=resolve_device(device),
                                progress=_settings.progress, say=_say))
        _say(f"  results: {folder / 'results.json'}")
    if len(results) > 1:
        parts = table(results)
        for suffix, text in (("md", to_markdown(*parts)), ("csv", to_csv(*parts)), ("tex", to_latex(*parts))):
            (root / f"table.{suffix}").write_text(text + "\n", encoding="utf-8")
        typer.echo(f"\nTable III (mAP at IoU {iou:g}, darknet all-point, %):\n" + to_markdown(*parts))
        _say(f"  tables: {root / 'table.md'}, .csv, .tex")


def _unique_names(paths: list[Path]) -> list[str]:
    """Folder names for several model files: the file name, with its folder where names repeat, numbered
    where they still do."""
    names = [p.name for p in paths]
    names = [f"{p.parent.name}-{p.name}" if names.count(n) > 1 else n for p, n in zip(paths, names)]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(f"{n}-{seen[n]}" if names.count(n) > 1 else n)
    return out


@app.command("table")
def table_(
    results: list[Path] = typer.Argument(..., help="results.json files (or the folders holding them)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for table.md, table.csv and table.tex."),
    metric: Literal["map_darknet", "map_coco", "map_voc11", "map_coco_50_95"] = typer.Option(
        "map_darknet", "--metric", help="Cell values (darknet all-point AP is the paper's)."),
) -> None:
    """The paper's Table III from the results of several fusion eval runs (Markdown; CSV and LaTeX with --out)."""
    from fusion_eval.results import read_results
    from fusion_eval.table import table, to_csv, to_latex, to_markdown

    parts = table([read_results(p) for p in results], metric)
    typer.echo(to_markdown(*parts))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        for suffix, text in (("md", to_markdown(*parts)), ("csv", to_csv(*parts)), ("tex", to_latex(*parts))):
            (out / f"table.{suffix}").write_text(text + "\n", encoding="utf-8")
        _say(f"wrote {out / 'table.md'}, table.csv, table.tex")


@app.command("export")
def export_(
    checkpoint: Path = typer.Argument(..., help="Checkpoint (.pt) to export."),
    fmt: Literal["onnx", "torchscript"] = typer.Option("onnx", "--format", "-f", help="Output format."),
    imgsz: str | None = typer.Option(None, "--imgsz", help="Input size N or WxH.",
                                     show_default="the training size"),
    dynamic: bool = typer.Option(False, "--dynamic", help="Dynamic height and width too (batch always is)."),
    opset: int = typer.Option(17, "--opset", help="ONNX opset (11 to 23)."),
    half: bool = typer.Option(False, "--half", help="float16 weights and input (for GPUs)."),
    raw_only: bool = typer.Option(False, "--raw-only", help="Only the raw head outputs, no decoded detections."),
    device: str = typer.Option("cpu", "--device", help="Device to trace on (cuda for --half)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Output file.", show_default="beside the checkpoint"),
) -> None:
    """A checkpoint as ONNX or TorchScript, with its metadata; parity with PyTorch is checked before writing."""
    from fusion_train.export import export
    from fusion_train.trainer import resolve_device

    summary = export(checkpoint, fmt, out, _imgsz(imgsz) if imgsz else None, dynamic, opset, half, raw_only,
                     resolve_device(device))
    m = summary.metadata
    opset_note = f", opset {m['opset']}" if fmt == "onnx" else ""
    _say(f"wrote {summary.path} ({fmt}{opset_note}, {m['modality']} "
         f"{','.join(m['channels'])}, {m['imgsz'][0]}x{m['imgsz'][1]}{', dynamic size' if dynamic else ''}, "
         f"{m['dtype']}): max |difference| to PyTorch {summary.max_abs_diff:.2e} (tolerance {summary.tolerance:g}"
         + (f" + {summary.rtol:g} x |value|)" if summary.rtol else ")")
         + (f"; to the float32 checkpoint {summary.fp32_diff:.2e}" if half else ""))


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", "-o", help="Report folder (a killed demo continues here)."),
    quick: bool = typer.Option(False, "--quick", help="The smoke path: a tiny run in under a minute."),
    full: bool = typer.Option(False, "--full", help="The paper's settings: full model, 512x512 (for a GPU)."),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """From nothing to Table III: synthesise flights, build the dataset, train fused, vision-only and LiDAR-only
    models, evaluate them, and write a report."""
    from fusion_eval.demo import PRESETS, run_demo
    from fusion_train.trainer import resolve_device

    from fusion_data.errors import ConfigError

    if quick and full:
        raise ConfigError("choose --quick or --full, not both")
    preset = PRESETS["quick" if quick else "full" if full else "default"]
    dev = resolve_device(device)
    _say(f"fusion demo ({preset.name}): {preset.model} model, {preset.imgsz[0]}x{preset.imgsz[1]}, "
         f"{preset.epochs} epochs, {dev}; report in {out}")
    summary = run_demo(out, preset, dev, progress=_settings.progress, say=_say)
    typer.echo("\nTable III (mAP-50, %):\n" + summary.table_markdown)
    _say(f"\nreport: {summary.out / 'README.md'} (total {summary.total_seconds / 60:.1f} min)")


bench = typer.Typer(help="Benchmarks: medians and ratios against each baseline, measured in the same run.",
                    no_args_is_help=True)
app.add_typer(bench, name="bench")


def _echo_json(meta: dict, rows: list, **extra: object) -> None:
    """A benchmark's ``--json`` output: its settings, its rows (dataclasses) and any extra keys."""
    import dataclasses
    import json

    typer.echo(json.dumps({"meta": meta, "rows": [dataclasses.asdict(r) for r in rows], **extra}, indent=1))


def _single_thread() -> None:
    """Pin numpy's BLAS and OpenCV to one thread (before numpy is first imported)."""
    import os

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
        os.environ.setdefault(var, "1")


@bench.command("preprocess")
def bench_preprocess(
    repeats: int = typer.Option(20, "--repeats", min=1, help="Timed runs per method (medians are reported)."),
    k: int = typer.Option(40, "--k", min=1, help="Scans accumulated per frame."),
    kernel: int = typer.Option(5, "--kernel", help="Up-sampling window l (odd)."),
    seed: int = typer.Option(0, "--seed", help="Synthetic world seed."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """The paper's Table I on this machine: pc_pre per up-sampling method, one thread."""
    _single_thread()
    import os
    import platform

    import cv2

    from fusion_data.preprocess.benchmark import format_table, peak_memory_mb, run_table1

    cv2.setNumThreads(1)
    rows = run_table1(repeats=repeats, k=k, kernel=kernel, seed=seed)
    peak = peak_memory_mb(k, seed)
    if as_json:
        meta = {"k": k, "kernel": kernel, "repeats": repeats, "seed": seed, "machine": platform.processor()
                or platform.machine(), "cpus": os.cpu_count(), "threads": 1, "peak_memory_mb": peak}
        _echo_json(meta, rows)
        return
    typer.echo(f"pc_pre, k = {k} scans, l = {kernel}, 672x376, synthetic Mid-40 frame; {repeats} runs per method, "
               "median (IQR), one thread")
    typer.echo(format_table(rows))
    typer.echo(f"peak memory of one pc_pre (discretized 0.1): {peak:.1f} MB")


@bench.command("ingest")
def bench_ingest(
    recording: Path | None = typer.Argument(None, help="A ROS1 .bag with Livox CustomMsg scans; default: a "
                                            "synthetic one of --duration seconds."),
    topic: str = typer.Option("/livox/lidar", "--topic", help="LiDAR topic."),
    duration: float = typer.Option(10.0, "--duration", min=1.0, help="Length of the synthetic recording (s)."),
    repeats: int = typer.Option(5, "--repeats", min=1, help="Timed reads per fast reader (medians are reported)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Reading speed: our reader and decoders against rosbags' raw read + numpy view of the same file."""
    _single_thread()
    import tempfile

    from fusion_data.ingest.benchmark import format_read_table, run_read_bench

    with tempfile.TemporaryDirectory() as tmp:
        if recording is None:
            from fusion_data.synth.config import SynthConfig
            from fusion_data.synth.recorder import synthesize

            _say(f"writing a {duration:g} s synthetic recording ...")
            recording = synthesize(SynthConfig(duration_s=duration), Path(tmp) / "bench.bag").path
        rows = run_read_bench(recording, topic, repeats=repeats)
    if as_json:
        _echo_json({"topic": topic, "repeats": repeats}, rows)
        return
    typer.echo(f"every scan of {topic}, points as float32 xyz; median of {repeats} reads (rosbags deserialise: 1), "
               "page cache warm")
    typer.echo(format_read_table(rows))


@bench.command("build")
def bench_build(
    recordings: list[Path] | None = typer.Argument(None, help="Recordings to build; default: --count synthetic "
                                                   "bags of --duration seconds."),
    count: int = typer.Option(2, "--count", min=1, help="Synthetic recordings."),
    duration: float = typer.Option(10.0, "--duration", min=1.0, help="Length of each synthetic recording (s)."),
    workers: str = typer.Option("1,2", "--workers", help="Worker counts to time, comma separated."),
    rig: str = typer.Option("bit-mid40-zed2", "--rig", help="Rig preset name or YAML."),
    k: int = typer.Option(40, "--k", min=1, help="Scans accumulated per frame."),
    repeats: int = typer.Option(1, "--repeats", min=1, help="Builds per configuration (medians are reported)."),
    labels: bool = typer.Option(True, "--labels/--no-labels", help="Also measure the automatic labels' IoU "
                                "against the synthetic ground truth."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Build speed (samples/s by worker count) and automatic-label IoU, on synthetic recordings by default."""
    _single_thread()
    import tempfile

    from fusion_data.dataset.benchmark import format_build_table, label_agreement, run_build_bench, synth_recordings
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.errors import InputError
    from fusion_data.rig import load_rig

    try:
        counts = [int(w) for w in workers.split(",")]
    except ValueError:
        raise InputError(f"--workers {workers!r}: give worker counts such as 1,2") from None
    cfg = BuildConfig(k=k)
    the_rig = load_rig(rig)
    with tempfile.TemporaryDirectory() as tmp:
        if not recordings:
            _say(f"writing {count} synthetic recordings of {duration:g} s ...")
            recordings = synth_recordings(Path(tmp), count, duration)
        rows = run_build_bench(recordings, the_rig, cfg, counts, repeats=repeats, folder=Path(tmp))
        agree = None
        if labels:
            if the_rig.topics.target_pose is None:
                raise InputError(f"rig {rig}: no target_pose topic to label from; use --no-labels")
            agree = label_agreement(recordings[0], the_rig, cfg, the_rig.topics.target_pose, folder=Path(tmp))
        if as_json:
            import dataclasses

            _echo_json({"k": k, "repeats": repeats, "recordings": len(recordings)}, rows,
                       labels=dataclasses.asdict(agree) if agree else None)
            return
        typer.echo(f"build-dataset of {len(recordings)} recording(s), k = {k}, {cfg.method} gamma {cfg.gamma}, "
                   f"l = {cfg.kernel}, 672x376; median of {repeats}")
        typer.echo(format_build_table(rows))
        if agree is not None:
            typer.echo(f"automatic labels of {recordings[0].name}: mean IoU {agree.mean_iou:.3f} with the ground "
                       f"truth over {agree.boxes} boxes of 10 px or more ({agree.missed} missed)")


def _threads(n: int) -> None:
    """Torch intra-op threads for a benchmark (before any work)."""
    import torch

    torch.set_num_threads(n)


@bench.command("model")
def bench_model(
    model: str = typer.Option("full", "--model", help="Model preset or YAML."),
    imgsz: str = typer.Option("512", "--imgsz", help="Input size: N or WxH."),
    modalities: str = typer.Option("fused,rgb,xyz", "--modalities", help="Comma separated."),
    repeats: int = typer.Option(5, "--repeats", min=1, help="Timed forward passes (medians are reported)."),
    threads: int = typer.Option(2, "--threads", min=1, help="Torch threads."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    onnx: bool = typer.Option(True, "--onnx/--no-onnx", help="Also the exported model in ONNX Runtime (CPU)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Forward latency per modality, fp32 and bf16 autocast (and ONNX Runtime), next to the paper's 322.58 ms on a
    Xavier NX."""
    from fusion_train.benchmark import format_latency_table, model_latency, onnx_latency
    from fusion_train.config import ModelConfig
    from fusion_train.trainer import resolve_device

    from fusion_data.config import load_model, resolve_preset

    _threads(threads)
    cfg = load_model(ModelConfig, resolve_preset("model", model))
    rows = model_latency(cfg, _imgsz(imgsz), tuple(modalities.split(",")), repeats=repeats,
                         device=resolve_device(device))
    if onnx:
        rows += [onnx_latency(cfg, _imgsz(imgsz), m, repeats=repeats, threads=threads) for m in modalities.split(",")]
    if as_json:
        _echo_json({"threads": threads, "repeats": repeats, "device": device}, rows)
        return
    typer.echo(f"batch-1 forward, {cfg.name} model, {device}, {threads} threads; median of {repeats} after 3 warm-ups")
    typer.echo(format_latency_table(rows))


@bench.command("train")
def bench_train(
    dataset: Path | None = typer.Argument(None, help="Dataset for the loader rate; default: a synthetic one."),
    models: str = typer.Option("nano,full", "--models", help="Model presets, comma separated."),
    imgsz: str = typer.Option("512", "--imgsz", help="Input size: N or WxH."),
    batch: int = typer.Option(4, "--batch", min=1, help="Images per step."),
    steps: int = typer.Option(3, "--steps", min=1, help="Timed optimizer steps (medians are reported)."),
    workers: str = typer.Option("0,1", "--workers", help="Loader processes to time, comma separated."),
    threads: int = typer.Option(2, "--threads", min=1, help="Torch threads."),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda."),
    amp: bool = typer.Option(False, "--amp", help="Mixed precision for the training steps."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Training images/s per model on random inputs, and the data loader's images/s on a dataset (from disk with
    each worker count, and from memory)."""
    import tempfile

    from fusion_train.benchmark import format_throughput_table, loader_throughput, train_throughput
    from fusion_train.config import ModelConfig
    from fusion_train.trainer import resolve_device

    from fusion_data.config import load_model, resolve_preset
    from fusion_data.errors import InputError

    _threads(threads)
    size = _imgsz(imgsz)
    dev = resolve_device(device)
    try:
        counts = [int(w) for w in workers.split(",")]
    except ValueError:
        raise InputError(f"--workers {workers!r}: give worker counts such as 0,2") from None
    rows = [train_throughput(load_model(ModelConfig, resolve_preset("model", m)), size, batch, steps, device=dev,
                             amp=amp) for m in models.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        if dataset is None:
            from fusion_data.dataset.benchmark import synth_recordings
            from fusion_data.dataset.build import build_dataset
            from fusion_data.dataset.config import BuildConfig
            from fusion_data.dataset.manifest import Entry
            from fusion_data.rig import load_rig

            _say("writing a synthetic 4 s recording and its dataset for the loader ...")
            rec = synth_recordings(Path(tmp), 1, 4.0)[0]
            dataset = Path(tmp) / "ds"
            build_dataset([Entry([rec], "GL", "train", name="flight")], load_rig("bit-mid40-zed2"), BuildConfig(k=10),
                          dataset)
        rows += [loader_throughput(dataset, size, batch, w) for w in counts]
        rows.append(loader_throughput(dataset, size, batch, 0, cached=True))
    if as_json:
        _echo_json({"threads": threads, "steps": steps, "device": device, "amp": amp}, rows)
        return
    typer.echo(f"training steps (forward, loss, backward, SGD) on random inputs, {device}, {threads} threads, "
               f"median of {steps}; loader: augmented training batches from {dataset.name if dataset else '-'}")
    typer.echo(format_throughput_table(rows))


@bench.command("eval")
def bench_eval(
    images: int = typer.Option(5000, "--images", min=1, help="Synthetic images."),
    per_image: int = typer.Option(20, "--per-image", min=1, help="Detections per image."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Timed runs of each of ours (medians)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """AP computation time against pycocotools on the same synthetic detections."""
    from fusion_eval.benchmark import format_metric_table, run_metric_bench

    from fusion_data.errors import ConfigError

    try:
        import pycocotools  # noqa: F401
    except ImportError:
        raise ConfigError("bench eval compares with pycocotools: pip install pycocotools") from None
    rows = run_metric_bench(images, per_image, repeats)
    if as_json:
        _echo_json({"images": images, "per_image": per_image, "repeats": repeats}, rows)
        return
    typer.echo(f"{images} images, {per_image} detections each, one class; median of {repeats} (pycocotools once)")
    typer.echo(format_metric_table(rows))


#: What ``fusion bench all`` runs: each benchmark at sizes that finish in minutes on a 2-core CPU.
BENCH_ALL = {
    "preprocess": ["--repeats", "10"],
    "ingest": ["--duration", "5"],
    "build": ["--count", "2", "--duration", "5"],
    "model": ["--repeats", "5"],
    "train": ["--models", "nano,full", "--batch", "4", "--steps", "3"],
    "eval": [],
}


@bench.command("all")
def bench_all(
    only: str = typer.Option(",".join(BENCH_ALL), "--only", help="Benchmarks to run, comma separated."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object with every benchmark's results."),
) -> None:
    """Every benchmark, one after another, each in its own process (each pins its own threads)."""
    import json
    import subprocess

    from fusion_data.errors import ConfigError, StateError

    names = [n.strip() for n in only.split(",") if n.strip()]
    unknown = [n for n in names if n not in BENCH_ALL]
    if unknown:
        raise ConfigError(f"--only {only!r}: unknown benchmark {unknown[0]!r} (choose from {', '.join(BENCH_ALL)})")
    collected = {}
    for name in names:
        cmd = [sys.executable, "-m", "fusion_cli.cli", "-q", "bench", name, *BENCH_ALL[name]]
        if as_json:
            r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, check=False)
            if r.returncode:
                raise StateError(f"bench {name} failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
            collected[name] = json.loads(r.stdout)
            continue
        typer.echo(f"\n## fusion bench {name} {' '.join(BENCH_ALL[name])}\n")
        if subprocess.run(cmd, check=False).returncode:
            raise StateError(f"bench {name} failed")
    if as_json:
        typer.echo(json.dumps(collected, indent=1))


def main() -> None:
    """Console entry point: runs the app, turning library errors into one line and exit status 2."""
    from fusion_data.errors import FusionError

    try:
        app()
    except FusionError as err:
        if _settings.debug:
            raise
        typer.echo(f"fusion: error: {err}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
