"""The paper's evaluation protocol (engine.evaluate.protocol, docs/method.md section 5) run
on a Dask cluster: `handstudio eval`.

    ev = evaluate("data/synth3d", components=(1, 2, 3), train_fraction=0.6, seed=0)
    save_evaluation(ev, "report")          # engine.evaluate.protocol.save_evaluation

Distribution. Every piece of work (one frame's initial pose search, one training run, one
subject's personalisation, one test fit, the PCA) is a task on a Dask distributed cluster:
by default a LocalCluster of 2 worker processes with one thread each; `scheduler=ADDRESS`
connects to a cluster a lab already runs (its workers need HandStudio installed), and a
distributed.Client may be passed for reuse. The whole task graph is submitted at once (a
test fit waits only for its own model), so the two workers stay busy. Tasks receive models
(HandModel: a frozen dataclass of numpy arrays and tuples) and frames as plain arrays;
dask moves them with its own serialisation (in memory, between our own processes; nothing
on disk is pickled). A failing task surfaces as a HandStudioError naming the task.
Cancellation sets a distributed Event that the running tasks poll once per LM iteration.
The pieces are units (engine.jobs.units): the frames go to the cluster held
(engine.core.cluster.hold), not scattered, so a lost worker's tasks and data are made again
on the living workers with the same results; with `out` every unit is written to
out/units/ as it finishes and the same call continues an interrupted run.

Progress: progress(step, total, info) after every finished task, info = {"stage", "task",
"subject", "K", "seconds"}. Cancel: an object with .cancelled or a callable; evaluate then
raises engine.fit.personalize.Cancelled after stopping the cluster's work.
"""
from __future__ import annotations

import hashlib
import json
import math
import time
import uuid
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.cluster import as_finished, event_token, task_error
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import folder_lock
from handstudio.engine.evaluate.protocol import (EvalOptions, Evaluation, PAPER_TRAIN_FRACTION,
                                                 _add_real, _assemble, _stages, check_report_folder,
                                                 frames_from_wire, frames_to_wire, load_real,
                                                 load_subjects, parse_components, parse_floats,
                                                 split_subjects)
from handstudio.engine.fit.auto_init import auto_initialize, search_initial_pose
from handstudio.engine.fit.fast_init import fast_initial_pose
from handstudio.engine.fit.result import error_stats
from handstudio.engine.fit.subject import default_options, fit_subject
from handstudio.engine.jobs.units import Data, Ref, Unit, UnitStore, run_on_cluster, run_units
from handstudio.engine.learn.baseline import pca_model
from handstudio.engine.learn.trainer import TrainOptions, Trainer, compile_training_kernels
from handstudio.engine.model.hand_model import HandModel, model_arrays
from handstudio.engine.model.template import load_template


# ---- tasks (module level, so workers import them by name) ------------------------------------
def task_initial_poses(template, wire, mode: str, fit_options) -> tuple:
    """(thetas (F, D), sizes (F,), seconds) of one subject's frames from the template alone."""

    t0 = time.perf_counter()
    th, sizes = [], []
    for fr in frames_from_wire(wire):
        if mode == "rigid":
            r = auto_initialize(template, fr.points, fr.normals, has_camera=fr.camera is not None)
            th.append(r.theta)
            sizes.append(float(r.beta[0]))
        else:
            search = search_initial_pose if mode == "thorough" else fast_initial_pose
            theta, b, _ = search(template, fr, options=fit_options)
            th.append(theta)
            sizes.append(float(b[0]))
    return np.array(th), np.array(sizes), time.perf_counter() - t0


