"""The ``fusion`` command line against a hostile user and a hostile machine, one test family each.

Wrong output paths, read-only folders, a full disk, damaged dataset files,
usage errors, file-system errors no command expected, and interrupts: every
one must end with exit status 2 (130 when interrupted), exactly one line on
stderr and no traceback, and leave everything that existed before as it was
(each test hashes the folder before and after).

Read-only folders and a full disk are made in-process (the access check and
the writes are replaced by ones that fail as the real ones would); the rest
runs ``fusion`` in a subprocess, as a user does. Datasets are two samples of
32x24 pixels written here by hand.
"""

from __future__ import annotations

import errno
import hashlib
import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from faults import FullDiskFile

from fusion_data import files
from fusion_data.errors import Interrupted

W, H = 32, 24
ENV = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "PYTHONPATH")}
ENV.update(COLUMNS="200", NO_COLOR="1", TERM="dumb")
COLUMNS = ["id", "split", "subset", "source", "stamp_ns", "n_points", "xyz_pixels", "n_boxes", "rgb", "xyz", "label"]


# -- helpers ------------------------------------------------------------------------------------------------------


def _snapshot(folder: Path) -> dict[str, str]:
    """Every entry under ``folder`` with the hash of its bytes (folders as ``dir``)."""
    return {str(p.relative_to(folder)): "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*"))}


def _one_error_line(status: int, stderr: str, prefix: str = "fusion: error: ", expect: int = 2) -> str:
    """The single stderr line of a failed command, after checking the exit status and that it is alone."""
    assert status == expect, (status, stderr)
    lines = stderr.splitlines()
    assert len(lines) == 1, stderr
    assert lines[0].startswith(prefix), stderr
    assert "Traceback" not in stderr
    return lines[0]


def _fusion(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *args], cwd=cwd, env=ENV, capture_output=True,
                          text=True, timeout=300, check=False)


@pytest.fixture
def in_process(monkeypatch, capsys):
    """``run(*args) -> (status, stdout, stderr)``: the command line in this process, so its calls can be patched."""
    from fusion_cli import cli

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # the app replaces it
    monkeypatch.setattr(cli, "_settings", cli._Settings())

    def run(*args: str) -> tuple[int, str, str]:
        capsys.readouterr()
        status = cli.run(list(args))
        out, err = capsys.readouterr()
        return status, out, err

    return run


def _tiny_dataset(root: Path) -> Path:
    """Two GL test samples of 32x24 pixels, each with one box, written by hand from the format description."""
    for d in ("rgb", "xyz", "labels"):
        (root / d).mkdir(parents=True)
    meta = {"format_version": 1, "classes": ["target"], "channels": list("RGBXYZ"), "image_size": [W, H]}
    (root / "dataset.yaml").write_text(yaml.safe_dump(meta), encoding="utf-8")
    rows = [",".join(COLUMNS)]
    for i in range(2):
        sid = f"rec_{i}"
        assert cv2.imwrite(str(root / "rgb" / f"{sid}.png"), np.full((H, W, 3), 60 * i + 20, np.uint8))
        assert cv2.imwrite(str(root / "xyz" / f"{sid}.png"), np.full((H, W, 3), 32768 + 500, np.uint16))
        (root / "labels" / f"{sid}.txt").write_text("0 0.5 0.5 0.25 0.25\n", encoding="utf-8")
        rows.append(f"{sid},test,GL,rec,{i},100,{W * H},1,rgb/{sid}.png,xyz/{sid}.png,labels/{sid}.txt")
    (root / "samples.csv").write_text("\n".join(rows) + "\n", encoding="utf-8")
    return root


@pytest.fixture
def full_disk(monkeypatch):
    """Every atomic write of the project fails with ENOSPC (its temporary file is created, then the disk is full)."""
    real_open = open

    def fake_open(path, mode="r", *args, **kwargs):
        f = real_open(path, mode, *args, **kwargs)
        return FullDiskFile(f) if "w" in mode else f

    monkeypatch.setattr(files, "open", fake_open, raising=False)


