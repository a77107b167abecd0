"""Fit > Train model on dataset: engine.learn.training.train_model over the dataset panel's subjects
in a child process, with progress, cancel, and the learned model becoming the session's."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.fit.schedules import Stage

N_POINTS = 150


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """3 synthetic subjects x 1 frame x 150 points (engine.data.synth), in the dataset layout."""
    from handstudio.app.demo import demo_dataset

    folder = tmp_path_factory.mktemp("tds") / "dataset"
    demo_dataset(folder, n_subjects=3, n_frames=1, n_points=N_POINTS, seed=5)
    return folder




def tiny_options(template, iterations=4):
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.learn.trainer import TrainOptions

    sched = (Stage(1, iterations, "cauchy", ("theta", "beta")),
             Stage(1, iterations, "gm", ("theta", "beta", "model")))
    return TrainOptions(K=2, fit=replace(default_options(template), schedule=sched),
                        schedule=sched, pcg_iterations=15)


def test_train_on_dataset_makes_the_learned_model_the_sessions(window, qtbot, tiny_dataset,
                                                                tmp_path, warnings):
    from handstudio.engine.model.template import load_template

    assert window.files.open_folder(tiny_dataset)
    assert len(window.session.subjects) == 3
    window.train.options_override = tiny_options(load_template())
    window.train.checkpoint_override = tmp_path / "ck.npz"
    seen = []
    window.dataset_panel.select(0, 0)
    assert window.train.start(K=2, out=tmp_path / "learned.npz")
    window.train.worker.progress.connect(lambda d: seen.append(d))
    assert window.jobs.progress_bar.isVisible() and window.jobs.cancel_button.isVisible()
    assert not window.act_train.isEnabled() and not window.fit.start()
    qtbot.waitUntil(lambda: window.train.worker is None, timeout=120000)
    assert not warnings, warnings
    m = window.model
    assert m.K == 2 and m.meta.get("trained") and m.meta["subjects"] == 3
    assert window.source.startswith("trained model")
    # the model learned something (V_2 not zero) and its error on the data is small
    assert np.any(m.V[1] != 0)
    assert m.meta["train_error"]["rmse_mm"] < 10.0
    # each subject's beta is its TrainState.betas row; the scatter shows all three
    betas = np.asarray(m.meta["betas"])
    assert betas.shape == (3, 2)
    for i, s in enumerate(window.session.subjects):
        assert np.allclose(s.fitted_beta, betas[i])
    assert window.scatter_panel.subjects == [0, 1, 2]
    assert np.allclose(window.scatter_panel.betas, betas)
    assert window.basis_panel.k_spin.maximum() == 2          # the basis dock shows V_1, V_2
    assert len(seen) >= 2 and all("stage" in d for d in seen)
    assert len(window.energy_plot.energies) >= 1
    assert not window.jobs.progress_bar.isVisible() and window.act_train.isEnabled()
    assert "Trained K=2" in window.state.status.outcome[1]
    # the model is saved where the dialog said; the view shows the subject's trained hand on
    # its points (the training's poses), the points without the old fit's residual colours
    from handstudio.engine.model.hand_model import load_model

    saved = load_model(tmp_path / "learned.npz")
    assert saved.K == 2 and np.allclose(saved.V, m.V)
    assert str(tmp_path / "learned.npz") in window.state.status.outcome[1]
    assert window.current == (0, 0)
    pts = window.frame.points
    hand = window.view.layer_points("hand")
    from scipy.spatial import cKDTree

    near = cKDTree(hand).query(pts)[0]                 # points to the shown surface
    assert np.median(near) < 0.01, np.median(near)     # (at the template's place: ~0.7 m)
    assert window.view.layer_scalars("cloud") is None


def test_cancel_training_keeps_the_model(window, qtbot, tiny_dataset, tmp_path, warnings):
    from handstudio.engine.model.template import load_template

    assert window.files.open_folder(tiny_dataset)
    before = window.model
    window.train.options_override = tiny_options(load_template(), iterations=40)
    window.train.checkpoint_override = tmp_path / "ck.npz"
    assert window.train.start(K=2)
    # cancel once an LM iteration has been reported: the initial state's checkpoint is
    # written before the first iteration, so it exists however slow the machine is (the
    # first progress message, "initialising", comes before it: a cancel then raced the
    # initialisation, and on a busy machine the child was stopped before writing it)
    qtbot.waitUntil(lambda: window.train.worker is None or len(window.energy_plot.energies) >= 1,
                    timeout=600000)
    assert window.train.worker is not None, "training ended before it could be cancelled"
    window.jobs.cancel_button.click()
    qtbot.waitUntil(lambda: window.train.worker is None, timeout=600000)
    assert not warnings, warnings
    assert window.model is before
    assert "cancelled" in window.state.status.outcome[1]
    assert (tmp_path / "ck.npz").exists()          # the checkpoint to resume from


def test_train_dialog_offers_the_registry_schedules_and_where_to_run(window, monkeypatch,
                                                                     tmp_path):
    """Fit > Train model on dataset...: K, a schedule of engine.fit.schedules'
    TRAIN_SCHEDULES and where to run (threads by default; a local Dask cluster or a
    scheduler); the choice starts the training with them and is the next default."""
    from handstudio.app.controllers import train_model as train
    from handstudio.app.session import ClusterChoice
    from handstudio.engine.fit.schedules import TRAIN_SCHEDULES

    monkeypatch.setenv("HANDSTUDIO_SETTINGS", str(tmp_path / "settings.ini"))
    offered, started = [], []

    def accept(dlg):
        offered.append((dlg.schedules(), dlg.values()))
        dlg.set_values(K=4, schedule=list(TRAIN_SCHEDULES)[-1],
                       choice=ClusterChoice("local", 3))
        return True

    monkeypatch.setattr(train, "dialog_accepted", accept)
    monkeypatch.setattr(window.train, "start", lambda K, schedule, choice, out=None:
                        started.append((K, schedule, choice)) or True)
    window.act_train.trigger()
    schedules, first = offered[0]
    assert schedules == list(TRAIN_SCHEDULES)
    assert first["choice"] == ClusterChoice("threads", 2)          # as before: threads
    # where the model goes and the checkpoint it resumes from: shown, and the user's to pick
    assert first["out"].endswith("trained-model.npz")
    assert first["checkpoint"] == first["out"] + ".checkpoint.npz"
    assert started == [(4, list(TRAIN_SCHEDULES)[-1], ClusterChoice("local", 3))]
    window.act_train.trigger()
    assert offered[1][1]["choice"] == ClusterChoice("local", 3)    # kept


def test_training_on_dask_from_the_window_equals_the_threaded(window, qtbot, tiny_dataset,
                                                              tmp_path, warnings):
    """The Train dialog's Dask choice reaches train_model in the child (a local cluster of
    2 worker processes, started by the child): the model learned equals the one-thread
    trainer's up to rounding. (One thread: with two, the sums' rounding differs and on this
    tiny problem the LM took another path, an extra accepted step, 3 % lower energy.)"""
    from handstudio.app.session import ClusterChoice
    from handstudio.engine.model.template import load_template

    assert window.files.open_folder(tiny_dataset)
    window.train.options_override = replace(tiny_options(load_template()), threads=1)
    models = {}
    for mode in ("threads", "local"):
        window.train.checkpoint_override = tmp_path / f"ck-{mode}.npz"
        assert window.train.start(K=2, choice=ClusterChoice(mode, 2))
        if mode == "local":
            assert "on 2 local Dask workers" in window.jobs.label.text()
            assert not window.train.worker.DAEMON         # it starts the cluster's processes
        qtbot.waitUntil(lambda: window.train.worker is None, timeout=600000)
        assert not warnings, warnings
        models[mode] = window.model
    threads, dask = models["threads"], models["local"]
    assert "dask" not in threads.meta and dask.meta["dask"]["shards"] == 2
    assert dask.meta["energy"] == pytest.approx(threads.meta["energy"], rel=1e-6)
    assert np.allclose(dask.V, threads.V, rtol=0, atol=1e-6)
    assert "on 2 local Dask workers" in window.state.status.outcome[1]
