"""``fusion demo``: from nothing to the paper's Table III on the synthetic world, in one command.

Stages, each a line on the terminal with its time:

1. synthesise recordings of GL, LL, CD and GL-D in each scene layout of the
   preset (all four but for ``quick``), separate ones (own seeds, own
   placements) for train, val and test, as the paper's independent test set:
   train flies every flight pattern in every layout, val and test one
   pattern per layout (:func:`recording_plan`);
2. build the RGBXYZ dataset (split by recording);
3. train the fused, vision-only and LiDAR-only models the same way (on a CPU
   in parallel processes, see :func:`train_jobs`);
4. evaluate the three on the test split: Table III;
5. write the report folder: README.md with the table and every setting,
   precision-recall curves, the dataset's preview mosaic, example detections.

A stage whose output is complete is not redone, so a killed demo continues
where it stopped. Sizes (:data:`PRESETS`): ``quick`` is the smoke path
(under a minute, shows that the chain works, not accuracy); ``default`` finishes
in about a quarter of an hour on a 2-core CPU with the nano model at
320x192; ``full`` is the paper's setting (the full model at 512x512, for a
GPU).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from fusion_data.errors import StateError

if TYPE_CHECKING:
    from fusion_train.config import ModelConfig, TrainConfig
    from fusion_train.trainer import TrainSummary

SUBSETS = ("GL", "LL", "CD", "GL-D")
SPLITS = ("train", "val", "test")
#: The detector's flight patterns (all of ``fusion_data.synth``'s). Training flies all of them in each layout:
#: trained on square flights only, the fused model reached 38 % best val mAP-50 (circle flights) and 7 % on the
#: test (line) flights; trained on all four, 31 % on the same test recordings (EXPERIMENTS.md). The views and
#: backgrounds differed, not the boxes.
FLIGHT_PATTERNS = ("square", "circle", "line", "hover")
MODALITIES = ("rgb", "xyz", "fused")
#: Shortest recording: enough for the accumulation's pre-roll and a few frames.
MIN_SECONDS = 1.0
#: The paper's Table III, mAP-50 (%) per row of ``fusion_eval.rows.ROWS`` (one fused column: smooth / gamma 0.1).
PAPER_TABLE3 = {"vision-only": (84.64, 94.29, 39.61, 80.66, 76.09), "LiDAR-only": (98.68, 98.74, 99.00, 98.76, 89.60),
                "fused (smooth / gamma=0.1)": (98.51, 97.59, 99.86, 98.50, 94.60)}


def paper_table_markdown() -> str:
    """:data:`PAPER_TABLE3` as a Markdown table in the layout of ours."""
    from fusion_eval.rows import ROWS

    lines = ["| test subset | " + " | ".join(PAPER_TABLE3) + " |", "|---|" + "---|" * len(PAPER_TABLE3)]
    lines += [f"| {row} | " + " | ".join(f"{v[i]:.2f}" for v in PAPER_TABLE3.values()) + " |"
              for i, row in enumerate(ROWS)]
    return "\n".join(lines)


@dataclass(frozen=True)
class DemoPreset:
    """The size of a demo run."""

    name: str
    seconds: dict[str, float]  # recording length per split, per subset
    k: int
    model: str
    imgsz: tuple[int, int]
    epochs: int
    batch: int
    lr: float
    optimizer: str
    val_every: int
    method: str = "discretized"
    gamma: float = 0.1
    augment: dict = field(default_factory=dict)
    layouts: tuple[str, ...] = ("field", "street", "forest", "hangar")


NO_AUGMENT = {"hflip": 0.0, "scale": 0.0, "translate": 0.0, "hue": 0.0, "saturation": 1.0, "exposure": 1.0}

PRESETS = {
    "quick": DemoPreset("quick", {"train": 4.0, "val": 1.0, "test": 1.5}, 10, "nano", (128, 96), 3, 8, 0.003,
                        "adam", 3, augment=NO_AUGMENT, layouts=("field",)),
    # no augmentation: measured at about 600 steps of the nano model (an earlier, smaller default), flips and
    # zooms cost more than they give. Val mAP-50 (%) of the fused model at epoch 8: none 28.9 (of a 16-epoch run),
    # flips only 6.6 and zoom + shift only 0.9 (8-epoch runs), all default augmentations 0.01 (16 epochs)
    "default": DemoPreset("default", {"train": 24.0, "val": 6.0, "test": 8.0}, 20, "nano", (320, 192), 16, 8,
                          0.002, "adam", 2, augment=NO_AUGMENT),
    "full": DemoPreset("full", {"train": 120.0, "val": 30.0, "test": 40.0}, 40, "full", (512, 512), 100, 16, 0.001,
                       "sgd", 1),
}


@dataclass
class DemoSummary:
    """Where the report went, the table, and the time of each stage."""

    out: Path
    table_markdown: str
    stage_seconds: dict[str, float]
    total_seconds: float


def claim_folder(out: Path, preset: DemoPreset) -> None:
    """Create ``out`` for a run of ``preset``, refusing a folder that holds a run of another size."""
    marker = out / "demo.json"
    if marker.is_file():
        old = json.loads(marker.read_text())
        if old.get("preset") != json.loads(json.dumps(asdict(preset))):
            raise StateError(f"{out}: holds a demo of another size ({old.get('preset', {}).get('name')}); "
                             f"choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"preset": asdict(preset)}, indent=1))


def run_demo(out: str | Path, preset: DemoPreset, device: str = "cpu", progress: bool = False,
             say: Callable[[str], None] = print) -> DemoSummary:
    """Run every stage (see the module docstring) into ``out``."""
    out = Path(out)
    claim_folder(out, preset)
    stages: dict[str, float] = {}
    t_all = time.perf_counter()

    def stage(name: str, fn: Callable[[], str]) -> None:
        t = time.perf_counter()
        say(f"[{len(stages) + 1}/5] {name} ...")
        detail = fn()
        stages[name] = time.perf_counter() - t
        say(f"      {detail} ({stages[name]:.0f} s)")

    recordings: list[tuple[str, str, Path]] = []
    stage("synthesise recordings", lambda: synthesize_recordings(out / "recordings", preset, recordings, progress))
    dataset = out / "dataset"
    stage("build the dataset", lambda: build_demo_dataset(dataset, preset, recordings, progress))
    runs: dict[str, Path] = {}
    stage("train fused, vision-only and LiDAR-only models", lambda: train_models(out / "runs", dataset, preset, device,
                                                                           runs, progress, say))
    results: list[dict] = []
    stage("evaluate on the test split", lambda: evaluate_models(out / "eval", dataset, runs, device, results, progress))
    table_md: list[str] = []
    stage("write the report", lambda: _report(out, dataset, preset, results, stages, table_md))
    total = time.perf_counter() - t_all
    return DemoSummary(out, table_md[0], stages, total)


@dataclass(frozen=True)
class PlannedRecording:
    """One recording of a demo: what it shows, how it flies, its seed and its length."""

    subset: str
    split: str
    layout: str
    flight: str
    seed: int
    seconds: float

    @property
    def name(self) -> str:
        return f"{self.subset.lower()}-{self.split}-{self.layout}-{self.flight}"


def recording_plan(preset: DemoPreset) -> list[PlannedRecording]:
    """Every recording of a demo size, each with its own seed.

    Every split flies in each of the preset's scene layouts: a model that has seen one scene per subset does not
    generalise to another (measured: near 0 mAP on unseen ones). Train flies every flight pattern in every
    layout; val and test fly one pattern per layout, rotated over the layouts so that val and test differ (with
    four layouts every pattern appears in both).
    """
    plan = []
    for i, subset in enumerate(SUBSETS):
        for j, split in enumerate(SPLITS):
            for k, layout in enumerate(preset.layouts):
                for f, flight in enumerate(_flights(split, k)):
                    plan.append(PlannedRecording(subset, split, layout, flight, 1000 * (i + 1) + 100 * j + 10 * k + f,
                                                 recording_seconds(preset, split)))
    return plan


def synthesize_recordings(folder: Path, preset: DemoPreset, recordings: list, progress: bool) -> str:
    """Write the recordings of :func:`recording_plan` that are missing into ``folder``; append (subset, split,
    path) for every one."""
    from fusion_data.synth.config import SynthConfig
    from fusion_data.synth.recorder import synthesize
    from fusion_data.synth.truth import truth_path

    folder.mkdir(parents=True, exist_ok=True)
    made = 0
    plan = recording_plan(preset)
    for rec in plan:
        path = folder / f"{rec.name}.bag"
        recordings.append((rec.subset, rec.split, path))
        if path.exists() and truth_path(path).exists():
            continue
        cfg = SynthConfig(scenario=rec.subset, flight=rec.flight, seed=rec.seed, duration_s=rec.seconds,
                          image="jpeg", world={"layout": rec.layout})
        synthesize(cfg, path, overwrite=True, progress=progress)
        made += 1
    seconds = sum(rec.seconds for rec in plan)
    return f"{len(plan)} recordings ({made} written now), {seconds:g} s of flight in {folder}"


def _flights(split: str, layout_index: int) -> tuple[str, ...]:
    """The flight patterns of ``split`` in the layout at ``layout_index`` (see :func:`recording_plan`)."""
    if split == "train":
        return FLIGHT_PATTERNS
    return (FLIGHT_PATTERNS[(layout_index + (1 if split == "val" else 2)) % len(FLIGHT_PATTERNS)],)


def recording_seconds(preset: DemoPreset, split: str) -> float:
    """Length of each recording of ``split``: the preset's seconds per subset shared over layouts and flights."""
    return max(preset.seconds[split] / (len(preset.layouts) * len(_flights(split, 0))), MIN_SECONDS)


