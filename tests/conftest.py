"""Shared fixtures: short synthetic recordings (made once per session) and the real recordings folder."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

# Under pytest-xdist each core runs a worker: torch (and what the tests start, which inherits the variable) on
# one thread each instead of every worker on every core. Set before anything imports torch.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

from fusion_data.synth.config import FORMAT_SUFFIX, SynthConfig
from fusion_data.synth.recorder import SynthSummary, synthesize

# A test run started in the background of a shell without job control inherits SIGINT ignored, and Python then
# never raises KeyboardInterrupt: the Ctrl-C tests would test nothing. Catching it again here also gives the
# processes the tests start the default disposition (an exec keeps an ignored signal ignored, not a caught one).
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = ROOT.parent / "shared" / "data" / "real"


@pytest.fixture(scope="session")
def real_data() -> Path:
    """``../shared/data/real`` beside the checkout; tests using it skip when it is absent."""
    if not REAL_DATA.is_dir():
        pytest.skip("real recordings (../shared/data/real) are not available")
    return REAL_DATA


class RecordingFactory:
    """Writes each distinct synthetic recording once per test session."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.cache: dict[str, SynthSummary] = {}

    def __call__(self, **options: object) -> SynthSummary:
        cfg = SynthConfig(**{"duration_s": 1.5, **options})
        key = cfg.model_dump_json()
        if key not in self.cache:
            out = self.folder / f"rec{len(self.cache)}{FORMAT_SUFFIX[cfg.format]}"
            self.cache[key] = synthesize(cfg, out)
        return self.cache[key]


@pytest.fixture(scope="session")
def recording(tmp_path_factory: pytest.TempPathFactory) -> RecordingFactory:
    """``recording(format="mcap", scenario="LL", ...)`` -> SynthSummary of a 1.5 s recording (cached)."""
    return RecordingFactory(tmp_path_factory.mktemp("recordings"))


@pytest.fixture(scope="session")
def quick_recordings(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick demo's recordings, as its first stage writes them (``fusion_pipeline.stages.synthesise``), once
    per session: the demo and experiment tests that start from them link them into their own folders
    (``shared_files.link_recordings``) instead of writing the same 24 recordings again."""
    from fusion_pipeline.preset import load_preset
    from fusion_pipeline.stages import synthesise

    folder = tmp_path_factory.mktemp("quick-recordings")
    synthesise(folder, load_preset("quick"))
    return folder


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory: pytest.TempPathFactory, recording: RecordingFactory) -> Path:
    """A dataset of two synthetic flights: GL (3 s) as train, LL (1.5 s) as val; truth labels, k = 10."""
    from fusion_data.dataset.build import build_dataset
    from fusion_data.dataset.config import BuildConfig
    from fusion_data.dataset.manifest import Entry
    from fusion_data.rig import load_rig

    gl = recording(duration_s=3.0, seed=1)
    ll = recording(scenario="LL", seed=2)
    out = tmp_path_factory.mktemp("datasets") / "small"
    build_dataset([Entry([gl.path], "GL", "train", name="gl"), Entry([ll.path], "LL", "val", name="ll")],
                  load_rig("bit-mid40-zed2"), BuildConfig(k=10), out)
    return out


@pytest.fixture(scope="session")
def eight_samples(tmp_path_factory: pytest.TempPathFactory, small_dataset: Path) -> Path:
    """Eight training samples of the small dataset (every third, at least six with a target), no val split."""
    import csv
    import shutil

    out = tmp_path_factory.mktemp("datasets") / "eight"
    shutil.copytree(small_dataset, out)
    with open(out / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    keep = [r for r in rows if r["split"] == "train"][::3][:8]
    with open(out / "samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, list(rows[0]))
        w.writeheader()
        w.writerows(keep)
    return out


@pytest.fixture(scope="session")
def overfit_run(tmp_path_factory: pytest.TempPathFactory, eight_samples: Path) -> tuple[Path, float]:
    """A nano fused model trained to overfit the eight samples; its run folder and the CPU seconds it took."""
    import time

    from fusion_train.config import AugmentConfig, ModelConfig, TrainConfig
    from fusion_train.trainer import train

    cfg = TrainConfig(epochs=40, batch=4, imgsz=(256, 160), optimizer="adam", lr=0.005, burn_in=0,
                      schedule="cosine", weight_decay=0,
                      augment=AugmentConfig(hflip=0, scale=0, translate=0, hue=0, saturation=1, exposure=1))
    run = tmp_path_factory.mktemp("runs") / "overfit"
    t0 = time.process_time()
    train(eight_samples, "fused", ModelConfig(name="nano", width=0.125, depth=0.1), cfg, run, say=lambda _: None)
    return run, time.process_time() - t0
