"""A dataset build as it is asked for: its recordings and the label source its options name.

``fusion build-dataset`` takes recordings from a manifest and as paths (each
path one recording, of the subset and split given beside them), and at most
one of four label options. These functions turn that into the entries and
the config keys :func:`fusion_data.dataset.build.build_dataset` takes, so a
caller from Python gets the same checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fusion_data.dataset.manifest import Entry, read_manifest
from fusion_data.errors import InputError


def build_entries(recordings: Sequence[Path] = (), subset: str | None = None, split: str | None = None,
                  manifest: Path | None = None) -> list[Entry]:
    """The manifest's entries, then one entry per recording path (of ``subset`` and ``split``).

    Raises:
        InputError: a recording path does not exist, or there is no recording at all.
        ConfigError: the manifest is invalid.
    """
    entries = read_manifest(manifest) if manifest is not None else []
    for path in recordings:
        if not path.exists():
            raise InputError(f"{path}: no such recording")
        entries.append(Entry([path], subset, split))
    if not entries:
        raise InputError("no recordings: give recording paths or --manifest")
    return entries


def label_options(labels: Path | None = None, topic: str | None = None, truth: bool = False,
                  none: bool = False) -> dict[str, Any]:
    """The build config keys of the one label source asked for (``{}``: the config's own).

    Args:
        labels: YOLO files named by sample id, or a COCO JSON (``--labels``).
        topic: label from this target-pose topic (``--auto-label``).
        truth: labels from the synthetic sidecars (``--truth``).
        none: empty label files (``--no-labels``).

    Raises:
        InputError: more than one source.
    """
    chosen = [name for name, on in (("--labels", labels is not None), ("--auto-label", topic is not None),
                                    ("--truth", truth), ("--no-labels", none)) if on]
    if len(chosen) > 1:
        raise InputError(f"choose one label source, not {' and '.join(chosen)}")
    if labels is not None:
        return {"labels.source": "dir", "labels.path": str(labels)}
    if topic is not None:
        return {"labels.source": "topic", "labels.topic": topic}
    if truth:
        return {"labels.source": "truth"}
    return {"labels.source": "none"} if none else {}
