"""Packaging: the engine never imports Qt/VTK; the install finds its resources; the wheel
holds the packages and their data (and not examples/ or tests/); README and .ci/run agree."""
from __future__ import annotations

import importlib.util
import os
import re
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GUI_MODULES = ("PySide6", "shiboken6", "vtk", "vtkmodules", "pyvista", "pyvistaqt", "qtpy",
               "pyqtgraph")


def test_engine_imports_no_gui_modules():
    """Import every engine module in a fresh interpreter and inspect sys.modules."""
    code = textwrap.dedent(f"""
        import importlib, pkgutil, sys
        import handstudio.engine as engine
        names = [m.name for m in pkgutil.walk_packages(engine.__path__, "handstudio.engine.")]
        for n in names:
            importlib.import_module(n)
        bad = sorted(m for m in sys.modules if m.split(".")[0] in {GUI_MODULES!r})
        print(len(names), ",".join(bad))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    n, _, bad = r.stdout.strip().partition(" ")
    assert int(n) >= 30
    assert bad == "", f"engine imported GUI modules: {bad}"


def _clean_env() -> dict:
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def test_installed_package_is_one_namespace(tmp_path):
    """From outside the source tree, the installed package is `handstudio`: it loads the
    template and runs, and claims no generic top-level names (app, engine, resources)."""
    code = textwrap.dedent("""
        import importlib, json
        import handstudio.engine, handstudio.resources
        from handstudio.engine.model.template import load_template
        from importlib import resources as r
        m = load_template()
        names = sorted(p.name for p in r.files("handstudio.resources").iterdir())
        generic = {}
        for name in ("app", "engine", "resources"):
            try:
                importlib.import_module(name)
                generic[name] = "imported"
            except ModuleNotFoundError:
                generic[name] = "absent"
        print(json.dumps({"M": m.n_vertices, "files": names, "generic": generic}))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=tmp_path, env=_clean_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    import json
    out = json.loads(r.stdout)
    assert out["M"] > 100
    assert "template_right.npz" in out["files"]
    assert any(n.startswith("LICENSE") for n in out["files"])
    assert out["generic"] == {"app": "absent", "engine": "absent", "resources": "absent"}
    # the console script of the same environment
    script = Path(sys.executable).with_name("handstudio")
    assert script.exists(), f"no handstudio script beside {sys.executable}"
    r = subprocess.run([str(script), "info", "--json"], capture_output=True, text=True,
                       cwd=tmp_path, env=_clean_env(), timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["control_vertices"] == out["M"]
    r = subprocess.run([str(script), "--help"], capture_output=True, text=True, cwd=tmp_path,
                       env=_clean_env(), timeout=60)
    assert r.returncode == 0 and "info" in r.stdout


def test_every_package_folder_is_installed():
    """The src layout finds packages by their __init__.py: a folder of modules without one
    imports in the tree (as a namespace package) and is missing from a real install."""
    import tomllib

    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert find["packages"]["find"]["where"] == ["src"]
    pkg = ROOT / "src" / "handstudio"
    folders = {p.parent for p in pkg.rglob("*.py") if "__pycache__" not in p.parts}
    missing = sorted(str(f.relative_to(ROOT)) for f in folders if not (f / "__init__.py").is_file())
    assert not missing, f"folders with modules but no __init__.py: {missing}"
    assert sorted(p.name for p in (ROOT / "src").iterdir() if p.name != "__pycache__"
                  and not p.name.endswith(".egg-info")) == ["handstudio"]


def test_wheel_contents(tmp_path):
    """Build the wheel (no dependencies, no network) and check what it ships."""
    if importlib.util.find_spec("setuptools") is None or importlib.util.find_spec("wheel") is None:
        pytest.skip("setuptools and wheel are needed to build the wheel offline")
    src = tmp_path / "src"       # a copy: a build in the tree would leave build/ there
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__",
                                                                          "*.egg-info"))
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                        "--no-build-isolation", "-q", "-w", str(tmp_path), str(src)],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr + r.stdout
    wheels = list(tmp_path.glob("handstudio-*.whl"))
    assert len(wheels) == 1
    wheel = zipfile.ZipFile(wheels[0])
    names = wheel.namelist()
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"handstudio"}, tops
    for needed in ("handstudio/app/cli.py", "handstudio/app/view3d.py",
                   "handstudio/engine/model/hand_model.py", "handstudio/engine/surface/loop.py",
                   "handstudio/resources/__init__.py", "handstudio/resources/template_right.npz",
                   "handstudio/engine/formats/datasets/nyu.py", "handstudio/engine/formats/realsense_file.py"):
        assert needed in names, needed
    assert any(re.match(r"handstudio/resources/LICENSE", n) for n in names)
    for py in (ROOT / "src").rglob("*.py"):      # every module of the tree is in the wheel
        if "__pycache__" not in py.parts:
            rel = py.relative_to(ROOT / "src").as_posix()
            assert rel in names, rel
    assert not any(n.startswith(("handstudio/examples/", "handstudio/tests/", "examples/",
                                 "tests/", "benchmarks/", "tools/")) for n in names)
    entry = [n for n in names if n.endswith("entry_points.txt")]
    assert "handstudio = handstudio.app.cli:main" in wheel.read(entry[0]).decode()
    meta = wheel.read([n for n in names if n.endswith(".dist-info/METADATA")][0]).decode()
    assert re.search(r"^License-Expression: MIT$", meta, re.M), meta[:800]
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def test_readme_test_command_is_what_ci_runs():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(r'^TEST_COMMAND=(.*)$', ci, re.M)
    assert m, ".ci/run must define TEST_COMMAND=..."
    cmd = m.group(1).strip().strip("'")
    assert cmd in readme, f"README does not show the CI test command: {cmd}"

