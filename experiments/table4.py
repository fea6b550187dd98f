"""The paper's Table IV on the synthetic world: a trained model's target position against the truth.

Four synthetic flights like the paper's (LF in GL, SF in LL, CF in GL, CF in
CD), each through ``fusion detect`` with the paper's static-target vEKF and
with the constant-velocity option; the vEKF's and Algorithm 1's RMSE and
standard deviation per axis in the world frame, next to the paper's vEKF
figures for the two circles, and a Fig. 6-like plot per flight
(:mod:`fusion_pipeline.table4`).

    python experiments/table4.py --model runs/demo/runs/fused/best.pt --out runs/table4 [--seconds 20] [--seed 9100]

Finished flights are not run again (rerun the same command after a stop).
Prints the table and writes it to OUT/table4.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fusion_pipeline.table4 import TABLE4_SEED, markdown, table4

from fusion_data.errors import FusionError, Interrupted


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="a fused checkpoint (or ONNX / TorchScript)")
    parser.add_argument("--out", type=Path, default=Path("runs/table4"))
    parser.add_argument("--seconds", type=float, default=20.0, help="length of each flight")
    parser.add_argument("--seed", type=int, default=TABLE4_SEED, help="seed of the first flight (the others follow)")
    args = parser.parse_args()
    try:
        rows = table4(args.model, args.out, args.seconds, args.seed, say=print)
    except KeyboardInterrupt:
        print("table4: interrupted; run the same command to continue", file=sys.stderr)
        return 130
    except (FusionError, Interrupted) as err:
        print(f"table4: error: {err}", file=sys.stderr)
        return 2
    text = (f"Table IV on the synthetic world ({args.model}, {args.seconds:g} s flights, seed {args.seed}):\n\n"
            + markdown(rows) + "\n")
    (args.out / "table4.md").write_text(text, encoding="utf-8")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
