"""The rows of the paper's Table III and how each pools the test subsets.

GL, LL and CD are the three lighting subsets; SUM pools the detections and
ground truth of GL, LL and CD into one AP computation; GL-D+SUM pools every
image, so the distractor-only GL-D images, which hold no target, add only
false positives and can only lower it.

SUM is a pooled AP, not the mean of the three rows: the paper's numbers say
so. Vision-only has GL 84.64, LL 94.29, CD 39.61 and SUM 80.66; the mean of
the three rows would be 72.85. (Fused: 98.51, 97.59, 99.86, mean 98.65, SUM
98.50; LiDAR-only: mean 98.81, SUM 98.76.) The pooled AP weighs each subset
by its targets and detections, and can fall below every row: one subset's
confident false positives rank above another's true positives.
"""

from __future__ import annotations

from collections.abc import Set

from fusion_data.subsets import SUBSETS, Subset

#: The lighting subsets, which hold the target (GL-D holds only the distractor).
_LIGHTING: tuple[Subset, ...] = tuple(s for s in SUBSETS if s != "GL-D")

ROWS: dict[str, tuple[Subset, ...]] = {
    **{s: (s,) for s in _LIGHTING},
    "SUM": _LIGHTING,
    "GL-D+SUM": SUBSETS,
}


def rows_for(present: Set[str]) -> dict[str, tuple[Subset, ...]]:
    """The rows computable from the subsets present: a row is there only when every subset it pools is (a
    SUM of GL alone would stand under a pooled row's name next to real ones)."""
    return {name: subsets for name, subsets in ROWS.items() if all(s in present for s in subsets)}
