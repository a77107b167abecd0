"""The Loop limit surface, eq. (8): against libigl, finite differences, continuity, walking."""
from pathlib import Path

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.surface.loop import surface_for
from handstudio.engine.surface.patches import box_spline_coefficients, extraordinary_tables
from handstudio.engine.surface.topology import limit_matrix

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def hand():
    """The welded source hand as a control mesh: closed, valences 4..9."""
    m = trimesh.load(ROOT / "src/handstudio/resources/source/right.glb", force="mesh", process=False)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    V, F = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    return V, F, surface_for(F, len(V))


def random_u(n, T, rng, margin=0.0):
    f = rng.integers(0, T, n)
    b = rng.random((n, 2))
    over = b.sum(1) > 1
    b[over] = 1 - b[over]
    return f, margin + (1 - 3 * margin) * b


def igl_refined(V, F, levels):
    S, Fc = igl.loop_matrix(F, len(V))
    for _ in range(levels - 1):
        S2, Fc = igl.loop_matrix(Fc, S.shape[0])
        S = S2 @ S
    return np.asarray(S @ V), Fc, S


def test_box_spline_is_a_partition_of_unity():
    C = box_spline_coefficients()
    total = C.sum(0)
    assert abs(total[0] - 1) < 1e-15 and np.abs(total[1:]).max() < 1e-15


def test_dyadic_points_match_igl_refinement_pushed_to_the_limit(hand):
    V, F, surf = hand
    X, _ = surf.limit_mesh(V, level=3)
    R, Fr, _ = igl_refined(V, F, 3)
    X_igl = limit_matrix(Fr, len(R)) @ R
    # vertex sets are the same points (possibly in another order)
    from scipy.spatial import cKDTree
    d, _ = cKDTree(X_igl).query(X)
    assert d.max() < 1e-12


def test_dense_samples_lie_on_igl_refined_mesh(hand):
    """Random surface points against igl.loop refined 5 times (issue: well under 0.1 mm)."""
    V, F, surf = hand
    R, Fr, _ = igl_refined(V, F, 5)
    f, b = random_u(20000, len(F), np.random.default_rng(1))
    P = surf.evaluate(f, b, V).points
    d2, _, _ = igl.point_mesh_squared_distance(P, R, Fr)
    dist_mm = np.sqrt(d2) * 1000
    assert dist_mm.max() < 0.02, dist_mm.max()


def test_extraordinary_tables_are_affine_invariant():
    for N in (3, 4, 5, 7, 8, 9):
        W = extraordinary_tables(N)
        assert np.allclose(W.sum(-1), 1.0, atol=1e-12)


def test_weights_sum_to_one_and_derivative_weights_to_zero(hand):
    V, F, surf = hand
    f, b = random_u(5000, len(F), np.random.default_rng(2))
    st = surf.stencils(f, b, order=2)
    assert np.allclose(st.w.sum(1), 1.0, atol=1e-12)
    assert np.allclose(st.dw.sum(1), 0.0, atol=1e-9)
    assert np.allclose(st.d2w.sum(1), 0.0, atol=1e-6)


@pytest.mark.parametrize("near_vertex", [False, True])
def test_du_derivatives_match_finite_differences(hand, near_vertex):
    V, F, surf = hand
    rng = np.random.default_rng(3)
    if near_vertex:  # points close to the corners, where extraordinary patches recurse
        f = rng.integers(0, len(F), 400)
        b = rng.random((400, 2)) * 1e-3 + 1e-4
    else:
        f, b = random_u(400, len(F), rng, margin=0.02)
    V1 = surf.refine(V)
    st = surf.stencils(f, b, order=2)
    h = 1e-6 * (1e-2 if near_vertex else 1.0)
    for d in range(2):
        e = np.zeros(2); e[d] = h
        sp_ = surf.apply(surf.stencils(f, b + e), V1)
        sm_ = surf.apply(surf.stencils(f, b - e), V1)
        fd = (sp_.points - sm_.points) / (2 * h)
        an = surf.apply(st, V1).dS_du[:, :, d]
        assert np.abs(fd - an).max() <= 1e-6 * np.abs(an).max() + 1e-9
        # second derivatives: central differences of the first-derivative weights
        fd2 = (surf.stencils(f, b + e).dw - surf.stencils(f, b - e).dw) / (2 * h)
        an2 = st.d2w[:, :, [0, 1]] if d == 0 else st.d2w[:, :, [1, 2]]
        scale = np.abs(an2).max()
        assert np.abs(fd2 - an2).max() <= 1e-5 * scale


