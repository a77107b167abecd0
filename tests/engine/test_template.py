"""The shipped template hand (resources/template_right.npz) and its mirror."""
from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import load_model
from handstudio.engine.model.template import (load_template, mesh_facts, mirror_model, mirror_pose,
                                              signed_volume, template_path)

ROOT = Path(__file__).resolve().parents[2]
SOURCE = ROOT / "src" / "handstudio" / "resources" / "source" / "right.glb"
S = np.array([-1.0, 1.0, 1.0])


@pytest.fixture(scope="module")
def right():
    return load_template("right")


@pytest.fixture(scope="module")
def left():
    return load_template("left")


@pytest.fixture(scope="module")
def source_mesh():
    from tools.build_template import read_source, weld
    data = read_source(SOURCE)
    V, F, _ = weld(data["positions"], data["faces"])
    return V, F


# ---- mesh -------------------------------------------------------------------------------
def test_resource_is_found_through_importlib():
    assert template_path("right").is_file()
    with pytest.raises(HandStudioError):
        load_template("middle")


def test_mesh_is_closed_oriented_genus0_manifold(right, source_mesh):
    facts = mesh_facts(right.faces, right.n_vertices, right.V[0])
    assert facts["manifold"] and facts["closed"] and facts["oriented"]
    assert facts["euler"] == 2 and facts["unused_vertices"] == 0
    assert facts["signed_volume"] > 0
    assert 300 <= right.n_vertices <= 1200
    assert right.n_vertices == 1159 and len(right.faces) == 2314
    # the source mesh itself, welded, has outward normals with the template's winding
    Vs, _ = source_mesh
    vol = signed_volume(Vs, right.faces)
    assert 2e-4 < vol < 6e-4                   # a hand is a few hundred cm^3


def test_mesh_facts_detects_defects():
    tet = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    ok = mesh_facts(tet, 4, X)
    assert ok["manifold"] and ok["euler"] == 2 and ok["signed_volume"] > 0
    assert not mesh_facts(tet[:3], 4)["closed"]
    flipped = tet.copy()
    flipped[0] = flipped[0, ::-1]
    assert not mesh_facts(flipped, 4)["oriented"]
    assert mesh_facts(tet[:, ::-1], 4, X)["signed_volume"] < 0
    bowtie = np.concatenate([tet, tet + 3])     # two tetrahedra sharing vertex 3
    f = mesh_facts(bowtie, 7)
    assert f["closed"] and f["oriented"] and not f["vertex_manifold"] and not f["manifold"]


# ---- control vertices and the limit surface ---------------------------------------------
def test_limit_positions_reproduce_source_vertices(right, source_mesh):
    from handstudio.engine.surface.loop import limit_matrix
    Vs, Fs = source_mesh
    assert np.array_equal(Fs, right.faces)
    A = limit_matrix(right.faces, right.n_vertices)
    assert np.abs(A @ right.V[0] - Vs).max() < 1e-9
    # and the control mesh really differs from the source (it is not used as is)
    assert np.abs(right.V[0] - Vs).max() > 1e-3


def test_limit_distance_recorded_and_small(right):
    d = right.meta["limit_to_source_mm"]
    assert {"mean", "max", "method"} <= set(d)
    assert 0 < d["mean"] < 0.5                  # measured 0.29 mm
    assert d["max"] < 8.0                       # measured 5.5 mm, at the cut wrist stump
    assert d["max_outside_wrist_region"] < 2.0  # measured 1.2 mm


def test_meta_names_source_by_hash(right):
    src = right.meta["source"]
    assert src["file"] == "right.glb"
    assert src["sha256"] == hashlib.sha256(SOURCE.read_bytes()).hexdigest()
    assert "AAOS" in right.meta["joint_limits"] or "Orthopaedic" in right.meta["joint_limits"]
    assert "axis_convention" in right.meta
    assert not any("date" in k.lower() for k in right.meta)


# ---- skeleton, weights ------------------------------------------------------------------
def test_skeleton(right):
    assert right.n_bones == 25 and right.K == 1
    assert right.bone_names[0] == "wrist" and right.parents[0] == -1
    assert all(0 <= p < b for b, p in enumerate(right.parents) if b)
    names = right.bone_names
    for b, p in enumerate(right.parents[1:], start=1):
        n = names[b]
        if n.endswith("metacarpal"):
            assert names[p] == "wrist"
        else:
            assert names[p].split("-")[0] == n.split("-")[0]      # same finger
    thumb_chain = [names.index("thumb-tip")]
    while thumb_chain[-1] != 0:
        thumb_chain.append(int(right.parents[thumb_chain[-1]]))
    assert len(thumb_chain) == 5                 # tip, distal, proximal, metacarpal, wrist
    # joints lie inside the hand: bone lengths 5..80 mm
    L = right.L[0]
    lengths = np.linalg.norm(L[1:] - L[right.parents[1:]], axis=1)
    assert lengths.min() > 0.005 and lengths.max() < 0.08


