"""Fit > Train model on dataset: engine.learn.trainer.train_model over the dataset panel's subjects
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

    assert window.open_folder(tiny_dataset)
    assert len(window.session.subjects) == 3
    window.train_options_override = tiny_options(load_template())
    window.train_checkpoint_override = tmp_path / "ck.npz"
    seen = []
    assert window.start_training(K=2)
    window.train_worker.progress.connect(lambda d: seen.append(d))
    assert window.progress_bar.isVisible() and window.status_cancel.isVisible()
    assert not window.act_train.isEnabled() and not window.start_fit()
    qtbot.waitUntil(lambda: window.train_worker is None, timeout=120000)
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
    assert not window.progress_bar.isVisible() and window.act_train.isEnabled()
    assert "Trained K=2" in window.statusBar().currentMessage()


def test_cancel_training_keeps_the_model(window, qtbot, tiny_dataset, tmp_path, warnings):
    from handstudio.engine.model.template import load_template

    assert window.open_folder(tiny_dataset)
    before = window.model
    window.train_options_override = tiny_options(load_template(), iterations=40)
    window.train_checkpoint_override = tmp_path / "ck.npz"
    assert window.start_training(K=2)
    qtbot.waitUntil(lambda: window.train_worker is None or window.train_progress_count >= 1,
                    timeout=60000)
    window.status_cancel.click()
    qtbot.waitUntil(lambda: window.train_worker is None, timeout=60000)
    assert not warnings, warnings
    assert window.model is before
    assert "cancelled" in window.statusBar().currentMessage()
    assert (tmp_path / "ck.npz").exists()          # the checkpoint to resume from
