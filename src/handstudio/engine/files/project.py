"""HandStudio project files (.hsproj): the whole state of a session, UI-free.

A project holds the model (embedded, or a reference to a model file), dataset references,
and per subject: its frames (references to files, or embedded point clouds), initial and
current/fitted poses, the shape beta, and the subject's FitResult if it was fitted; plus
the fit settings (a JSON dict) and free metadata.

File: a zip archive (docs/project-format.md) with one JSON manifest `project.json` (kind
"handstudio-project", `schema_version`) and numeric arrays as .npy members, loaded with
np.load(allow_pickle=False). Member names are checked (no absolute names, no "..", no
backslashes, no duplicates) and sizes are capped (zip bombs) before anything is read;
a file that fails any check raises HandStudioError naming the file and the reason, and
loading never writes anything. Paths are stored relative to the project's folder where
possible (and absolute as a fallback); in memory they are absolute.

Saving is atomic (temp file in the same folder, fsync, os.replace): a crash mid-save
leaves the last good file. Autosave: `autosave_path(p)` is a hidden sibling
".NAME.autosave" in the same folder (so relative paths resolve the same); `find_autosave`
returns it when it is newer than the project (or the project is gone), `recover_project`
loads it. Its row of the format table (engine.formats.table): kind "project".
"""
from __future__ import annotations

import io
import json
import math
import os
import re
import time
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write, atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.camera import Camera
from handstudio.engine.data.frame import Frame
from handstudio.engine.data.inputs import load_frame
from handstudio.engine.files.export_source import ExportSource, source_from_result
from handstudio.engine.fit.result import FitResult
from handstudio.engine.formats.table import Format, register
from handstudio.engine.model.hand_model import ARRAY_FIELDS, HandModel, load_model, validate_model

__all__ = [
    "SCHEMA_VERSION", "KIND", "SUFFIX", "MANIFEST", "FrameEntry", "SubjectEntry", "Project",
    "save_project", "load_project", "file_kind", "project_from_result", "project_model", "subject_frames",
    "project_subject_source", "autosave_path", "save_autosave", "find_autosave",
    "recover_project", "discard_autosave", "atomic_write", "atomic_write_bytes",
]

SCHEMA_VERSION = 1
KIND = "handstudio-project"
SUFFIX = ".hsproj"
MANIFEST = "project.json"

# Limits against hostile or broken archives (bytes after decompression).
MAX_MEMBERS = guard.PROJECT_LIMITS.max_members
MAX_MANIFEST_BYTES = 64 << 20
MAX_MEMBER_BYTES = guard.PROJECT_LIMITS.max_member
MAX_TOTAL_BYTES = guard.PROJECT_LIMITS.max_total

_SAFE_NAME = re.compile(r"[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*")
_ARRAY_KINDS = "biufU"


# ---------------------------------------------------------------------------------------
# data
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FrameEntry:
    """One frame of a subject: a file reference (`path`, absolute in memory) or an
    embedded engine.data.frame.Frame (`frame`). Exactly one of the two is set."""

    path: str | None = None
    frame: Frame | None = None

    def __post_init__(self):
        if (self.path is None) == (self.frame is None):
            raise HandStudioError("a project frame is either a file reference or an embedded frame")
        if self.path is not None:
            object.__setattr__(self, "path", str(self.path))

    @property
    def label(self) -> str:
        return self.path if self.path is not None else (self.frame.source or "embedded frame")


@dataclass(frozen=True, eq=False)
class SubjectEntry:
    """A subject: frames, poses (F, D) (initial and current/fitted), shape beta (K,),
    the fit result if fitted, a group label and free metadata (JSON)."""

    name: str
    frames: tuple = ()
    group: str = ""
    init_thetas: np.ndarray | None = None
    thetas: np.ndarray | None = None
    beta: np.ndarray | None = None
    result: FitResult | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "frames", tuple(self.frames))
        for k in ("init_thetas", "thetas", "beta"):
            v = getattr(self, k)
            if v is not None:
                object.__setattr__(self, k, np.asarray(v, float))


