"""Cameras, depth loading, flying pixels, normals, segmentation of the real SR305 frames."""
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import PRESETS, Camera, camera_preset, parse_intrinsics
from handstudio.engine.data.depth import (DepthOptions, box_around, depth_to_frame,
                                          depth_to_points, segment_mask, surface_mask,
                                          surface_mask_reference)
from handstudio.engine.formats.depth_image import load_depth_image, save_depth_png

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"
FRAMES = ["30", "70", "110", "150"]
# approximate hand centre pixel (u, v) in each frame, read off the images
HAND_CENTRE = {"30": (270, 320), "70": (300, 255), "110": (270, 245), "150": (305, 255)}


@pytest.fixture(scope="module")
def sr305_depths():
    cam = camera_preset("sr305")
    return cam, {f: load_depth_image(EXAMPLE / f"{f}.png", cam) for f in FRAMES}


def _extents(p):
    q = p - p.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    t = q @ vecs[:, ::-1]
    return np.percentile(t, 99.5, axis=0) - np.percentile(t, 0.5, axis=0)


# -- camera ------------------------------------------------------------------------------
def test_project_back_project_round_trip_with_distortion():
    cam = camera_preset("kinect2")
    rng = np.random.default_rng(1)
    u = rng.integers(0, cam.width, 500)
    v = rng.integers(0, cam.height, 500)
    z = rng.uniform(0.4, 2.0, 500)
    p = cam.back_project_pixels(u, v, z)
    uv = cam.project(p)
    assert np.abs(uv - np.stack([u, v], axis=1)).max() < 1e-6
    assert np.allclose(p[:, 2], z)
    # distortion really changes the rays away from the centre
    pin = camera_preset("kinect2-pinhole")
    assert np.abs(cam.rays()[0, 0] - pin.rays()[0, 0]).max() > 0.01


def test_pinhole_back_projection_known_value():
    cam = Camera(4, 3, fx=2.0, fy=4.0, cx=1.0, cy=1.0)
    d = np.full((3, 4), 2.0)
    p = cam.back_project(d)
    assert np.allclose(p[2, 3], [(3 - 1) / 2 * 2, (2 - 1) / 4 * 2, 2.0])


def test_presets_and_parse():
    assert camera_preset("SR305").depth_unit_m == pytest.approx(1.25e-4)
    assert camera_preset("kinect2").shape == (424, 512)
    c = parse_intrinsics("365.5, 365.5, 255.5, 211.5")
    assert (c.fx, c.cx, c.width, c.distortion) == (365.5, 255.5, 512, None)
    c = parse_intrinsics("476,476,313,242,640,480", depth_unit_m=1.25e-4)
    assert c.shape == (480, 640) and c.depth_unit_m == 1.25e-4
    assert parse_intrinsics("sr305") is PRESETS["sr305"]
    c = Camera.from_dict(PRESETS["kinect2"].to_dict())
    assert c == PRESETS["kinect2"]
    for bad in ("1,2,3", "a,b,c,d", "nope", "1,2,3,4,5.5,6"):
        with pytest.raises(HandStudioError):
            parse_intrinsics(bad)
    with pytest.raises(HandStudioError, match="focal"):
        Camera(10, 10, -1, 1, 0, 0)
    with pytest.raises(HandStudioError, match="missing"):
        Camera.from_dict({"width": 3}, where="x.json")


# -- loading -----------------------------------------------------------------------------
def test_sr305_frames_load_in_metres(sr305_depths):
    cam, depths = sr305_depths
    for f, z in depths.items():
        assert z.shape == (480, 640) and z.dtype == np.float32
        valid = z[z > 0]
        assert 0.35 < valid.min() < 0.6 and 0.8 < valid.max() < 1.2, f


