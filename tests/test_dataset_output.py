"""The output folder of a build: bad options and paths refused before it is touched, file-system errors resumable."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
from buildruns import cli, same_dataset

from fusion_data.dataset import finish as finish_module
from fusion_data.dataset import writer as writer_module
from fusion_data.dataset.build import build_dataset
from fusion_data.dataset.config import BuildConfig
from fusion_data.dataset.manifest import Entry
from fusion_data.dataset.output import Plan, decide
from fusion_data.errors import InputError, StateError
from fusion_data.rig import load_rig

RIG = load_rig("bit-mid40-zed2")
FAST = BuildConfig(k=10)


def _build(rec: Path, out: Path, **kw):
    return build_dataset([Entry([rec], "GL", "train", name="flight")], RIG, FAST, out, **kw)


def _tree(folder: Path) -> dict[str, tuple[int, int]]:
    """Every path under ``folder`` with its size and modification time."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("bad", [["--kernel", "4"], ["--gamma", "0.3"], ["--gamma", "0"], ["--k", "0"]])
def test_a_bad_option_stops_the_build_before_the_folder_is_made(recording, tmp_path, bad):
    rec = recording(format="bag").path
    res = cli("build-dataset", rec, "--subset", "GL", "--out", tmp_path / "ds", *bad)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fusion: error: ") and bad[0].lstrip("-") in lines[0], res.stderr
    assert not (tmp_path / "ds").exists()


def test_a_bad_build_yaml_leaves_the_folder_as_it_was_and_the_next_run_works(recording, tmp_path):
    rec = recording(format="bag").path
    out = tmp_path / "ds"
    _build(rec, out)
    before = _tree(out)
    config = tmp_path / "build.yaml"
    config.write_text("k: 10\nkernel: 6\ngamma: 0.15\n")
    res = cli("build-dataset", rec, "--subset", "GL", "--split", "train", "--config", config, "--out", out,
              "--overwrite")
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "kernel" in res.stderr and "gamma" in res.stderr and str(config) in res.stderr
    assert _tree(out) == before
    config.write_text("k: 10\n")
    res = cli("-q", "build-dataset", rec, "--subset", "GL", "--split", "train", "--config", config, "--out", out,
              "--overwrite")
    assert res.returncode == 0, res.stderr


def test_an_out_that_is_a_file_is_refused_before_anything(recording, tmp_path):
    target = tmp_path / "a-file"
    target.write_text("keep me")
    # an untagged recording: the brightness guess would come first if --out were not checked at once
    res = cli("build-dataset", recording(format="bag").path, "--out", target)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        f"fusion: error: {target}: the dataset folder is an existing file, not a folder"]
    assert target.read_text() == "keep me"


def _fail_after(calls: int, original, err: int):
    """A stand-in for ``original`` that works ``calls`` times, then fails with ``err``."""
    count = {"n": 0}

    def fake(path, *args, **kw):
        count["n"] += 1
        if count["n"] > calls:
            raise OSError(err, os.strerror(err))
        return original(path, *args, **kw)

    return fake


@pytest.mark.parametrize(("where", "err", "cause"), [
    ("png", errno.ENOSPC, "no space left on the device"),
    ("label", errno.EROFS, "read-only file system"),
    ("finish", errno.ENOSPC, "no space left on the device"),
])
def test_a_file_system_error_is_one_line_and_the_build_resumes(recording, tmp_path, monkeypatch, where, err, cause):
    rec = recording(format="bag").path
    ref = _build(rec, tmp_path / "ref")
    out = tmp_path / "ds"
    if where == "png":
        monkeypatch.setattr(writer_module, "write_png", _fail_after(9, writer_module.write_png, err))
    elif where == "label":
        monkeypatch.setattr(writer_module, "atomic_write", _fail_after(3, writer_module.atomic_write, err))
    else:
        monkeypatch.setattr(finish_module, "atomic_write", _fail_after(1, finish_module.atomic_write, err))
    with pytest.raises(InputError) as caught:
        _build(rec, out)
    message = str(caught.value)
    assert "\n" not in message and message.endswith(cause) and str(out) in message
    kept = (out / ".build" / "parts").glob("*.csv")
    assert sum(p.read_text().count("\n") for p in kept) == {"png": 4, "label": 3, "finish": ref.samples}[where]
    monkeypatch.undo()
    with pytest.raises(StateError, match="--resume"):
        _build(rec, out)
    _build(rec, out, resume=True)
    assert same_dataset(ref.out, out) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused_before_anything(recording, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    out.chmod(0o555)
    try:
        with pytest.raises(StateError, match="permission denied"):
            _build(recording(format="bag").path, out)
        assert list(out.iterdir()) == []
    finally:
        out.chmod(0o755)


def test_decide_the_folder_plan(tmp_path):
    out = tmp_path / "ds"
    assert decide(out, "abc", resume=False, overwrite=False) is Plan.FRESH
    (out / ".build").mkdir(parents=True)
    (out / ".build" / "lock").write_text("1\n")  # a build killed before it recorded its state
    assert decide(out, "abc", resume=False, overwrite=False) is Plan.FRESH
    (out / ".build" / "state.json").write_text('{"fingerprint": "abc"}')
    assert decide(out, "abc", resume=True, overwrite=False) is Plan.RESUME
    assert decide(out, "abc", resume=False, overwrite=True) is Plan.OVERWRITE
    with pytest.raises(StateError, match="already exists"):
        decide(out, "abc", resume=False, overwrite=False)
    with pytest.raises(StateError, match="other recordings or settings"):
        decide(out, "xyz", resume=True, overwrite=False)
    (out / ".build" / "state.json").write_text("{not json")
    with pytest.raises(StateError, match="other recordings or settings"):
        decide(out, "abc", resume=True, overwrite=False)
