"""Draw one frame of each scenario with the LiDAR points projected over it: docs/synth-scenarios.jpg.

Records a short flight per scenario with ``fusion synth``'s library call,
reads it back with rosbags, projects the last 0.2 s of LiDAR returns into the
image with OpenCV (each point moved into the camera with the recorded poses
of its own time) and draws the ground-truth box of the sidecar.

    python docs/scenarios.py [--out docs/synth-scenarios.jpg] [--seed 3]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np
from rosbags.highlevel import AnyReader

from fusion_data.dataset.sidecar import load_truth
from fusion_data.ingest.typestore import typestore
from fusion_data.preprocess.geometry import invert, quat_to_rot
from fusion_data.rig import load_rig
from fusion_data.subsets import SUBSETS
from fusion_data.synth.config import SynthConfig
from fusion_data.synth.recorder import synthesize


def _stamp(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def frame_with_points(path: Path, truth: dict, frame_index: int, window_ns: int = 200_000_000) -> np.ndarray:
    """The BGR image of one frame with LiDAR points (coloured by range) and the truth boxes drawn on it."""
    rig = load_rig("bit-mid40-zed2")
    T_cam_lidar = rig.extrinsics.T_cam_lidar.matrix()
    T_body_lidar = rig.extrinsics.T_body_lidar.matrix()
    poses, scans, image = [], [], None
    frame = truth["frames"][frame_index]
    with AnyReader([path], default_typestore=typestore("ros1")) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == rig.topics.pose:
                m = reader.deserialize(raw, conn.msgtype)
                o = m.pose.orientation
                poses.append((_stamp(m), [m.pose.position.x, m.pose.position.y, m.pose.position.z],
                              [o.x, o.y, o.z, o.w]))
            elif conn.topic == rig.topics.lidar:
                scans.append(reader.deserialize(raw, conn.msgtype))
            elif conn.topic == rig.topics.camera:
                m = reader.deserialize(raw, conn.msgtype)
                if _stamp(m) == frame["stamp_ns"]:
                    image = np.asarray(m.data).reshape(m.height, m.width, 4)[..., :3].copy()
    t_pose = np.array([p[0] for p in poses])

    def T_world_body(t: int) -> np.ndarray:
        i = int(np.argmin(np.abs(t_pose - t)))
        T = np.eye(4)
        T[:3, :3] = quat_to_rot(np.array(poses[i][2]))
        T[:3, 3] = poses[i][1]
        return T

    t_f = frame["stamp_ns"]
    T_cam_world = T_cam_lidar @ invert(T_body_lidar) @ invert(T_world_body(t_f))
    pts = []
    for msg in scans:
        if not (t_f - window_ns <= msg.timebase <= t_f):
            continue
        xyz = np.array([[p.x, p.y, p.z] for p in msg.points])
        xyz = xyz[np.linalg.norm(xyz, axis=1) > 0]
        T = T_cam_world @ T_world_body(msg.timebase) @ T_body_lidar
        pts.append(xyz @ T[:3, :3].T + T[:3, 3])
    cam_pts = np.concatenate(pts)
    cam_pts = cam_pts[cam_pts[:, 2] > 0.2]
    uv, _ = cv2.projectPoints(cam_pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), rig.camera.K, np.zeros(5))
    uv = uv.reshape(-1, 2)
    rng = np.linalg.norm(cam_pts, axis=1)
    colours = cv2.applyColorMap(np.clip(255 * (1 - rng / 25), 0, 255).astype(np.uint8)[:, None], cv2.COLORMAP_JET)
    out = image.copy()
    for (u, v), c in zip(uv, colours[:, 0], strict=True):
        if 0 <= u < out.shape[1] and 0 <= v < out.shape[0]:
            out[int(v), int(u)] = c
    for obj in frame["objects"]:
        if obj["box"]:
            x0, y0, x1, y1 = obj["box"]
            colour = (0, 255, 0) if obj["class"] == "target" else (0, 165, 255)
            cv2.rectangle(out, (int(x0), int(y0)), (int(np.ceil(x1)), int(np.ceil(y1))), colour, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).with_name("synth-scenarios.jpg"))
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    tiles = []
    with tempfile.TemporaryDirectory() as tmp:
        for scenario in SUBSETS:
            s = synthesize(SynthConfig(scenario=scenario, flight="circle", duration_s=1.2, seed=args.seed),
                           Path(tmp) / f"{scenario}.bag")
            img = frame_with_points(s.path, load_truth(s.truth), frame_index=10)
            cv2.putText(img, scenario, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2)
            tiles.append(img)
    grid = np.vstack([np.hstack(tiles[:2]), np.hstack(tiles[2:])])
    cv2.imwrite(str(args.out), grid, [cv2.IMWRITE_JPEG_QUALITY, 92])
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
