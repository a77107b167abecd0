"""A tracked pose sequence (engine.fit.tracking.TrackedSequence) as a file, POSES.npz (what
`handstudio track --out` writes), and as an animated glTF hand or a CSV of the poses (what
`handstudio export POSES.npz` writes).

POSES.npz (docs/project-format.md): an .npz of plain arrays, kind "handstudio-poses",
format_version 1, written atomically and deterministically (engine.core.npz), read through
engine.core.guard (only its own members; every header checked before its data; sizes,
shapes and finiteness checked against each other and the model):

    model.*         the model the poses belong to (the fields of a model file)
    beta (K,)       the final shape;  betas (F, K) the shape used on each tracked frame
    thetas (F, D)   the pose of each tracked frame (engine axes, radians and metres)
    indices (F,)    each tracked frame's index in the recording (increasing)
    timestamps (F,) seconds from the first frame tracked (strictly increasing)
    rmse_mm, mae_mm, seconds (F,) float;  iterations (F,) int;  reinitialised (F,) bool
    causes (F,)     why a frame was re-initialised ("" where it was not)
    source, frame_rate, complete (False: stopped early, e.g. Ctrl-C), report_json

The animated glTF is the rigged personalised hand of engine.files.export (glb_bytes: the
baked limit surface, skeleton and skin, in the rest pose) with one animation, "tracked":
per tracked frame one key (LINEAR) at its timestamp, for the global node's translation and
rotation and every bone's rotation, the same local transforms as export's one-key pose.

Rows of the format table (engine.formats.table): kind "poses" (POSES.npz, told from other
.npz files by its kind tag), and kind "poses-export", what `handstudio export POSES.npz`
writes: glb (the animated hand) and csv.
"""
from __future__ import annotations

import csv
import io
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.guard import parse_json
from handstudio.engine.core.npz import check_kind, open_npz, write_npz_atomic
from handstudio.engine.files.export import DEFAULT_LEVEL, glb_bytes
from handstudio.engine.fit.tracking import TrackedSequence
from handstudio.engine.formats.table import Format, register
from handstudio.engine.model.hand_model import model_arrays, model_from_arrays, read_model_arrays
from handstudio.engine.model.kinematics import forward_kinematics

KIND = "handstudio-poses"
FORMAT_VERSION = 1
MAX_FRAMES = 1_000_000          # tracked frames in one file (9 hours at 30 fps)
POSES_LIMITS = guard.Limits(max_file=1 << 30, max_members=128, max_member=512 << 20,
                            max_total=1 << 30)
ANIMATION_NAME = "tracked"
_FLOAT = 5126


# ---------------------------------------------------------------------------------------
# POSES.npz
# ---------------------------------------------------------------------------------------
def save_poses(seq: TrackedSequence, path) -> Path:
    """Write `seq` as POSES.npz (atomically; missing parent folders are made)."""
    F = seq.n_frames
    check_sequence(seq, str(path))
    arrays = {
        "kind": np.array(KIND), "format_version": np.array(FORMAT_VERSION, np.int64),
        "beta": np.asarray(seq.beta, float), "thetas": np.asarray(seq.thetas, float),
        "betas": np.asarray(seq.betas, float), "indices": np.asarray(seq.indices, np.int64),
        "timestamps": np.asarray(seq.timestamps, float),
        "rmse_mm": np.asarray(seq.rmse_mm, float), "mae_mm": np.asarray(seq.mae_mm, float),
        "seconds": np.asarray(seq.seconds, float),
        "iterations": np.asarray(seq.iterations, np.int64),
        "reinitialised": np.asarray(seq.reinitialised, bool),
        "causes": np.array(list(seq.causes) if F else [], dtype="U256").reshape(F),
        "source": np.array(str(seq.source)), "frame_rate": np.array(float(seq.frame_rate)),
        "complete": np.array(bool(seq.complete)),
        "events_json": np.array(json.dumps(seq.events, sort_keys=True, default=float)),
        "report_json": np.array(json.dumps(seq.report, sort_keys=True, default=float)),
    }
    arrays.update(model_arrays(seq.model, "model."))
    write_npz_atomic(path, arrays)
    return Path(path)


