"""The topics a build reads: every wrong one named at once, with the damage a cut recording showed."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from fusion_data.config import dump_yaml, validate
from fusion_data.dataset.config import BuildConfig, LabelConfig
from fusion_data.dataset.topics import camera_topic, job_topics
from fusion_data.errors import InputError
from fusion_data.ingest.recording import Recording
from fusion_data.rig import Rig, load_rig

RIG = load_rig("bit-mid40-zed2")


def _rig(**topics: str) -> Rig:
    doc = yaml.safe_load(dump_yaml(RIG))
    doc["topics"].update(topics)
    return validate(Rig, doc, "test rig")


def test_the_topics_of_a_recording(recording):
    with Recording([recording(format="bag").path]) as rec:
        topics = job_topics(rec, RIG, BuildConfig(labels=LabelConfig(source="topic",
                                                                    topic="/vrpn_client_node/target/pose")))
        assert topics.camera == camera_topic(rec, RIG) == RIG.topics.camera
        assert topics.target is not None and topics.names == {RIG.topics.camera, RIG.topics.lidar, RIG.topics.pose,
                                                              "/vrpn_client_node/target/pose"}


def test_every_wrong_topic_is_named_at_once(recording):
    rig = _rig(lidar="/livox/lidr", pose=RIG.topics.imu)
    cfg = BuildConfig(labels=LabelConfig(source="topic", topic="/no/target"))
    with Recording([recording(format="bag").path]) as rec, pytest.raises(InputError) as err:
        job_topics(rec, rig, cfg)
    message = str(err.value)
    assert "\n" not in message and message.startswith(str(recording(format="bag").path))
    assert "lidar topic '/livox/lidr' is not in the recording (topics of a right type: /livox/lidar)" in message
    assert f"pose topic '{RIG.topics.imu}' is sensor_msgs/msg/Imu, expected one of" in message
    assert "target pose topic '/no/target' is not in the recording" in message
    assert "recording topics: " in message and "damaged" not in message


def test_a_missing_topic_of_a_cut_recording_mentions_the_damage(recording, tmp_path):
    src = recording(format="bag").path
    cut = tmp_path / "cut.bag"
    cut.write_bytes(Path(src).read_bytes()[:200_000])
    with Recording([cut]) as rec:
        assert rec.damage
        with pytest.raises(InputError) as err:
            job_topics(rec, _rig(lidar="/livox/lidr"), BuildConfig())
    assert f"; the recording is damaged: {rec.damage[0]}" in str(err.value)