def test_bad_depth_files(tmp_path):
    cam = camera_preset("kinect2")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(HandStudioError, match="empty"):
        load_depth_image(empty, cam)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG\r\n\x1a\n" + b"\x00" * 50)
    with pytest.raises(HandStudioError, match="junk.png"):
        load_depth_image(junk, cam)
    eight = tmp_path / "eight.png"
    Image.fromarray(np.full((424, 512), 100, np.uint8)).save(eight)
    with pytest.raises(HandStudioError, match="16-bit"):
        load_depth_image(eight, cam)
    metres = tmp_path / "metres.npy"
    np.save(metres, np.full((424, 512), 0.6, np.float32))
    with pytest.raises(HandStudioError, match="implausibly small"):
        load_depth_image(metres, cam)          # metres read as millimetres
    z = load_depth_image(metres, cam, depth_unit_m=1.0)
    assert np.allclose(z, 0.6)
    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.full((480, 640), 600, np.uint16))
    with pytest.raises(HandStudioError, match="640 x 480"):
        load_depth_image(wrong, cam)
    with pytest.raises(HandStudioError, match="camera intrinsics"):
        load_depth_image(wrong)
    zero = tmp_path / "zero.npy"
    np.save(zero, np.zeros((424, 512), np.uint16))
    with pytest.raises(HandStudioError, match="no valid"):
        load_depth_image(zero, cam)
    nan = tmp_path / "nan.npy"
    a = np.full((424, 512), 700.0)
    a[10:20] = np.nan
    np.save(nan, a)
    z = load_depth_image(nan, cam)
    assert (z[10:20] == 0).all() and np.allclose(z[30], 0.7)
    three = tmp_path / "three.npy"
    np.save(three, np.zeros((4, 4, 4)))
    with pytest.raises(HandStudioError, match="2-D"):
        load_depth_image(three, cam)
    with pytest.raises(HandStudioError, match="no such file"):
        load_depth_image(tmp_path / "missing.png", cam)


def test_png_round_trip(tmp_path):
    cam = camera_preset("kinect2")
    rng = np.random.default_rng(0)
    z = rng.uniform(0.5, 2.0, cam.shape).astype(np.float32)
    z[:5] = 0
    save_depth_png(tmp_path / "d.png", z, cam.depth_unit_m)
    back = load_depth_image(tmp_path / "d.png", cam)
    assert np.abs(back - z).max() <= 0.0005 + 1e-6
    assert (back[:5] == 0).all()


# -- flying pixels, normals ---------------------------------------------------------------
def _step_scene(cam):
    z = np.full(cam.shape, 1.0, np.float32)
    z[150:250, 200:300] = 0.6                      # a box in front of a wall
    z[200, 199] = 0.8                              # a flying pixel between them
    return z


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_flying_pixels_and_rims_removed(backend):
    cam = camera_preset("kinect2-pinhole")
    z = _step_scene(cam)
    o = DepthOptions(backend=backend)
    valid, keep = surface_mask(z, o)
    assert valid.all()
    assert not keep[200, 199]                      # the flying pixel
    assert not keep[200, 200] and not keep[200, 198]   # rims on both sides of the jump
    assert keep[200, 250] and keep[50, 50] and keep[200, 196]
    assert keep.sum() > 0.97 * keep.size


def test_numba_and_numpy_surface_masks_agree(sr305_depths):
    _, depths = sr305_depths
    o = DepthOptions()
    for z in depths.values():
        a = surface_mask(z, o)
        b = surface_mask_reference(z, o.with_(backend="numpy"))
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_normals_of_a_tilted_plane_face_the_camera():
    cam = camera_preset("kinect2")                 # with distortion
    r = cam.rays()
    # plane n . p = d with n = (0.3, -0.2, -1) normalised, through (0, 0, 0.8)
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    d = n @ np.array([0, 0, 0.8])
    z = (d / (n[0] * r[..., 0] + n[1] * r[..., 1] + n[2])).astype(np.float32)
    fr = depth_to_frame(z, cam, DepthOptions(segmentation="none", max_points=500))
    assert fr.n_points > 450
    dots = fr.normals @ n
    assert np.all(dots > 0.999)                    # n already faces the camera (n_z < 0)
    assert np.all(np.einsum("ni,ni->n", fr.normals, fr.points) < 0)
    # the points lie on the plane
    assert np.abs(fr.points @ n - d).max() < 1e-4


