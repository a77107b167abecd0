"""While a fit runs, its live iterates are drawn on the lighter level-1 limit mesh; the full
level comes back when the fit ends (app.main_window.LIVE_LEVEL)."""
from __future__ import annotations

import numpy as np

from handstudio.app.main_window import LIVE_LEVEL, _limit_operator
from tests.app.test_workflow import dataset, open_subject, quick_options  # noqa: F401


def test_live_fit_draws_level_one_then_full_level(window, qtbot, dataset, warnings):  # noqa: F811
    open_subject(window, dataset)
    m = window.model
    op1, faces1 = _limit_operator(np.ascontiguousarray(m.faces, np.int64).tobytes(),
                                  m.n_vertices, LIVE_LEVEL)
    assert window.level > LIVE_LEVEL and len(faces1) * 4 == len(window.surface_faces)
    drawn = []
    real = window._draw_live

    def draw_live():
        before = window.live_draws
        real()
        if window.live_draws > before:          # an iterate was drawn
            drawn.append((window.shown_level, len(window.view.layer_points("hand"))))

    window._draw_live = draw_live
    window.live_timer.timeout.disconnect()
    window.live_timer.timeout.connect(draw_live)
    window.fit_options_override = quick_options(m, iterations=6)
    assert window.start_fit()
    qtbot.waitUntil(lambda: window.fit_worker is None, timeout=90000)
    assert not warnings
    assert drawn and len(drawn) == window.live_draws
    assert all(level == LIVE_LEVEL and n == op1.shape[0] for level, n in drawn)
    # after the fit: the full level, on the fitted pose
    assert window.shown_level == window.level
    assert len(window.view.layer_points("hand")) == window.surface_operator.shape[0]
    from handstudio.engine.model.kinematics import pose_vertices

    res = window.session.subjects[0].result
    expect = window.surface_operator @ pose_vertices(m, res.thetas[0], res.beta)
    assert np.allclose(window.view.layer_points("hand"), expect, atol=1e-9)
