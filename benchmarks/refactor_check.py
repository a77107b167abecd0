"""Same results before and after a refactoring of the solvers (issue 21, items 1-3).

    python -m benchmarks.refactor_check --out OUT.npz [--dask]
    python -m benchmarks.refactor_check --compare BASE.npz --out OUT.npz

Runs, on the code installed in this interpreter:
  fit    `handstudio fit examples/sr305-right-open-hand` (a child process, default options):
         the fitted poses, beta, RMSE and MAE from its result file and report;
  train  `handstudio synth` (2 subjects x 2 frames, 3d, 300 points, seed 3) then
         `handstudio train` on it (K = 2, Algorithm 1 with 1 repeat x 3 iterations, so every
         stage kind runs: model fixed, model free, skin weights free; --threads 2):
         the learned model's V, L, skin weights and the training's betas; with --dask the
         same training on a local Dask cluster of 2 workers too (train_dask);
  ik     engine.fit.ik.solve_ik on the template: every fingertip and two inner joints,
         towards a reachable point (the joint in another pose) and a point out of reach,
         from a bent pose: the new theta, the distance and the iterations;
  pose   Personalizer.fit with a synthetic subject's true model (K = 1) on one of its 2.5D
         frames (benchmarks._fitdata) from the true pose perturbed: poses, beta, energy,
         the energy history.
Every array goes to OUT.npz. With --compare, each group's largest absolute difference to
BASE.npz (and whether the shapes and iteration counts match) is printed. Prints one JSON
line at the end (the summary, or the differences).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _cli(*args, cwd=None) -> None:
    cmd = [sys.executable, "-c", "from handstudio.app.cli import main; raise SystemExit(main())",
           *map(str, args)]
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if out.returncode != 0:
        raise SystemExit(f"refactor_check: {' '.join(map(str, args[:2]))} failed:\n{out.stderr}")


def run_fit(tmp: Path) -> dict:
    res, rep = tmp / "fit.npz", tmp / "fit.json"
    _cli("fit", REPO / "examples" / "sr305-right-open-hand", "--out", res, "--report", rep)
    d = np.load(res, allow_pickle=False)
    r = json.loads(rep.read_text())
    out = {"fit.thetas": d["thetas"], "fit.beta": d["beta"]}
    for key in ("rmse_mm", "mae_mm"):
        vals = _find(r, key)
        if vals:
            out[f"fit.{key[:-3]}"] = np.array(vals, float)
    return out


def _find(obj, key) -> list:
    """Every number stored under `key` anywhere in a JSON object (depth first)."""
    found = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k == key and isinstance(v, (int, float)):
                found.append(float(v))
            else:
                found.extend(_find(v, key))
    elif isinstance(obj, list):
        for v in obj:
            found.extend(_find(v, key))
    return found


def run_train(tmp: Path, dask: bool) -> dict:
    data = tmp / "data"
    _cli("synth", data, "--subjects", 2, "--frames", 2, "--kind", "3d", "--points", 300,
         "--seed", 3, "--quiet")
    out = {}
    runs = [("train", ["--threads", 2])] + ([("train_dask", ["--workers", 2])] if dask else [])
    for name, extra in runs:
        model = tmp / f"{name}.npz"
        _cli("train", data, "--components", 2, "--out", model, "--iterations", 3,
             "--repeats", 1, "--points", 300, "--quiet", *extra)
        from handstudio.engine.model.hand_model import load_model
        m = load_model(model)
        out[f"{name}.V"] = m.V
        out[f"{name}.L"] = m.L
        out[f"{name}.weights"] = m.weights
        out[f"{name}.betas"] = np.array(m.meta["betas"], float)
        out[f"{name}.energy"] = np.array([h["energy"] for h in m.meta["history"]], float)
    return out


def run_ik() -> dict:
    from handstudio.engine.fit.ik import chain_dofs, fingertips, solve_ik
    from handstudio.engine.model.kinematics import posed_joints
    from handstudio.engine.model.template import load_template

    model = load_template()
    lo = np.where(np.isfinite(model.theta_min), model.theta_min, 0.0)
    hi = np.where(np.isfinite(model.theta_max), model.theta_max, 0.0)
    bent = model.zero_pose() + 0.0
    bent[6:] = (lo + 0.3 * (hi - lo))[6:]
    bent[5] = 0.5
    joints = list(fingertips(model))
    thetas, dists, iters = [], [], []
    for j in joints + [int(model.parents[joints[1]]), int(model.parents[joints[3]])]:
        chain = chain_dofs(model, j)
        goal = bent.copy()
        goal[chain] = (lo + 0.7 * (hi - lo))[chain]        # the chain alone moved: reachable
        centre = posed_joints(model, bent)[j]
        for target in (posed_joints(model, goal)[j], centre + np.array([0.3, 0.2, -0.1])):
            for restart in (True, False):
                r = solve_ik(model, bent, j, target, restart=restart)
                thetas.append(r.theta)
                dists.append(r.distance)
                iters.append(r.iterations)
    return {"ik.thetas": np.array(thetas), "ik.distance": np.array(dists),
            "ik.iterations": np.array(iters, float)}


def run_pose_fit() -> dict:
    from benchmarks._fitdata import perturbed_init, synthetic_frame, synthetic_subject, true_pose
    from handstudio.engine.fit.personalize import Personalizer
    from handstudio.engine.fit.subject import default_options

    _, true_model, _ = synthetic_subject(5, "woman")
    thetas, betas, energies, hist, iters = [], [], [], [], []
    for k, gesture in enumerate(("open", "pinch")):
        th = true_pose(true_model, 50 + k, gesture)
        frame = synthetic_frame(true_model, th, 600, seed=k)
        th0 = perturbed_init(true_model, th, 8.0, 8.0, 0.01, seed=70 + k)
        rep = Personalizer(true_model, default_options(true_model)).fit([frame], th0, None)
        thetas.append(rep.state.thetas[0])
        betas.append(rep.state.beta)
        energies.append(rep.energy)
        hist.extend(e for _, e in rep.history)
        iters.append(rep.iterations)
    return {"pose.thetas": np.array(thetas), "pose.beta": np.array(betas),
            "pose.energy": np.array(energies), "pose.history": np.array(hist),
            "pose.iterations": np.array(iters, float)}


def compare(base: dict, new: dict) -> dict:
    """Per group: the largest absolute and relative difference, which array has it, and
    each array's own largest absolute difference."""
    groups = {}
    for k in sorted(set(base) | set(new)):
        g = k.split(".")[0]
        row = groups.setdefault(g, {"max_abs_diff": 0.0, "max_rel_diff": 0.0, "worst": None,
                                    "shapes_match": True, "missing": [], "per_array": {}})
        if k not in base or k not in new:
            row["missing"].append(k)
            continue
        a, b = np.asarray(base[k], float), np.asarray(new[k], float)
        if a.shape != b.shape:
            row["shapes_match"] = False
            row.setdefault("shape_diff", []).append([k, list(a.shape), list(b.shape)])
            continue
        if a.size == 0:
            continue
        d = float(np.max(np.abs(a - b)))
        rel = float(np.max(np.abs(a - b) / np.maximum(np.abs(a), 1e-300)))
        row["per_array"][k] = d
        if d > row["max_abs_diff"]:
            row["max_abs_diff"], row["worst"] = d, k
        row["max_rel_diff"] = max(row["max_rel_diff"], rel if d > 0 else 0.0)
    return groups


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True, help="arrays of this run (.npz)")
    ap.add_argument("--compare", default=None, help="a previous run's arrays to compare with")
    ap.add_argument("--dask", action="store_true", help="also train on a local Dask cluster")
    ap.add_argument("--only", default="fit,train,ik,pose")
    args = ap.parse_args(argv)
    only = set(args.only.split(","))
    arrays = {}
    with tempfile.TemporaryDirectory(prefix="refactor-check-") as tmp:
        tmp = Path(tmp)
        if "ik" in only:
            arrays.update(run_ik())
        if "pose" in only:
            arrays.update(run_pose_fit())
        if "fit" in only:
            arrays.update(run_fit(tmp))
        if "train" in only:
            arrays.update(run_train(tmp, args.dask))
    np.savez(args.out, **arrays)
    if args.compare:
        base = dict(np.load(args.compare, allow_pickle=False))
        out = {"compare": compare(base, arrays), "base": os.path.abspath(args.compare)}
    else:
        out = {k: (float(v) if np.ndim(v) == 0 else list(np.shape(v))) for k, v in arrays.items()}
    out["loadavg"] = list(os.getloadavg())
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
