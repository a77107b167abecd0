"""A lost Dask worker loses nothing (issue 20 item 3): `fit DATASET`, `eval` and
`eval-joints` on a LocalCluster of one worker process (with its nanny), whose process the
test kills with SIGKILL as soon as the first result arrives; the run completes and its
results equal an uninterrupted run's, bit for bit. And `eval` resumes: a cancelled run
keeps its finished units and the same call computes only the rest, to the same report.
Everything is tiny (3 subjects x 1 frame x 60 points, one LM iteration) to keep CI fast."""
import os
import signal

import numpy as np
import pytest

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.cluster import Cluster
from handstudio.engine.evaluate.protocol import EvalOptions
from handstudio.engine.jobs.evaluation import UNITS, evaluate

POINTS = 60
EVAL = EvalOptions(points=POINTS, iterations=1, repeats=1, init="rigid", pcg_iterations=4)


@pytest.fixture(scope="module")
def client():
    with Cluster(None, 1, processes=True) as c:
        yield c


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset
    out = tmp_path_factory.mktemp("lost") / "ds"
    generate_dataset(out, 3, 1, kind="3d", n_points=POINTS, seed=5)
    return out


class KillOnFirst:
    """A progress callback that SIGKILLs the worker process at the first finished task
    (the test's own doing, at a point it chooses; the nanny starts a new worker)."""

    def __init__(self, client):
        self.client, self.killed = client, []

    def __call__(self, step, total, info):
        if not self.killed and info.get("status", "done") != "resumed" \
                and info.get("stage") != "resumed":
            for pid in self.client.run(os.getpid).values():
                os.kill(pid, signal.SIGKILL)
            self.killed.append((step, total))

    def after(self):
        assert self.killed, "no worker was killed"
        step, total = self.killed[0]
        assert step < total             # the kill came with work left to do
        self.client.wait_for_workers(1, timeout=120)


def test_a_dataset_fit_survives_a_killed_worker(dataset, client, tmp_path):
    from handstudio.engine.jobs.dataset_fit import fit_dataset
    from handstudio.engine.fit.result import load_result

    plain = fit_dataset(dataset, tmp_path / "plain", schedule="quick", points=POINTS,
                        scheduler=client)
    kill = KillOnFirst(client)
    hit = fit_dataset(dataset, tmp_path / "hit", schedule="quick", points=POINTS,
                      scheduler=client, progress=kill)
    kill.after()
    assert plain["done"] == hit["done"] == 3 and hit["failed"] == 0
    for n in ("subject-000", "subject-001", "subject-002"):
        a, b = load_result(tmp_path / "plain" / f"{n}.npz"), load_result(tmp_path / "hit" / f"{n}.npz")
        assert np.array_equal(a.thetas, b.thetas) and np.array_equal(a.beta, b.beta)
        assert np.array_equal(a.distances[0], b.distances[0])


@pytest.fixture(scope="module")
def plain_eval(dataset, client):
    return evaluate(dataset, components=(1,), train_fraction=0.6, seed=1, options=EVAL,
                    scheduler=client)


def _same_evaluation(a, b):
    assert sorted(a.errors_mm) == sorted(b.errors_mm)
    for k in a.errors_mm:
        assert np.array_equal(a.errors_mm[k], b.errors_mm[k]), k
    assert np.array_equal(a.betas, b.betas)
    for part in ("ours", "baseline"):
        for K, stats in a.report[part].items():
            for name, v in stats.items():
                if not name.endswith("seconds"):
                    assert b.report[part][K][name] == v, (part, K, name)


def test_an_evaluation_survives_a_killed_worker(dataset, client, plain_eval):
    kill = KillOnFirst(client)
    hit = evaluate(dataset, components=(1,), train_fraction=0.6, seed=1, options=EVAL,
                   scheduler=client, progress=kill)
    kill.after()
    _same_evaluation(plain_eval, hit)


def test_an_interrupted_evaluation_continues_where_it_stopped(dataset, client, plain_eval,
                                                              tmp_path):
    out = tmp_path / "report"
    units = out / UNITS
    seen = []
    with pytest.raises(Cancelled):          # cancelled once two of the 11 units are kept
        evaluate(dataset, components=(1,), train_fraction=0.6, seed=1, options=EVAL,
                 scheduler=client, out=out, progress=lambda i, n, info: seen.append(i),
                 cancel=lambda: len(seen) >= 2)
    kept = {p.name: p.stat().st_mtime_ns for p in units.glob("*.npz")}
    assert len(kept) == 2
    told, seen = [], []
    again = evaluate(dataset, components=(1,), train_fraction=0.6, seed=1, options=EVAL,
                     scheduler=client, out=out, notice=told.append,
                     progress=lambda i, n, info: seen.append(info))
    _same_evaluation(plain_eval, again)
    assert any("resuming" in t for t in told)
    assert seen[0]["stage"] == "resumed"
    assert {p.name: p.stat().st_mtime_ns for p in units.glob("*.npz") if p.name in kept} == kept
    # a finished folder: read back, no cluster needed, the same numbers
    once_more = evaluate(dataset, components=(1,), train_fraction=0.6, seed=1, options=EVAL,
                         scheduler="tcp://127.0.0.1:1", out=out)
    _same_evaluation(plain_eval, once_more)


def test_units_of_other_settings_are_refused(dataset, client, tmp_path):
    from handstudio.engine.core.errors import HandStudioError

    out = tmp_path / "report"
    seen = []
    with pytest.raises(Cancelled):          # cancelled once a unit is kept
        evaluate(dataset, components=(1,), seed=1, options=EVAL, scheduler=client, out=out,
                 progress=lambda i, n, info: seen.append(i), cancel=lambda: bool(seen))
    with pytest.raises(HandStudioError, match="units: the finished work of the evaluation "
                                              "with other settings"):
        evaluate(dataset, components=(1,), seed=2, options=EVAL, scheduler=client, out=out)


def test_a_joint_evaluation_survives_a_killed_worker(client, tmp_path):
    from handstudio.engine.data.synth import make_subject, render_depth, sample_pose
    from handstudio.engine.evaluate.joints import JointEvalOptions
    from handstudio.engine.jobs.joint_evaluation import evaluate_joints
    from handstudio.engine.model.hand_joints import hand_joints
    from handstudio.engine.formats.datasets import msra, open_dataset
    from handstudio.engine.model.template import load_template

    t = load_template()
    _, model = make_subject(t, 3, 0, "man")
    depths, joints = [], []
    for f in range(3):
        th = sample_pose(model, np.random.default_rng([4, f]), gesture="open")
        depths.append(render_depth(model, th, msra.CAMERA).depth)
        joints.append(hand_joints(model, th))
    msra.write_msra(tmp_path / "P1" / "TIP", depths, np.stack(joints))
    seqs = open_dataset(tmp_path / "P1")
    opts = JointEvalOptions(points=POINTS, schedule="quick", chunk=1)
    plain = evaluate_joints(seqs, t, opts, scheduler=client)
    kill = KillOnFirst(client)
    hit = evaluate_joints(seqs, t, opts, scheduler=client, progress=kill, out=tmp_path / "r")
    kill.after()
    assert np.array_equal(plain.errors_mm, hit.errors_mm, equal_nan=True)
    assert np.array_equal(plain.predicted, hit.predicted)
    assert len(list((tmp_path / "r" / UNITS).glob("*.npz"))) == 3
