"""The names of the up-sampling methods (section III-A of the paper), spelt once.

A leaf without numba, so the command line and the configs can name the
methods without loading the compiled loops of ``fusion_data.preprocess.upsample``.
"""

from __future__ import annotations

from typing import Literal, get_args

Method = Literal["original", "reordered", "discretized"]
"""original: the paper's per-pixel search; reordered: its "smooth" re-ordering; discretized: kernel on a grid."""

METHODS: tuple[Method, ...] = get_args(Method)
