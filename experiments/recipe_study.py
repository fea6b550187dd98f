"""The training-recipe study: which settings make the demo's models generalise, measured over seeds.

Every variant trains on the default demo's recordings (the same world, seeds
and test split as ``fusion demo``) at the demo's budget (nano model,
320x192, 16 epochs, Adam) and changes one thing: the accumulation k, the
augmentations, what a zoom does to XYZ, the anchors or the loss. Each
(variant, seed) trains the chosen modalities side by side and scores them on
the test split; one row per model goes to OUT/study.csv (appended as runs
finish) and the whole table to OUT/study.md.

    python experiments/recipe_study.py --out runs/study --variants k40-flip,k40-flip-zoom --seeds 0,1 \\
        [--modalities xyz,fused] [--recordings runs/demo/recordings] [--world 0] [--device auto]

The recordings are synthesised into OUT/recordings unless ``--recordings``
names a demo run's folder that holds them; ``--world N`` takes the world of
``fusion demo --seed N`` (its recordings) instead of the default's, and the
training seeds stay those of ``--seeds`` (one OUT per world: study.csv
does not name it). Variants keep the training flights they were measured
on (one per pattern and layout unless they say otherwise); those that are
not the default demo's are synthesised into OUT/recordings-PLAN (val and
test are the same recordings; a folder of another plan is refused).
Datasets (one per k and plan) and runs that finished are not redone: rerun
the same command after a stop.
"""

from __future__ import annotations

import argparse
import csv
import functools
import sys
from pathlib import Path
from typing import Any, NamedTuple

from fusion_eval.results import read_results
from fusion_eval.rows import ROWS
from fusion_pipeline.preset import DemoPreset, load_preset, train_settings
from fusion_pipeline.stages import build, evaluate, synthesise
from fusion_train.config import LossConfig, Modality
from fusion_train.pool import TrainJob, sigterm_raises, train_jobs
from fusion_train.trainer import resolve_device

from fusion_data.errors import FusionError, Interrupted

#: Every augmentation off, zooms keeping XYZ (the training default until it became `range`), so that each
#: variant measures what it measured when it was added; a variant lays its own settings over them.
_OFF = {"hflip": 0.0, "scale": 0.0, "translate": 0.0, "hue": 0.0, "saturation": 1.0, "exposure": 1.0,
        "xyz_zoom": "keep"}
_FLIP = {"hflip": 0.5}
_ZOOM = {"scale": 0.25, "translate": 0.1}
#: The default demo's augmentation (flips, zooms without shift that move the scene in range).
_RANGE = {**_FLIP, "scale": 0.25, "xyz_zoom": "range"}
#: An average of the weights over about two epochs (200 steps of the demo's 1664), ramped up over the first 100.
_EMA = {"ema": True, "ema_decay": 0.995, "ema_ramp": 100}


#: The recordings every variant is measured on unless it says otherwise: the default demo's plan, one 1.7 s
#: training recording per pattern and layout; a variant's ``plan`` lays its own over it.
_PLAN_BEFORE: dict[str, Any] = {"train_flights": 1, "seconds": {"train": 27.2, "val": 6.8, "test": 8.8}}


#: Twice the training flights, two thirds as long (the default demo's at b5a72f9 and 0ba149c only: five worlds
#: did not bear out the probes, EXPERIMENTS.md).
_PLAN_TF2: dict[str, Any] = {"train_flights": 2, "seconds": {**_PLAN_BEFORE["seconds"], "train": 36.8}}


#: What every variant starts from besides k and the augmentations: the default demo's training until its input
#: grew to 416x256 with bf16, channels-last and GIoU (themselves variants here), so that each variant's rows
#: keep meaning what they meant when they were measured.
BASE: dict[str, Any] = {"imgsz": (320, 192), "epochs": 16, "loss": {}, "amp": "auto", "channels_last": False}


#: The default demo's training since it grew to 416x256 (bf16 on this study's CPUs, channels-last, GIoU).
_DEMO_416: dict[str, Any] = {"imgsz": (416, 256), "amp": "on", "channels_last": True,
                             "loss": LossConfig(box="nll+giou")}


