"""How fast `fusion synth` records compared with real time, on one core.

Writes recordings of a given duration for every scenario, flight and layout
asked for, and prints wall time, the real-time factor (recording seconds per
wall second; > 1 is faster than real time) and the size per minute of each
format. The requirement: a 30 s recording in at most 30 s on one core.

``--kernels`` also times the LiDAR's ray cast (10,000 beams, one 0.1 s
window, forest layout) with the compiled kernel against the vectorised numpy
reference of shapes.py, in the same run.

    OMP_NUM_THREADS=1 taskset -c 1 python benchmarks/synth_speed.py --duration 30 --kernels
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fusion_data.synth.config import FORMAT_SUFFIX, SynthConfig, WorldOptions
from fusion_data.synth.lidar import rosette_directions
from fusion_data.synth.recorder import synthesize
from fusion_data.synth.scene import Scene
from fusion_data.synth.shapes import INTERSECT, ray_sphere_candidates
from fusion_data.synth.world import build_world

#: The file suffix of each recording format (ROS2 bags are folders, without one).


def _numpy_cast(scene: Scene, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The baseline: the static world cast shape by shape with the numpy reference intersections."""
    best = np.full(len(d), np.inf)
    for k, shape in enumerate(scene.shapes):
        if shape is None or scene.owner[k] != "world":  # index 0 is the ground plane, not a shape
            continue
        cand = np.nonzero(ray_sphere_candidates(o, d, shape.t, shape.radius))[0]
        if len(cand):
            t = INTERSECT[shape.kind]((o[cand] - shape.t) @ shape.R, d[cand] @ shape.R, shape.size)
            best[cand] = np.minimum(best[cand], t)
    return best


def bench_kernels(repeats: int = 15) -> None:
    """Median time of one 10,000-beam LiDAR window: compiled kernel vs numpy reference."""
    world = build_world("GL", "hover", 0, "forest")
    world.bodies = {}  # the static world only, as both paths see it
    scene = Scene(world)
    times = 1.0 + np.arange(10_000) * 1e-5
    R, p = world.detector.pose_dense(times)
    d = np.einsum("nij,nj->ni", R, rosette_directions(times, 38.4))
    o = p.copy()
    kernel_t, numpy_t = [], []
    scene.cast(o, d, times)  # compile / load the kernel before timing
    for _ in range(repeats):
        t0 = time.perf_counter()
        hits = scene.cast(o, d, times)
        kernel_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        ref = _numpy_cast(scene, o, d)
        numpy_t.append(time.perf_counter() - t0)
    shapes_hit = hits.shape > 0
    assert np.allclose(hits.t[shapes_hit], ref[shapes_hit]), "kernel and reference disagree"
    k, n = statistics.median(kernel_t) * 1e3, statistics.median(numpy_t) * 1e3
    print(f"LiDAR cast, 10k beams, forest: numpy reference {n:.1f} ms, compiled kernel {k:.1f} ms "
          f"(median of {repeats}), speed-up {n / k:.1f}x")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="recording length (s)")
    ap.add_argument("--layouts", default="field,street,forest,hangar")
    ap.add_argument("--scenarios", default="GL,LL,CD,GL-D")
    ap.add_argument("--flights", default="hover,circle")
    ap.add_argument("--formats", default="bag", help="formats to time (bag,mcap,db3,mcap-ros1)")
    ap.add_argument("--image", default="raw", choices=["raw", "jpeg"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kernels", action="store_true", help="also time the LiDAR kernel against numpy")
    args = ap.parse_args(argv)
    print(f"threads: OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, cpus={os.cpu_count()}")
    print(f"{'format':9} {'layout':7} {'scen':5} {'flight':7} {'wall s':>7} {'x real':>7} {'MB/min':>8}")
    factors = []
    with tempfile.TemporaryDirectory() as tmp:
        for fmt in args.formats.split(","):
            for layout in args.layouts.split(","):
                for scen in args.scenarios.split(","):
                    for flight in args.flights.split(","):
                        cfg = SynthConfig(scenario=scen, flight=flight, duration_s=args.duration, seed=args.seed,
                                          format=fmt, image=args.image, world=WorldOptions(layout=layout))
                        out = Path(tmp) / f"{fmt}-{layout}-{scen}-{flight}{FORMAT_SUFFIX.get(fmt, '')}"
                        t0 = time.perf_counter()
                        s = synthesize(cfg, out)
                        wall = time.perf_counter() - t0
                        factor = args.duration / wall
                        factors.append(factor)
                        mb_min = s.bytes / 1e6 * 60 / args.duration
                        print(f"{fmt:9} {layout:7} {scen:5} {flight:7} {wall:7.2f} {factor:7.2f} {mb_min:8.1f}",
                              flush=True)
    print(f"median real-time factor {statistics.median(factors):.2f}, worst {min(factors):.2f}")
    if args.kernels:
        bench_kernels()
    return 0


if __name__ == "__main__":
    sys.exit(main())
