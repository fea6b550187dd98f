"""Table III from several results files: rows GL, LL, CD, SUM, GL-D+SUM; one column per model.

Columns are labelled from the model's modality and its dataset's build:
``vision-only`` (rgb), ``LiDAR-only`` (xyz), and ``fused (smooth)``,
``fused (gamma=0.1)`` ... for fused models, from the build's up-sampling
method (``reordered`` is the paper's "smooth"; ``discretized`` is labelled by
its gamma; ``original`` by its name). Columns are ordered as in the paper:
vision-only, LiDAR-only, then the fused columns. Cells are mAP-50 in percent
(darknet's all-point AP, the paper's metric). Evaluations that drew a
bootstrap (:mod:`fusion_eval.bootstrap`) give each cell its interval,
``60.94 [55.12, 66.30]`` in Markdown and LaTeX, under a line that says what
the brackets are, and ``ci_low`` / ``ci_high`` columns in CSV; without
intervals the table is as before.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from fusion_eval.results import EvalResults, Metric, read_results
from fusion_eval.rows import ROWS

from fusion_data.errors import InputError
from fusion_data.files import atomic_write, check_out_dir, os_error_cause

_ORDER = {"rgb": 0, "xyz": 1, "fused": 2}


@dataclass(frozen=True)
class Intervals:
    """The intervals of a table's cells: per row and column ``(low, high)`` in percent (None where a cell has
    none), and the line that says what they are."""

    cells: list[list[tuple[str, str] | None]]
    note: str


class Table(NamedTuple):
    """Table III, ready for each format (``to_markdown(*table)``): column labels, row names, cells in percent
    ("-" where absent) and their intervals (None when no cell has one)."""

    labels: list[str]
    names: list[str]
    cells: list[list[str]]
    intervals: Intervals | None = None


def column_label(results: EvalResults) -> str:
    """The Table III column of one evaluation."""
    modality = results.model.modality
    if modality == "rgb":
        return "vision-only"
    if modality == "xyz":
        return "LiDAR-only"
    method, gamma = results.dataset.method, results.dataset.gamma
    if method == "reordered":
        return "fused (smooth)"
    if method == "discretized":
        return f"fused (gamma={gamma:g})" if gamma is not None else "fused (discretized)"
    return f"fused ({method})" if method else "fused"


def _column_key(results: EvalResults) -> tuple[int, int, float, str]:
    """The paper's order: vision-only, LiDAR-only, fused smooth, then fused by increasing gamma."""
    method = results.dataset.method
    gamma = results.dataset.gamma or 0.0
    return (_ORDER.get(results.model.modality, 3), {"reordered": 0, "discretized": 1}.get(method or "", 2),
            float(gamma), column_label(results))


def table(results: Sequence[EvalResults], metric: Metric = "map_darknet") -> Table:
    """Table III with the paper's column order (a label seen twice gets the model name); the intervals of the
    darknet mAP when ``metric`` is it and some evaluation drew them."""
    ordered = sorted(results, key=_column_key)
    labels = [column_label(r) for r in ordered]
    labels = [f"{lab} [{r.model.name}]" if labels.count(lab) > 1 else lab
              for lab, r in zip(labels, ordered, strict=True)]
    seen: dict[str, int] = {}
    for i, lab in enumerate(labels):  # still equal (same label and model name): number them
        seen[lab] = seen.get(lab, 0) + 1
        if labels.count(lab) > 1:
            labels[i] = f"{lab} #{seen[lab]}"
    names = [n for n in ROWS if any(n in r.rows for r in ordered)]
    cells = [[_percent(r.rows[n].metric(metric) if n in r.rows else None) for r in ordered] for n in names]
    bounds = [[_bounds(r.rows[n].ci_darknet) if n in r.rows and metric == "map_darknet" else None for r in ordered]
              for n in names]
    drawn = any(b is not None for row in bounds for b in row)
    return Table(labels, names, cells, Intervals(bounds, _note(ordered, labels)) if drawn else None)


def _note(ordered: Sequence[EvalResults], labels: Sequence[str]) -> str:
    """The line under the table that says what the brackets are (per column where the columns drew differently)."""
    records = {r.bootstrap for r in ordered if r.bootstrap is not None}
    if len(records) == 1:
        text = f"[low, high]: {records.pop().describe()}"
    else:
        text = "[low, high]: " + "; ".join(f"{lab}: {r.bootstrap.describe()}"
                                           for lab, r in zip(labels, ordered, strict=True) if r.bootstrap is not None)
    missing = [lab for lab, r in zip(labels, ordered, strict=True) if r.bootstrap is None]
    return text + (f"; none drawn for {', '.join(missing)}." if missing else ".")


def _percent(value: float | None) -> str:
    """A fraction as a Table III cell: percent with two decimals, "-" where absent."""
    return "-" if value is None else f"{100 * value:.2f}"


