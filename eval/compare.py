"""Several models on one dataset split: one results folder each, and Table III over them.

``fusion eval a.pt b.onnx`` writes ``OUT/<name>/`` per model (the file name;
with its folder's name where two files share a name, numbered where they
still do) and ``OUT/table.md`` (``.csv``, ``.tex``); one model writes its
results straight into ``OUT``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fusion_eval.evaluate import EvalSettings, evaluate
from fusion_eval.results import EvalResults
from fusion_eval.table import Table, table, write_tables

from fusion_data.files import check_out_dir


@dataclass
class Comparison:
    """The evaluations, each with its folder, and Table III when there are several."""

    results: list[EvalResults]
    folders: list[Path]
    table: Table | None
    table_path: Path | None


def unique_names(paths: Sequence[Path]) -> list[str]:
    """Folder names for several model files: the file name, with its folder where names repeat, numbered
    where they still do."""
    names = [p.name for p in paths]
    names = [f"{p.parent.name}-{p.name}" if names.count(n) > 1 else n for p, n in zip(paths, names, strict=True)]
    seen: dict[str, int] = {}
    out = []
    for n in names:
        seen[n] = seen.get(n, 0) + 1
        out.append(f"{n}-{seen[n]}" if names.count(n) > 1 else n)
    return out


def compare_models(models: Sequence[Path], dataset: str | Path, settings: EvalSettings, out: str | Path,
                   device: str = "cpu", progress: bool = False,
                   say: Callable[[str], None] | None = None) -> Comparison:
    """Evaluate each model into its folder of ``out`` (``out`` itself for one model); Table III for several.

    Raises:
        StateError: ``out`` is a file or cannot be written (checked before any work).
        InputError: as :func:`fusion_eval.evaluate.evaluate`, for the first model that fails.
    """
    root = check_out_dir(out, "evaluation folder")
    folders = [root / name for name in unique_names(models)] if len(models) > 1 else [root]
    results = []
    for model, folder in zip(models, folders, strict=True):
        results.append(evaluate(model, dataset, settings, folder, device=device, progress=progress, say=say))
        if say is not None:
            say(f"  results: {folder / 'results.json'}")
    if len(results) < 2:
        return Comparison(results, folders, None, None)
    parts = table(results)
    return Comparison(results, folders, parts, write_tables(root, parts))
