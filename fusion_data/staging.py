"""Outputs written whole or not at all: a staging folder beside the target, moved into place when complete.

A job that writes several files (a recording and its sidecar, an
evaluation's results, curves and examples) writes them into
``.NAME.partial`` beside the output ``NAME``. Only when every file is
complete are they moved over what was there; a failure (a full disk,
Ctrl-C) removes the staging folder and leaves the previous output as it was.
A ``.partial`` folder left by a killed job is removed by the next one.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def staging_path(out: Path) -> Path:
    """The staging folder of the output ``out``."""
    return out.parent / f".{out.name}.partial"


def replace_path(src: Path, dst: Path) -> None:
    """Move a finished file or folder to ``dst``, replacing what was there only once it is ready.

    A file over a file is one atomic rename; otherwise the old ``dst`` is moved
    aside first and removed after the new one is in place.
    """
    if not dst.exists() or (src.is_file() and dst.is_file()):
        os.replace(src, dst)  # atomic, also over an existing file
        return
    old = dst.with_name(f".{dst.name}.old")
    _remove(old)
    os.replace(dst, old)
    os.replace(src, dst)
    _remove(old)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def staged_folder(out: Path, last: str | None = None) -> Iterator[Path]:
    """A fresh staging folder for the contents of the folder ``out``; moved into place when the block ends.

    ``out`` that does not exist yet becomes the staging folder by one rename.
    Otherwise each entry replaces the entry of the same name in ``out`` (other
    entries of ``out`` stay), the entry named ``last`` after all others, so
    that it marks a complete output. When the block raises, nothing of
    ``out`` has changed.
    """
    stage = staging_path(out)
    _remove(stage)
    stage.mkdir(parents=True)
    try:
        yield stage
        if not out.exists():
            os.replace(stage, out)
            return
        for entry in sorted(stage.iterdir(), key=lambda p: (p.name == last, p.name)):
            replace_path(entry, out / entry.name)
    finally:
        _remove(stage)
