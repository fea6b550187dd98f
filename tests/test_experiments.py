"""experiments/table3.py end to end at its smoke size: four builds, six models, the paper's table beside ours."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "table3.py"


@pytest.mark.slow
def test_table3_script_trains_six_models_and_writes_both_tables(tmp_path: Path) -> None:
    out = tmp_path / "table3"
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
    # a second training seed adds six models and makes every cell a mean and a standard deviation
    seeds = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", "smoke", "--device", "cpu",
                            "--seeds", "2"], capture_output=True, text=True, check=False, timeout=600)
    assert seeds.returncode == 0, seeds.stderr[-3000:]
    assert seeds.stdout.count("epochs in") == 6 and (out / "eval" / "seed1" / "smooth" / "xyz").is_dir()
    two = (out / "table3.md").read_text().split("Paper (Table III):")[0]
    assert "over training seeds 0..1" in two and "| SUM | " in two
    sum_row = next(line for line in two.splitlines() if line.startswith("| SUM |"))
    assert all(" ± " in cell or cell.strip() == "-" for cell in sum_row.split("|")[2:-1])
    # another size into the same folder is refused before anything is written
    other = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), "--size", "cpu", "--device", "cpu"],
                           capture_output=True, text=True, check=False, timeout=600)
    assert other.returncode == 2 and "another size" in other.stderr and other.stderr.count("\n") == 1