def _bounds(interval: tuple[float, float] | None) -> tuple[str, str] | None:
    """An interval's bounds as cells."""
    return None if interval is None else (_percent(interval[0]), _percent(interval[1]))


def _bracketed(cell: str, bounds: tuple[str, str] | None) -> str:
    """``60.94 [55.12, 66.30]``: the cell and its interval; the cell alone without one."""
    return cell if bounds is None else f"{cell} [{bounds[0]}, {bounds[1]}]"


def percent_cell(value: float | None, interval: tuple[float, float] | None = None) -> str:
    """A fraction as a cell in percent, with its interval in brackets when given (``format_rows``' cells)."""
    return _bracketed(_percent(value), _bounds(interval))


def write_tables(folder: str | Path, parts: Table) -> Path:
    """``table.md``, ``table.csv`` and ``table.tex`` in ``folder`` (each written atomically); the Markdown's path.

    Raises:
        StateError: ``folder`` is a file or cannot be written.
        InputError: a file cannot be written (a full disk).
    """
    folder = check_out_dir(folder, "table folder")
    for suffix, text in (("md", to_markdown(*parts)), ("csv", to_csv(*parts)), ("tex", to_latex(*parts))):
        path = folder / f"table.{suffix}"
        try:
            folder.mkdir(parents=True, exist_ok=True)
            atomic_write(path, text + "\n")
        except OSError as err:
            raise InputError(f"{path}: cannot write the table: {os_error_cause(err)}") from err
    return folder / "table.md"


def tables_from_results(paths: Sequence[str | Path], metric: Metric = "map_darknet",
                        out: str | Path | None = None) -> tuple[Table, Path | None]:
    """Table III of the results files (or folders holding them); also written to ``out`` when given.

    Returns:
        The table, and the path of ``table.md`` when written.

    Raises:
        StateError: ``out`` is a file or cannot be written (checked before anything is read).
        InputError: a results file is missing or malformed.
    """
    if out is not None:
        check_out_dir(out, "table folder")
    parts = table([read_results(p) for p in paths], metric)
    return parts, write_tables(out, parts) if out is not None else None


def to_markdown(labels: list[str], names: list[str], cells: list[list[str]],
                intervals: Intervals | None = None) -> str:
    """Markdown table; with intervals, each in brackets after its cell and the line that says what they are."""
    lines = ["| test subset | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    for n, row, bounds in zip(names, cells, _cell_bounds(cells, intervals), strict=True):
        lines.append(f"| {n} | " + " | ".join(_bracketed(c, b) for c, b in zip(row, bounds, strict=True)) + " |")
    if intervals is not None:
        lines += ["", intervals.note]
    return "\n".join(lines)


def _cell_bounds(cells: list[list[str]], intervals: Intervals | None) -> list[list[tuple[str, str] | None]]:
    """Each cell's interval bounds; None for every cell of a table without intervals."""
    return intervals.cells if intervals is not None else [[None] * len(row) for row in cells]


def to_csv(labels: list[str], names: list[str], cells: list[list[str]], intervals: Intervals | None = None) -> str:
    """CSV with a header row; with intervals, ``<label> ci_low`` and ``<label> ci_high`` columns after each
    label's (empty where a cell has none), so every field stays one number."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    if intervals is None:
        w.writerow(["test subset", *labels])
        w.writerows([n, *c] for n, c in zip(names, cells, strict=True))
        return buf.getvalue()
    w.writerow(["test subset", *(f"{lab}{suffix}" for lab in labels for suffix in ("", " ci_low", " ci_high"))])
    for n, row, bounds in zip(names, cells, intervals.cells, strict=True):
        w.writerow([n, *(v for c, b in zip(row, bounds, strict=True) for v in (c, *(b or ("", ""))))])
    return buf.getvalue()


def to_latex(labels: list[str], names: list[str], cells: list[list[str]], intervals: Intervals | None = None) -> str:
    """A LaTeX tabular (booktabs), the best value of each row in bold; intervals in brackets after the values,
    said in a comment line above."""
    def esc(s: str) -> str:
        return s.replace("_", r"\_").replace("%", r"\%").replace("gamma=", r"$\gamma$=")

    lines = [f"% {intervals.note}"] if intervals is not None else []
    lines += [r"\begin{tabular}{l" + "c" * len(labels) + "}", r"\toprule",
              "Test subset & " + " & ".join(esc(lab) for lab in labels) + r" \\", r"\midrule"]
    for n, row, bounds in zip(names, cells, _cell_bounds(cells, intervals), strict=True):
        values = [float(v) for v in row if v != "-"]
        best = max(values) if values else None
        out = [_bracketed(rf"\textbf{{{v}}}" if v != "-" and float(v) == best else v, b)
               for v, b in zip(row, bounds, strict=True)]
        lines.append(f"{esc(n)} & " + " & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)