def _fake_runner(path: Path):
    """A detector that finds one box in the middle of every image (enough for a whole evaluation)."""
    import torch
    from fusion_eval.runner import Runner
    from fusion_train.data import Normalization

    def decoded(images: torch.Tensor) -> torch.Tensor:
        row = torch.tensor([16.0, 16.0, 8.0, 8.0, 0.1, 0.1, 0.1, 0.1, 0.9, 1.0])
        return row.repeat(len(images), 1, 1)

    return Runner(path, "checkpoint", "fused", list("RGBXYZ"), ["target"], Normalization(), [[10.0, 13.0]] * 9,
                  (32, 32), "0" * 64, decoded, torch.device("cpu"))


# -- wrong output paths -------------------------------------------------------------------------------------------


def test_wrong_output_paths_fail_before_any_work(tmp_path):
    ds = _tiny_dataset(tmp_path / "ds")
    (tmp_path / "results").write_text("a file, not a folder", encoding="utf-8")
    (tmp_path / "folder").mkdir()
    (tmp_path / "afile").write_text("a file", encoding="utf-8")
    before = _snapshot(tmp_path)
    cases = [
        # the model does not exist: the error is about --out, so --out was checked first
        (["eval", "missing.pt", "--data", str(ds), "--out", "results"],
         "results: the evaluation folder is an existing file"),
        (["inspect", str(ds), "--preview", "folder"], "folder: the preview file is an existing folder"),
        (["synth", "--duration", "0.3", "afile/x.bag"], "afile: the recording's folder is an existing file"),
        (["table", "missing.json", "--out", "results"], "results: the table folder is an existing file"),
    ]
    for args, message in cases:
        r = _fusion(*args, cwd=tmp_path)
        line = _one_error_line(r.returncode, r.stderr)
        assert message in line, (args, line)
        assert r.stdout == "", args  # failed before printing anything
    assert _snapshot(tmp_path) == before


# -- read-only folders --------------------------------------------------------------------------------------------


@pytest.fixture
def read_only(tmp_path, monkeypatch):
    """A folder nobody may write into, holding one file; as root (who may write anywhere), the access check
    answers as it does for everyone else."""
    folder = tmp_path / "ro"
    folder.mkdir()
    (folder / "old.txt").write_text("old", encoding="utf-8")
    folder.chmod(0o555)
    if os.geteuid() == 0:
        real_access = os.access

        def access(path, mode, *args, **kwargs):
            inside = Path(path).resolve() == folder.resolve() or folder.resolve() in Path(path).resolve().parents
            return False if inside and mode & os.W_OK else real_access(path, mode, *args, **kwargs)

        monkeypatch.setattr(os, "access", access)
    yield folder
    folder.chmod(0o755)


def test_read_only_folder(tmp_path, read_only, in_process):
    ds = _tiny_dataset(tmp_path / "ds")
    before = _snapshot(tmp_path)
    cases = [(["synth", "--duration", "0.3", str(read_only / "x.bag")], "cannot write the recording's folder"),
             (["eval", "m.pt", "--data", str(ds), "--out", str(read_only / "eval")], "cannot write the evaluation"),
             (["inspect", str(ds), "--preview", str(read_only / "p.png")], "cannot write the folder of the preview"),
             (["table", "r.json", "--out", str(read_only)], "cannot write the table folder")]
    for args, message in cases:
        status, out, err = in_process(*args)
        line = _one_error_line(status, err)
        assert str(read_only) in line and message in line and line.endswith("permission denied"), (args, line)
        assert out == ""
    assert _snapshot(tmp_path) == before


# -- a full disk --------------------------------------------------------------------------------------------------


def test_full_disk_in_synth_keeps_the_old_recording(tmp_path, monkeypatch, in_process):
    from fusion_data.synth import recorder

    (tmp_path / "x.bag").write_bytes(b"old recording")
    (tmp_path / "x.truth.json").write_text('{"old": true}', encoding="utf-8")
    before = _snapshot(tmp_path)
    real_open_writer = recorder.open_writer

    class FullDiskWriter:
        def __init__(self, inner):
            self.inner, self.n = inner, 0

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def write(self, *args):
            self.n += 1
            if self.n > 50:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            self.inner.write(*args)

    monkeypatch.setattr(recorder, "open_writer", lambda *a, **k: FullDiskWriter(real_open_writer(*a, **k)))
    status, _, err = in_process("synth", "--duration", "0.5", "--overwrite", str(tmp_path / "x.bag"))
    line = _one_error_line(status, err)
    assert line == f"fusion: error: {tmp_path / 'x.bag'}: cannot write the recording: no space left on the device"
    assert _snapshot(tmp_path) == before  # the old recording kept, nothing staged left


