"""Staged outputs: written whole or not at all, the previous output kept until the new one is complete."""

from __future__ import annotations

import os

import pytest

from fusion_data.staging import replace_path, staged_folder, staging_path


def _tree(folder):
    return {str(p.relative_to(folder)): (p.read_text() if p.is_file() else "/") for p in sorted(folder.rglob("*"))}


def test_a_new_folder_is_the_staging_folder_renamed(tmp_path):
    out = tmp_path / "out"
    with staged_folder(out) as stage:
        assert stage == staging_path(out) and not out.exists()
        (stage / "a.txt").write_text("a")
    assert _tree(tmp_path) == {"out": "/", "out/a.txt": "a"}


def test_entries_replace_their_namesakes_and_others_stay(tmp_path, monkeypatch):
    out = tmp_path / "out"
    (out / "pr").mkdir(parents=True)
    (out / "pr" / "old.png").write_text("old curve")
    (out / "results.json").write_text("old")
    (out / "notes.txt").write_text("mine")
    moved = []
    real_replace = os.replace

    def replace(src, dst):
        moved.append(os.path.basename(dst))
        real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with staged_folder(out, last="results.json") as stage:
        (stage / "results.json").write_text("new")
        (stage / "pr").mkdir()
        (stage / "pr" / "GL.png").write_text("new curve")
        (stage / "z.json").write_text("z")
    assert _tree(tmp_path) == {"out": "/", "out/notes.txt": "mine", "out/pr": "/", "out/pr/GL.png": "new curve",
                               "out/results.json": "new", "out/z.json": "z"}
    assert [m for m in moved if not m.startswith(".")][-1] == "results.json"  # what marks a whole output: last


def test_a_failure_changes_nothing_and_leaves_no_staging_folder(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "results.json").write_text("old")
    with pytest.raises(OSError, match="disk full"), staged_folder(out) as stage:
        (stage / "results.json").write_text("half")
        raise OSError("disk full")
    assert _tree(tmp_path) == {"out": "/", "out/results.json": "old"}


def test_a_staging_folder_left_by_a_killed_job_is_removed(tmp_path):
    out = tmp_path / "out"
    staging_path(out).mkdir()
    (staging_path(out) / "stale.txt").write_text("stale")
    with staged_folder(out) as stage:
        (stage / "a.txt").write_text("a")
    assert _tree(tmp_path) == {"out": "/", "out/a.txt": "a"}


def test_replace_path_file_over_folder_and_folder_over_file(tmp_path):
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "x").write_text("x")
    (tmp_path / "dst").write_text("a file")
    replace_path(tmp_path / "new", tmp_path / "dst")
    assert _tree(tmp_path) == {"dst": "/", "dst/x": "x"}
    (tmp_path / "file").write_text("f")
    replace_path(tmp_path / "file", tmp_path / "dst")
    assert _tree(tmp_path) == {"dst": "f"}
