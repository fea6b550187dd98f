"""The rows of the paper's Table III and how each pools the test subsets.

GL, LL and CD are the three lighting subsets; SUM pools the detections and
ground truth of GL, LL and CD into one AP computation; GL-D+SUM pools every
image, so the distractor-only GL-D images, which hold no target, add only
false positives and can only lower it.

SUM is a pooled AP, not the mean of the three rows: the paper's numbers say
so. Vision-only has GL 84.64, LL 94.29, CD 39.61 and SUM 80.66; the mean of
the three rows would be 72.85. (Fused: 98.51, 97.59, 99.86, mean 98.65, SUM
98.50; LiDAR-only: mean 98.81, SUM 98.76.) The pooled AP sits between the
rows, weighted by how many targets and detections each subset holds.
"""

from __future__ import annotations

LIT = ("GL", "LL", "CD")
ROWS: dict[str, tuple[str, ...]] = {
    "GL": ("GL",),
    "LL": ("LL",),
    "CD": ("CD",),
    "SUM": ("GL", "LL", "CD"),
    "GL-D+SUM": ("GL", "LL", "CD", "GL-D"),
}


def rows_for(present: set[str]) -> dict[str, tuple[str, ...]]:
    """The rows computable from the subsets present, each with the subsets it pools (those present)."""
    out: dict[str, tuple[str, ...]] = {s: (s,) for s in LIT if s in present}
    lit = tuple(s for s in LIT if s in present)
    if lit:
        out["SUM"] = lit
    if "GL-D" in present:
        out["GL-D+SUM"] = (*lit, "GL-D")
    return out
