"""Joint error against annotations, run on a Dask cluster (`handstudio eval-joints`): fit the
model to a dataset's frames and compare the fitted hand's joints (engine.model.hand_joints)
with the dataset's (engine.evaluate.joints: the errors, their summary, the report).

    ev = evaluate_joints(open_dataset("P3"), model, JointEvalOptions(shape="free"))
    save_joint_evaluation(ev, "report")      # engine.evaluate.joints.save_joint_evaluation

Protocol. The frames are cut into chunks of consecutive frames of one sequence
(`chunk`, default 8); each chunk is one fit (engine.fit.subject.fit_subject: every frame's
pose found automatically, then the schedule's LM over the chunk's poses and, with
shape="free", one shape beta for the chunk; shape="fixed" holds beta at the model's own
(1, 0, ...), e.g. a subject's true model). Each chunk is a task on the Dask cluster
`handstudio eval` uses (engine.evaluate.protocol: a LocalCluster of worker processes by
default, or a scheduler address; cancel reaches the tasks once per LM iteration), a unit
of engine.jobs.units: its frames held on the cluster (a lost worker's chunks are fitted
again, to the same joints), and with `out` kept in out/units/ as it finishes, so the same
call continues an interrupted run.
"""
from __future__ import annotations

import hashlib
import json
import time
import uuid
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core.cluster import event_token
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import folder_lock
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.evaluate.joints import (ARRAYS, FIGURE, JointEvalOptions, JointEvaluation,
                                               KIND, joint_errors, summarise)
from handstudio.engine.evaluate.protocol import (check_report_folder, frames_from_wire,
                                                 frames_to_wire)
from handstudio.engine.fit.schedules import fit_schedule
from handstudio.engine.fit.subject import default_options, fit_subject
from handstudio.engine.jobs.evaluation import UNITS
from handstudio.engine.jobs.units import Data, Unit, UnitStore, run_on_cluster, run_units
from handstudio.engine.model.hand_joints import joints_of_frames
from handstudio.engine.model.hand_model import model_arrays
from handstudio.engine.model.joint_layout import JOINT_NAMES, N_JOINTS


def task_fit_joints(model, wire, schedule_name: str, shape: str, event=None) -> dict:
    """Fit one chunk of frames (a wire of engine.evaluate.protocol) and return the fitted
    joints (F, 21, 3) m, beta, the fit's rmse/mae (mm) and seconds."""

    t0 = time.perf_counter()
    frames = frames_from_wire(wire)
    sched = fit_schedule(schedule_name)
    beta = None
    if shape == "fixed":
        sched = tuple(replace(s, free=tuple(g for g in s.free if g != "beta")) for s in sched)
        beta = model.default_beta()
    opts = default_options(model, schedule=sched)
    res = fit_subject(model, frames, init="auto", beta=beta, options=opts,
                      cancel=event_token(event), score_truth=False)
    return {"joints": joints_of_frames(model, res.thetas, res.beta), "beta": np.asarray(res.beta),
            "rmse_mm": float(res.report["rmse_mm"]), "mae_mm": float(res.report["mae_mm"]),
            "seconds": time.perf_counter() - t0, "init_seconds": float(res.report["init_seconds"])}


def _chunks(seqs, size: int) -> list:
    """[(sequence index, [frame indices])] of at most `size` consecutive frames each."""
    out = []
    for k, s in enumerate(seqs):
        for a in range(0, len(s), size):
            out.append((k, list(range(a, min(a + size, len(s))))))
    return out


