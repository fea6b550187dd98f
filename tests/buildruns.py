"""Running ``fusion build-dataset`` as a user does (a separate process) and comparing the datasets it writes.

Shared by the tests of the build's process handling, folder lock and output
folder: start a build, wait until it has written some samples, find its
worker processes, and check that two dataset folders hold the same bytes.
"""

from __future__ import annotations

import contextlib
import filecmp
import os
import subprocess
import sys
import time
from pathlib import Path


def cli(*args: object, timeout: float = 300) -> subprocess.CompletedProcess:
    """Run ``fusion`` with ``args`` to its end."""
    return subprocess.run([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def start(*args: object, **popen: object) -> subprocess.Popen:
    """Start ``fusion`` with ``args`` (stderr captured as text)."""
    return subprocess.Popen([sys.executable, "-m", "fusion_cli.cli", *map(str, args)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, **popen)  # type: ignore[call-overload]


def rows_written(out: Path) -> int:
    """Sample rows in the part lists of a build in progress."""
    parts = out / ".build" / "parts"
    if not parts.is_dir():
        return 0
    total = 0
    for p in parts.glob("*.csv"):
        with contextlib.suppress(FileNotFoundError):  # removed by the finish meanwhile
            total += p.read_bytes().count(b"\n")
    return total


def wait_for_rows(proc: subprocess.Popen, out: Path, rows: int, timeout: float = 120) -> None:
    """Wait until the build has written ``rows`` samples (or has ended)."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and rows_written(out) < rows:
        time.sleep(0.01)


def children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (Linux /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            stat = _stat(int(entry.name))
            if stat is not None and stat[1] == pid and stat[0] != "Z":
                found.append(int(entry.name))
    return found


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()
    return fields[0], int(fields[1])


def alive(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie waiting for its parent to reap it does not)."""
    stat = _stat(pid)
    return stat is not None and stat[0] != "Z"


def wait_gone(pids: list[int], timeout: float = 5.0) -> list[int]:
    """The processes of ``pids`` still running after ``timeout`` seconds."""
    deadline = time.time() + timeout
    while time.time() < deadline and any(alive(p) for p in pids):
        time.sleep(0.02)
    return [p for p in pids if alive(p)]


def same_dataset(a: Path, b: Path) -> list[str]:
    """The files that differ between two dataset folders (build_report.json holds times: not compared)."""
    problems = []
    for sub in ("", "rgb", "xyz", "labels"):
        cmp = filecmp.dircmp(a / sub, b / sub, ignore=["build_report.json"])
        problems += [f"{sub}/{n}: differs" for n in cmp.diff_files]
        problems += [f"{sub}/{n}: only in {a}" for n in cmp.left_only]
        problems += [f"{sub}/{n}: only in {b}" for n in cmp.right_only]
        # filecmp's dircmp compares by stat signature first: compare the bytes of the rest too
        _, mismatch, errors = filecmp.cmpfiles(a / sub, b / sub, cmp.same_files, shallow=False)
        problems += [f"{sub}/{n}: differs" for n in mismatch + errors]
    problems += [f"{n}: temporary file left" for sub in ("", "rgb", "xyz", "labels")
                 for n in os.listdir(b / sub) if n.startswith(".")]
    return problems
