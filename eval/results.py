"""The results file of one evaluation (``results.json``): writing, reading and its format version."""

from __future__ import annotations

import json
from pathlib import Path

from fusion_data.dataset.format import write_atomic
from fusion_data.errors import InputError

RESULTS_FORMAT = "fusion-eval-results"
RESULTS_VERSION = 1


def write_results(path: Path, results: dict) -> None:
    """``results`` (format fields added) as indented JSON, atomically."""
    doc = {"format": RESULTS_FORMAT, "format_version": RESULTS_VERSION, **results}
    write_atomic(path, json.dumps(doc, indent=1).encode())


def read_results(path: str | Path) -> dict:
    """A results file (or the ``results.json`` in a folder).

    Raises:
        InputError: missing, not JSON, not a fusion results file, or of another format version.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    if not path.is_file():
        raise InputError(f"{path}: no such results file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != RESULTS_FORMAT:
        raise InputError(f"{path}: not a fusion results file (no '{RESULTS_FORMAT}' format field)")
    if doc.get("format_version") != RESULTS_VERSION:
        raise InputError(f"{path}: results format version {doc.get('format_version')}, this fusion reads "
                         f"version {RESULTS_VERSION}")
    for key in ("model", "dataset", "rows"):
        if key not in doc:
            raise InputError(f"{path}: results without '{key}'")
    return doc
