"""SIGKILL during every write the project makes leaves the old file, and no stray temp file
after the next save (issue 15).

A child process writes version "A" of one target, then version "B" with the atomic
writer's test hook set (engine.core.atomic_file.STOP_HOOK) to stop it when half of the
file's bytes (half of A's size) are in the temp file: the child says so and blocks, and
the parent kills it there with SIGKILL. The kill lands half way through the write on
every run, whatever the machine's speed: the target must then load and be "A", the
killed write's temp file must be left beside it, and one more save (in this process)
must remove it and leave the new version.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

KINDS = ["project", "autosave", "result", "model", "glb", "obj", "points", "recording",
         "depth_png", "checkpoint"]

_CHILD = r"""
import sys, threading
from pathlib import Path
from handstudio.engine.core import atomic_file
from tests.engine.test_kill_during_save import _written, write
kind, path = sys.argv[1], sys.argv[2]
write(kind, path, "A")
size = _written(kind, Path(path)).stat().st_size
def pause(tmp):
    print("stopped", size // 2, tmp, flush=True)
    threading.Event().wait()            # until the parent's SIGKILL
atomic_file.STOP_HOOK = (size // 2, pause)
write(kind, path, "B")
print("not stopped: the write did not go through engine.core.atomic_file", flush=True)
"""


def _model():
    from handstudio.engine.model.template import load_template
    return load_template()


def _project(version):
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry

    rng = np.random.default_rng(0)
    fr = Frame(points=rng.normal(size=(20_000, 3)), source=version)
    return Project(model=_model(), subjects=(SubjectEntry(version, frames=(FrameEntry(frame=fr),)),))


def _result(version):
    from handstudio.engine.fit.result import FitResult

    m = _model()
    n = 10_000
    rng = np.random.default_rng(1)
    return FitResult(model=m, beta=m.default_beta(), thetas=np.zeros((1, m.n_dofs)),
                     init_thetas=np.zeros((1, m.n_dofs)), init_method=version,
                     points=[rng.normal(size=(n, 3))], normals=[None],
                     faces=[np.zeros(n, np.int64)], barys=[np.full((n, 2), 0.3)],
                     distances=[np.zeros(n)], sources=(version,), report={"v": version})


def write(kind, path, version):
    """Write `version` ("A" or "B") of the target of `kind` at `path`."""
    path = Path(path)
    if kind == "project":
        from handstudio.engine.files.project import save_project
        save_project(path, _project(version))
    elif kind == "autosave":
        from handstudio.engine.files.project import save_autosave
        save_autosave(_project(version), path)
    elif kind == "result":
        from handstudio.engine.fit.result import save_result
        save_result(_result(version), path)
    elif kind == "model":
        from handstudio.engine.model.hand_model import save_model
        m = _model()
        save_model(m.with_basis(m.V, m.L, meta={"v": version}), path)
    elif kind == "glb":
        from handstudio.engine.files.export import write_glb
        write_glb(path, _model(), level=2, extras={"v": version})
    elif kind == "obj":
        from handstudio.engine.files.export import write_posed_mesh
        write_posed_mesh(path, _model(), level=2, comment=version)
    elif kind == "points":
        from handstudio.engine.formats.clouds import save_points
        save_points(path, np.full((30_000, 3), 0.5 if version == "A" else 0.25))
    elif kind == "recording":
        from handstudio.engine.formats.recording import write_recording_meta
        write_recording_meta(path.parent, "points", None, frames=[version] * 20_000)
    elif kind == "depth_png":
        from handstudio.engine.formats.depth_image import save_depth_png
        save_depth_png(path, np.full((256, 256), 0.5 if version == "A" else 0.25), 1e-3)
    elif kind == "checkpoint":
        from handstudio.engine.core.npz import write_npz_atomic
        write_npz_atomic(path, {"kind": np.array("handstudio-train-checkpoint"),
                                "v": np.array(version),
                                "x": np.random.default_rng(0).normal(size=100_000)})


def version_of(kind, path) -> str:
    """Load the target with the project's own reader; "A" or "B" (raises if broken)."""
    path = Path(path)
    if kind in ("project", "autosave"):
        from handstudio.engine.files.project import autosave_path, load_project
        p = load_project(autosave_path(path) if kind == "autosave" else path)
        return p.subjects[0].name
    if kind == "result":
        from handstudio.engine.fit.result import load_result
        return load_result(path).init_method
    if kind == "model":
        from handstudio.engine.model.hand_model import load_model
        return load_model(path).meta["v"]
    if kind == "glb":
        from tests.glb_reader import read_glb_arrays
        arrays = read_glb_arrays(path.read_bytes())        # the whole file parses
        assert len(arrays["indices"]) > 0
        return arrays["extras"]["handstudio"]["v"]
    if kind == "obj":
        from handstudio.engine.formats.clouds import load_points
        lines = path.read_text().splitlines()
        assert lines[-1].startswith("f ")                  # complete to its last face
        load_points(path)
        return lines[0][2:]
    if kind == "points":
        from handstudio.engine.formats.clouds import load_points
        z = load_points(path).points[0, 0]
        return "A" if z == 0.5 else "B"
    if kind == "recording":
        import json
        frames = json.loads((path.parent / "camera.json").read_text())["frames"]
        assert len(frames) == 20_000
        return frames[0]
    if kind == "depth_png":
        from handstudio.engine.formats.depth_image import read_png16
        return "A" if read_png16(path)[0, 0] == 500 else "B"
    if kind == "checkpoint":
        from handstudio.engine.core import guard
        d = guard.load_npz(path, guard.CHECKPOINT_LIMITS)
        assert d["x"].shape == (100_000,)
        return str(d["v"])
    raise AssertionError(kind)


def _target(tmp_path, kind):
    names = {"project": "p.hsproj", "autosave": "p.hsproj", "result": "r.npz", "model": "m.npz",
             "glb": "h.glb", "obj": "h.obj", "points": "c.ply", "recording": "camera.json",
             "depth_png": "d.png", "checkpoint": "ck.npz"}
    return tmp_path / names[kind]


def _written(kind, target):
    if kind == "autosave":
        from handstudio.engine.files.project import autosave_path
        return autosave_path(target)
    return target


def _temps(path):
    return sorted(p.name for p in path.parent.glob(f".{path.name}.*.tmp"))


@pytest.mark.parametrize("kind", KINDS)
def test_sigkill_mid_write_leaves_old_or_new_and_no_stray_temp(tmp_path, kind):
    target = _target(tmp_path, kind)
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, kind, str(target)], cwd=root,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()            # blocks until the child is half way
        assert line.startswith("stopped "), (line, proc.stderr.read() if not line else "")
        _, half, tmp = line.split(maxsplit=2)
        tmp = Path(tmp.strip())
        assert tmp.is_file() and tmp.stat().st_size >= 1
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    written = _written(kind, target)
    assert version_of(kind, target) == "A"       # the old file, intact
    assert _temps(written) == [tmp.name]         # the killed write's half file
    print(f"{kind}: killed after {half} bytes of the temp file; left {tmp.name}")
    write(kind, target, "B")                     # the next save cleans what the kill left
    assert _temps(written) == [] and version_of(kind, target) == "B"


def test_a_live_writers_temp_file_is_left_alone(tmp_path):
    from handstudio.engine.core.atomic_file import atomic_write_bytes, stale_temps

    target = tmp_path / "x.json"
    live = tmp_path / f".x.json.{os.getppid()}.abcd.tmp"     # our parent process is alive
    dead = tmp_path / ".x.json.999999999.abcd.tmp"           # no such process
    live.write_bytes(b"")
    dead.write_bytes(b"")
    assert stale_temps(target) == [dead]
    atomic_write_bytes(target, b"{}")
    assert live.exists() and not dead.exists()
