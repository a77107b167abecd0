"""Tests of engine.fit.ik: the finger chains, the joint Jacobian against finite differences,
reachable targets reached, unreachable ones ending at the nearest reachable point within
the limits, and nothing outside the finger's chain moving."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit import ik
from handstudio.engine.model.kinematics import pose_jacobians, posed_joints
from handstudio.engine.model.template import load_template
from tests.engine.test_kinematics import make_model

FD_STEP = 1e-6


@pytest.fixture(scope="module")
def hand():
    return load_template()


def _name(model, names):
    return [model.dof_names.index(n) for n in names]


def _random_pose(model, rng, scale=0.5):
    th = np.zeros(model.n_dofs)
    th[0:3] = rng.normal(size=3) * 0.6
    th[3:6] = [0.01, -0.02, 0.55]
    lo, hi = model.theta_min[6:], model.theta_max[6:]
    th[6:] = 0.5 * (lo + hi) + (rng.uniform(size=len(lo)) - 0.5) * (hi - lo) * scale
    return th


def _moved_by(model, dofs):
    """Bones whose joint a change of `dofs` can move (descendants of the DOFs' bones)."""
    bones = set(int(model.dof_bone[d]) for d in dofs)
    moved = np.zeros(model.n_bones, bool)
    for b in range(model.n_bones):
        a = int(model.parents[b])
        while a >= 0:
            if a in bones:
                moved[b] = True
            a = int(model.parents[a])
    return moved


# ---------------------------------------------------------------------------------------
# chains
# ---------------------------------------------------------------------------------------
def test_chains_of_the_template(hand):
    names = hand.bone_names
    tips = ik.fingertips(hand)
    assert [names[b] for b in tips] == ["thumb-tip", "index-finger-tip", "middle-finger-tip",
                                        "ring-finger-tip", "pinky-finger-tip"]
    tip = names.index("index-finger-tip")
    assert list(ik.chain_dofs(hand, tip)) == _name(
        hand, ["index-mcp-abd", "index-mcp-flex", "index-pip-flex", "index-dip-flex"])
    assert list(ik.chain_dofs(hand, names.index("index-finger-phalanx-intermediate"))) == \
        _name(hand, ["index-mcp-abd", "index-mcp-flex"])
    assert len(ik.chain_dofs(hand, names.index("thumb-tip"))) == 5
    # the wrist and the metacarpal joints have no finger chain (only wrist / global DOFs)
    for b in ("wrist", "index-finger-metacarpal", "thumb-metacarpal",
              "index-finger-phalanx-proximal"):
        assert len(ik.chain_dofs(hand, names.index(b))) == 0
    drag = ik.draggable_joints(hand)
    assert len(drag) == 15 and set(tips) <= set(drag)
    for b in drag:                                   # never a global or wrist DOF
        d = ik.chain_dofs(hand, b)
        assert np.all(d >= 6) and np.all(hand.dof_bone[d] != 0)


def test_bad_input_raises(hand):
    th = hand.zero_pose()
    with pytest.raises(HandStudioError, match="out of range"):
        ik.solve_ik(hand, th, 99, [0, 0, 0])
    with pytest.raises(HandStudioError, match="finite 3D point"):
        ik.solve_ik(hand, th, 9, [0, np.nan, 0])
    with pytest.raises(HandStudioError, match="theta has"):
        ik.solve_ik(hand, th[:-1], 9, [0, 0, 0])


# ---------------------------------------------------------------------------------------
# the derivative
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["template", "random"])
def test_chain_jacobian_matches_finite_differences(hand, which):
    rng = np.random.default_rng(3)
    if which == "template":
        model = hand
        th = _random_pose(model, rng, scale=0.9)
        joints = list(ik.draggable_joints(model))
    else:
        model = make_model(rng)
        th = rng.normal(size=model.n_dofs) * 0.6
        joints = [b for b in range(model.n_bones) if len(ik.chain_dofs(model, b))]
        assert joints
    beta = model.default_beta() + rng.normal(size=model.K) * 0.1
    all_joint_dofs = np.arange(6, model.n_dofs)
    for b in joints:
        for dofs in (ik.chain_dofs(model, b), all_joint_dofs):
            g, J = ik.chain_jacobian(model, th, b, beta, dofs=dofs)
            assert np.allclose(g, posed_joints(model, th, beta)[b])
            num = np.empty_like(J)
            for c, d in enumerate(dofs):
                e = np.zeros(model.n_dofs)
                e[d] = FD_STEP
                num[:, c] = (posed_joints(model, th + e, beta)[b]
                             - posed_joints(model, th - e, beta)[b]) / (2 * FD_STEP)
            err = np.abs(J - num).max() / max(np.abs(num).max(), 1e-12)
            assert err < 1e-6, (b, err)
    # and it agrees with the kinematics module's joint Jacobian
    b = joints[-1]
    pj = pose_jacobians(model, th, beta, wrt=("theta",))
    _, J = ik.chain_jacobian(model, th, b, beta, dofs=all_joint_dofs)
    assert np.allclose(J, pj.dJ_dtheta[b][:, all_joint_dofs], atol=1e-12)
    with pytest.raises(HandStudioError, match="joint DOFs only"):
        ik.chain_jacobian(model, th, b, beta, dofs=[0, 1])


