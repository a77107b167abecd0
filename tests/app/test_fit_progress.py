"""The window during a fit's automatic initialisation (issue 14): the status bar shows
frame i of n and the stage from the start, Cancel during the initialisation stops the
child, and a fresh install's kernels are compiled ahead with a status message. Orders of
messages and states are checked, never times (the machine may be busy)."""
from __future__ import annotations

import re

import pytest

from tests.app.test_workflow import dataset, open_subject, quick_options  # noqa: F401

STAGES = ("orienting", "articulating", "refining")


def _init_texts(texts):
    return [t for t in texts if "initialising frame" in t]


def _frame_stages(text):
    """[(frame, stage)] of a status text: "initialising frame 2 of 2: orienting", or
    "initialising frames 1 (articulating), 2 (orienting) of 2"."""
    m = re.search(r"initialising frame (\d+) of \d+: (\w+)", text)
    if m:
        return [(int(m.group(1)), m.group(2))]
    return [(int(f), st) for f, st in re.findall(r"(\d+) \((\w+)\)", text)]


def test_status_bar_shows_the_initialisation_frame_by_frame(window, qtbot, dataset,  # noqa: F811
                                                            warnings):
    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    assert window.fit.start()
    # at once, before the child has reported anything: the first frame, starting
    assert window.jobs.label.text().endswith("initialising frame 1 of 2: starting")
    assert window.jobs.progress_bar.isVisible() and window.jobs.cancel_button.isVisible()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=400_000)
    assert not warnings
    res = window.session.subjects[0].result
    assert res is not None and res.report["init"] == "auto"
    texts = window.fit.shown_texts
    init = _init_texts(texts)
    # each frame's stages appear in stage order (the frames are initialised side by side on
    # threads: a text names one frame and its stage, or each frame running and its stage)
    pairs = [_frame_stages(t) for t in init]
    assert all(pairs), init
    for f in (1, 2):
        seen = [st for p in pairs for g, st in p if g == f and st in STAGES]
        assert seen == sorted(seen, key=STAGES.index), (f, init)
    assert any(st in STAGES for p in pairs for _, st in p), init
    # the initialisation's texts all come before the fit's iterations
    its = [i for i, t in enumerate(texts) if t.startswith("iteration")]
    assert its and max(i for i, t in enumerate(texts) if "initialising" in t) < its[0]


def test_cancel_during_the_initialisation_stops_the_child(window, qtbot, dataset,  # noqa: F811
                                                          warnings):
    open_subject(window, dataset)
    window.fit.options_override = quick_options(window.model, iterations=4)
    assert window.fit.start()
    w = window.fit.worker
    events = []
    w.progress.connect(lambda d: events.append(("progress", d)))
    w.returned.connect(lambda r: events.append(("returned", r)))
    w.aborted.connect(lambda: events.append(("aborted", None)))
    w.finished.connect(lambda: events.append(("finished", None)))
    # wait for the child's initialisation to be under way (a stage reported)
    qtbot.waitUntil(lambda: any(k == "progress" and d.get("stage") in STAGES
                                for k, d in events), timeout=400_000)
    n_before = len(events)
    window.jobs.cancel_button.click()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=60_000)
    kinds = [k for k, _ in events]
    assert kinds[-1] == "finished" and kinds.count("finished") == 1
    assert ("aborted" in kinds) != ("returned" in kinds)        # exactly one answer
    # no fit iteration was reported after the cancel, and the child is gone
    assert not any(k == "progress" and "energy" in d for k, d in events[n_before:])
    qtbot.waitUntil(lambda: w._proc is None, timeout=30_000)
    if "returned" in kinds:
        res = dict(events)["returned"]
        assert res.report["stopped"] == "cancelled"
    else:
        assert window.session.subjects[0].result is None
    assert not window.jobs.progress_bar.isVisible() and not warnings
    # the window takes the next fit
    assert window.fit.start()
    window.fit.cancel()
    qtbot.waitUntil(lambda: window.fit.worker is None, timeout=60_000)


@pytest.fixture
def cold_cache(monkeypatch):
    """engine.fit.kernel_warmup.kernels_cached says False (as on a fresh install); the child still
    finds numba's cache, so its compilation is quick."""
    from handstudio.engine.fit import kernel_warmup as warmup

    monkeypatch.setattr(warmup, "kernels_cached", lambda: False)


def test_a_fresh_install_compiles_the_kernels_ahead_and_says_so(window, qtbot, cold_cache,
                                                                 warnings):
    from handstudio.app.controllers.background_compile import COMPILING

    assert window.warmup.start_if_needed()
    assert window.state.kernels == "compiling" and window.jobs.label.text() == COMPILING
    assert not window.jobs.busy                 # not exclusive: a fit may start meanwhile
    window.state.status.say("995 points from somewhere")   # (opening a folder meanwhile)
    assert window.jobs.label.text() == COMPILING           # the compile is still said
    qtbot.waitUntil(lambda: window.warmup.worker is None, timeout=600_000)
    assert window.state.kernels == "ready" and window.warmup.seconds is not None
    assert window.jobs.label.text() == "995 points from somewhere"
    assert any(text.startswith("Fitting kernels compiled")
               for _t, _title, text in window.state.status.log)
    assert not warnings


def test_no_compilation_when_the_kernels_are_cached(window, monkeypatch):
    from handstudio.engine.fit import kernel_warmup as warmup

    monkeypatch.setattr(warmup, "kernels_cached", lambda: True)
    assert not window.warmup.start_if_needed()
    assert window.state.kernels == "cached" and window.warmup.worker is None
