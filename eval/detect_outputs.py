"""The files ``fusion detect`` writes, each as frames come so that a stopped run leaves whole lines.

- ``detections.jsonl``: one line per camera frame: recording, stamp, the
  sample id a dataset of the same recording would give the frame, the boxes
  (pixels, edge coordinates: the image spans 0..W), score, class, the
  Gaussian sigmas (x, y in image pixels; w, h as the network gives them), the
  target's world position (``position``: the vEKF's, or without it
  Algorithm 1's), Algorithm 1's own (``algorithm1``) and the truth where the
  recording has it (``truth``), why a frame was skipped
  (``skip``: no XYZ image, as a build would skip it) and why its box gave no
  position (``miss``);
- ``track.csv``: the vEKF's estimate of the target in the world frame over
  time, a row per prediction and per update, with the diagonal of its
  covariance;
- ``detections.coco.json`` (at the end): COCO results, ``image_id`` the
  frame's line number in ``detections.jsonl`` (from 1), with its sample id;
- ``summary.json`` (at the end): frames, time per stage, frames per second,
  and Table IV where the recording has the target's true pose;
- ``--video FILE.mp4``: the camera with the boxes, their sigmas and the
  estimated position, the XYZ image as an inset;
- ``--mcap FILE.mcap`` (:mod:`fusion_eval.detect_mcap`): the run as a
  recording Foxglove opens: image, boxes, cloud, estimate, truth, track, TF.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import cv2
import numpy as np

from fusion_data.errors import InputError
from fusion_data.files import atomic_write, fs_error
from fusion_data.preprocess.pipeline import FrameXYZ

if TYPE_CHECKING:
    from fusion_eval.detect import DetectSummary
    from fusion_eval.detect_mcap import McapOutput
    from fusion_eval.detect_track import Estimate

TRACK_COLUMNS = ("recording", "stamp_ns", "x", "y", "z", "var_x", "var_y", "var_z", "kind")
#: The XYZ inset's share of the video frame's width.
INSET = 0.3


class Outputs:
    """The open output files of one run (a context manager: everything is closed, whole, on any exit)."""

    def __init__(self, out: Path, classes: list[str], video: Path | None, fps: float,
                 mcap: McapOutput | None = None) -> None:
        self.out, self.classes, self.video_path, self.fps, self.mcap = out, classes, video, fps, mcap
        self.lines = 0
        self.coco: list[dict[str, Any]] = []
        self.tables: dict[str, dict] = {}
        self.damage: list[str] = []
        self._jsonl: IO[str] | None = None
        self._csv: IO[str] | None = None
        self._track: Any = None
        self._video: cv2.VideoWriter | None = None

    def __enter__(self) -> Outputs:
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            self._jsonl = open(self.out / "detections.jsonl", "w", encoding="utf-8")
            self._csv = open(self.out / "track.csv", "w", encoding="utf-8", newline="")
        except OSError as err:
            raise fs_error(self.out, err, "cannot write the detect outputs") from err
        self._track = csv.writer(self._csv, lineterminator="\n")
        self._track.writerow(TRACK_COLUMNS)
        if self.mcap is not None:
            self.mcap.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        for f in (self._jsonl, self._csv):
            if f is not None:
                f.close()
        if self._video is not None:
            self._video.release()
        if self.mcap is not None:
            self.mcap.__exit__(*exc)

    def frame(self, recording: str, stamp_ns: int, sid: str, det: np.ndarray, est: Estimate | None,
              skip: str | None, miss: str | None = None, bgr: np.ndarray | None = None,
              xyz: FrameXYZ | None = None) -> None:
        """One camera frame's line (and its video frame): its positions (``est``), ``skip``, why the frame was
        not run (no XYZ), ``miss``, why Algorithm 1 found no position for its box."""
        self.lines += 1
        boxes = [{"box": [round(v, 2) for v in d[:4]], "score": round(d[4], 4), "class": int(d[5]),
                  "class_name": self.classes[int(d[5])] if int(d[5]) < len(self.classes) else str(int(d[5])),
                  "sigma": [round(v, 4) for v in d[6:10]]} for d in det.tolist()]
        world = None if est is None else est.world
        line = {"recording": recording, "stamp_ns": int(stamp_ns), "sample_id": sid, "detections": boxes,
                "position": _xyz(world), "algorithm1": _xyz(None if est is None else est.raw),
                "truth": _xyz(None if est is None else est.truth), "skip": skip, "miss": miss}
        self._write(self._jsonl, json.dumps(line) + "\n")
        for b in boxes:
            x0, y0, x1, y1 = b["box"]
            self.coco.append({"image_id": self.lines, "sample_id": sid, "category_id": b["class"] + 1,
                              "bbox": [x0, y0, round(x1 - x0, 2), round(y1 - y0, 2)], "score": b["score"],
                              "sigmas": b["sigma"]})
        if self.video_path is not None and bgr is not None:
            self._video_frame(bgr, xyz, det, world)

    def track(self, recording: str, stamp_ns: int, position: np.ndarray, variance: np.ndarray, kind: str) -> None:
        """One row of the vEKF's world-frame estimate (``kind``: predict or update)."""
        row = [recording, int(stamp_ns), *(f"{v:.4f}" for v in position), *(f"{v:.6f}" for v in variance), kind]
        self._track.writerow(row)
        if self._csv is not None:
            self._csv.flush()
        if self.mcap is not None:
            self.mcap.track(stamp_ns, position, variance, kind, recording)

    def finish(self, summary: DetectSummary) -> dict | None:
        """Write the COCO results and summary.json; Table IV of every recording that has the target's truth."""
        atomic_write(self.out / "detections.coco.json", json.dumps(self.coco).encode())
        doc = {"frames": summary.frames, "with_detection": summary.with_detection,
               "with_estimate": summary.with_estimate,
               "estimate_fraction": summary.with_estimate / max(summary.frames, 1),
               "wall_s": summary.wall_s, "frames_per_s": summary.fps,
               "seconds": summary.seconds, "ms_per_frame": {k: 1000 * v / max(summary.frames, 1)
                                                            for k, v in summary.seconds.items()},
               "skipped": summary.skipped, "damage": self.damage, "table4": self.tables or None}
        atomic_write(self.out / "summary.json", json.dumps(doc, indent=1).encode())
        return self.tables or None

    def _write(self, f: IO[str] | None, text: str) -> None:
        if f is None:
            return
        try:
            f.write(text)
            f.flush()
        except OSError as err:
            raise fs_error(Path(f.name), err) from err

    def _video_frame(self, bgr: np.ndarray, xyz: FrameXYZ | None, det: np.ndarray, world: np.ndarray | None) -> None:
        """Boxes with their centre's sigma ellipse, the estimate as text, the XYZ range as an inset."""
        img = bgr.copy()
        for d in det:
            x0, y0, x1, y1 = (round(v) for v in d[:4])
            cv2.rectangle(img, (x0, y0), (x1, y1), (0, 255, 0), 1)
            centre = (round((d[0] + d[2]) / 2), round((d[1] + d[3]) / 2))
            axes = (max(1, round(2 * d[6])), max(1, round(2 * d[7])))
            cv2.ellipse(img, centre, axes, 0, 0, 360, (0, 200, 255), 1)
            cv2.putText(img, f"{d[4]:.2f}", (x0, max(10, y0 - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 255, 0), 1)
        if world is not None:
            cv2.putText(img, "target (world) {:.2f} {:.2f} {:.2f} m".format(*tuple(world)), (5, img.shape[0] - 8),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
        if xyz is not None:
            _inset(img, xyz)
        if self._video is None:
            fourcc = cv2.VideoWriter.fourcc(*"mp4v")
            self._video = cv2.VideoWriter(str(self.video_path), fourcc, max(self.fps, 1.0),
                                          (img.shape[1], img.shape[0]))
            if not self._video.isOpened():
                raise InputError(f"{self.video_path}: OpenCV cannot write an mp4v video there")
        self._video.write(img)


def _xyz(p: np.ndarray | None) -> list[float] | None:
    return None if p is None else [round(float(v), 4) for v in p]


def _inset(img: np.ndarray, xyz: FrameXYZ) -> None:
    """The XYZ image's range, coloured, in the top-right corner of ``img`` (in place)."""
    rng = np.linalg.norm(xyz.xyz, axis=2)
    top = float(rng[xyz.valid].max()) if xyz.valid.any() else 1.0
    grey = np.where(xyz.valid, 255 - np.clip(rng / max(top, 1e-6) * 255, 0, 255), 0).astype(np.uint8)
    colour = cv2.applyColorMap(grey, cv2.COLORMAP_JET)
    colour[~xyz.valid] = 0
    w = max(8, int(img.shape[1] * INSET))
    h = max(8, round(w * img.shape[0] / img.shape[1]))
    img[:h, -w:] = cv2.resize(colour, (w, h), interpolation=cv2.INTER_NEAREST)

