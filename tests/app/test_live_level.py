"""While a fit runs, its live iterates are drawn on the lighter level-1 limit mesh; the full
level comes back when the fit ends (app.scene.LIVE_LEVEL)."""
from __future__ import annotations

import numpy as np

from handstudio.app.scene import LIVE_LEVEL, limit_operator
from tests.app.test_workflow import dataset, open_subject, quick_options  # noqa: F401


def test_live_fit_draws_level_one_then_full_level(window, qtbot, dataset, warnings):  # noqa: F811
    open_subject(window, dataset)
    m = window.model
    op1, faces1 = limit_operator(m, LIVE_LEVEL)
    assert window.scene.level > LIVE_LEVEL and len(faces1) * 4 == len(window.scene.surface_faces)
    drawn = []
    real = window.fit._draw_live

    def draw_live():
        before = window.fit.live_draws
        real()
        if window.fit.live_draws > before:          # an iterate was drawn
            drawn.append((window.scene.shown_level, len(window.view.layer_points("hand"))))

    window.fit._draw_live = draw_live
    window.fit.live_timer.timeout.disconnect()
    window.fit.live_timer.timeout.connect(draw_live)
    window.fit.options_override = quick_options(m, iterations=6)
    assert window.fit.start()
    # automatic initialisation in a child at nice 10: minutes on a busy 2-core machine
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=400_000)
    assert not warnings
    assert drawn and len(drawn) == window.fit.live_draws
    assert all(level == LIVE_LEVEL and n == op1.shape[0] for level, n in drawn)
    # after the fit: the full level, on the fitted pose
    assert window.scene.shown_level == window.scene.level
    assert len(window.view.layer_points("hand")) == window.scene.surface_operator.shape[0]
    from handstudio.engine.model.kinematics import pose_vertices

    res = window.session.subjects[0].result
    expect = window.scene.surface_operator @ pose_vertices(m, res.thetas[0], res.beta)
    assert np.allclose(window.view.layer_points("hand"), expect, atol=1e-9)
