"""YAML configuration files validated by pydantic models.

Every config of the project (rig, synthetic world, later build, model and
training presets) is a pydantic model with ``extra="forbid"``: an unknown key
or a wrong type is a :class:`ConfigError` naming the file and the key's dotted
path, with the closest valid key suggested for typos. A resolved model dumps
back to YAML that loads to the same model.

Presets ship inside the package (``fusion_configs``) so they work from a wheel;
``resolve_preset("rig", "bit-mid40-zed2")`` finds one by name, and any existing
path is taken as is.
"""

from __future__ import annotations

import difflib
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from fusion_data.errors import ConfigError
from fusion_data.files import os_error_cause, yaml_dump

M = TypeVar("M", bound=BaseModel)


class StrictModel(BaseModel):
    """Base of every config model: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def _format_loc(loc: tuple[Any, ...]) -> str:
    """Dotted key path with list indices in brackets: ``camera.params[2]``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "<top level>"


def _allowed_keys(model: type[BaseModel], loc: tuple[Any, ...]) -> list[str]:
    """The field names valid at ``loc`` (the parent of an unknown key)."""
    current: Any = model
    for part in loc:
        if isinstance(part, int):
            continue
        fields = getattr(current, "model_fields", None)
        if not fields or part not in fields:
            return []
        annotation = fields[part].annotation
        current = _model_in(annotation)
        if current is None:
            return []
    fields = getattr(current, "model_fields", None)
    return sorted(fields) if fields else []


def _model_in(annotation: Any) -> type[BaseModel] | None:
    """The pydantic model inside an annotation such as ``Foo``, ``Foo | None`` or ``list[Foo]``."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _model_in(arg)
        if found is not None:
            return found
    return None


def format_validation_error(err: ValidationError, model: type[BaseModel], source: str) -> str:
    """One line per problem, each naming the source and the key path."""
    lines = []
    for e in err.errors():
        loc = tuple(e["loc"])
        where = _format_loc(loc)
        if e["type"] == "extra_forbidden":
            allowed = _allowed_keys(model, loc[:-1])
            key = str(loc[-1])
            close = difflib.get_close_matches(key, allowed, n=1)
            hint = f"; did you mean '{close[0]}'?" if close else ""
            valid = f" (valid keys: {', '.join(allowed)})" if allowed else ""
            lines.append(f"{source}: {where}: unknown key{hint}{valid}")
        else:
            msg = e["msg"]
            if e["type"] != "missing" and "input" in e and not isinstance(e["input"], dict):
                msg = f"{msg} (got {e['input']!r})"
            lines.append(f"{source}: {where}: {msg}")
    return "; ".join(lines)


def validate(model: type[M], data: Any, source: str) -> M:
    """Validate a mapping against ``model``; errors become one :class:`ConfigError`."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys at the top level, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, model, source)) from err


def load_yaml(path: str | Path) -> Any:
    """Parse a YAML file, naming the file (and line) when it cannot be read."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as err:
        raise ConfigError(f"{path}: config file not found") from err
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file: {os_error_cause(err)}") from err
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err)
        raise ConfigError(f"{path}: invalid YAML{where}: {problem}") from err


def load_model(model: type[M], path: str | Path) -> M:
    """Load and validate one YAML config file."""
    return validate(model, load_yaml(path), str(path))


def dump_yaml(model: BaseModel) -> str:
    """The resolved config as YAML (loads back to an equal model)."""
    return yaml_dump(model.model_dump(mode="json"), flow_leaves=True)


def preset_names(kind: str) -> list[str]:
    """Names of the presets shipped for ``kind`` (``rig``, ``synth``, ...)."""
    folder = resources.files("fusion_configs").joinpath(kind)
    if not folder.is_dir():
        return []
    return sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))


def resolve_preset(kind: str, name_or_path: str | Path) -> Path:
    """A config file by path, or a shipped preset of ``kind`` by name.

    Raises:
        ConfigError: neither an existing file nor a known preset name.
    """
    path = Path(name_or_path)
    if path.is_file():
        return path
    # only a bare name is a preset: a missing path must not fall back to a shipped file
    name = path.stem if path.suffix == ".yaml" else str(name_or_path)
    if len(path.parts) == 1 and name in preset_names(kind):
        with resources.as_file(resources.files("fusion_configs").joinpath(kind).joinpath(f"{name}.yaml")) as p:
            return Path(p)
    known = ", ".join(preset_names(kind)) or "none"
    raise ConfigError(f"{name_or_path}: no such file and no {kind} preset of that name (presets: {known})")
