"""``fusion demo``: from nothing to the paper's Table III on the synthetic world, in one command.

Stages, each a line on the terminal with its time:

1. synthesise recordings of GL, LL, CD and GL-D in each scene layout of the
   preset, separate ones for train, val and test (``fusion_pipeline.plan``);
2. build the RGBXYZ dataset (split by recording);
3. train the fused, vision-only and LiDAR-only models the same way (on a CPU
   in parallel processes, ``fusion_train.pool``);
4. evaluate the three on the test split: Table III;
5. track the target with the fused model on four flights like the paper's
   (``fusion detect``: Algorithm 1 and the vEKF): Table IV;
6. write the report folder: README.md with the tables and every setting,
   precision-recall curves, the dataset's preview mosaic, example detections,
   the Table IV flights' plots.

A stage whose output is complete is not redone, so a stopped demo continues
where it stopped; Ctrl-C or SIGTERM raises Interrupted saying what was kept.
Sizes are the presets of configs/demo (``fusion_pipeline.preset``): ``quick``
is the smoke path (shows that the chain works, not accuracy); ``default``
finishes in about 14 minutes on a 2-core CPU with AVX-512 BF16 with the nano
model at 416x256; ``full`` is the paper's setting (the full model at 512x512, for a GPU).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import ParamSpec, Protocol, TypeVar

from fusion_pipeline.preset import DemoPreset, trains_mixed
from fusion_pipeline.report import write_report
from fusion_pipeline.stages import build, evaluate, synthesise, track, train
from fusion_train.pool import Say, sigterm_raises
from pydantic import ValidationError

from fusion_data.errors import Interrupted, StateError
from fusion_data.files import atomic_write, check_out_dir, fs_error


@dataclass(frozen=True)
class Stage:
    """A stage of the demo: its short name, its line on the terminal, and what a stop in it keeps."""

    key: str
    title: str
    kept: str


SYNTHESISE = Stage("synthesise", "synthesise recordings", "the finished recordings are kept")
BUILD = Stage("build", "build the dataset", "the recordings are kept")
TRAIN = Stage("train", "train fused, vision-only and LiDAR-only models",
              "finished stages and each model's last epoch are kept")
EVALUATE = Stage("evaluate", "evaluate on the test split", "finished stages and each finished evaluation are kept")
TRACK = Stage("track", "track the target with the fused model (Table IV)",
              "finished stages and each finished flight are kept")
REPORT = Stage("report", "write the report", "finished stages are kept")
STAGES = (SYNTHESISE, BUILD, TRAIN, EVALUATE, TRACK, REPORT)


@dataclass
class DemoSummary:
    """Where the report went, the table, and the time of each stage."""

    out: Path
    table_markdown: str
    stage_seconds: dict[str, float]
    total_seconds: float


class _Describes(Protocol):
    def describe(self) -> str: ...


P = ParamSpec("P")
R = TypeVar("R", bound=_Describes)


@dataclass
class StageClock:
    """Runs the stages in turn: says each one's number and title, then what it made and its time."""

    out: Path
    say: Say
    seconds: dict[str, float] = field(default_factory=dict)
    current: Stage = SYNTHESISE

    def run(self, stage: Stage, fn: Callable[P, R], *args: P.args, **kwargs: P.kwargs) -> R:
        """``fn(*args, **kwargs)`` as ``stage``; returns its result."""
        self.current = stage
        t = time.perf_counter()
        self.say(f"[{STAGES.index(stage) + 1}/{len(STAGES)}] {stage.title} ...")
        result = fn(*args, **kwargs)
        self.seconds[stage.title] = time.perf_counter() - t
        self.say(f"      {result.describe()} ({self.seconds[stage.title]:.0f} s)")
        return result

    def stopped(self) -> Interrupted:
        """The error of a demo stopped in the current stage."""
        stage = self.current
        return Interrupted(f"stopped in stage {STAGES.index(stage) + 1} ({stage.key}): {stage.kept} in {self.out}; "
                           "run the same command again to continue")


def run_demo(out: str | Path, preset: DemoPreset, device: str = "cpu", progress: bool = False,
             say: Say = print) -> DemoSummary:
    """Run every stage (see the module docstring) into ``out``.

    Raises:
        StateError: ``out`` holds a demo of another preset.
        Interrupted: Ctrl-C or SIGTERM; what is done is kept for the next run.
    """
    out = Path(out)
    claim_folder(out, preset)
    clock = StageClock(out, say)
    t_all = time.perf_counter()
    try:
        with sigterm_raises():
            synthesised = clock.run(SYNTHESISE, synthesise, out / "recordings", preset, progress)
            built = clock.run(BUILD, build, out / "dataset", preset, synthesised.recordings, progress)
            trained = clock.run(TRAIN, train, out / "runs", built.path, preset, device, progress, say)
            evaluated = clock.run(EVALUATE, evaluate, out / "eval", built.path, trained.runs, device, progress)
            tracked = clock.run(TRACK, track, out / "table4", trained.runs["fused"] / "best.pt", preset, progress)
            report = clock.run(REPORT, write_report, out, built.path, preset, evaluated.results, dict(clock.seconds),
                               tracked)
    except (KeyboardInterrupt, Interrupted) as err:
        raise clock.stopped() from err
    return DemoSummary(out, report.table_markdown, clock.seconds, time.perf_counter() - t_all)


def banner(preset: DemoPreset, device: str, out: Path) -> str:
    """The line a demo starts with: its preset, model, input, epochs, device (with bf16 where its training runs in
    it: ``amp: native`` decides by the CPU) and folder."""
    return (f"fusion demo ({preset.name}, seed {preset.seed}): {preset.model} model, "
            f"{preset.imgsz[0]}x{preset.imgsz[1]}, {preset.epochs} epochs, {device}"
            f"{' bf16' if device == 'cpu' and trains_mixed(preset, device) else ''}; report in {out}")


def claim_folder(out: Path, preset: DemoPreset) -> None:
    """Create ``out`` for a run of ``preset`` (noted in out/demo.json), refusing a folder that holds a run of
    another preset."""
    check_out_dir(out)
    marker = out / "demo.json"
    wanted = preset.model_dump(mode="json")
    if marker.is_file():
        old = _read_marker(marker)
        if not _same_preset(old.get("preset"), preset):
            theirs = old.get("preset", {})
            raise StateError(f"{out}: holds a demo of another size or seed ({theirs.get('name')}, seed "
                             f"{theirs.get('seed', 0)}); choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(marker, json.dumps({"preset": wanted}, indent=1))
    except OSError as err:
        raise fs_error(marker, err) from err


def _same_preset(recorded: object, preset: DemoPreset) -> bool:
    """Whether a marker's preset is ``preset``, a field it lacks (written before the field existed) taking
    its default."""
    try:
        return DemoPreset.model_validate(recorded) == preset
    except ValidationError:
        return False


def _read_marker(marker: Path) -> dict:
    """The content of a run folder's demo.json."""
    try:
        data = json.loads(marker.read_text(encoding="utf-8"))
    except OSError as err:
        raise fs_error(marker, err, "cannot read") from err
    except ValueError as err:
        raise StateError(f"{marker}: not a demo marker (invalid JSON: {err}); choose another --out") from err
    if not isinstance(data, dict) or not isinstance(data.get("preset", {}), dict):
        raise StateError(f"{marker}: not a demo marker (expected a mapping with a preset); choose another --out")
    return data