def task_train(template, wires, options, thetas, groups, noise_mm: float = 0.0,
               noise_seed: int = 0, event=None) -> dict:
    """Algorithm 1 (engine.learn.trainer.Trainer) over the subjects `wires` from the poses `thetas`
    (one (F_s, D) array per subject, or its task_initial_poses result). noise_mm > 0 adds
    isotropic Gaussian noise of that std to every training point first (the normals are
    kept). Returns {"model", "betas",
    "thetas", "train_error", "seconds", "history"}."""

    t0 = time.perf_counter()
    subjects = [frames_from_wire(w) for w in wires]
    if noise_mm > 0:
        rng = np.random.default_rng(noise_seed)
        subjects = [[f.with_(points=f.points + rng.normal(scale=noise_mm * 1e-3, size=f.points.shape))
                     for f in frs] for frs in subjects]
    tr = Trainer(template, subjects, options, groups)
    state = tr.initial_state(thetas=[np.asarray(_first(t), float) for t in thetas])
    state = tr.run(state, None, event_token(event))
    _, terms, dists = tr.energy(state, options.schedule[-1].kernel)
    err = error_stats([d for ds in dists for d in ds])
    meta = dict(template.meta)
    meta.update({"trained": True, "K": options.K, "subjects": len(subjects),
                 "train_error": err, "betas": state.betas.tolist(), "groups": list(groups),
                 "training_noise_mm": float(noise_mm)})
    model = tr.model_of(state).with_basis(state.V, state.L, meta=meta)
    return {"model": model, "betas": state.betas.copy(), "thetas": [t.copy() for t in state.thetas],
            "train_error": err, "seconds": time.perf_counter() - t0,
            "history": [{"name": h["name"], "energy": float(h["energy"])} for h in state.history]}


def task_pca(template, personalised: list, K, variance: float) -> dict:
    """The baseline model (eq. 25-26) from per-subject K = 1 results: {"model", "info"}."""

    Vs = np.stack([r["model"].V[0] for r in personalised])
    Ls = np.stack([r["model"].L[0] for r in personalised])
    scales = np.array([r["betas"][0, 0] for r in personalised])
    model, info = pca_model(template, Vs, Ls, scales, K=K, variance=variance)
    return {"model": model, "info": info.as_dict()}


def task_fit(model, wire, thetas, size, fit_options, event=None) -> dict:
    """Fit one test subject with the model fixed (engine.fit.subject) from poses `thetas`
    (F, D) and beta_1 = `size` (or, for either, the subject's task_initial_poses result: its
    poses, its frames' median size). Returns the numbers the report needs: per-frame
    distances (m), beta, rmse/mae, seconds."""

    if isinstance(model, dict):        # a task_train / task_pca result
        model = model["model"]
    frames = frames_from_wire(wire)
    beta = model.default_beta()
    beta[0] = _median_size(size)
    t0 = time.perf_counter()
    res = fit_subject(model, frames, init=np.asarray(_first(thetas), float), beta=beta,
                      options=fit_options, cancel=event_token(event), init_label="eval",
                      score_truth=False)
    return {"distances": [np.asarray(d, float) for d in res.distances],
            "beta": np.asarray(res.beta, float), "rmse_mm": res.report["rmse_mm"],
            "mae_mm": res.report["mae_mm"], "seconds": time.perf_counter() - t0,
            "converged": bool(res.report["converged"])}


# ---- the cluster (engine.core.cluster) -----------------------------------------------------
def wait_all(client, futures: dict, progress, cancel, event, t0) -> dict:
    """Wait for every future {key: (future, info)}; progress after each; raise on failure."""

    key_of = {f: key for key, (f, _) in futures.items()}
    results, total = {}, len(futures)
    for f in as_finished(client, list(key_of), cancel, event):
        key = key_of[f]
        info = futures[key][1]
        if f.status != "finished":
            exc = task_error(f)
            if event is not None:
                event.set()
            client.cancel([g for g, k in key_of.items() if k not in results and g is not f])
            if isinstance(exc, Cancelled) or is_cancelled(cancel):
                raise Cancelled()   # (Ctrl-C also reaches local worker processes)
            if isinstance(exc, HandStudioError):
                raise HandStudioError(f"evaluation task {info['task']}: {exc}") from None
            raise HandStudioError(f"evaluation task {info['task']} failed on a Dask worker: "
                                  f"{type(exc).__name__}: {exc}") from None
        results[key] = f
        if progress is not None:
            progress(len(results), total, dict(info, seconds=time.perf_counter() - t0))
    return results


