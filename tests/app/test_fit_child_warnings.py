"""The window's fit child (app.fit_process) puts the plausibility warnings into the result
it hands back (report["warnings"]), so the window has them to show; no display needed."""
import queue
import threading

import numpy as np

from handstudio.app.fit_process import _fit
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.result import load_result
from handstudio.engine.fit.schedules import fit_schedule
from handstudio.engine.fit.subject import default_options
from handstudio.engine.model.store import default_model


def test_a_wall_fitted_in_the_window_child_carries_the_warning(tmp_path):
    m = default_model()
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.4, 0.4, size=(400, 2))
    wall = Frame(points=np.c_[xy, np.full(len(xy), 0.8)], source="wall")
    job = {"model": m, "frames": [wall], "init": "auto", "beta": None,
           "options": default_options(m, schedule=fit_schedule("quick"))}
    q, out = queue.Queue(), tmp_path / "r.npz"
    _fit(job, q, threading.Event(), str(out))
    warnings = load_result(out).report["warnings"]
    assert warnings and warnings[0]["code"] == "not-a-hand"
    assert "nothing was segmented" in warnings[0]["cause"]
    stages = []
    while not q.empty():
        stages.append(q.get().get("stage"))
    assert "checking the fit" in stages
