"""The build config: every option checked where it is read, so a bad one never reaches the output folder."""

from __future__ import annotations

import pytest

from fusion_data.config import validate
from fusion_data.dataset.config import BuildConfig
from fusion_data.errors import ConfigError
from fusion_data.preprocess.upsample import UpsampleParams


@pytest.mark.parametrize(("data", "words"), [
    ({"kernel": 4}, "kernel: Value error, the up-sampling window must be an odd number"),
    ({"kernel": 0}, "kernel: Input should be greater than or equal to 1"),
    ({"gamma": 0.3}, "gamma: Value error, gamma must be 1/n pixels"),
    ({"gamma": 2.0}, "gamma: Value error, gamma must be 1/n pixels"),
    ({"gamma": 0}, "gamma: Input should be greater than 0"),
    ({"kd_cap": float("nan")}, "kd_cap: Input should be a finite number"),
    ({"sync_window_ms": float("inf")}, "sync_window_ms: Input should be a finite number"),
    ({"classes": []}, "classes: Value error, expected one or more distinct"),
    ({"classes": ["uav", "uav"]}, "classes: Value error, expected one or more distinct"),
    ({"labels": {"target": {"size": [0.4, 0.4]}}}, "labels.target.size: Value error, expected 3 finite numbers"),
    ({"labels": {"target": {"body_half": [0.1, -0.1]}}}, "labels.target.body_half: Value error, expected positive"),
])
def test_bad_options_are_config_errors_naming_the_key(data, words):
    with pytest.raises(ConfigError, match=r"build\.yaml: ") as err:
        validate(BuildConfig, data, "build.yaml")
    assert words in str(err.value)


@pytest.mark.parametrize("gamma", [1.0, 0.5, 0.25, 0.2, 0.1, 0.05])
@pytest.mark.parametrize("kernel", [1, 3, 5, 7])
def test_every_accepted_setting_is_one_the_up_sampling_takes(gamma, kernel):
    cfg = validate(BuildConfig, {"gamma": gamma, "kernel": kernel}, "build.yaml")
    UpsampleParams(cfg.method, cfg.kernel, cfg.gamma, cfg.kd_cap, cfg.kr_mode, cfg.sign)
