"""The demo's synthesis stage: it reuses the recordings of its own plan and refuses those of another."""

from __future__ import annotations

from pathlib import Path

import pytest
from fusion_pipeline.preset import load_preset
from fusion_pipeline.stages import synthesise
from shared_files import link_recordings

from fusion_data.errors import StateError


def test_synthesis_reuses_its_plans_recordings_and_refuses_another_plans(tmp_path: Path,
                                                                         quick_recordings: Path) -> None:
    folder = tmp_path / "recordings"
    link_recordings(quick_recordings, folder)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir())
    quick = load_preset("quick")
    assert synthesise(folder, quick).written == 0
    longer = quick.replace(seconds={**quick.seconds, "train": 8.0})  # the same names, 2 s training flights
    with pytest.raises(StateError, match=r"gl-train-field-square\.bag: written for another plan \(duration_s "
                                         r"1\.0, this plan's 2\.0\)") as err:
        synthesise(folder, longer)
    assert "\n" not in str(err.value)
    other_world = quick.replace(seed=1)  # the same names and lengths, other seeds
    with pytest.raises(StateError, match=r"seed 1000, this plan's 11000"):
        synthesise(folder, other_world)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir()) == before  # nothing rewritten
