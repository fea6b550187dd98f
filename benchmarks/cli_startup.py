"""How fast ``fusion --help`` answers, against a bare Python start in the same run.

The command line imports its heavy modules (numpy, OpenCV, torch) inside the
commands, so that help, ``--version`` and usage errors answer at once; the
tests check that nothing heavy is imported, this script times what the user
waits. Each command runs in a fresh process (the file cache warmed by one run
first); medians over ``--repeats`` runs. The target: ``fusion --help`` under
1 s on a 2-core CPU.

    python benchmarks/cli_startup.py --repeats 7
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

COMMANDS = {
    "python -c pass (baseline)": [sys.executable, "-c", "pass"],
    "fusion --help": [sys.executable, "-m", "fusion_cli.cli", "--help"],
    "fusion --version": [sys.executable, "-m", "fusion_cli.cli", "--version"],
    "fusion synth --help": [sys.executable, "-m", "fusion_cli.cli", "synth", "--help"],
    "fusion train x --batch 0 (usage error)": [sys.executable, "-m", "fusion_cli.cli", "train", "x", "--batch", "0"],
}


def median_seconds(cmd: list[str], repeats: int) -> float:
    """Median wall time of ``repeats`` runs of ``cmd`` (after one untimed run)."""
    subprocess.run(cmd, capture_output=True, check=False)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        subprocess.run(cmd, capture_output=True, check=False)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per command")
    args = parser.parse_args()
    rows = {name: median_seconds(cmd, args.repeats) for name, cmd in COMMANDS.items()}
    base = rows["python -c pass (baseline)"]
    print(f"median of {args.repeats} runs, each a fresh process\n")
    print("| command | median s | over bare Python s |\n|---|---|---|")
    for name, seconds in rows.items():
        print(f"| {name} | {seconds:.3f} | {seconds - base:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