def check_sequence(seq: TrackedSequence, where: str = "pose sequence") -> None:
    """HandStudioError unless every per-frame array has F rows that agree with the model,
    the values are finite and timestamps and indices increase."""
    m = seq.model
    F, D, K = seq.n_frames, m.n_dofs, m.K
    shapes = {"thetas": (F, D), "betas": (F, K), "beta": (K,), "indices": (F,),
              "timestamps": (F,), "rmse_mm": (F,), "mae_mm": (F,), "seconds": (F,),
              "iterations": (F,), "reinitialised": (F,)}
    for k, shp in shapes.items():
        a = np.asarray(getattr(seq, k))
        if a.shape != shp:
            raise HandStudioError(f"{where}: {k} has shape {a.shape}, expected {shp}")
    if len(seq.causes) != F:
        raise HandStudioError(f"{where}: {len(seq.causes)} causes for {F} frames")
    for k in ("thetas", "betas", "beta", "timestamps"):
        if not np.all(np.isfinite(np.asarray(getattr(seq, k), float))):
            raise HandStudioError(f"{where}: {k} contains NaN or infinite values")
    ts, idx = np.asarray(seq.timestamps, float), np.asarray(seq.indices)
    if F > 1 and not np.all(np.diff(ts) > 0):
        k = int(np.argmin(np.diff(ts) > 0)) + 1
        raise HandStudioError(f"{where}: timestamps must increase (tracked frame {k} is at "
                              f"{ts[k]:g} s, the one before at {ts[k - 1]:g} s)")
    if F and (idx.min() < 0 or (F > 1 and not np.all(np.diff(idx) > 0))):
        raise HandStudioError(f"{where}: frame indices must be increasing and non-negative")


def is_pose_file(path) -> bool:
    """True if `path` is an .npz whose kind tag says it is a pose sequence (no other check)."""
    if not guard.is_zip(path):
        return False
    try:
        with guard.NpzArchive(path, POSES_LIMITS, "pose sequence") as z:
            return "kind" in z and z.string("kind", 4096, "kind tag") == KIND
    except HandStudioError:
        return False


def load_poses(path) -> TrackedSequence:
    """Read and check a POSES.npz; a bad or hostile file raises HandStudioError naming it
    (one line: what is wrong)."""
    path = Path(path)
    with guard.memory_guard(path):
        with open_npz(path, POSES_LIMITS, "pose sequence") as z:
            version = check_kind(z, KIND, path)
            if version != FORMAT_VERSION:
                raise HandStudioError(f"{path}: pose sequence version {version} is not supported")
            model = model_from_arrays(read_model_arrays(z, path, "model."), path)
            return _sequence_from_archive(z, model, path)


def _sequence_from_archive(z, model, path) -> TrackedSequence:
    D, K = model.n_dofs, model.K
    need = ("beta", "thetas", "betas", "indices", "timestamps", "rmse_mm", "mae_mm",
            "seconds", "iterations", "reinitialised", "causes")
    missing = [k for k in need if k not in z]
    if missing:
        raise HandStudioError(f"{path}: pose sequence is incomplete (no {missing[0]!r})")
    shape, _ = z.header("thetas")
    if len(shape) != 2 or shape[1] != D:
        raise HandStudioError(f"{path}: thetas has shape {shape}, expected (frames, {D}) for "
                              f"the model's {D} DOFs")
    F = int(shape[0])
    if F > MAX_FRAMES:
        raise HandStudioError(f"{path}: {F} frames (limit {MAX_FRAMES})")

    def get(k, shp, kinds):
        return z.array(k, None, shp, kinds, f"pose sequence {k}")

    def text(k, default=""):
        return z.string(k, 64 << 20, k) if k in z else default

    causes = get("causes", (F,), "U")
    seq = TrackedSequence(
        model=model, beta=get("beta", (K,), "fiu").astype(float),
        thetas=get("thetas", (F, D), "fiu").astype(float),
        betas=get("betas", (F, K), "fiu").astype(float),
        indices=get("indices", (F,), "iu").astype(np.int64),
        timestamps=get("timestamps", (F,), "fiu").astype(float),
        rmse_mm=get("rmse_mm", (F,), "fiu").astype(float),
        mae_mm=get("mae_mm", (F,), "fiu").astype(float),
        seconds=get("seconds", (F,), "fiu").astype(float),
        iterations=get("iterations", (F,), "iu").astype(np.int64),
        reinitialised=get("reinitialised", (F,), "biu").astype(bool),
        causes=tuple(str(c) for c in causes),
        source=text("source"),
        frame_rate=float(z.scalar("frame_rate", "frame_rate")) if "frame_rate" in z else 30.0,
        complete=bool(z.scalar("complete", "complete")) if "complete" in z else True)
    if not (np.isfinite(seq.frame_rate) and seq.frame_rate > 0):
        raise HandStudioError(f"{path}: frame_rate must be a positive number")
    events, report = [], {}
    if "events_json" in z:
        events = parse_json(text("events_json"), path, "events", constants=True)
        if not isinstance(events, list):
            raise HandStudioError(f"{path}: the events must be a JSON list")
    if "report_json" in z:
        report = parse_json(text("report_json"), path, "report", constants=True)
        if not isinstance(report, dict):
            raise HandStudioError(f"{path}: the report must be a JSON object")
    seq = replace(seq, events=events, report=report)
    check_sequence(seq, str(path))
    return seq


