"""Hypothesis fuzz loops over the archive and JSON readers (models, fit results, projects,
pose files, camera.json, export sources), run by tests/engine/test_fuzz_files.py inside a
child process under a memory cap (tests/hostile.py). Each loop mutates valid files (raw
bytes, and single zip members behind an intact zip structure, so the .npy headers and
JSON are reached) and requires: it loads, or raises HandStudioError naming the file.

Seeded and bounded: the suite's Hypothesis profile (tests/conftest.py: derandomized, a
deadline per example below pytest's timeout), max_examples from HANDSTUDIO_FUZZ_EXAMPLES
(default 40).
"""
from __future__ import annotations

import io
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from handstudio.engine.core.errors import HandStudioError
from tests.conftest import HYPOTHESIS_DEADLINE_S  # noqa: F401 - loads the suite's profile

EXAMPLES = int(os.environ.get("HANDSTUDIO_FUZZ_EXAMPLES", 40))
SETTINGS = settings(max_examples=EXAMPLES, suppress_health_check=list(HealthCheck))


def _valid(kind: str, d: Path) -> bytes:
    from handstudio.engine.data.frame import Frame
    from handstudio.engine.files.project import FrameEntry, Project, SubjectEntry, save_project
    from handstudio.engine.fit.result import FitResult, save_result
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template

    m = load_template()
    p = d / f"valid.{kind}"
    if kind == "model":
        save_model(m, p)
    elif kind in ("result", "export"):
        n = 8
        res = FitResult(model=m, beta=m.default_beta(), thetas=np.zeros((1, m.n_dofs)),
                        init_thetas=np.zeros((1, m.n_dofs)), init_method="auto",
                        points=[np.full((n, 3), 0.1)], normals=[None], faces=[np.zeros(n, np.int64)],
                        barys=[np.full((n, 2), 0.3)], distances=[np.zeros(n)], sources=("a",),
                        report={"rmse_mm": 1.0})
        save_result(res, p)
    elif kind == "project":
        fr = Frame(points=np.full((5, 3), 0.2), normals=np.tile([0, 0, -1.0], (5, 1)), timestamp=1.0)
        save_project(p, Project(model=m, subjects=(SubjectEntry(
            "s", frames=(FrameEntry(frame=fr),), thetas=np.zeros((1, m.n_dofs))),),
            settings={"a": 1}))
    elif kind == "pose":
        p.write_text(json.dumps({"theta": [0.0] * m.n_dofs}))
    elif kind == "camera":
        p.write_text(json.dumps({"format": "handstudio-recording", "version": 1, "kind": "points",
                                 "camera": {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0,
                                            "cx": 32.0, "cy": 24.0}, "frames": ["0.xyz"]}))
    return p.read_bytes()


@st.composite
def _mutated(draw, data: bytes):
    """Raw byte mutations: flips, truncation, splices, insertions of boundary values."""
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "trunc", "insert", "dup", "num"]))
        i = draw(st.integers(0, max(len(b) - 1, 0)))
        if op == "flip" and b:
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "trunc":
            del b[i:]
        elif op == "insert":
            b[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "dup" and b:
            j = draw(st.integers(i, len(b)))
            b[i:i] = b[i:j][:4096]
        elif op == "num":
            b[i:i + 4] = draw(st.sampled_from([b"\xff\xff\xff\x7f", b"\x00\x00\x00\x80",
                                               b"9999", b"-1", b"NaN", b"1e308"]))
    return bytes(b)


@st.composite
def _member_mutated(draw, data: bytes):
    """One zip member mutated (its bytes fuzzed, or its .npy header rewritten), the
    archive rebuilt around it."""
    with zipfile.ZipFile(io.BytesIO(data)) as zi:
        members = [(i.filename, zi.read(i)) for i in zi.infolist()]
    k = draw(st.integers(0, len(members) - 1))
    name, content = members[k]
    if name.endswith(".npy") and draw(st.booleans()):
        shape = draw(st.lists(st.integers(-1, 1 << 40), min_size=0, max_size=4))
        descr = draw(st.sampled_from(["<f8", "<i8", "|b1", "<U3", "|O", "<c16", "V8", "|S5"]))
        head = ("{'descr': '%s', 'fortran_order': %s, 'shape': (%s), }" %
                (descr, draw(st.sampled_from(["False", "True", "7"])),
                 ", ".join(map(str, shape)) + ("," if len(shape) == 1 else ""))).encode()
        content = b"\x93NUMPY\x01\x00" + len(head).to_bytes(2, "little") + head + content[128:][:4096]
    else:
        content = draw(_mutated(content))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zo:
        for i, (n, c) in enumerate(members):
            zo.writestr(n, content if i == k else c)
    return buf.getvalue()


def _load(kind: str, path: Path):
    from handstudio.engine.files.export import load_export_source
    from handstudio.engine.files.project import file_kind, load_project
    from handstudio.engine.formats.pose_file import load_pose_file
    from handstudio.engine.fit.result import load_result
    from handstudio.engine.formats.recording import read_recording
    from handstudio.engine.model.hand_model import load_model

    if kind == "model":
        load_model(path)
    elif kind == "result":
        load_result(path)
    elif kind == "export":
        file_kind(path)
        load_export_source(path)
    elif kind == "project":
        load_project(path)
    elif kind == "pose":
        load_pose_file(path, 29)
    elif kind == "camera":
        (path.parent / "0.xyz").write_text("0 0 0.5\n")
        read_recording(path.parent)


def _check(kind: str, data: bytes):
    with tempfile.TemporaryDirectory() as d:
        name = {"camera": "camera.json", "pose": "p.json", "project": "p.hsproj"}.get(kind, "f.npz")
        path = Path(d) / name
        path.write_bytes(data)
        try:
            _load(kind, path)
        except HandStudioError as e:
            assert str(path) in str(e) or path.name in str(e) or str(Path(d)) in str(e), str(e)


def fuzz(kind: str) -> None:
    """Run the fuzz loop of one reader (raises on the first escape)."""
    with tempfile.TemporaryDirectory() as d:
        valid = _valid(kind, Path(d))
    strategies = [_mutated(valid)]
    if kind in ("model", "result", "project", "export"):
        strategies.append(_member_mutated(valid))

    @SETTINGS
    @given(st.one_of(*strategies))
    def run(data):
        _check(kind, data)

    run()