def build_demo_dataset(dataset: Path, preset: DemoPreset, recordings: list, progress: bool) -> str:
    """Build the dataset of the recordings with the preset's k, method and gamma, unless it exists."""
    from fusion_data.dataset.build import build_dataset
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.manifest import Entry
    from fusion_data.dataset.reader import Dataset
    from fusion_data.rig import load_rig

    if not (dataset / "dataset.yaml").is_file():
        entries = [Entry([p], subset, split, name=p.stem) for subset, split, p in recordings]
        cfg = BuildConfig(k=preset.k, method=preset.method, gamma=preset.gamma)
        build_dataset(entries, load_rig("bit-mid40-zed2"), cfg, dataset, overwrite=True, progress=progress)
    ds = Dataset(dataset)
    counts = {s: len(ds.select(split=s)) for s in SPLITS}
    return f"{len(ds)} samples (train {counts['train']}, val {counts['val']}, test {counts['test']}) in {dataset}"


def train_models(folder: Path, dataset: Path, preset: DemoPreset, device: str, runs: dict, progress: bool,
                 say: Callable[[str], None]) -> str:
    """Train (or finish training) one model per modality into ``folder/<modality>``; fill ``runs``."""
    jobs = [TrainJob(modality, dataset, modality, folder / modality) for modality in MODALITIES]
    runs.update({job.modality: job.run for job in jobs})
    best = train_jobs(jobs, preset, device, progress, say)
    parts = [f"{m} (done before)" if best[m] == "done" else f"{m} {best[m]}" for m in MODALITIES]
    return f"{preset.model} model, {preset.imgsz[0]}x{preset.imgsz[1]}, {preset.epochs} epochs each: " + \
        ", ".join(parts)