@dataclass(frozen=True, eq=False)
class Project:
    """The model (embedded `model` or `model_path`), dataset folders, subjects, fit
    settings (a JSON dict, e.g. FitOptions fields) and metadata."""

    model: HandModel | None = None
    model_path: str | None = None
    datasets: tuple = ()
    subjects: tuple = ()
    settings: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "datasets", tuple(str(d) for d in self.datasets))
        object.__setattr__(self, "subjects", tuple(self.subjects))
        if self.model_path is not None:
            object.__setattr__(self, "model_path", str(self.model_path))

    def subject(self, name: str) -> SubjectEntry:
        for s in self.subjects:
            if s.name == name:
                return s
        raise HandStudioError(f"project has no subject {name!r} "
                              f"(subjects: {', '.join(s.name for s in self.subjects) or 'none'})")


def project_from_result(result: FitResult, name: str = "subject") -> Project:
    """A project holding one fitted subject (frames embedded from the result's points)."""
    frames = tuple(
        FrameEntry(frame=Frame(points=p, normals=n, source=result.sources[i] if i < len(result.sources) else ""))
        for i, (p, n) in enumerate(zip(result.points, result.normals)))
    sub = SubjectEntry(name=name, frames=frames, init_thetas=result.init_thetas,
                       thetas=result.thetas, beta=result.beta, result=result)
    return Project(model=result.model, subjects=(sub,))


# ---------------------------------------------------------------------------------------
# saving
# ---------------------------------------------------------------------------------------
def _npy_bytes(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def _put(zf: zipfile.ZipFile, name: str, data: bytes) -> None:
    """Write one member (the single place bytes go into the archive)."""
    zf.writestr(name, data, compress_type=zipfile.ZIP_DEFLATED, compresslevel=1)


def _ref(p, base: Path) -> dict:
    ab = os.path.abspath(str(p))
    try:
        rel = Path(os.path.relpath(ab, base)).as_posix()
    except ValueError:          # another drive (Windows)
        rel = None
    return {"relative": rel, "absolute": Path(ab).as_posix()}


class _Writer:
    def __init__(self, zf):
        self.zf = zf

    def array(self, name: str, a) -> str:
        _put(self.zf, name, _npy_bytes(a))
        return name

    def model(self, prefix: str, m: HandModel) -> dict:
        for k in ARRAY_FIELDS:
            self.array(f"{prefix}{k}.npy", getattr(m, k))
        return {"arrays": prefix, "bone_names": list(m.bone_names),
                "dof_names": list(m.dof_names), "side": m.side, "meta": m.meta}

    def result(self, prefix: str, r: FitResult, shared_model: HandModel | None) -> dict:
        offs = np.cumsum([0] + [len(p) for p in r.points]).astype(np.int64)
        cat = lambda xs, w, dt=float: (np.concatenate([np.asarray(x, dt).reshape((-1,) + w) for x in xs])
                                       if xs else np.zeros((0,) + w, dt))
        normals = [n if n is not None else np.zeros((len(p), 3)) for n, p in zip(r.normals, r.points)]
        arrays = {"beta": r.beta, "thetas": r.thetas, "init_thetas": r.init_thetas,
                  "frame_offsets": offs, "points": cat(r.points, (3,)), "normals": cat(normals, (3,)),
                  "has_normals": np.array([n is not None for n in r.normals], bool),
                  "faces": cat(r.faces, (), np.int64), "barys": cat(r.barys, (2,)),
                  "distances": cat(r.distances, ())}
        for k, v in arrays.items():
            self.array(f"{prefix}{k}.npy", v)
        doc = {"arrays": prefix, "init_method": r.init_method, "sources": list(r.sources),
               "report": r.report}
        if shared_model is not None and _models_equal(r.model, shared_model):
            doc["model"] = "project"
        else:
            doc["model"] = self.model(prefix + "model/", r.model)
        return doc


def _models_equal(a: HandModel, b: HandModel) -> bool:
    if a is b:
        return True
    return (all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ARRAY_FIELDS)
            and a.bone_names == b.bone_names and a.dof_names == b.dof_names
            and a.side == b.side and a.meta == b.meta)


