"""Every named schedule, in one place: the fits' (personalisation with the model fixed) and
the training's (Algorithm 1 of the paper, the whole model free).

A schedule is data: a tuple of `Stage`s, each `repeats` x {NonLinear(iterations);
DiscreteUpdate()} with one robust kernel and a set of free parameter groups (the paper's
Algorithm 1 has exactly this shape, docs/method.md 4.5). The command line, the window, the
evaluation, the benchmarks and docs/method.md all name schedules from this table.

Fit schedules (engine.fit.personalize.Personalizer, model fixed):

  name       stages                                         used by
  fast       LocalOpt(3) x NL(5) Cauchy; LocalOpt(2) x NL(5) GM   `handstudio fit`, `eval`, the API
  quick      LocalOpt(1) x NL(10) Cauchy                    the window's "Quick"
  standard   LocalOpt(2) x NL(15) Cauchy; LocalOpt(2) x NL(15) GM the window's default
  paper      LocalOpt(4) x NL(25) Cauchy; LocalOpt(4) x NL(25) GM Algorithm 1's test-time part

The command line defaults to "fast" (DEFAULT_FIT) and the window to "standard"
(WINDOW_FIT): in the window a person watches one subject converge and has time for twice
the iterations; in batch work (`fit`, `eval`) "fast" reaches the same errors within 0.05 mm
on the benchmark frames (benchmarks.fit_speed) in an eighth of the paper's iterations.

Training schedules (engine.learn.trainer, Algorithm 1): "paper" is ALGORITHM_1 as printed
(4 x 25 per stage); `algorithm1(repeats, iterations)` is the one shortened form used by
`handstudio train --repeats/--iterations`, `handstudio eval` and the window's "small"
training (1 x 8).
"""
from __future__ import annotations

from dataclasses import dataclass

from handstudio.engine.core.errors import HandStudioError


@dataclass(frozen=True)
class Stage:
    """One step of the schedule: `repeats` x {NonLinear(iterations); DiscreteUpdate()}.

    kernel: robust kernel for this stage ("cauchy", "gm", "l2"); free: which parameter
    groups move ("theta", "beta"; in training also "model", "skin"); mu0: initial LM
    damping of each NonLinear (relative to the diagonal; None: FitOptions.mu0).
    """

    repeats: int = 4
    iterations: int = 25
    kernel: str = "cauchy"
    free: tuple = ("theta", "beta")
    mu0: float | None = None


# Initial damping of the personalisation schedules' stages. Their starts are rough (a
# discrete update after a pose the user set or the automatic initialisation found): the
# Gauss-Newton step overshoots, a strongly damped first step is accepted and takes most of
# the decrease (benchmarks.fit_solvers: 0.152 -> 0.059 in one iteration, where 1e-3 needs
# two linearisations and four trials to get there). Other stages (the tracker's warm-started
# per-frame steps) use FitOptions.mu0 (1e-2): with 0.1 the tracker's six iterations per
# frame lag behind the hand and lose it.
FIT_MU0 = 0.1
# Algorithm 1's test-time part as printed: LocalOpt(4) x NonLinear(25), Cauchy then GM
PAPER_SCHEDULE = (Stage(4, 25, "cauchy", mu0=FIT_MU0), Stage(4, 25, "gm", mu0=FIT_MU0))
# The same shape with short non-linear stages (see the module docstring)
FAST_SCHEDULE = (Stage(3, 5, "cauchy", mu0=FIT_MU0), Stage(2, 5, "gm", mu0=FIT_MU0))

FIT_SCHEDULES = {
    "fast": FAST_SCHEDULE,
    "quick": (Stage(1, 10, "cauchy"),),
    "standard": (Stage(2, 15, "cauchy"), Stage(2, 15, "gm")),
    "paper": PAPER_SCHEDULE,
}
FIT_LABELS = {
    "fast": "Fast (3 x 5 Cauchy, 2 x 5 GM; the command line's)",
    "quick": "Quick (1 x 10 iterations)",
    "standard": "Standard (2 stages x 2 x 15)",
    "paper": "Paper (Algorithm 1: 2 stages x 4 x 25)",
}
DEFAULT_FIT = "fast"        # `handstudio fit`, `handstudio eval`, engine.fit.subject
WINDOW_FIT = "standard"     # the window's Fit dock (module docstring: why they differ)

# Algorithm 1 (docs/method.md 4.5): shape and pose first, then the model, then the skin weights
ALGORITHM_1 = (Stage(4, 25, "cauchy", ("theta", "beta")), Stage(4, 25, "gm", ("theta", "beta")),
               Stage(4, 25, "gm", ("theta", "beta", "model")),
               Stage(4, 25, "gm", ("theta", "beta", "model", "skin")))
TRAIN_SCHEDULES = {"small": (1, 8), "standard": (4, 25)}   # name -> (repeats, iterations)


def fit_schedule(name: str) -> tuple:
    """The fit schedule called `name` (FIT_SCHEDULES); HandStudioError if there is none."""
    try:
        return FIT_SCHEDULES[name]
    except KeyError:
        raise HandStudioError(f"unknown fit schedule {name!r} (choose one of "
                              f"{', '.join(FIT_SCHEDULES)})") from None


def algorithm1(repeats: int = 4, iterations: int = 25, fixed_skin: bool = False) -> tuple:
    """Algorithm 1 with every stage as LocalOpt(repeats) x NonLinear(iterations) (4, 25: as
    printed); fixed_skin drops the skin weights from the last stage's free groups."""
    return tuple(Stage(int(repeats), int(iterations), s.kernel,
                       tuple(g for g in s.free if not (fixed_skin and g == "skin")))
                 for s in ALGORITHM_1)


def train_schedule(name: str) -> tuple:
    """The training schedule called `name` (TRAIN_SCHEDULES: "small", "standard")."""
    if name not in TRAIN_SCHEDULES:
        raise HandStudioError(f"unknown training schedule {name!r} (choose one of "
                              f"{', '.join(TRAIN_SCHEDULES)})")
    return algorithm1(*TRAIN_SCHEDULES[name])
