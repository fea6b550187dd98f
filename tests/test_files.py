"""fusion_data.files: atomic writes keep the old file on failure, hashes match hashlib, OS errors read as one line."""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path

import pytest

from fusion_data.errors import StateError
from fusion_data.files import atomic_write, check_out_dir, check_out_file, fs_error, sha256_file, temp_path


def test_atomic_write_replaces_the_file_and_leaves_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "a.txt"
    target.write_text("old")
    atomic_write(target, "new", durable=True)
    assert target.read_text() == "new"
    assert os.listdir(tmp_path) == ["a.txt"]


def test_a_failed_atomic_write_keeps_the_old_content(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / "a.bin"
    target.write_bytes(b"old")

    def full_disk(src: str, dst: str) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(src))

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError) as caught:
        atomic_write(target, b"new")
    assert target.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["a.bin"]
    message = str(fs_error(target, caught.value))
    assert message == f"{target}: cannot write: no space left on the device"  # the target, not its temporary name


def test_sha256_file_agrees_with_hashlib_over_several_chunks(tmp_path: Path) -> None:
    data = os.urandom(3 * 1024 + 17)
    path = tmp_path / "blob"
    path.write_bytes(data)
    assert sha256_file(path, chunk=1024) == (hashlib.sha256(data).hexdigest(), len(data))


def test_fs_error_names_the_file_the_os_reports(tmp_path: Path) -> None:
    err = OSError(errno.EROFS, "Read-only file system", str(tmp_path / "x.png"))
    assert str(fs_error(tmp_path, err)) == f"{tmp_path / 'x.png'}: cannot write: read-only file system"
    assert str(fs_error(tmp_path, OSError(errno.EIO, "I/O error"), "cannot read")) == (
        f"{tmp_path}: cannot read: input/output error")
    assert temp_path(tmp_path / "a.png").name == f".a.png.{os.getpid()}.tmp"


def test_output_checks_refuse_a_file_for_a_folder_and_a_folder_for_a_file(tmp_path: Path) -> None:
    a_file = tmp_path / "f"
    a_file.write_text("keep")
    with pytest.raises(StateError, match="is an existing file, not a folder"):
        check_out_dir(a_file)
    with pytest.raises(StateError, match="a part of the output folder path is a file"):
        check_out_dir(a_file / "sub" / "deeper")
    with pytest.raises(StateError, match="is an existing folder, not a file"):
        check_out_file(tmp_path)
    assert check_out_dir(tmp_path / "new" / "run") == tmp_path / "new" / "run"
    assert not (tmp_path / "new").exists()  # checking creates nothing
    assert a_file.read_text() == "keep"