# ---------------------------------------------------------------------------------------
# solving
# ---------------------------------------------------------------------------------------
def test_reachable_targets_are_reached_and_nothing_else_moves(hand):
    rng = np.random.default_rng(11)
    lo, hi = hand.theta_min, hand.theta_max
    beta = hand.default_beta()
    worst = 0.0
    for trial in range(60):
        b = int(ik.draggable_joints(hand)[trial % 15])
        dofs = ik.chain_dofs(hand, b)
        th0 = _random_pose(hand, rng)
        goal = th0.copy()
        goal[dofs] = rng.uniform(lo[dofs], hi[dofs])   # any pose of the chain inside limits
        target = posed_joints(hand, goal, beta)[b]
        res = ik.solve_ik(hand, th0, b, target, beta)
        worst = max(worst, res.distance)
        assert res.distance < 1e-3, (trial, hand.bone_names[b], res.distance)
        assert np.allclose(res.position, posed_joints(hand, res.theta, beta)[b])
        assert np.isclose(res.distance, np.linalg.norm(res.position - target))
        # only the chain moved, within its limits; global and wrist DOFs untouched
        other = np.setdiff1d(np.arange(hand.n_dofs), dofs)
        assert np.array_equal(res.theta[other], th0[other])
        assert np.all(res.theta[dofs] >= lo[dofs]) and np.all(res.theta[dofs] <= hi[dofs])
        # every joint the chain cannot move (other fingers, the palm) stays put exactly
        still = ~_moved_by(hand, dofs)
        assert np.allclose(posed_joints(hand, res.theta, beta)[still],
                           posed_joints(hand, th0, beta)[still], atol=1e-12)
    assert worst < 1e-4            # they converge well below the 1 mm asked


def test_small_drag_steps_follow_continuously(hand):
    """A drag: many small target moves, each solved warm from the last result."""
    names = hand.bone_names
    tip = names.index("index-finger-tip")
    th = hand.zero_pose()
    th[3:6] = [0.0, 0.0, 0.5]
    flex = _name(hand, ["index-mcp-flex", "index-pip-flex", "index-dip-flex"])
    th[flex] = [0.2, 0.3, 0.2]        # slightly bent (a straight finger is a singular pose)
    goal = th.copy()
    goal[flex] = [0.9, 1.2, 0.6]
    a, b = posed_joints(hand, th)[tip], posed_joints(hand, goal)[tip]
    prev = th
    for s in np.linspace(0.0, 1.0, 25)[1:]:
        res = ik.solve_ik(hand, prev, tip, (1 - s) * a + s * b)
        assert res.distance < 1e-3
        assert np.max(np.abs(res.theta - prev)) < 0.35    # no jumps between steps
        prev = res.theta


def test_start_outside_the_limits_is_clipped(hand):
    tip = hand.bone_names.index("middle-finger-tip")
    dofs = ik.chain_dofs(hand, tip)
    th = hand.zero_pose()
    th[dofs] = hand.theta_max[dofs] + 0.5               # e.g. left there by a fit
    target = posed_joints(hand, hand.zero_pose())[tip] + [0.0, 0.0, 0.01]
    res = ik.solve_ik(hand, th, tip, target)
    assert np.all(res.theta[dofs] <= hand.theta_max[dofs])
    assert np.all(res.theta[dofs] >= hand.theta_min[dofs])


def test_wrist_has_no_chain_and_is_left_alone(hand):
    th = _random_pose(hand, np.random.default_rng(2))
    res = ik.solve_ik(hand, th, 0, [0.3, 0.3, 0.3])
    assert np.array_equal(res.theta, th) and res.iterations == 0 and not res.reached


