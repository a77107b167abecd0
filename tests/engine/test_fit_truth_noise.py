"""Ground-truth scores of a fit on noisy 2.5D synthetic frames (handstudio synth --kind 2.5d
--noise MM): the surface score measures the fitted surface against the true hand surface,
not against the flying pixels off the hand (face -1) or the noisy depths."""
from __future__ import annotations

import numpy as np

from handstudio.engine.fit.result import FitResult
from handstudio.engine.data.ground_truth import score_result
from handstudio.engine.model.hand_model import load_model


def test_surface_score_of_the_true_state_is_zero_on_noisy_frames(tmp_path):
    from handstudio.engine.data.synth import generate_dataset

    out = tmp_path / "ds"
    generate_dataset(out, 1, 1, kind="2.5d", noise_mm=2.0, seed=3, write_true_models=True)
    sub = out / "subject-000"
    true = load_model(sub / "true_model.npz")
    with np.load(sub / "truth" / "000000.npz") as z:
        theta, face = z["theta"], z["face"]
    assert (face < 0).any()                       # flying pixels between hand and wall
    res = FitResult(model=true, beta=true.default_beta(), thetas=theta[None],
                    init_thetas=theta[None], init_method="user", points=[np.zeros((0, 3))],
                    normals=[None], faces=[np.zeros(0, int)], barys=[np.zeros((0, 2))],
                    distances=[np.zeros(0)], sources=(str(sub / "recording" / "000000.npy"),))
    gt = score_result(res)
    assert gt is not None and gt["frames_scored"] == 1
    # the fitted surface is the true one: only the level-3 limit mesh's chords remain
    assert gt["surface_rmse_mm"] < 0.2, gt
    assert gt["mesh_rmse_mm"] < 1e-6 and gt["joint_mae_deg"] < 1e-9
