"""fusion_data.config: YAML files validated by strict models, one-line errors that name the file and the
key path, presets found by name, and the causes of errors kept for ``--debug``."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import Field

from fusion_data.config import StrictModel, dump_yaml, load_model, load_yaml, preset_names, resolve_preset
from fusion_data.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


class Leg(StrictModel):
    length_m: float = Field(gt=0)
    colour: str = "grey"


class Table(StrictModel):
    name: str
    legs: list[Leg]
    top: Leg | None = None


def _write(path: Path, data: object) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
    return path


def _error(path: Path) -> ConfigError:
    """Load ``path`` as a Table, expect a one-line ConfigError naming the file."""
    with pytest.raises(ConfigError) as info:
        load_model(Table, path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg
    assert "\n" not in msg, f"message is not one line: {msg!r}"
    return info.value


def test_round_trip(tmp_path: Path) -> None:
    table = Table(name="desk", legs=[Leg(length_m=0.7), Leg(length_m=0.71, colour="red")], top=Leg(length_m=1.2))
    path = tmp_path / "table.yaml"
    path.write_text(dump_yaml(table), encoding="utf-8")
    assert load_model(Table, path) == table


def test_key_paths_name_list_items_and_suggest_a_key(tmp_path: Path) -> None:
    path = _write(tmp_path / "t.yaml", {"name": "x", "legs": [{"length_m": 1}, {"length_m": -1, "color": "red"}]})
    msg = str(_error(path))
    assert f"{path}: legs[1].length_m: " in msg
    assert f"{path}: legs[1].color: unknown key; did you mean 'colour'? (valid keys: colour, length_m)" in msg


def test_unknown_key_inside_an_optional_model_lists_its_keys(tmp_path: Path) -> None:
    path = _write(tmp_path / "t.yaml", {"name": "x", "legs": [], "top": {"length_m": 1, "wood": "oak"}})
    assert "top.wood: unknown key (valid keys: colour, length_m)" in str(_error(path))


def test_validation_error_is_the_cause(tmp_path: Path) -> None:
    from pydantic import ValidationError

    err = _error(_write(tmp_path / "t.yaml", {"legs": []}))
    assert "name: Field required" in str(err)
    assert isinstance(err.__cause__, ValidationError)


def test_invalid_yaml_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nlegs:\n  - length_m: 1\n  colour: /a: b\n", encoding="utf-8")
    err = _error(path)
    assert "invalid YAML" in str(err) and "line 4" in str(err)
    assert isinstance(err.__cause__, yaml.YAMLError)


def test_missing_file_is_a_config_error(tmp_path: Path) -> None:
    path = tmp_path / "absent.yaml"
    err = _error(path)
    assert str(err) == f"{path}: config file not found"
    assert isinstance(err.__cause__, FileNotFoundError)


def test_unreadable_file_names_the_cause(tmp_path: Path) -> None:
    err = _error(tmp_path)  # a folder: reading it fails with an OSError other than "not found"
    assert "cannot read config file" in str(err)
    assert isinstance(err.__cause__, OSError)


@pytest.mark.parametrize("text, kind", [("- a\n- b\n", "list"), ("just a string\n", "str")])
def test_top_level_not_a_mapping_is_rejected(tmp_path: Path, text: str, kind: str) -> None:
    path = tmp_path / "list.yaml"
    path.write_text(text, encoding="utf-8")
    msg = str(_error(path))
    assert "mapping" in msg and kind in msg


def test_empty_file_reads_as_no_keys(tmp_path: Path) -> None:
    path = tmp_path / "empty.yaml"
    path.write_text("", encoding="utf-8")
    assert load_yaml(path) is None
    msg = str(_error(path))
    assert f"{path}: name: Field required" in msg and f"{path}: legs: Field required" in msg


def test_presets_are_the_shipped_files() -> None:
    shipped = sorted(p.stem for p in (ROOT / "configs" / "rig").glob("*.yaml"))
    assert shipped and preset_names("rig") == shipped
    assert preset_names("no-such-kind") == []
    for name in shipped:
        assert resolve_preset("rig", name).read_bytes() == (ROOT / "configs" / "rig" / f"{name}.yaml").read_bytes()
        assert resolve_preset("rig", f"{name}.yaml") == resolve_preset("rig", name)


def test_unknown_preset_lists_the_presets() -> None:
    with pytest.raises(ConfigError) as info:
        resolve_preset("rig", "nope")
    msg = str(info.value)
    assert msg.startswith("nope: no such file and no rig preset")
    for name in preset_names("rig"):
        assert name in msg, f"preset {name} not listed in: {msg}"


def test_a_missing_path_is_not_mistaken_for_a_preset(tmp_path: Path) -> None:
    name = preset_names("rig")[0]
    with pytest.raises(ConfigError, match="no such file"):
        resolve_preset("rig", tmp_path / "no" / "such" / "dir" / f"{name}.yaml")


def test_an_existing_path_is_taken_as_is(tmp_path: Path) -> None:
    name = preset_names("rig")[0]
    mine = tmp_path / f"{name}.yaml"  # the same name as a preset: the file wins
    mine.write_text("name: mine\n", encoding="utf-8")
    assert resolve_preset("rig", mine) == mine
