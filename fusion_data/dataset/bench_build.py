"""``fusion bench build`` as one call: the recordings, the timed builds and the label agreement, as a report.

The measurements themselves are :mod:`fusion_data.dataset.benchmark`'s; this
module chooses their inputs (the given recordings, or synthetic ones in a
temporary folder) and puts the results into a
:class:`~fusion_data.bench.BenchReport`.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from fusion_data.bench import BenchReport
from fusion_data.dataset.benchmark import format_build_table, label_agreement, run_build_bench, synth_recordings
from fusion_data.dataset.config import BuildConfig
from fusion_data.errors import InputError
from fusion_data.rig import load_rig


def build_report(recordings: Sequence[Path] = (), count: int = 2, duration: float = 10.0,
                 workers: Sequence[int] = (1, 2), rig: str = "bit-mid40-zed2", k: int = 40, repeats: int = 1,
                 labels: bool = True, say: Callable[[str], None] | None = None) -> BenchReport:
    """Build speed by worker count over ``recordings`` (default: ``count`` synthetic recordings of ``duration``
    seconds) and, with ``labels``, the automatic labels' IoU against the synthetic ground truth.

    Raises:
        InputError: ``labels`` with a rig that has no target-pose topic to label from.
    """
    cfg = BuildConfig(k=k)
    the_rig = load_rig(rig)
    target = the_rig.topics.target_pose
    if labels and target is None:
        raise InputError(f"rig {rig}: no target_pose topic to label from; use --no-labels")
    with tempfile.TemporaryDirectory() as tmp:
        paths = list(recordings)
        if not paths:
            if say is not None:
                say(f"writing {count} synthetic recordings of {duration:g} s ...")
            paths = synth_recordings(Path(tmp), count, duration)
        rows = run_build_bench(paths, the_rig, cfg, list(workers), repeats=repeats, folder=Path(tmp))
        agree = label_agreement(paths[0], the_rig, cfg, target, folder=Path(tmp)) if labels and target else None
    lines = [f"build-dataset of {len(paths)} recording(s), k = {k}, {cfg.method} gamma {cfg.gamma}, "
             f"l = {cfg.kernel}, 672x376; median of {repeats}", format_build_table(rows)]
    if agree is not None:
        lines.append(f"automatic labels of {paths[0].name}: mean IoU {agree.mean_iou:.3f} with the ground truth "
                     f"over {agree.boxes} boxes of 10 px or more ({agree.missed} missed)")
    return BenchReport({"k": k, "repeats": repeats, "recordings": len(paths)}, rows, lines,
                       {"labels": dataclasses.asdict(agree) if agree else None})
