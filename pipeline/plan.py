"""Which recordings a demo run synthesises: subset, split, scene layout, flight pattern, seed and length.

Separate recordings (own seeds, own placements) for train, val and test, as
the paper's independent test set. Every split flies in each of the preset's
scene layouts: a model that has seen one scene per subset does not generalise
to another (measured: near 0 mAP on unseen ones). Train flies every flight
pattern in every layout; val and test fly one pattern per layout, rotated over
the layouts so that val and test differ (with four layouts every pattern
appears in both). A preset's ``train_flights`` flies each training pattern in
each layout that many times, each recording with its own seed (scene,
lighting and flight draw): more, shorter training flights.
"""

from __future__ import annotations

from dataclasses import dataclass

from fusion_pipeline.preset import SEED_STRIDE, DemoPreset

from fusion_data.dataset.format import SPLITS
from fusion_data.subsets import SUBSETS, Subset

#: The detector's flight patterns (all of ``fusion_data.synth``'s). Training flies all of them in each layout:
#: trained on square flights only, the fused model reached 38 % best val mAP-50 (circle flights) and 7 % on the
#: test (line) flights; trained on all four, 31 % on the same test recordings (EXPERIMENTS.md). The views and
#: backgrounds differed, not the boxes.
FLIGHT_PATTERNS = ("square", "circle", "line", "hover")
#: Shortest recording: enough for the accumulation's pre-roll and a few frames.
MIN_SECONDS = 1.0
#: Seed offset of each repeat of a training flight: repeats stay clear of every other recording's seed (those of
#: one subset span 100 * split + 10 * layout + pattern < 250) and of the next subset's (1000 apart).
REPEAT_SEED_STEP = 250


@dataclass(frozen=True)
class PlannedRecording:
    """One recording of a demo: what it shows, how it flies, its seed and its length."""

    subset: Subset
    split: str
    layout: str
    flight: str
    seed: int
    seconds: float
    repeat: int = 0

    @property
    def name(self) -> str:
        """The recording's file stem, unique within a plan (a repeated training flight's ends in its number)."""
        stem = f"{self.subset.lower()}-{self.split}-{self.layout}-{self.flight}"
        return stem if self.repeat == 0 else f"{stem}-{self.repeat + 1}"


def recording_plan(preset: DemoPreset) -> list[PlannedRecording]:
    """Every recording of a demo size (see the module docstring), each with its own seed.

    The preset's seed moves every recording seed by :data:`~fusion_pipeline.preset.SEED_STRIDE`: another world
    with the same plan (seed 0 is the README's).
    """
    plan = []
    base = SEED_STRIDE * preset.seed
    for i, subset in enumerate(SUBSETS):
        for j, split in enumerate(SPLITS):
            for k, layout in enumerate(preset.layouts):
                for f, flight in enumerate(flights(split, k)):
                    for r in range(repeats(preset, split)):
                        plan.append(PlannedRecording(
                            subset, split, layout, flight,
                            base + 1000 * (i + 1) + 100 * j + 10 * k + f + REPEAT_SEED_STEP * r,
                            recording_seconds(preset, split), r))
    return plan


def flights(split: str, layout_index: int) -> tuple[str, ...]:
    """The flight patterns of ``split`` in the layout at ``layout_index``: all for train, one rotated for the others."""
    if split == "train":
        return FLIGHT_PATTERNS
    return (FLIGHT_PATTERNS[(layout_index + (1 if split == "val" else 2)) % len(FLIGHT_PATTERNS)],)


def repeats(preset: DemoPreset, split: str) -> int:
    """How many recordings of ``split`` fly each of its patterns in each layout: the preset's ``train_flights`` for
    train, one for val and test (their size and scenes stay those of the world)."""
    return preset.train_flights if split == "train" else 1


def recording_seconds(preset: DemoPreset, split: str) -> float:
    """Length of each recording of ``split``: the preset's seconds per subset shared over layouts, flights and
    repeats."""
    count = len(preset.layouts) * len(flights(split, 0)) * repeats(preset, split)
    return max(preset.seconds[split] / count, MIN_SECONDS)
