"""The paper's Table III on the synthetic world: vision-only, LiDAR-only and four fused models.

Datasets are built from the same recordings with the smooth (reordered)
up-sampling and the discretized one at gamma 0.1, 0.2 and 1; vision-only and
LiDAR-only train on the smooth dataset (vision-only does not depend on the
up-sampling), one fused model on each dataset. Every model is trained the
same way and scored on the test split (recordings of their own seeds, see
``fusion_pipeline.plan.recording_plan``): rows GL, LL, CD, SUM, GL-D+SUM.

    python experiments/table3.py --out runs/table3 [--size cpu|gpu|smoke] [--seeds N] [--device auto]
                                 [--only gamma=0.1/fused,...]

With ``--seeds N`` every model trains N times, with training seeds 0 .. N-1
on the same data, and each cell is the mean and the standard deviation over
the seeds (with one seed: the value). Stages that finished are not redone
(rerun the same command after a stop; a larger N adds seeds to a finished
run; ``--only`` trains and scores some of the six models first, and a later
run without it adds the others); a folder that holds a run of another size
is refused. Prints the table next to the paper's and writes it to
OUT/table3.md.
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import sys
import time
from pathlib import Path

from fusion_eval.results import EvalResults
from fusion_eval.table import Table, table, to_markdown
from fusion_pipeline.demo import claim_folder
from fusion_pipeline.preset import DemoPreset, load_preset, train_settings
from fusion_pipeline.report import paper_table_markdown
from fusion_pipeline.stages import build, evaluate, synthesise
from fusion_train.pool import TrainJob, sigterm_raises, train_jobs
from fusion_train.trainer import resolve_device

from fusion_data.errors import FusionError, Interrupted

#: Sizes: ``cpu`` is the demo's settings with 1.7x the training flights, twice the test flights and 24 epochs;
#: on a 2-core CPU one model takes about a minute an epoch (``--only gamma=0.1/fused`` at commit 6ff3cbf), so
#: the six take about 2.5 hours. ``gpu`` is the paper's model and input.
SIZES = {
    "cpu": load_preset("default").replace(name="table3-cpu", seconds={"train": 40.0, "val": 6.0, "test": 16.0},
                                          epochs=24),
    "gpu": load_preset("full").replace(name="table3-gpu"),
    # the tests' check that the script runs: the quick demo's data, one epoch per model
    "smoke": load_preset("quick").replace(name="table3-smoke", epochs=1, val_every=1),
}
BUILDS = {"smooth": ("reordered", 0.1), "gamma=0.1": ("discretized", 0.1), "gamma=0.2": ("discretized", 0.2),
          "gamma=1": ("discretized", 1.0)}

#: The six models, DATASET/MODALITY: vision-only does not depend on the up-sampling, so rgb and xyz train on the
#: smooth dataset only.
MODELS = [f"{name}/{modality}" for name in BUILDS
          for modality in (("rgb", "xyz", "fused") if name == "smooth" else ("fused",))]

say = functools.partial(print, flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/table3"))
    parser.add_argument("--size", choices=sorted(SIZES), default="cpu")
    parser.add_argument("--seeds", type=int, default=1, help="training seeds per model (mean and std over them)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--only", default=None, help="train and score only these models, comma separated "
                        "DATASET/MODALITY (e.g. gamma=0.1/fused); a later run without it adds the others")
    args = parser.parse_args()
    if args.seeds < 1:
        raise FusionError(f"--seeds {args.seeds}: at least 1")
    only = None if args.only is None else [m.strip() for m in args.only.split(",") if m.strip()]
    unknown = [m for m in only or [] if m not in MODELS]
    if unknown or only == []:
        raise FusionError(f"--only {args.only!r}: expected some of {', '.join(MODELS)}")
    preset, device, out = SIZES[args.size], resolve_device(args.device), args.out
    claim_folder(out, preset)
    t0 = time.perf_counter()
    try:
        with sigterm_raises():
            ours = run(out, preset, device, args.seeds, only)
    except (KeyboardInterrupt, Interrupted) as err:
        raise Interrupted(f"stopped: finished stages and each model's last epoch are kept in {out}; "
                          "run the same command again to continue") from err
    text = report(preset, device, ours, time.perf_counter() - t0, args.seeds)
    (out / "table3.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


def run(out: Path, preset: DemoPreset, device: str, seeds: int = 1, only: list[str] | None = None) -> str:
    """Synthesise, build the four datasets, train the six models (those of ``only``, names of :data:`MODELS`)
    with each seed and evaluate them; our table in Markdown (mean and standard deviation over the seeds)."""
    synthesised = synthesise(out / "recordings", preset)
    say(synthesised.describe())
    datasets: dict[str, Path] = {}
    for name, (method, gamma) in BUILDS.items():
        built = build(out / "datasets" / name, preset.replace(method=method, gamma=gamma), synthesised.recordings)
        datasets[name] = built.path
        say(f"{name}: {built.describe()}")
    model_cfg, cfg = train_settings(preset)
    per_seed = []
    for seed in range(seeds):
        folder = "" if seed == 0 else f"seed{seed}"  # seed 0 where a run without --seeds put its models
        jobs = [TrainJob(f"{name} {modality} seed {seed}", datasets[name], modality,
                         out / "runs" / folder / name / modality)
                for name, modality in (m.split("/") for m in MODELS if only is None or m in only)]
        train_jobs(jobs, model_cfg, cfg.model_copy(update={"seed": seed}), device, False, say)
        results = []
        for name in BUILDS:
            runs = {j.modality: j.run for j in jobs if j.dataset == datasets[name]}
            if runs:
                results += evaluate(out / "eval" / folder / name, datasets[name], runs, device).results.values()
        per_seed.append(results)
    return to_markdown(*(seed_table(per_seed) if seeds > 1 else table(per_seed[0])))


def seed_table(per_seed: list[list[EvalResults]]) -> Table:
    """Table III over seeds: each cell the mean and the standard deviation (ddof 1) of the seeds' values."""
    tables = [table(results) for results in per_seed]
    labels, names = tables[0].labels, tables[0].names
    cells = []
    for i in range(len(names)):
        row = []
        for j in range(len(labels)):
            values = [float(t.cells[i][j]) for t in tables if t.cells[i][j] != "-"]
            if not values:
                row.append("-")
            elif len(values) == 1:
                row.append(f"{values[0]:.2f}")
            else:
                row.append(f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}")
        cells.append(row)
    return Table(labels, names, cells)


def report(preset: DemoPreset, device: str, ours: str, wall: float, seeds: int = 1) -> str:
    """table3.md: our table, the paper's, the settings and the machine."""
    over = f" (mean ± standard deviation over training seeds 0..{seeds - 1})" if seeds > 1 else ""
    return "\n".join([
        f"# Table III on the synthetic world ({preset.name})", "", f"mAP-50 (%){over}:", "", ours, "",
        "Paper (Table III):", "",
        paper_table_markdown(), "",
        (f"Settings: {preset.model} model, {preset.imgsz[0]}x{preset.imgsz[1]}, {preset.epochs} epochs, batch "
         f"{preset.batch}, {preset.optimizer} lr {preset.lr:g}; recordings per subset {preset.seconds}; "
         f"k = {preset.k}."),
        f"Machine: {platform.processor() or platform.machine()}, device {device}; wall time {wall / 60:.1f} min.", ""])


if __name__ == "__main__":  # the training processes are spawned: they import this file
    try:
        sys.exit(main())
    except Interrupted as e:  # one line, as the CLI prints its errors
        print(f"table3: error: {e}", file=sys.stderr)
        sys.exit(130)
    except FusionError as e:
        print(f"table3: error: {e}", file=sys.stderr)
        sys.exit(2)
