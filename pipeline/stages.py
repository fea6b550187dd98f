"""The stages of the chain to Table III: synthesise, build, train, evaluate; each returns what it made.

A stage whose output is complete is not redone (a recording with its truth
file, a dataset with its dataset.yaml, a finished run, an evaluation with its
results.json), so a stopped demo or experiment continues where it stopped.
Every result says in one line what the stage made (:meth:`describe`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fusion_pipeline.plan import PlannedRecording, recording_plan
from fusion_pipeline.preset import DemoPreset, train_settings
from fusion_pipeline.table4 import Table4Row
from fusion_train.config import Modality
from fusion_train.pool import JobResult, Say, TrainJob, train_jobs

from fusion_data.dataset.format import SPLITS
from fusion_data.errors import StateError
from fusion_data.ingest.recording import recording_name

if TYPE_CHECKING:
    from fusion_eval.results import EvalResults

    from fusion_data.synth.config import SynthConfig

#: The models of a demo: fused, vision-only and LiDAR-only (``fusion_train.config.Modality``).
MODALITIES: tuple[Modality, ...] = ("rgb", "xyz", "fused")


@dataclass(frozen=True)
class Recording:
    """A planned recording and the file it is in."""

    planned: PlannedRecording
    path: Path


@dataclass(frozen=True)
class Synthesised:
    """The recordings of a plan, and how many of them this run wrote."""

    folder: Path
    recordings: tuple[Recording, ...]
    written: int

    def describe(self) -> str:
        seconds = sum(r.planned.seconds for r in self.recordings)
        return (f"{len(self.recordings)} recordings ({self.written} written now), {seconds:g} s of flight in "
                f"{self.folder}")


@dataclass(frozen=True)
class Built:
    """A dataset and its sample count per split."""

    path: Path
    samples: dict[str, int]

    def describe(self) -> str:
        per_split = ", ".join(f"{s} {self.samples[s]}" for s in SPLITS)
        return f"{sum(self.samples.values())} samples ({per_split}) in {self.path}"


@dataclass(frozen=True)
class Trained:
    """One run folder per modality and how each job ended."""

    preset: DemoPreset
    runs: dict[Modality, Path]
    jobs: tuple[JobResult, ...]

    def describe(self) -> str:
        p = self.preset
        parts = [f"{r.job.name} (done before)" if r.summary is None else f"{r.job.name} {r.best}" for r in self.jobs]
        return f"{p.model} model, {p.imgsz[0]}x{p.imgsz[1]}, {p.epochs} epochs each: " + ", ".join(parts)


@dataclass(frozen=True)
class Evaluated:
    """The results of every model on the test split, by modality."""

    folder: Path
    results: dict[Modality, EvalResults]

    def describe(self) -> str:
        return f"{len(self.results)} models on the test split: {self.folder}"


@dataclass(frozen=True)
class Tracked:
    """Table IV: the fused model's target positions on the four flights."""

    folder: Path
    rows: tuple[Table4Row, ...]

    def describe(self) -> str:
        cells = ", ".join(f"{r.flight} {r.cells()[2]}" for r in self.rows)
        return f"vEKF RMSE x / y / z (m): {cells}"


def track(folder: Path, model: Path, preset: DemoPreset, progress: bool = False) -> Tracked:
    """Table IV of ``model`` on flights of the preset's length, with the paper's static-target vEKF."""
    from fusion_pipeline.preset import SEED_STRIDE
    from fusion_pipeline.table4 import TABLE4_SEED, table4

    rows = table4(model, folder, preset.track_seconds, TABLE4_SEED + SEED_STRIDE * preset.seed, ("static",),
                  progress)
    return Tracked(folder, tuple(rows))