def _best_reachable(model, th0, b, target, starts):
    """Brute force: bounded least squares (scipy TRF) from many starts; best distance."""
    dofs = ik.chain_dofs(model, b)
    lo, hi = model.theta_min[dofs], model.theta_max[dofs]

    def resid(t):
        th = th0.copy()
        th[dofs] = t
        return posed_joints(model, th)[b] - target

    best = np.inf
    for t in starts:
        r = least_squares(resid, np.clip(t, lo, hi), bounds=(lo, hi), xtol=1e-10, ftol=1e-10,
                          max_nfev=200)
        best = min(best, float(np.linalg.norm(r.fun)))
    return best


@pytest.mark.parametrize("finger", ["index", "thumb"])
def test_unreachable_target_ends_at_the_nearest_reachable_point(hand, finger):
    names = hand.bone_names
    tip = names.index(f"{finger}-finger-tip" if finger != "thumb" else "thumb-tip")
    dofs = ik.chain_dofs(hand, tip)
    lo, hi = hand.theta_min[dofs], hand.theta_max[dofs]
    th0 = hand.zero_pose()
    th0[3:6] = [0.0, 0.0, 0.5]
    J = posed_joints(hand, th0)
    root = J[int(hand.dof_bone[dofs[0]])]           # the finger's first moving joint
    rng = np.random.default_rng(5)
    starts = [rng.uniform(lo, hi) for _ in range(6)] + [0.5 * (lo + hi)]
    for direction in (J[tip] - root, -(J[tip] - root), np.cross(J[tip] - root, [0, 0, 1.0])):
        d = direction / np.linalg.norm(direction)
        target = J[tip] + 0.15 * d                      # 15 cm away: out of the finger's reach
        res = ik.solve_ik(hand, th0, tip, target)
        assert not res.reached and res.distance > 0.02
        assert np.all(res.theta[dofs] >= lo) and np.all(res.theta[dofs] <= hi)
        other = np.setdiff1d(np.arange(hand.n_dofs), dofs)
        assert np.array_equal(res.theta[other], th0[other])
        best = _best_reachable(hand, th0, tip, target, starts)
        assert res.distance <= best + 2e-5, (res.distance, best)    # 0.02 mm
        # first-order optimality inside the box: the projected gradient vanishes
        _, Jc = ik.chain_jacobian(hand, res.theta, tip)
        g = Jc.T @ (res.position - target)
        t = res.theta[dofs]
        pg = np.where((t <= lo + 1e-9) & (g > 0), 0.0, np.where((t >= hi - 1e-9) & (g < 0), 0.0, g))
        assert np.abs(pg).max() < 2e-3 * np.abs(Jc).max() * res.distance   # ~90 deg to the chain


@pytest.mark.parametrize("which", ["template", "random"])
def test_chain_second_derivatives_match_finite_differences(hand, which):
    rng = np.random.default_rng(4)
    if which == "template":
        model = hand
        th = _random_pose(model, rng, scale=0.9)
    else:
        model = make_model(rng)        # DOFs not grouped by bone, several per bone
        th = rng.normal(size=model.n_dofs) * 0.6
    joints = [b for b in range(model.n_bones) if len(ik.chain_dofs(model, b)) >= 2]
    assert joints
    for b in joints:
        dofs = ik.chain_dofs(model, b)
        g, J, T = ik.chain_hessian(model, th, b)
        assert np.allclose(J, ik.chain_jacobian(model, th, b)[1])
        assert np.allclose(T, np.swapaxes(T, 0, 1))               # symmetric
        num = np.empty_like(T)
        for c, d in enumerate(dofs):
            e = np.zeros(model.n_dofs)
            e[d] = FD_STEP
            num[:, c] = ((ik.chain_jacobian(model, th + e, b)[1]
                          - ik.chain_jacobian(model, th - e, b)[1]) / (2 * FD_STEP)).T
        err = np.abs(T - num).max() / max(np.abs(num).max(), 1e-12)
        assert err < 1e-6, (b, err)


def test_left_hand_mirror_image_of_the_right_solution(hand):
    """The left template is the mirror of the right: the mirrored target gives the same
    joint angles (engine.model.template: identical DOF table, mirrored global pose)."""
    from handstudio.engine.model.template import mirror_pose

    left = load_template("left")
    tip = hand.bone_names.index("ring-finger-tip")
    th = _random_pose(hand, np.random.default_rng(8))
    goal = th.copy()
    d = ik.chain_dofs(hand, tip)
    goal[d] = [0.1, 0.8, 0.9, 0.4]
    x = posed_joints(hand, goal)[tip]
    right = ik.solve_ik(hand, th, tip, x)
    mirrored = ik.solve_ik(left, mirror_pose(th), tip, x * [-1.0, 1.0, 1.0])
    assert right.reached and mirrored.reached
    assert np.allclose(mirrored.theta[d], right.theta[d], atol=1e-4)
