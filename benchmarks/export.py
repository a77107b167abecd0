"""Exporting the rigged, baked hand as GLB: time and peak memory, today's against the previous
implementation (issue 26: a level-5 GLB took 15 s and 1.77 GB; goal <= 3 s, <= 300 MB).

    python -m benchmarks.export [--levels 5] [--repeat 1] [--input RESULT] [--no-previous]

Input: a fit result (--input, e.g. from `handstudio fit ... --out fit.npz`), or by default
one made here without fitting: the shipped model, beta off its mean, one fitted-looking pose
and a few points on that posed surface (an export reads only the model, beta and the
pose; the points only go into the parameters formats).

Runs, each in a child process of its own (so its peak resident size, VmHWM, is its own),
--repeat times each, at every --levels level:
  cli        `handstudio export INPUT --out X.glb --level L` (the console script's main()
             in a fresh interpreter): wall time of the whole command (interpreter start,
             imports, numba's kernels loaded from its cache) and its own peak RSS (VmHWM at
             its exit): the figures the goal is about;
  new        engine.files.export.export(...) in a warm process: the call's time, its peak
             RSS and the RSS before it; also with one bake thread (new-1thread);
  previous   the implementation before issue 26, kept below as the baseline: the limit
             operator A (N, M) built by `level` rounds of engine.surface.topology.subdivide
             (the subdivision matrices made and dropped each round) and a stencil per vertex,
             X = A V, normals from LoopSurface.evaluate, the skin weights alpha~ = A alpha as
             a dense (N, B) array reduced in numpy (argsort, a Python loop over bones), the
             arrays cast to float32, then the GLB joined into bytes by pygltflib
             (set_binary_blob, save_to_bytes: two more copies) and written. The document
             (nodes, skin, animation) is assembled by the same code for both.
Both GLBs are read back (tests.glb_reader.read_glb_arrays) and compared: positions, normals, indices,
joints and the inverse bind matrices equal, weights equal to float32 rounding; the
numbers of differing rows are printed. Kernels are compiled (or loaded) before any timed
run by one untimed export in each child. The machine's load average is printed before and
after; the children are not pinned and run with the thread variables as the user had
them (benchmarks.user_env; the bake uses up to engine.files.export.BAKE_THREADS threads;
the CPUs this process may use are printed). Prints one JSON line at the end.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import user_env

GOAL_S = 3.0
GOAL_MB = 300.0                 # 10^6 bytes; RSS figures below are MiB (2^20 bytes)
GOAL_MIB = GOAL_MB * 1e6 / 2 ** 20


def _status_mib(key: str) -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


# ---------------------------------------------------------------------------------------
# the previous implementation (before issue 26), the baseline
# ---------------------------------------------------------------------------------------
def previous_limit_mesh_operator(surf, level: int):
    """LoopSurface.limit_mesh_operator as it was: `level` rounds of subdivide (each building
    its subdivision matrix and topology), fine_corners of every fine face, then a stencil
    per vertex and the (N, M) operator A."""
    import numpy as np

    from handstudio.engine.surface.topology import subdivide

    F, M, T = surf.faces, surf.n_vertices, len(surf.faces)
    for _ in range(level):
        sd = subdivide(F, M)
        F, M = sd.faces, sd.S.shape[0]
    corners = surf.fine_corners(level)
    face0 = np.repeat(np.arange(T), len(F) // T)
    first = np.full(M, -1, dtype=np.int64)
    flat = F.ravel()
    order = np.arange(len(flat))[::-1]
    first[flat[order]] = order
    vf, vc = first // 3, first % 3
    f0, b0 = face0[vf], corners[vf, vc]
    A = surf.stencil_matrix(surf.stencils(f0, b0, order=1))
    return A, F, f0, b0


def previous_skin_weights(A, weights, n, parents, groups):
    """baked_skin_weights as it was: dense (N, B) numpy arrays."""
    import numpy as np

    Wb = np.clip(np.asarray(A @ np.asarray(weights, float)), 0.0, None)
    N, B = Wb.shape
    G = np.zeros((B, B))
    G[np.arange(B), np.asarray(groups)] = 1.0
    Wb = Wb @ G
    n_keep = min(n, B)
    top = np.argsort(-Wb, axis=1, kind="stable")[:, :n_keep]
    w = np.take_along_axis(Wb, top, axis=1)
    parents = np.asarray(parents)
    kept = np.zeros((N, B), bool)
    np.put_along_axis(kept, top, w > 0, axis=1)
    dropped = Wb * ~kept
    for b in range(B - 1, -1, -1):
        p = parents[b]
        if p < 0:
            continue
        move = dropped[:, b] > 0
        if not move.any():
            continue
        to_kept = move & kept[:, p]
        slot = np.argmax(top == p, axis=1)
        w[to_kept, slot[to_kept]] += dropped[to_kept, b]
        up = move & ~kept[:, p]
        dropped[up, p] += dropped[up, b]
        dropped[move, b] = 0.0
    order = np.argsort(-w, axis=1, kind="stable")
    top = np.take_along_axis(top, order, axis=1)
    w = np.take_along_axis(w, order, axis=1)
    w = w / w.sum(1, keepdims=True)
    return np.where(w > 0, top, 0).astype(np.int64), w


def previous_write_glb(path, model, beta, theta, level: int, extras: dict) -> None:
    """write_glb as it was (bake_hand with A, float32 copies, pygltflib's bytes, joined)."""
    import numpy as np

    from handstudio.engine.core.atomic_file import atomic_write_bytes
    from handstudio.engine.files import export as ex
    from handstudio.engine.model.kinematics import shape_mesh
    from handstudio.engine.surface.loop import surface_for

    beta = np.asarray(beta, float)
    surf = surface_for(model)
    A, F, f0, b0 = previous_limit_mesh_operator(surf, level)
    V = shape_mesh(model, beta)
    X = np.asarray(A @ V)
    normals = surf.evaluate(f0, b0, V).normals
    joints, w = previous_skin_weights(A, model.weights, ex.N_INFLUENCES, model.parents,
                                      ex.rigid_groups(model))
    Fm = ex.GLTF_FROM_ENGINE
    pos = (X @ Fm.T).astype(np.float32)
    nrm = normals @ Fm.T
    nrm = (nrm / np.linalg.norm(nrm, axis=1, keepdims=True)).astype(np.float32)
    w32 = w.astype(np.float32)
    w32[:, 0] += np.float32(1.0) - w32.sum(1, dtype=np.float32)
    small = len(pos) < 65535
    baked = {"pos": pos, "nrm": nrm, "jnt": joints.astype(np.uint16), "wgt": w32,
             "tri": F.astype(np.uint16 if small else np.uint32).reshape(-1),
             "idx_ctype": ex._USHORT if small else ex._UINT}
    doc, blob = ex._gltf_document(model, beta, theta, level, "animation",
                                  Path(path).stem or "hand", extras, baked=baked)
    del baked, pos, nrm, w32, joints, w, X, A
    data = blob.bytes()                       # the old _Blob held bytes, joined here
    doc.set_binary_blob(data)
    atomic_write_bytes(path, b"".join(doc.save_to_bytes()))


# ---------------------------------------------------------------------------------------
# children
# ---------------------------------------------------------------------------------------
def child(kind: str, inp: str, out: str, level: int, threads: int | None) -> dict:
    os.environ.clear()                       # the thread variables as the user had them
    os.environ.update(user_env())
    from handstudio.engine.files import export as ex

    if threads is not None:
        ex.BAKE_THREADS = threads
    src = ex.load_export_source(inp)
    theta = src.theta(0) if src.n_frames else None
    extras = {"frame": 0 if theta is not None else None, "frame_source": None}
    with tempfile.TemporaryDirectory() as tmp:                  # kernels loaded, untimed
        ex.write_glb(Path(tmp) / "w.glb", src.model, src.beta, theta, 0)
    rss0 = _status_mib("VmRSS")
    t = time.perf_counter()
    if kind == "previous":
        previous_write_glb(out, src.model, src.beta, theta, level, extras)
    else:
        ex.write_glb(out, src.model, src.beta, theta, level, "animation", extras)
    return {"seconds": time.perf_counter() - t, "peak_rss_mib": _status_mib("VmHWM"),
            "rss_before_mib": rss0}


def run_child(kind, inp, out, level, threads=None) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.export", "--child", kind, "--input", str(inp),
           "--child-out", str(out), "--levels", str(level)]
    if threads is not None:
        cmd += ["--child-threads", str(threads)]
    cp = subprocess.run(cmd, capture_output=True, text=True, env=user_env())
    if cp.returncode != 0:
        raise RuntimeError(f"{kind} child failed: {cp.stderr[-2000:]}")
    return json.loads(cp.stdout.strip().splitlines()[-1])