def synthesise(folder: Path, preset: DemoPreset, progress: bool = False) -> Synthesised:
    """Write the recordings of :func:`~fusion_pipeline.plan.recording_plan` that are missing into ``folder``,
    one per core at a time."""
    from fusion_data.dataset.sidecar import truth_path
    from fusion_data.synth.batch import synthesize_many

    folder.mkdir(parents=True, exist_ok=True)
    recordings = [Recording(planned, folder / f"{planned.name}.bag") for planned in recording_plan(preset)]
    missing = [r for r in recordings if not (r.path.exists() and truth_path(r.path).exists())]
    for r in recordings:
        if r not in missing:
            _check_planned(r)
    synthesize_many([(_synth_config(r.planned), r.path) for r in missing], progress)
    return Synthesised(folder, tuple(recordings), len(missing))


#: What a recording's sidecar must agree on with the plan to be reused: a folder of another plan or world holds
#: recordings of the same names that fly something else.
_PLANNED_KEYS = ("scenario", "flight", "seed", "duration_s", "layout")


def _check_planned(recording: Recording) -> None:
    """Raise StateError when the recording on disk was written for another plan than ``recording.planned``."""
    from fusion_data.dataset.sidecar import load_truth, truth_path

    def planned(config: dict) -> dict:
        return {**config, "layout": config.get("world", {}).get("layout")}

    written = planned(load_truth(truth_path(recording.path)).get("config", {}))
    wanted = planned(_synth_config(recording.planned).model_dump(mode="json"))
    for key in _PLANNED_KEYS:
        if written.get(key) != wanted[key]:
            raise StateError(f"{recording.path}: written for another plan ({key} {written.get(key)}, this plan's "
                             f"{wanted[key]}); choose another folder")


def _synth_config(planned: PlannedRecording) -> SynthConfig:
    from fusion_data.synth.config import SynthConfig

    return SynthConfig(scenario=planned.subset, flight=planned.flight, seed=planned.seed, duration_s=planned.seconds,
                       image="jpeg", world={"layout": planned.layout})


def build(dataset: Path, preset: DemoPreset, recordings: Sequence[Recording], progress: bool = False) -> Built:
    """Build the dataset of ``recordings`` (split by recording) with the preset's k, method and gamma, unless it
    exists."""
    from fusion_data.dataset.build import build_dataset
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.manifest import Entry
    from fusion_data.dataset.reader import Dataset
    from fusion_data.processes import usable_cpus
    from fusion_data.rig import load_rig

    if not (dataset / "dataset.yaml").is_file():
        entries = [Entry([r.path], r.planned.subset, r.planned.split, name=recording_name(r.path)) for r in recordings]
        cfg = BuildConfig(k=preset.k, method=preset.method, gamma=preset.gamma)
        build_dataset(entries, load_rig("bit-mid40-zed2"), cfg, dataset, overwrite=True, workers=usable_cpus(),
                      progress=progress)
    ds = Dataset(dataset)
    return Built(dataset, {s: len(ds.select(split=s)) for s in SPLITS})


def train(folder: Path, dataset: Path, preset: DemoPreset, device: str, progress: bool = False,
          say: Say = print) -> Trained:
    """Train (or finish training) one model per modality into ``folder/<modality>``."""
    jobs = [TrainJob(modality, dataset, modality, folder / modality) for modality in MODALITIES]
    results = train_jobs(jobs, *train_settings(preset), device, progress, say)
    return Trained(preset, {job.modality: job.run for job in jobs}, tuple(results))


def evaluate(folder: Path, dataset: Path, runs: Mapping[Modality, Path], device: str,
             progress: bool = False) -> Evaluated:
    """Evaluate each run's best.pt on the test split into ``folder/<modality>``, unless done before."""
    from fusion_eval.evaluate import EvalSettings
    from fusion_eval.evaluate import evaluate as evaluate_model
    from fusion_eval.results import read_results

    results = {}
    for modality, run in runs.items():
        target = folder / modality
        if (target / "results.json").is_file():
            results[modality] = read_results(target)
        else:
            results[modality] = evaluate_model(run / "best.pt", dataset, EvalSettings(split="test"), target,
                                               device=device, progress=progress)
    return Evaluated(folder, results)
