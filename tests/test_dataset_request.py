"""What a build is asked for: its recordings (manifest and paths) and the one label source its options name."""

from __future__ import annotations

from pathlib import Path

import pytest

from fusion_data.dataset.request import build_entries, label_options
from fusion_data.errors import InputError


def test_paths_join_the_manifest_with_their_subset_and_split(tmp_path):
    for name in ("a.bag", "b.bag"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "m.csv").write_text("path,subset,split\na.bag,LL,val\n", encoding="utf-8")
    entries = build_entries([tmp_path / "b.bag"], "GL", "train", tmp_path / "m.csv")
    assert [(e.paths, e.subset, e.split) for e in entries] == [([tmp_path / "a.bag"], "LL", "val"),
                                                               ([tmp_path / "b.bag"], "GL", "train")]


def test_a_missing_recording_or_none_at_all(tmp_path):
    with pytest.raises(InputError, match=r"nope\.bag: no such recording"):
        build_entries([tmp_path / "nope.bag"])
    with pytest.raises(InputError, match="no recordings"):
        build_entries([])


def test_one_label_source_each():
    assert label_options() == {}
    assert label_options(labels=Path("l")) == {"labels.source": "dir", "labels.path": "l"}
    assert label_options(topic="/t") == {"labels.source": "topic", "labels.topic": "/t"}
    assert label_options(truth=True) == {"labels.source": "truth"}
    assert label_options(none=True) == {"labels.source": "none"}
    with pytest.raises(InputError, match="choose one label source, not --labels and --no-labels"):
        label_options(labels=Path("l"), none=True)
