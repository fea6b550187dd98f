"""fusion_eval.bench_all: the benchmarks bench all runs, how it names them, and its child process's errors."""

from __future__ import annotations

import importlib
import inspect
import subprocess
import sys

import pytest
from fusion_eval.bench_all import BENCH_ALL, RUNNERS, check_names, options_text

from fusion_data.errors import ConfigError


def test_every_benchmark_has_a_runner_taking_its_options():
    assert list(RUNNERS) == list(BENCH_ALL)
    for name, (module, function, _) in RUNNERS.items():
        params = inspect.signature(getattr(importlib.import_module(module), function)).parameters
        assert set(BENCH_ALL[name]) <= set(params), name


def test_options_as_the_command_line_spells_them():
    assert options_text({"models": ("nano", "full"), "batch": 4, "duration": 5.0, "per_image": 2}) == \
        "--models nano,full --batch 4 --duration 5 --per-image 2"


def test_unknown_names_are_refused_with_the_known_ones():
    assert check_names(["eval", "model"]) == ["eval", "model"]
    with pytest.raises(ConfigError, match=r"unknown benchmark 'speed' \(choose from preprocess, ingest, build"):
        check_names(["eval", "speed"])


@pytest.mark.parametrize("args", [[], ["speed"], ["eval", "model"]])
def test_the_child_process_fails_in_one_line(args):
    r = subprocess.run([sys.executable, "-m", "fusion_eval.bench_all", *args], capture_output=True, text=True,
                       check=False, timeout=120)
    assert r.returncode == 2 and r.stdout == ""
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("bench: error: ")
