"""One Levenberg-Marquardt loop for every least-squares problem of the engine (docs/method.md
4.2, NonLinear(N) of Algorithm 1).

    result = levenberg_marquardt(problem, state, LMStage(iterations=25, mu0=0.1, tol=1e-6),
                                 cancel=token, progress=callback)

The loop knows nothing of hands: a problem (an `LMProblem`) says what its state is and how
to linearise, solve and step it, and the loop does the rest the same way for all of them:

    linearise(state) -> system      the linearisation at `state` (None: `state` is
                                    stationary, nothing left to do)
    solve(system, mu) -> (step, predicted) | None
                                    the step of the system damped by mu (the problem
                                    chooses how: Marquardt's mu * max(diag, floor), see
                                    `marquardt_damping`, or Levenberg's mu * scale * I) and the
                                    decrease of the energy its linear model predicts,
                                    -(2 g.step + step^T H step); None: no finite step
    apply(state, step) -> trial     the state moved by `step` (a new object)
    energy(state) -> float          E at `state`
    accept(state, trial) -> (state, stop)
                                    the accepted trial, after any exact update the problem
                                    makes then (the training's ARAP rotations), and whether
                                    the problem itself says it has converged (default:
                                    (trial, False))
    report(state) -> dict           what a progress callback hears besides the iteration
                                    and the energy (default: nothing)

At the start the loop linearises first (when it has iterations to do) and asks the energy
after, so a problem whose linearisation yields the energy (personalisation's) gets both in
one pass. A state may keep what was evaluated at it (its energy, its terms): the loop never
changes a state, it only passes them on.

Each iteration (one trial step): the token `cancel` is checked (`Cancelled` carries the
newest accepted state and the iterations done), the step is solved and applied and its
energy taken; a decrease is accepted and the damping follows Nielsen's update of the gain
ratio rho = (E - E_trial) / predicted (`nielsen`), else the damping grows by nu (2, 4, 8,
... times) and the same linearisation is solved again. A step that is not finite counts
as a rejected trial. The loop ends after `stage.iterations` trials, when an accepted step
lowers E by less than `stage.tol` relative (or `accept` says stop: "converged"), after
`stage.max_rejections` rejected trials in a row when it is set ("converged (no further
decrease)": the model of the last linearisation no longer predicts the energy), or when the
damping passes MU_MAX ("converged (no further decrease)"; after a step that was not finite
"diverged (non-finite step)").

progress(iteration, stage.iterations, info) is called after every accepted step with info =
{"iteration", "energy"} and the problem's report.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.errors import HandStudioError

# Marquardt damping of a block of unknowns: mu * max(h_ii, DAMPING_FLOOR * max_j h_jj), a
# Levenberg floor so that an unknown the data barely see (a hidden finger's joint) does not
# take a huge step from a tiny gradient
DAMPING_FLOOR = 1e-4
MU_MIN = 1e-9     # Nielsen's update never takes mu below this
MU_MAX = 1e8      # mu above this after a rejected step: no step lowers E any more


@dataclass(frozen=True)
class LMStage:
    """One NonLinear(N): at most `iterations` trial steps from the damping mu0 (relative to
    the curvature for Marquardt damping); an accepted step that lowers E by less than `tol`
    (relative) ends it; with `max_rejections`, that many rejected trials in a row end it
    too (None: only MU_MAX does)."""

    iterations: int
    mu0: float = 1e-2
    tol: float = 1e-6
    max_rejections: int | None = None


@dataclass(frozen=True, eq=False)
class LMResult:
    """Outcome of `levenberg_marquardt`: the newest accepted state, its energy, the trial
    steps taken, why it stopped ("iterations", "converged", "converged (no further
    decrease)", "diverged (non-finite step)") and the damping at the end."""

    state: object
    energy: float
    iterations: int
    reason: str
    mu: float


class LMProblem:
    """The problem protocol of `levenberg_marquardt` (module docstring); subclass it and
    give linearise, solve, apply and energy. One problem object describes one solve (its
    data, its settings); the states it passes through the loop hold the unknowns."""

    def linearise(self, state):
        raise NotImplementedError

    def solve(self, system, mu: float):
        raise NotImplementedError

    def apply(self, state, step):
        raise NotImplementedError

    def energy(self, state) -> float:
        raise NotImplementedError

    def accept(self, state, trial) -> tuple:
        return trial, False

    def report(self, state) -> dict:
        return {}


def marquardt_damping(diag: np.ndarray, mu: float, scale: float | None = None,
                      floor: float = DAMPING_FLOOR) -> np.ndarray:
    """The damping added to a block's curvature diagonal (n,): mu * max(diag_i, floor *
    scale) + 1e-12, scale = max(diag) unless given (the largest curvature the floor is
    relative to)."""
    s = float(diag.max()) if scale is None else float(scale)
    return mu * np.maximum(diag, floor * max(s, 1e-30)) + 1e-12


def nielsen(mu: float, gain: float) -> float:
    """Nielsen's damping update after an accepted step of gain ratio `gain` (actual over
    predicted decrease): mu * max(1/3, 1 - (2 rho - 1)^3), rho = min(gain, 1), never below
    MU_MIN."""
    return max(mu * max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), MU_MIN)


def levenberg_marquardt(problem: LMProblem, state, stage: LMStage, cancel=None,
                        progress=None) -> LMResult:
    """Up to stage.iterations Levenberg-Marquardt trial steps of `problem` from `state`
    (module docstring). Raises HandStudioError when the starting energy is not finite and
    Cancelled(state=newest accepted state, iterations=trials done) when `cancel` fires."""
    n_iter = int(stage.iterations)
    stale = object()                 # "the system is not built for this state yet"
    system = problem.linearise(state) if n_iter > 0 else stale
    E = float(problem.energy(state))
    if not math.isfinite(E):
        raise HandStudioError("the starting state has a non-finite energy")
    mu, nu = float(stage.mu0), 2.0
    it = 0
    rejected = 0                     # rejected trials in a row
    max_rej = stage.max_rejections
    reason = "iterations"
    while it < n_iter:
        if is_cancelled(cancel):
            raise Cancelled(state=state, iterations=it)
        if system is stale:
            system = problem.linearise(state)
        if system is None:
            reason = "converged"
            break
        out = problem.solve(system, mu)
        it += 1
        if out is None:
            mu *= nu
            nu *= 2.0
            if mu > MU_MAX:
                reason = "diverged (non-finite step)"
                break
            continue
        step, predicted = out
        trial = problem.apply(state, step)
        Et = float(problem.energy(trial))
        if Et < E and math.isfinite(Et):
            rejected = 0
            gain = (E - Et) / max(predicted, 1e-300)
            rel = (E - Et) / max(E, 1e-300)
            # the old linearisation and step go before the next linearisation is built
            system = step = out = stale
            state, stop = problem.accept(state, trial)
            trial = None
            E = float(problem.energy(state))
            mu = nielsen(mu, gain)
            nu = 2.0
            if progress is not None:
                progress(it, n_iter, {"iteration": it, "energy": E, **problem.report(state)})
            if stop or rel < stage.tol:
                reason = "converged"
                break
        else:
            trial = None
            mu *= nu
            nu *= 2.0
            rejected += 1
            if mu > MU_MAX or (max_rej is not None and rejected >= max_rej):
                reason = "converged (no further decrease)"
                break
    return LMResult(state, E, it, reason, mu)