# -- segmentation of the real frames -----------------------------------------------------
@pytest.mark.parametrize("name", FRAMES)
def test_auto_segmentation_finds_the_hand(sr305_depths, name):
    cam, depths = sr305_depths
    fr = depth_to_frame(depths[name], cam, DepthOptions(max_points=3000))
    e = _extents(fr.points)
    assert 0.15 <= e[0] <= 0.23, e                # a hand is ~0.18-0.2 m long ...
    assert 0.08 <= e[1] <= 0.16, e                 # ... and ~0.08-0.1 m wide (fingers spread)
    u, v = fr.pixels.mean(axis=0)
    cu, cv = HAND_CENTRE[name]
    assert abs(u - cu) < 45 and abs(v - cv) < 45, (u, v)
    assert 0.42 < np.median(fr.points[:, 2]) < 0.65
    assert np.all(np.einsum("ni,ni->n", fr.normals, fr.points) < 0)


def test_seed_and_box_modes_agree_with_auto(sr305_depths):
    cam, depths = sr305_depths
    z = depths["110"]
    base = DepthOptions(max_points=None)
    auto = segment_mask(z, cam, base)
    seed = segment_mask(z, cam, base.with_(segmentation="seed", seed_pixel=HAND_CENTRE["110"]))
    iou = (auto & seed).sum() / (auto | seed).sum()
    assert iou > 0.7, iou
    pts = depth_to_points(z, cam).points
    fr = depth_to_frame(z, cam, base)
    lo, hi = box_around(fr.points, 0.0)
    box = segment_mask(z, cam, base.with_(segmentation="box", box_min=lo, box_max=hi))
    assert (box & auto).sum() > 0.99 * auto.sum()
    assert box.sum() < 1.1 * auto.sum() and box.sum() < 0.3 * len(pts)
    # a 3-D seed point
    p_seed = fr.points.mean(axis=0)
    seed3 = segment_mask(z, cam, base.with_(segmentation="seed", seed_point=tuple(p_seed)))
    assert (seed3 & auto).sum() / (seed3 | auto).sum() > 0.6
    with pytest.raises(HandStudioError, match="seed"):
        segment_mask(z, cam, base.with_(segmentation="seed"))
    with pytest.raises(HandStudioError, match="unknown segmentation"):
        segment_mask(z, cam, base.with_(segmentation="magic"))


def test_numpy_backend_segments_the_same(sr305_depths):
    cam, depths = sr305_depths
    for name in ("30", "150"):
        a = segment_mask(depths[name], cam, DepthOptions())
        b = segment_mask(depths[name], cam, DepthOptions(backend="numpy"))
        assert (a & b).sum() / (a | b).sum() > 0.97


def test_subsampling_is_deterministic_and_budgeted(sr305_depths):
    cam, depths = sr305_depths
    z = depths["70"]
    for method in ("random", "voxel"):
        o = DepthOptions(max_points=800, subsample=method, rng_seed=3)
        a = depth_to_frame(z, cam, o)
        b = depth_to_frame(z, cam, o)
        c = depth_to_frame(z, cam, o.with_(rng_seed=4))
        assert np.array_equal(a.points, b.points)
        assert not np.array_equal(a.pixels, c.pixels)
        assert 700 <= a.n_points <= 800
    # voxel subsampling spreads points more evenly than random: larger minimum spacing
    from scipy.spatial import cKDTree
    rnd = depth_to_frame(z, cam, DepthOptions(max_points=500, subsample="random")).points
    vox = depth_to_frame(z, cam, DepthOptions(max_points=500, subsample="voxel")).points
    d_r = cKDTree(rnd).query(rnd, k=2)[0][:, 1]
    d_v = cKDTree(vox).query(vox, k=2)[0][:, 1]
    assert np.median(d_v) > np.median(d_r)


def test_depth_to_frame_rejects_bad_input(sr305_depths):
    cam, depths = sr305_depths
    with pytest.raises(HandStudioError, match="shape"):
        depth_to_frame(np.zeros((10, 10), np.float32), cam)
    with pytest.raises(HandStudioError, match="float metres"):
        depth_to_frame(np.zeros(cam.shape, np.uint16), cam)
    with pytest.raises(HandStudioError):
        depth_to_frame(np.zeros(cam.shape, np.float32), cam)