def _first(r):
    """The poses of a task_initial_poses result (a tuple), or `r` itself."""
    return r[0] if isinstance(r, tuple) else r


def _median_size(r) -> float:
    """The median frame size of a task_initial_poses result (a tuple), or `r` itself."""
    return float(np.median(r[1])) if isinstance(r, tuple) else float(r)


def evaluate(dataset_path, components=(1, 2, 3, 4, 5), train_fraction: float = PAPER_TRAIN_FRACTION,
             seed: int = 0, options: EvalOptions = EvalOptions(), scheduler=None,
             progress=None, cancel=None, subjects=None, real=(), real_subjects=None,
             out=None, notice=None) -> Evaluation:
    """Run the protocol on a dataset folder (or on `subjects` = (names, groups, frames)).

    components     : K values (mean counted), e.g. (1, 2, 3, 4, 5) or parse_components("1..5")
    train_fraction : share of subjects used for training (0.6 = the paper's 30 of 50)
    seed           : the split's seed (and the point subsampling's)
    scheduler      : None (LocalCluster, options.n_workers processes x 1 thread), a
                     scheduler address "tcp://host:8786", or a distributed.Client
    real           : folders of real recordings (see load_real), or `real_subjects` =
                     (names, frames): extra test subjects, never trained on, fitted with every
                     model like the test split; reported apart (report["real"]) since they
                     come from another source than the dataset (no ground truth needed: the
                     error is each point's distance to its fitted surface)
    out            : the report folder (or None): every unit of the work is kept in
                     out/units/ as it finishes (engine.jobs.units) and the same call
                     with the same data and settings continues from them; the folder is
                     locked meanwhile (engine.core.folder_lock)
    notice         : notice(text) for a line worth telling (work resumed, a stale lock
                     taken over, local workers capped by the cores)
    Returns an Evaluation (report dict + per-point errors + the Fig. 6/7 model).
    Raises HandStudioError for bad input or a failed task, Cancelled when cancelled.
    """

    t_start = time.perf_counter()
    components = parse_components(components)
    if options.init not in ("auto", "thorough", "rigid"):
        raise HandStudioError(f"init must be 'auto', 'thorough' or 'rigid', got {options.init!r}")
    if options.iterations < 1 or options.repeats < 1:
        raise HandStudioError("iterations and repeats must be at least 1")
    if options.points is not None and options.points < 10:
        raise HandStudioError(f"points per frame must be at least 10, got {options.points}")
    weights = {k: float(getattr(options, k)) for k in ("l_arap", "l_offset")
               if getattr(options, k) is not None}
    if any(not (math.isfinite(v) and v >= 0) for v in weights.values()):
        raise HandStudioError(f"ARAP weights must be finite and >= 0, got {weights}")
    noise = parse_floats(options.noise_sweep)
    if subjects is None:
        names, groups, frames = load_subjects(dataset_path, options, seed)
    else:
        names, groups, frames = subjects
    if real_subjects is None:
        real_names, real_frames = load_real(real, options, seed) if real else ([], [])
    else:
        real_names, real_frames = real_subjects
    train_idx, test_idx = split_subjects(len(frames), train_fraction, seed)
    real_idx = tuple(range(len(frames), len(frames) + len(real_frames)))
    template = load_template()
    fit_opts = default_options(template)
    sched = _stages(options)
    train_fit = replace(fit_opts, schedule=sched)

    def topts(K):
        return TrainOptions(K=K, fit=train_fit, schedule=sched, pcg_iterations=options.pcg_iterations,
                            seed=seed, **weights)

    all_names = list(names) + list(real_names)
    wires = [frames_to_wire(f) for f in list(frames) + list(real_frames)]
    tr_groups = [groups[i] for i in train_idx]
    event_name = f"handstudio-eval-cancel-{uuid.uuid4().hex}"
    n_base = len(train_idx)
    base_Ks = [K for K in components if K <= n_base]

    units = _units(template, wires, all_names, names, groups, train_idx, test_idx, real_idx,
                   components, base_Ks, noise, options, fit_opts, topts, tr_groups, event_name,
                   seed)
    settings = {"components": list(components), "train_fraction": float(train_fraction),
                "seed": int(seed), "real": [str(r) for r in real],
                "options": {k: (list(v) if isinstance(v, tuple) else v)
                            for k, v in asdict(options).items()
                            if k not in ("depth", "n_workers", "processes")}}
    fp = _fingerprint(template, wires, all_names, groups, settings, options.depth)
    if out is None:
        results = _run(units, None, scheduler, options, progress, cancel, event_name, t_start,
                       notice)
    else:

        check_report_folder(out)
        with folder_lock(out, "handstudio eval") as lock:
            if lock.note and notice is not None:
                notice(lock.note)
            store = UnitStore(Path(out) / UNITS, fp, "the evaluation", _check_unit, settings)
            results = _run(units, store, scheduler, options, progress, cancel, event_name,
                           t_start, notice)

    ev = _assemble(results, components, base_Ks, noise, options, names, groups, frames,
                   train_idx, test_idx, train_fraction, seed, template, time.perf_counter() - t_start,
                   dataset_path)
    if real_idx:
        _add_real(ev, results, components, base_Ks, real_names, real_frames, real_idx,
                  [str(p) for p in real])
    return ev


