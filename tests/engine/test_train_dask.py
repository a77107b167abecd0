"""Training on Dask (engine.learn.distributed) on a LocalCluster of 2 worker processes: the
threaded trainer's energies to 1e-6 relative, checkpoints and resume, a worker killed
mid-run; the subject blocks and the reduced vector's slices."""
import os
import signal
from dataclasses import replace

import numpy as np
import pytest

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.cluster import Cluster
from handstudio.engine.data import synth
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.schedules import Stage
from handstudio.engine.fit.subject import default_options
from handstudio.engine.learn.distributed import DaskTrainer, block_parts, block_sum, shard_ranges
from handstudio.engine.learn.trainer import TrainOptions, Trainer
from handstudio.engine.learn.training import train_model
from handstudio.engine.model.template import load_template

SCHED = (Stage(1, 2, "cauchy", ("theta", "beta")),
         Stage(1, 3, "gm", ("theta", "beta", "model")),
         Stage(1, 3, "gm", ("theta", "beta", "model", "skin")))


@pytest.fixture(scope="module")
def template():
    return load_template()


@pytest.fixture(scope="module")
def data(template):
    """3 subjects x 2 frames x 150 full 3D samples, with their poses."""
    rng = np.random.default_rng(7)
    subjects, thetas = [], []
    for s in range(3):
        frames, th = [], []
        for f in range(2):
            t = synth.sample_pose(template, rng, gesture=("relaxed", "point", "pinch")[f])
            d = synth.sample_3d(template, t, 150, rng)
            frames.append(Frame(d["points"], d["normals"]))
            th.append(t)
        subjects.append(frames)
        thetas.append(np.array(th))
    return subjects, thetas


@pytest.fixture(scope="module")
def options(template):
    return TrainOptions(K=3, fit=replace(default_options(template), schedule=SCHED),
                        schedule=SCHED, pcg_iterations=10, threads=1)


@pytest.fixture(scope="module")
def client():
    with Cluster(None, 2, processes=True) as c:
        yield c


@pytest.fixture(scope="module")
def threaded(template, data, options):
    subjects, thetas = data
    return train_model(template, subjects, options, init=thetas)


def _energies(state):
    return np.array([h["energy"] for h in state.history])


def test_blocks_are_contiguous_and_balanced():
    counts = [[100] * 3, [100] * 3, [50] * 2, [400], [100] * 3]
    r = shard_ranges(counts, 2)
    assert r[0][0] == 0 and r[-1][1] == 5 and all(a[1] == b[0] for a, b in zip(r, r[1:]))
    assert r == [(0, 3), (3, 5)]                     # 700 and 700 points
    assert shard_ranges(counts, 9) == [(s, s + 1) for s in range(5)]
    assert shard_ranges([[10]], 4) == [(0, 1)]


def test_dask_training_reaches_the_threaded_energy(template, data, options, client, threaded):
    subjects, thetas = data
    m1, st1 = threaded
    m2, st2 = train_model(template, subjects, options, init=thetas, scheduler=client)
    e1, e2 = _energies(st1), _energies(st2)
    assert len(e2) == len(e1) == 3 and e1[-1] < e1[0]
    assert np.all(np.abs(e2 - e1) <= 1e-6 * e1)
    assert np.abs(m2.V - m1.V).max() <= 1e-6 * np.abs(m1.V).max()
    assert np.abs(m2.weights - m1.weights).max() <= 1e-6
    assert m2.meta["dask"]["shards"] == 2 and m2.meta["dask"]["recoveries"] == 0
    # the correspondences came back from the workers for the result
    assert all(np.array_equal(a, b) for fa, fb in zip(st1.faces, st2.faces) for a, b in zip(fa, fb))
    # per PCG iteration only the blocks' pose and shape slices and the model part move
    # (the mean over the stage with the model free and the one with the skin weights too)
    tr = Trainer(template, subjects, options)

    def moved(lay):         # p's slices out, H p's back: each block's poses and shapes once,
        return 2 * 8 * (lay.nth + lay.nb + 2 * (lay.n - lay.o_model))   # the model per block

    per_iter = m2.meta["dask"]["bytes_per_pcg_iteration"]
    assert moved(tr.layout(model=True)) < per_iter < moved(tr.layout(model=True, skin=True))


