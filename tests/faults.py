"""Faults the tests inject: a file whose writes fail as on a full disk."""

from __future__ import annotations

import errno
import os


class FullDiskFile:
    """A file object whose writes fail as on a full disk (after a few bytes), naming the file as the OS does."""

    def __init__(self, f):
        self.f = f

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()

    def write(self, data):
        self.f.write(data[:3])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), self.f.name)
