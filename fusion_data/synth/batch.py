"""Several synthetic recordings at once: one per core, each in its own process.

A recording takes about a second of one core per second of flight, and a
demo writes dozens, independent of each other (each its own seed), so they
are written in parallel. The workers are spawned, not forked: the demo writes
Table IV's flights after torch and OpenCV have run their thread pools in the
calling process, and that state does not survive a fork.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial
from pathlib import Path

from tqdm import tqdm

from fusion_data.processes import run_in_workers, usable_cpus
from fusion_data.synth.config import SynthConfig
from fusion_data.synth.recorder import SynthSummary, synthesize


def synthesize_many(todo: Sequence[tuple[SynthConfig, Path]], progress: bool = False,
                    workers: int | None = None) -> list[SynthSummary]:
    """Write each (config, recording path) of ``todo``, replacing what is there; their summaries in order.

    ``workers`` processes at a time (default: one per usable core; one runs them here). The first failure,
    Ctrl-C or SIGTERM stops the others; each recording is whole or absent, as
    :func:`~fusion_data.synth.recorder.synthesize` leaves it. ``progress`` shows one bar over the recordings
    (a bar per recording when they run here).
    """
    workers = usable_cpus() if workers is None else workers
    calls = [partial(synthesize, cfg, path, overwrite=True, progress=progress and workers == 1)
             for cfg, path in todo]
    with tqdm(total=len(calls), desc="recordings", unit="rec", leave=False,
              disable=not progress or workers == 1 or len(calls) < 2) as bar:
        return run_in_workers(calls, workers, lambda i, summary: bar.update(), fork=False)
