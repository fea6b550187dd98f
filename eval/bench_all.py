"""Every benchmark of every layer, one after another, each in a process of its own (``fusion bench all``).

Each benchmark runs as ``python -m fusion_eval.bench_all NAME [--json]``, a
fresh process, so that each pins its own threads before numpy or torch is
imported, and no benchmark warms caches or kernels for the next. The sizes
(:data:`BENCH_ALL`) finish in minutes on a 2-core CPU.

This module imports nothing heavy: the child process pins its threads first.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from typing import Any

from fusion_data.errors import ConfigError, FusionError, StateError

#: name -> (module, report function, pinned to one thread before numpy is imported)
RUNNERS: dict[str, tuple[str, str, bool]] = {
    "preprocess": ("fusion_data.preprocess.benchmark", "table1_report", True),
    "ingest": ("fusion_data.ingest.benchmark", "read_report", True),
    "build": ("fusion_data.dataset.bench_build", "build_report", True),
    "model": ("fusion_train.benchmark", "latency_report", False),
    "train": ("fusion_train.benchmark", "throughput_report", False),
    "eval": ("fusion_eval.benchmark", "metric_report", False),
}

#: What ``fusion bench all`` runs: each benchmark's options (the rest are its defaults).
BENCH_ALL: dict[str, dict[str, Any]] = {
    "preprocess": {"repeats": 10},
    "ingest": {"duration": 5.0},
    "build": {"count": 2, "duration": 5.0},
    "model": {"repeats": 5},
    "train": {"models": ("nano", "full"), "batch": 4, "steps": 3},
    "eval": {},
}


def options_text(options: dict[str, Any]) -> str:
    """The options as ``fusion bench`` spells them: ``--models nano,full --batch 4``."""
    def value(v: Any) -> str:
        if isinstance(v, (tuple, list)):
            return ",".join(value(x) for x in v)
        return f"{v:g}" if isinstance(v, float) else str(v)

    return " ".join(f"--{k.replace('_', '-')} {value(v)}" for k, v in options.items())


def check_names(names: Sequence[str]) -> list[str]:
    """The benchmarks asked for, each known.

    Raises:
        ConfigError: an unknown name (the message lists the known ones).
    """
    unknown = [n for n in names if n not in BENCH_ALL]
    if unknown:
        raise ConfigError(f"unknown benchmark {unknown[0]!r} (choose from {', '.join(BENCH_ALL)})")
    return list(names)


def _echo(line: str) -> None:
    print(line, flush=True)


def run_all(names: Sequence[str], as_json: bool = False,
            echo: Callable[[str], None] = _echo) -> dict[str, Any] | None:
    """Run each named benchmark in its own process.

    Text: each benchmark's header (``echo``, which must flush) and its own
    output, as it runs. JSON (``as_json``): nothing printed; returns name ->
    that benchmark's JSON document.

    Raises:
        ConfigError: an unknown name.
        StateError: a benchmark failed (with its last error line).
    """
    collected: dict[str, Any] = {}
    for name in check_names(names):
        cmd = [sys.executable, "-m", "fusion_eval.bench_all", name]
        if as_json:
            r = subprocess.run([*cmd, "--json"], capture_output=True, text=True, check=False)
            if r.returncode:
                raise StateError(f"bench {name} failed: {(r.stderr.strip().splitlines() or ['?'])[-1]}")
            collected[name] = json.loads(r.stdout)
            continue
        title = f"fusion bench {name} {options_text(BENCH_ALL[name])}".rstrip()
        echo(f"\n## {title}\n")
        if subprocess.run(cmd, check=False).returncode:
            raise StateError(f"bench {name} failed")
    return collected if as_json else None


def run_one(name: str, as_json: bool) -> str:
    """One benchmark at its :data:`BENCH_ALL` size in this process: its text, or its JSON."""
    module, function, single = RUNNERS[name]
    if single:
        from fusion_data.bench import single_thread

        single_thread()
    report = getattr(importlib.import_module(module), function)(**BENCH_ALL[name])
    return report.to_json() if as_json else report.text()


def main(argv: Sequence[str]) -> int:
    """``python -m fusion_eval.bench_all NAME [--json]``: exit status 0, or 2 with one error line."""
    args = [a for a in argv if a != "--json"]
    try:
        if len(args) != 1:
            raise ConfigError("usage: python -m fusion_eval.bench_all NAME [--json]")
        print(run_one(check_names(args)[0], "--json" in argv))
    except FusionError as err:
        print(f"bench: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