_CLI = ("import atexit, sys\n"
        "from handstudio.app.cli import main\n"
        "atexit.register(lambda: print('VmHWM', [l for l in open('/proc/self/status')\n"
        "                                        if l.startswith('VmHWM')][0].split()[1],\n"
        "                              file=sys.stderr))\n"
        "sys.argv[0] = 'handstudio'\n"
        "sys.exit(main())\n")


def run_cli(inp, out, level) -> dict:
    """`handstudio export` as a user runs it (the console script's main() in a fresh
    interpreter): wall time, and the process's own peak RSS (its VmHWM, printed at exit;
    the rusage of a child would include this process's size at the fork)."""
    t = time.perf_counter()
    cp = subprocess.run([sys.executable, "-c", _CLI, "export", str(inp), "--out", str(out),
                         "--level", str(level)], capture_output=True, text=True,
                        env=user_env())
    wall = time.perf_counter() - t
    if cp.returncode != 0:
        raise RuntimeError(f"handstudio export failed: {cp.stderr[-2000:]}")
    hwm = [ln for ln in cp.stderr.splitlines() if ln.startswith("VmHWM")]
    return {"seconds": wall, "peak_rss_mib": int(hwm[-1].split()[1]) / 1024.0}


def make_input(path: Path) -> None:
    """A fit result without a fit: the shipped model, beta off its mean, one pose, 200
    points on the posed surface."""
    import numpy as np

    from handstudio.engine.fit.result import FitResult, save_result
    from handstudio.engine.model.kinematics import pose_vertices
    from handstudio.engine.model.store import default_model
    from handstudio.engine.surface.loop import surface_for

    model = default_model()
    rng = np.random.default_rng(26)
    beta = model.default_beta() + rng.normal(0, 0.05, model.K)
    th = model.zero_pose()
    th[6:] = 0.4 * rng.uniform(model.theta_min[6:], model.theta_max[6:])
    th[0:3] = [0.3, -0.2, 2.9]
    th[3:6] = [0.02, -0.01, 0.5]
    surf = surface_for(model)
    P = pose_vertices(model, th, beta)
    f, b = surf.sample(P, 200, rng)
    ev = surf.evaluate(f, b, P)
    res = FitResult(model=model, beta=beta, thetas=th[None], init_thetas=th[None],
                    init_method="user", points=[ev.points], normals=[ev.normals], faces=[f],
                    barys=[b], distances=[np.zeros(len(f))], sources=("synthetic",),
                    report={"iterations": 0, "converged": True})
    save_result(res, path)