# ---------------------------------------------------------------------------------------
# the animated glTF
# ---------------------------------------------------------------------------------------
def _quats(R: np.ndarray) -> np.ndarray:
    """Unit quaternions [x, y, z, w] of rotation matrices (..., 3, 3)."""

    shp = R.shape[:-2]
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(shp + (4,))


def _continuous(q: np.ndarray) -> np.ndarray:
    """Quaternion keys (F, ..., 4) with each key's sign chosen nearest the one before, so
    interpolating between keys turns the short way."""
    q = np.array(q, float)
    for f in range(1, len(q)):
        flip = np.sum(q[f] * q[f - 1], axis=-1) < 0
        q[f][flip] *= -1.0
    return q


def pose_tracks(model, thetas, beta) -> dict:
    """Per frame the glTF node transforms of export's skeleton: "translation" (F, 3) and
    "rotation" (F, 4) of the global node, "bones" (F, B, 4) each bone's rotation relative
    to its parent node (the root's parent is the global node), quaternions [x, y, z, w]."""
    thetas = np.asarray(thetas, float)
    F, B = len(thetas), model.n_bones
    par = np.where(model.parents >= 0, model.parents, 0)
    has_parent = (model.parents >= 0)[:, None, None]
    Rg = np.empty((F, 3, 3))
    local = np.empty((F, B, 3, 3))
    for f in range(F):
        pose = forward_kinematics(model, thetas[f], beta)
        Mg = np.eye(4)
        Mg[:3, :3] = pose.R_global
        Mg[:3, 3] = thetas[f, 3:6]
        G = pose.G
        Gp = np.where(has_parent, G[par], Mg[None])
        local[f] = np.linalg.solve(Gp, G)[:, :3, :3]
        Rg[f] = Mg[:3, :3]
    return {"translation": thetas[:, 3:6].copy(), "rotation": _continuous(_quats(Rg)),
            "bones": _continuous(_quats(local))}