def _manifest_and_members(project: Project, base: Path, zf) -> dict:
    w = _Writer(zf)
    doc = {"kind": KIND, "schema_version": SCHEMA_VERSION,
           "saved_by": "HandStudio", "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
           "meta": project.meta, "settings": project.settings,
           "datasets": [_ref(d, base) for d in project.datasets], "subjects": []}
    if project.model is not None:
        doc["model"] = {"embedded": w.model("model/", project.model)}
    elif project.model_path is not None:
        doc["model"] = {"path": _ref(project.model_path, base)}
    else:
        doc["model"] = None
    for i, s in enumerate(project.subjects):
        pre = f"subjects/{i}/"
        sd = {"name": s.name, "group": s.group, "meta": s.meta, "frames": []}
        for j, fe in enumerate(s.frames):
            if fe.path is not None:
                sd["frames"].append({"path": _ref(fe.path, base)})
                continue
            fr = fe.frame
            fp = f"{pre}frames/{j}/"
            fd = {"embedded": fp, "source": fr.source, "timestamp": fr.timestamp,
                  "camera": None if fr.camera is None else fr.camera.to_dict(),
                  "normals": fr.normals is not None, "pixels": fr.pixels is not None}
            w.array(fp + "points.npy", fr.points)
            if fr.normals is not None:
                w.array(fp + "normals.npy", fr.normals)
            if fr.pixels is not None:
                w.array(fp + "pixels.npy", fr.pixels)
            sd["frames"].append(fd)
        for k in ("init_thetas", "thetas", "beta"):
            v = getattr(s, k)
            sd[k] = None if v is None else w.array(f"{pre}{k}.npy", v)
        sd["result"] = None if s.result is None else w.result(pre + "result/", s.result, project.model)
        doc["subjects"].append(sd)
    return doc


def save_project(path, project: Project, *, base=None) -> Path:
    """Write `project` to `path` atomically (temp file beside it, fsync, os.replace).

    base: the folder references are made relative to (default: the project's folder).
    Any failure leaves an existing file at `path` untouched.
    """
    path = Path(path)
    base = Path(os.path.abspath(base if base is not None else (path.parent if str(path.parent) else ".")))
    _check_project(project, str(path))

    def write(fh):
        with zipfile.ZipFile(fh, "w", allowZip64=True) as zf:
            doc = _manifest_and_members(project, base, zf)
            text = json.dumps(doc, indent=1, sort_keys=True, default=_json_default)
            _put(zf, MANIFEST, text.encode("utf-8"))

    return atomic_write(path, write)


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (Path, tuple)):
        return str(x) if isinstance(x, Path) else list(x)
    raise TypeError(f"{type(x).__name__} is not JSON data")


def _check_project(p: Project, where: str) -> None:
    """Consistency checks shared by save and load."""
    names = [s.name for s in p.subjects]
    if len(set(names)) != len(names):
        raise HandStudioError(f"{where}: subject names must be unique, got {names}")
    D = p.model.n_dofs if p.model is not None else None
    K = p.model.K if p.model is not None else None
    for s in p.subjects:
        if not isinstance(s.name, str) or not s.name:
            raise HandStudioError(f"{where}: a subject has no name")
        for fe in s.frames:
            if not isinstance(fe, FrameEntry):
                raise HandStudioError(f"{where}: subject {s.name!r}: frames must be FrameEntry")
        for k in ("init_thetas", "thetas"):
            v = getattr(s, k)
            if v is None:
                continue
            if v.ndim != 2 or (D is not None and v.shape[1] != D) \
                    or (s.frames and v.shape[0] != len(s.frames)):
                raise HandStudioError(
                    f"{where}: subject {s.name!r}: {k} has shape {v.shape}, expected "
                    f"({len(s.frames) or 'F'}, {D or 'D'})")
            if not np.all(np.isfinite(v)):
                raise HandStudioError(f"{where}: subject {s.name!r}: {k} has NaN or infinite values")
        if s.beta is not None:
            if s.beta.ndim != 1 or (K is not None and s.beta.shape[0] != K) \
                    or not np.all(np.isfinite(s.beta)):
                raise HandStudioError(f"{where}: subject {s.name!r}: beta must be {K or 'K'} finite numbers")
        if s.result is not None and not isinstance(s.result, FitResult):
            raise HandStudioError(f"{where}: subject {s.name!r}: result must be a FitResult")