@pytest.mark.parametrize("obstacle", ["border", "mug"])
def test_auto_segmentation_ignores_nearer_objects(sr305_depths, obstacle):
    """The hand need not be the nearest thing in view: a desk edge or a mug in front."""
    cam, depths = sr305_depths
    z = depths["110"].copy()
    if obstacle == "border":
        z[400:, 380:] = 0.35                       # a desk edge entering at the bottom right
    else:
        z[360:420, 480:540] = 0.38                 # a mug-sized box (~8 x 8 cm) nearer than the hand
    auto = segment_mask(z, cam, DepthOptions(max_points=None))
    ref = segment_mask(depths["110"], cam, DepthOptions(max_points=None))
    assert (auto & ref).sum() / (auto | ref).sum() > 0.95


def test_box_at_a_centre(sr305_depths):
    from handstudio.engine.data.depth import box_at
    cam, depths = sr305_depths
    z = depths["150"]
    auto = depth_to_frame(z, cam, DepthOptions(max_points=None))
    lo, hi = box_at(np.median(auto.points, axis=0), 0.12)
    assert np.allclose(np.subtract(hi, lo), 0.24)
    fr = depth_to_frame(z, cam, DepthOptions(segmentation="box", box_min=lo, box_max=hi, max_points=None))
    inside = np.all((fr.points >= lo) & (fr.points <= hi), axis=1)
    assert inside.all() and fr.n_points > 0.8 * auto.n_points


def test_numba_labelling_numbers_components_as_scipy(sr305_depths):
    """label_stats_nb: the same labels as scipy.ndimage.label (4-connected, raster order)
    and the statistics of component_stats_nb, on real masks and random ones."""
    from scipy import ndimage

    from handstudio.engine.data.depth import surface_mask
    from handstudio.engine.data.depth_kernels import component_stats_nb, label_stats_nb
    four = ndimage.generate_binary_structure(2, 1)
    rng = np.random.default_rng(3)
    masks = [surface_mask(z, DepthOptions())[1] for z in sr305_depths[1].values()]
    masks += [rng.random((61, 97)) < p for p in (0.3, 0.55, 0.7, 0.95)]
    masks.append(np.indices((40, 40)).sum(0) % 2 == 0)            # a checkerboard
    for m in masks:
        z = rng.random(m.shape).astype(np.float32)
        ref, n = ndimage.label(m, structure=four)
        lab, n2, count, sz, szz = label_stats_nb(np.ascontiguousarray(m), z)
        assert n2 == n
        np.testing.assert_array_equal(lab, ref)
        c2, s2, ss2 = component_stats_nb(ref, z, n)
        np.testing.assert_array_equal(count, c2)
        np.testing.assert_allclose(sz, s2, rtol=1e-12)
        np.testing.assert_allclose(szz, ss2, rtol=1e-12)


def test_dilate3_is_a_3x3_binary_dilation():
    from scipy import ndimage

    from handstudio.engine.data.depth import _dilate3
    rng = np.random.default_rng(5)
    for shape, p in (((7, 9), 0.1), ((30, 41), 0.02), ((1, 5), 0.3), ((12, 12), 0.5)):
        m = rng.random(shape) < p
        np.testing.assert_array_equal(_dilate3(m), ndimage.binary_dilation(m, np.ones((3, 3), bool)))


