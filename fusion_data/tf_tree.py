"""The TF tree of a recording: which frames are connected, and the transform along the chain between two.

tf2's convention: a ``TransformStamped`` with ``header.frame_id`` = parent and
``child_frame_id`` = child is ``T_parent_child`` (it maps points from the
child frame into the parent frame). The transform between any two frames of
one tree is composed along the path through their lowest common ancestor:
up from the source, then down to the target (those edges inverted).

Transforms on ``/tf_static`` are fixed by definition. One on ``/tf`` counts as
fixed when it never changes over the messages read (ROS1's
``static_transform_publisher`` repeats its transform on ``/tf``), and as
moving otherwise: a chain through a moving edge (the body in the world, a
gimbal) is no extrinsic calibration. The rig tools (``fusion rig init`` and
``rig check``) read the extrinsics from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fusion_data.ingest.recording import Recording
from fusion_data.preprocess.geometry import invert, make_T, quat_to_rot

#: The message types that carry TF.
TF_TYPES = ("tf2_msgs/msg/TFMessage", "tf/msg/tfMessage")
#: How much of ``/tf`` is read (ns after the recording's start): enough to tell fixed from moving edges.
TF_WINDOW_NS = 3_000_000_000
#: Most ``/tf`` messages read.
TF_MAX_MESSAGES = 2000
#: Two readings of one edge that differ by more than this (metres, or rotation matrix entries) are a motion.
MOVE_TOLERANCE = 1e-6


@dataclass
class Edge:
    """One parent -> child transform: ``T`` is T_parent_child; ``topic`` the TF topic it came from."""

    parent: str
    T: np.ndarray
    static: bool
    topic: str
    moved: bool = False

    @property
    def fixed(self) -> bool:
        """Whether the edge is a fixed mounting (from /tf_static, or unchanged on /tf)."""
        return self.static or not self.moved


@dataclass
class Chain:
    """The transform between two frames: ``T`` = T_target_source, the frames walked, the topics read."""

    T: np.ndarray
    frames: list[str]
    fixed: bool
    topics: list[str]

    def describe(self) -> str:
        """``a <- b <- c (from /tf_static)``: the path from the target back to the source."""
        return " <- ".join(self.frames) + f" (from {', '.join(self.topics)})"


def frame_name(frame_id: str) -> str:
    """A frame id as tf2 compares it: without ROS1's leading slash."""
    return frame_id.lstrip("/")


@dataclass
class TfTree:
    """The edges of a TF tree, one per child frame (tf2 gives each frame one parent)."""

    edges: dict[str, Edge] = field(default_factory=dict)

    def add(self, parent: str, child: str, T: np.ndarray, static: bool, topic: str) -> None:
        """Record ``T_parent_child``; a later different reading of a /tf edge marks it as moving."""
        parent, child = frame_name(parent), frame_name(child)
        old = self.edges.get(child)
        if old is None or old.parent != parent or static:
            self.edges[child] = Edge(parent, np.asarray(T, dtype=np.float64), static, topic)
        elif not old.static and np.abs(old.T - T).max() > MOVE_TOLERANCE:
            old.moved = True

    def ancestors(self, frame: str) -> list[str]:
        """``frame`` and its parents up to the root of its tree."""
        out = [frame_name(frame)]
        while out[-1] in self.edges and self.edges[out[-1]].parent not in out:
            out.append(self.edges[out[-1]].parent)
        return out

    def chain(self, target: str, source: str) -> Chain | None:
        """T_target_source along the tree, or None when the frames are not connected."""
        up_t, up_s = self.ancestors(target), self.ancestors(source)
        common = next((f for f in up_s if f in up_t), None)
        if common is None:
            return None
        down = up_t[: up_t.index(common)]  # target's side, below the common frame
        up = up_s[: up_s.index(common)]  # source's side
        T_common_source, T_common_target = self._to_ancestor(up), self._to_ancestor(down)
        edges = [self.edges[f] for f in down + up]
        frames = [*down, common, *up[::-1]]
        topics = sorted({e.topic for e in edges})
        return Chain(invert(T_common_target) @ T_common_source, frames, all(e.fixed for e in edges), topics)

    def _to_ancestor(self, path: list[str]) -> np.ndarray:
        """T_ancestor_frame for ``path`` = [frame, its parent, ...] (the ancestor is the last one's parent)."""
        T = np.eye(4)
        for f in path:
            T = self.edges[f].T @ T
        return T


def _transform(tr: object) -> np.ndarray:
    """T of a geometry_msgs/Transform object."""
    p, q = tr.translation, tr.rotation  # type: ignore[attr-defined]
    return make_T(quat_to_rot(np.array([q.x, q.y, q.z, q.w])), np.array([p.x, p.y, p.z]))


def read_tf(rec: Recording) -> TfTree:
    """The TF tree of a recording: all of ``/tf_static`` (and any topic ending in ``tf_static``), and the
    first :data:`TF_WINDOW_NS` of the other TF topics (at most :data:`TF_MAX_MESSAGES` messages)."""
    tree = TfTree()
    topics = [t for t, info in sorted(rec.topics.items()) if info.msgtype in TF_TYPES]
    static = [t for t in topics if t.endswith("tf_static")]
    moving = [t for t in topics if t not in static]
    for msg in rec.messages(static):
        for t in rec.deserialize(msg).transforms:  # type: ignore[attr-defined]
            tree.add(t.header.frame_id, t.child_frame_id, _transform(t.transform), True, msg.topic)
    if moving:
        stop = rec.span_ns[0] + TF_WINDOW_NS
        for n, msg in enumerate(rec.messages(moving, stop_ns=stop)):
            if n >= TF_MAX_MESSAGES:
                break
            for t in rec.deserialize(msg).transforms:  # type: ignore[attr-defined]
                tree.add(t.header.frame_id, t.child_frame_id, _transform(t.transform), False, msg.topic)
    return tree
