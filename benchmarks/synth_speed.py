"""How fast `fusion synth` records compared with real time, on one core.

Writes recordings of a given duration for every scenario, flight and layout
asked for, and prints wall time, the real-time factor (recording seconds per
wall second; > 1 is faster than real time) and the size per minute of each
format. The issue's requirement: a 30 s recording in at most 30 s on one core.

    OMP_NUM_THREADS=1 python benchmarks/synth_speed.py --duration 30
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from fusion_data.synth.config import SynthConfig, WorldOptions
from fusion_data.synth.recorder import synthesize


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="recording length (s)")
    ap.add_argument("--layouts", default="field,street,forest,hangar")
    ap.add_argument("--scenarios", default="GL,LL,CD,GL-D")
    ap.add_argument("--flights", default="hover,circle")
    ap.add_argument("--formats", default="bag", help="formats to time (bag,mcap,db3,mcap-ros1)")
    ap.add_argument("--image", default="raw", choices=["raw", "jpeg"])
    ap.add_argument("--seed", type=int, default=0)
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
                        out = Path(tmp) / f"{fmt}-{layout}-{scen}-{flight}{'.bag' if fmt == 'bag' else '.mcap' if fmt == 'mcap-ros1' else ''}"
                        t0 = time.perf_counter()
                        s = synthesize(cfg, out)
                        wall = time.perf_counter() - t0
                        factor = args.duration / wall
                        factors.append(factor)
                        mb_min = s.bytes / 1e6 * 60 / args.duration
                        print(f"{fmt:9} {layout:7} {scen:5} {flight:7} {wall:7.2f} {factor:7.2f} {mb_min:8.1f}",
                              flush=True)
    print(f"median real-time factor {statistics.median(factors):.2f}, worst {min(factors):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
