"""What a benchmark returns, and the process setting the single-threaded ones run under.

Every ``fusion bench`` benchmark is one library call that returns a
:class:`BenchReport`: its settings (``meta``), its rows (dataclasses, one per
configuration timed), any further results, and the text it prints. The
command prints ``text()`` or, with ``--json``, ``to_json()``.

This module imports nothing heavy: :func:`single_thread` must run before
numpy is first imported to take effect.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any

#: The thread-count variables of numpy's BLAS builds, OpenMP and numba.
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def single_thread() -> None:
    """Pin numpy's BLAS, OpenMP and numba to one thread for this process (unless the environment says otherwise).

    Effective only before numpy and numba are first imported: benchmark entry
    points call it first.
    """
    for var in THREAD_VARIABLES:
        os.environ.setdefault(var, "1")


@dataclass
class BenchReport:
    """One benchmark's results: settings, rows, further results, and its printed form."""

    meta: dict[str, Any]
    rows: list[Any]
    lines: list[str]
    extra: dict[str, Any] = field(default_factory=dict)

    def text(self) -> str:
        """The table and the lines around it, as printed."""
        return "\n".join(self.lines)

    def to_dict(self) -> dict[str, Any]:
        """``{"meta": ..., "rows": [...], **extra}``: the rows as dicts of their fields."""
        return {"meta": self.meta, "rows": [dataclasses.asdict(r) for r in self.rows], **self.extra}

    def to_json(self) -> str:
        """:meth:`to_dict` as indented JSON (what ``--json`` prints)."""
        return json.dumps(self.to_dict(), indent=1)