def test_dS_dV_is_the_stencil_matrix(hand):
    V, F, surf = hand
    rng = np.random.default_rng(4)
    f, b = random_u(50, len(F), rng)
    st = surf.stencils(f, b)
    A = surf.stencil_matrix(st)
    assert sp.issparse(A) and A.shape == (50, len(V))
    P0 = surf.evaluate(f, b, V).points
    for i in rng.choice(len(V), 5, replace=False):
        dV = np.zeros_like(V); dV[i] = (1e-3, -2e-3, 5e-4)
        diff = surf.evaluate(f, b, V + dV).points - P0
        assert np.allclose(diff, A[:, i].toarray() * dV[i], atol=1e-14)
    Ad = surf.stencil_matrix(st, "dw", 1)
    assert np.allclose(Ad @ V, surf.evaluate(f, b, V).dS_du[:, :, 1], atol=1e-12)


def test_surface_and_normal_are_continuous_across_edges(hand):
    V, F, surf = hand
    topo = surf.topology
    rng = np.random.default_rng(5)
    faces = rng.integers(0, len(F), 300)
    corner = rng.integers(0, 3, 300)
    t = rng.random(300)
    nb, oc = topo.face_adj[faces, corner], topo.adj_corner[faces, corner]
    # a point on the edge opposite `corner`, written in both faces' barycentrics
    def bary_on_edge(fc, opp, t):
        lam = np.zeros((len(fc), 3))
        i1, i2 = (opp + 1) % 3, (opp + 2) % 3
        lam[np.arange(len(fc)), i1] = t
        lam[np.arange(len(fc)), i2] = 1 - t
        return lam
    lam = bary_on_edge(faces, corner, t)
    verts = F[faces]
    # the same point from the neighbour: match vertex weights
    lam_nb = np.zeros_like(lam)
    for k in range(3):
        pos = np.argmax(F[nb] == verts[:, k, None], axis=1)
        ok = k != corner
        lam_nb[np.flatnonzero(ok), pos[ok]] = lam[ok, k]
    a = surf.evaluate(faces, lam[:, 1:], V)
    b = surf.evaluate(nb, lam_nb[:, 1:], V)
    assert np.abs(a.points - b.points).max() < 1e-13
    assert np.abs(a.normals - b.normals).max() < 1e-9


def test_normals_point_outwards(hand):
    V, F, surf = hand
    X, Fl = surf.limit_mesh(V, level=2)
    mesh = trimesh.Trimesh(X, Fl, process=False)
    assert mesh.volume > 0
    f, b = random_u(2000, len(F), np.random.default_rng(6))
    ev = surf.evaluate(f, b, V)
    # a point pushed 0.2 mm along the normal is outside the surface
    wn_out = igl.winding_number(X, Fl, ev.points + 2e-4 * ev.normals)
    wn_in = igl.winding_number(X, Fl, ev.points - 2e-4 * ev.normals)
    assert (wn_out > 0.5).mean() < 0.01 and (wn_in > 0.5).mean() > 0.99


def test_walk_moves_along_the_surface_and_back(hand):
    V, F, surf = hand
    rng = np.random.default_rng(7)
    f, b = random_u(2000, len(F), rng)
    st = surf.evaluate(f, b, V)
    du = rng.normal(size=(2000, 2)) * 0.3      # steps that often leave the triangle
    f2, b2 = surf.walk(f, b, du)
    assert np.all(b2 >= 0) and np.all(b2.sum(1) <= 1 + 1e-12)
    crossed = f2 != f
    assert crossed.mean() > 0.2
    # walking back with the opposite step in the new face's coordinates needs the step in
    # those coordinates; instead check small steps agree with the first-order prediction
    small = du * 1e-4
    f3, b3 = surf.walk(f, b, small)
    moved = surf.evaluate(f3, b3, V).points - st.points
    pred = np.einsum("qkd,qd->qk", st.dS_du, small)
    err = np.linalg.norm(moved - pred, axis=1)
    assert np.median(err / np.maximum(np.linalg.norm(pred, axis=1), 1e-30)) < 1e-3
    # a step to exactly the edge and on lands on the neighbour at the same point
    e_f = np.arange(50)
    start = np.tile([0.2, 0.2], (50, 1))
    step = np.tile([0.7, 0.0], (50, 1))   # leaves through the edge opposite corner 2? (w = 0 stays)
    fw, bw = surf.walk(e_f, start, step)
    Pw = surf.evaluate(fw, bw, V).points
    # same as walking in two halves
    fh, bh = surf.walk(e_f, start, step / 2)
    fh, bh2 = surf.walk(fh, bh, _step_in_new_face(surf, e_f, fh, step / 2))
    assert np.abs(Pw - surf.evaluate(fh, bh2, V).points).max() < 1e-12