def test_frames_are_rotations_following_the_convention(right, left):
    for m in (right, left):
        QtQ = np.einsum("bji,bjk->bik", m.Q, m.Q)
        assert np.abs(QtQ - np.eye(3)).max() < 1e-12
        assert np.allclose(np.linalg.det(m.Q), 1.0)
    # right hand: bone direction (child - joint) is local -Z for every bone with one child
    L, Q = right.L[0], right.Q
    for b in range(1, 25):
        kids = np.flatnonzero(right.parents == b)
        if len(kids) == 1:
            d = Q[b].T @ (L[kids[0]] - L[b])
            assert d[2] / np.linalg.norm(d) < -0.95


def test_skin_weights(right):
    W = right.weights
    assert W.shape == (right.n_vertices, 25)
    assert W.min() >= 0
    assert np.abs(W.sum(axis=1) - 1).max() < 1e-12
    assert np.all(W.max(axis=1) > 0.2)
    tips = [i for i, n in enumerate(right.bone_names) if n.endswith("tip")]
    carrying = np.flatnonzero(W.sum(axis=0) > 1.0)
    assert set(carrying) == set(range(25)) - set(tips)


# ---- DOF table ----------------------------------------------------------------------------
def test_dof_table(right):
    assert right.n_dofs == 29
    assert list(right.dof_bone[:6]) == [-1] * 6 and list(right.dof_axis[:6]) == list(range(6))
    assert np.allclose(right.theta_min[:3], -math.pi) and np.allclose(right.theta_max[:3], math.pi)
    assert np.all(np.isinf(right.theta_min[3:6])) and np.all(np.isinf(right.theta_max[3:6]))
    assert np.all(right.theta_min < right.theta_max)
    assert np.all((right.theta_min <= 0) & (0 <= right.theta_max))
    joint = right.dof_bone[6:]
    assert np.all(joint >= 0) and set(right.dof_axis[6:]) <= {0, 1}
    names = right.bone_names
    with_dofs = {names[b] for b in joint}
    assert not any(n.endswith("tip") for n in with_dofs)
    assert not any(n.endswith("metacarpal") and not n.startswith("thumb") for n in with_dofs)
    count = {n: int(np.sum(joint == names.index(n))) for n in with_dofs}
    assert count["wrist"] == 2 and count["thumb-metacarpal"] == 2
    assert count["thumb-phalanx-proximal"] == 2 and count["thumb-phalanx-distal"] == 1
    for f in ("index", "middle", "ring", "pinky"):
        assert count[f"{f}-finger-phalanx-proximal"] == 2
        assert count[f"{f}-finger-phalanx-intermediate"] == 1
        assert count[f"{f}-finger-phalanx-distal"] == 1
    flex = [i for i, n in enumerate(right.dof_names) if n.endswith("flex")]
    assert all(right.dof_axis[i] == 0 for i in flex)
    # limits are anatomical: no joint bends more than 100 degrees either way
    assert np.degrees(np.abs(np.r_[right.theta_min[6:], right.theta_max[6:]])).max() <= 100
    i = right.dof_names.index("index-pip-flex")
    assert right.theta_min[i] == 0 and math.isclose(math.degrees(right.theta_max[i]), 100)


def test_positive_flexion_curls_towards_palm_and_abduction_is_ulnar(right):
    kin = pytest.importorskip("handstudio.engine.model.kinematics")
    L = right.L[0]
    names = right.bone_names
    idx = names.index
    radial = L[idx("index-finger-phalanx-proximal")] - L[idx("pinky-finger-phalanx-proximal")]
    distal = L[idx("middle-finger-phalanx-proximal")] - L[idx("wrist")]
    palm = np.cross(radial, distal)
    palm /= np.linalg.norm(palm)
    pinky_mcp = L[idx("pinky-finger-phalanx-proximal")]
    for i, name in enumerate(right.dof_names[6:], start=6):
        b = int(right.dof_bone[i])
        tip = [k for k in range(25) if names[k].endswith("tip")
               and names[k].split("-")[0] == names[b].split("-")[0]]
        tip = idx("middle-finger-tip") if b == 0 else tip[0]
        theta = np.zeros(right.n_dofs)
        theta[i] = 0.3
        moved = kin.posed_joints(right, theta)[tip] - L[tip]
        assert np.linalg.norm(moved) > 1e-3, name
        if name.endswith("flex"):
            if name.startswith("thumb"):
                new = kin.posed_joints(right, theta)[tip]
                assert np.linalg.norm(new - pinky_mcp) < np.linalg.norm(L[tip] - pinky_mcp), name
            else:
                assert moved @ palm > 0.5 * np.linalg.norm(moved), name
        elif not name.startswith("thumb"):
            assert moved @ radial < 0, name          # positive abduction: ulnar side
        else:
            assert moved @ palm < 0, name            # thumb: positive = dorsal