def test_full_disk_in_eval_keeps_the_earlier_evaluation(tmp_path, monkeypatch, in_process, full_disk):
    from fusion_eval import evaluate

    ds = _tiny_dataset(tmp_path / "ds")
    out = tmp_path / "eval"
    out.mkdir()
    (out / "results.json").write_text('{"an": "earlier evaluation"}', encoding="utf-8")
    (out / "pr").mkdir()
    (out / "pr" / "GL.png").write_bytes(b"earlier curve")
    before = _snapshot(tmp_path)
    monkeypatch.setattr(evaluate, "load_runner", lambda path, device: _fake_runner(Path(path)))
    status, _, err = in_process("eval", "m.pt", "--data", str(ds), "--out", str(out), "--device", "cpu")
    line = _one_error_line(status, err)
    assert line == f"fusion: error: {out}: cannot write the evaluation: no space left on the device"
    assert _snapshot(tmp_path) == before


def test_the_fake_detector_evaluates_without_a_full_disk(tmp_path, monkeypatch, in_process):
    """The run above fails only for the disk: the same evaluation writes every file otherwise."""
    from fusion_eval import evaluate

    ds = _tiny_dataset(tmp_path / "ds")
    monkeypatch.setattr(evaluate, "load_runner", lambda path, device: _fake_runner(Path(path)))
    status, out, err = in_process("-q", "eval", "m.pt", "--data", str(ds), "--out", str(tmp_path / "eval"),
                                  "--device", "cpu")
    assert status == 0 and out == "", err  # quiet: the summary is not printed
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == [
        "detections.coco.json", "examples", "ground_truth.coco.json", "pr", "results.json"]
    assert not list(tmp_path.glob(".*"))  # no staging folder left


def test_full_disk_in_inspect_preview_keeps_the_old_preview(tmp_path, in_process, full_disk):
    ds = _tiny_dataset(tmp_path / "ds")
    (tmp_path / "p.png").write_bytes(b"old preview")
    before = _snapshot(tmp_path)
    status, out, err = in_process("inspect", str(ds), "--preview", str(tmp_path / "p.png"))
    line = _one_error_line(status, err)
    assert line == f"fusion: error: {tmp_path / 'p.png'}: cannot write the preview: no space left on the device"
    assert "2 samples" in out  # the report itself was printed
    assert _snapshot(tmp_path) == before


# -- damaged dataset files ----------------------------------------------------------------------------------------


def _not_utf8(path: Path) -> None:
    path.write_bytes(path.read_bytes() + b"# caf\xe9\n")  # Latin-1


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:-20])


DAMAGE = {
    "missing label file": (lambda ds: (ds / "labels" / "rec_1.txt").unlink(), "labels/rec_1.txt: no such label file"),
    "label file not UTF-8": (lambda ds: _not_utf8(ds / "labels" / "rec_0.txt"),
                             "labels/rec_0.txt: the label file is not UTF-8 text"),
    "dataset.yaml not UTF-8": (lambda ds: _not_utf8(ds / "dataset.yaml"),
                               "dataset.yaml: the dataset metadata file is not UTF-8 text"),
    "samples.csv not UTF-8": (lambda ds: _not_utf8(ds / "samples.csv"),
                              "samples.csv: the sample list is not UTF-8 text"),
    "truncated RGB PNG": (lambda ds: _truncate(ds / "rgb" / "rec_1.png"), "rgb/rec_1.png: truncated PNG"),
    "truncated XYZ PNG": (lambda ds: _truncate(ds / "xyz" / "rec_0.png"), "xyz/rec_0.png: truncated PNG"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_dataset_file_is_one_line(tmp_path, damage):
    ds = _tiny_dataset(tmp_path / "ds")
    assert _fusion("inspect", str(ds), cwd=tmp_path).returncode == 0  # whole, the dataset reads
    spoil, message = DAMAGE[damage]
    spoil(ds)
    before = _snapshot(tmp_path)
    r = _fusion("inspect", str(ds), cwd=tmp_path)
    line = _one_error_line(r.returncode, r.stderr)  # also: no "libpng error" line of its own
    assert message in line, line
    assert _snapshot(tmp_path) == before


# -- usage errors -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("args,named", [
    (["train", "ds", "--batch", "0"], "--batch: input should be greater than or equal to 1"),
    (["eval", "m.pt", "--data", "ds", "--iou", "2"], "--iou"),
    (["synth", "--scenario", "XX"], "--scenario: 'XX' is not one of"),
    (["synth", "--bogus"], "--bogus"),
    (["eval", "m.pt"], "--data"),
    (["nonsense"], "nonsense"),
    (["bench", "build", "--workers", "1,x"], "--workers '1,x'"),
    (["eval", "m.pt", "--data", "ds", "--subsets", "GL,XX"], "--subsets"),
])
def test_usage_errors_are_one_line(tmp_path, args, named):
    (tmp_path / "keep.txt").write_text("keep", encoding="utf-8")
    before = _snapshot(tmp_path)
    r = _fusion(*args, cwd=tmp_path)
    line = _one_error_line(r.returncode, r.stderr)
    assert named in line, line
    assert _snapshot(tmp_path) == before


