"""experiments/table3.py end to end at its smoke size: four builds, six models, the paper's table beside ours."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from experiment_scripts import EXPERIMENTS, load_script
from shared_files import link_recordings

SCRIPT = EXPERIMENTS / "table3.py"


@pytest.mark.slow
def test_table3_script_trains_six_models_and_writes_both_tables(tmp_path: Path, quick_recordings: Path) -> None:
    out = tmp_path / "table3"
    link_recordings(quick_recordings, out / "recordings")  # the smoke size flies the quick demo's plan
    r = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", "smoke", "--device", "cpu"],
                       capture_output=True, text=True, check=False, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    text = (out / "table3.md").read_text()
    ours, paper = text.split("Paper (Table III):")
    lines = ours.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("| test subset"))
    assert lines[start] == ("| test subset | vision-only | LiDAR-only | fused (smooth) | fused (gamma=0.1) | "
                            "fused (gamma=0.2) | fused (gamma=1) |")
    rows = [line.split("|")[1].strip() for line in lines[start + 2:start + 7]]
    assert rows == ["GL", "LL", "CD", "SUM", "GL-D+SUM"]
    assert "| CD | 39.61 | 99.00 | 99.86 |" in paper
    for name in ("smooth", "gamma=0.1", "gamma=0.2", "gamma=1"):
        assert (out / "eval" / name / "fused" / "results.json").is_file()
    assert sorted(p.name for p in (out / "eval" / "smooth").iterdir()) == ["fused", "rgb", "xyz"]
    # a finished experiment is not redone: the second run trains nothing
    again = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", "smoke", "--device", "cpu"],
                           capture_output=True, text=True, check=False, timeout=600)
    assert again.returncode == 0 and "epochs in" not in again.stdout
    # another size into the same folder is refused before anything is written
    other = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", "cpu", "--device", "cpu"],
                           capture_output=True, text=True, check=False, timeout=600)
    assert other.returncode == 2 and "another size" in other.stderr and other.stderr.count("\n") == 1


def _table3():
    return load_script("table3")


def _stub_stages(table3, monkeypatch) -> None:
    """Synthesis and builds that do nothing: each build's dataset is its folder."""
    from types import SimpleNamespace

    monkeypatch.setattr(table3, "synthesise", lambda folder, preset: SimpleNamespace(recordings=(),
                                                                                       describe=lambda: ""))
    monkeypatch.setattr(table3, "build", lambda folder, preset, recordings: SimpleNamespace(
        path=folder, describe=lambda: ""))


def test_seeds_train_every_model_per_seed_in_its_own_folders_and_average_the_cells(tmp_path: Path,
                                                                                  monkeypatch) -> None:
    from types import SimpleNamespace

    from fusion_eval.table import Table

    table3 = _table3()
    trained, scored = [], []
    _stub_stages(table3, monkeypatch)
    monkeypatch.setattr(table3, "train_jobs", lambda jobs, model_cfg, cfg, *rest: trained.append(
        (cfg.seed, sorted(str(j.run.relative_to(tmp_path)) for j in jobs))))

    def evaluate(folder, dataset, runs, device):
        scored.append(str(folder.relative_to(tmp_path)))
        return SimpleNamespace(results={m: (len(scored), m) for m in runs})

    monkeypatch.setattr(table3, "evaluate", evaluate)
    # a stand-in table: one column per model, the value of seed s is 10 * (s + 1) (seed 0's four evaluations
    # come first), "-" in the GL-D+SUM row
    monkeypatch.setattr(table3, "table", lambda results: Table(
        [m for _, m in results], ["SUM", "GL-D+SUM"],
        [[f"{10.0 * (1 + (results[0][0] - 1) // 4):.2f}"] * len(results), ["-"] * len(results)]))
    text = table3.run(tmp_path, table3.SIZES["smoke"], "cpu", seeds=3)
    assert [seed for seed, _ in trained] == [0, 1, 2]
    assert "runs/smooth/xyz" in trained[0][1] and "runs/seed2/gamma=1/fused" in trained[2][1]
    assert all(len(runs) == 6 for _, runs in trained)
    assert scored[:4] == ["eval/smooth", "eval/gamma=0.1", "eval/gamma=0.2", "eval/gamma=1"]
    assert scored[4] == "eval/seed1/smooth"
    assert "| SUM | 20.00 ± 10.00 |" in text and "| GL-D+SUM | - |" in text


def test_only_trains_and_scores_the_models_it_names(tmp_path: Path, monkeypatch) -> None:
    from types import SimpleNamespace

    from fusion_eval.table import Table

    table3 = _table3()
    trained, scored = [], []
    _stub_stages(table3, monkeypatch)
    monkeypatch.setattr(table3, "train_jobs", lambda jobs, *rest: trained.extend(
        str(j.run.relative_to(tmp_path)) for j in jobs))
    monkeypatch.setattr(table3, "evaluate", lambda folder, dataset, runs, device: (
        scored.append((str(folder.relative_to(tmp_path)), sorted(runs))), SimpleNamespace(results={}))[1])
    monkeypatch.setattr(table3, "table", lambda results: Table([], [], []))
    table3.run(tmp_path, table3.SIZES["smoke"], "cpu", only=["gamma=0.1/fused", "smooth/xyz"])
    assert trained == ["runs/smooth/xyz", "runs/gamma=0.1/fused"]
    assert scored == [("eval/smooth", ["xyz"]), ("eval/gamma=0.1", ["fused"])]
    assert table3.MODELS == ["smooth/rgb", "smooth/xyz", "smooth/fused", "gamma=0.1/fused", "gamma=0.2/fused",
                             "gamma=1/fused"]
    bad = subprocess.run([sys.executable, str(SCRIPT), "--out", str(tmp_path / "t"), "--only", "gamma=0.3/fused"],
                         capture_output=True, text=True, check=False, timeout=600)
    assert bad.returncode == 2 and "gamma=0.3/fused" in bad.stderr and bad.stderr.count("\n") == 1
    assert not (tmp_path / "t").exists()