# ---- rings ------------------------------------------------------------------------------
def test_rings_surround_their_joints(right):
    assert right.ring_offsets[0] == 0 and right.ring_offsets[-1] == len(right.ring_index)
    L, V = right.L[0], right.V[0]
    from handstudio.engine.surface.loop import limit_matrix
    X = limit_matrix(right.faces, right.n_vertices) @ V       # the surface at the vertices
    for b in range(25):
        ring = right.ring(b)
        assert len(ring) >= 6, right.bone_names[b]
        assert ring.min() >= 0 and ring.max() < right.n_vertices
        assert len(np.unique(ring)) == len(ring)
        r = np.linalg.norm(X[ring] - L[b], axis=1)
        assert r.max() < 0.06 and r.min() > 0.003, right.bone_names[b]
        # the ring goes round the joint: its centroid is nearer the joint than its radius
        assert np.linalg.norm(X[ring].mean(axis=0) - L[b]) < 0.6 * r.mean(), right.bone_names[b]


# ---- mirroring --------------------------------------------------------------------------
def _same_model(a, b):
    for k in ("faces", "V", "L", "weights", "parents", "Q", "dof_bone", "dof_axis",
              "theta_min", "theta_max", "ring_index", "ring_offsets"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert a.bone_names == b.bone_names and a.dof_names == b.dof_names
    assert a.side == b.side and a.meta == b.meta


def test_double_mirror_is_identity(right):
    twice = mirror_model(mirror_model(right))
    _same_model(twice, right)
    assert mirror_model(right).side == "left" and twice.side == "right"


def test_left_hand_is_the_mirror_image(right, left):
    assert left.side == "left"
    assert np.array_equal(left.V[0], right.V[0] * S)
    facts = mesh_facts(left.faces, left.n_vertices, left.V[0])
    assert facts["manifold"] and facts["euler"] == 2 and facts["signed_volume"] > 0
    assert math.isclose(facts["signed_volume"], signed_volume(right.V[0], right.faces))
    assert np.array_equal(left.theta_min, right.theta_min)
    assert np.array_equal(left.theta_max, right.theta_max)
    # the mirrored limit surface also has outward normals
    from handstudio.engine.surface.loop import surface_for
    LV, LF = surface_for(left).limit_mesh(left.V[0], level=1)
    assert signed_volume(LV, LF) > 0


def test_mirrored_posed_geometry(right, left):
    kin = pytest.importorskip("handstudio.engine.model.kinematics")
    rng = np.random.default_rng(7)
    theta = np.zeros(right.n_dofs)
    theta[6:] = rng.uniform(right.theta_min[6:], right.theta_max[6:])    # a flexed hand
    theta[:3] = [0.4, -0.3, 0.2]
    theta[3:6] = [0.01, -0.02, 0.3]
    jr = kin.posed_joints(right, theta)
    jl = kin.posed_joints(left, mirror_pose(theta))
    assert np.abs(jl - jr * S).max() < 1e-12
    vr = kin.pose_vertices(right, theta)
    vl = kin.pose_vertices(left, mirror_pose(theta))
    assert np.abs(vl - vr * S).max() < 1e-12
    # the same joint angles curl the left hand's fingers towards its own palm too
    assert np.abs(jr - right.L[0]).max() > 0.02
    assert np.allclose(mirror_pose(mirror_pose(theta)), theta)


# ---- reproducibility ----------------------------------------------------------------------
def _approx_equal(a, b, tol=1e-6):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _approx_equal(a[k], b[k], tol)
    elif isinstance(a, list):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            _approx_equal(x, y, tol)
    elif isinstance(a, float):
        assert math.isclose(a, b, rel_tol=tol, abs_tol=1e-12)
    else:
        assert a == b


def test_build_reproduces_committed_resource(tmp_path, right):
    from tools.build_template import main
    out = tmp_path / "t.npz"
    assert main(["--out", str(out), "--quiet"]) == 0
    built = load_model(out)
    for k in ("faces", "parents", "dof_bone", "dof_axis", "ring_index", "ring_offsets",
              "theta_min", "theta_max"):
        assert np.array_equal(getattr(built, k), getattr(right, k)), k
    for k in ("V", "L", "weights", "Q"):     # bit-identical here; 1e-12 m across platforms
        np.testing.assert_allclose(getattr(built, k), getattr(right, k), rtol=0, atol=1e-12)
    assert built.bone_names == right.bone_names and built.dof_names == right.dof_names
    meta_b = dict(built.meta)
    meta_r = dict(right.meta)
    assert abs(meta_b.pop("limit_residual_m") - meta_r.pop("limit_residual_m")) < 1e-12
    _approx_equal(meta_b, meta_r)


def test_load_template_is_cached(right):
    assert load_template() is right
