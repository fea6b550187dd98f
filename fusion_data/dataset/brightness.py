"""A lighting subset guessed from image brightness, for recordings the user has not tagged.

The build refuses an untagged recording; its error suggests a subset from the
grey level of a dozen frames spread over the recording (GL, LL or CD: a
distractor-only recording, GL-D, needs a person to say so).
"""

from __future__ import annotations

import cv2
import numpy as np

from fusion_data.dataset.topics import require_camera
from fusion_data.errors import FusionError
from fusion_data.ingest.decode import image_to_bgr
from fusion_data.ingest.recording import Recording
from fusion_data.rig import Rig
from fusion_data.subsets import Subset


def brightness_stats(paths: list[str], rig: Rig, frames: int = 12) -> dict[str, float]:
    """Mean and percentiles of the grey level of up to ``frames`` images spread over a recording."""
    with Recording(paths) as rec:
        topic = require_camera(rec, rig)
        every = max(rec.topics[topic].count // frames, 1)
        values = []
        for i, msg in enumerate(rec.messages([topic])):
            if i % every:
                continue
            try:
                _, bgr = image_to_bgr(rec.deserialize(msg))
            except FusionError:
                continue
            values.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
            if len(values) >= frames:
                break
    if not values:
        return {"frames": 0, "mean": float("nan"), "p10": float("nan"), "p90": float("nan")}
    allpx = np.concatenate([v.ravel() for v in values])
    return {"frames": len(values), "mean": float(allpx.mean()), "p10": float(np.percentile(allpx, 10)),
            "p90": float(np.percentile(allpx, 90))}


def suggest_subset(stats: dict[str, float]) -> Subset:
    """A lighting subset from image brightness: bright is GL, dim LL, near black CD (GL-D needs a person)."""
    if stats["mean"] >= 60:
        return "GL"
    if stats["mean"] >= 12:
        return "LL"
    return "CD"
