"""The ground-truth sidecar format: its path, writing and reading, and what a bad one says."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fusion_data.dataset import sidecar
from fusion_data.dataset.sidecar import BOX_CONVENTION, TRUTH_FORMAT, TRUTH_VERSION, load_truth, truth_path, write_truth
from fusion_data.errors import InputError

HEADER = {"format": TRUTH_FORMAT, "version": TRUTH_VERSION, "classes": ["target"], "image_size": [672, 376],
          "box_convention": BOX_CONVENTION}
FRAMES = [{"index": 0, "stamp_ns": 10, "objects": [{"class": "target", "box": [1.5, 2.0, 30.0, 40.25]}]},
          {"index": 1, "stamp_ns": 20, "objects": [{"class": "target", "box": None}]}]


@pytest.mark.parametrize(("name", "side"), [("flight.bag", "flight.truth.json"), ("flight", "flight.truth.json"),
                                            ("flight.mcap", "flight.truth.json")])
def test_the_sidecar_lies_beside_its_recording(name, side):
    assert truth_path(Path("/data") / name) == Path("/data") / side


def test_a_written_sidecar_reads_back(tmp_path):
    path = tmp_path / "flight.truth.json"
    write_truth(path, HEADER, FRAMES)
    assert load_truth(path) == {**HEADER, "frames": FRAMES}
    assert [p.name for p in tmp_path.iterdir()] == ["flight.truth.json"]  # no temporary file left


@pytest.mark.parametrize(("text", "problem"), [
    ("{not json", "invalid JSON"),
    ("[]", "expected an object with a list 'frames'"),
    (json.dumps({"frames": [{"stamp_ns": "10", "objects": []}]}), "frames[0]: expected an object with an integer"),
    (json.dumps({"frames": [{"stamp_ns": 10}]}), "frames[0]: expected a list 'objects'"),
    (json.dumps({"frames": [{"stamp_ns": 10, "objects": [{"box": None}]}]}), "frames[0].objects[0]: expected an "
     "object with a string 'class'"),
    (json.dumps({"frames": [{"stamp_ns": 10, "objects": [{"class": "target", "box": [1, 2, 3]}]}]}),
     "frames[0].objects[0].box: expected four numbers or null"),
])
def test_a_bad_sidecar_is_named_with_its_problem(tmp_path, text, problem):
    path = tmp_path / "flight.truth.json"
    path.write_text(text)
    with pytest.raises(InputError, match=str(path)) as err:
        load_truth(path)
    assert problem in str(err.value)


def test_a_missing_sidecar_is_named(tmp_path):
    with pytest.raises(InputError, match="cannot read the ground-truth sidecar: no such file"):
        load_truth(tmp_path / "none.truth.json")


def test_the_synthetic_world_writes_the_format_the_build_reads(recording):
    rec = recording(duration_s=0.5)
    doc = sidecar.load_truth(sidecar.truth_path(rec.path))  # the schema is checked on reading
    assert doc["format"] == TRUTH_FORMAT and doc["box_convention"] == BOX_CONVENTION and doc["frames"]
