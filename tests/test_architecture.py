"""The house: the engine's layers import downward only and the engine imports no app, Qt,
VTK or pyvista; the app's parts import downward only (panels know no controllers, the
controllers no window) and what runs headless imports no Qt (import-linter contracts in
pyproject.toml; function-level imports count)."""
from __future__ import annotations

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "src" / "handstudio"
# lint-imports, run by this interpreter (so it analyses the handstudio this run imports)
LINT = ("import sys; sys.argv = ['lint-imports', *sys.argv[1:]]; "
        "import importlinter.cli as c; sys.exit(c.lint_imports_command())")


def _lint(config: Path, cwd: Path, path_first: Path | None = None):
    if importlib.util.find_spec("importlinter") is None:
        pytest.skip("import-linter is not installed (pip install '.[dev]')")
    code = LINT if path_first is None else f"import sys; sys.path.insert(0, {str(path_first)!r}); " + LINT
    return subprocess.run([sys.executable, "-c", code, str(config)], capture_output=True,
                          text=True, timeout=300, cwd=cwd)


def test_import_contracts_are_kept():
    r = _lint(ROOT / "pyproject.toml", ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "0 broken" in r.stdout


@pytest.mark.parametrize("where, line, says", [
    ("engine/model/joint_limits.py", "from handstudio.engine.fit import personalize",
     "handstudio.engine.model is not allowed to import handstudio.engine.fit"),
    ("engine/solve/lm.py", "from handstudio.engine.fit import personalize",
     "handstudio.engine.solve is not allowed to import handstudio.engine.fit"),
    ("engine/learn/trainer.py", "from handstudio.engine.learn import distributed",
     "handstudio.engine.learn.trainer -> handstudio.engine.learn.distributed"),
    ("engine/fit/fast_init.py", "from handstudio.engine.fit import subject",
     "handstudio.engine.fit.fast_init -> handstudio.engine.fit.subject"),
    ("engine/fit/energy.py", "from handstudio.engine.fit import personalize",
     "handstudio.engine.fit.energy -> handstudio.engine.fit.personalize"),
    ("engine/evaluate/joints.py", "from handstudio.engine.jobs import joint_evaluation",
     "handstudio.engine.evaluate is not allowed to import handstudio.engine.jobs"),
    ("engine/surface/loop.py", "from handstudio.engine.model import hand_model",
     "handstudio.engine.surface is not allowed to import handstudio.engine.model"),
    ("app/panels/live_panel.py", "from handstudio.app.controllers import live",
     "handstudio.app.panels is not allowed to import handstudio.app.controllers"),
    ("app/controllers/pose.py", "from handstudio.app import main_window",
     "handstudio.app.controllers is not allowed to import handstudio.app.main_window"),
    ("app/session.py", "from PySide6 import QtCore",
     "handstudio.app.session is not allowed to import PySide6"),
    ("engine/formats/ply.py", "from handstudio.engine.fit import result",
     "handstudio.engine.formats is not allowed to import handstudio.engine.fit"),
    ("engine/formats/recording.py", "from handstudio.engine.data import sources",
     "handstudio.engine.formats.recording -> handstudio.engine.data.sources"),
    ("engine/data/frame.py", "from handstudio.engine.formats import clouds",
     "handstudio.engine.data.frame is not allowed to import handstudio.engine.formats"),
    ("app/panels/scatter_panel.py", "import pyvista",
     "handstudio.app.panels.scatter_panel -> pyvista"),
])
def test_contracts_catch_an_upward_import(tmp_path, where, line, says):
    """The contracts are not vacuous: a copy of the tree with one upward import (inside a
    function) is reported broken."""
    pkg = tmp_path / "handstudio"
    shutil.copytree(PKG, pkg, ignore=shutil.ignore_patterns("__pycache__", "resources"))
    with open(pkg / where, "a") as fh:
        fh.write(f"\n\ndef _upward():\n    {line}  # noqa\n")
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    r = _lint(tmp_path / "pyproject.toml", tmp_path, path_first=tmp_path)
    assert r.returncode != 0, r.stdout[-2000:]
    assert says in r.stdout


def test_the_house_stays_small_where_it_was_big():
    """Issue 12's sizes: the shell window under 500 lines, no app module over 600, and the
    engine's modules inside its parts (only engine/__init__.py directly in engine/)."""
    lines = {p.relative_to(PKG).as_posix(): len(p.read_text(encoding="utf-8").splitlines())
             for p in (PKG / "app").rglob("*.py")}
    assert lines["app/main_window.py"] < 500, lines["app/main_window.py"]
    big = {k: n for k, n in lines.items() if n > 600}
    assert not big, big
    assert sorted(p.name for p in (PKG / "engine").glob("*.py")) == ["__init__.py"]
