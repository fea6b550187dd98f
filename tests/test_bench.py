"""BenchReport: what every benchmark returns, printed as text or as the --json document."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass

from fusion_data.bench import THREAD_VARIABLES, BenchReport


@dataclass
class _Row:
    name: str
    seconds: float

    @property
    def rate(self) -> float:  # a property is not a field: not in the JSON
        return 1 / self.seconds


def test_text_and_json_of_a_report():
    report = BenchReport({"repeats": 3}, [_Row("a", 0.5), _Row("b", 2.0)], ["header", "| table |"],
                         {"labels": None})
    assert report.text() == "header\n| table |"
    assert json.loads(report.to_json()) == {"meta": {"repeats": 3}, "labels": None,
                                            "rows": [{"name": "a", "seconds": 0.5}, {"name": "b", "seconds": 2.0}]}
    assert list(json.loads(report.to_json())) == ["meta", "rows", "labels"]


def test_single_thread_pins_what_is_not_set_yet():
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARIABLES}
    env["OMP_NUM_THREADS"] = "3"
    code = ("import os; from fusion_data.bench import single_thread, THREAD_VARIABLES; single_thread(); "
            "print(' '.join(os.environ[v] for v in THREAD_VARIABLES))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["3", "1", "1", "1"]  # the environment's choice is kept
