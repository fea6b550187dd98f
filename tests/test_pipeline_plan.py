"""The demo's recording plan: every recording its own seed, val and test flights rotated, lengths as planned."""

from __future__ import annotations

import hashlib
import json

import pytest
from fusion_pipeline.plan import FLIGHT_PATTERNS, MIN_SECONDS, recording_plan
from fusion_pipeline.preset import MAX_SEED, load_preset

from fusion_data.errors import ConfigError
from fusion_data.synth.world import FLIGHTS

PRESETS = ("quick", "default", "full")
#: SHA-256 of the JSON list of (name, seed, seconds) of each preset's plan (default: since its recordings grew by
#: 0.2 s for k = 40; quick: since its test recordings became 1 s, the shortest): a changed name,
#: seed or length would make other recordings (and other figures) than the published ones.
PLAN_DIGESTS = {
    "quick": "a847246a33b08ef16cd691749b0d50a9a8a77c552c2ff5670b8668b63ad1e490",
    "default": "926b8de330c887af4993c671e0a22d8802cac412e1a40fcf56367dfb9b5ea98d",
    "full": "e792ea3af3e864dcedf80a0fb2bffcc5c7fbf29dea5262cf0e546d6c70d9d702",
}


@pytest.mark.parametrize("name", PRESETS)
def test_the_plan_keeps_its_names_seeds_and_lengths(name: str) -> None:
    plan = [(r.name, r.seed, r.seconds) for r in recording_plan(load_preset(name))]
    assert hashlib.sha256(json.dumps(plan).encode()).hexdigest() == PLAN_DIGESTS[name]


def test_the_quick_plan_flies_every_pattern_in_train_and_one_in_val_and_test() -> None:
    plan = recording_plan(load_preset("quick"))
    gl = [(r.name, r.seed, r.seconds) for r in plan if r.subset == "GL"]
    assert gl == [("gl-train-field-square", 1000, 1.0), ("gl-train-field-circle", 1001, 1.0),
                  ("gl-train-field-line", 1002, 1.0), ("gl-train-field-hover", 1003, 1.0),
                  ("gl-val-field-circle", 1100, 1.0), ("gl-test-field-line", 1200, 1.0)]
    assert [r.name for r in plan][-1] == "gl-d-test-field-line" and plan[-1].seed == 4200


@pytest.mark.parametrize("name", PRESETS)
def test_recording_plan_gives_every_recording_its_own_seed_and_rotates_val_and_test_flights(name: str) -> None:
    preset = load_preset(name)
    plan = recording_plan(preset)
    assert sorted(FLIGHT_PATTERNS) == sorted(FLIGHTS)
    assert len({r.seed for r in plan}) == len(plan) == len({r.name for r in plan})
    for subset in ("GL", "LL", "CD", "GL-D"):
        for layout in preset.layouts:
            flights = {split: [r.flight for r in plan if (r.subset, r.split, r.layout) == (subset, split, layout)]
                       for split in ("train", "val", "test")}
            assert sorted(flights["train"]) == sorted(FLIGHT_PATTERNS * preset.train_flights)
            assert len(flights["val"]) == len(flights["test"]) == 1 and flights["val"] != flights["test"]
    if len(preset.layouts) == 4:  # four layouts: every pattern is flown once in val and once in test
        for split in ("val", "test"):
            assert sorted(r.flight for r in plan if r.split == split and r.subset == "GL") == sorted(FLIGHTS)
    for split in ("train", "val", "test"):  # the preset's seconds per subset, unless recordings hit the minimum
        lengths = [r.seconds for r in plan if r.split == split and r.subset == "GL"]
        assert sum(lengths) == pytest.approx(max(preset.seconds[split], len(lengths) * MIN_SECONDS))


def test_a_demo_seed_draws_other_recordings_with_the_same_plan() -> None:
    preset = load_preset("default")
    zero, one = recording_plan(preset), recording_plan(preset.replace(seed=1))
    assert [(r.name, r.seconds) for r in one] == [(r.name, r.seconds) for r in zero]
    assert [r.seed for r in one] == [r.seed + 10_000 for r in zero]
    assert not {r.seed for r in one} & {r.seed for r in zero}
    last = recording_plan(preset.replace(seed=MAX_SEED))
    assert max(r.seed for r in last) < 2**32  # the synthesiser's limit


@pytest.mark.parametrize("train_flights", [2, 4])
def test_repeated_training_flights_get_their_own_seeds_and_share_the_seconds(train_flights: int) -> None:
    preset = load_preset("default")
    # one flight per pattern and layout against more; 1 s or more a recording with up to 4
    preset = preset.replace(seconds={**preset.seconds, "train": 64.0}, train_flights=1)
    once, more = recording_plan(preset), recording_plan(preset.replace(train_flights=train_flights))
    held_out = [(r.name, r.seed, r.seconds) for r in once if r.split != "train"]
    assert [(r.name, r.seed, r.seconds) for r in more if r.split != "train"] == held_out
    train = [r for r in more if r.split == "train"]
    assert len(train) == train_flights * sum(r.split == "train" for r in once)
    assert len({r.seed for r in more}) == len(more) == len({r.name for r in more})
    other_world = recording_plan(preset.replace(seed=1, train_flights=train_flights))
    assert not {r.seed for r in more} & {r.seed for r in other_world}
    gl_field_square = [(r.name, r.seed) for r in train if r.name.startswith("gl-train-field-square")]
    assert gl_field_square == [("gl-train-field-square", 1000)] + [
        (f"gl-train-field-square-{n + 1}", 1000 + 250 * n) for n in range(1, train_flights)]
    lengths = [r.seconds for r in train if r.subset == "GL"]
    assert sum(lengths) == pytest.approx(preset.seconds["train"]) and len(set(lengths)) == 1


def test_train_flights_is_bounded() -> None:
    preset = load_preset("default")
    for bad in (0, 5):
        with pytest.raises(ConfigError, match="train_flights"):
            preset.replace(train_flights=bad)