def animated_glb_bytes(seq: TrackedSequence, level: int | None = None, name: str = "hand") -> bytes:
    """The personalised hand (seq.model, seq.beta) with the tracked poses as a glTF
    animation: one LINEAR key per tracked frame at its timestamp (seconds from the first)."""
    import pygltflib as g


    check_sequence(seq)
    F = seq.n_frames
    if F == 0:
        raise HandStudioError("the pose sequence has no tracked frames to animate")
    model, beta = seq.model, np.asarray(seq.beta, float)
    level = DEFAULT_LEVEL if level is None else level
    extras = {"animation": ANIMATION_NAME, "frames": F,
              "frame_indices": [int(i) for i in seq.indices],
              "source": seq.source, "complete": bool(seq.complete)}
    doc = g.GLTF2.load_from_bytes(glb_bytes(model, beta, None, level, name=name, extras=extras))
    blob = bytearray(doc.binary_blob())
    global_node = doc.skins[0].skeleton
    bone_nodes = list(doc.skins[0].joints)

    def add(arr: np.ndarray, atype: str, minmax: bool = False) -> int:
        data = np.ascontiguousarray(arr, np.float32)
        blob.extend(b"\0" * ((-len(blob)) % 4))
        doc.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(blob),
                                            byteLength=data.nbytes))
        blob.extend(data.tobytes())
        acc = g.Accessor(bufferView=len(doc.bufferViews) - 1, byteOffset=0,
                         componentType=_FLOAT, count=int(len(data)), type=atype)
        if minmax:
            flat = data.reshape(len(data), -1)
            acc.min = [float(x) for x in flat.min(0)]
            acc.max = [float(x) for x in flat.max(0)]
        doc.accessors.append(acc)
        return len(doc.accessors) - 1

    t = np.asarray(seq.timestamps, float)
    times = (t - t[0]).astype(np.float32)
    if F > 1 and not np.all(np.diff(times) > 0):
        raise HandStudioError("the tracked frames' timestamps are too close together for "
                              "float32 key times")
    tracks = pose_tracks(model, seq.thetas, beta)
    a_time = add(times, "SCALAR", minmax=True)
    samplers, channels = [], []

    def channel(node: int, path: str, values, atype: str) -> None:
        samplers.append(g.AnimationSampler(input=a_time, output=add(values, atype),
                                           interpolation="LINEAR"))
        channels.append(g.AnimationChannel(sampler=len(samplers) - 1,
                                           target=g.AnimationChannelTarget(node=node, path=path)))

    channel(global_node, "translation", tracks["translation"], "VEC3")
    channel(global_node, "rotation", tracks["rotation"], "VEC4")
    for b, node in enumerate(bone_nodes):
        channel(node, "rotation", tracks["bones"][:, b], "VEC4")
    doc.animations = [g.Animation(name=ANIMATION_NAME, samplers=samplers, channels=channels)]
    blob.extend(b"\0" * ((-len(blob)) % 4))
    doc.buffers[0].byteLength = len(blob)
    doc.set_binary_blob(bytes(blob))
    return b"".join(doc.save_to_bytes())


def write_animated_glb(path, seq: TrackedSequence, level: int | None = None) -> Path:
    """Write the animated hand as .glb atomically. Returns the path."""
    data = animated_glb_bytes(seq, level, Path(path).stem or "hand")
    atomic_write_bytes(path, data)
    return Path(path)


# ---------------------------------------------------------------------------------------
# CSV
# ---------------------------------------------------------------------------------------
def poses_csv(seq: TrackedSequence) -> str:
    """One row per tracked frame: frame (index in the recording), timestamp_s, the DOFs by
    name (radians; the global translation in metres), beta_1..beta_K (the shape used on
    that frame), rmse_mm, mae_mm, iterations, reinitialised (0/1), cause."""
    m = seq.model
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["frame", "timestamp_s", *m.dof_names, *[f"beta_{k + 1}" for k in range(m.K)],
                 "rmse_mm", "mae_mm", "iterations", "reinitialised", "cause"])
    for f in range(seq.n_frames):
        wr.writerow([int(seq.indices[f]), repr(float(seq.timestamps[f])),
                     *[repr(float(v)) for v in seq.thetas[f]],
                     *[repr(float(b)) for b in seq.betas[f]],
                     repr(float(seq.rmse_mm[f])), repr(float(seq.mae_mm[f])),
                     int(seq.iterations[f]), int(bool(seq.reinitialised[f])), seq.causes[f]])
    return buf.getvalue()


def write_poses_csv(path, seq: TrackedSequence) -> Path:
    if seq.n_frames == 0:
        raise HandStudioError("the pose sequence has no tracked frames to write")
    atomic_write_bytes(path, poses_csv(seq).encode("utf-8"))
    return Path(path)


register(Format("poses", "poses", "Tracked pose sequence", (".npz",), read=load_poses,
                write=lambda path, seq: save_poses(seq, path),
                detect=is_pose_file))
register(Format("glb", "poses-export", "Animated hand glTF", (".glb",),
                write=lambda path, seq, level=None: write_animated_glb(path, seq, level)))
register(Format("csv", "poses-export", "Poses CSV", (".csv",),
                write=lambda path, seq, level=None: write_poses_csv(path, seq)))
