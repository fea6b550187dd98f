"""Moved to ``fusion_pipeline`` (the demo chain) and ``fusion_train.pool`` (parallel training).

Re-exports what ``fusion demo`` imports until the CLI imports from ``fusion_pipeline``; then this file goes.
"""

from __future__ import annotations

from fusion_pipeline.demo import run_demo
from fusion_pipeline.preset import load_preset

PRESETS = {name: load_preset(name) for name in ("quick", "default", "full")}

__all__ = ["PRESETS", "run_demo"]