# -- file-system errors no command turned into the project's error ------------------------------------------------


def test_an_escaped_os_error_is_one_line_and_debug_shows_it(tmp_path, monkeypatch, in_process):
    from fusion_data.dataset import inspect

    ds = _tiny_dataset(tmp_path / "ds")
    before = _snapshot(tmp_path)

    def broken(_ds):
        raise OSError(errno.EIO, os.strerror(errno.EIO), "/media/card/rgb/x.png")

    monkeypatch.setattr(inspect, "inspect_dataset", broken)
    status, _, err = in_process("inspect", str(ds))
    assert _one_error_line(status, err) == "fusion: error: /media/card/rgb/x.png: input/output error"
    with pytest.raises(OSError, match="Input/output error"):
        in_process("--debug", "inspect", str(ds))
    assert _snapshot(tmp_path) == before


# -- interrupts ---------------------------------------------------------------------------------------------------


def test_ctrl_c_in_synth_leaves_nothing_and_exits_130(tmp_path):
    (tmp_path / "keep.txt").write_text("keep", encoding="utf-8")
    before = _snapshot(tmp_path)
    proc = subprocess.Popen([sys.executable, "-m", "fusion_cli.cli", "synth", "--duration", "60", "x.bag"],
                            cwd=tmp_path, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    staging = tmp_path / ".x.bag.partial"
    deadline = time.monotonic() + 120
    while not staging.is_dir() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # inside the recording loop
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert _one_error_line(proc.returncode, err, "fusion: interrupted", 130) == "fusion: interrupted"
    assert _snapshot(tmp_path) == before  # no recording, no sidecar, nothing staged


_INTERRUPT_IN_SOURCE_STRING = """
import sys
from fusion_cli import cli
def cut_in_generated_code():
    exec("raise KeyboardInterrupt")  # where rosbags' generated serialisers are when a Ctrl-C lands
cli.app.command("cut")(cut_in_generated_code)
cli.app.command("other")(lambda: None)
sys.argv = ["fusion", "cut"]
cli.main()
"""


def test_ctrl_c_caught_in_generated_code_still_exits_130(tmp_path):
    """Run as ``python -m``, CPython would kill the process with SIGINT at exit after the CLI reported the stop."""
    (tmp_path / "cut_probe.py").write_text(_INTERRUPT_IN_SOURCE_STRING, encoding="utf-8")
    proc = subprocess.run([sys.executable, "-m", "cut_probe"], cwd=tmp_path, env=ENV,
                          capture_output=True, text=True, timeout=120)
    assert _one_error_line(proc.returncode, proc.stderr, "fusion: interrupted", 130) == "fusion: interrupted"


def test_interrupted_job_says_what_was_kept_and_exits_130(tmp_path, monkeypatch, in_process):
    from fusion_data.dataset import inspect

    ds = _tiny_dataset(tmp_path / "ds")
    message = "stopped in epoch 5: runs/x/last.pt holds epoch 4; run the same command with --resume to continue"

    def stopped(_ds):
        raise Interrupted(message)

    monkeypatch.setattr(inspect, "inspect_dataset", stopped)
    status, _, err = in_process("inspect", str(ds))
    assert _one_error_line(status, err, "fusion: interrupted: ", 130) == f"fusion: interrupted: {message}"

    def ctrl_c(_ds):
        raise KeyboardInterrupt

    monkeypatch.setattr(inspect, "inspect_dataset", ctrl_c)
    status, _, err = in_process("inspect", str(ds))
    assert _one_error_line(status, err, "fusion: interrupted", 130) == "fusion: interrupted"
