"""Personalise every subject of a dataset, each as a Dask task (`handstudio fit DATASET`).

    summary = fit_dataset("data/lab", "results", workers=2)    # or scheduler="tcp://host:8786"

Every subject of the dataset folder (engine.formats.recording.read_dataset) is fitted exactly as
`handstudio fit SUBJECT_FOLDER` fits it (its recordings' frames subsampled to `points`,
engine.fit.subject.fit_subject with the automatic initialisation and the named schedule),
on a Dask cluster (engine.core.cluster: a LocalCluster of `workers` processes, a scheduler
address, or a distributed.Client). This process reads each subject's frames and sends them
with the task, so the workers need HandStudio installed but not the data; it writes the
results, so only it needs the results folder.

Results, written as they finish: RESULTS_DIR/<subject>.npz (the fit result file of
engine.fit.result, its report with a "dataset_fit" entry naming the run), and after every
subject RESULTS_DIR/summary.json and summary.csv (one row per subject: status, frames,
points, RMSE/MAE/within 5 mm, beta, warnings, seconds; ground-truth errors for synthetic
data). All three are written atomically, so an interrupted run leaves complete files.

Resume: a subject whose result file is there, from the same model and settings, is not
fitted again; the same call fits the rest. A results folder of another model or other
settings is refused, and so is one holding a summary.csv without the summary.json of a
dataset fit (results, and files that are not, are never silently replaced). Cancel (a
token, e.g. Ctrl-C): the running fits stop within an LM iteration, what finished is kept,
Cancelled is raised. A subject that fails (its camera.json or frames unreadable, no hand
found) is a row with status "failed" and its error; the others go on.

One run at a time: the results folder is locked while a run writes it
(engine.core.folder_lock; a second run is refused, saying who holds it). A lost worker
(its process killed, its machine gone) is survived: the model goes to the cluster with
engine.core.cluster.hold and each subject's frames with its task, so Dask runs the lost
subjects again on the living workers, with the same results.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import time
import uuid
from pathlib import Path

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes, check_writable
from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.cluster import Cluster, as_finished, event_token, hold, task_error
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import folder_lock
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.fit.kernel_warmup import compile_kernels_in_parallel, kernels_cached
from handstudio.engine.fit.result import load_result, save_result
from handstudio.engine.fit.schedules import DEFAULT_FIT, fit_schedule
from handstudio.engine.fit.subject import default_options, fit_subject
from handstudio.engine.formats.recording import Dataset, read_dataset
from handstudio.engine.model.hand_model import model_arrays
from handstudio.engine.model.store import default_model

SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"
KIND = "handstudio-dataset-fit"
VERSION = 1
WITHIN_5MM_WARN = 0.8       # warn when fewer points than this are within 5 mm
FRAME_RMSE_WARN = 2.0       # warn about a frame whose RMSE is this many times the median
CSV_COLUMNS = ("subject", "status", "frames", "points", "rmse_mm", "mae_mm", "within_5mm",
               "beta", "warnings", "seconds", "gt_surface_rmse_mm", "gt_joint_mae_deg", "error")


def settings_fingerprint(model, schedule: str, points: int) -> tuple:
    """(settings dict, hash) of what a subject's result depends on besides its data."""

    h = hashlib.sha256()
    for k, v in sorted(model_arrays(model).items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v).tobytes())
    settings = {"model": h.hexdigest()[:16], "model_K": int(model.K), "side": model.side,
                "schedule": schedule, "points": int(points), "init": "auto"}
    fp = hashlib.sha256(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:32]
    return settings, fp


def subject_warnings(report: dict) -> list:
    """Short notes on a fit that may need a look: no convergence, few points near the
    surface, a frame fitted much worse than the others (often a wrong initial pose)."""
    out = []
    if not report.get("converged", True):
        out.append(f"did not converge (stopped: {report.get('stopped', '?')})")
    w5 = report.get("within_5mm")
    if w5 is not None and w5 < WITHIN_5MM_WARN:
        out.append(f"only {100 * w5:.0f}% of points within 5 mm")
    per = [p.get("rmse_mm") for p in report.get("per_frame", [])]
    per = [p for p in per if p is not None and np.isfinite(p)]
    if len(per) >= 2:
        med = float(np.median(per))
        for f, e in enumerate(per):
            if e > FRAME_RMSE_WARN * med and e > 5.0:
                out.append(f"frame {f}: rmse {e:.1f} mm (median {med:.1f}; check its pose)")
    return out