def _step_in_new_face(surf, f_old, f_new, step):
    """A step written in f_old's barycentrics, re-expressed in f_new's where they differ
    only by unfolding (used only for steps that cross at most one edge)."""
    out = step.copy()
    F = surf.faces
    for q in np.flatnonzero(f_old != f_new):
        d = np.array([-step[q].sum(), step[q, 0], step[q, 1]])
        shared = [k for k in range(3) if F[f_old[q], k] in F[f_new[q]]]
        opp = [k for k in range(3) if k not in shared][0]
        nd = np.zeros(3)
        for k in shared:
            nd[list(F[f_new[q]]).index(F[f_old[q], k])] = d[k] + d[opp]
        oc = [k for k in range(3) if F[f_new[q], k] not in F[f_old[q]]][0]
        nd[oc] = -d[opp]
        out[q] = nd[1:]
    return out


def test_area_uniform_sampling(hand):
    V, F, surf = hand
    f, b = surf.sample(V, 60000, rng=8)
    X, Fl = surf.limit_mesh(V, level=4)
    areas = trimesh.Trimesh(X, Fl, process=False).area_faces
    per_face = np.bincount(np.arange(len(Fl)) // 256, weights=areas, minlength=len(F))
    expected = per_face / per_face.sum() * len(f)
    counts = np.bincount(f, minlength=len(F))
    big = expected > 40
    z = (counts[big] - expected[big]) / np.sqrt(expected[big])
    assert abs(z.mean()) < 0.2 and z.std() < 1.3


def test_fixed_evaluator_matches_general_path(hand):
    V, F, surf = hand
    f, b = random_u(5000, len(F), np.random.default_rng(9))
    a = surf.evaluate(f, b, V)
    c = surf.fixed_evaluator(V)(f, b)
    assert np.abs(a.points - c.points).max() < 1e-14
    assert np.abs(a.dS_du - c.dS_du).max() < 1e-12


def test_bad_coordinates_are_refused(hand):
    V, F, surf = hand
    with pytest.raises(HandStudioError):
        surf.evaluate([len(F)], [[0.1, 0.1]], V)
    with pytest.raises(HandStudioError):
        surf.evaluate([0], [[np.nan, 0.1]], V)


def test_open_mesh_is_refused():
    F = np.array([[0, 1, 2]])
    with pytest.raises(HandStudioError):
        surface_for(F, 3)


def test_vertex_normals_of_a_sphere_point_outwards():
    import trimesh

    from handstudio.engine.surface.loop import vertex_normals

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    N = vertex_normals(np.asarray(s.vertices) + [0.1, 0.0, 0.5], np.asarray(s.faces))
    radial = s.vertices / np.linalg.norm(s.vertices, axis=1, keepdims=True)
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    assert np.min(np.einsum("ni,ni->n", N, radial)) > 0.999
    # a vertex whose only face is degenerate gets a zero normal, not NaN
    X = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    assert np.array_equal(vertex_normals(X, np.array([[0, 1, 2]])), np.zeros((3, 3)))


def _limit_mesh_by_subdivision(surf, level):
    """The limit mesh's faces and vertex coordinates the way they are defined: `level`
    rounds of topology.subdivide (its 1-to-4 split and numbering), every vertex at the
    fine_corners of its lowest (face, corner) slot."""
    from handstudio.engine.surface.topology import subdivide

    F, M = surf.faces, surf.n_vertices
    for _ in range(level):
        sd = subdivide(F, M)
        F, M = sd.faces, sd.S.shape[0]
    first = np.full(M, -1, dtype=np.int64)
    order = np.arange(F.size)[::-1]
    first[F.ravel()[order]] = order
    f0 = np.repeat(np.arange(len(surf.faces)), len(F) // len(surf.faces))[first // 3]
    return F, f0, surf.fine_corners(level)[first // 3, first % 3]


@pytest.mark.parametrize("level", [0, 1, 2, 3])
def test_limit_mesh_topology_is_that_of_repeated_subdivision(hand, level):
    """limit_mesh_faces / slot_coordinates (no subdivision matrices) number the faces and
    vertices as repeated subdivide + fine_corners do, exactly; limit_mesh_size counts them."""
    _, _, surf = hand
    F, f0, b0 = _limit_mesh_by_subdivision(surf, level)
    G, slot = surf.limit_mesh_faces(level)
    assert G.dtype == np.int64 and np.array_equal(G, F)
    g0, c0 = surf.slot_coordinates(slot, level)
    assert np.array_equal(g0, f0) and np.array_equal(c0, b0)
    assert surf.limit_mesh_size(level) == (len(slot), len(F))
    G32, slot32 = surf.limit_mesh_faces(level, dtype=np.uint32)
    assert G32.dtype == np.uint32 and np.array_equal(G32, F) and np.array_equal(slot32, slot)
    _, Fo, fo, bo = surf.limit_mesh_operator(level)
    assert np.array_equal(Fo, F) and np.array_equal(fo, f0) and np.array_equal(bo, b0)
