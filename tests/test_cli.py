"""The ``fusion`` command line, run as a user runs it: in a subprocess, in an empty working folder."""

from __future__ import annotations

import inspect
import json
import os
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import yaml

import fusion_data
from fusion_data.config import validate
from fusion_data.errors import InputError
from fusion_data.synth.config import SynthConfig, WorldOptions


def _fusion_command() -> list[str]:
    """The installed ``fusion`` script of this interpreter's environment, else ``python -m fusion_cli.cli``."""
    beside = Path(sys.executable).with_name("fusion")
    if beside.is_file():
        return [str(beside)]
    found = shutil.which("fusion")
    if found and Path(found).resolve().parent == Path(sys.executable).resolve().parent:
        return [found]
    return [sys.executable, "-m", "fusion_cli.cli"]


FUSION = _fusion_command()
ENV = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "PYTHONPATH")}
ENV.update(COLUMNS="200", NO_COLOR="1", TERM="dumb")


def run(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([*FUSION, *args], cwd=cwd, env=ENV, capture_output=True, text=True, timeout=timeout)


def _one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("fusion: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    return lines[0]


def _tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# -- start-up ----------------------------------------------------------------------------------


HEAVY = ["numpy", "cv2", "torch", "rosbags", "pycolmap", "mcap"]


def test_importing_the_cli_imports_no_heavy_module(tmp_path):
    code = f"import sys, fusion_cli.cli; print([m for m in {HEAVY!r} if m in sys.modules])"
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=ENV, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


@pytest.mark.parametrize("args", [["--help"], ["synth", "--help"], ["bench", "--help"], ["--version"]])
def test_help_imports_no_heavy_module(tmp_path, args):
    """What keeps ``fusion --help`` fast (benchmarks/cli_startup.py times it): nothing heavy is imported."""
    code = ("import sys\nfrom fusion_cli.cli import run\n"
            f"status = run({args!r})\nprint([m for m in {HEAVY!r} if m in sys.modules], status, file=sys.stderr)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=ENV, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "[] 0"
    assert ("fusion 0.1.0" if args == ["--version"] else "Usage") in proc.stdout


def test_version(tmp_path):
    proc = run("--version", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"fusion {fusion_data.__version__}"
    assert proc.stdout.strip() == "fusion 0.1.0"


def test_module_entry_point_matches_script(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "fusion_cli.cli", "--version"], cwd=tmp_path, env=ENV,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == f"fusion {fusion_data.__version__}"


# -- errors ------------------------------------------------------------------------------------


def test_config_typo_is_one_line_exit_2(tmp_path):
    (tmp_path / "bad.yaml").write_text("scenarioo: LL\n", encoding="utf-8")
    line = _one_error_line(run("synth", "--config", "bad.yaml", cwd=tmp_path))
    assert "bad.yaml" in line and "scenarioo" in line and "'scenario'" in line
    assert _tree(tmp_path) == ["bad.yaml"]


def test_missing_config_file_is_one_line_exit_2(tmp_path):
    line = _one_error_line(run("synth", "--config", "missing.yaml", cwd=tmp_path))
    assert "missing.yaml" in line
    assert _tree(tmp_path) == []


def test_existing_output_is_not_overwritten(tmp_path):
    out = tmp_path / "flight.bag"
    out.write_bytes(b"keep me")
    line = _one_error_line(run("synth", "--duration", "0.3", "flight.bag", cwd=tmp_path))
    assert "flight.bag" in line
    assert out.read_bytes() == b"keep me"
    assert _tree(tmp_path) == ["flight.bag"]


def test_existing_sidecar_alone_also_blocks(tmp_path):
    (tmp_path / "flight.truth.json").write_text("{}", encoding="utf-8")
    line = _one_error_line(run("synth", "--duration", "0.3", "flight.bag", cwd=tmp_path))
    assert line.startswith("fusion: error: flight.truth.json: already exists"), line  # the file that exists
    assert _tree(tmp_path) == ["flight.truth.json"]


def test_debug_shows_the_traceback(tmp_path):
    (tmp_path / "bad.yaml").write_text("scenarioo: LL\n", encoding="utf-8")
    proc = run("--debug", "synth", "--config", "bad.yaml", cwd=tmp_path)
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr
    assert "ConfigError" in proc.stderr
    assert "fusion: error:" not in proc.stderr


def test_invalid_choice_exits_2(tmp_path):
    proc = run("synth", "--scenario", "XX", cwd=tmp_path)
    assert proc.returncode == 2
    assert "--scenario" in proc.stderr
    assert _tree(tmp_path) == []


def test_unknown_command_exits_2(tmp_path):
    assert run("nonsense", cwd=tmp_path).returncode == 2


# -- the resolved config -----------------------------------------------------------------------


def test_show_config(tmp_path):
    proc = run("synth", "--show-config", "--scenario", "LL", "--seed", "7", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = yaml.safe_load(proc.stdout)
    cfg = validate(SynthConfig, data, "stdout")
    assert cfg.scenario == "LL" and cfg.seed == 7
    assert cfg == SynthConfig(scenario="LL", seed=7)
    assert data == SynthConfig(scenario="LL", seed=7).model_dump(mode="json")
    assert _tree(tmp_path) == []  # nothing recorded


def test_options_override_the_config_file_and_only_those(tmp_path):
    (tmp_path / "s.yaml").write_text(
        "scenario: CD\nduration_s: 2.5\nseed: 3\nworld: {layout: forest}\nrates: {imu_hz: 400}\n", encoding="utf-8")
    proc = run("synth", "--config", "s.yaml", "--seed", "9", "--show-config", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    cfg = validate(SynthConfig, yaml.safe_load(proc.stdout), "stdout")
    assert cfg == SynthConfig(scenario="CD", duration_s=2.5, seed=9, world=WorldOptions(layout="forest"),
                              rates={"imu_hz": 400})
    proc = run("synth", "--config", "s.yaml", "--layout", "street", "--show-config", cwd=tmp_path)
    cfg = validate(SynthConfig, yaml.safe_load(proc.stdout), "stdout")
    assert cfg.world.layout == "street" and cfg.seed == 3 and cfg.rates.imu_hz == 400


# option of `fusion synth` -> field path in SynthConfig
OPTION_FIELDS = {
    "scenario": ("scenario",),
    "flight": ("flight",),
    "duration": ("duration_s",),
    "fmt": ("format",),
    "lidar_msg": ("lidar_msg",),
    "image": ("image",),
    "seed": ("seed",),
    "rig": ("rig",),
    "layout": ("world", "layout"),
}


def _field(path: tuple[str, ...]):
    """(default, annotation) of a SynthConfig field by path."""
    model, value = SynthConfig, SynthConfig()
    for part in path[:-1]:
        value = getattr(value, part)
        model = type(value)
    return getattr(value, path[-1]), model.model_fields[path[-1]].annotation


def _literal_values(annotation) -> set | None:
    """The values of a Literal, also inside Optional[...]; None when there is no Literal."""
    if typing.get_origin(annotation) is typing.Literal:
        return set(typing.get_args(annotation))
    for arg in typing.get_args(annotation):
        found = _literal_values(arg)
        if found is not None:
            return found
    return None


def test_help_defaults_match_the_config_defaults():
    from fusion_cli import cli

    params = inspect.signature(cli.synth).parameters
    hints = typing.get_type_hints(cli.synth)
    for name, path in OPTION_FIELDS.items():
        info = params[name].default
        shown = info.show_default
        assert isinstance(shown, str), f"--{name}: no default shown"
        default, annotation = _field(path)
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            assert shown.split(",")[0].strip() == default, (name, shown, default)
        else:
            assert type(default)(shown) == default, (name, shown, default)
        # the option's choices are the config's choices
        assert _literal_values(hints[name]) == _literal_values(annotation), name
        # the option itself defaults to "not given", so a --config file is not overridden
        assert info.default is None, name


def test_help_defaults_through_the_built_command():
    """The same check on the command as typer builds it (what ``--help`` renders)."""
    import typer
    from fusion_cli.cli import app

    command = typer.main.get_command(app)
    synth = command.commands["synth"]
    shown = {p.name: p.show_default for p in synth.params}
    for name, path in OPTION_FIELDS.items():
        default, _ = _field(path)
        text = shown[name]
        if isinstance(default, str):
            assert text.split(",")[0].strip() == default, name
        else:
            assert type(default)(text) == default, name


# -- recording ---------------------------------------------------------------------------------


def test_synth_writes_default_output(tmp_path):
    proc = run("synth", "--duration", "0.3", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    bag = tmp_path / "data" / "gl-hover-s0.bag"
    truth = tmp_path / "data" / "gl-hover-s0.truth.json"
    assert _tree(tmp_path) == ["data", "data/gl-hover-s0.bag", "data/gl-hover-s0.truth.json"]
    assert bag.read_bytes()[:13] == b"#ROSBAG V2.0\n"  # ROS1 bag format 2.0 magic
    doc = json.loads(truth.read_text(encoding="utf-8"))
    assert doc["config"] == SynthConfig(duration_s=0.3).model_dump(mode="json")  # the resolved config is stored
    first = proc.stdout.splitlines()[0]
    assert first.startswith("wrote ")
    assert "gl-hover-s0.bag" in first


def test_synth_quiet_prints_nothing(tmp_path):
    proc = run("--quiet", "synth", "--duration", "0.3", "--seed", "1", "out.bag", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    assert _tree(tmp_path) == ["out.bag", "out.truth.json"]


def _fail_on_third_render(monkeypatch) -> None:
    from fusion_data.synth import camera

    original = camera.CameraSim.render
    calls = {"n": 0}

    def render(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("render failed on purpose")
        return original(self, *args, **kwargs)

    monkeypatch.setattr(camera.CameraSim, "render", render)


def test_failed_recording_leaves_nothing(tmp_path, monkeypatch):
    from fusion_data.synth.recorder import synthesize

    _fail_on_third_render(monkeypatch)
    with pytest.raises(RuntimeError, match="on purpose"):
        synthesize(SynthConfig(duration_s=0.6), tmp_path / "x.bag")
    assert _tree(tmp_path) == []


def test_failed_overwrite_keeps_the_old_recording(tmp_path, monkeypatch):
    from fusion_data.synth.recorder import synthesize

    (tmp_path / "x.bag").write_bytes(b"old recording")
    (tmp_path / "x.truth.json").write_text('{"old": true}', encoding="utf-8")
    _fail_on_third_render(monkeypatch)
    with pytest.raises(RuntimeError, match="on purpose"):
        synthesize(SynthConfig(duration_s=0.6), tmp_path / "x.bag", overwrite=True)
    assert _tree(tmp_path) == ["x.bag", "x.truth.json"]
    assert (tmp_path / "x.bag").read_bytes() == b"old recording"
    assert json.loads((tmp_path / "x.truth.json").read_text(encoding="utf-8")) == {"old": True}


def test_failed_commit_leaves_no_sidecar(tmp_path, monkeypatch):
    from fusion_data.synth import recorder

    real_replace = os.replace

    def replace(src, dst, *args, **kwargs):
        if Path(src).parent.name.endswith(".partial"):  # the move of the staged recording
            raise OSError("rename failed on purpose")
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(InputError, match=r"x\.bag: cannot write the recording: rename failed on purpose") as info:
        recorder.synthesize(SynthConfig(duration_s=0.3), tmp_path / "x.bag")
    assert isinstance(info.value.__cause__, OSError)
    assert _tree(tmp_path) == []
