"""fusion demo --quick from nothing to Table III, its report, continuing a finished or stopped demo, and the
folder and stage bookkeeping of run_demo."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from shared_files import link_recordings
from fusion_pipeline import demo
from fusion_pipeline.preset import load_preset

from fusion_data.errors import Interrupted, StateError


def _demo(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", "demo", *args], capture_output=True, text=True,
                          check=False, timeout=600)


def _processes_with(marker: str) -> list[int]:
    """PIDs of the live processes whose environment holds ``marker`` (Linux /proc)."""
    pids = []
    for environ in Path("/proc").glob("[0-9]*/environ"):
        try:
            if marker.encode() in environ.read_bytes():
                pids.append(int(environ.parent.name))
        except OSError:
            continue
    return pids


#: run_demo as a program that prints an Interrupted on one line and exits 130, as the CLI does.
RUN_QUICK_DEMO = """
import sys
from fusion_data.errors import Interrupted
from fusion_pipeline.demo import run_demo
from fusion_pipeline.preset import load_preset
try:
    run_demo(sys.argv[1], load_preset("quick"), "cpu", say=lambda line: print(line, flush=True))
except Interrupted as err:
    print(f"error: {err}", file=sys.stderr)
    sys.exit(130)
"""


@pytest.mark.slow
def test_quick_demo_stopped_in_training_leaves_no_process_and_continues_to_table_iii(tmp_path: Path,
                                                                                    quick_recordings: Path) -> None:
    """One quick demo for the whole chain: SIGTERM while the models train, then the same command finishes.

    It starts from the quick demo's recordings, written by the demo's own first stage in a fixture."""
    import os
    import signal
    import uuid

    out, marker = tmp_path / "demo", f"FUSION_TEST_{uuid.uuid4().hex}"
    link_recordings(quick_recordings, out / "recordings")
    proc_fs = Path("/proc/self/environ").exists()  # finding the training processes needs Linux /proc
    proc = subprocess.Popen([sys.executable, "-c", RUN_QUICK_DEMO, str(out)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, marker: "1"})
    assert proc.stdout is not None and proc.stderr is not None
    for line in proc.stdout:
        if "at a time" in line:
            break
    time.sleep(3)  # the training processes are up
    assert not proc_fs or len(_processes_with(marker)) >= 2
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 130
    assert proc.stderr.read() == (f"error: stopped in stage 3 (train): finished stages and each model's last "
                                  f"epoch are kept in {out}; run the same command again to continue\n")
    deadline = time.time() + 10
    while proc_fs and _processes_with(marker) and time.time() < deadline:
        time.sleep(0.2)
    assert not proc_fs or not _processes_with(marker), "training processes outlived the demo"
    r = _demo("--quick", "--out", str(out), "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(0 written now)" in r.stdout  # the recordings of the stopped run were kept
    _check_quick_demo(out, r)


def _check_quick_demo(out: Path, r: subprocess.CompletedProcess) -> None:
    """The stages, the printed table, the report folder and the per-model results of a finished quick demo;
    a second run redoes nothing and a demo of another size into the folder is refused."""
    for n, stage in enumerate(("synthesise", "build", "train", "evaluate", "track the target", "write the report"),
                              1):
        assert f"[{n}/6] {stage}" in r.stdout
    table = r.stdout.split("Table III (mAP-50, %):")[1].strip().splitlines()
    assert table[0] == "| test subset | vision-only | LiDAR-only | fused (gamma=0.1) |"
    assert [line.split("|")[1].strip() for line in table[2:7]] == ["GL", "LL", "CD", "SUM", "GL-D+SUM"]
    assert "total" in r.stdout
    readme = (out / "README.md").read_text()
    assert "| GL-D+SUM |" in readme and "## Settings" in readme and "## Time per stage" in readme
    assert ("- loss (over the reference's): the reference's; mixed precision: amp auto; memory layout: contiguous"
            in readme)
    assert (out / "preview.png").is_file() and (out / "table.tex").is_file()
    assert all(f"(eval/fused/examples/{s}_best_" in readme for s in ("GL", "LL", "CD", "GL-D"))
    assert "## Table IV" in readme and all(f"(table4/{f}.png)" in readme for f in ("LF-GL", "SF-LL", "CF-GL", "CF-CD"))
    for flight in ("LF-GL", "SF-LL", "CF-GL", "CF-CD"):
        summary = json.loads((out / "table4" / f"{flight}-static" / "summary.json").read_text())
        assert summary["frames"] >= 12
    for modality in ("rgb", "xyz", "fused"):
        results = json.loads((out / "eval" / modality / "results.json").read_text())
        assert results["model"]["modality"] == modality and results["dataset"]["split"] == "test"
        assert set(results["counts"]) == {"GL", "LL", "CD", "GL-D"}
        assert (out / "eval" / modality / "pr" / "GL-D+SUM.png").is_file()
    again = _demo("--quick", "--out", str(out), "--device", "cpu")
    assert again.returncode == 0 and "(0 written now)" in again.stdout and "done before" in again.stdout
    other = _demo("--out", str(out), "--device", "cpu")
    assert other.returncode == 2 and "another size" in other.stderr and other.stderr.count("\n") == 1


@dataclass(frozen=True)
class _Made:
    """A stand-in stage result."""

    path: Path = Path("somewhere")
    recordings: tuple = ()
    runs: dict | None = None

    def describe(self) -> str:
        return "made it"


def test_a_stop_in_a_stage_says_what_was_kept_and_how_to_continue(tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    def stopped(*args: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(demo, "synthesise", lambda *args: _Made())
    monkeypatch.setattr(demo, "build", lambda *args: _Made())
    monkeypatch.setattr(demo, "train", stopped)
    lines: list[str] = []
    with pytest.raises(Interrupted) as caught:
        demo.run_demo(tmp_path / "out", load_preset("quick"), say=lines.append)
    assert str(caught.value) == (f"stopped in stage 3 (train): finished stages and each model's last epoch are "
                                 f"kept in {tmp_path / 'out'}; run the same command again to continue")
    assert isinstance(caught.value.__cause__, KeyboardInterrupt)
    assert lines == ["[1/6] synthesise recordings ...", "      made it (0 s)", "[2/6] build the dataset ...",
                     "      made it (0 s)", "[3/6] train fused, vision-only and LiDAR-only models ..."]


def test_claim_folder_notes_the_preset_and_refuses_another(tmp_path: Path) -> None:
    out = tmp_path / "run"
    quick = load_preset("quick")
    demo.claim_folder(out, quick)
    assert json.loads((out / "demo.json").read_text()) == {"preset": quick.model_dump(mode="json")}
    demo.claim_folder(out, quick)  # the same preset again: the run continues
    with pytest.raises(StateError, match=r"run: holds a demo of another size or seed \(quick, seed 0\); "
                                         r"choose another --out"):
        demo.claim_folder(out, quick.replace(epochs=4))
    with pytest.raises(StateError, match=r"another size or seed"):
        demo.claim_folder(out, quick.replace(seed=1))


def test_claim_folder_accepts_a_marker_written_before_the_seed_existed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    quick = load_preset("quick")
    older = {k: v for k, v in quick.model_dump(mode="json").items() if k != "seed"}
    (out / "demo.json").write_text(json.dumps({"preset": older}))
    demo.claim_folder(out, quick)  # seed 0 is what that run drew
    with pytest.raises(StateError, match=r"another size or seed"):
        demo.claim_folder(out, quick.replace(seed=2))


def test_claim_folder_refuses_a_broken_marker_and_a_file_as_the_folder(tmp_path: Path) -> None:
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "demo.json").write_text("{not json")
    with pytest.raises(StateError, match=r"demo\.json: not a demo marker \(invalid JSON"):
        demo.claim_folder(tmp_path / "run", load_preset("quick"))
    (tmp_path / "file").write_text("")
    with pytest.raises(StateError, match="is an existing file, not a folder"):
        demo.claim_folder(tmp_path / "file", load_preset("quick"))


def test_banner_names_preset_model_input_epochs_device_and_folder() -> None:
    line = demo.banner(load_preset("quick"), "cpu", Path("runs/x"))
    assert line == "fusion demo (quick, seed 0): nano model, 128x96, 2 epochs, cpu; report in runs/x"


@pytest.mark.parametrize("bf16_cpu", [True, False])
def test_banner_says_bf16_where_amp_native_finds_it_in_the_cpu(monkeypatch, bf16_cpu: bool) -> None:
    from fusion_train import devices

    monkeypatch.setattr(devices, "cpu_has_bf16", lambda: bf16_cpu)
    line = demo.banner(load_preset("default"), "cpu", Path("runs/x"))
    assert line == ("fusion demo (default, seed 0): nano model, 416x256, 16 epochs, cpu"
                    + (" bf16" if bf16_cpu else "") + "; report in runs/x")
    assert "bf16" not in demo.banner(load_preset("quick"), "cpu", Path("runs/x"))  # amp auto: float32 on a CPU


@pytest.mark.parametrize(("args", "folder", "seed"), [((), "runs/demo", 0), (("--seed", "3"), "runs/demo-seed3", 3),
                                                      (("--seed", "3", "--out", "x"), "x", 3)])
def test_demo_seed_reaches_the_preset_and_picks_its_own_folder(monkeypatch, args, folder, seed) -> None:
    from fusion_cli import cli

    seen = {}

    def fake_run_demo(out, preset, device, progress, say):
        seen.update(out=out, preset=preset)
        return demo.DemoSummary(Path(out), "| table |", {}, 0.0)

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    assert cli.run(["demo", "--quick", "--device", "cpu", *args]) == 0
    assert seen["out"] == Path(folder) and seen["preset"] == load_preset("quick").replace(seed=seed)