UNITS = "units"             # the report folder's sub-folder of finished units


def _units(template, wires, all_names, names, groups, train_idx, test_idx, real_idx,
           components, base_Ks, noise, options, fit_opts, topts, tr_groups, event_name,
           seed) -> dict:
    """The evaluation's units {key: Unit} in an order that puts every unit after those it
    refers to (engine.jobs.units): the whole graph, so a test fit waits only for its
    own model and the workers stay busy."""

    data = [Data(w, f"frames-{s}") for s, w in enumerate(wires)]
    units = {}
    # 1. initial poses of every frame, from the template (shared by every model)
    for s, w in enumerate(data):
        units[("init", s)] = Unit(task_initial_poses, (template, w, options.init, fit_opts),
                                  {"stage": "initial poses",
                                   "task": f"initial poses of {all_names[s]}",
                                   "subject": all_names[s], "K": None}, name=f"init-{s}")

    def th(s):
        return Ref(("init", s))            # its poses (and sizes) for the tasks

    def fits(model_key, label, K, with_real=True):
        for s in test_idx + (real_idx if with_real else ()):
            kind = "real recording fit" if s in real_idx else "test fit"
            units[("fit", label, s)] = Unit(
                task_fit, (Ref(model_key), data[s], th(s), th(s),
                           fit_opts, event_name),
                {"stage": kind, "task": f"{kind} of {all_names[s]} with {label}",
                 "subject": all_names[s], "K": K}, name=f"fit-{s}")

    # 2. ours at every K, then the test fits with the model fixed
    for K in components:
        units[("train", K)] = Unit(
            task_train, (template, [data[s] for s in train_idx], topts(K),
                         [th(s) for s in train_idx], tr_groups, 0.0, 0, event_name),
            {"stage": "training", "task": f"training ours K={K}", "subject": None, "K": K},
            priority=10, name=f"train-ours-K{K}")
        fits(("train", K), f"ours K={K}", K)
    # 3. baseline: every training subject personalised alone (K = 1), PCA, test fits
    for s in train_idx:
        units[("pers", s)] = Unit(
            task_train, (template, [data[s]], topts(1), [th(s)], [groups[s]], 0.0, 0,
                         event_name),
            {"stage": "baseline personalisation", "task": f"personalising {names[s]} (baseline)",
             "subject": names[s], "K": 1}, priority=10, name=f"personalise-{s}")
    for K in base_Ks + [None]:
        units[("pca", K)] = Unit(
            task_pca, (template, [Ref(("pers", s)) for s in train_idx], K, options.variance),
            {"stage": "baseline PCA", "task": f"baseline PCA K={K or '90%'}", "subject": None,
             "K": K}, priority=5, name=f"pca-K{K}")
        fits(("pca", K), f"baseline K={K}" if K else "baseline K=90%", K)
    # 4. the training-noise sweep (Fig. 4 right)
    for j, sd in enumerate(noise):
        if sd == 0 and options.noise_K in components:
            continue        # the same run as ours at that K (deterministic): reused
        units[("noise", j)] = Unit(
            task_train, (template, [data[s] for s in train_idx], topts(options.noise_K),
                         [th(s) for s in train_idx], tr_groups, sd, seed * 1000 + j,
                         event_name),
            {"stage": "noise sweep", "task": f"training K={options.noise_K} with {sd:g} mm noise",
             "subject": None, "K": options.noise_K}, priority=10, name=f"train-noise{j}")
        fits(("noise", j), f"ours K={options.noise_K} noise={sd:g}mm", options.noise_K,
             with_real=False)
    return units


