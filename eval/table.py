"""Table III from several results files: rows GL, LL, CD, SUM, GL-D+SUM; one column per model.

Columns are labelled from the model's modality and its dataset's build:
``vision-only`` (rgb), ``LiDAR-only`` (xyz), and ``fused (smooth)``,
``fused (gamma=0.1)`` ... for fused models, from the build's up-sampling
method (``reordered`` is the paper's "smooth"; ``discretized`` is labelled by
its gamma; ``original`` by its name). Columns are ordered as in the paper:
vision-only, LiDAR-only, then the fused columns. Cells are mAP-50 in percent
(darknet's all-point AP, the paper's metric).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from fusion_eval.results import EvalResults, Metric, read_results
from fusion_eval.rows import ROWS

from fusion_data.errors import InputError
from fusion_data.files import atomic_write, check_out_dir, os_error_cause

_ORDER = {"rgb": 0, "xyz": 1, "fused": 2}

#: (column labels, row names, cells): Table III, ready for each format.
Table = tuple[list[str], list[str], list[list[str]]]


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
    """(column labels, row names, cells) with the paper's column order; a label seen twice gets the model name."""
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
    cells = []
    for n in names:
        row = []
        for r in ordered:
            v = r.rows[n].metric(metric) if n in r.rows else None
            row.append("-" if v is None else f"{100 * v:.2f}")
        cells.append(row)
    return labels, names, cells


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


def to_markdown(labels: list[str], names: list[str], cells: list[list[str]]) -> str:
    """Markdown table."""
    lines = ["| test subset | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
    lines += [f"| {n} | " + " | ".join(c) + " |" for n, c in zip(names, cells, strict=True)]
    return "\n".join(lines)


def to_csv(labels: list[str], names: list[str], cells: list[list[str]]) -> str:
    """CSV with a header row."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["test subset", *labels])
    w.writerows([n, *c] for n, c in zip(names, cells, strict=True))
    return buf.getvalue()


def to_latex(labels: list[str], names: list[str], cells: list[list[str]]) -> str:
    """A LaTeX tabular (booktabs), the best value of each row in bold."""
    def esc(s: str) -> str:
        return s.replace("_", r"\_").replace("%", r"\%").replace("gamma=", r"$\gamma$=")

    lines = [r"\begin{tabular}{l" + "c" * len(labels) + "}", r"\toprule",
             "Test subset & " + " & ".join(esc(lab) for lab in labels) + r" \\", r"\midrule"]
    for n, row in zip(names, cells, strict=True):
        values = [float(v) for v in row if v != "-"]
        best = max(values) if values else None
        out = [rf"\textbf{{{v}}}" if v != "-" and float(v) == best else v for v in row]
        lines.append(f"{esc(n)} & " + " & ".join(out) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(lines)