class Variant(NamedTuple):
    """One recipe: the accumulation, the augmentation over the demo's, what it tests, other training settings,
    where the anchors come from (``config`` or ``auto``, k-means), and changes to the world's training
    recordings (``train_flights`` and ``seconds`` of the demo preset; val and test stay the world's)."""

    k: int
    augment: dict[str, Any]
    tests: str
    train: dict[str, Any] = {}  # noqa: RUF012 - a NamedTuple default, never changed
    anchors: str = "config"
    plan: dict[str, Any] = {}  # noqa: RUF012 - a NamedTuple default, never changed


VARIANTS: dict[str, Variant] = {
    "k20-none": Variant(20, {}, "the demo's recipe"),
    "k40-none": Variant(40, {}, "the paper's accumulation (400 ms)"),
    "k20-flip": Variant(20, _FLIP, "horizontal flips at the demo's k"),
    "k40-flip": Variant(40, _FLIP, "horizontal flips"),
    "k40-flip-zoom": Variant(40, {**_FLIP, **_ZOOM}, "flips, zoom and shift; XYZ keeps its values"),
    "k40-flip-zoom-range": Variant(40, {**_FLIP, **_ZOOM, "xyz_zoom": "range"},
                                   "flips, zoom and shift; a zoom moves the scene in range"),
    "k40-flip-scale-range": Variant(40, {**_FLIP, "scale": 0.25, "xyz_zoom": "range"},
                                    "flips and zoom without shift; a zoom moves the scene in range"),
    "k40-flip-hsv": Variant(40, {**_FLIP, "hue": 0.1, "saturation": 1.5, "exposure": 1.5},
                            "flips and colour jitter (RGB only)"),
    "k40-flip-camdrop": Variant(40, {**_FLIP, "camera_dropout": 0.25},
                                "flips; a quarter of the fused model's samples with a dark camera"),
    "k40-flip-ema": Variant(40, _FLIP, "flips; validation and test with an average of the weights (EMA)", _EMA),
    "k40-flip-camdrop-ema": Variant(40, {**_FLIP, "camera_dropout": 0.25}, "flips, dark-camera samples and EMA",
                                    _EMA),
    "k40-range-auto-anchors": Variant(40, _RANGE, "the range-zoom recipe with k-means anchors (10-24 x 5-12 px)",
                                      anchors="auto"),
    "k40-range-iou": Variant(40, _RANGE, "the range-zoom recipe; every anchor with shape IoU > 0.213 trains",
                             {"loss": LossConfig(iou_thresh=0.213)}),
    "k40-range-auto-anchors-iou": Variant(40, _RANGE, "k-means anchors and every anchor with shape IoU > 0.213",
                                          {"loss": LossConfig(iou_thresh=0.213)}, "auto"),
    "k40-range-camdrop": Variant(40, {**_RANGE, "camera_dropout": 0.25},
                                 "the range-zoom recipe; a quarter of the fused model's samples with a dark camera"),
    "k40-range-416x256": Variant(40, _RANGE, "the range-zoom recipe at 416x256 (targets 1.3x larger, 1.7x the "
                                 "pixels)", {"imgsz": (416, 256)}),
    "k40-range-416x256-e10": Variant(40, _RANGE, "416x256 in 10 epochs (about the demo's training time)",
                                     {"imgsz": (416, 256), "epochs": 10}),
    "k40-range-384x224": Variant(40, _RANGE, "the range-zoom recipe at 384x224 (targets 1.2x larger, 1.4x the "
                                 "pixels)", {"imgsz": (384, 224)}),
    "k40-range-416x256-bf16": Variant(40, _RANGE, "416x256 with bf16 autocast and the channels-last layout (about "
                                      "the demo's step time on a CPU with AVX-512 bf16)",
                                      {**_DEMO_416, "loss": LossConfig()}),
    "k40-range-416x256-bf16-giou": Variant(40, _RANGE, "416x256, bf16 and channels-last; GIoU on the box means",
                                           _DEMO_416),
    "k40-range-416x256-fp32-giou": Variant(40, _RANGE, "the default demo on a CPU without bf16 in hardware: "
                                           "416x256, float32, channels-last, GIoU",
                                           {**_DEMO_416, "amp": "off"}),
    "k40-range-416x256-bf16-giou-camdrop": Variant(40, {**_RANGE, "camera_dropout": 0.25},
                                                   "the default demo; a quarter of the fused model's samples "
                                                   "with a dark camera", _DEMO_416),
    "k40-range-416x256-bf16-giou-hsv": Variant(40, {**_RANGE, "hue": 0.1, "saturation": 1.5, "exposure": 1.5},
                                               "the default demo with colour and exposure jitter (RGB only)",
                                               _DEMO_416),
    "k40-range-416x256-bf16-giou-ema": Variant(40, _RANGE, "the default demo, validated and tested with an "
                                               "average of the weights (EMA)", {**_DEMO_416, **_EMA}),
    "k40-keep-416x256-bf16-giou": Variant(40, {**_RANGE, "xyz_zoom": "keep"},
                                          "the default demo with zooms that keep XYZ's values (a bigger target "
                                          "at the same range) instead of moving the scene in range", _DEMO_416),
    "k40-range-416x256-bf16-giou-tf2": Variant(40, _RANGE, "the default demo on twice the training flights, each "
                                               "two thirds as long (scenes, lighting and flights of their own): "
                                               "7 frames a flight, not 13, about as many samples; 15 epochs",
                                               {**_DEMO_416, "epochs": 15}, plan=_PLAN_TF2),
    "k40-range-416x256-bf16-giou-tf2-hsv": Variant(40, {**_RANGE, "hue": 0.1, "saturation": 1.5, "exposure": 1.5},
                                                   "twice the training flights, with colour and exposure jitter "
                                                   "(RGB only)", {**_DEMO_416, "epochs": 15},
                                                   plan=_PLAN_TF2),
    "k40-range-giou": Variant(40, _RANGE, "the range-zoom recipe; GIoU on the box means, NLL on the sigmas",
                              {"loss": LossConfig(box="nll+giou")}),
    "k40-range-drop-both": Variant(40, {**_RANGE, "camera_dropout": 0.2, "lidar_dropout": 0.2},
                                   "the range-zoom recipe; a fifth of the fused model's samples without camera, "
                                   "a fifth without LiDAR"),
}
COLUMNS = ["variant", "k", "seed", "modality", "best_val", *ROWS, "epochs", "seconds"]