# ---------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------
class _Reader:
    """The archive through engine.core.guard.NpzArchive (PROJECT_LIMITS): names, methods,
    declared sizes and the inflation ratio checked on open; each .npy member's header
    (dtype, shape) checked before its data is read."""

    def __init__(self, z, where: str):
        self.z, self.where = z, where
        self.infos = z.infos

    def raw(self, name: str, limit: int | None = None) -> bytes:
        return self.z.raw(name, limit)

    def array(self, name, shape=None, kinds=_ARRAY_KINDS, what=None, finite=True) -> np.ndarray:
        if not isinstance(name, str):
            raise HandStudioError(f"{self.where}: {what or 'an array'} reference is not a member name")
        if name not in self.infos:
            raise HandStudioError(f"{self.where}: member {name!r} is missing from the archive")
        try:
            a = self.z.array(name, MAX_MEMBER_BYTES, shape, kinds, what)
        except HandStudioError as exc:
            if "pickled" in str(exc) or "not a readable NumPy" in str(exc):
                raise HandStudioError(f"{self.where}: member {name!r} is not a numeric .npy "
                                      "array (HandStudio reads plain numbers only)") from None
            raise
        if a.dtype.kind == "f" and (np.any(np.isnan(a)) or (finite and not np.all(np.isfinite(a)))):
            raise HandStudioError(f"{self.where}: {what or name} has NaN or infinite values")
        return a


def _need(cond, where, msg):
    if not cond:
        raise HandStudioError(f"{where}: {msg}")


def _str(x, where, what, optional=False) -> str | None:
    if x is None and optional:
        return None
    _need(isinstance(x, str), where, f"{what} must be a string")
    return x


def _dict(x, where, what) -> dict:
    _need(isinstance(x, dict), where, f"{what} must be a JSON object")
    return x


def _resolve(ref, base: Path, where: str, what: str, allow_outside=None) -> str:
    _dict(ref, where, what)
    rel, ab = ref.get("relative"), ref.get("absolute")
    _need(rel is None or isinstance(rel, str), where, f"{what}: relative must be a string")
    _need(ab is None or isinstance(ab, str), where, f"{what}: absolute must be a string")
    _need(rel or ab, where, f"{what} has no path")
    _need(all("\0" not in x for x in (rel or "", ab or "")), where, f"{what} contains a NUL byte")
    out = None
    if rel:
        cand = os.path.normpath(os.path.join(base, rel))
        if os.path.exists(cand) or not ab or not os.path.exists(ab):
            out = cand
    if out is None:
        out = os.path.normpath(ab)
    if allow_outside is not True and not _inside_folder(out, base) \
            and (allow_outside is False or not _data_reference(out, what)):
        raise HandStudioError(
            f"{where}: the {what} {out} is outside the project's folder {base}"
            + ("" if allow_outside is False else " and is not a HandStudio data file")
            + "; HandStudio reads such references only when you allow it "
            "(load_project(allow_outside=True); the command line takes --allow-outside)")
    return out


# what a reference outside the project's folder may name (allow_outside=None)
_FRAME_SUFFIXES = (".ply", ".xyz", ".txt", ".csv", ".pts", ".npy", ".npz", ".obj", ".pcd", ".png")


