"""Packaging: the wheel's real contents, an install into a clean virtual environment, and import hygiene."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

import fusion_data

ROOT = Path(__file__).resolve().parents[1]
PRESET_IN_WHEEL = "fusion_configs/rig/bit-mid40-zed2.yaml"
IMPORT_NAMES = {"fusion_cli", "fusion_configs", "fusion_data", "fusion_eval", "fusion_pipeline", "fusion_train"}
# source folder -> import name (pyproject.toml's package-dir)
SOURCE_PACKAGES = {"fusion_data": "fusion_data", "train": "fusion_train", "eval": "fusion_eval",
                   "pipeline": "fusion_pipeline", "configs": "fusion_configs"}
ENV = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV", "PYTHONSTARTUP")}
ENV.update(COLUMNS="200", NO_COLOR="1", TERM="dumb", PIP_NO_INPUT="1", PIP_DISABLE_PIP_VERSION_CHECK="1")

_SKIP_DIRS = {".git", "build", "dist", "__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache", ".venv",
              ".ci-venv", "runs"}


def _copy_source(dest: Path) -> Path:
    """The project without build outputs and data, so the build neither writes into the checkout
    (``build/``, egg-info) nor picks up stale files from an earlier build."""

    def ignore(folder: str, names: list[str]) -> set[str]:
        skip = {n for n in names if n in _SKIP_DIRS or n.endswith((".egg-info", ".partial"))}
        if Path(folder) == ROOT:
            skip |= {"data"} & set(names)
        return skip

    shutil.copytree(ROOT, dest, ignore=ignore)
    return dest


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("wheel")
    src = _copy_source(work / "src")
    out = work / "dist"
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", str(out), str(src)],
        cwd=work, env=ENV, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    wheels = sorted(out.glob("*.whl"))
    assert len(wheels) == 1, wheels
    return wheels[0]


@pytest.mark.slow
def test_wheel_top_level_names(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    top = {n.split("/", 1)[0] for n in names}
    dist_info = {t for t in top if t.endswith(".dist-info")}
    assert dist_info == {f"fusion_uav-{fusion_data.__version__}.dist-info"}
    assert top - dist_info == IMPORT_NAMES
    for generic in ("train", "eval", "cli", "cli.py", "configs", "tests", "benchmarks", "data", "docs"):
        assert generic not in top
    assert not any(t.endswith(".data") for t in top)  # no scripts or data outside the packages
    assert not any("/tests/" in n or n.startswith("tests/") or "conftest" in n for n in names)
    # the root folder maps to fusion_cli: nothing but the CLI module may ride along
    assert {n for n in names if n.startswith("fusion_cli/")} <= {"fusion_cli/cli.py", "fusion_cli/__init__.py"}
    assert "fusion_cli/cli.py" in names


@pytest.mark.slow
def test_wheel_ships_the_preset_and_every_module(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        assert PRESET_IN_WHEEL in names
        assert zf.read(PRESET_IN_WHEEL) == (ROOT / "configs" / "rig" / "bit-mid40-zed2.yaml").read_bytes()
        entry_points = zf.read(f"fusion_uav-{fusion_data.__version__}.dist-info/entry_points.txt").decode()
    assert "fusion = fusion_cli.cli:main" in entry_points.replace("  ", " ")
    # every module and YAML preset of the source folders is in the wheel (the packages are listed by hand)
    missing = []
    for folder, name in SOURCE_PACKAGES.items():
        base = ROOT / folder
        for path in base.rglob("*"):
            if "__pycache__" in path.parts or not path.is_file() or path.suffix not in (".py", ".yaml"):
                continue
            inside = f"{name}/{path.relative_to(base).as_posix()}"
            if inside not in names:
                missing.append(inside)
    assert not missing, f"not in the wheel: {missing}"


def _site_packages(python: Path) -> Path:
    out = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         env=ENV, capture_output=True, text=True, check=True, timeout=60)
    return Path(out.stdout.strip())


@pytest.mark.slow
def test_wheel_installs_into_a_clean_venv(wheel, tmp_path):
    venv = tmp_path / "venv"
    # no pip of its own: the current environment's pip is found through the .pth below
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], env=ENV, check=True, timeout=120)
    python = venv / "bin" / "python"
    site = _site_packages(python)
    assert site.is_relative_to(venv)
    # dependencies from this environment; .pth files inside that folder (the editable install's finder) are
    # not processed, so the project's source tree cannot leak in
    here = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "zz_outer_env.pth").write_text("".join(f"{p}\n" for p in sorted(here)), encoding="utf-8")
    install = subprocess.run(
        [str(python), "-m", "pip", "install", "--no-deps", "--no-index", "--ignore-installed", "-q", str(wheel)],
        cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=300,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    script = venv / "bin" / "fusion"
    assert script.is_file()

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = subprocess.run([str(script), "--help"], cwd=elsewhere, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "synth" in proc.stdout
    proc = subprocess.run([str(script), "--version"], cwd=elsewhere, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.stdout.strip() == f"fusion {fusion_data.__version__}"

    code = (
        "import sys, fusion_data, fusion_cli.cli, fusion_configs, fusion_train, fusion_eval, fusion_pipeline\n"
        "from fusion_data.rig import load_rig\n"
        "from fusion_data.config import resolve_preset\n"
        "rig = load_rig('bit-mid40-zed2')\n"
        "print(fusion_data.__file__); print(fusion_cli.cli.__file__); print(fusion_configs.__file__)\n"
        "print(resolve_preset('rig', 'bit-mid40-zed2')); print(rig.name, rig.camera.width, rig.camera.height)\n"
    )
    proc = subprocess.run([str(python), "-c", code], cwd=elsewhere, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    *files, rig_line = proc.stdout.strip().splitlines()
    assert len(files) == 4
    for f in files:
        path = Path(f).resolve()
        assert path.is_relative_to(venv.resolve()), f
        assert not path.is_relative_to(ROOT), f
    assert rig_line == "bit-mid40-zed2 672 376"

    # a short recording from the installed package, in the unrelated folder
    proc = subprocess.run([str(script), "--quiet", "synth", "--duration", "0.3", "out.bag"], cwd=elsewhere,
                          env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (elsewhere / "out.bag").is_file() and (elsewhere / "out.truth.json").is_file()


def _imported(modules: list[str], cwd: Path) -> set[str]:
    code = f"import sys\nfor m in {modules!r}: __import__(m)\nprint(' '.join(sorted(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", code], cwd=cwd, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    return set(proc.stdout.split())


@pytest.mark.parametrize("module", ["fusion_data", "fusion_data.synth.recorder"])
def test_fusion_data_does_not_import_torch(module, tmp_path):
    loaded = _imported([module], tmp_path)
    assert module in loaded
    assert not {m for m in loaded if m == "torch" or m.startswith("torch.")}


def test_no_fusion_data_module_imports_torch(tmp_path):
    """fusion_data must import without torch (dataset building runs without it): every module of it."""
    modules = []
    for path in sorted((ROOT / "fusion_data").rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        parts = path.relative_to(ROOT).with_suffix("").parts
        modules.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    assert "fusion_data.synth.recorder" in modules
    loaded = _imported(modules, tmp_path)
    assert "torch" not in loaded