def plain_name(name: str) -> bool:
    """Whether a subject's name can name its result file RESULTS_DIR/<name>.npz: not
    empty, no path separator or NUL, not starting with '.' (no "..", no hidden file)."""
    return (isinstance(name, str) and bool(name.strip()) and not name.startswith(".")
            and not any(c in name for c in "/\\\0"))


def task_fit_subject(model, frames, options, event=None, truths=None) -> object:
    """One subject's fit on a worker (engine.fit.subject.fit_subject, automatic start) and,
    given its frames' ground truth (engine.data.ground_truth.load_truths: read by fit_dataset, where
    the data is), its scores in the report's "ground_truth"."""
    from handstudio.engine.data.ground_truth import score_result

    res = fit_subject(model, frames, init="auto", options=options,
                      cancel=event_token(event), score_truth=False)
    if truths is not None and res.report.get("stopped") != "cancelled":
        gt = score_result(res, truths=truths)
        if gt is not None:
            res.report["ground_truth"] = gt
    return res


def _row(name: str, status: str, report: dict | None = None, **extra) -> dict:
    row = {"subject": name, "status": status, "result": f"{name}.npz" if status == "done" else None}
    if report is not None:
        gt = report.get("ground_truth") or {}
        row.update({"frames": report.get("frames"), "points": report.get("n_points"),
                    "rmse_mm": report.get("rmse_mm"), "mae_mm": report.get("mae_mm"),
                    "within_5mm": report.get("within_5mm"), "beta": report.get("beta"),
                    "warnings": subject_warnings(report), "seconds": report.get("seconds"),
                    "gt_surface_rmse_mm": gt.get("surface_rmse_mm"),
                    "gt_joint_mae_deg": gt.get("joint_mae_deg")})
    row.update(extra)
    return row