def _data_reference(p: str, what: str) -> bool:
    """True if `p` (symlinks resolved) is what a reference of kind `what` names: a frame
    file (a point-cloud or depth suffix), a model (.npz) or a dataset folder."""
    try:
        real = Path(os.path.realpath(p))
    except (OSError, ValueError):
        return False
    if what == "dataset path":
        return real.is_dir() or not real.exists()
    if real.exists() and not real.is_file():
        return False
    suffix = real.suffix.lower()
    return suffix == ".npz" if what == "model path" else suffix in _FRAME_SUFFIXES


def _inside_folder(p: str, base: Path) -> bool:
    """True if `p`, with symlinks resolved, lies inside the folder `base`."""
    try:
        real = Path(os.path.realpath(p))
        root = Path(os.path.realpath(base))
    except (OSError, ValueError):
        return False
    return real == root or root in real.parents


def _read_model(rd: _Reader, doc, where: str) -> HandModel:
    doc = _dict(doc, where, "model")
    pre = _str(doc.get("arrays"), where, "model arrays")
    # joint limits may be infinite (translations); validate_model checks V, L, weights, Q
    a = {k: rd.array(pre + f"{k}.npy", what=f"model {k}", finite=False) for k in ARRAY_FIELDS}
    names = doc.get("bone_names"), doc.get("dof_names")
    _need(all(isinstance(n, list) and all(isinstance(s, str) for s in n) for n in names),
          where, "model bone_names/dof_names must be lists of strings")
    meta = doc.get("meta", {})
    _need(isinstance(meta, dict), where, "model meta must be a JSON object")
    try:
        m = HandModel(faces=a["faces"].astype(np.int64), V=a["V"].astype(float),
                      L=a["L"].astype(float), weights=a["weights"].astype(float),
                      bone_names=tuple(names[0]), parents=a["parents"].astype(np.int64),
                      Q=a["Q"].astype(float), dof_names=tuple(names[1]),
                      dof_bone=a["dof_bone"].astype(np.int64), dof_axis=a["dof_axis"].astype(np.int64),
                      theta_min=a["theta_min"].astype(float), theta_max=a["theta_max"].astype(float),
                      ring_index=a["ring_index"].astype(np.int64),
                      ring_offsets=a["ring_offsets"].astype(np.int64),
                      side=_str(doc.get("side", "right"), where, "model side"), meta=meta)
    except (TypeError, ValueError) as exc:
        raise HandStudioError(f"{where}: model arrays are malformed ({exc})") from None
    validate_model(m, where)
    return m


def _read_result(rd: _Reader, doc, shared: HandModel | None, where: str) -> FitResult:
    doc = _dict(doc, where, "result")
    pre = _str(doc.get("arrays"), where, "result arrays")
    if doc.get("model") == "project":
        _need(shared is not None, where, "the result uses the project's model, which is not embedded")
        model = shared
    else:
        model = _read_model(rd, doc.get("model"), where)
    D, K = model.n_dofs, model.K
    offs = rd.array(pre + "frame_offsets.npy", (None,), "iu", "result frame_offsets").astype(np.int64)
    F = len(offs) - 1
    _need(F >= 1 and offs[0] == 0 and np.all(np.diff(offs) >= 0), where, "result frame offsets are invalid")
    N = int(offs[-1])
    g = lambda k, shape, kinds="biuf": rd.array(pre + f"{k}.npy", shape, kinds, f"result {k}")
    beta = g("beta", (K,)).astype(float)
    thetas = g("thetas", (F, D)).astype(float)
    init = g("init_thetas", (F, D)).astype(float)
    pts = g("points", (N, 3)).astype(float)
    nrm = g("normals", (N, 3)).astype(float)
    hn = g("has_normals", (F,), "bui").astype(bool)
    faces = g("faces", (N,), "iu").astype(np.int64)
    barys = g("barys", (N, 2)).astype(float)
    dist = g("distances", (N,)).astype(float)
    _need(N == 0 or (faces.min() >= 0 and faces.max() < len(model.faces)), where,
          "result correspondences name faces outside the model")
    sources = doc.get("sources", [])
    _need(isinstance(sources, list) and all(isinstance(s, str) for s in sources), where,
          "result sources must be a list of strings")
    report = doc.get("report", {})
    _need(isinstance(report, dict), where, "result report must be a JSON object")
    sl = [slice(offs[i], offs[i + 1]) for i in range(F)]
    return FitResult(model=model, beta=beta, thetas=thetas, init_thetas=init,
                     init_method=_str(doc.get("init_method", ""), where, "result init_method"),
                     points=[pts[s] for s in sl],
                     normals=[nrm[s] if hn[i] else None for i, s in enumerate(sl)],
                     faces=[faces[s] for s in sl], barys=[barys[s] for s in sl],
                     distances=[dist[s] for s in sl], sources=tuple(sources), report=report)


