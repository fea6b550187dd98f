"""Sharing one session's expensive files between tests without letting one test change another's."""

from __future__ import annotations

import os
from pathlib import Path


def link_recordings(recordings: Path, folder: Path) -> None:
    """Hard-link every file of ``recordings`` into ``folder`` (created): nothing rewrites a recording in place
    (a recording is replaced by a rename), so the shared files stay as they were."""
    folder.mkdir(parents=True)
    for path in recordings.iterdir():
        os.link(path, folder / path.name)
