"""The result of fitting a subject, and its file (what `handstudio fit --out` writes).

A FitResult is self-contained: the model it was fitted with, the data points of every frame
(with normals), the fitted shape beta and per-frame poses theta, the initial poses and how
they were set, every point's surface correspondence u = (face, bary) and residual, and the
report (errors, iterations, timing). The app opens it to inspect a batch fit; the exporters
turn it into glTF / OBJ / PLY / JSON.

File: .npz of plain arrays (loaded with allow_pickle=False), kind "handstudio-fit",
format_version 1; the model's arrays are stored under a "model." prefix (same fields as a
model file), the report as a JSON string. Its row of the format table (engine.formats.
table): kind "result", told from other .npz files by its kind tag.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.guard import parse_json
from handstudio.engine.core.npz import check_kind, kind_tag, open_npz, write_npz_atomic
from handstudio.engine.formats.table import Format, register
from handstudio.engine.model.hand_model import (HandModel, model_arrays, model_from_arrays,
                                                read_model_arrays)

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
    """Read and validate a fit result; a bad file raises HandStudioError naming it.

    Read through engine.core.guard (RESULT_LIMITS): only a result's own members are read,
    each header checked (dtype, shape against the frame offsets) before its data; every
    array must be finite and agree with the others and with the model."""
    path = Path(path)
    with guard.memory_guard(path):
        with open_npz(path, guard.RESULT_LIMITS, "fit result") as z:
            version = check_kind(z, KIND, path)
            if version != FORMAT_VERSION:
                raise HandStudioError(f"{path}: fit result version {version} is not supported")
            model = model_from_arrays(read_model_arrays(z, path, "model."), path)
            return _result_from_archive(z, model, path)


def _result_from_archive(z, model, path) -> FitResult:
    D, K, T = model.n_dofs, model.K, len(model.faces)
    for k in ("beta", "thetas", "init_thetas", "frame_offsets", "points", "normals",
              "has_normals", "faces", "barys", "distances"):
        if k not in z:
            raise HandStudioError(f"{path}: fit result is incomplete (no {k!r})")
    offs = z.array("frame_offsets", 64 << 20, (None,), "iu", "frame offsets").astype(np.int64)
    F = len(offs) - 1
    if F < 1 or offs[0] != 0 or np.any(np.diff(offs) < 0):
        raise HandStudioError(f"{path}: fit result frame offsets are invalid")
    N = int(offs[-1])

    def get(k, shape, kinds="fiu", finite=True):
        try:
            a = z.array(k, None, shape, kinds, f"result {k}")
        except HandStudioError as exc:
            if ", expected (" not in str(exc):
                raise
            detail = str(exc).split(": ", 1)[-1]
            raise HandStudioError(f"{path}: fit result arrays do not agree in size ({detail})") from None
        if finite and a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise HandStudioError(f"{path}: result {k} contains NaN or infinite values")
        return a

    beta = get("beta", (K,)).astype(float)
    thetas = get("thetas", (F, D)).astype(float)
    init = get("init_thetas", (F, D)).astype(float)
    pts = get("points", (N, 3)).astype(float)
    nrm = get("normals", (N, 3)).astype(float)
    hn = get("has_normals", (F,), "biu").astype(bool)
    faces = get("faces", (N,), "iu").astype(np.int64)
    barys = get("barys", (N, 2)).astype(float)
    dist = get("distances", (N,)).astype(float)
    if N and (faces.min() < 0 or faces.max() >= T):
        raise HandStudioError(f"{path}: correspondences name faces outside the model")
    if N and (barys.min() < -1e-6 or (barys.sum(axis=1) > 1 + 1e-6).any()):
        raise HandStudioError(f"{path}: correspondence barycentric coordinates are outside their triangle")
    sources = ()
    if "sources" in z:
        sa = z.array("sources", 64 << 20, (None,), "U", "result sources")
        sources = tuple(str(x) for x in sa)
        if len(sources) != F:
            raise HandStudioError(f"{path}: result sources name {len(sources)} frames, the result has {F}")
    method = z.string("init_method", 64 << 10, "init_method") if "init_method" in z else ""
    report = {}
    if "report_json" in z:
        report = parse_json(z.string("report_json", 64 << 20, "report"), path, "report",
                            constants=True)
        if not isinstance(report, dict):
            raise HandStudioError(f"{path}: the result's report must be a JSON object")
    sl = [slice(offs[i], offs[i + 1]) for i in range(F)]
    return FitResult(
        model=model, beta=beta, thetas=thetas, init_thetas=init, init_method=method,
        points=[pts[s] for s in sl], normals=[nrm[s] if hn[i] else None for i, s in enumerate(sl)],
        faces=[faces[s] for s in sl], barys=[barys[s] for s in sl],
        distances=[dist[s] for s in sl], sources=sources, report=report)


register(Format("result", "result", "HandStudio fit result", (".npz",), read=load_result,
                write=lambda path, res: save_result(res, path),
                detect=lambda p: kind_tag(p) == KIND))