def _csv_text(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in rows:
        vals = []
        for c in CSV_COLUMNS:
            v = r.get(c)
            if c == "beta" and v is not None:
                v = " ".join(f"{b:.6g}" for b in v)
            elif c == "warnings":
                v = "; ".join(v or [])
            elif isinstance(v, float):
                v = f"{v:.6g}"
            vals.append("" if v is None else v)
        w.writerow(vals)
    return buf.getvalue()


def _pooled(rows) -> dict:
    done = [r for r in rows if r["status"] == "done" and r.get("points")]
    n = sum(r["points"] for r in done)
    if not n:
        return {"rmse_mm": None, "mae_mm": None}
    return {"rmse_mm": float(np.sqrt(sum(r["points"] * r["rmse_mm"] ** 2 for r in done) / n)),
            "mae_mm": float(sum(r["points"] * r["mae_mm"] for r in done) / n)}


def write_summary(out: Path, summary: dict) -> None:
    """summary.json and summary.csv, atomically."""

    atomic_write_bytes(out / SUMMARY_JSON, json.dumps(summary, indent=1, default=float).encode())
    atomic_write_bytes(out / SUMMARY_CSV, _csv_text(summary["subjects"]).encode())


def read_summary(out: Path) -> dict | None:
    """An existing summary.json of a results folder, or None; a bad one raises."""
    p = out / SUMMARY_JSON
    if not p.exists():
        return None
    if not p.is_file() or p.stat().st_size > 64 << 20:
        raise HandStudioError(f"{p}: not a dataset fit summary (not a regular file of a "
                              f"plausible size)")
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise HandStudioError(f"{p}: not a dataset fit summary ({exc})") from None
    if not isinstance(doc, dict) or doc.get("kind") != KIND:
        raise HandStudioError(f"{p}: not a dataset fit summary (kind {doc.get('kind')!r})"
                              if isinstance(doc, dict) else f"{p}: not a dataset fit summary")
    return doc


def _check_out(dataset, out: Path) -> None:
    """The results folder must not be the dataset's folder or inside a subject's (a
    dataset or subject whose path is None, frames held in memory, has no folder)."""
    out_r = out.resolve()
    if dataset.path is not None and out_r == Path(dataset.path).resolve():
        raise HandStudioError(f"{out}: is the dataset folder; give a results folder of its own")
    for sub in dataset.subjects:
        if sub.path is None:
            continue
        p = Path(sub.path).resolve()
        if out_r == p or p in out_r.parents:
            raise HandStudioError(f"{out}: is inside the subject folder {sub.path}; give a "
                                  f"results folder outside the subjects")


def _check_csv(out: Path, old_summary) -> None:
    """A summary.csv is this command's only beside its summary.json: one alone is someone
    else's table, never replaced."""
    p = out / SUMMARY_CSV
    if old_summary is None and (p.exists() or p.is_symlink()):
        raise HandStudioError(f"{p}: exists and is not from a dataset fit (no {SUMMARY_JSON} "
                              f"beside it); give another results folder, or remove it")


class UnreadableSubject:
    """A subject of the dataset folder that could not be read (a corrupt camera.json, a
    broken recording): its row fails with `error`, the other subjects are fitted."""

    def __init__(self, path, error):
        path = Path(path)
        self.name = path.stem if path.is_file() else path.name
        self.path, self.error, self.group = path, str(error), None

    def frames(self, options=None):
        raise HandStudioError(self.error)


def _finished(out: Path, name: str, fp: str) -> dict | None:
    """The report of subject `name`'s result in `out` if it is from this run's settings,
    None if there is none; a result of other settings raises."""

    p = out / f"{name}.npz"
    if not p.exists():
        return None
    res = load_result(p)
    mine = (res.report.get("dataset_fit") or {}).get("fingerprint")
    if mine != fp:
        raise HandStudioError(f"{p}: a fit with another model or other settings; remove it, "
                              f"or give another results folder")
    return res.report


def fit_dataset(dataset, out, model=None, schedule: str | None = None, points: int = 1000,
                scheduler=None, workers: int = 2, progress=None, cancel=None,
                notice=None) -> dict:
    """Fit every subject of `dataset` into results folder `out` (module docstring).

    dataset   : a dataset folder, or an engine.formats.recording.Dataset; of its subjects
                only `name` (the result file's name: plain_name), `path` (a folder, or
                None) and `frames(options)` are used, so the window passes the frames it
                holds (its path None when the subjects have no common folder)
    model     : the HandModel to fit (default: the shipped model, engine.model.store)
    schedule  : a name of engine.fit.schedules.FIT_SCHEDULES (default DEFAULT_FIT)
    points    : points per depth frame (as `handstudio fit --points`)
    scheduler : None (a LocalCluster of `workers` processes, one thread each), a scheduler
                address, or a distributed.Client
    progress  : progress(done, total, info) after every subject finished (and once per
                subject found done by an earlier run), info = {"subject", "status" ("done",
                "failed", "resumed"), "rmse_mm", "seconds", "done", "failed", "total"}
    notice    : notice(text) for a line worth telling (a stale lock taken over, local
                workers capped by the cores)
    Returns the summary (also in out/summary.json). Raises Cancelled when cancelled (the
    finished subjects are written), HandStudioError for a bad dataset or results folder.
    """

    t0 = time.perf_counter()
    schedule = schedule or DEFAULT_FIT
    if points < 10:
        raise HandStudioError(f"points per frame must be at least 10, got {points}")
    if model is None:
        model = default_model()
    options = default_options(model, schedule=fit_schedule(schedule))
    ds = dataset if isinstance(dataset, Dataset) else read_dataset(dataset, UnreadableSubject)
    if not ds.subjects:
        raise HandStudioError(f"{ds.path or 'the dataset'}: no subjects to fit")
    where = ds.path if ds.path is not None else "the dataset"
    if len({s.name for s in ds.subjects}) < len(ds.subjects):
        raise HandStudioError(f"{where}: two subjects have the same name (each result file "
                              f"is named after its subject)")
    for s in ds.subjects:
        if not plain_name(s.name):
            raise HandStudioError(f"{where}: subject {s.name!r} cannot name a result file "
                                  f"(a name without '/', '\\' or a leading '.')")
    out = check_writable(out, folder=True)
    _check_out(ds, out)
    settings, fp = settings_fingerprint(model, schedule, points)
    with folder_lock(out, "handstudio fit DATASET") as lock:
        if lock.note and notice is not None:
            notice(lock.note)
        return _fit_locked(ds, out, model, schedule, points, scheduler, workers, progress,
                           cancel, notice, options, settings, fp, t0)


def _fit_locked(ds, out, model, schedule, points, scheduler, workers, progress, cancel,
                notice, options, settings, fp, t0) -> dict:
    """fit_dataset's work once the results folder is locked."""
    from handstudio.engine.data.ground_truth import load_truths

    old = read_summary(out)
    if old is not None and old.get("fingerprint") != fp:
        raise HandStudioError(f"{out / SUMMARY_JSON}: the results of a fit with another model or "
                              f"other settings; give another results folder, or remove it")
    here = None if ds.path is None else str(Path(ds.path).resolve())
    there = None if old is None or not old.get("dataset") else str(Path(old["dataset"]).resolve())
    if here is not None and there is not None and here != there:
        raise HandStudioError(f"{out / SUMMARY_JSON}: the results of another dataset ({there}); "
                              f"its subjects' names would match these; give another results "
                              f"folder")
    out.mkdir(parents=True, exist_ok=True)
    names = [s.name for s in ds.subjects]
    rows = {n: _row(n, "pending") for n in names}
    summary = {"kind": KIND, "version": VERSION,
               "dataset": here, "settings": settings,
               "fingerprint": fp, "total": len(names)}
    counts = {"done": 0, "failed": 0}

    def save_summary():
        listed = [rows[n] for n in names]
        summary.update({"subjects": listed, "pooled": _pooled(listed),
                        "done": sum(r["status"] == "done" for r in listed),
                        "failed": sum(r["status"] == "failed" for r in listed),
                        "pending": sum(r["status"] == "pending" for r in listed),
                        "seconds": time.perf_counter() - t0})
        write_summary(out, summary)

    def tell(name, status, **info):
        if status == "failed":
            counts["failed"] += 1
        else:
            counts["done"] += 1
        if progress is not None:
            progress(counts["done"] + counts["failed"], len(names),
                     dict(info, subject=name, status=status, done=counts["done"],
                          failed=counts["failed"], total=len(names)))

    todo = []
    for sub in ds.subjects:
        rep = _finished(out, sub.name, fp)
        if rep is None:
            todo.append(sub)
        else:
            rows[sub.name] = _row(sub.name, "done", rep, resumed=True)
            tell(sub.name, "resumed", rmse_mm=rep.get("rmse_mm"), seconds=0.0)
    _check_csv(out, old)               # before the first summary is written
    save_summary()
    if not todo:
        return summary

    depth = DepthOptions(max_points=points)
    if kernels_cached() is not True:
        # a fresh install: numba's disk cache filled once (on two processes), before the
        # workers load the kernels from it; this process loads only what reading needs
        compile_kernels_in_parallel(load=False)
    event_name = f"handstudio-fit-dataset-cancel-{uuid.uuid4().hex}"
    cluster = Cluster(scheduler, workers, what="the dataset fit")
    if cluster.note and notice is not None:
        notice(cluster.note)
    with cluster as client:
        from distributed import Event
        event = Event(event_name, client=client)
        summary["workers"] = len(client.scheduler_info()["workers"])
        # held, not scattered: a lost worker's copy is made again (engine.core.cluster.hold;
        # a scattered model's loss cancelled every subject); a key of its own, as a hashed
        # one repeats between runs on one client (dask/distributed #8576); the second worker
        # fetches the model (0.4 MB) with its first task
        m_fut = hold(client, model, "fit-dataset-model")
        subject_of = {}
        for sub in todo:                 # each subject goes as soon as its frames are read
            if is_cancelled(cancel):
                break
            try:
                frames = list(sub.frames(depth))
                if not frames:
                    raise HandStudioError(f"{sub.path}: no frames")
                truths = load_truths([fr.source for fr in frames], model)
            except (HandStudioError, OSError) as exc:
                rows[sub.name] = _row(sub.name, "failed", error=str(exc))
                tell(sub.name, "failed", error=str(exc))
                save_summary()
                continue
            f = client.submit(task_fit_subject, m_fut, frames, options, event_name,
                              truths if any(t is not None for t in truths) else None,
                              key=f"fit-{sub.name}-{uuid.uuid4().hex[:8]}", pure=False)
            subject_of[f] = sub
        try:
            if is_cancelled(cancel):
                event.set()
                client.cancel(list(subject_of))
                raise Cancelled()
            for f in as_finished(client, list(subject_of), cancel, event):
                sub = subject_of.pop(f)
                if f.status != "finished":
                    exc = task_error(f)
                    if isinstance(exc, Cancelled) or is_cancelled(cancel):
                        continue
                    msg = str(exc) if isinstance(exc, HandStudioError) else \
                        f"failed on a Dask worker: {type(exc).__name__}: {exc}"
                    rows[sub.name] = _row(sub.name, "failed", error=msg)
                    tell(sub.name, "failed", error=msg)
                    save_summary()
                    continue
                res = f.result()
                f.release()                # let go once read: a lost worker's finished
                #                            subjects are not fitted again
                res.report["dataset_fit"] = {"fingerprint": fp, "subject": sub.name,
                                             "dataset": summary["dataset"],
                                             "settings": settings}
                save_result(res, out / f"{sub.name}.npz")
                rows[sub.name] = _row(sub.name, "done", res.report, resumed=False)
                tell(sub.name, "done", rmse_mm=res.report["rmse_mm"],
                     seconds=res.report["seconds"])
                save_summary()
        except BaseException:          # Cancelled, a lost cluster: what finished stays
            save_summary()
            raise
        del event
    if is_cancelled(cancel):
        save_summary()
        raise Cancelled()
    save_summary()
    return summary
