"""engine.fit.closest and the fit's final global discrete update (issue 25 item 3): the
closest points match libigl's Loop subdivision and point-to-mesh distance, and a fit ends
with its lifted correspondences at the closest points within a stated margin."""
import igl
import numpy as np
import pytest

from handstudio.engine.data.camera import camera_preset
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.synth import render_depth, sample_pose
from handstudio.engine.fit.closest import closest_points
from handstudio.engine.fit.personalize import Personalizer
from handstudio.engine.fit.subject import default_options
from handstudio.engine.model.kinematics import pose_vertices
from handstudio.engine.model.template import load_template
from handstudio.engine.surface.loop import surface_for

# the margins the fit promises: mean and 99th percentile of lifted - closest (mm)
MEAN_MARGIN_MM = 0.005
P99_MARGIN_MM = 0.05


@pytest.fixture(scope="module")
def model():
    return load_template()


def test_closest_points_match_libigl_loop_and_point_mesh_distance(model):
    surf = surface_for(model)
    th = sample_pose(model, np.random.default_rng(4), gesture="fist")
    P = pose_vertices(model, th)
    rng = np.random.default_rng(1)
    f, b = surf.sample(P, 600, rng, level=3)
    on = surf.evaluate(f, b, P).points
    X = on + rng.normal(0.0, 0.004, on.shape)
    face, bary, d = closest_points(surf, P, X)
    np.testing.assert_allclose(np.linalg.norm(X - surf.evaluate(face, bary, P).points, axis=1),
                               d, atol=1e-12)
    V4, F4 = igl.loop(P, np.ascontiguousarray(model.faces, np.int64), 4)
    d4 = np.sqrt(igl.point_mesh_squared_distance(X, V4, F4)[0])
    # level 4 of Loop subdivision lies within ~0.01 mm of the limit surface; the search
    # (level-1 mesh, then Gauss-Newton on the exact surface) ends a few points of a fist in
    # a neighbouring local minimum, up to ~0.1 mm farther
    e = (d - d4) * 1e3
    assert np.abs(e).mean() < 0.005 and np.percentile(e, 99) < 0.08 and e.max() < 0.2, (
        np.abs(e).mean(), np.percentile(e, 99), e.max())
    d_on = closest_points(surf, P, on)[2]                        # points on it: distance 0
    assert np.percentile(d_on, 99) < 1e-9 and d_on.max() < 0.3e-3


def test_a_fit_ends_with_its_correspondences_at_the_closest_points(model):
    cam = camera_preset("kinect2")
    rng = np.random.default_rng(3)
    th = sample_pose(model, rng, gesture="relaxed")
    r = render_depth(model, th, cam, 1.5, rng)
    on = r.face >= 0
    keep = np.sort(rng.choice(np.flatnonzero(on), 800, replace=False))
    fr = Frame(points=r.points[keep], normals=r.normals[keep], camera=cam, pixels=r.pixels[keep])
    start = th.copy()
    start[6:] *= 0.8
    pz = Personalizer(model, default_options(model))
    excess = {}
    for final in (False, True):
        rep = pz.fit([fr], start, None, final=final)
        st = rep.state
        P = pose_vertices(model, st.thetas[0], st.beta)
        near = closest_points(pz.surf, P, fr.points)[2]
        lifted = rep.distances[0]
        excess[final] = 1e3 * (lifted - np.minimum(near, lifted))
        if final:
            assert rep.closest is not None and rep.global_changed > 0
            np.testing.assert_allclose(rep.closest[0], np.minimum(near, lifted), atol=1e-9)
    assert excess[True].mean() < MEAN_MARGIN_MM, excess[True].mean()
    assert np.percentile(excess[True], 99) < P99_MARGIN_MM
    assert excess[False].mean() > 4 * MEAN_MARGIN_MM, excess[False].mean()
