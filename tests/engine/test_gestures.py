"""engine.data.gestures: labelled gestures are what they say (fingertips touching in a
pinch, fingers resting on the held cylinder, the middle finger crossed over the index), no
collision spheres overlap, the held object occludes the hand and shows in the depth, and the
labels are written with the data."""
import json

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data import gestures as gs
from handstudio.engine.data import synth
from handstudio.engine.data.camera import camera_preset
from handstudio.engine.model.kinematics import posed_joints
from handstudio.engine.model.spheres import collision_spheres
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def subject():
    tpl = load_template()
    return synth.make_subject(tpl, 3, 0, "woman")[1]


@pytest.fixture(scope="module")
def poses(subject):
    return {g: gs.gesture_pose(subject, g, np.random.default_rng([5, i]))
            for i, g in enumerate(gs.GESTURES)}


def _local_joints(model, theta):
    th = np.array(theta, float)
    th[:6] = 0.0
    return posed_joints(model, th)


def test_every_gesture_is_within_the_limits_and_free_of_collisions(subject, poses):
    sph = collision_spheres(subject)
    for g, (th, _) in poses.items():
        assert np.all(th[6:] >= subject.theta_min[6:] - 1e-9), g
        assert np.all(th[6:] <= subject.theta_max[6:] + 1e-9), g
        pen = sph.penetrations(posed_joints(subject, th), subject.default_beta())
        assert pen.max() < 2e-4, (g, pen.max())      # sample_pose's fists: ~12 mm


def test_the_pinch_touches_the_grip_holds_the_cross_crosses(subject, poses):
    sph = collision_spheres(subject)
    r = sph.radii(subject.default_beta())
    b = {n: i for i, n in enumerate(subject.bone_names)}
    th, _ = poses["pinch"]
    c = sph.centres(_local_joints(subject, th))
    ta = np.flatnonzero(sph.segment == b["thumb-phalanx-distal"])[-1]
    ia = np.flatnonzero(sph.segment == b["index-finger-phalanx-distal"])[-1]
    gap = np.linalg.norm(c[ta] - c[ia]) - r[ta] - r[ia]
    assert -1e-3 < gap < 1.5e-3, gap

    th, objs = poses["grip"]
    assert len(objs) == 1 and objs[0].kind == "object"
    c = sph.centres(posed_joints(subject, th))          # the camera frame, like the object
    fingers = [b[f"{f}-finger-phalanx-{p}"] for f in ("index", "middle", "ring", "pinky")
               for p in ("intermediate", "distal")]
    on = np.isin(sph.segment, fingers)
    gap = objs[0].distance_to_axis(c[on]) - objs[0].radius - r[on]
    assert gap.min() > -1e-3 and np.median(gap) < 3e-3, (gap.min(), np.median(gap))

    th, _ = poses["crossed"]
    J = _local_joints(subject, th)
    _, _, e_wid, _ = gs.palm_axes(subject, J)
    across = (J[b["middle-finger-tip"]] - J[b["index-finger-tip"]]) @ e_wid
    assert across < -0.005, across            # the middle's tip on the index's thumb side


def test_cylinder_depth_lies_on_the_cylinder():
    cam = camera_preset("kinect2")
    cyl = gs.Cylinder((0.01, -0.02, 0.6), (0.6, 0.8, 0.0), 0.02, 0.08)
    z, n = gs._cylinder_depth(cyl, cam.rays())
    hit = z > 0
    assert hit.sum() > 500
    X = cam.back_project(z)[hit]
    d = cyl.distance_to_axis(X)
    h = np.abs((X - np.array(cyl.centre)) @ np.array(cyl.axis))
    side = h < cyl.half_length - 1e-6
    np.testing.assert_allclose(d[side], cyl.radius, atol=1e-9)
    assert np.all(d[~side] <= cyl.radius + 1e-9)
    assert np.all(np.einsum("ni,ni->n", n[hit], X) < 0)          # towards the camera
    # the nearer of the two walls: every hit is the front one
    assert np.all(X[:, 2] <= cyl.centre[2] + 1e-9)


def test_the_held_object_occludes_the_hand_and_shows_in_the_depth(subject, poses):
    cam = camera_preset("kinect2")
    th, objs = poses["grip"]
    bare = gs.render_gesture(subject, th, cam, (), 0.0, 0)
    held = gs.render_gesture(subject, th, cam, objs, 0.0, 0)
    n_obj = int((held.label == gs.LABELS["object"]).sum())
    assert n_obj > 200
    assert len(held.points) < len(bare.points)               # fingers behind it are gone
    # every hand point is on a pixel labelled hand, at its depth
    v, u = held.pixels[:, 1], held.pixels[:, 0]
    assert np.all(held.label[v, u] == gs.LABELS["hand"])
    np.testing.assert_allclose(held.depth[v, u], held.points[:, 2], atol=1e-12)
    # the object's pixels are in front of whatever the bare hand showed there
    o = held.label == gs.LABELS["object"]
    behind = bare.depth[o]
    assert np.all((behind == 0) | (held.depth[o] < behind))
    # with noise: the forearm too, labelled, and the points still the hand's
    fa = gs.forearm(subject, th)
    noisy = gs.render_gesture(subject, th, cam, objs + [fa], 1.5, 1)
    assert (noisy.label == gs.LABELS["forearm"]).sum() > 200
    assert np.all(noisy.face[~noisy.outlier] >= 0)


def test_gesture_sets_are_labelled_in_the_files(tmp_path):
    out = tmp_path / "g"
    synth.generate_dataset(out, 1, 3, kind="2.5d", seed=2, gestures="fist,grip,crossed")
    meta = json.loads((out / "synth.json").read_text())
    assert meta["gestures"] == ["fist", "grip", "crossed"]
    assert meta["frame_gestures"] == ["fist", "grip", "crossed"]
    for f, g in enumerate(meta["frame_gestures"]):
        t = synth.load_truth_frame(out / "subject-000" / "truth" / f"{f:06d}.npz")
        assert str(t["gesture"]) == g
        assert t["objects"].shape == ((1, 12) if g == "grip" else (0, 12))
        assert t["label"].shape == (424, 512)
    with pytest.raises(HandStudioError):
        synth.generate_dataset(tmp_path / "bad", 1, 1, gestures="fist,wave")
