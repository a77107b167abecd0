"""Robust kernels of docs/method.md section 5, as functions of the squared error s = e^2.

Cauchy:        rho(s) = sigma^2 log(1 + s / sigma^2)
Geman-McClure: rho(s) = sigma^2 s / (s + sigma^2)

The paper writes Geman-McClure as e^2 / (e^2 + sigma^2); we multiply it by sigma^2 so that
both kernels behave as rho(s) ~ s for small errors and the balance between the data term
and the priors does not jump when the schedule switches kernels (a constant factor does not
move the minimiser of the data term on its own). "l2" is the plain square.

The solver uses them by iteratively reweighted least squares: a residual r with weight
rho'(|r|^2) gives exactly the gradient of sum rho(|r|^2).
"""
from __future__ import annotations

import numpy as np

KERNELS = ("l2", "cauchy", "gm")


def rho(s: np.ndarray, kind: str, sigma: float) -> np.ndarray:
    """Kernel value for squared errors s (any shape)."""
    s = np.asarray(s, float)
    if kind == "l2":
        return s.copy()
    c = sigma * sigma
    if kind == "cauchy":
        return c * np.log1p(s / c)
    if kind == "gm":
        return c * s / (s + c)
    raise ValueError(f"unknown robust kernel {kind!r}; choose from {KERNELS}")


def rho_prime(s: np.ndarray, kind: str, sigma: float) -> np.ndarray:
    """d rho / d s (the IRLS weight), same shape as s."""
    s = np.asarray(s, float)
    if kind == "l2":
        return np.ones_like(s)
    c = sigma * sigma
    if kind == "cauchy":
        return 1.0 / (1.0 + s / c)
    if kind == "gm":
        return c * c / (s + c) ** 2
    raise ValueError(f"unknown robust kernel {kind!r}; choose from {KERNELS}")