def evaluate_joints(seqs, model, options: JointEvalOptions = JointEvalOptions(), scheduler=None,
                    progress=None, cancel=None, dataset: str = "", out=None,
                    notice=None) -> JointEvaluation:
    """Fit every frame of `seqs` (annotated sequences, engine.formats.datasets) with `model` and
    score the joints (module docstring). progress(step, total, info) after each chunk;
    raises Cancelled when cancelled, HandStudioError for bad input or a failed task.

    out: the report folder (or None): every chunk's fit is kept in out/units/ as it
    finishes (engine.jobs.units) and the same call continues from them; the folder is
    locked meanwhile. notice(text): a line worth telling (work resumed, a stale lock taken
    over, local workers capped by the cores). A lost worker is survived: each chunk's
    frames go to the cluster with engine.core.cluster.hold, and Dask fits the lost chunks
    again, with the same results."""

    t_start = time.perf_counter()
    seqs = list(seqs)
    if not seqs or not any(len(s) for s in seqs):
        raise HandStudioError(f"{dataset or 'dataset'}: no frames to evaluate")
    if options.shape not in ("free", "fixed"):
        raise HandStudioError(f"shape must be 'free' or 'fixed', got {options.shape!r}")
    if options.chunk < 1 or options.points < 10:
        raise HandStudioError("chunk must be >= 1 and points >= 10")
    fit_schedule(options.schedule)                      # a bad name fails here, not on a worker
    dopts = DepthOptions(max_points=options.points)
    truth, refs = [], []
    for s in seqs:
        for i in range(len(s)):
            truth.append(s.joints21(i))
            refs.append(s.frame_ref(i))
    chunks = _chunks(seqs, options.chunk)
    event_name = f"handstudio-joints-cancel-{uuid.uuid4().hex}"
    settings = {"options": {k: v for k, v in asdict(options).items()
                            if k not in ("n_workers", "processes")},
                "dataset": str(dataset),
                "frames": hashlib.sha256("\n".join(refs).encode()).hexdigest()[:32]}
    store = None if out is None else _store(out, model, settings)
    units = {}
    for c, (k, idx) in enumerate(chunks):
        seq = seqs[k]
        label = f"{seq.name} frames {idx[0]}..{idx[-1]}"
        if store is not None and store.has(("chunk", c)):
            wire = None                                  # done before: not read again
        else:
            wire = Data(frames_to_wire([seq.frame(i, dopts) for i in idx]), f"chunk-{c}")
        units[("chunk", c)] = Unit(task_fit_joints, (model, wire, options.schedule, options.shape,
                                                     event_name),
                                   {"stage": "fit", "task": f"fitting {label}",
                                    "subject": seq.subject, "K": model.K}, name=f"joints-{c}")
    done = _run_chunks(units, store, scheduler, options, progress, cancel, event_name,
                       t_start, notice, out)
    results = [done[("chunk", c)] for c in range(len(chunks))]
    predicted = np.concatenate([r["joints"] for r in results])
    truth = np.stack(truth)
    errors = joint_errors(predicted, truth)
    summary = summarise(errors)
    per_seq = []
    pos = 0
    for s in seqs:
        e = errors[pos:pos + len(s)]
        pos += len(s)
        ok = ~np.isnan(e)
        per_seq.append({"name": s.name, "subject": s.subject, "frames": len(s),
                        "mean_mm": float(e[ok].mean()) if ok.any() else None})
    report = {
        "kind": KIND, "version": 1, "dataset": dataset,
        "format": seqs[0].format, "layout": list(JOINT_NAMES),
        "model": {"K": int(model.K), "side": model.side, "name": str(model.meta.get("name", ""))},
        "options": asdict(options), **summary,
        "sequences": per_seq,
        "fits": {"chunks": len(chunks), "rmse_mm": [r["rmse_mm"] for r in results],
                 "mae_mm": [r["mae_mm"] for r in results],
                 "seconds": [r["seconds"] for r in results]},
        "tips": "fingertips on the limit surface where the distal bone's ray leaves the "
                "template's skin (engine.model.hand_joints)",
        "seconds": float(time.perf_counter() - t_start),
    }
    return JointEvaluation(report, errors, predicted, truth, tuple(refs))


def _fingerprint(model, settings) -> str:
    h = hashlib.sha256()
    for k, v in sorted(model_arrays(model).items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v).tobytes())
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


def _check_chunk(key, value) -> None:
    """A finished chunk read back has the form task_fit_joints gives (raises otherwise)."""
    if np.asarray(value["joints"], float).shape[1:] != (N_JOINTS, 3):
        raise ValueError("joints of another shape")
    np.asarray(value["beta"], float)
    for k in ("rmse_mm", "mae_mm", "seconds", "init_seconds"):
        float(value[k])


def _store(out, model, settings):
    check_report_folder(out, KIND, names=[FIGURE, ARRAYS])
    return UnitStore(Path(out) / UNITS, _fingerprint(model, settings), "the joint evaluation",
                     _check_chunk, settings)


def _run_chunks(units, store, scheduler, options, progress, cancel, event_name, t_start,
                notice, out):
    """The chunks' results (engine.jobs.units.run_units), out locked when given; no
    cluster at all when the store holds every chunk."""

    if store is None:
        return _on_cluster(units, None, scheduler, options, progress, cancel, event_name,
                           t_start, notice)

    with folder_lock(out, "handstudio eval-joints") as lock:
        if lock.note and notice is not None:
            notice(lock.note)
        done = store.count(units)
        if done and notice is not None:
            notice(f"resuming: {done} of {len(units)} chunks fitted before ({store.folder})")
        if done == len(units):
            return run_units(None, units, store, progress, cancel, None, t_start)
        return _on_cluster(units, store, scheduler, options, progress, cancel, event_name,
                           t_start, notice)


def _on_cluster(units, store, scheduler, options, progress, cancel, event_name, t_start,
                notice):

    return run_on_cluster(units, store, scheduler, options.n_workers, options.processes,
                          "the joint evaluation", progress, cancel, event_name, t_start,
                          notice)
