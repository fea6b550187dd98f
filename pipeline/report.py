"""The demo's report folder: README.md with our Table III beside the paper's and every setting, and the table files.

The README links the dataset's preview mosaic, each model's precision-recall
curves and, per subset, one of its best and one of its worst test images.
Each cell of our table carries its bootstrap interval over the test images
where the evaluation drew one (``fusion eval --bootstrap``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fusion_pipeline.plan import FLIGHT_PATTERNS
from fusion_pipeline.preset import DemoPreset

from fusion_data.dataset.format import SPLITS
from fusion_data.files import atomic_write, fs_error
from fusion_data.subsets import SUBSETS, Subset

if TYPE_CHECKING:
    from fusion_eval.results import EvalResults
    from fusion_pipeline.stages import Tracked

#: The paper's Table III, mAP-50 (%) per row of ``fusion_eval.rows.ROWS`` (one fused column: smooth / gamma 0.1).
PAPER_TABLE3 = {"vision-only": (84.64, 94.29, 39.61, 80.66, 76.09), "LiDAR-only": (98.68, 98.74, 99.00, 98.76, 89.60),
                "fused (smooth / gamma=0.1)": (98.51, 97.59, 99.86, 98.50, 94.60)}


@dataclass(frozen=True)
class Report:
    """Where the report went and our table in Markdown."""

    readme: Path
    table_markdown: str

    def describe(self) -> str:
        return f"{self.readme}, {self.readme.with_name('table.md')}, preview and figures"


def paper_table_markdown() -> str:
    """:data:`PAPER_TABLE3` as a Markdown table in the layout of ours."""
    from fusion_eval.rows import ROWS

    lines = ["| test subset | " + " | ".join(PAPER_TABLE3) + " |", "|---|" + "---|" * len(PAPER_TABLE3)]
    lines += [f"| {row} | " + " | ".join(f"{v[i]:.2f}" for v in PAPER_TABLE3.values()) + " |"
              for i, row in enumerate(ROWS)]
    return "\n".join(lines)


def write_report(out: Path, dataset: Path, preset: DemoPreset, results: Mapping[str, EvalResults],
                 stage_seconds: Mapping[str, float], tracked: Tracked | None = None) -> Report:
    """Write table.md, .csv and .tex, preview.png and README.md into ``out``: ``results`` by modality, in the
    order of the figures; ``stage_seconds`` are the times of the stages before this one; ``tracked``, Table IV."""
    from fusion_eval.table import table, to_csv, to_latex, to_markdown

    from fusion_data.dataset.inspect import preview
    from fusion_data.dataset.reader import Dataset

    parts = table(list(results.values()))
    md = to_markdown(*parts)
    ds = Dataset(dataset)
    counts = {sub: {sp: len(ds.select(split=sp, subsets=[sub])) for sp in SPLITS} for sub in SUBSETS}
    _write(out / "table.md", md + "\n")
    _write(out / "table.csv", to_csv(*parts) + "\n")
    _write(out / "table.tex", to_latex(*parts) + "\n")
    preview(ds, out / "preview.png")
    lines = [f"# fusion demo ({preset.name})", "", _table_caption(parts.intervals is not None), "", md, "",
             "The paper's Table III:", "", paper_table_markdown(), "", *_table4(out, tracked),
             "## Settings", "", *_settings(preset, counts), "", "## Time per stage", ""]
    lines += [f"- {name}: {sec:.0f} s" for name, sec in stage_seconds.items()]
    lines += ["", "## Figures", "", "![dataset preview](preview.png)", ""]
    for modality in results:
        lines += _figures(out, modality)
    _write(out / "README.md", "\n".join(lines))
    return Report(out / "README.md", md)


def _table4(out: Path, tracked: Tracked | None) -> list[str]:
    """The Table IV section: the table, what the paper reports, a plot per flight."""
    if tracked is None:
        return []
    from fusion_pipeline.table4 import markdown

    plots = [f"![{r.flight}]({(tracked.folder / f'{r.flight}.png').relative_to(out)})" for r in tracked.rows]
    return ["## Table IV: the target's position", "",
            "The fused model through `fusion detect` on four synthetic flights like the paper's (Algorithm 1 and the "
            "vEKF with the paper's static target; errors in the world frame against the target's motion-capture "
            "pose). The paper reports the vEKF for the two circles only.", "", markdown(tracked.rows), "",
            *plots, ""]


def _table_caption(intervals: bool) -> str:
    """The README's sentence above our table, which says what the brackets are when the table has them."""
    caption = "Table III on the synthetic world: mAP-50 (%, darknet's all-point AP) per test subset"
    if not intervals:
        return caption + "."
    return (caption + ", in brackets its bootstrap confidence interval over the test images (the line under the table "
            "says how it was drawn). The same images are resampled for every model, so the intervals are paired; "
            "overlapping intervals alone do not show that two models are equal.")


def _settings(preset: DemoPreset, counts: dict[Subset, dict[str, int]]) -> list[str]:
    """The README's list of the run's settings."""
    p = preset
    return [(f"- recordings: per subset {p.seconds['train']:g} s train, {p.seconds['val']:g} s val, "
             f"{p.seconds['test']:g} s test, each recording its own seed; train flies "
             f"{', '.join(FLIGHT_PATTERNS)} in every layout ({', '.join(p.layouts)}), val and test one of "
             "them per layout"),
            (f"- dataset: k = {p.k} scans, {p.method} up-sampling (gamma {p.gamma:g}), split by "
             f"recording; samples per subset and split: {counts}"),
            (f"- models: {p.model}, input {p.imgsz[0]}x{p.imgsz[1]}, {p.epochs} epochs, batch "
             f"{p.batch}, {p.optimizer} lr {p.lr:g}, validation every {p.val_every} epochs; "
             "best checkpoint by val mAP-50 evaluated on test"),
            "- augmentation (over the training config's defaults): "
            + (", ".join(f"{k} {v}" for k, v in p.augment.items()) or "the defaults"),
            "- loss (over the reference's): " + (", ".join(f"{k} {v}" for k, v in p.loss.items()) or "the reference's")
            + f"; mixed precision: amp {p.amp}; memory layout: {'channels-last' if p.channels_last else 'contiguous'}",
            f"- seed: {p.seed} (`fusion demo --seed N` draws another world and training seed)"]


def _figures(out: Path, modality: str) -> list[str]:
    """A model's README section: its precision-recall curves, and per subset one of its best and one of its
    worst images (fewest, most errors)."""
    lines = [f"### {modality}", "", f"![precision-recall](eval/{modality}/pr/SUM.png)", ""]
    folder = out / "eval" / modality / "examples"
    for subset in SUBSETS:
        picks = [min(folder.glob(f"{subset}_{kind}_*.png"), default=None) for kind in ("best", "worst")]
        lines += [" ".join(f"![{e.stem}]({e.relative_to(out)})" for e in picks if e is not None)]
    return [*lines, ""]


def _write(path: Path, text: str) -> None:
    try:
        atomic_write(path, text)
    except OSError as err:
        raise fs_error(path, err) from err