def _read_frame(rd: _Reader, fd, base: Path, where: str, allow_outside=None) -> FrameEntry:
    fd = _dict(fd, where, "frame")
    if "path" in fd:
        return FrameEntry(path=_resolve(fd["path"], base, where, "frame path", allow_outside))
    pre = _str(fd.get("embedded"), where, "embedded frame")
    pts = rd.array(pre + "points.npy", (None, 3), "iuf", "frame points")
    nrm = rd.array(pre + "normals.npy", pts.shape, "iuf", "frame normals") if fd.get("normals") else None
    pix = rd.array(pre + "pixels.npy", (len(pts), 2), "iu", "frame pixels") if fd.get("pixels") else None
    cam = fd.get("camera")
    if cam is not None:
        cam = dict(_dict(cam, where, "frame camera"))
        try:
            if isinstance(cam.get("distortion"), list):
                cam["distortion"] = tuple(cam["distortion"])
            cam = Camera.from_dict(cam, where=f"{where}: frame camera")
        except TypeError as exc:
            raise HandStudioError(f"{where}: frame camera is malformed ({exc})") from None
    ts = fd.get("timestamp", 0.0)
    _need(isinstance(ts, (int, float)) and not isinstance(ts, bool) and math.isfinite(ts), where,
          f"frame timestamp must be a finite number, got {ts!r}")
    fr = Frame(points=pts, normals=nrm, camera=cam, pixels=pix, timestamp=float(ts),
               source=_str(fd.get("source", ""), where, "frame source"))
    return FrameEntry(frame=fr)


def load_project(path, allow_outside: bool | None = None) -> Project:
    """Read and validate a project file; any problem raises HandStudioError naming the file
    and the reason. Never writes anything; never unpickles.

    References (frames, the model file, dataset folders), symlinks resolved, that leave the
    project's folder: allow_outside=None (default) accepts them only when they name
    HandStudio data (a frame file by its point-cloud or depth suffix, a model .npz, a
    dataset folder), so a hostile project cannot make HandStudio read /etc/passwd or
    ../../.ssh/id_rsa while a project saved beside its dataset still opens; False refuses
    every one; True accepts all (the user has said so: --allow-outside). Whatever they
    name is read later through engine.core.guard (regular files only, bounded)."""
    path = Path(path)
    where = str(path)
    if not path.exists() and not path.is_symlink():
        raise HandStudioError(f"{where}: no such project file")
    base = Path(os.path.abspath(path.parent))
    with guard.memory_guard(where):
        try:
            z = guard.NpzArchive(path, _limits(), "HandStudio project")
        except HandStudioError as exc:
            text = str(exc)
            if "not a readable HandStudio project" in text:
                detail = text.split("(", 1)[-1].rstrip(")")
                raise HandStudioError(f"{where}: not a HandStudio project (not a readable zip "
                                      f"archive: {detail})") from None
            raise
        try:
            with z:
                rd = _Reader(z, where)
                if MANIFEST not in rd.infos:
                    raise HandStudioError(f"{where}: not a HandStudio project (no {MANIFEST})")
                doc = guard.parse_json(rd.raw(MANIFEST, MAX_MANIFEST_BYTES), where, MANIFEST,
                                       constants=True)
                return _project_from_doc(rd, doc, base, where, allow_outside)
        except HandStudioError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, RecursionError,
                zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:
            raise HandStudioError(f"{where}: project file is malformed ({type(exc).__name__}: {exc})") from None