def compare(a_path, b_path) -> dict:
    import numpy as np

    from tests.glb_reader import read_glb_arrays

    a, b = read_glb_arrays(Path(a_path).read_bytes()), read_glb_arrays(Path(b_path).read_bytes())
    out = {}
    for k in ("positions", "normals", "indices", "joints", "inverse_bind", "weights"):
        x, y = a[k], b[k]
        if x.shape != y.shape:
            out[k] = {"same_shape": False}
            continue
        rows = np.any(x.reshape(len(x), -1) != y.reshape(len(y), -1), axis=1)
        out[k] = {"rows_differing": int(rows.sum()),
                  "max_abs_difference": float(np.abs(x - y).max()) if x.size else 0.0}
    eq = ("positions", "normals", "indices", "joints", "inverse_bind")
    out["arrays_equal"] = bool(all(out[k].get("rows_differing") == 0 for k in eq)
                               and out["weights"].get("max_abs_difference", 1.0) <= 1e-6)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.export")
    ap.add_argument("--levels", default="5", help="comma-separated levels (default 5)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each implementation (1)")
    ap.add_argument("--input", default=None, help="a fit result (default: made here)")
    ap.add_argument("--no-previous", action="store_true", help="skip the previous implementation")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-out", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--child-threads", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.input, args.child_out, int(args.levels),
                               args.child_threads)), flush=True)
        return 0
    load0 = os.getloadavg()
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print("== benchmark export ==")
    print(f"load average (1/5/15 min): {[round(x, 2) for x in load0]}; {cpus} CPUs usable; "
          "children not pinned")
    out = {"benchmark": "export", "cpus": cpus, "loadavg_before": [round(x, 2) for x in load0],
           "repeat": args.repeat, "levels": {}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        inp = Path(args.input) if args.input else tmp / "fit.npz"
        if not args.input:
            make_input(inp)
        out["input"] = str(args.input or "made here (shipped model, one pose)")
        for level in [int(v) for v in args.levels.split(",") if v.strip()]:
            runs = {"cli": [], "new": [], "new-1thread": [], "previous": []}
            for r in range(args.repeat):
                runs["cli"].append(run_cli(inp, tmp / f"cli{level}.glb", level))
                runs["new"].append(run_child("new", inp, tmp / f"new{level}.glb", level))
                runs["new-1thread"].append(run_child("new", inp, tmp / f"new1_{level}.glb",
                                                     level, threads=1))
                if not args.no_previous:
                    runs["previous"].append(run_child("previous", inp, tmp / f"prev{level}.glb",
                                                      level))
            row = {"bytes": (tmp / f"new{level}.glb").stat().st_size}
            for k, rs in runs.items():
                if rs:
                    row[k] = {"seconds": [round(x["seconds"], 3) for x in rs],
                              "peak_rss_mib": [round(x["peak_rss_mib"], 1) for x in rs],
                              "best_s": round(min(x["seconds"] for x in rs), 3),
                              "peak_rss_mib_max": round(max(x["peak_rss_mib"] for x in rs), 1)}
                    if "rss_before_mib" in rs[0]:
                        row[k]["rss_before_mib"] = round(rs[0]["rss_before_mib"], 1)
                    print(f"level {level} {k:12s}: {row[k]['seconds']} s, peak RSS "
                          f"{row[k]['peak_rss_mib']} MiB"
                          + (f" (before the call {row[k]['rss_before_mib']} MiB)"
                             if "rss_before_mib" in row[k] else ""), flush=True)
            if runs["previous"]:
                p, n = row["previous"], row["new"]
                row["ratio_time_previous_over_new"] = round(p["best_s"] / n["best_s"], 2)
                row["ratio_peak_previous_over_new"] = round(p["peak_rss_mib_max"]
                                                            / n["peak_rss_mib_max"], 2)
                row["ratio_peak_above_floor"] = round(
                    (p["peak_rss_mib_max"] - p["rss_before_mib"])
                    / max(n["peak_rss_mib_max"] - n["rss_before_mib"], 1e-9), 2)
                row["same_arrays"] = compare(tmp / f"prev{level}.glb", tmp / f"new{level}.glb")
                same = row["same_arrays"]
                verdict = ("equal (weights to float32 rounding)" if same["arrays_equal"]
                           else "DIFFER")
                detail = json.dumps({k: v for k, v in same.items() if k != "arrays_equal"})
                print(f"level {level}: previous / new: time x{row['ratio_time_previous_over_new']},"
                      f" peak RSS x{row['ratio_peak_previous_over_new']} (above the RSS before "
                      f"the call x{row['ratio_peak_above_floor']}); arrays {verdict}: {detail}",
                      flush=True)
            c = row["cli"]
            row["goal_time_met"] = bool(c["best_s"] <= GOAL_S)
            row["goal_memory_met"] = bool(c["peak_rss_mib_max"] <= GOAL_MIB)
            print(f"level {level}: handstudio export {c['best_s']} s (goal <= {GOAL_S} s: "
                  f"{'met' if row['goal_time_met'] else 'NOT met'}), peak RSS "
                  f"{c['peak_rss_mib_max']} MiB = {c['peak_rss_mib_max'] * 2 ** 20 / 1e6:.0f} MB "
                  f"(goal <= {GOAL_MB:.0f} MB: "
                  f"{'met' if row['goal_memory_met'] else 'NOT met'})", flush=True)
            out["levels"][str(level)] = row
    load1 = os.getloadavg()
    out["loadavg_after"] = [round(x, 2) for x in load1]
    print(f"load average after: {out['loadavg_after']}")
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
