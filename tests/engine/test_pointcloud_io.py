"""Point-cloud readers and writers: every format, with and without normals, and bad files."""
import numpy as np
import pytest
import trimesh

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.frame import Frame
from handstudio.engine.formats.clouds import load_points, save_points
from handstudio.engine.formats.pcd import lzf_decompress
from tests.engine.pcd_helpers import lzf_compress, write_pcd, write_ply_variant


@pytest.fixture
def cloud():
    rng = np.random.default_rng(7)
    p = rng.normal(size=(200, 3)) * 0.05 + [0, 0, 0.6]
    n = rng.normal(size=(200, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return p, n


@pytest.mark.parametrize("suffix", [".ply", ".npy", ".xyz"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_save_load_round_trip(tmp_path, cloud, suffix, with_normals):
    p, n = cloud
    path = tmp_path / f"c{suffix}"
    save_points(path, p, n if with_normals else None)
    fr = load_points(path)
    tol = 1e-6 if suffix == ".ply" else 1e-8     # PLY is written as float32
    assert fr.n_points == 200 and np.abs(fr.points - p).max() < tol
    assert (fr.normals is not None) == with_normals
    if with_normals:
        assert np.abs(fr.normals - n).max() < 1e-6
    assert fr.source == path.name and fr.camera is None


def test_save_a_frame(tmp_path, cloud):
    p, n = cloud
    save_points(tmp_path / "f.ply", Frame(p, n))
    assert np.allclose(load_points(tmp_path / "f.ply").normals, n, atol=1e-6)


def test_trimesh_written_ply_and_obj(tmp_path):
    m = trimesh.creation.icosphere(2, radius=0.1)
    for name, kw in (("b.ply", {}), ("a.ply", {"encoding": "ascii"}), ("m.obj", {"include_normals": True})):
        m.export(tmp_path / name, **kw)
        fr = load_points(tmp_path / name)
        assert fr.n_points == len(m.vertices)
        assert np.abs(fr.points - m.vertices).max() < 1e-6
    fr = load_points(tmp_path / "m.obj")
    assert fr.normals is not None
    assert np.abs(fr.normals - m.vertex_normals).max() < 1e-5


@pytest.mark.parametrize("endian", [">", "<"])
def test_ply_with_list_element_before_vertices(tmp_path, cloud, endian):
    p, n = cloud
    write_ply_variant(tmp_path / "v.ply", p[:10], n[:10], endian=endian)
    fr = load_points(tmp_path / "v.ply")
    assert np.allclose(fr.points, p[:10]) and np.allclose(fr.normals, n[:10], atol=1e-6)


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("with_normals", [True, False])
def test_pcd(tmp_path, cloud, mode, with_normals):
    p, n = cloud
    write_pcd(tmp_path / "c.pcd", p, n if with_normals else None, mode=mode, extra_rgb=True)
    fr = load_points(tmp_path / "c.pcd")
    assert np.abs(fr.points - p).max() < 1e-6
    assert (fr.normals is not None) == with_normals
    if with_normals:
        assert np.abs(fr.normals - n).max() < 1e-5


def test_pcd_nan_points_are_dropped(tmp_path, cloud):
    p, _ = cloud
    q = p.copy()
    q[::4] = np.nan
    write_pcd(tmp_path / "o.pcd", q, mode="binary")
    fr = load_points(tmp_path / "o.pcd")
    assert fr.n_points == 150 and np.allclose(fr.points, p[np.isfinite(q).all(axis=1)], atol=1e-6)


def test_lzf_round_trip_with_overlapping_references():
    rng = np.random.default_rng(0)
    data = bytes(rng.integers(0, 4, 3000).astype(np.uint8)) + b"abc" * 300 + b"\x00" * 1000
    comp = lzf_compress(data)
    assert len(comp) < len(data)
    assert lzf_decompress(comp, len(data)) == data
    with pytest.raises(HandStudioError):
        lzf_decompress(comp, len(data) - 1)
    with pytest.raises(HandStudioError):
        lzf_decompress(comp[:-3], len(data))
    with pytest.raises(HandStudioError, match="before the start"):
        lzf_decompress(bytes([0x20, 0x05]), 10)


def test_xyz_variants(tmp_path, cloud):
    p, n = cloud
    f = tmp_path / "h.csv"
    f.write_text("x,y,z,nx,ny,nz\n" + "\n".join(",".join(f"{v:.9g}" for v in row)
                                                  for row in np.hstack([p, n])) + "\n")
    fr = load_points(f)
    assert np.allclose(fr.points, p) and np.allclose(fr.normals, n)
    # columns 4-6 that are not unit vectors (colours) are not normals
    g = tmp_path / "rgb.txt"
    g.write_text("# a comment\n" + "\n".join(f"{a} {b} {c} 255 0 128" for a, b, c in p))
    fr = load_points(g)
    assert fr.normals is None and np.allclose(fr.points, p)
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 3\n4 5\n")
    with pytest.raises(HandStudioError, match="line 2"):
        load_points(bad)


def test_units(tmp_path, cloud):
    p, _ = cloud
    save_points(tmp_path / "mm.npy", p * 1000)
    with pytest.raises(HandStudioError, match="millimetres"):
        load_points(tmp_path / "mm.npy")
    assert np.allclose(load_points(tmp_path / "mm.npy", units="mm").points, p)
    assert np.allclose(load_points(tmp_path / "mm.npy", units="auto").points, p)
    with pytest.raises(HandStudioError, match="units"):
        load_points(tmp_path / "mm.npy", units="inch")


def test_bad_files(tmp_path):
    def expect(name, content, match):
        f = tmp_path / name
        f.write_bytes(content) if isinstance(content, bytes) else np.save(f, content)
        with pytest.raises(HandStudioError, match=match) as e:
            load_points(f)
        assert name in str(e.value)

    expect("e.ply", b"", "empty")
    expect("x.ply", b"not a ply at all", "not a PLY")
    expect("t.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                    b"property float y\nproperty float z\nend_header\n" + b"\0" * 12, "holds only")
    expect("nv.ply", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no vertex")
    expect("nan.npy", np.array([[0.0, 0.0, np.nan]]), "NaN")
    expect("shape.npy", np.zeros((5, 4)), "shape")
    expect("none.npy", np.zeros((0, 3)), "no points")
    expect("obj.npy", b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (1,), }"
                      + b" " * 40 + b"\n" + b"\0" * 8, "readable NumPy|numeric")
    expect("v.obj", b"# nothing\nf 1 2 3\n", "no vertices")
    expect("n.pcd", b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nCOUNT 1 1\nPOINTS 1\nDATA ascii\n1 2\n",
           "no 'z'")
    expect("u.pcd", b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA lzma\n", "DATA mode")
    expect("bad.stl", b"solid", "unsupported")
    with pytest.raises(HandStudioError, match="no such file"):
        load_points(tmp_path / "missing.ply")


def test_zero_normals_are_treated_as_absent(tmp_path, cloud):
    p, _ = cloud
    save_points(tmp_path / "z.ply", p, np.zeros_like(p))
    assert load_points(tmp_path / "z.ply").normals is None


def test_npz_with_points_and_normals(tmp_path, cloud):
    p, n = cloud
    np.savez(tmp_path / "c.npz", points=p, normals=n)
    fr = load_points(tmp_path / "c.npz")
    assert np.allclose(fr.points, p) and np.allclose(fr.normals, n)
    np.savez(tmp_path / "d.npz", xyz=p)
    with pytest.raises(HandStudioError, match="no 'points'"):
        load_points(tmp_path / "d.npz")


def test_frame_validation(cloud):
    p, n = cloud
    fr = Frame(p, n, source="x")
    assert not fr.points.flags.writeable and fr.points is not p     # the caller's array stays writeable
    assert p.flags.writeable
    sub = fr.subset(fr.points[:, 2] > 0.6)
    assert sub.n_points == int((p[:, 2] > 0.6).sum()) and sub.normals.shape == sub.points.shape
    q = p.copy()
    q[3, 1] = np.nan
    with pytest.raises(HandStudioError, match="x: points contain NaN"):
        Frame(q, source="x")
    with pytest.raises(HandStudioError, match=r"\(N, 3\)"):
        Frame(p[:, :2])
    with pytest.raises(HandStudioError, match="normals"):
        Frame(p, n[:5])
    with pytest.raises(HandStudioError, match="pixels"):
        Frame(p, pixels=np.zeros((3, 2), int))
