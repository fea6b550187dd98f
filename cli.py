"""The ``fusion`` command line: argument parsing and printing only.

Each command turns its options into the library's arguments, calls one
library function that a user could call from Python with the same
arguments, and prints what it returns. Heavy modules (numpy, OpenCV, torch)
are imported inside the commands so that ``fusion --help`` stays fast.

Every failure is one line on stderr: the library's errors
(:class:`fusion_data.errors.FusionError`), usage errors and any file-system
error that escapes a command print ``fusion: error: ...`` and exit with
status 2; a stopped job prints ``fusion: interrupted ...`` and exits with
130. ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import typer
from fusion_eval.bench_all import BENCH_ALL
from fusion_train.config import Modality

from fusion_data import __version__
from fusion_data.subsets import Subset
from fusion_data.synth.config import Flight, Format, ImageEncoding, LayoutChoice, LidarMessage
from fusion_data.upsampling import Method

if TYPE_CHECKING:
    from fusion_data.bench import BenchReport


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
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bars or summaries; errors only."),
    debug: bool = typer.Option(False, "--debug", help="Show the full traceback of an error."),
) -> None:
    _settings.quiet = quiet
    _settings.debug = debug
    if not debug:
        import warnings

        warnings.showwarning = _show_warning


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None,
                  line: str | None = None) -> None:
    """Library warnings as one line, like errors (``--debug`` keeps Python's form with the source line)."""
    typer.echo(f"fusion: warning: {message}", err=True)


def _say(text: str) -> None:
    if not _settings.quiet:
        typer.echo(text)


def _human_bytes(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} GB"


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


def _int_list(text: str, option: str, example: str) -> list[int]:
    """``1,2`` -> [1, 2]."""
    from fusion_data.errors import InputError

    try:
        return [int(w) for w in text.split(",")]
    except ValueError as err:
        raise InputError(f"{option} {text!r}: give worker counts such as {example}") from err


def _names(text: str) -> tuple[str, ...]:
    """``a, b,`` -> ("a", "b")."""
    return tuple(s.strip() for s in text.split(",") if s.strip())


@app.command()
def synth(
    out: Path | None = typer.Argument(
        None, help="Recording to write: NAME.bag, NAME.mcap (mcap-ros1) or a ROS2 bag folder. "
        "Default: data/<scenario>-<flight>-s<seed>[.bag]."),
    scenario: Subset | None = typer.Option(None, "--scenario",
                                           help="Light: good light, low light, complete darkness, or GL with the "
                                           "distractor instead of the target.", show_default="GL"),
    flight: Flight | None = typer.Option(None, "--flight",
                                         help="Detector flight.", show_default="hover"),
    duration: float | None = typer.Option(None, "--duration", help="Length in seconds.", show_default="10"),
    fmt: Format | None = typer.Option(None, "--format",
                                      help="bag: ROS1; mcap / db3: ROS2 bag folder (mcap or sqlite3 storage); "
                                      "mcap-ros1: bare MCAP file with the ros1 profile.", show_default="bag"),
    lidar_msg: LidarMessage | None = typer.Option(
        None, "--lidar-msg", help="Livox CustomMsg or PointCloud2 (PointXYZRTLT); a spinning LiDAR always writes "
        "Velodyne-style PointCloud2.", show_default="custom"),
    lidar: str | None = typer.Option(None, "--lidar", help="LiDAR preset replacing the rig's: livox-avia, "
                                     "velodyne-vlp32c, ouster-os1-64, ... (fusion_data.lidar_models).",
                                     show_default="the rig's"),
    image: ImageEncoding | None = typer.Option(None, "--image",
                                        help="Image bgra8 or CompressedImage jpeg.", show_default="raw"),
    seed: int | None = typer.Option(None, "--seed", help="World, flight and noise seed.", show_default="0"),
    rig: str | None = typer.Option(None, "--rig", help="Rig preset name or YAML.", show_default="bit-mid40-zed2"),
    layout: LayoutChoice | None = typer.Option(None, "--layout",
                                         help="Scene layout.", show_default="auto, from the seed"),
    config: Path | None = typer.Option(None, "--config", help="Synth YAML; options given here override it."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing recording."),
    show_config: bool = typer.Option(False, "--show-config", help="Print the resolved config as YAML and exit."),
) -> None:
    """Write one synthetic flight recording (and its ground-truth sidecar) with the rig's real topics."""
    from fusion_data.config import dump_yaml
    from fusion_data.overlay import overlay_config
    from fusion_data.synth.config import SynthConfig
    from fusion_data.synth.recorder import default_output, synthesize

    cfg = overlay_config(SynthConfig, config, {
        "scenario": scenario, "flight": flight, "duration_s": duration, "format": fmt, "lidar_msg": lidar_msg,
        "lidar": lidar, "image": image, "seed": seed, "rig": rig, "world.layout": layout})
    if show_config:
        typer.echo(dump_yaml(cfg), nl=False)
        return
    summary = synthesize(cfg, out if out is not None else default_output(cfg), overwrite=overwrite,
                         progress=_settings.progress)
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
    subset: Subset | None = typer.Option(None, "--subset", help="Subset of the recordings given here."),
    split: Literal["train", "val", "test"] | None = typer.Option(None, "--split",
                                                                    help="Split of the recordings given here."),
    accumulate_ms: float | None = typer.Option(
        None, "--accumulate-ms", help="LiDAR time accumulated per frame: scans = ms x the rig's scan rate.",
        show_default="400"),
    k: int | None = typer.Option(None, "--k", help="Scans accumulated per frame (instead of --accumulate-ms).",
                                 show_default="from --accumulate-ms"),
    method: Method | None = typer.Option(
        None, "--method", help="Up-sampling method.", show_default="discretized"),
    gamma: float | None = typer.Option(None, "--gamma", help="Discretisation (pixels).", show_default="0.1"),
    kernel: int | None = typer.Option(None, "--kernel", help="Up-sampling window l.", show_default="5"),
    intrinsics: Literal["rig", "camera_info"] | None = typer.Option(
        None, "--intrinsics", help="The camera's intrinsics: the rig's (a CameraInfo that disagrees warns), or "
        "each recording's CameraInfo.", show_default="rig"),
    camera_fit: Literal["resize", "crop"] | None = typer.Option(
        None, "--camera-fit", help="Frames of a recording's own rig (manifest 'rig') to the dataset's size: resize, "
        "or crop the centre.", show_default="resize"),
    classes: str | None = typer.Option(None, "--classes", help="Class names in the order of the class ids, "
                                       "comma separated.", show_default="target"),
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
    from fusion_data.config import dump_yaml
    from fusion_data.dataset.build import SKIP_REASONS
    from fusion_data.dataset.build import build_dataset as build
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.request import build_entries, label_options
    from fusion_data.overlay import overlay_config
    from fusion_data.rig import load_rig

    cfg = overlay_config(BuildConfig, config, {
        "k": k, "accumulate_ms": accumulate_ms, "method": method, "gamma": gamma, "kernel": kernel,
        "classes": list(_names(classes)) if classes is not None else None, "camera_fit": camera_fit,
        "intrinsics": intrinsics,
        "splits.by": "frame" if split_by_frame else None, **label_options(labels, auto_label, truth, no_labels)})
    if show_config:
        typer.echo(dump_yaml(cfg), nl=False)
        return
    entries = build_entries(recordings or [], subset, split, manifest)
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
    from fusion_data.files import check_out_file

    if preview is not None:
        check_out_file(preview, "preview file")
    ds = Dataset(dataset)
    typer.echo(inspect_dataset(ds).text())
    if preview is not None:
        _say(f"preview: {make_preview(ds, preview)}")


@app.command()
def train(
    dataset: Path = typer.Argument(..., help="Dataset folder (format version 1)."),
    modality: Modality | None = typer.Option(None, "--modality", "-m",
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
    from fusion_train.request import check_resume, resumed_configs, run_folder, train_configs

    from fusion_data.config import dump_yaml
    from fusion_data.files import yaml_dump

    if resume is not None:
        check_resume(resume, out, [name for name, given in (
            ("--modality", modality), ("--model", model != "full"), ("--config", config != "default"),
            ("--imgsz", imgsz), ("--batch", batch), ("--weights", weights), ("--anchors", anchors != "config"),
            ("--seed", seed), ("--workers", workers)) if given])
        if show_config:
            typer.echo(yaml_dump(resumed_configs(resume)), nl=False)
            return
    model_cfg, cfg = train_configs(model, config, {"epochs": epochs, "batch": batch, "workers": workers,
                                                   "seed": seed, "imgsz": _imgsz(imgsz) if imgsz else None})
    if show_config:
        typer.echo(dump_yaml(model_cfg) + "---\n" + dump_yaml(cfg), nl=False)
        return
    from fusion_train.trainer import train as run

    modality = modality or "fused"
    summary = run(dataset, modality, model_cfg, cfg, run_folder(modality, out, resume), device=device,
                  weights=weights, resume=resume is not None, anchors=anchors, progress=_settings.progress, say=_say,
                  tensorboard=tensorboard, epochs=epochs if resume is not None else None)
    if summary.rank != 0:
        return
    best = "no validation" if summary.best_map50 is None else f"best val mAP-50 {summary.best_map50:.4f}"
    epochs_done = f"{summary.epochs} epoch" + ("s" if summary.epochs != 1 else "")
    _say(f"wrote {summary.best} and {summary.last}: {epochs_done} in {summary.seconds:.1f} s "
         f"({summary.images_per_s:.1f} img/s), {best}")


def _subsets(text: str) -> tuple[Subset, ...]:
    """``GL,LL`` -> ("GL", "LL"), each one of the paper's subsets."""
    from fusion_data.errors import ConfigError
    from fusion_data.subsets import SUBSETS

    chosen = _names(text)
    if not chosen or any(s not in SUBSETS for s in chosen):
        raise ConfigError(f"--subsets {text!r}: choose from {', '.join(SUBSETS)}")
    return tuple(s for s in SUBSETS if s in chosen)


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
    bootstrap: int = typer.Option(1000, "--bootstrap", min=0, help="Bootstrap replicates of the 95 % interval of "
                                  "each darknet AP (test images resampled within each subset); 0: none."),
    seed: int = typer.Option(0, "--seed", help="Seed of the bootstrap: the same seed resamples the same images "
                             "for every model, so their intervals are paired."),
) -> None:
    """AP per row of the paper's Table III (GL, LL, CD, SUM, GL-D+SUM) for each model, the darknet AP with its
    95 % bootstrap interval; with several models, Table III itself."""
    from fusion_eval.compare import compare_models
    from fusion_eval.evaluate import EvalSettings
    from fusion_eval.table import to_markdown
    from fusion_train.trainer import resolve_device

    settings = EvalSettings(split=split, subsets=_subsets(subsets), iou=iou, conf=conf, nms=nms, batch=batch,
                            examples=examples, bootstrap=bootstrap, seed=seed)
    result = compare_models(models, data, settings, out if out is not None else Path("runs") / "eval" / data.name,
                            device=resolve_device(device), progress=_settings.progress, say=_say)
    if result.table is not None:
        typer.echo(f"\nTable III (mAP at IoU {iou:g}, darknet all-point, %):\n" + to_markdown(*result.table))
        _say(f"  tables: {result.table_path}, .csv, .tex")


@app.command("table")
def table_(
    results: list[Path] = typer.Argument(..., help="results.json files (or the folders holding them)."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Folder for table.md, table.csv and table.tex."),
    metric: Literal["map_darknet", "map_coco", "map_voc11", "map_coco_50_95"] = typer.Option(
        "map_darknet", "--metric", help="Cell values (darknet all-point AP is the paper's)."),
) -> None:
    """The paper's Table III from the results of several fusion eval runs (Markdown; CSV and LaTeX with --out);
    darknet AP cells carry their bootstrap interval in brackets where the evaluation drew one."""
    from fusion_eval.table import tables_from_results, to_markdown

    parts, written = tables_from_results(results, metric, out)
    typer.echo(to_markdown(*parts))
    if written is not None:
        _say(f"wrote {written}, table.csv, table.tex")


@app.command()
def detect(
    recordings: list[Path] = typer.Argument(..., help="Recordings (.bag, .mcap, ROS2 bag folders)."),
    model: Path = typer.Option(..., "--model", "-m", help="Checkpoint (.pt), ONNX or TorchScript file."),
    out: Path = typer.Option(..., "--out", "-o", help="Folder for detections.jsonl, track.csv, summary.json."),
    rig: str = typer.Option("bit-mid40-zed2", "--rig", help="Rig preset name or YAML."),
    device: str = typer.Option("cpu", "--device", help="cpu, cuda or cuda:N."),
    conf: float = typer.Option(0.25, "--conf", min=0.0, max=1.0, help="Score threshold of kept detections."),
    every: int = typer.Option(1, "--every", min=1, help="Every n-th camera frame."),
    batch: int = typer.Option(4, "--batch", min=1, help="Frames per network call."),
    motion: Literal["static", "constant_velocity"] = typer.Option(
        "static", "--motion", help="The vEKF's target: static (the paper) or moving at a constant velocity."),
    video: Path | None = typer.Option(None, "--video", help="Also write the camera with boxes and the estimate "
                                      "(mp4).", show_default="none"),
    mcap: Path | None = typer.Option(None, "--mcap", help="Also write the run as a Foxglove recording (.mcap): the "
                                     "camera with boxes, the LiDAR cloud, the estimate, the truth and the track.",
                                     show_default="none"),
) -> None:
    """Run a trained model on recordings: detections, the target's 3D position and track, Table IV."""
    from fusion_eval.detect import DetectOptions
    from fusion_eval.detect import detect as run

    from fusion_data.files import check_out_file
    from fusion_data.rig import load_rig

    if video is not None:
        check_out_file(video, "video file")
    if mcap is not None:
        check_out_file(mcap, "MCAP file")
    options = DetectOptions(conf=conf, every=every, batch=batch, motion=motion, video=video, mcap=mcap)
    summary = run(recordings, model, out, load_rig(rig), None, options, device=device, progress=_settings.progress,
                  say=_say)
    _say(f"wrote {summary.out}: detections.jsonl, track.csv, detections.coco.json, summary.json"
         + (f", {video}" if video else "") + (f", {mcap}" if mcap else ""))
    for name, table in (summary.table4 or {}).items():
        for key, label in (("vekf", "vEKF"), ("algorithm1", "Algorithm 1")):
            if key in table:
                rmse = table[key]["rmse"]
                _say(f"  {name}: {label} RMSE x/y/z {rmse[0]:.3f} / {rmse[1]:.3f} / {rmse[2]:.3f} m over "
                     f"{table[key]['n']} estimates")
    if summary.damage:
        for line in summary.damage:
            typer.echo(f"fusion: error: {line}", err=True)
        raise typer.Exit(2)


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
    int8: Path | None = typer.Option(None, "--int8", help="Quantize to int8 (ONNX Runtime, for CPUs), calibrated "
                                     "on this dataset's training split.", show_default=False),
    calibration: Literal["percentile", "minmax"] = typer.Option("percentile", "--calibration",
                                                                help="int8 activation ranges."),
    calibration_samples: int = typer.Option(64, "--calibration-samples", help="Training samples calibrating --int8."),
    out: Path | None = typer.Option(None, "--out", "-o", help="Output file.", show_default="beside the checkpoint"),
) -> None:
    """A checkpoint as ONNX or TorchScript, with its metadata; parity with PyTorch is checked before writing."""
    from fusion_train.export import Int8Request, export
    from fusion_train.quantize import AGREE_CONF, AGREE_IOU
    from fusion_train.trainer import resolve_device

    request = None if int8 is None else Int8Request(int8, calibration_samples, calibration)
    summary = export(checkpoint, fmt, out, _imgsz(imgsz) if imgsz else None, dynamic, opset, half, raw_only,
                     resolve_device(device), request)
    m = summary.metadata
    opset_note = f", opset {m['opset']}" if fmt == "onnx" else ""
    _say(f"wrote {summary.path} ({fmt}{opset_note}, {m['modality']} "
         f"{','.join(m['channels'])}, {m['imgsz'][0]}x{m['imgsz'][1]}{', dynamic size' if dynamic else ''}, "
         f"{m['dtype']}): {'the float32 graph: ' if int8 else ''}max |difference| to PyTorch "
         f"{summary.max_abs_diff:.2e} (tolerance {summary.tolerance:g}"
         + (f" + {summary.rtol:g} x |value|)" if half else f"; decoded sizes {summary.rtol:g} x |value|)")
         + (f"; to the float32 checkpoint {summary.fp32_diff:.2e}" if half else ""))
    if summary.int8 is not None:
        a, q = summary.int8, m["quantization"]
        _say(f"int8: {q['method']} ranges of {q['samples']} training samples; on {a.samples} {q['compared_on']} "
             "samples "
             f"it finds {a.matched} of float32's {a.detections} detections (score > {AGREE_CONF:g}, IoU >= "
             f"{AGREE_IOU:g}), "
             f"{a.extra} others, scores within {a.max_score_diff:.3f}; fusion eval measures its mAP")


@app.command()
def demo(
    out: Path | None = typer.Option(None, "--out", "-o", help="Report folder (a stopped demo continues here).",
                                    show_default="runs/demo, runs/demo-seed<N> with --seed N"),
    quick: bool = typer.Option(False, "--quick", help="The smoke path: a tiny run in about a minute."),
    full: bool = typer.Option(False, "--full", help="The paper's settings: full model, 512x512 (for a GPU)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Another world (every recording's "
                             "seed) and training seed; 0 is the run the README shows."),
    device: str = typer.Option("auto", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """From nothing to Table III: synthesise flights, build the dataset, train fused, vision-only and LiDAR-only
    models, evaluate them, and write a report."""
    from fusion_pipeline.demo import banner, run_demo
    from fusion_pipeline.preset import load_preset
    from fusion_train.trainer import resolve_device

    from fusion_data.errors import ConfigError

    if quick and full:
        raise ConfigError("choose --quick or --full, not both")
    preset = load_preset("quick" if quick else "full" if full else "default").replace(seed=seed)
    if out is None:
        out = Path("runs/demo" if seed == 0 else f"runs/demo-seed{seed}")
    dev = resolve_device(device)
    _say(banner(preset, dev, out))
    summary = run_demo(out, preset, dev, progress=_settings.progress, say=_say)
    typer.echo("\nTable III (mAP-50, %):\n" + summary.table_markdown)
    _say(f"\nreport: {summary.out / 'README.md'} (total {summary.total_seconds / 60:.1f} min)")


rig_app = typer.Typer(help="A rig config from your own recording: draft it, then check it.", no_args_is_help=True)
app.add_typer(rig_app, name="rig")


@rig_app.command("init")
def rig_init(
    recordings: list[Path] = typer.Argument(..., help="Recording(s) of the rig (.bag, .mcap, ROS2 bag folders)."),
    out: Path = typer.Option(..., "--out", "-o", help="Rig YAML to write."),
    partial: bool = typer.Option(False, "--partial", help="Draft a recording without a camera or LiDAR too "
                                 "(TODOs in their place)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing rig file."),
) -> None:
    """Draft a rig from a recording (topics, CameraInfo, TF, the LiDAR from its points); TODO lines for the rest."""
    from fusion_data.errors import StateError
    from fusion_data.files import atomic_write, check_out_file, fs_error
    from fusion_data.rig_draft import draft_rig

    check_out_file(out, "rig file")
    if out.exists() and not overwrite:
        raise StateError(f"{out}: already exists; use --overwrite to replace it")
    draft = draft_rig(recordings, partial=partial)
    try:
        atomic_write(out, draft.yaml_text())
    except OSError as err:
        raise fs_error(out, err) from err
    for line in draft.summary():
        _say(line)
    todos = f" ({len(draft.todos)} TODO(s) to fill in)" if draft.todos else ""
    _say(f"wrote {out}{todos}; next: fusion rig check {recordings[0]} --rig {out}")


@rig_app.command("check")
def rig_check(
    recordings: list[Path] = typer.Argument(..., help="Recording(s) to compare the rig with."),
    rig: str = typer.Option(..., "--rig", help="Rig preset name or YAML."),
    overlay: Path | None = typer.Option(None, "--overlay", help="PNG of one frame with the LiDAR drawn on it, "
                                        "coloured by range.", show_default="none"),
) -> None:
    """Compare a rig with a recording and draw the LiDAR on one frame; exit 1 when they disagree."""
    from fusion_data.rig import load_rig
    from fusion_data.rig_check import check_rig

    report = check_rig(recordings, load_rig(rig), overlay)
    for line in report.lines():
        typer.echo(line)
    if report.problems:
        raise typer.Exit(1)


bench = typer.Typer(help="Benchmarks: medians and ratios against each baseline, measured in the same run.",
                    no_args_is_help=True)
app.add_typer(bench, name="bench")


def _print_report(report: BenchReport, as_json: bool) -> None:
    typer.echo(report.to_json() if as_json else report.text())


def _single_thread() -> None:
    """Numpy's BLAS, OpenMP and numba on one thread (before numpy is first imported)."""
    from fusion_data.bench import single_thread

    single_thread()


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
    from fusion_data.preprocess.benchmark import table1_report

    _print_report(table1_report(repeats=repeats, k=k, kernel=kernel, seed=seed), as_json)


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
    from fusion_data.ingest.benchmark import read_report

    _print_report(read_report(recording, topic, duration, repeats, say=_say), as_json)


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
    from fusion_data.dataset.bench_build import build_report

    _print_report(build_report(recordings or (), count, duration, _int_list(workers, "--workers", "1,2"), rig, k,
                               repeats, labels, say=_say), as_json)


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
    from fusion_train.benchmark import latency_report

    _print_report(latency_report(model, _imgsz(imgsz), _names(modalities), repeats, threads, device, onnx), as_json)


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
    amp: bool = typer.Option(False, "--amp", help="Mixed precision for the training steps (bf16 on a CPU)."),
    channels_last: bool = typer.Option(False, "--channels-last", help="Train in the channels-last memory layout "
                                       "(the training config's channels_last)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Training images/s per model on random inputs, and the data loader's images/s on a dataset (from disk with
    each worker count, and from memory)."""
    from fusion_train.benchmark import throughput_report

    counts = _int_list(workers, "--workers", "0,2")
    _print_report(throughput_report(dataset, _names(models), _imgsz(imgsz), batch, steps, counts, threads, device,
                                    amp, say=_say, channels_last=channels_last), as_json)


@bench.command("runtime")
def bench_runtime(
    repeats: int = typer.Option(20, "--repeats", min=1, help="Timed runs per stage (medians are reported); a row "
                                "stops earlier after --budget seconds of runs."),
    models: str = typer.Option("nano,full", "--models", help="Model presets, comma separated."),
    backends: str = typer.Option("fp32,bf16,onnx,int8", "--backends", help="Detector backends, comma separated: "
                                 "fp32 (PyTorch), bf16 (PyTorch autocast), onnx (ONNX Runtime), int8 (ONNX "
                                 "Runtime, fusion export --int8)."),
    imgsz: str = typer.Option("512", "--imgsz", help="Network input: N or WxH (the paper's 512x512)."),
    k: int = typer.Option(40, "--k", min=1, help="Scans accumulated per frame."),
    budget: float = typer.Option(5.0, "--budget", min=0.0, help="Seconds of runs after which a row stops (at least "
                                 "3 runs, 1 where one run alone takes longer)."),
    seed: int = typer.Option(0, "--seed", help="Synthetic world seed."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """The paper's Table I complete: pc_pre, the detector per backend, Algorithm 1, the vEKF, the whole chain."""
    from fusion_eval.runtime_benchmark import runtime_report

    _print_report(runtime_report(repeats, _names(models), seed, _imgsz(imgsz), k, budget, _names(backends),
                                 say=None if as_json else _say), as_json)


@bench.command("eval")
def bench_eval(
    images: int = typer.Option(5000, "--images", min=1, help="Synthetic images."),
    per_image: int = typer.Option(20, "--per-image", min=1, help="Detections per image."),
    repeats: int = typer.Option(3, "--repeats", min=1, help="Timed runs of each of ours (medians)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """AP computation time against pycocotools on the same synthetic detections."""
    from fusion_eval.benchmark import metric_report

    _print_report(metric_report(images, per_image, repeats), as_json)


@bench.command("all")
def bench_all(
    only: str = typer.Option(",".join(BENCH_ALL), "--only", help="Benchmarks to run, comma separated."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object with every benchmark's results."),
) -> None:
    """Every benchmark, one after another, each in its own process (each pins its own threads)."""
    import json

    from fusion_eval.bench_all import run_all

    collected = run_all(_names(only), as_json, echo=typer.echo)
    if collected is not None:
        typer.echo(json.dumps(collected, indent=1))


# -- the entry point: every failure as one line ---------------------------------------------------------------


def _param_name(param: Any) -> str:
    """``--batch`` for an option, ``DATASET`` for an argument."""
    if getattr(param, "param_type_name", "") == "option" and param.opts:
        return str(param.opts[0])
    return str(param.human_readable_name)


def _usage_line(err: Any) -> str:
    """A usage error (a bad, missing or unknown option or argument) as one line, with where to find help."""
    from typer._click.exceptions import BadParameter, MissingParameter

    message = err.format_message()
    if isinstance(err, BadParameter) and not isinstance(err, MissingParameter) and err.param is not None:
        text = err.message.removeprefix("Value error, ")  # typer's wording of a failed choice
        text = text[:1].lower() + text[1:] if text[1:2].islower() else text
        message = f"{_param_name(err.param)}: {text}"
    message = " ".join(message.split()).rstrip(".")
    ctx = getattr(err, "ctx", None)
    return message + (f" (see '{ctx.command_path} --help')" if ctx is not None else "")


def _os_error_line(err: OSError) -> str:
    """``PATH: cause`` of a file-system error that no command turned into the project's error."""
    from fusion_data.files import os_error_cause

    where = err.filename if err.filename not in (None, "") else None
    return f"{where}: {os_error_cause(err)}" if where is not None else os_error_cause(err)


def _fail(prefix: str, message: str, status: int) -> int:
    typer.echo(f"fusion: {prefix}{': ' if message else ''}{message}", err=True)
    return status


def run(args: Sequence[str]) -> int:
    """Run the command line ``args``; its exit status (0, 2 for an error, 130 when interrupted).

    Errors are printed on stderr as one line; with ``--debug`` the library's
    and the file system's errors raise instead (Python shows the traceback).
    """
    from typer._click.exceptions import ClickException, NoArgsIsHelpError

    from fusion_data.errors import FusionError, Interrupted

    try:
        status = typer.main.get_command(app).main(args=list(args), prog_name="fusion", standalone_mode=False)
    except NoArgsIsHelpError as err:  # the help is the answer (typer has printed it already when it renders it)
        if err.format_message().strip():
            typer.echo(err.format_message())
        return err.exit_code
    except ClickException as err:
        return _fail("error", _usage_line(err), err.exit_code)
    except (KeyboardInterrupt, typer.Abort):
        return _fail("interrupted", "", 130)
    except (FusionError, OSError) as err:
        if _settings.debug:
            raise
        if isinstance(err, Interrupted):
            return _fail("interrupted", str(err), 130)
        return _fail("error", _os_error_line(err) if isinstance(err, OSError) else str(err), 2)
    if status == 130:  # typer turns Ctrl-C inside a command into exit status 130
        return _fail("interrupted", "", 130)
    return status if isinstance(status, int) else 0


def main() -> None:
    """Console entry point: :func:`run` on this process's arguments."""
    status = run(sys.argv[1:])
    if status == 130:
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)  # stopped and said so: a late Ctrl-C must not change that
        _forget_caught_interrupt()
    sys.exit(status)


def _forget_caught_interrupt() -> None:
    """Make the interpreter exit with our status after a Ctrl-C that :func:`run` caught and reported.

    CPython remembers a KeyboardInterrupt that escapes code evaluated from a source string (rosbags
    generates its serialisers with ``exec`` of a string, so a Ctrl-C often lands there) and, at exit,
    kills the process with SIGINT even when the interrupt was caught further up. Every evaluation of a
    source string clears that mark first, so evaluating an empty one leaves the status to ``sys.exit``.
    """
    exec("")  # an empty source string, evaluated for its side effect on the interpreter


if __name__ == "__main__":
    main()
