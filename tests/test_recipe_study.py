"""experiments/recipe_study.py: which recordings and dataset a variant trains on (stages stubbed)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from experiment_scripts import load_script


def _recipe_study():
    return load_script("recipe_study")


def test_a_variant_flying_other_training_flights_than_the_demo_synthesises_them_beside_the_worlds(tmp_path: Path,
                                                                                 monkeypatch) -> None:
    study = _recipe_study()
    synthesised, built, trained = [], [], []

    def synthesise(folder, preset):
        synthesised.append((folder, preset.seed, preset.train_flights, preset.seconds["train"]))
        return SimpleNamespace(recordings=())

    def train_jobs(jobs, model_cfg, cfg, *rest):
        trained.append((cfg.seed, cfg.epochs, [j.dataset for j in jobs]))
        return [SimpleNamespace(job=j) for j in jobs]

    monkeypatch.setattr(study, "synthesise", synthesise)
    monkeypatch.setattr(study, "build", lambda folder, preset, recordings: (built.append(folder),
                                                                            SimpleNamespace(path=folder))[1])
    monkeypatch.setattr(study, "train_jobs", train_jobs)
    monkeypatch.setattr(study, "evaluate", lambda folder, dataset, runs, device: SimpleNamespace(
        results={m: SimpleNamespace(rows={}) for m in runs}))
    world = tmp_path / "demo" / "recordings"
    variant = "k40-range-416x256-bf16-giou-tf2"
    study.run_variant(tmp_path / "out", world, 3, variant, 1, ["fused"], "cpu")
    study.run_variant(tmp_path / "out", world, 3, "k40-range-416x256-bf16-giou", 1, ["fused"], "cpu")
    # the default demo flies one 1.7 s training flight per pattern and layout: its world's recordings serve the
    # variants that fly it; one that flies two 1.15 s flights gets recordings of its own
    assert synthesised == [(tmp_path / "out" / "recordings-2x36.8s", 3, 2, 36.8), (world, 3, 1, 27.2)]
    assert built == [tmp_path / "out" / "datasets" / "k40-2x36.8s", tmp_path / "out" / "datasets" / "k40"]
    assert [(seed, epochs) for seed, epochs, _ in trained] == [(1, 15), (1, 16)]
    rows = (tmp_path / "out" / "study.csv").read_text().splitlines()
    assert [r.split(",")[:4] for r in rows[1:]] == [[variant, "40", "1", "fused"],
                                                    ["k40-range-416x256-bf16-giou", "40", "1", "fused"]]
    # a finished (variant, seed, model) is not trained again
    study.run_variant(tmp_path / "out", world, 3, variant, 1, ["fused"], "cpu")
    assert len(trained) == 2