def _run(units, store, scheduler, options, progress, cancel, event_name, t_start, notice):
    """The units' results on the cluster (engine.jobs.units.run_units); no cluster at
    all when the store holds every one."""

    if store is not None:
        done = store.count(units)
        if done and notice is not None:
            notice(f"resuming: {done} of {len(units)} units of the work finished before "
                   f"({store.folder})")
        if done == len(units):
            return run_units(None, units, store, progress, cancel, None, t_start)
    # the kernels' first calls here, in one thread: in-process (thread) workers would make
    # them at once (engine.fit.kernel_warmup); worker processes then load them from the disk cache
    compile_training_kernels()
    return run_on_cluster(units, store, scheduler, options.n_workers, options.processes,
                          "the evaluation", progress, cancel, event_name, t_start, notice)


def _fingerprint(template, wires, all_names, groups, settings, depth) -> str:
    """A hash of what the evaluation's results depend on: the data as read (every frame's
    points and normals), the subjects' names and groups, the template and the settings."""

    h = hashlib.sha256()
    for k, v in sorted(model_arrays(template).items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(v).tobytes())
    for w in wires:
        h.update(b"subject")
        for pts, nrm, _cam, _src, _pix in w:
            h.update(np.ascontiguousarray(pts).tobytes())
            h.update(b"-" if nrm is None else np.ascontiguousarray(nrm).tobytes())
    h.update(json.dumps([list(all_names), list(groups), settings, repr(depth)],
                        sort_keys=True, default=str).encode())
    return h.hexdigest()[:32]


def _check_unit(key, value) -> None:
    """A finished unit read back has the form its kind gives (raises otherwise)."""

    kind = key[0]
    if kind == "init":
        th, sizes, sec = value
        if np.asarray(th).ndim != 2 or np.asarray(sizes).shape != (len(th),):
            raise ValueError("initial poses of another shape")
        float(sec)
    elif kind in ("train", "pers", "noise"):
        if not isinstance(value["model"], HandModel):
            raise TypeError("no model")
        np.asarray(value["betas"], float)
        [np.asarray(t, float) for t in value["thetas"]]
        float(value["train_error"]["rmse_mm"]), float(value["seconds"])
        [(str(h["name"]), float(h["energy"])) for h in value["history"]]
    elif kind == "pca":
        if not isinstance(value["model"], HandModel):
            raise TypeError("no model")
        int(value["info"]["K"])
    elif kind == "fit":
        [np.asarray(d, float) for d in value["distances"]]
        np.asarray(value["beta"], float)
        float(value["rmse_mm"]), float(value["mae_mm"]), float(value["seconds"])
        bool(value["converged"])
    else:
        raise ValueError(f"unknown unit {kind!r}")