say = functools.partial(print, flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/study"))
    parser.add_argument("--variants", default="k40-flip")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--modalities", default="xyz,fused")
    parser.add_argument("--recordings", type=Path, default=None)
    parser.add_argument("--world", type=int, default=0, help="the world of `fusion demo --seed N`")
    parser.add_argument("--device", default="auto")
    args = parser.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise FusionError(f"variants {','.join(unknown)}: choose from {', '.join(VARIANTS)}")
    modalities: list[Modality] = [m for m in ("rgb", "xyz", "fused") if m in args.modalities.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    device = resolve_device(args.device)
    try:
        with sigterm_raises():
            for variant in variants:
                for seed in seeds:
                    run_variant(args.out, args.recordings or args.out / "recordings", args.world, variant, seed,
                                modalities, device)
    except (KeyboardInterrupt, Interrupted) as err:
        raise Interrupted(f"stopped: finished runs and each model's last epoch are kept in {args.out}; "
                          "run the same command again to continue") from err
    (args.out / "study.md").write_text(study_markdown(args.out / "study.csv"), encoding="utf-8")
    print(study_markdown(args.out / "study.csv"))
    return 0


def variant_preset(variant: str) -> tuple[DemoPreset, dict[str, Any]]:
    """The study's base recipe with the variant's k and augmentation, and its other training settings."""
    v = VARIANTS[variant]
    return load_preset("default").replace(k=v.k, augment={**_OFF, **v.augment}, **BASE), v.train


def plan_tag(plan: DemoPreset) -> str | None:
    """None when ``plan`` records the default demo's training flights (a demo's recordings serve), else a name
    for its own recordings and datasets (``2x36.8s``: two flights per pattern and layout, 36.8 s per subset)."""
    default = load_preset("default")
    if (plan.train_flights, plan.seconds) == (default.train_flights, default.seconds):
        return None
    return f"{plan.train_flights}x{plan.seconds['train']:g}s"


def run_variant(out: Path, recordings: Path, world: int, variant: str, seed: int, modalities: list[Modality],
                device: str) -> None:
    """Train and score one variant at one training seed on the recordings of one demo world (unless its rows are
    in study.csv already)."""
    done = {(r["variant"], r["seed"], r["modality"]) for r in _rows(out / "study.csv")}
    todo = [m for m in modalities if (variant, str(seed), m) not in done]
    if not todo:
        return
    preset, settings = variant_preset(variant)
    plan = load_preset("default").replace(seed=world, **{**_PLAN_BEFORE, **VARIANTS[variant].plan})
    tag = plan_tag(plan)
    if tag:  # recordings of another plan than the default demo's: beside the world's, one folder per plan
        recordings = out / f"recordings-{tag}"
    synthesised = synthesise(recordings, plan)
    dataset = build(out / "datasets" / (f"k{preset.k}-{tag}" if tag else f"k{preset.k}"), preset,
                    synthesised.recordings).path
    folder = out / "runs" / variant / f"seed{seed}"
    jobs = [TrainJob(f"{variant} seed {seed} {m}", dataset, m, folder / m, VARIANTS[variant].anchors) for m in todo]
    model_cfg, cfg = train_settings(preset)
    results = train_jobs(jobs, model_cfg, cfg.model_copy(update={"seed": seed, **settings}), device, False, say)
    scored = evaluate(out / "eval" / variant / f"seed{seed}", dataset, {j.modality: j.run for j in jobs},
                      device).results
    for job in (r.job for r in results):
        rows = scored[job.modality].rows
        log = _rows(job.run / "log.csv")
        vals = [float(r["val_map50"]) for r in log if r["val_map50"]]
        _append(out / "study.csv", {
            "variant": variant, "k": preset.k, "seed": seed, "modality": job.modality,
            "best_val": _pct(max(vals) if vals else None),
            **{name: _pct(rows[name].map_darknet if name in rows else None) for name in ROWS},
            "epochs": len(log), "seconds": f"{sum(float(r['seconds']) for r in log):.0f}"})


def _pct(value: float | None) -> str:
    return "" if value is None else f"{100 * value:.2f}"


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def _append(path: Path, row: dict[str, Any]) -> None:
    new = not path.is_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow(row)


def study_markdown(path: Path) -> str:
    """study.csv as a Markdown table, one row per model, with what each variant tests and the SUM row's 95 %
    bootstrap interval from the model's results.json."""
    rows = _rows(path)
    lines = ["| variant | what it tests | k | seed | model | best val | " + " | ".join(ROWS) + " | SUM 95 % |",
             "|---|---|---|---|---|---|" + "---|" * (len(ROWS) + 1)]
    for r in rows:
        lines.append(f"| {r['variant']} | {VARIANTS[r['variant']].tests} | {r['k']} | {r['seed']} | {r['modality']} "
                     f"| {r['best_val']} | " + " | ".join(r[name] or "-" for name in ROWS)
                     + f" | {_sum_interval(path.parent, r)} |")
    return "\n".join(lines)


def _sum_interval(out: Path, row: dict[str, str]) -> str:
    """The SUM row's interval of one model, ``lo-hi`` in percent (``-`` without one)."""
    results = out / "eval" / row["variant"] / f"seed{row['seed']}" / row["modality"] / "results.json"
    if not results.is_file():
        return "-"
    ci = read_results(results).rows["SUM"].ci_darknet
    return "-" if ci is None else f"{100 * ci[0]:.1f}-{100 * ci[1]:.1f}"


if __name__ == "__main__":  # the training processes are spawned: they import this file
    try:
        sys.exit(main())
    except Interrupted as e:
        print(f"recipe_study: {e}", file=sys.stderr)
        sys.exit(130)
    except FusionError as e:
        print(f"recipe_study: error: {e}", file=sys.stderr)
        sys.exit(2)
