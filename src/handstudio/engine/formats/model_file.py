"""The model file (.npz, kind "handstudio-model", format_version 1): its row of the format
table.

Its reader and writer are engine.model.hand_model.load_model and save_model: the model
layer reads its own files (the shipped template and model, engine.model.template and
engine.model.store), and engine.formats sits above it, so the functions stay there and
the row that names them is here. An .npz is told apart from the other HandStudio .npz
files (fit results, pose sequences, checkpoints) and from point clouds by its kind tag
(engine.core.npz.kind_tag).
"""
from __future__ import annotations

from handstudio.engine.core.npz import kind_tag
from handstudio.engine.formats.table import Format, register
from handstudio.engine.model.hand_model import load_model, save_model

KIND = "handstudio-model"


def _write(path, model) -> None:
    save_model(model, path)


register(Format("model", "model", "HandStudio model", (".npz",), read=load_model, write=_write,
                detect=lambda p: kind_tag(p) == KIND))
