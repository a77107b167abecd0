"""Which model a command uses when none is named (a named one: hand_model.load_model)."""
from __future__ import annotations

from importlib import resources

from handstudio.engine.model.hand_model import HandModel, load_model
from handstudio.engine.model.template import load_template, mirror_model

SHIPPED_MODEL = "model_synthetic.npz"


def shipped_model_path():
    """Path of the pre-trained model in src/handstudio/resources/, or None if this install has none."""
    p = resources.files("handstudio.resources") / SHIPPED_MODEL
    return p if p.is_file() else None


def default_model(side: str = "right") -> HandModel:
    """The shipped trained model if there is one, else the template alone (K = 1)."""
    p = shipped_model_path()
    if p is None:
        return load_template(side)
    m = load_model(p)
    if side != m.side:
        m = mirror_model(m)
    return m