def _limits() -> guard.Limits:
    """guard.PROJECT_LIMITS with this module's MAX_* (read at call time)."""

    return replace(guard.PROJECT_LIMITS, max_members=MAX_MEMBERS, max_member=MAX_MEMBER_BYTES,
                   max_total=MAX_TOTAL_BYTES)


def _project_from_doc(rd: _Reader, doc, base: Path, where: str, allow_outside=None) -> Project:
    _dict(doc, where, MANIFEST)
    _need(doc.get("kind") == KIND, where, f"not a HandStudio project (kind {doc.get('kind')!r})")
    _need("schema_version" in doc, where, "schema_version is missing")
    ver = doc["schema_version"]
    _need(isinstance(ver, int) and not isinstance(ver, bool), where,
          f"schema_version must be an integer, got {repr(ver)[:40]} ({type(ver).__name__})")
    if ver > SCHEMA_VERSION:
        raise HandStudioError(f"{where}: project schema version {ver} was written by a newer "
                              f"HandStudio; this one reads up to version {SCHEMA_VERSION}")
    _need(ver >= 1, where, f"project schema version {ver} is not valid")
    settings = _dict(doc.get("settings", {}), where, "settings")
    meta = _dict(doc.get("meta", {}), where, "meta")
    ds = doc.get("datasets", [])
    _need(isinstance(ds, list), where, "datasets must be a list")
    res = lambda ref, what: _resolve(ref, base, where, what, allow_outside)  # noqa: E731
    datasets = tuple(res(d, "dataset path") for d in ds)
    model, model_path = None, None
    md = doc.get("model")
    if md is not None:
        md = _dict(md, where, "model")
        if "embedded" in md:
            model = _read_model(rd, md["embedded"], where)
        elif "path" in md:
            model_path = res(md["path"], "model path")
        else:
            raise HandStudioError(f"{where}: model entry is neither embedded nor a path")
    subs = doc.get("subjects", [])
    _need(isinstance(subs, list), where, "subjects must be a list")
    subjects = []
    D = model.n_dofs if model is not None else None
    for sd in subs:
        sd = _dict(sd, where, "subject")
        name = _str(sd.get("name"), where, "subject name")
        w = f"{where}: subject {name!r}"
        frames = sd.get("frames", [])
        _need(isinstance(frames, list), w, "frames must be a list")
        fes = tuple(_read_frame(rd, f, base, w, allow_outside) for f in frames)
        arr = {}
        for k, shape in (("init_thetas", (None, D)), ("thetas", (None, D)), ("beta", (None,))):
            ref = sd.get(k)
            arr[k] = None if ref is None else rd.array(ref, shape, "iuf", f"subject {name!r} {k}").astype(float)
        res = sd.get("result")
        result = None if res is None else _read_result(rd, res, model, w)
        subjects.append(SubjectEntry(name=name, frames=fes,
                                     group=_str(sd.get("group", ""), w, "group"),
                                     meta=_dict(sd.get("meta", {}), w, "meta"), result=result, **arr))
    p = Project(model=model, model_path=model_path, datasets=datasets, subjects=tuple(subjects),
                settings=settings, meta=meta)
    _check_project(p, where)
    return p


# ---------------------------------------------------------------------------------------
# using a project
# ---------------------------------------------------------------------------------------
def file_kind(path, strict: bool = False) -> str | None:
    """What a HandStudio file is, from a cheap look inside: "project" (a zip with
    project.json), "result" (a fit result .npz), "model" (a model file), or None.
    Reads no array data but the kind tag, through engine.core.guard (a FIFO or device is
    never opened for reading). strict=False: never raises (None for anything unreadable);
    strict=True: a damaged archive or a bad kind tag raises HandStudioError naming it."""
    try:
        if not guard.is_zip(path):
            return None
        with guard.NpzArchive(path, guard.Limits(guard.PROJECT_LIMITS.max_file, 1 << 20,
                                                 1 << 40, 1 << 42), "HandStudio file",
                              strict_names=False) as z:
            if MANIFEST in z.infos:
                return "project"
            if "kind.npy" not in z.infos:
                return None
            kind = z.string("kind", 4096, "kind tag")
    except HandStudioError:
        if strict:
            raise
        return None
    return {"handstudio-fit": "result", "handstudio-model": "model"}.get(kind)