def test_reduced_vector_slices_round_trip(template, data, options, client):
    subjects, thetas = data
    tr = DaskTrainer(template, subjects, options, client=client)
    try:
        lay = tr.layout(model=True, skin=True)
        v = np.random.default_rng(0).normal(size=lay.n)
        parts = block_parts(lay, tr.ranges, v)
        assert len(parts) == 2 and sum(len(p) for p in parts) == lay.o_model + 2 * (lay.n - lay.o_model)
        # the model part is summed over blocks: two copies of it come back doubled
        back = block_sum(lay, tr.ranges, parts)
        assert np.array_equal(back[:lay.o_model], v[:lay.o_model])
        assert np.allclose(back[lay.o_model:], 2 * v[lay.o_model:])
    finally:
        tr.close()


def test_dask_training_resumes_from_its_checkpoint(template, data, options, client, threaded,
                                                   tmp_path):
    subjects, thetas = data
    ck = tmp_path / "ck.npz"
    seen = {"n": 0}

    def progress(step, total, info):
        seen["n"] += 1

    with pytest.raises(Cancelled):
        train_model(template, subjects, options, init=thetas, checkpoint_path=ck,
                    scheduler=client, progress=progress, cancel=lambda: seen["n"] >= 2)
    assert ck.is_file()
    told = []
    m, st = train_model(template, subjects, options, init=thetas, checkpoint_path=ck,
                        scheduler=client, notice=told.append)
    assert m.meta["resumed"] is True and len(told) == 1
    e1 = _energies(threaded[1])
    assert np.all(np.abs(_energies(st) - e1) <= 1e-6 * e1)
    # a checkpoint with every LocalOpt done: nothing to run, the result as before
    again, st2 = train_model(template, subjects, options, init=thetas, checkpoint_path=ck,
                             scheduler=client)
    assert again.meta["energy"] == pytest.approx(m.meta["energy"], rel=1e-12)
    assert np.array_equal(again.V, m.V)


def test_a_killed_worker_does_not_lose_the_run(template, data, options, client, threaded):
    subjects, thetas = data
    pids = client.run(os.getpid)
    killed = []

    def progress(step, total, info):
        if not killed and "model free" in info["stage"]:
            addr, pid = sorted(pids.items())[0]
            os.kill(pid, signal.SIGKILL)
            killed.append(addr)

    m, st = train_model(template, subjects, options, init=thetas, scheduler=client,
                        progress=progress)
    assert killed and m.meta["dask"]["recoveries"] >= 1
    e1 = _energies(threaded[1])
    assert np.all(np.abs(_energies(st) - e1) <= 1e-6 * e1)
    client.wait_for_workers(2, timeout=120)      # the nanny restarts it (for later tests)


def test_command_line_trains_on_a_scheduler(client, tmp_path, capsys):
    from handstudio.app import cli
    from handstudio.engine.data.synth import generate_dataset
    from handstudio.engine.model.hand_model import load_model

    ds = tmp_path / "ds"
    generate_dataset(ds, 2, 1, kind="3d", n_points=100, seed=2)
    out = tmp_path / "m.npz"
    args = ["train", str(ds), "-K", "2", "--points", "80", "--iterations", "2", "--repeats", "1",
            "--fixed-skin", "--out", str(out), "--quiet"]
    assert cli.main(args + ["--scheduler", client.scheduler.address]) == 0
    cap = capsys.readouterr()
    assert "on Dask: 2 blocks of subjects" in cap.out
    m = load_model(out)
    assert m.meta["dask"]["shards"] == 2 and m.K == 2
    assert cli.main(args + ["--workers", "2", "--scheduler", "tcp://x:1"]) == 2
    assert "either --workers" in capsys.readouterr().err
