"""A config from a YAML file (or the defaults) with options laid over it, validated once.

Every command that takes a config file also takes options that override
single keys of it (``fusion synth --config s.yaml --seed 9``). The rule is the
same everywhere: the file's values, or the model's defaults without a file;
then each option that was given (``None`` means "not given" and leaves the
file's value); then one validation of the result, so a bad option value is a
:class:`~fusion_data.errors.ConfigError` naming its key like a bad file value.

It lives beside :mod:`fusion_data.config` (loading and validation) as the one
place of this rule for every layer: synthetic recordings, dataset builds and
training runs use it alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel

from fusion_data.config import load_model, validate
from fusion_data.errors import ConfigError

M = TypeVar("M", bound=BaseModel)


def set_dotted(data: dict[str, Any], key: str, value: Any) -> None:
    """``data["world"]["layout"] = value`` for the key ``world.layout``.

    Raises:
        ConfigError: a part of the key before the last names no mapping.
    """
    *parents, last = key.split(".")
    node = data
    for i, part in enumerate(parents):
        child = node.get(part)
        if not isinstance(child, dict):
            raise ConfigError(f"{'.'.join(parents[: i + 1])}: not a section, cannot set {key}")
        node = child
    node[last] = value


def overlay_config(model: type[M], path: str | Path | None, options: Mapping[str, Any],
                   source: str = "command-line options") -> M:
    """``model`` from the YAML file ``path`` (its defaults when ``None``), each given option set over it.

    Args:
        model: the config model (a :class:`~fusion_data.config.StrictModel`).
        path: a YAML file of that model, or ``None`` for the defaults.
        options: dotted key -> value (``{"seed": 9, "world.layout": "street"}``); ``None`` values are skipped.
        source: what the errors of the options call them.

    Raises:
        ConfigError: the file cannot be read or is invalid, or an option's value is invalid.
    """
    data = (load_model(model, path) if path is not None else model()).model_dump()
    for key, value in options.items():
        if value is not None:
            set_dotted(data, key, value)
    return validate(model, data, source)
