"""The fitted hand's joints in the 21-point layout (engine.model.hand_joints) and the joint-error
summary and figure (engine.evaluate.joints)."""
from __future__ import annotations

import igl
import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.evaluate.joints import THRESHOLDS_MM, joint_errors, summarise
from handstudio.engine.model.hand_joints import hand_joints, joints_of_frames, tip_coordinates
from handstudio.engine.model.joint_layout import JOINT_NAMES, TIPS, joint_bones
from handstudio.engine.model.kinematics import pose_vertices, posed_joints
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for


@pytest.fixture(scope="module")
def template():
    return load_template()


def test_layout_names_and_bones(template):
    assert JOINT_NAMES[:5] == ("wrist", "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip")
    assert JOINT_NAMES[17:] == ("pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip")
    assert set(joint_bones()) <= set(template.bone_names)


def test_joints_are_bone_heads_and_tips_on_the_skin(template):
    rng = np.random.default_rng(1)
    th = template.zero_pose()
    j = template.dof_bone >= 0
    th[j] = rng.uniform(template.theta_min[j], template.theta_max[j]) * 0.5
    th[:3] = [0.3, -0.2, 0.1]
    th[3:6] = [0.02, -0.01, 0.5]
    J = hand_joints(template, th)
    G = posed_joints(template, th)
    names = list(template.bone_names)
    for k, b in enumerate(joint_bones()):
        if k not in TIPS:
            np.testing.assert_allclose(J[k], G[names.index(b)], atol=1e-12)
    surf = surface_for(template)
    A, F, _, _ = surf.limit_mesh_operator(3)
    X = np.asarray(A @ pose_vertices(template, th))
    d2, _, _ = igl.point_mesh_squared_distance(J[list(TIPS)], X, F)
    assert np.sqrt(d2).max() < 0.5e-3                     # on the limit surface (mesh within 0.5 mm)
    for k in TIPS:                                         # beyond the tip bone's head, 5-20 mm
        b = names.index(joint_bones()[k])
        d_tip = np.linalg.norm(J[k] - G[template.parents[b]])
        d_bone = np.linalg.norm(G[b] - G[template.parents[b]])
        assert d_bone + 0.005 < d_tip < d_bone + 0.02


def test_tips_move_with_the_skin_and_shape(template):
    """The tip is one point of the surface for any shape: scaling the hand scales it."""
    face, bary = tip_coordinates(template)
    th = template.zero_pose()
    th[5] = 0.5
    big = template.with_basis(template.V * 1.1, template.L * 1.1)
    Jb = hand_joints(big, th)
    J = hand_joints(template, th)
    t = th[3:6]
    np.testing.assert_allclose(Jb - t, 1.1 * (J - t), atol=1e-9)
    f2, b2 = tip_coordinates(big)                          # same topology: the template's u
    np.testing.assert_array_equal(f2, face)
    assert joints_of_frames(template, np.stack([th, th])).shape == (2, 21, 3)


def test_left_hand_joints_mirror_the_right(template):
    left = load_template(side="left")
    J, Jl = hand_joints(template, template.zero_pose()), hand_joints(left, left.zero_pose())
    np.testing.assert_allclose(Jl * [-1, 1, 1], J, atol=1e-6)


def test_summary_of_known_errors():
    e = np.full((4, 21), np.nan)
    e[:, 0] = [1.0, 2.0, 3.0, 4.0]                        # the wrist
    e[:, 8] = [10.0, 0.0, 30.0, 50.0]                     # the index tip
    s = summarise(e)
    assert s["per_joint_mm"]["wrist"] == pytest.approx(2.5)
    assert s["per_joint_mm"]["index_tip"] == pytest.approx(22.5)
    assert s["per_joint_mm"]["thumb_tip"] is None
    assert s["joints_scored"] == ["wrist", "index_tip"]
    assert s["mean_mm"] == pytest.approx(np.mean([1, 2, 3, 4, 10, 0, 30, 50]))
    assert s["per_finger_mm"]["index"] == pytest.approx(22.5) and s["per_finger_mm"]["ring"] is None
    frac = dict(zip(s["frames_within"]["thresholds_mm"], s["frames_within"]["fraction"]))
    # worst joint per frame: 10, 2, 30, 50
    assert (frac[0.0], frac[2.0], frac[10.0], frac[29.0], frac[30.0], frac[50.0], frac[80.0]) == \
        (0.0, 0.25, 0.5, 0.5, 0.75, 1.0, 1.0)
    assert len(THRESHOLDS_MM) == 81 and THRESHOLDS_MM[-1] == 80
    with pytest.raises(HandStudioError):
        summarise(np.full((2, 21), np.nan))


def test_joint_errors_are_millimetres_with_nan_for_missing():
    p = np.zeros((2, 21, 3))
    t = np.zeros((2, 21, 3))
    t[0, 3] = [0.003, 0.004, 0.0]
    t[1, 5] = np.nan
    e = joint_errors(p, t)
    assert e[0, 3] == pytest.approx(5.0) and np.isnan(e[1, 5]) and e[1, 4] == 0


def test_figure_renders_with_unannotated_joints(tmp_path):
    from PIL import Image

    from handstudio.engine.evaluate.figures import plot_joint_errors
    per = {n: (None if n.endswith("_dip") else 3.0 + i * 0.5) for i, n in enumerate(JOINT_NAMES)}
    frac = np.clip(THRESHOLDS_MM / 40.0, 0, 1)
    out = plot_joint_errors(per, THRESHOLDS_MM, frac, tmp_path / "j.png", title="test", mean_mm=7.0)
    im = np.asarray(Image.open(out).convert("L"))
    assert im.shape[1] > 800 and im.std() > 20             # drawn, not blank
    with pytest.raises(HandStudioError):
        plot_joint_errors(per, THRESHOLDS_MM, frac[:-1], tmp_path / "k.png")
