"""engine.data.synth / engine.data.rasterize / `handstudio synth`: synthetic hands with ground truth."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data import synth
from handstudio.engine.data.camera import Camera, camera_preset
from handstudio.engine.data.rasterize import zbuffer
from handstudio.engine.formats.recording import read_dataset
from handstudio.engine.model.hand_model import load_model
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for

DOC = Path(__file__).resolve().parents[2] / "docs" / "synthetic-data.md"
GROUPS3 = ["child", "woman", "man"]


@pytest.fixture(scope="module")
def template():
    return load_template("right")


@pytest.fixture(scope="module")
def data3d(tmp_path_factory):
    out = tmp_path_factory.mktemp("s3d") / "ds"
    synth.generate_dataset(out, 3, 2, "3d", seed=5, n_points=300, groups=GROUPS3,
                           write_true_models=True)
    return out


@pytest.fixture(scope="module")
def data25(tmp_path_factory):
    out = tmp_path_factory.mktemp("s25") / "ds"
    synth.generate_dataset(out, 3, 2, "2.5d", seed=5, groups=GROUPS3, write_true_models=True)
    return out


def _files(root: Path) -> dict:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _pose_surface(model, theta):
    P = pose_vertices(model, theta)
    return P, surface_for(model)


# ---- determinism --------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["3d", "2.5d"])
def test_deterministic_for_a_seed(tmp_path, kind):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    kw = dict(n_points=200, groups="woman:1,man:1", write_true_models=True, noise_mm=1.0)
    synth.generate_dataset(a, 2, 2, kind, seed=3, **kw)
    synth.generate_dataset(b, 2, 2, kind, seed=3, **kw)
    synth.generate_dataset(c, 2, 2, kind, seed=4, **kw)
    fa, fb, fc = _files(a), _files(b), _files(c)
    assert fa.keys() == fb.keys()
    for name in fa:
        if name.endswith(synth.TRUE_MODEL):     # save_model's zip stamps the time: compare arrays
            ma, mb = load_model(a / name), load_model(b / name)
            np.testing.assert_array_equal(ma.V, mb.V)
            np.testing.assert_array_equal(ma.L, mb.L)
        else:
            assert fa[name] == fb[name], name
    frame = "subject-000/truth/000000.npz"
    assert fa[frame] != fc[frame]


# ---- the hidden shape space -----------------------------------------------------------
def test_identity_params_reproduce_the_template(template):
    V, L = synth.deform_template(template, synth.ShapeParams.identity())
    np.testing.assert_allclose(V, template.V[0], atol=1e-15)
    np.testing.assert_allclose(L, template.L[0], atol=1e-15)


def test_subjects_are_distinct(data3d):
    shapes = [np.load(data3d / synth.subject_name(s) / "truth" / "shape.npz") for s in range(3)]
    for i in range(3):
        for j in range(i + 1, 3):
            d = np.linalg.norm(shapes[i]["rest_vertices"] - shapes[j]["rest_vertices"], axis=1)
            assert d.mean() > 2e-3
            assert not np.allclose(shapes[i]["shape_vector"], shapes[j]["shape_vector"])


def _hand_length(template, V, L):
    b = {n: i for i, n in enumerate(template.bone_names)}
    return np.linalg.norm(L[b["middle-finger-tip"]] - L[b["wrist"]])


def test_groups_differ_in_size_as_designed(template):
    lengths = {}
    for g in synth.GROUPS:
        rng = np.random.default_rng(11)
        lengths[g] = np.array([_hand_length(template, *synth.deform_template(template, synth.sample_shape(g, rng)))
                               for _ in range(25)])
    L0 = _hand_length(template, template.V[0], template.L[0])
    ratio = {g: lengths[g].mean() / L0 for g in lengths}
    assert 0.72 < ratio["child"] < 0.84
    assert 0.89 < ratio["woman"] < 0.98
    assert 1.0 < ratio["man"] < 1.1
    # separated groups: the largest child is smaller than the smallest man
    assert lengths["child"].max() < lengths["woman"].mean() < lengths["man"].min()


def test_group_assignment_follows_the_paper_mix():
    a = synth.group_assignment(50)
    assert (a.count("woman"), a.count("man"), a.count("child")) == (17, 31, 2)
    b = synth.group_assignment(10)
    assert len(b) == 10 and b.count("man") == 6 and b.count("woman") == 4
    c = synth.group_assignment(6, synth.parse_groups("child:1,man:2"))
    assert c.count("child") == 2 and c.count("man") == 4
    with pytest.raises(HandStudioError):
        synth.parse_groups("elf:3")


def test_hidden_shape_is_not_a_scaled_template(template):
    """Not in the 1-D span of the template, nor a similarity transform of it."""
    rng = np.random.default_rng(2)
    V0 = template.V[0]
    for g in synth.GROUPS:
        V, _ = synth.deform_template(template, synth.sample_shape(g, rng))
        c = np.sum(V * V0) / np.sum(V0 * V0)
        rms_span = np.sqrt(np.mean(np.sum((V - c * V0) ** 2, 1)))
        # Procrustes with scale: centre, best rotation and scale
        A, B = V0 - V0.mean(0), V - V.mean(0)
        U, S, Wt = np.linalg.svd(A.T @ B)
        R = U @ Wt
        s = S.sum() / np.sum(A * A)
        rms_sim = np.sqrt(np.mean(np.sum((B - s * A @ R) ** 2, 1)))
        assert rms_span > 1e-3 and rms_sim > 5e-4, (g, rms_span, rms_sim)


# ---- poses ------------------------------------------------------------------------------
def test_every_pose_is_within_the_joint_limits(template, data3d, data25):
    m = synth.subject_model(template, synth.sample_shape("man", 0))
    thetas = [synth.sample_pose(m, np.random.default_rng(i)) for i in range(40)]
    for root in (data3d, data25):
        thetas += [np.load(p)["theta"] for p in sorted(root.glob("subject-*/truth/0*.npz"))]
    for th in thetas:
        assert th.shape == (template.n_dofs,)
        assert np.all(th[6:] >= template.theta_min[6:]) and np.all(th[6:] <= template.theta_max[6:])
        assert np.linalg.norm(th[:3]) <= np.pi + 1e-12
    # varied: the finger flexions spread over a good part of their range
    flex = np.array([th[6:] for th in thetas])
    assert np.all(flex.std(0) > np.radians(2.0))


def test_poses_put_the_hand_in_front_of_the_camera(template):
    m = synth.subject_model(template, synth.sample_shape("woman", 0))
    for i in range(10):
        P = pose_vertices(m, synth.sample_pose(m, np.random.default_rng(i)))
        assert 0.49 < P.mean(0)[2] < 0.71


# ---- 3D ---------------------------------------------------------------------------------
def test_3d_points_lie_on_the_true_posed_limit_surface(data3d):
    for s in range(3):
        sdir = data3d / synth.subject_name(s)
        model = load_model(sdir / synth.TRUE_MODEL)
        assert model.K == 1
        shape = np.load(sdir / "truth" / "shape.npz")
        np.testing.assert_array_equal(model.V[0], shape["rest_vertices"])
        np.testing.assert_array_equal(model.L[0], shape["rest_joints"])
        for f in range(2):
            gt = synth.load_truth_frame(sdir / "truth" / f"{f:06d}.npz")
            P, surf = _pose_surface(model, gt["theta"])
            ev = surf.evaluate(gt["face"], gt["bary"], P)
            assert np.abs(ev.points - gt["points"]).max() < 1e-9
            assert np.einsum("ij,ij->i", ev.normals, gt["normals"]).min() > 1 - 1e-9
            assert len(gt["points"]) == 300
            stored = np.load(sdir / "recording" / f"{f:06d}.npy")   # the data file
            np.testing.assert_array_equal(stored[:, :3], gt["points"])
            np.testing.assert_array_equal(stored[:, 3:], gt["normals"])


def test_3d_points_cover_the_whole_surface(template):
    """Area-uniform over the whole hand: back and palm both sampled, roughly equally."""
    m = synth.subject_model(template, synth.sample_shape("man", 1))
    th = template.zero_pose()
    d = synth.sample_3d(m, th, 4000, 0)
    n_palm = synth.palm_frame(template)[:, 2]
    P = pose_vertices(m, th)
    side = (d["points"] - P.mean(0)) @ n_palm
    frac = np.mean(side > 0)
    assert 0.3 < frac < 0.7


# ---- 2.5D -------------------------------------------------------------------------------
def test_25d_points_are_visible_exact_and_reproject_to_their_pixels(data25):
    cam = camera_preset("kinect2")
    for s in range(3):
        sdir = data25 / synth.subject_name(s)
        model = load_model(sdir / synth.TRUE_MODEL)
        for f in range(2):
            gt = synth.load_truth_frame(sdir / "truth" / f"{f:06d}.npz")
            pts, nrm = gt["points"], gt["normals"]
            assert len(pts) > 500 and not gt["outlier"].any() and (gt["face"] >= 0).all()
            # facing the camera (at the origin)
            assert np.einsum("ij,ij->i", nrm, pts).max() < 0
            # re-projection within a pixel
            uv = cam.project(pts)
            assert np.abs(uv - gt["pixels"]).max() < 1.0
            # and in fact on the pixel centre's ray (all but a few grazing silhouette points)
            ray = cam.rays()[gt["pixels"][:, 1], gt["pixels"][:, 0]]
            d = np.column_stack([ray, np.ones(len(ray))])
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            off = np.linalg.norm(pts - np.einsum("ij,ij->i", pts, d)[:, None] * d, axis=1)
            assert np.quantile(off, 0.99) < 1e-9 and off.max() < 2e-4
            # exactly on the limit surface at the GT u
            P, surf = _pose_surface(model, gt["theta"])
            ev = surf.evaluate(gt["face"], gt["bary"], P)
            assert np.abs(ev.points - pts).max() < 1e-9
            # the depth image holds these depths (float32 mm)
            depth = np.load(sdir / "recording" / f"{f:06d}.npy")
            assert depth.shape == cam.shape
            u, v = gt["pixels"][:, 0], gt["pixels"][:, 1]
            np.testing.assert_allclose(depth[v, u] * 1e-3, pts[:, 2], atol=1e-6)
            assert np.count_nonzero(depth) == len(pts)


def test_25d_visible_points_are_the_nearest_surface(template):
    """No visible point is hidden: the nearest limit-mesh sample along each ray is not in
    front of it (occlusion is resolved)."""
    cam = camera_preset("kinect2-pinhole")
    m = synth.subject_model(template, synth.sample_shape("man", 3))
    th = synth.sample_pose(m, np.random.default_rng(4), gesture="fist")
    r = synth.render_depth(m, th, cam)
    P = pose_vertices(m, th)
    d = synth.sample_3d(m, th, 20000, 1)["points"]
    uv = np.rint(cam.project(d)).astype(int)
    from scipy.ndimage import minimum_filter
    depth = np.where(r.depth > 0, r.depth, np.inf)
    near = minimum_filter(depth, size=3)      # rounding to a pixel can cross a silhouette
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
    z_near = near[uv[inside, 1], uv[inside, 0]]
    z_img = depth[uv[inside, 1], uv[inside, 0]]
    ok = np.isfinite(z_img)
    assert ok.mean() > 0.9                    # (the rest round to pixels just off the silhouette)
    # no surface sample is in front of what the pixels around it show
    assert (d[inside][ok, 2] - z_near[ok]).min() > -1e-3
    assert (d[inside][ok, 2] - z_img[ok] > 0.01).mean() > 0.2   # much of the hand is hidden


def test_25d_noise_and_flying_pixels(template):
    cam = camera_preset("kinect2")
    m = synth.subject_model(template, synth.sample_shape("woman", 0))
    th = synth.sample_pose(m, np.random.default_rng(0))
    clean = synth.render_depth(m, th, cam, 0.0, 0)
    noisy = synth.render_depth(m, th, cam, 2.0, 0)
    assert noisy.outlier.any() and (noisy.face[noisy.outlier] == -1).any()
    # the wall is behind the hand
    assert np.median(noisy.depth[clean.depth == 0]) > clean.depth.max() + 0.2
    # inliers: noise along the ray with std ~ 2 mm (z/1m)^2
    on = (noisy.face >= 0) & ~noisy.outlier
    key = {tuple(p): i for i, p in enumerate(clean.pixels)}
    idx = np.array([key[tuple(p)] for p in noisy.pixels[on]])
    dz = noisy.points[on, 2] - clean.points[idx, 2]
    expected = 2e-3 * np.mean(clean.points[idx, 2] ** 2)
    assert 0.7 * expected < dz.std() < 1.3 * expected


def test_zbuffer_plane_depth_is_exact():
    cam = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
    # a square at z = 2 tilted: z = 2 + 0.1 x
    xy = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    z = 2.0 + 0.1 * xy[:, 0]
    X = np.column_stack([xy, z])
    faces = np.array([[0, 2, 1], [0, 3, 2]])     # counter-clockwise seen from the camera (y down)
    zb, fb, bb = zbuffer(cam.project(X), X[:, 2], faces, cam.width, cam.height, cull=True)
    hit = fb >= 0
    assert hit.sum() > 500
    v, u = np.nonzero(hit)
    xn, yn = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    # ray (xn, yn, 1) t meets z = 2 + 0.1 x  ->  t = 2 / (1 - 0.1 xn)
    np.testing.assert_allclose(zb[hit], 2.0 / (1 - 0.1 * xn), rtol=1e-12)
    # the barycentrics give the same 3D point
    F = faces[fb[hit]]
    b = bb[hit]
    p = (1 - b[:, 0] - b[:, 1])[:, None] * X[F[:, 0]] + b[:, 0, None] * X[F[:, 1]] + b[:, 1, None] * X[F[:, 2]]
    np.testing.assert_allclose(p[:, 0] / p[:, 2], xn, atol=1e-12)
    np.testing.assert_allclose(p[:, 1] / p[:, 2], yn, atol=1e-12)
    # seen from behind it is culled
    zb2, fb2, _ = zbuffer(cam.project(X), X[:, 2], faces[:, ::-1], cam.width, cam.height, cull=True)
    assert (fb2 < 0).all()


# ---- files ------------------------------------------------------------------------------
def test_dataset_reads_like_real_data(data3d, data25):
    ds = read_dataset(data3d)
    assert [s.name for s in ds] == [synth.subject_name(i) for i in range(3)]
    assert [s.group for s in ds] == GROUPS3
    assert all(len(s.recordings) == 1 and s.n_frames == 2 for s in ds)
    fr = ds.subjects[0].recordings[0].frame(1)
    gt = synth.load_truth_frame(data3d / "subject-000" / "truth" / "000001.npz")
    np.testing.assert_array_equal(fr.points, gt["points"])
    # 2.5D: the depth pipeline's points are the GT points of their pixels (within 0.2 mm)
    ds = read_dataset(data25)
    rec = ds.subjects[2].recordings[0]
    assert rec.kind == "depth" and rec.camera == camera_preset("kinect2")
    fr = rec.frame(0)
    gt = synth.load_truth_frame(data25 / "subject-002" / "truth" / "000000.npz")
    key = {tuple(p): i for i, p in enumerate(gt["pixels"])}
    idx = np.array([key[tuple(p)] for p in fr.pixels])
    err = np.linalg.norm(fr.points - gt["points"][idx], axis=1)
    assert err.max() < 2e-4 and np.quantile(err, 0.99) < 1e-6


def test_layout_matches_the_docs(data3d, data25):
    doc = DOC.read_text()
    for root, kind in ((data3d, "3d"), (data25, "2.5d")):
        meta = json.loads((root / synth.DATASET_META).read_text())
        assert meta["format"] == synth.FORMAT and meta["kind"] == kind
        for key in meta:
            assert f"`{key}`" in doc, key
        sdir = root / "subject-001"
        sub = json.loads((sdir / "subject.json").read_text())
        assert sub["group"] == "woman" and set(sub["synthetic"]) <= {
            "shape", "shape_vector", "shape_names", "seed", "index", "true_model"}
        for key in sub["synthetic"]:
            assert f"`{key}`" in doc, key
        for rel in ("subject.json", "recording/camera.json", "recording/000000.npy",
                    "truth/shape.npz", "truth/000000.npz", "truth/000001.npz", synth.TRUE_MODEL):
            assert (sdir / rel).is_file(), rel
            assert Path(rel).name.replace("000001", "000000") in doc or rel.startswith("recording/0"), rel
        with np.load(sdir / "truth" / "shape.npz") as z:
            assert set(z.files) == {"rest_vertices", "rest_joints", "shape_vector", "shape_names", "group"}
            keys = set(z.files)
        with np.load(sdir / "truth" / "000000.npz") as z:
            expected = {"theta", "points", "normals", "face", "bary"}
            if kind == "2.5d":
                expected |= {"pixels", "outlier"}
            assert set(z.files) == expected
            keys |= set(z.files)
        for key in keys:
            assert f"`{key}`" in doc, key


def test_bad_arguments_raise_handstudio_errors(tmp_path):
    with pytest.raises(HandStudioError):
        synth.generate_dataset(tmp_path, 0, 1)
    with pytest.raises(HandStudioError):
        synth.generate_dataset(tmp_path, 1, 1, kind="4d")
    with pytest.raises(HandStudioError):
        synth.generate_dataset(tmp_path, 1, 1, noise_mm=-1)
    with pytest.raises(HandStudioError):
        synth.generate_dataset(tmp_path, 1, 1, camera="nope")


def test_cancel_and_progress(tmp_path):
    calls = []

    class Token:
        cancelled = False

    tok = Token()

    def progress(step, total, info):
        calls.append((step, total))
        if step == 2:
            tok.cancelled = True

    s = synth.generate_dataset(tmp_path / "c", 3, 2, "3d", n_points=50, progress=progress, cancel=tok)
    assert s["cancelled"] and calls == [(1, 6), (2, 6)]
    assert read_dataset(tmp_path / "c").subjects[0].n_frames == 2


def test_cli_synth(tmp_path):
    from handstudio.app.cli import main
    out = tmp_path / "cli"
    rc = main(["synth", str(out), "--subjects", "2", "--frames", "1", "--kind", "2.5d",
               "--points", "400", "--groups", "child:1,man:1", "--quiet", "--depth-format", "png"])
    assert rc == 0
    ds = read_dataset(out)
    assert sorted(s.group for s in ds) == ["child", "man"]
    gt = synth.load_truth_frame(out / "subject-000" / "truth" / "000000.npz")
    assert len(gt["points"]) == 400
    assert (out / "subject-000" / "recording" / "000000.png").is_file()
    assert main(["synth", str(out), "--kind", "2.5d", "--camera", "nope", "--quiet"]) == 2


# ---- live source ------------------------------------------------------------------------
def test_synthetic_live_source_moves_and_finishes(template):
    src = synth.SyntheticLiveSource(group="child", seed=1, frame_rate=0, n_frames=6, key_seconds=0.1)
    seen = []
    src.add_listener(lambda s: seen.append((s.timestamp, src.truth()[0])))
    src.start()
    src._thread.join(60)
    assert src.error is None and src.finished and src.frame_count == 6
    fr = src.latest()
    assert fr is not None and fr.n_points > 100 and fr.camera == camera_preset("kinect2")
    thetas = np.array([t for _, t in seen])
    assert np.all(thetas[:, 6:] >= template.theta_min[6:] - 1e-12)
    assert np.all(thetas[:, 6:] <= template.theta_max[6:] + 1e-12)
    steps = np.linalg.norm(np.diff(thetas[:, 6:], axis=0), axis=1)
    assert steps.max() > 1e-3           # it moves
    src.start()                          # restartable after the end
    src._thread.join(60)
    assert src.error is None and src.frame_count == 12


def test_fine_face_corners_match_the_limit_mesh(template):
    """render_depth's assumption: fine face f of limit_mesh_operator(3) lies in control face
    f // 64 and its corners have the domain coordinates fine_corners(3)[f]."""
    surf = surface_for(template)
    A, F, _, _ = surf.limit_mesh_operator(synth.LIMIT_LEVEL)
    X = np.asarray(A @ template.V[0])
    rng = np.random.default_rng(0)
    f = rng.choice(len(F), 500, replace=False)
    C = surf.fine_corners(synth.LIMIT_LEVEL)[f]
    for k in range(3):
        ev = surf.evaluate(f // 4 ** synth.LIMIT_LEVEL, C[:, k], template.V[0])
        np.testing.assert_allclose(ev.points, X[F[f, k]], atol=1e-12)
