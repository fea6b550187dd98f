"""The paper's Table IV on the synthetic world: the target's position from a trained model, against the truth.

The paper flies four experiments: a straight line (LF) in good light, a
square (SF) in low light, and circles (CF) in good light and in complete
darkness, and reports the vEKF's world-frame error for the two circles
(RMSE x / y / z 0.239 / 0.391 / 0.165 m in GL, 0.398 / 0.248 / 0.162 m in
CD). Here each flight is a synthetic recording with the target's true pose
(motion capture), run through ``fusion detect`` (:func:`fusion_eval.detect.detect`)
with the static target of the paper and with the constant-velocity option;
the table gives each filter's RMSE and standard deviation per axis, those of
Algorithm 1's raw estimates, and the share of frames with an estimate, and a
Fig. 6-like plot per flight draws the truth, the vEKF and Algorithm 1's
updates over time.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from fusion_data.dataset.format import write_png
from fusion_data.rig import Rig

#: vEKF RMSE and STD (m; x, y, z) of the paper's Table IV for the flights it reports them for.
PAPER = {"CF-GL": {"rmse": (0.239, 0.391, 0.165), "std": (0.359, 0.452, 0.062)},
         "CF-CD": {"rmse": (0.398, 0.248, 0.162), "std": (0.649, 0.304, 0.156)}}
MOTIONS = ("static", "constant_velocity")
#: Seed of the first flight (the demo's plan uses seeds below 5000 per world; the others follow).
TABLE4_SEED = 9100
_COLOURS = {"truth": (40, 40, 40), "vekf": (200, 120, 20), "algorithm1": (40, 40, 220)}


class Flight(NamedTuple):
    """One of the paper's experiments: its name, light and the detector's flight."""

    name: str
    subset: str
    pattern: str


FLIGHTS = (Flight("LF-GL", "GL", "line"), Flight("SF-LL", "LL", "square"), Flight("CF-GL", "GL", "circle"),
           Flight("CF-CD", "CD", "circle"))


@dataclass(frozen=True)
class Table4Row:
    """One flight run with one target model: the errors of the vEKF and of Algorithm 1, the estimate share."""

    flight: str
    motion: str
    vekf: dict | None
    algorithm1: dict | None
    estimate_fraction: float
    fps: float

    def cells(self) -> list[str]:
        def trio(d: dict | None, key: str) -> str:
            return " / ".join(f"{v:.3f}" for v in d[key]) if d else "-"
        paper = PAPER.get(self.flight)
        return [self.flight, self.motion, trio(self.vekf, "rmse"), trio(self.vekf, "std"),
                " / ".join(f"{v:.3f}" for v in paper["rmse"]) if paper else "-", trio(self.algorithm1, "rmse"),
                f"{100 * self.estimate_fraction:.0f}", f"{self.fps:.1f}"]


HEADER = ["flight", "target model", "vEKF RMSE x / y / z (m)", "vEKF STD x / y / z (m)", "paper's vEKF RMSE",
          "Algorithm 1 RMSE x / y / z (m)", "frames with an estimate (%)", "frames/s (whole run)"]


def table4(model: Path, out: Path, seconds: float, seed: int, motions: Sequence[str] = MOTIONS,
           progress: bool = False, say: Callable[[str], None] = lambda s: None) -> list[Table4Row]:
    """Synthesise the four flights (once), run ``fusion detect`` with ``model`` and each target model, plot.

    A flight already detected (its ``summary.json`` there) is not run again, so a stopped run continues.
    """
    from fusion_data.rig import load_rig

    rig = load_rig("bit-mid40-zed2")
    rows = []
    for flight, rec in zip(FLIGHTS, _recordings(out / "recordings", seconds, seed, progress), strict=True):
        for motion in motions:
            folder = out / f"{flight.name}-{motion}"
            if not (folder / "summary.json").is_file():
                _detect(rec, model, folder, rig, motion, progress)
            rows.append(_row(flight, motion, folder))
            say(f"      {flight.name} ({motion}): vEKF RMSE {rows[-1].cells()[2]} m")
        plot_flight(out / f"{flight.name}.png", out / f"{flight.name}-{motions[0]}", flight.name)
    return rows


def markdown(rows: Sequence[Table4Row]) -> str:
    """The table as Markdown."""
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "---|" * len(HEADER)]
    lines += ["| " + " | ".join(r.cells()) + " |" for r in rows]
    return "\n".join(lines)


def _recordings(folder: Path, seconds: float, seed: int, progress: bool) -> list[Path]:
    """The recordings of :data:`FLIGHTS` (seeds ``seed``, ``seed + 1``, ...), written unless they are there."""
    from fusion_data.dataset.sidecar import truth_path
    from fusion_data.synth.batch import synthesize_many
    from fusion_data.synth.config import SynthConfig

    paths = [folder / f"{flight.name.lower()}.bag" for flight in FLIGHTS]
    synthesize_many([(SynthConfig(scenario=flight.subset, flight=flight.pattern, seed=seed + i, duration_s=seconds,
                                  image="jpeg"), path)
                     for i, (flight, path) in enumerate(zip(FLIGHTS, paths, strict=True))
                     if not (path.exists() and truth_path(path).exists())], progress)
    return paths


def _detect(rec: Path, model: Path, folder: Path, rig: Rig, motion: str, progress: bool) -> None:
    from fusion_eval.detect import DetectOptions, detect

    detect([rec], model, folder, rig, None, DetectOptions(motion=motion), progress=progress)


def _row(flight: Flight, motion: str, folder: Path) -> Table4Row:
    doc = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
    table: dict = next(iter((doc.get("table4") or {}).values()), {})
    return Table4Row(flight.name, motion, table.get("vekf"), table.get("algorithm1"), doc["estimate_fraction"],
                     doc["frames_per_s"])


def plot_flight(path: Path, folder: Path, title: str, size: tuple[int, int] = (900, 600)) -> None:
    """Fig. 6's last panel: the target's x, y, z over time, truth, vEKF and Algorithm 1's updates (OpenCV)."""
    jsonl = folder / "detections.jsonl"
    series = {"truth": _jsonl(jsonl, "truth"), "vekf": _track(folder / "track.csv"),
              "algorithm1": _jsonl(jsonl, "algorithm1")}
    t0 = min((s[0][0] for s in series.values() if len(s[0])), default=0.0)
    t_end = max((s[0][-1] for s in series.values() if len(s[0])), default=t0 + 1)
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    panel = (h - 60) // 3
    for axis, name in enumerate("xyz"):
        top = 30 + axis * panel
        _panel(img, top, panel - 10, w, series, axis, (t0, t_end), name)
    cv2.putText(img, f"{title}: the target's world position over {t_end - t0:.0f} s:", (10, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    for i, (key, label) in enumerate((("truth", "truth"), ("vekf", "vEKF"), ("algorithm1", "Algorithm 1"))):
        cv2.putText(img, label, (420 + 110 * i, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _COLOURS[key], 1)
    write_png(path, img)


def _panel(img: np.ndarray, top: int, height: int, width: int, series: dict, axis: int, span: tuple[float, float],
           name: str) -> None:
    """One axis over time; each series a polyline (Algorithm 1's updates as dots); the range from the truth
    and the vEKF (a far-off raw estimate is drawn at the panel's edge)."""
    t0, t_end = span
    values = np.concatenate([series[k][1][:, axis] for k in ("truth", "vekf") if len(series[k][1])]
                            or [np.zeros(1)])
    lo, hi = float(values.min()) - 0.2, float(values.max()) + 0.2
    left, right = 60, width - 20

    def px(t: float, v: float) -> tuple[int, int]:
        v = min(max(v, lo), hi)
        return (round(left + (t - t0) / max(t_end - t0, 1e-9) * (right - left)),
                round(top + (hi - v) / max(hi - lo, 1e-9) * height))

    cv2.rectangle(img, (left, top), (right, top + height), (200, 200, 200), 1)
    cv2.putText(img, f"{name} [{lo:.1f}, {hi:.1f}] m", (5, top + height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1)
    for key, (t, v) in series.items():
        pts = [px(a, b[axis]) for a, b in zip(t, v, strict=True)]
        if key == "algorithm1":
            for p in pts:
                cv2.circle(img, p, 2, _COLOURS[key], -1)
        elif len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, _COLOURS[key], 1)


def _track(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    t = np.array([int(r["stamp_ns"]) * 1e-9 for r in rows])
    return t, np.array([[float(r[k]) for k in "xyz"] for r in rows]).reshape(-1, 3)


def _jsonl(path: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    """The frames' world positions under ``key`` of detections.jsonl (``algorithm1``: Algorithm 1's raw
    estimates; ``truth``: the target's true pose), where the line has one."""
    lines = [json.loads(x) for x in path.read_text(encoding="utf-8").splitlines()]
    kept = [x for x in lines if x.get(key) is not None]
    return (np.array([x["stamp_ns"] * 1e-9 for x in kept]),
            np.array([x[key] for x in kept], np.float64).reshape(-1, 3))
