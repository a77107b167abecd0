"""Fuzzing the file loaders: random bytes and mutations of valid files must either load
or raise HandStudioError - no other exception escapes, and nothing hangs."""
import io
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.formats.clouds import load_points, save_points
from handstudio.engine.formats.depth_image import load_depth_image
from handstudio.engine.formats.recording import read_recording
from tests.engine.pcd_helpers import write_pcd, write_ply_variant

# the "handstudio" profile (tests/conftest.py): derandomized, a deadline below pytest's timeout
SETTINGS = settings(max_examples=int(os.environ.get("HANDSTUDIO_FUZZ_EXAMPLES", 60)),
                    derandomize=not os.environ.get("HANDSTUDIO_FUZZ_EXAMPLES"),
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
SMALL_CAM = Camera(16, 12, 10.0, 10.0, 8.0, 6.0, None, 1e-3, "tiny")


def _valid_files():
    """{suffix: [bytes of valid files]} built once."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(12, 3)) * 0.05
    n = rng.normal(size=(12, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    out = {}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        save_points(d / "a.ply", p, n)
        save_points(d / "b.npy", p, n)
        save_points(d / "c.xyz", p, n)
        write_ply_variant(d / "v.ply", p, n, endian=">")
        (d / "asc.ply").write_bytes(
            b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
            b"property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
            b"0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
        for mode in ("ascii", "binary", "binary_compressed"):
            write_pcd(d / f"{mode}.pcd", p, n, mode=mode)
        (d / "m.obj").write_text("\n".join([f"v {a} {b} {c}" for a, b, c in p] +
                                           [f"vn {a} {b} {c}" for a, b, c in n] + ["f 1 2 3"]))
        z = (rng.uniform(400, 900, SMALL_CAM.shape)).astype(np.uint16)
        Image.fromarray(z).save(d / "d.png")
        buf = io.BytesIO()
        np.save(buf, z)
        (d / "d.npy").write_bytes(buf.getvalue())
        for f in sorted(d.iterdir()):
            out.setdefault(f.suffix, []).append(f.read_bytes())
    return out


VALID = _valid_files()
POINT_SUFFIXES = [".ply", ".pcd", ".xyz", ".npy", ".obj"]


def check_message(exc, name) -> None:
    """The project's error for a bad file: one line that names the file ("FILE: what is
    wrong")."""
    text = str(exc)
    assert "\n" not in text, text
    assert str(name) in text, f"the message does not name {name}: {text}"


def _load(kind, suffix, data):
    fd, name = tempfile.mkstemp(suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        try:
            if kind == "points":
                fr = load_points(name)
                assert np.isfinite(fr.points).all() and fr.n_points > 0
            else:
                z = load_depth_image(name, SMALL_CAM)
                assert z.shape == SMALL_CAM.shape
        except HandStudioError as e:
            check_message(e, name)
    finally:
        os.unlink(name)


@st.composite
def mutated(draw, sources):
    data = bytearray(draw(st.sampled_from(sources)))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "dup", "digit"]))
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "cut":
            del data[i:i + draw(st.integers(1, 64))]
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "dup":
            data[i:i] = data[i:i + draw(st.integers(1, 32))]
        else:  # change a digit in a header (counts, sizes)
            digits = [k for k, b in enumerate(data[:400]) if 48 <= b <= 57]
            if digits:
                data[draw(st.sampled_from(digits))] = draw(st.integers(48, 57))
    return bytes(data)


@pytest.mark.parametrize("suffix", POINT_SUFFIXES)
@SETTINGS
@given(data=st.data())
def test_mutated_point_files(suffix, data):
    _load("points", suffix, data.draw(mutated(VALID[suffix])))


@pytest.mark.parametrize("suffix", POINT_SUFFIXES + [".png"])
@SETTINGS
@given(blob=st.binary(max_size=300))
def test_random_bytes(suffix, blob):
    kind = "depth" if suffix == ".png" else "points"
    header = {".ply": b"ply\n", ".pcd": b"FIELDS x y z\n", ".npy": b"\x93NUMPY", ".png": b"\x89PNG\r\n\x1a\n"}
    _load(kind, suffix, header.get(suffix, b"") + blob)


@pytest.mark.parametrize("suffix", [".png", ".npy"])
@SETTINGS
@given(data=st.data())
def test_mutated_depth_images(suffix, data):
    _load("depth", suffix, data.draw(mutated(VALID[suffix])))


@SETTINGS
@given(text=st.text(max_size=200))
def test_random_recording_metadata(tmp_path, text):
    (tmp_path / "camera.json").write_text(text)
    try:
        read_recording(tmp_path)
    except HandStudioError as e:
        check_message(e, tmp_path / "camera.json")
