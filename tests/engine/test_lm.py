"""engine.solve.lm: the one Levenberg-Marquardt loop on small problems (a curve fit whose
optimum scipy confirms, problems that never decrease or never give a finite step), its
cancellation, progress reports, the damping update and floor."""
import numpy as np
import pytest
from scipy.optimize import least_squares

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.solve.lm import (DAMPING_FLOOR, MU_MAX, MU_MIN, LMProblem, LMStage,
                                        levenberg_marquardt, marquardt_damping, nielsen)

T = np.linspace(0.0, 2.0, 25)
Y = 2.5 * np.exp(-1.3 * T) + 0.3 + 0.01 * np.sin(7 * T)       # nearly y = a e^(b t) + c


def _resid(x):
    return x[0] * np.exp(x[1] * T) + x[2] - Y


def _jac(x):
    e = np.exp(x[1] * T)
    return np.stack([e, x[0] * T * e, np.ones_like(T)], axis=1)


class Curve(LMProblem):
    """min |r(x)|^2, the states plain arrays (the loop must not change them)."""

    def __init__(self):
        self.linearised = 0

    def energy(self, x):
        r = _resid(x)
        return float(r @ r)

    def linearise(self, x):
        self.linearised += 1
        J, r = _jac(x), _resid(x)
        return J.T @ J, J.T @ r

    def solve(self, system, mu):
        H, g = system
        step = -np.linalg.solve(H + np.diag(marquardt_damping(np.diag(H), mu)), g)
        return step, -(2 * g @ step + step @ H @ step)

    def apply(self, x, step):
        return x + step

    def report(self, x):
        return {"x": x.copy()}


def test_converges_to_the_least_squares_optimum():
    x0 = np.array([1.0, -0.2, 0.0])
    seen = []
    prob = Curve()
    res = levenberg_marquardt(prob, x0, LMStage(100, mu0=1e-2, tol=1e-12),
                              progress=lambda i, n, info: seen.append((i, n, info)))
    ref = least_squares(_resid, x0, jac=_jac, xtol=1e-14, ftol=1e-14, gtol=1e-14)
    assert np.allclose(res.state, ref.x, rtol=1e-6)
    assert res.energy == pytest.approx(2 * ref.cost, rel=1e-9)
    assert res.reason.startswith("converged") and res.iterations < 100
    assert np.array_equal(x0, [1.0, -0.2, 0.0])                  # the start is not changed
    # a report per accepted step: its iteration, the stage's budget, a falling energy
    its = [i for i, _, _ in seen]
    assert its == sorted(set(its)) and all(n == 100 for _, n, _ in seen)
    energies = [info["energy"] for _, _, info in seen]
    assert all(b < a for a, b in zip(energies, energies[1:]))
    assert np.array_equal(seen[-1][2]["x"], res.state) and seen[-1][2]["iteration"] == its[-1]
    # one linearisation per accepted step (and the first): rejected steps reuse it
    assert prob.linearised == len(seen) + (0 if res.reason == "converged" else 1)


def test_iterations_bound_the_trials():
    res = levenberg_marquardt(Curve(), np.array([1.0, -0.2, 0.0]), LMStage(3, mu0=1.0, tol=0.0))
    assert res.iterations == 3 and res.reason == "iterations"
    none = levenberg_marquardt(Curve(), np.array([1.0, -0.2, 0.0]), LMStage(0))
    assert none.iterations == 0 and none.reason == "iterations"
    assert none.energy == pytest.approx(Curve().energy(np.array([1.0, -0.2, 0.0])))


def test_cancel_raises_with_the_newest_accepted_state():
    seen = []

    def progress(i, n, info):
        seen.append(info)

    with pytest.raises(Cancelled) as exc:
        levenberg_marquardt(Curve(), np.array([1.0, -0.2, 0.0]), LMStage(100, tol=0.0),
                            cancel=lambda: len(seen) >= 2, progress=progress)
    assert len(seen) == 2
    assert np.array_equal(exc.value.state, seen[-1]["x"])
    assert exc.value.iterations >= 2


class Uphill(Curve):
    """Every step raises the energy: the damping grows until it gives up."""

    def apply(self, x, step):
        return x - 10 * step


class NoStep(Curve):
    def solve(self, system, mu):
        return None


def test_a_problem_without_descent_stops_when_the_damping_is_spent():
    x0 = np.array([1.0, -0.2, 0.0])
    res = levenberg_marquardt(Uphill(), x0, LMStage(1000))
    assert res.reason == "converged (no further decrease)" and res.mu > MU_MAX
    assert np.array_equal(res.state, x0) and res.iterations < 20
    res = levenberg_marquardt(NoStep(), x0, LMStage(1000))
    assert res.reason == "diverged (non-finite step)" and np.array_equal(res.state, x0)


class Nan(Curve):
    def energy(self, x):
        return float("nan")


def test_a_non_finite_start_is_an_error():
    with pytest.raises(HandStudioError, match="non-finite energy"):
        levenberg_marquardt(Nan(), np.zeros(3), LMStage(5))


class Stationary(Curve):
    def linearise(self, x):
        return None


class StopsAtOnce(Curve):
    def accept(self, state, trial):
        return trial, True


def test_the_problem_may_say_it_is_done():
    res = levenberg_marquardt(Stationary(), np.array([1.0, -0.2, 0.0]), LMStage(10))
    assert res.reason == "converged" and res.iterations == 0
    res = levenberg_marquardt(StopsAtOnce(), np.array([1.0, -0.2, 0.0]), LMStage(10, tol=0.0))
    assert res.reason == "converged" and res.iterations == 1


def test_nielsen_update_and_marquardt_floor():
    assert nielsen(1.0, 1.0) == pytest.approx(1 / 3)           # a perfect model: a third
    assert nielsen(1.0, 0.5) == pytest.approx(1.0)             # half the predicted: kept
    assert nielsen(1.0, 1e-6) == pytest.approx(2.0, rel=1e-4)  # barely a decrease: doubled
    assert nielsen(1e-12, 1.0) == MU_MIN
    d = np.array([4.0, 1e-9, 0.0, 2.0])
    damp = marquardt_damping(d, 0.5)
    assert damp == pytest.approx(0.5 * np.array([4.0, DAMPING_FLOOR * 4, DAMPING_FLOOR * 4, 2.0])
                                 + 1e-12)
    assert marquardt_damping(d, 0.5, scale=100.0)[1] == pytest.approx(0.5 * DAMPING_FLOOR * 100)


def test_max_rejections_ends_the_loop_after_that_many_rejected_trials_in_a_row():
    # planted defect seen failing: the rejection counter not reset by an accepted step
    x0 = np.array([1.0, -0.2, 0.0])
    res = levenberg_marquardt(Uphill(), x0, LMStage(1000, max_rejections=3))
    assert res.reason == "converged (no further decrease)" and res.iterations == 3
    assert np.array_equal(res.state, x0)

    class Bumpy(Curve):
        """Every other trial is rejected (a worse point), the others are plain steps."""

        def __init__(self):
            super().__init__()
            self.trials = 0

        def apply(self, x, step):
            self.trials += 1
            return x + step if self.trials % 2 == 0 else x - 10 * step

    res = levenberg_marquardt(Bumpy(), x0, LMStage(8, tol=0.0, max_rejections=2))
    assert res.iterations == 8 and res.reason == "iterations"   # never two in a row
