"""The result of fitting a subject, and its file (what `handstudio fit --out` writes).

A FitResult is self-contained: the model it was fitted with, the data points of every frame
(with normals), the fitted shape beta and per-frame poses theta, the initial poses and how
they were set, every point's surface correspondence u = (face, bary) and residual, and the
report (errors, iterations, timing). The app opens it to inspect a batch fit; the exporters
turn it into glTF / OBJ / PLY / JSON.

File: .npz of plain arrays (loaded with allow_pickle=False), kind "handstudio-fit",
format_version 1; the model's arrays are stored under a "model." prefix (same fields as a
model file), the report as a JSON string.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.model.hand_model import (HandModel, kind_problem, model_arrays,
                                                model_from_arrays, npz_problem, write_npz_atomic)

KIND = "handstudio-fit"
FORMAT_VERSION = 1


@dataclass(frozen=True, eq=False)
class FitResult:
    """Everything a fit produced. Per-frame lists hold arrays of that frame's points."""

    model: HandModel
    beta: np.ndarray                 # (K,)
    thetas: np.ndarray               # (F, D)
    init_thetas: np.ndarray          # (F, D)
    init_method: str                 # "auto", "file:<name>", "user"
    points: list                     # F x (N_f, 3)
    normals: list                    # F x (N_f, 3) or None
    faces: list                      # F x (N_f,) int
    barys: list                      # F x (N_f, 2)
    distances: list                  # F x (N_f,) metres
    sources: tuple = ()              # F names of the frames' files
    report: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(self.points)


def error_stats(distances) -> dict:
    """rmse/mae (mm) and the fractions of points within 2, 5, 10 mm."""
    d = np.concatenate([np.asarray(x, float).ravel() for x in distances]) * 1000.0
    if d.size == 0:
        return {"rmse_mm": float("nan"), "mae_mm": float("nan"), "n_points": 0}
    return {"rmse_mm": float(np.sqrt(np.mean(d ** 2))), "mae_mm": float(np.mean(np.abs(d))),
            "median_mm": float(np.median(d)),
            "within_2mm": float(np.mean(d <= 2)), "within_5mm": float(np.mean(d <= 5)),
            "within_10mm": float(np.mean(d <= 10)), "n_points": int(d.size)}


def _cat(arrs, width, dtype=float):
    if not arrs:
        return np.zeros((0,) + width, dtype)
    return np.concatenate([np.asarray(a, dtype).reshape((-1,) + width) for a in arrs])


def save_result(res: FitResult, path) -> None:
    """Write atomically (temp file, fsync, rename)."""
    offs = np.cumsum([0] + [len(p) for p in res.points]).astype(np.int64)
    has_n = np.array([n is not None for n in res.normals])
    normals = [n if n is not None else np.zeros((len(p), 3)) for n, p in zip(res.normals, res.points)]
    arrays = {
        "kind": np.array(KIND), "format_version": np.array(FORMAT_VERSION, np.int64),
        "beta": np.asarray(res.beta, float), "thetas": np.asarray(res.thetas, float),
        "init_thetas": np.asarray(res.init_thetas, float), "init_method": np.array(res.init_method),
        "frame_offsets": offs, "points": _cat(res.points, (3,)), "normals": _cat(normals, (3,)),
        "has_normals": has_n, "faces": _cat(res.faces, (), np.int64), "barys": _cat(res.barys, (2,)),
        "distances": _cat(res.distances, ()),
        "sources": np.array(list(res.sources) or [""] * res.n_frames, dtype="U512"),
        "report_json": np.array(json.dumps(res.report, sort_keys=True, default=float)),
    }
    arrays.update(model_arrays(res.model, "model."))
    write_npz_atomic(path, arrays)


def load_result(path) -> FitResult:
    """Read and validate a fit result; a bad file raises HandStudioError naming it."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise HandStudioError(f"{path}: no such file") from None
    except Exception as exc:
        raise HandStudioError(f"{path}: not a readable fit result ({npz_problem(path, exc)})") from None
    problem = kind_problem(d, KIND)
    if problem is not None:
        raise HandStudioError(f"{path}: {problem}")
    if int(d.get("format_version", -1)) != FORMAT_VERSION:
        raise HandStudioError(f"{path}: fit result version {d.get('format_version')} is not supported")
    try:
        model = model_from_arrays(d, path, "model.")
        offs = d["frame_offsets"].astype(np.int64)
        F = len(offs) - 1
        thetas = d["thetas"].astype(float)
        total = int(offs[-1]) if F >= 0 else 0
        ok = (F >= 1 and np.all(np.diff(offs) >= 0) and offs[0] == 0
              and thetas.shape == (F, model.n_dofs) and d["points"].shape == (total, 3)
              and d["faces"].shape == (total,) and d["barys"].shape == (total, 2)
              and d["beta"].shape == (model.K,))
        if not ok:
            raise HandStudioError(f"{path}: fit result arrays do not agree in size")
        if total and (d["faces"].min() < 0 or d["faces"].max() >= len(model.faces)):
            raise HandStudioError(f"{path}: correspondences name faces outside the model")
        sl = [slice(offs[i], offs[i + 1]) for i in range(F)]
        hn = d["has_normals"].astype(bool)
        res = FitResult(
            model=model, beta=d["beta"].astype(float), thetas=thetas,
            init_thetas=d["init_thetas"].astype(float), init_method=str(d["init_method"]),
            points=[d["points"][s] for s in sl],
            normals=[d["normals"][s] if hn[i] else None for i, s in enumerate(sl)],
            faces=[d["faces"][s].astype(np.int64) for s in sl],
            barys=[d["barys"][s].astype(float) for s in sl],
            distances=[d["distances"][s].astype(float) for s in sl],
            sources=tuple(str(s) for s in d["sources"]),
            report=json.loads(str(d["report_json"])))
    except HandStudioError:
        raise
    except (KeyError, ValueError, TypeError) as exc:
        raise HandStudioError(f"{path}: fit result is incomplete or malformed ({exc})") from None
    for name in ("beta", "thetas"):
        if not np.all(np.isfinite(getattr(res, name))):
            raise HandStudioError(f"{path}: {name} contains NaN or infinite values")
    return res
