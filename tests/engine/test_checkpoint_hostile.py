"""Damaged training checkpoints (issue 20 items 8 and 14): a checkpoint of the run's
fingerprint whose history is truncated, whose arrays are missing, of the wrong size or not
finite, or whose stage is not one of the schedule's, is one line naming the file; nothing
trains on from it and no model is written."""
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.npz import write_npz_atomic
from handstudio.engine.data import synth
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.trainer import (Trainer, TrainOptions, fingerprint, load_checkpoint,
                                             save_checkpoint)
from handstudio.engine.learn.training import train_model
from handstudio.engine.model.template import load_template

SCHED = (Stage(1, 1, "cauchy", ("theta", "beta")), Stage(1, 1, "gm", ("theta", "beta", "model")))


@pytest.fixture(scope="module")
def run():
    t = load_template()
    rng = np.random.default_rng(3)
    subjects = []
    for _ in range(2):
        d = synth.sample_3d(t, synth.sample_pose(t, rng, gesture="relaxed"), 80, rng)
        subjects.append([Frame(d["points"], d["normals"])])
    opts = TrainOptions(K=2, fit=replace(default_options(t), schedule=SCHED), schedule=SCHED,
                        pcg_iterations=3, threads=1)
    state = Trainer(t, subjects, opts).initial_state("rigid")
    return t, subjects, opts, state


def _damaged(path, state, fp, **change):
    save_checkpoint(state, path, fp)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in change.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    write_npz_atomic(path, arrays)


@pytest.mark.parametrize("change, cause", [
    ({"history_json": np.array('[{"name": "x", "ener')}, "training history is not valid JSON"),
    ({"betas": None}, "no betas"),
    ({"n_subjects": np.array(1e9)}, "n_subjects has dtype float64"),
    ({"n_subjects": np.array(1_000_000_000)}, "n_subjects is 1000000000"),
    ({"n_subjects": np.array(1)}, "the run has 2"),
    ({"stage": np.array(-5)}, "stage is -5"),
    ({"stage": np.array(10 ** 12)}, "the schedule has 2 LocalOpts"),
    ({"V": np.full((2, 1159, 3), np.nan)}, "V holds NaN"),
    ({"thetas_1": np.zeros((1, 3))}, "thetas_1 has shape (1, 3)"),
    ({"faces_0": np.full(80, 10 ** 6)}, "name faces outside the model"),
    ({"counts_0": np.array([79])}, "other point counts"),
])
def test_a_damaged_checkpoint_is_one_line_naming_it(run, tmp_path, change, cause):
    t, subjects, opts, state = run
    ck = tmp_path / "ck.npz"
    _damaged(ck, state, fingerprint(subjects, opts), **change)
    with pytest.raises(HandStudioError) as e:
        train_model(t, subjects, opts, init="rigid", checkpoint_path=ck)
    msg = str(e.value)
    assert msg.startswith(f"{ck}: ") and "\n" not in msg and cause in msg, msg


def test_the_checkpoint_of_another_run_is_not_read(run, tmp_path):
    t, subjects, opts, state = run
    ck = tmp_path / "ck.npz"
    _damaged(ck, state, "another run", stage=np.array(10 ** 12))
    assert load_checkpoint(ck, fingerprint(subjects, opts)) is None     # not this run's
    good = tmp_path / "good.npz"
    save_checkpoint(state, good, "fp")
    back = load_checkpoint(good, "fp", {"subjects": 2, "K": 2, "localopts": 2, "dofs": t.n_dofs})
    assert back.stage == 0 and np.array_equal(back.V, state.V)
