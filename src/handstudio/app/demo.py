"""Synthetic demonstration data for the app's tests (NOT a learned model).

`demo_basis_model` turns the template (K = 1) into a K = 3 model whose extra components are
smooth made-up offsets, so the basis view (Fig. 7) and the shape scatter (Fig. 6) have
something to show before a model has been trained:
    V_2, L_2 : stretch along the hand's length (wrist -> middle fingertip), 10% per unit
    V_3, L_3 : widening across the palm that fades towards the fingertips
Every point p (control vertex or joint) moves by the same function of its rest position, so
the skeleton stays consistent with the surface. The model's meta says "synthetic demo".

`demo_dataset` writes a small synthetic dataset (engine.data.synth.generate_dataset, 3-D clouds).
The pictures in the docs come from `handstudio screenshot` (app.commands.screenshot) on real
fits, not from these.
"""
from __future__ import annotations

import numpy as np


def _length_axis(model):
    L1 = model.L[0]
    names = list(model.bone_names)
    tip = next((i for i, n in enumerate(names) if "middle" in n and ("tip" in n or "distal" in n)),
               int(np.argmax(np.linalg.norm(L1 - L1[0], axis=1))))
    e = L1[tip] - L1[0]
    return L1[0], e / np.linalg.norm(e), float(np.linalg.norm(L1[tip] - L1[0]))


def demo_basis_model(model=None):
    """A K = 3 model: the template's V_1, L_1 plus two smooth synthetic components."""
    if model is None:
        from handstudio.engine.model.template import load_template

        model = load_template()
    origin, e, length = _length_axis(model)

    def stretch(p):
        s = (p - origin) @ e                               # (n,) along the hand
        return 0.1 * s[:, None] * e[None, :]

    def widen(p):
        rel = p - origin
        s = rel @ e
        across = rel - s[:, None] * e[None, :]
        fade = np.clip(1.0 - s / length, 0.0, 1.0)[:, None]
        return 0.08 * across * fade

    V1, L1 = model.V[0], model.L[0]
    V = np.stack([V1, stretch(V1), widen(V1)])
    L = np.stack([L1, stretch(L1), widen(L1)])
    meta = dict(model.meta)
    meta.update({"name": "synthetic demo basis (not learned)",
                 "beta_std": [0.05, 1.0, 1.0]})
    return model.with_basis(V, L, meta=meta)


def demo_dataset(folder, n_subjects: int = 3, n_frames: int = 2, n_points: int = 400,
                 seed: int = 0, groups=None) -> dict:
    """Write a small synthetic 3-D dataset to `folder`; returns the generator's summary."""
    from handstudio.engine.data.synth import generate_dataset

    return generate_dataset(folder, n_subjects, n_frames, kind="3d", n_points=n_points,
                            seed=seed, groups=groups)
