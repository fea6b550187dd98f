"""One writer per dataset folder: an exclusive lock on ``OUT/.build/lock``, held for the whole build.

The lock is ``flock`` on the lock file, taken without waiting for its holder:
a second build of the same folder stops at once, naming the process that
holds it (its pid is written in the file). The kernel drops the lock when every process holding
it has ended, however it ended, so a killed build never leaves the folder
locked; worker processes forked by the build hold it with their parent, so a
folder stays locked while any of them could still write.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path
from types import TracebackType

from fusion_data.dataset.parts import BUILD_DIR
from fusion_data.errors import StateError
from fusion_data.files import fs_error


def lock_path(out: Path) -> Path:
    """The lock file of a dataset folder."""
    return out / BUILD_DIR / "lock"


def _pid_in(fd: int) -> str:
    """The pid written in an open lock file ("an unknown process" while it is being written)."""
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 32).decode("ascii", "replace").strip()
    return f"process {text}" if text.isdigit() else "another process"


def _busy(out: Path, fd: int) -> StateError:
    return StateError(f"{out} is being built by {_pid_in(fd)}; wait for it to end (or stop it), then run again "
                      "with --resume")


def check_not_locked(out: Path) -> None:
    """Refuse a folder another build holds, without taking the lock (nothing is created).

    Raises:
        StateError: a build holds ``out`` (named by its pid).
    """
    try:
        fd = os.open(lock_path(out), os.O_RDONLY)
    except FileNotFoundError:
        return
    except OSError as err:
        raise fs_error(lock_path(out), err, "cannot read the build lock") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError as err:
        raise _busy(out, fd) from err
    finally:
        os.close(fd)  # closing drops a lock this check took


def _take(fd: int, tries: int = 20) -> None:
    """Lock ``fd`` exclusively without waiting for a holder: a build holds the lock for its whole run, while
    :func:`check_not_locked` of another process holds it for a moment, so a few quick retries tell them apart.

    Raises:
        BlockingIOError: another process holds the lock.
    """
    for attempt in range(tries):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            if attempt == tries - 1:
                raise
            time.sleep(0.01)


class BuildLock:
    """The folder's lock, held from ``__enter__`` to ``__exit__`` (which removes the lock file).

    Raises (on entry):
        StateError: another build holds the folder.
        InputError: the lock file cannot be created (named with the cause).
    """

    def __init__(self, out: Path) -> None:
        self.out = out
        self.path = lock_path(out)
        self.fd: int | None = None

    def __enter__(self) -> BuildLock:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as err:
            raise fs_error(self.path, err, "cannot create the build lock") from err
        try:
            _take(fd)
        except BlockingIOError as err:
            busy = _busy(self.out, fd)
            os.close(fd)
            raise busy from err
        self.fd = fd
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as err:
            self.release()
            raise fs_error(self.path, err, "cannot write the build lock") from err
        return self

    def __exit__(self, kind: type[BaseException] | None, err: BaseException | None, tb: TracebackType | None) -> None:
        self.release()

    def release(self) -> None:
        """Remove the lock file (and ``.build`` when that leaves it empty), then drop the lock."""
        if self.fd is None:
            return
        with contextlib.suppress(OSError):  # gone with .build at the finish, or a folder that cannot be written
            self.path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # not empty: a build to resume
            self.path.parent.rmdir()
        os.close(self.fd)
        self.fd = None
