"""The paper's evaluation protocol, docs/method.md section 5 (Fig. 3, 4, 6, 7).

    ev = evaluate("data/synth3d", components=(1, 2, 3), train_fraction=0.6, seed=0)
    save_evaluation(ev, "report")          # report/report.json + the PNG figures

(evaluate: engine.jobs.evaluation.evaluate; save_evaluation: here).

Protocol (5.3). The dataset's subjects are split by subject (never by frame) into a
training and a test set: `train_fraction` of them (the paper's 30 of 50 = 0.6) for
training, drawn by a seeded permutation. Then

* ours, for every K in `components`: Algorithm 1 (engine.learn.trainer) learns Upsilon = (V_k, L_k)
  with every training subject's beta and poses; every test subject is then fitted with the
  model fixed (engine.fit.subject: poses and beta free) and every test point's residual to
  the fitted surface is kept.
* baseline (5.2, eq. 25-26): every training subject is personalised on its own, as Taylor
  et al. 2014 do, with a free subject-specific mesh and skeleton. In this code base that is
  exactly Algorithm 1 on ONE subject with K = 1: V_1, L_1 are then that subject's mesh V^s
  and skeleton L^s (free, ARAP-regularised to the template, eq. 13/15) and beta_1 its scale
  beta_0^s. engine.learn.baseline.pca_model turns the S personalised hands into a PCA model with
  K components (the mean counted, as the paper counts it) for every K in `components` it can
  have (at most the number of training subjects), and with the K that explains 90 % of the
  training variance; the test subjects are fitted with it exactly as with ours.
* errors: RMSE and MAE (mm) over all test points per model (Fig. 3); the fraction of test
  points under an error threshold vs the threshold (Fig. 4 left) for ours at each K and the
  baseline at its 90 % K; optionally the training-noise sweep (Fig. 4 right): Gaussian noise
  of each listed std added to the training points, ours retrained at K = `noise_K`, tested
  on the clean test subjects.
* Fig. 6: the training subjects' beta of our K = 3 model (or the largest K evaluated)
  projected on their first two principal directions, marker size beta_1, colour by group.
* Fig. 7: offset components k = 2, 3 of that model drawn on the limit surface of its mean
  hand, coloured by the length of each limit-surface vertex's offset |A V_k| (A: the limit
  mesh operator, so the colour is the offset of the surface itself, not of the cage).

Real recordings (`real=`, `handstudio eval --real FOLDER`). Real captures of hands given
besides the dataset are extra test subjects: never trained on, initialised and fitted with
every model (ours at each K, the baseline at each K and at its 90 % K) exactly like the test
split, and reported apart (report["real"], fig3_error_vs_k_real.png, a claim of their own),
since their error has no ground truth behind it: it is each point's distance to its fitted
surface, which is also what the synthetic test error measures.

Initialisation. Every frame's starting pose is found once, from the data and the template
(engine.fit.fast_init.fast_initial_pose, "auto"; the older engine.fit.auto_init.
search_initial_pose, "thorough", ~30x slower; or the rigid-only auto_initialize, "rigid",
which starts every hand open), and reused by every training run and every test fit, so all
models start from the same poses (the paper set them by hand once per recording). Test fits
also start beta_1 at the frame sizes' median the search measured. No ground truth is used.

Running it. engine.jobs.evaluation.evaluate runs the protocol on a Dask cluster (each
piece of work a task, kept as it finishes, continued after an interruption) and
returns an Evaluation; this module holds the protocol's parts: the options, the
split, the frames as plain arrays for the tasks, reading the subjects, the report's
numbers and claims, and saving it.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import folder_lock
from handstudio.engine.core.npz import write_npz_atomic
from handstudio.engine.data.depth import DepthOptions
from handstudio.engine.data.frame import Frame
from handstudio.engine.evaluate import figures as fg
from handstudio.engine.fit.schedules import algorithm1
from handstudio.engine.formats.recording import (SUBJECT_NAME, is_recording, is_recording_file,
                                                 read_dataset, read_subject)
from handstudio.engine.model.hand_model import save_model
from handstudio.engine.surface.loop import surface_for

PAPER_TRAIN_FRACTION = 30 / 50
SATURATION_GAIN = 0.05          # "saturated" once K -> K + 1 improves RMSE by < 5 %
FIGURES = {"error_vs_k": "fig3_error_vs_k.png", "threshold": "fig4_threshold.png",
           "noise": "fig4_noise.png", "beta_scatter": "fig6_beta_scatter.png",
           "offsets": "fig7_offsets.png",
           "error_vs_k_real": "fig3_error_vs_k_real.png"}


@dataclass(frozen=True)
class EvalOptions:
    """Sizes and schedules of an evaluation (the defaults are the paper's protocol with the
    project's fast test-time fit schedule; shrink them for quick runs).

    points        : at most this many points per frame (a seeded random subset), None: all
    max_frames    : at most this many frames per subject, None: all
    iterations, repeats : every Algorithm 1 stage becomes Stage(repeats, iterations) (the
                    paper: 4 x 25); used for ours, the baseline's personalisation and the
                    noise sweep alike
    init          : "auto" (engine.fit.fast_init per frame), "thorough" (the older
                    multi-hypothesis search, ~30x slower) or "rigid" (rigid alignment of
                    the open hand only: worse starts)
    noise_sweep   : training noise std values in mm for Fig. 4 right; () skips it
    noise_K       : K of the noise sweep (the paper's 4)
    variance      : the baseline's variance rule (0.9)
    pcg_iterations: PCG iterations per joint LM step of training
    l_arap, l_offset : ARAP weights of training, eq. (13)+(15) and (14)+(16); None: the
                    engine.learn.trainer.TrainOptions defaults
    n_workers, processes : the default LocalCluster (ignored with a scheduler address)
    depth         : engine.data.depth.DepthOptions for depth-image recordings, None: defaults
                    with max_points = points
    """

    points: int | None = 1000
    max_frames: int | None = None
    iterations: int = 25
    repeats: int = 4
    init: str = "auto"
    noise_sweep: tuple = ()
    noise_K: int = 4
    variance: float = 0.9
    pcg_iterations: int = 40
    l_arap: float | None = None
    l_offset: float | None = None
    n_workers: int = 2
    processes: bool = True
    depth: object = None


@dataclass(frozen=True, eq=False)
class Evaluation:
    """What evaluate() returns.

    report   : JSON-ready dict (numbers, claims, timings; see docs/evaluation.md)
    errors_mm: {model name: (N,) per-point absolute test errors in mm} for "ours K=k",
               "baseline K=k" and "ours K=k noise=x mm"; with real recordings also
               "real ours K=k" and "real baseline K=k"
    betas    : (S_train, K) training subjects' beta of the Fig. 6 model
    groups   : (S_train,) their group labels
    model    : the Fig. 6/7 model (ours, K = 3 or the largest K)
    """

    report: dict
    errors_mm: dict
    betas: np.ndarray
    groups: tuple
    model: object = field(repr=False, default=None)


# ---- parsing helpers (shared with the CLI) ---------------------------------------------------
def parse_components(text) -> tuple:
    """"1..5" -> (1, 2, 3, 4, 5); "1,2,3" -> (1, 2, 3); an int or a sequence of ints too."""
    if isinstance(text, (int, np.integer)):
        ks = [int(text)]
    elif isinstance(text, str):
        t = text.strip()
        try:
            if ".." in t:
                a, b = t.split("..", 1)
                a, b = int(a), int(b)
                if b < a:
                    raise ValueError
                # bounded before a range of b - a numbers is made
                ks = list(range(a, b + 1)) if a >= 1 and b <= 20 else [0]
            else:
                ks = [int(x) for x in t.split(",") if x.strip()]
        except ValueError:
            raise HandStudioError(f"--components: expected a range like 1..5 or a list like "
                                  f"1,2,3, got {text!r}") from None
    else:
        try:
            ks = [int(k) for k in text]
        except (TypeError, ValueError):
            raise HandStudioError(f"components: expected integers, got {text!r}") from None
    if not ks or any(k < 1 for k in ks) or any(k > 20 for k in ks):
        raise HandStudioError(f"components must be integers from 1 to 20, got {text!r}")
    return tuple(sorted(set(ks)))


def parse_floats(text, what: str = "--noise-sweep") -> tuple:
    """"0,1,2,4" -> (0.0, 1.0, 2.0, 4.0) (finite, >= 0)."""
    if text is None or (isinstance(text, str) and not text.strip()):
        return ()
    try:
        vals = [float(x) for x in (text.split(",") if isinstance(text, str) else text)]
    except (TypeError, ValueError):
        raise HandStudioError(f"{what}: expected numbers separated by commas, got {text!r}") from None
    if any(not math.isfinite(v) or v < 0 for v in vals):
        raise HandStudioError(f"{what}: values must be finite and >= 0, got {text!r}")
    return tuple(vals)


def split_subjects(n_subjects: int, train_fraction: float = PAPER_TRAIN_FRACTION,
                   seed: int = 0) -> tuple:
    """(train indices, test indices), sorted, disjoint, by subject; deterministic for a seed.

    round(train_fraction * S) subjects train (at least 1), the rest test (at least 1).
    """
    if n_subjects < 2:
        raise HandStudioError(f"evaluation needs at least 2 subjects (one to train, one to "
                              f"test), the dataset has {n_subjects}")
    if not (0.0 < train_fraction < 1.0):
        raise HandStudioError(f"train fraction must be between 0 and 1 (exclusive), got "
                              f"{train_fraction}")
    n_train = int(min(max(round(train_fraction * n_subjects), 1), n_subjects - 1))
    order = np.random.default_rng(seed).permutation(n_subjects)
    return tuple(sorted(int(i) for i in order[:n_train])), tuple(sorted(int(i) for i in order[n_train:]))


# ---- wire format: frames as plain arrays ---------------------------------------------------
def frames_to_wire(frames) -> list:
    """Frames as plain tuples (points, normals, camera, source, pixels) for Dask tasks (also
    engine.evaluate.joints')."""
    return [(np.ascontiguousarray(f.points), None if f.normals is None else np.ascontiguousarray(f.normals),
             f.camera, f.source, None if f.pixels is None else np.ascontiguousarray(f.pixels))
            for f in frames]


def frames_from_wire(wire) -> list:
    """The frames of frames_to_wire's tuples."""
    return [Frame(p, n, camera=c, source=s, pixels=x) for p, n, c, s, x in wire]


# ---- the protocol ----------------------------------------------------------------------------
def _stages(options: EvalOptions):
    return algorithm1(options.repeats, options.iterations)


def _read_subjects(subs, options: EvalOptions, rng) -> tuple:
    """(names, groups, frames per subject) of recording.Subject objects, subsampled to the
    options; subjects left with no points are dropped."""

    dopts = options.depth or DepthOptions(max_points=options.points)
    names, groups, subjects = [], [], []
    for sub in subs:
        frames = list(sub.frames(dopts))
        if options.max_frames:
            frames = frames[:options.max_frames]
        if options.points:
            frames = [f.subset(np.sort(rng.choice(f.n_points, options.points, replace=False)))
                      if f.n_points > options.points else f for f in frames]
        frames = [f for f in frames if f.n_points > 0]
        if frames:
            names.append(sub.name)
            groups.append(sub.group or "")
            subjects.append(frames)
    return names, groups, subjects


def load_subjects(dataset_path, options: EvalOptions, seed: int = 0) -> tuple:
    """(names, groups, frames per subject) of a dataset folder, subsampled to the options."""

    path = Path(dataset_path)
    if not path.exists():
        raise HandStudioError(f"{path}: dataset folder does not exist")
    return _read_subjects(read_dataset(path), options, np.random.default_rng(seed))


def load_real(paths, options: EvalOptions, seed: int = 0) -> tuple:
    """(names, frames per subject) of real recordings given to the evaluation as extra test
    subjects. Each path is a recording folder (camera.json) or file (.bag, .db3) or a subject folder
    (subject.json, or recordings in its sub-folders: one subject), else a dataset folder (every
    sub-folder a subject). Names are made unique by their folder when they clash."""

    subs = []
    for p in paths:
        p = Path(p)
        if is_recording_file(p):                 # a RealSense .bag / .db3: one subject
            subs.append(read_subject(p))
            continue
        if not p.is_dir():
            raise HandStudioError(f"{p}: real recording folder does not exist")
        if is_recording(p) or (p / SUBJECT_NAME).is_file():
            subs.append(read_subject(p))
        else:
            subs.extend(read_dataset(p))
    names, _, frames = _read_subjects(subs, options, np.random.default_rng(seed + 7919))
    if len(frames) < len(subs):
        raise HandStudioError("a real recording has no hand points after segmentation: "
                              + ", ".join(s.name for s in subs if s.name not in names))
    seen = {}
    out = []
    for sub, n in zip(subs, names):
        seen[n] = seen.get(n, 0) + 1
        out.append(n if seen[n] == 1 else f"{n} ({sub.path})")
    return out, frames


# ---- the report ------------------------------------------------------------------------------
def _errors(results, label, test_idx):
    d = [np.concatenate([np.asarray(x, float).ravel() for x in results[("fit", label, s)]["distances"]])
         for s in test_idx]
    return np.abs(np.concatenate(d)) * 1000.0


AUC_MAX_MM = 10.0


def _stats(e_mm) -> dict:
    t = np.linspace(0.0, AUC_MAX_MM, 201)
    auc = float(np.mean(np.searchsorted(np.sort(e_mm), t, side="right") / max(e_mm.size, 1)))
    return {"auc_10mm": auc, "rmse_mm": float(np.sqrt(np.mean(e_mm ** 2))), "mae_mm": float(np.mean(e_mm)),
            "median_mm": float(np.median(e_mm)), "within_2mm": float(np.mean(e_mm <= 2)),
            "within_5mm": float(np.mean(e_mm <= 5)), "within_10mm": float(np.mean(e_mm <= 10)),
            "n_points": int(e_mm.size)}


def saturation(Ks, rmse, gain: float = SATURATION_GAIN) -> dict:
    """Relative RMSE improvement from each K to the next and the first K after which it
    falls below `gain` (None: it never does in the range)."""
    Ks = list(Ks)
    steps = []
    for a, b, ea, eb in zip(Ks[:-1], Ks[1:], rmse[:-1], rmse[1:]):
        steps.append({"from_K": int(a), "to_K": int(b), "relative_gain": float((ea - eb) / ea)})
    sat = next((s["from_K"] for s in steps if s["relative_gain"] < gain), None)
    return {"steps": steps, "saturates_at_K": sat, "gain_threshold": gain}


def _synthetic_summary(dataset_path):
    """{"kind", "noise_mm"} from a `handstudio synth` dataset's synth.json, else None."""
    if dataset_path is None:
        return None
    p = Path(dataset_path) / "synth.json"
    try:
        d = json.loads(p.read_text()) if p.is_file() and p.stat().st_size < 1 << 20 else None
    except (OSError, ValueError):
        return None
    if not isinstance(d, dict) or d.get("format") != "handstudio-synthetic":
        return None
    kind, noise = d.get("kind"), d.get("noise_mm")
    return {"kind": kind if isinstance(kind, str) else None,
            "noise_mm": float(noise) if isinstance(noise, (int, float)) else None}


def _assemble(results, components, base_Ks, noise, options, names, groups, frames,
              train_idx, test_idx, train_fraction, seed, template, seconds,
              dataset_path=None) -> Evaluation:
    errors, ours, base = {}, {}, {}
    for K in components:
        lab = f"ours K={K}"
        errors[lab] = e = _errors(results, lab, test_idx)
        tr = results[("train", K)]
        ours[K] = dict(_stats(e), train_rmse_mm=tr["train_error"]["rmse_mm"],
                       train_seconds=tr["seconds"],
                       fit_seconds=float(sum(results[("fit", lab, s)]["seconds"] for s in test_idx)))
    for K in base_Ks + [None]:
        lab = f"baseline K={K}" if K else "baseline K=90%"
        info = results[("pca", K)]["info"]
        e = _errors(results, lab, test_idx)
        name = f"baseline K={info['K']}"
        errors[name] = e
        base[K or "90%"] = dict(_stats(e), K=info["K"], explained_variance=info["explained"],
                                fit_seconds=float(sum(results[("fit", lab, s)]["seconds"]
                                                      for s in test_idx)))
    b90 = base["90%"]
    pers = [results[("pers", s)] for s in train_idx]
    sweep = []
    for j, sd in enumerate(noise):
        reused = ("noise", j) not in results
        lab = f"ours K={options.noise_K}" if reused else f"ours K={options.noise_K} noise={sd:g}mm"
        e = _errors(results, lab, test_idx)
        errors[f"ours K={options.noise_K} noise={sd:g} mm"] = e
        tr = results[("train", options.noise_K) if reused else ("noise", j)]
        sweep.append(dict(_stats(e), noise_mm=float(sd), K=options.noise_K,
                          train_rmse_mm=tr["train_error"]["rmse_mm"], reused_clean_run=reused))
    figK = 3 if 3 in components else max(components)
    fig_train = results[("train", figK)]
    Ks = list(components)
    o_rmse = [ours[K]["rmse_mm"] for K in Ks]
    synthetic = _synthetic_summary(dataset_path)
    claims = _claims(ours, base, b90, Ks, sweep, synthetic)
    report = {
        "kind": REPORT_KIND, "version": 1,
        "paper": "Khamis et al. CVPR 2015, section 5 (Fig. 3, 4, 6, 7)",
        "dataset": {"subjects": len(frames), "frames": int(sum(len(f) for f in frames)),
                    "points": int(sum(fr.n_points for f in frames for fr in f)),
                    "names": list(names), "groups": list(groups),
                    "path": None if dataset_path is None else str(dataset_path),
                    "synthetic": synthetic},
        "split": {"seed": int(seed), "train_fraction": float(train_fraction),
                  "train": [names[i] for i in train_idx], "test": [names[i] for i in test_idx]},
        "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(options).items()
                    if k != "depth"},
        "components": Ks,
        "ours": {str(K): v for K, v in ours.items()},
        "baseline": {str(K): v for K, v in base.items()},
        "baseline_personalisation": {
            "method": "Algorithm 1 on one subject with K = 1 (free mesh V^s and skeleton L^s, "
                      "ARAP to the template; scale beta_0^s = beta_1), as Taylor et al. 2014",
            "train_rmse_mm": [float(r["train_error"]["rmse_mm"]) for r in pers],
            "scales": [float(r["betas"][0, 0]) for r in pers],
            "seconds": [float(r["seconds"]) for r in pers]},
        "noise_sweep": sweep,
        "saturation": saturation(Ks, o_rmse),
        "baseline_saturation": saturation(base_Ks, [base[K]["rmse_mm"] for K in base_Ks]),
        "fig6": {"K": figK, "subjects": [names[i] for i in train_idx],
                 "groups": [groups[i] for i in train_idx],
                 "betas": np.asarray(fig_train["betas"]).tolist()},
        "claims": claims,
        "seconds": float(seconds),
        "timing": _timing(results, frames, train_idx, test_idx, components, seconds),
    }
    return Evaluation(report=report, errors_mm=errors, betas=np.asarray(fig_train["betas"]),
                      groups=tuple(groups[i] for i in train_idx), model=fig_train["model"])


def _add_real(ev: Evaluation, results, components, base_Ks, names, frames, real_idx, paths):
    """Put the real recordings' fits into the Evaluation: report["real"], its claim, and
    the per-point errors as "real ours K=k" / "real baseline K=k"."""
    ours, base = {}, {}
    for K in components:
        ev.errors_mm[f"real ours K={K}"] = e = _errors(results, f"ours K={K}", real_idx)
        ours[str(K)] = _stats(e)
    for K in base_Ks + [None]:
        lab = f"baseline K={K}" if K else "baseline K=90%"
        e = _errors(results, lab, real_idx)
        Kb = results[("pca", K)]["info"]["K"]
        ev.errors_mm[f"real baseline K={Kb}"] = e
        base[str(K) if K else "90%"] = dict(_stats(e), K=Kb)
    rep = ev.report
    rep["real"] = {
        "subjects": list(names), "paths": paths, "frames": int(sum(len(f) for f in frames)),
        "points": int(sum(fr.n_points for f in frames for fr in f)),
        "error": "each point's distance to its fitted surface, mm (no ground truth needed)",
        "ours": ours, "baseline": base,
        "fit_seconds": float(sum(r["seconds"] for k, r in results.items()
                                 if k[0] == "fit" and k[2] in real_idx))}
    Kc = 3 if 3 in components else max(components)
    o, b = ours[str(Kc)], base["90%"]
    rep["claims"].append({
        "claim": f"on the real recordings too, ours at K={Kc} fits closer than the baseline at "
                 f"its 90%-variance K (K={b['K']}) (RMSE of point-to-surface distance)",
        "ours_rmse_mm": o["rmse_mm"], "baseline_rmse_mm": b["rmse_mm"],
        "ours_mae_mm": o["mae_mm"], "baseline_mae_mm": b["mae_mm"],
        "holds": bool(o["rmse_mm"] < b["rmse_mm"])})


def _timing(results, frames, train_idx, test_idx, components, seconds) -> dict:
    """Task seconds (summed over workers) per kind of work, and the wall clock."""
    init = sum(results[("init", s)][2] for s in range(len(frames)))
    n_frames = sum(len(f) for f in frames)
    kinds = {"initial_poses": init,
             "training_ours": sum(results[("train", K)]["seconds"] for K in components),
             "baseline_personalisation": sum(results[("pers", s)]["seconds"] for s in train_idx),
             "noise_sweep_training": sum(r["seconds"] for k, r in results.items() if k[0] == "noise"),
             "test_fits": sum(r["seconds"] for k, r in results.items()
                              if k[0] == "fit" and k[2] < len(frames))}     # real ones apart
    return {"wall_seconds": float(seconds), "task_seconds": {k: float(v) for k, v in kinds.items()},
            "initial_pose_seconds_per_frame": float(init / max(n_frames, 1)),
            "test_fit_seconds_per_frame": float(kinds["test_fits"] / max(
                sum(len(frames[k[2]]) for k in results if k[0] == "fit" and k[2] < len(frames)), 1)),
            "training_seconds_per_K": {str(K): float(results[("train", K)]["seconds"])
                                       for K in components}}


def _claims(ours, base, b90, Ks, sweep, synthetic=None) -> list:
    """The paper's claims, each with what this run measured and whether it holds."""
    out = []
    Kc = 3 if 3 in ours else max(ours)
    o = ours[Kc]["rmse_mm"]
    out.append({"claim": f"ours at K={Kc} beats the baseline at its 90%-variance K "
                         f"(K={b90['K']}) on test RMSE",
                "ours_rmse_mm": o, "baseline_rmse_mm": b90["rmse_mm"],
                "holds": bool(o < b90["rmse_mm"]),
                "relative_difference": float((b90["rmse_mm"] - o) / b90["rmse_mm"])})
    for K in Ks:
        if K in base:
            out.append({"claim": f"ours beats the baseline at the same K={K} (RMSE)",
                        "ours_rmse_mm": ours[K]["rmse_mm"], "baseline_rmse_mm": base[K]["rmse_mm"],
                        "holds": bool(ours[K]["rmse_mm"] < base[K]["rmse_mm"])})
    if 1 in ours:
        out.append({"claim": f"ours with K=1 already beats the baseline at its 90% K "
                             f"(K={b90['K']}) on the Fig. 4 curve (area under the fraction-"
                             f"within-threshold curve over 0..{AUC_MAX_MM:g} mm)",
                    "ours_auc": ours[1]["auc_10mm"], "baseline_auc": b90["auc_10mm"],
                    "ours_within_2mm": ours[1]["within_2mm"],
                    "baseline_within_2mm": b90["within_2mm"],
                    "holds": bool(ours[1]["auc_10mm"] > b90["auc_10mm"])})
    sat = saturation(Ks, [ours[K]["rmse_mm"] for K in Ks])
    s = sat["saturates_at_K"]
    if len(Ks) < 2:
        verdict = None
    elif s is not None:
        verdict = bool(2 <= s <= 3)
    else:       # no small gain in range: fails only if the range reaches past K = 3
        verdict = False if max(Ks) >= 4 else None
    out.append({"claim": "ours saturates near K = 2..3 (K -> K+1 improves test RMSE by < 5 % "
                         "from there on)",
                "saturates_at_K": s, "steps": sat["steps"], "holds": verdict})
    if Kc == 3:
        clean3d = bool(synthetic and synthetic.get("kind") == "3d"
                       and not synthetic.get("noise_mm"))
        out.append({"claim": "noise-free 3D test RMSE under 1.5 mm at K = 3 (issue 5 goal; "
                             "judged on noise-free synthetic 3D data only)",
                    "ours_rmse_mm": o, "holds": bool(o < 1.5) if clean3d else None})
    if len(sweep) >= 2:
        r = [p["rmse_mm"] for p in sweep]
        out.append({"claim": "test error grows gracefully with training noise (Fig. 4 right)",
                    "rmse_mm": r, "noise_mm": [p["noise_mm"] for p in sweep],
                    "holds": None})
    return out


def claims_text(report: dict) -> list:
    """One line per claim: 'HOLDS' / 'FAILS' / 'n/a' and the numbers."""
    lines = []
    for c in report["claims"]:
        verdict = {True: "HOLDS", False: "FAILS", None: "n/a"}[c["holds"]]
        def fmt(v):
            if isinstance(v, float):
                return f"{v:.3g}"
            if isinstance(v, list):
                return "[" + ", ".join(fmt(x) for x in v) + "]"
            return str(v)
        nums = ", ".join(f"{k}={fmt(v)}" for k, v in c.items()
                         if k not in ("claim", "holds", "steps"))
        lines.append(f"[{verdict}] {c['claim']}: {nums}")
    return lines


# ---- writing the report ----------------------------------------------------------------------
def _offset_items(model, level: int = 2):
    surf = surface_for(model)
    A, F, _, _ = surf.limit_mesh_operator(level)
    mean = np.asarray(A @ model.V[0])
    items, titles = [], []
    for k in (1, 2):
        if k < model.K:
            mag = np.linalg.norm(np.asarray(A @ model.V[k]), axis=1) * 1000.0
            items.append((mean, F, mag))
            titles.append(f"k = {k + 1}")
    return items, titles


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


REPORT_KIND = "handstudio-eval"


def check_report_folder(out, kind: str = REPORT_KIND, names=None) -> None:
    """A report folder may be written only if the files the report writes there are an
    earlier report's: its report.json of `kind`, or none of them at all (a figure, a
    table or a model of someone else's is never replaced). names: the report's other files
    (default: the evaluation's, errors.npz, the figures, model_ours_K*.npz)."""

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise HandStudioError(f"{out}: exists and is not a folder (the report is a folder)")
    if not out.is_dir():
        return
    rep = out / "report.json"
    if rep.exists() or rep.is_symlink():
        try:
            if not rep.is_file() or rep.stat().st_size > 256 << 20:
                raise ValueError("not a regular file of a plausible size")
            doc = json.loads(rep.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise HandStudioError(f"{rep}: exists and is not a HandStudio report ({exc}); give "
                                  f"another report folder, or remove it") from None
        if not isinstance(doc, dict) or doc.get("kind") != kind:
            raise HandStudioError(f"{rep}: exists and is not the report of this command "
                                  f"(kind {doc.get('kind') if isinstance(doc, dict) else None!r}); "
                                  f"give another report folder, or remove it")
        return
    if names is None:
        names = ["errors.npz", *FIGURES.values()]
        names += [q.name for q in out.glob("model_ours_K*.npz")]
    for n in names:
        q = out / n
        if q.exists() or q.is_symlink():
            raise HandStudioError(f"{q}: exists and is not from a report of this command (no "
                                  f"report.json beside it); give another report folder, or "
                                  f"remove it")


def save_evaluation(ev: Evaluation, out, surface_level: int = 2) -> dict:
    """Write folder `out`: report.json, errors.npz (per-point test errors in mm per model,
    plain arrays) and the figures FIGURES (Fig. 7 on the limit mesh of `surface_level`).
    Returns {figure: path} (also in report.json, by file name). A folder holding files of
    these names that are not an earlier report's is refused (check_report_folder)."""

    check_report_folder(out)
    with folder_lock(out, "handstudio eval"):
        return _save_evaluation(ev, Path(out), surface_level)


def _save_evaluation(ev: Evaluation, out: Path, surface_level: int) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    rep = ev.report
    Ks = rep["components"]
    figs = {}
    curves = {"ours": (Ks, [rep["ours"][str(K)]["rmse_mm"] for K in Ks])}
    bK = [int(k) for k in rep["baseline"] if k != "90%"]
    if bK:
        curves["baseline"] = (bK, [rep["baseline"][str(K)]["rmse_mm"] for K in bK])
    mae = {"ours": (Ks, [rep["ours"][str(K)]["mae_mm"] for K in Ks])}
    if bK:
        mae["baseline"] = (bK, [rep["baseline"][str(K)]["mae_mm"] for K in bK])
    figs["error_vs_k"] = fg.plot_error_vs_k({f"{m}/RMSE": c for m, c in curves.items()} |
                                            {f"{m}/MAE": c for m, c in mae.items()},
                                            "test error (mm)", out / FIGURES["error_vs_k"],
                                            title="Fig. 3: test error vs K")
    b90 = rep["baseline"]["90%"]["K"]
    thr = {f"ours K={K}": ev.errors_mm[f"ours K={K}"] for K in Ks}
    thr[f"baseline K={b90} (90%)"] = ev.errors_mm[f"baseline K={b90}"]
    top = float(np.percentile(np.concatenate(list(thr.values())), 99.5))
    max_mm = float(min(20.0, max(2.0, np.ceil(1.5 * top))))
    figs["threshold"] = fg.plot_threshold_curves(thr, out / FIGURES["threshold"], max_mm=max_mm,
                                                 title="Fig. 4: points under the error threshold")
    if rep["noise_sweep"]:
        sw = rep["noise_sweep"]
        figs["noise"] = fg.plot_noise_sweep(
            [p["noise_mm"] for p in sw], {f"ours K={sw[0]['K']} RMSE": [p["rmse_mm"] for p in sw],
                                          f"ours K={sw[0]['K']} MAE": [p["mae_mm"] for p in sw]},
            out / FIGURES["noise"], ylabel="test error (mm)",
            title="Fig. 4 right: training noise")
    figs["beta_scatter"] = fg.plot_beta_scatter(ev.betas, list(ev.groups), out / FIGURES["beta_scatter"],
                                                title=f"Fig. 6: training subjects' beta "
                                                      f"(ours, K={rep['fig6']['K']})")
    real = rep.get("real")
    if real:
        rc = {"ours/RMSE": (Ks, [real["ours"][str(K)]["rmse_mm"] for K in Ks]),
              "ours/MAE": (Ks, [real["ours"][str(K)]["mae_mm"] for K in Ks])}
        if bK:
            rc["baseline/RMSE"] = (bK, [real["baseline"][str(K)]["rmse_mm"] for K in bK])
            rc["baseline/MAE"] = (bK, [real["baseline"][str(K)]["mae_mm"] for K in bK])
        figs["error_vs_k_real"] = fg.plot_error_vs_k(
            rc, "point-to-surface error (mm)", out / FIGURES["error_vs_k_real"],
            title=f"Fig. 3 on real recordings ({_count(len(real['subjects']), 'subject')}, "
                  f"{_count(real['frames'], 'frame')})")
    if ev.model is not None and ev.model.K >= 2:
        items, titles = _offset_items(ev.model, surface_level)
        figs["offsets"] = fg.plot_offset_components(items, titles, out / FIGURES["offsets"])
    figs = {k: str(Path(v)) for k, v in figs.items()}
    rep = dict(rep, figures={k: Path(v).name for k, v in figs.items()})
    if ev.model is not None:
        name = f"model_ours_K{ev.model.K}.npz"
        save_model(ev.model, out / name)
        rep["model"] = name
    write_npz_atomic(out / "errors.npz", {k.replace(" ", "_"): np.asarray(v, float)
                                          for k, v in ev.errors_mm.items()})

    atomic_write_bytes(out / "report.json", json.dumps(rep, indent=2, default=float).encode())
    return figs
