"""File-system primitives every writer of the project shares.

One temporary-name scheme for atomic writes (``.NAME.PID.tmp`` beside the
target, renamed over it), one content hash, one YAML dumper, and one way of
turning an :class:`OSError` into the project's one-line error that names the
path and the cause. Output-path checks run before any work starts, so that a
wrong ``--out`` fails at once instead of after an hour of training.
"""

from __future__ import annotations

import errno
import hashlib
import os
from pathlib import Path
from typing import Any

from fusion_data.errors import InputError, StateError

_CAUSES = {
    errno.ENOSPC: "no space left on the device",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EPERM: "operation not permitted",
    errno.ENOENT: "no such file or folder",
    errno.ENOTDIR: "a part of the path is a file, not a folder",
    errno.EISDIR: "is a folder, not a file",
    errno.EEXIST: "already exists",
    errno.EIO: "input/output error",
    errno.ENAMETOOLONG: "file name too long",
}


def temp_path(path: Path) -> Path:
    """The temporary name a file is written under before it is renamed to ``path``."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write(path: str | Path, data: bytes | bytearray | memoryview | str, *, durable: bool = False) -> None:
    """Write ``data`` under a temporary name, then rename: a reader never sees half a file.

    ``data`` may be any bytes-like object (a memoryview of a large buffer is
    written without a copy) or text (UTF-8). ``durable`` also flushes the file to the disk before the rename (for files
    whose loss costs hours, such as checkpoints). On any failure the temporary
    file is removed and the previous content of ``path`` is untouched.
    """
    path = Path(path)
    tmp = temp_path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
            if durable:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> tuple[str, int]:
    """The hex SHA-256 of a file's bytes and its size, read in chunks (bounded memory)."""
    h = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
            size += len(block)
    return h.hexdigest(), size


def yaml_dump(data: Any, flow_leaves: bool = False) -> str:
    """Plain YAML of a value, dicts in their own key order (the one dumper of the project).

    ``flow_leaves`` writes lists of scalars on one line (``[512, 512]``), as resolved configs are shown.
    """
    import yaml

    return yaml.safe_dump(data, sort_keys=False, default_flow_style=None if flow_leaves else False)


def os_error_cause(err: OSError) -> str:
    """The cause of an OS error in a few words (``no space left on the device``)."""
    if err.errno in _CAUSES:
        return _CAUSES[err.errno]
    return (err.strerror or str(err) or type(err).__name__).lower()


def _target_of(name: str) -> str:
    """The file a temporary name of :func:`temp_path` stands for (``d/.a.png.123.tmp`` -> ``d/a.png``)."""
    p = Path(name)
    parts = p.name.split(".")
    if len(parts) >= 4 and parts[0] == "" and parts[-1] == "tmp" and parts[-2].isdigit():
        return str(p.with_name(".".join(parts[1:-2])))
    return name


def fs_error(path: str | Path, err: OSError, action: str = "cannot write") -> InputError:
    """The one-line error for a failed file-system operation on ``path``.

    Names the file the OS reports (more precise than ``path`` when ``path`` is
    a folder), but never the temporary name of an atomic write: the user knows
    the file, not its temporary twin.
    """
    where = _target_of(err.filename) if isinstance(err.filename, str) and err.filename else str(path)
    return InputError(f"{where}: {action}: {os_error_cause(err)}")


def check_out_dir(path: str | Path, what: str = "output folder") -> Path:
    """Refuse an output folder that is an existing file or cannot be written, before any work.

    Creates nothing: a folder that does not exist yet must have a writable
    ancestor, where it will be created when the first file is written.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StateError(f"{path}: the {what} is an existing file, not a folder")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise StateError(f"{probe}: a part of the {what} path is a file, not a folder")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise StateError(f"{probe}: cannot write the {what} there: permission denied")
    return path


def check_out_file(path: str | Path, what: str = "output file") -> Path:
    """Refuse an output file that is an existing folder or whose folder cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise StateError(f"{path}: the {what} is an existing folder, not a file")
    if path.exists() and not os.access(path, os.W_OK):
        raise StateError(f"{path}: cannot overwrite the {what}: permission denied")
    check_out_dir(path.parent, f"folder of the {what}")
    return path