def test_auto_segmentation_keeps_a_finger_cut_off_by_a_depth_step(sr305_depths):
    """A finger curled in front of the palm is cut off it by the edge removal (a depth step
    of a few cm): the auto segmentation joins the piece back (merge_gap_m,
    merge_piece_gap_m); without the join the finger is lost. A large surface as far in
    front stays out (the mug of the test above; an arm and a body)."""
    cam, depths = sr305_depths
    z = depths["110"].copy()
    hand = segment_mask(z, cam, DepthOptions(max_points=None))
    v, u = np.nonzero(hand)
    c = np.array([u.mean(), v.mean()])
    far = np.argsort(-np.hypot(u - c[0], v - c[1]))[:250]     # a fingertip's pixels
    z[v[far], u[far]] -= 0.04
    piece = np.zeros_like(hand)
    piece[v[far], u[far]] = True
    joined = segment_mask(z, cam, DepthOptions(max_points=None))
    apart = segment_mask(z, cam, DepthOptions(max_points=None, merge_gap_m=0.0))
    assert (joined & piece).sum() > 0.5 * piece.sum()
    assert (apart & piece).sum() < 0.1 * piece.sum()
    assert (joined & hand & ~piece).sum() >= 0.95 * (apart & hand & ~piece).sum()


def test_auto_segmentation_cuts_a_fist_at_its_wrist(monkeypatch):
    """A fist is half as long as an open hand: with the forearm in view the segmentation
    cuts at the wrist (where the width falls to the forearm's), not a hand's length from
    the knuckles (that would keep ~10 cm of forearm)."""
    from handstudio.engine.data import depth as depth_mod
    from handstudio.engine.data import synth
    from handstudio.engine.data.gestures import LABELS, forearm, gesture_pose, render_gesture
    from handstudio.engine.model.template import load_template

    cam = camera_preset("kinect2")
    model = synth.make_subject(load_template(), 0, 0, "man")[1]
    th, _ = gesture_pose(model, "fist", np.random.default_rng(3), target_depth=(0.6, 0.7))
    r = render_gesture(model, th, cam, [forearm(model, th)], 0.0, 0)
    hand = r.label == LABELS["hand"]
    arm = r.label == LABELS["forearm"]

    def shares():
        m = segment_mask(r.depth, cam, DepthOptions(max_points=None))
        return (m & hand).sum() / hand.sum(), (m & arm).sum() / max(m.sum(), 1)

    kept, arm_share = shares()
    assert kept > 0.85 and arm_share < 0.08, (kept, arm_share)
    monkeypatch.setattr(depth_mod, "_wrist_cut", lambda d, s, hand_length, span: hand_length)
    _, arm_share_fixed = shares()
    assert arm_share_fixed > 2 * arm_share + 0.1, arm_share_fixed


@pytest.mark.parametrize("sensor,subject,k", [("sr305", 0, 1), ("kinect2", 1, 1), ("sr305", 1, 0)])
def test_auto_segmentation_cuts_a_grip_at_its_wrist(sensor, subject, k):
    """A hand gripping a cylinder, the cylinder masked away (benchmarks.closed_hands'
    "grip" views), with the forearm in view: what is left of the hand is short (6-10 cm)
    and small, and the arm is seen less than 30 cm; the segmentation still keeps the hand
    and cuts the arm at the wrist. (Before: the wrist-cut hand was refused as too short or
    too small, or the arm too short to be measured, and about half the points were
    forearm.)"""
    from handstudio.engine.data import synth
    from handstudio.engine.data.gestures import LABELS, forearm, gesture_pose, render_gesture
    from handstudio.engine.model.template import load_template

    cam = camera_preset(sensor)
    depth_range, noise = {"kinect2": ((0.6, 0.8), 1.5), "sr305": ((0.45, 0.6), 3.0)}[sensor]
    model = synth.make_subject(load_template(), 0, subject, ("man", "woman")[subject])[1]
    rng = np.random.default_rng([0, 31, subject, 2, k, len(sensor)])
    th, objects = gesture_pose(model, "grip", rng, target_depth=depth_range)
    r = render_gesture(model, th, cam, list(objects) + [forearm(model, th)], noise, rng)
    z = r.depth.copy()
    z[r.label == LABELS["object"]] = 0.0
    m = segment_mask(z, cam, DepthOptions(max_points=None))
    hand = r.label == LABELS["hand"]
    arm = r.label == LABELS["forearm"]
    assert (m & arm).sum() < 0.05 * m.sum(), ((m & arm).sum(), m.sum())
    assert (m & hand).sum() > 0.6 * hand.sum(), ((m & hand).sum(), hand.sum())