def project_model(project: Project) -> HandModel | None:
    """The project's model: embedded, else loaded from its model_path, else None."""
    if project.model is not None:
        return project.model
    if project.model_path is not None:
        return load_model(project.model_path)
    return None


def subject_frames(subject: SubjectEntry, camera=None, options=None) -> list:
    """The subject's frames as engine Frames (references loaded with
    engine.data.inputs.load_frame; a missing file raises HandStudioError naming it)."""

    return [fe.frame if fe.frame is not None else load_frame(fe.path, camera, options)
            for fe in subject.frames]


def project_subject_source(project: Project, subject: str | None = None, name: str = ""):
    """An engine.files.export_source.ExportSource for one subject: its fit result if it has one, else
    its shape and poses with the project's model. subject=None picks the only subject
    (or the only one with a result)."""
    where = name or "project"
    if subject is not None:
        s = project.subject(subject)
    else:
        subs = list(project.subjects)
        fitted = [x for x in subs if x.result is not None]
        if len(subs) == 1:
            s = subs[0]
        elif len(fitted) == 1:
            s = fitted[0]
        elif not subs:
            model = project_model(project)
            if model is None:
                raise HandStudioError(f"{where}: the project has no subjects and no model")
            return ExportSource(model=model, beta=model.default_beta(), name=where)
        else:
            raise HandStudioError(f"{where}: the project has several subjects; choose one with "
                                  f"--subject ({', '.join(x.name for x in subs)})")
    label = f"{where} [{s.name}]"
    if s.result is not None:
        return source_from_result(s.result, name=label)
    model = project_model(project)
    if model is None:
        raise HandStudioError(f"{label}: the subject has no result and the project no model")
    return ExportSource(model=model, beta=model.default_beta() if s.beta is None else s.beta,
                        thetas=s.thetas if s.thetas is not None else s.init_thetas,
                        init_thetas=s.init_thetas,
                        sources=tuple(fe.label for fe in s.frames), name=label)


# ---------------------------------------------------------------------------------------
# autosave and recovery
# ---------------------------------------------------------------------------------------
def autosave_path(project_path) -> Path:
    """The autosave file of a project: ".NAME.autosave" in the same folder."""
    p = Path(project_path)
    return p.with_name(f".{p.name}.autosave")


def save_autosave(project: Project, project_path) -> Path:
    """Write the autosave of `project_path` (atomically; references relative to the
    project's folder, like the project itself)."""
    p = Path(project_path)
    return save_project(autosave_path(p), project, base=p.parent if str(p.parent) else ".")


def find_autosave(project_path) -> Path | None:
    """The autosave if it is newer than the project file (or the project is missing)."""
    p = Path(project_path)
    a = autosave_path(p)
    if not a.is_file():
        return None
    if not p.exists() or a.stat().st_mtime_ns > p.stat().st_mtime_ns:
        return a
    return None


def recover_project(project_path) -> Project | None:
    """Load the newer autosave of `project_path`, or None if there is none. A damaged
    autosave raises HandStudioError (naming the autosave)."""
    a = find_autosave(project_path)
    return None if a is None else load_project(a)


def discard_autosave(project_path) -> None:
    """Remove the autosave (after a successful save, or when the user declines recovery)."""
    try:
        autosave_path(project_path).unlink()
    except FileNotFoundError:
        pass


register(Format("project", "project", "HandStudio project", (SUFFIX,), read=load_project,
                write=lambda path, project: save_project(path, project)))