@dataclass(frozen=True)
class TrainJob:
    """One model to train: a name for the terminal, its dataset, modality and run folder."""

    name: str
    dataset: Path
    modality: str
    run: Path


def train_jobs(jobs: list[TrainJob], preset: DemoPreset, device: str, progress: bool,
               say: Callable[[str], None]) -> dict[str, str]:
    """Train (or finish) every job with the preset's settings; returns per job name its best val mAP-50 (%) or
    ``done`` for runs that had finished before.

    On a CPU the models train at the same time, one process each with an equal share of the cores (as many
    processes as jobs up to one more than the cores, else one per core; each holds its own sample cache): a
    small model does not keep two threads busy (nano at 320x192 on 2 cores: EXPERIMENTS.md). The first job
    that fails, Ctrl-C or SIGTERM stops the others at once; every run continues from its last.pt next time.
    The processes are spawned, so a script that calls this needs the ``if __name__ == "__main__"`` guard.
    On a GPU the jobs train one after another in this process.
    """
    from fusion_train.checkpoint import load_checkpoint
    from fusion_train.config import AugmentConfig, ModelConfig, TrainConfig
    from fusion_train.trainer import available_cpus

    from fusion_data.config import load_model, resolve_preset

    model_cfg = load_model(ModelConfig, resolve_preset("model", preset.model))
    cfg = TrainConfig(epochs=preset.epochs, batch=preset.batch, imgsz=preset.imgsz, optimizer=preset.optimizer,
                      lr=preset.lr, burn_in=1000 if preset.optimizer == "sgd" else 50,
                      schedule="step" if preset.optimizer == "sgd" else "cosine", val_every=preset.val_every,
                      augment=AugmentConfig(**preset.augment))
    todo = [j for j in jobs if not ((j.run / "last.pt").is_file()
                                    and load_checkpoint(j.run / "last.pt")["epoch"] >= cfg.epochs)]
    best = {j.name: "done" for j in jobs if j not in todo}

    def finished(job: TrainJob, summary: TrainSummary) -> None:
        value = summary.best_map50
        best[job.name] = f"{value * 100:.1f}" if value is not None else "-"
        say(f"      {job.name}: {summary.epochs} epochs in {summary.seconds:.0f} s, best val mAP-50 "
            + (f"{value * 100:.2f}" if value is not None else "-"))

    if device.startswith("cuda") or len(todo) < 2:
        for job in todo:
            finished(job, _train_one(job, model_cfg, cfg, device, progress))
        return best
    import multiprocessing
    import signal
    import threading
    from concurrent.futures import ProcessPoolExecutor, as_completed

    cpus = available_cpus()
    processes = len(todo) if len(todo) <= cpus + 1 else cpus
    threads = max(1, cpus // processes)
    say(f"      {len(todo)} models, {processes} at a time, {threads} thread{'s' * (threads > 1)} each")
    cpu_cfg = cfg.model_copy(update={"workers": 0})
    # a ProcessPoolExecutor, not a multiprocessing.Pool: a worker killed outright (out of memory) raises
    # BrokenProcessPool here instead of leaving the pool waiting for ever
    pool = ProcessPoolExecutor(processes, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_training_process, initargs=(threads,))
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _exit_on_signal) if main else None
    try:
        futures = {pool.submit(_train_one, j, model_cfg, cpu_cfg, device, False): j for j in todo}
        for future in as_completed(futures):
            finished(futures[future], future.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        for child in multiprocessing.active_children():
            child.terminate()
        raise
    finally:
        if main:
            signal.signal(signal.SIGTERM, previous)
    pool.shutdown()
    return best


def _exit_on_signal(signum: int, frame: object) -> None:
    raise SystemExit(128 + signum)


def _training_process(threads: int) -> None:
    """Set up a training process of the pool: its share of the cores; Ctrl-C is the parent's (it terminates the
    pool), and on Linux the process ends when the parent dies."""
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    import cv2
    import torch

    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def _train_one(job: TrainJob, model_cfg: ModelConfig, cfg: TrainConfig, device: str,
               progress: bool) -> TrainSummary:
    """Train one job, continuing its run from last.pt when there is one."""
    from fusion_train.trainer import train

    return train(job.dataset, job.modality, model_cfg, cfg, job.run, device=device,
                 resume=(job.run / "last.pt").is_file(), progress=progress, say=lambda _: None)


def evaluate_models(folder: Path, dataset: Path, runs: dict, device: str, results: list, progress: bool) -> str:
    """Evaluate each run's best.pt on the test split into ``folder/<modality>`` (unless done); fill ``results``."""
    from fusion_eval.evaluate import EvalSettings, evaluate
    from fusion_eval.results import read_results

    for modality, run in runs.items():
        target = folder / modality
        if (target / "results.json").is_file():
            results.append(read_results(target))
            continue
        results.append(evaluate(run / "best.pt", dataset, EvalSettings(split="test"), target, device=device,
                                progress=progress))
    return f"{len(results)} models on the test split: {folder}"


def _report(out: Path, dataset: Path, preset: DemoPreset, results: list, stages: dict, table_md: list) -> str:
    from fusion_eval.table import table, to_csv, to_latex, to_markdown

    from fusion_data.dataset.inspect import preview
    from fusion_data.dataset.reader import Dataset

    parts = table(results)
    md = to_markdown(*parts)
    table_md.append(md)
    for suffix, text in (("md", md), ("csv", to_csv(*parts)), ("tex", to_latex(*parts))):
        (out / f"table.{suffix}").write_text(text + "\n", encoding="utf-8")
    ds = Dataset(dataset)
    preview(ds, out / "preview.png")
    counts = {sub: {sp: len(ds.select(split=sp, subsets=[sub])) for sp in SPLITS} for sub in SUBSETS}
    lines = [f"# fusion demo ({preset.name})", "",
             "Table III on the synthetic world: mAP-50 (%, darknet's all-point AP) per test subset.", "", md, "",
             "The paper's Table III:", "", paper_table_markdown(), "",
             "## Settings", "",
             (f"- recordings: per subset {preset.seconds['train']:g} s train, {preset.seconds['val']:g} s val, "
              f"{preset.seconds['test']:g} s test, each recording its own seed; train flies "
              f"{', '.join(FLIGHT_PATTERNS)} in every layout ({', '.join(preset.layouts)}), val and test one of "
              "them per layout"),
             (f"- dataset: k = {preset.k} scans, {preset.method} up-sampling (gamma {preset.gamma:g}), split by "
              f"recording; samples per subset and split: {counts}"),
             (f"- models: {preset.model}, input {preset.imgsz[0]}x{preset.imgsz[1]}, {preset.epochs} epochs, batch "
              f"{preset.batch}, {preset.optimizer} lr {preset.lr:g}, validation every {preset.val_every} epochs; "
              "best checkpoint by val mAP-50 evaluated on test"),
             "", "## Time per stage", ""]
    lines += [f"- {name}: {sec:.0f} s" for name, sec in stages.items()]
    lines += ["", "## Figures", "", "![dataset preview](preview.png)", ""]
    for r in results:
        modality = r["model"]["modality"]
        lines += [f"### {modality}", "", f"![precision-recall](eval/{modality}/pr/SUM.png)", ""]
        folder = out / "eval" / modality / "examples"
        for subset in SUBSETS:  # per subset one of its best and one of its worst images (fewest, most errors)
            picks = [min(folder.glob(f"{subset}_{kind}_*.png"), default=None) for kind in ("best", "worst")]
            lines += [" ".join(f"![{e.stem}]({e.relative_to(out)})" for e in picks if e is not None)]
        lines += [""]
    (out / "README.md").write_text("\n".join(lines), encoding="utf-8")
    return f"{out / 'README.md'}, {out / 'table.md'}, preview and figures"
