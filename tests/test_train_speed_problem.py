"""The scipy side of benchmarks.train_speed solves the same problem as ours: its analytic
sparse Jacobian matches finite differences of its residuals, its residuals are ours (the
trainer's l2 energy), and the memory-lean row stacking equals scipy's vstack."""
import importlib
import os

import numpy as np
import pytest
import scipy.sparse as sp

import numba

# numba and the BLAS load here, with the session's thread settings
import handstudio.engine.learn.trainer  # noqa: F401

# benchmarks._common sets NUMBA/OMP/OPENBLAS/MKL_NUM_THREADS to 1 when imported (a benchmark
# process runs on one core); imported here for the scipy problem only, it must not leave the
# rest of the test session, and the processes it starts, single-threaded: the variables are
# put back as they were right after the import. (Other tests may change them later: Dask's
# nanny sets OMP/OPENBLAS/MKL_NUM_THREADS=1 in its parent when it starts a worker process;
# the check below compares the moments just before and after this import.)
THREAD_VARS = ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _threads() -> dict:
    numba.core.config.reload_config()        # what numba does before each compilation
    return {**{k: os.environ.get(k) for k in THREAD_VARS}, "numba": numba.config.NUMBA_NUM_THREADS}


def _import_benchmark(name: str):
    before = {k: os.environ.get(k) for k in THREAD_VARS}
    try:
        return importlib.import_module(name)
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


BEFORE_IMPORT = _threads()
_bench = _import_benchmark("benchmarks.train_speed")
AFTER_IMPORT = _threads()
ScipyProblem, build, stack_rows = _bench.ScipyProblem, _bench.build, _bench.stack_rows


def test_importing_the_benchmark_leaves_the_sessions_thread_settings():
    assert AFTER_IMPORT == BEFORE_IMPORT


@pytest.fixture(scope="module")
def problem():
    tr, st = build(2, 2, 40, 2, seed=3)     # two subjects: per-subject prior weights
    return tr, st, ScipyProblem(tr, st)


def test_residuals_are_the_trainers_energy(problem):
    tr, st, prob = problem
    E = tr.energy(st, "l2")[0]
    assert prob.energy(prob.x0()) == pytest.approx(E, rel=1e-9)


def test_jacobian_matches_finite_differences(problem):
    tr, st, prob = problem
    x0 = prob.x0()
    J = prob.jacobian(x0).tocsc()
    lay = prob.lay
    rng = np.random.default_rng(0)
    # columns of every kind: pose, shape, model V and L, and the correspondences u
    groups = {"theta": np.arange(0, lay.nth),
              "beta": lay.nth + np.arange(lay.nb),
              "V": lay.o_model + np.arange(lay.nV),
              "L": lay.o_model + lay.nV + np.arange(lay.nL),
              "u": lay.n + np.arange(prob.n_u)}
    for name, cols in groups.items():
        # columns the residuals actually depend on (the model has untouched vertices)
        live = [c for c in cols if J[:, c].nnz > 0]
        dead = [c for c in cols if J[:, c].nnz == 0]
        assert live, name
        for c in rng.choice(dead, size=min(3, len(dead)), replace=False) if dead else []:
            xp = x0.copy()
            xp[c] += 1e-4
            # a column the analytic Jacobian leaves empty must not move any residual
            assert np.abs(prob.residuals(xp) - prob.residuals(x0)).max() < 1e-12, (name, c)
        for c in rng.choice(live, size=min(6, len(live)), replace=False):
            h = 1e-6
            xp, xm = x0.copy(), x0.copy()
            xp[c] += h
            xm[c] -= h
            fd = (prob.residuals(xp) - prob.residuals(xm)) / (2 * h)
            an = J[:, c].toarray().ravel()
            scale = max(np.abs(fd).max(), 1e-8)
            assert np.abs(fd - an).max() <= 1e-4 * scale + 1e-9, (name, c)


def test_stack_rows_equals_vstack():
    rng = np.random.default_rng(1)
    blocks = [sp.random(r, 50, density=0.2, format="csr", random_state=rng) for r in (3, 0, 7, 5)]
    # one block with unsorted column indices within its rows (as sums of blocks can be)
    b = blocks[2].copy()
    for i in range(b.shape[0]):
        lo, hi = b.indptr[i], b.indptr[i + 1]
        b.indices[lo:hi] = b.indices[lo:hi][::-1].copy()
        b.data[lo:hi] = b.data[lo:hi][::-1].copy()
    b.has_sorted_indices = False
    blocks[2] = b
    want = sp.vstack(blocks).tocsr()
    got = stack_rows(list(blocks))
    assert got.shape == want.shape
    assert (got != want).nnz == 0
    np.testing.assert_array_equal(got.indptr, want.indptr)


def test_lean_scipy_takes_the_same_first_iteration(problem):
    """The operator form (used where the sparse form does not fit in memory) is the same
    computation: the same trials and the same energy after one trf iteration."""
    from benchmarks.train_speed import time_scipy
    tr, st, prob = problem
    a = time_scipy(prob, 2, 600.0, lean=False)
    b = time_scipy(prob, 2, 600.0, lean=True)
    # stopped right after the third Jacobian: two whole iterations timed
    assert a["njev"] == b["njev"] == 3 and a["accepted"] == 2
    assert len(a["intervals"]) == 2 and not a["stopped_itself"]
    assert a["intervals"][0]["trials"] == b["intervals"][0]["trials"] >= 1
    assert sum(iv["trials"] for iv in a["intervals"]) == a["trials"]
    # the energy where trf relinearised after its first iteration (in the second one,
    # x_scale="jac" updates its scale and the lean form keeps the first)
    assert b["E_at_jac"][1] == pytest.approx(a["E_at_jac"][1], rel=1e-9)
    assert a["E_at_jac"][0] == pytest.approx(a["E0"], rel=1e-12)
    assert a["E_at_jac"][1] < a["E0"]
    assert b["lsmr_products"] > 0 and a["lsmr_products"] is None


def test_lsmr_cap_limits_the_products(problem):
    from benchmarks.train_speed import time_scipy
    tr, st, prob = problem
    r = time_scipy(prob, 1, 600.0, lean=True, lsmr_maxiter=3)
    # per lsmr call at most 3 iterations (+ the start's one J^T product), one call per
    # iteration, and the gradient's J^T f per Jacobian
    assert 1 <= r["lsmr_products"] <= (3 + 1 + 1) * r["njev"]


def test_scipy_child_plumbing(tmp_path):
    """The paper-scale child process as the parent runs it (at a tiny scale)."""
    import json
    import subprocess
    import sys
    cp = subprocess.run([sys.executable, "-m", "benchmarks.train_speed", "--child-scipy",
                         "1x2x40", "--paper-iterations", "1", "--threads", "1",
                         "--lean-scipy", "--lsmr-maxiter", "5"],
                        capture_output=True, text=True, timeout=300)
    assert cp.returncode == 0, cp.stderr[-2000:]
    r = json.loads(cp.stdout.strip().splitlines()[-1])
    assert r["lean"] and r["lsmr_maxiter"] == 5 and r["njev"] == 2
    assert r["s_per_iter"] > 0 and r["peak_rss_mib"] > 0
