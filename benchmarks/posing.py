"""Posing speed: LBS + the whole hand's Loop limit surface per call, one core (issue 2).

    python -m benchmarks.posing [--poses 50] [--repeat 5] [--seed 0]

For seeded random poses theta within the joint limits (template hand, beta default):
  pose      engine.model.kinematics.pose_vertices (forward kinematics + LBS, eq. 3-7) alone;
  limit Lk  pose + A_k @ P, A_k = LoopSurface.limit_mesh_operator(k) precomputed: the
            level-k mesh with every vertex exactly on the limit surface, k = 2 and 3;
  normals   pose + LoopSurface.evaluate(face0, bary0, P) at the level-k limit mesh's
            surface coordinates: points, dS/du and unit normals (general path, P changes);
  normals by operators: pose + A_k @ P and the tangent operators Av, Aw @ P
            (LoopSurface.stencil_matrix of the same stencils, "dw" columns), normals by a
            cross product: the same normals from three precomputed sparse products.
Baselines in the same run, same poses and levels:
  igl S     pose + S_k @ P, S_k the product of igl.loop_matrix over k levels, precomputed:
            gives the k-times *subdivided* control mesh, which is not on the limit surface
            (the distance to the limit mesh is reported);
  igl loop  pose + igl.loop(P, F, k) recomputed from scratch every call.
Goal (issue 2): a full posed limit surface in under 5 ms (checked at level 3, the level the
app and the synthetic renderer use; level 2 reported too).

Timings: best and median over --repeat rounds of --poses calls, per call; process pinned to
one CPU with all thread pools at one thread. Prints one JSON line at the end.
"""
import argparse  # noqa: E402
import time  # noqa: E402

import igl  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core, timings  # first: thread env
from handstudio.engine.model.kinematics import pose_vertices  # noqa: E402
from handstudio.engine.model.template import load_template  # noqa: E402
from handstudio.engine.surface.loop import surface_for  # noqa: E402

GOAL_MS = 5.0
GOAL_LEVEL = 3


def random_poses(model, n: int, seed: int):
    """n poses: joint angles uniform within their limits, small global rotation, translation."""
    rng = np.random.default_rng(seed)
    lo = np.where(np.isfinite(model.theta_min), model.theta_min, -0.1)
    hi = np.where(np.isfinite(model.theta_max), model.theta_max, 0.1)
    thetas = lo + (hi - lo) * rng.random((n, model.n_dofs))
    thetas[:, :3] = rng.uniform(-0.5, 0.5, (n, 3))
    thetas[:, 3:6] = rng.uniform(-0.1, 0.1, (n, 3)) + np.array([0.0, 0.0, 0.6])
    return list(thetas)


def igl_operator(F, M, levels: int):
    """Product of igl.loop_matrix over `levels` levels (CSR) and the final faces."""
    S = sp.identity(M, format="csr")
    for _ in range(levels):
        Sk, F = igl.loop_matrix(np.ascontiguousarray(F, dtype=np.int64), M)
        S = (sp.csr_matrix(Sk) @ S).tocsr()
        M = S.shape[0]
    return S, F


def per_call(fn, items, repeat):
    def run():
        for x in items:
            fn(x)
    best, med = timings(run, repeat)
    return best / len(items), med / len(items)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=50)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    pin = pin_one_core()
    header("posing", pin)

    model = load_template()
    F = model.faces
    surf = surface_for(model)
    thetas = random_poses(model, args.poses, args.seed)
    R = args.repeat
    print(f"template: {model.n_vertices} control vertices, {len(F)} triangles, "
          f"{model.n_bones} bones, {model.n_dofs} DOF; {len(thetas)} random poses (seed {args.seed})")
    out = {"benchmark": "posing", "poses": len(thetas), "seed": args.seed, "repeat": R,
           "control_vertices": int(model.n_vertices), "threads": 1,
           "pinned_cpu": pin["pinned_cpu"], **load_report()}

    # warm-up (numba compile or cache load)
    P0 = pose_vertices(model, thetas[0])
    surf.evaluate(np.zeros(4, np.int64), np.full((4, 2), 0.25), P0)

    t_pose = per_call(lambda th: pose_vertices(model, th), thetas, R)
    print(f"pose_vertices (FK + LBS of {model.n_vertices} vertices): "
          f"{1e3 * t_pose[0]:.3f} ms best, {1e3 * t_pose[1]:.3f} ms median")
    out["pose_ms"] = round(1e3 * t_pose[0], 4)
    out["pose_ms_median"] = round(1e3 * t_pose[1], 4)

    for level in (2, 3):
        t = time.perf_counter()
        A, Fl, f0, b0 = surf.limit_mesh_operator(level)
        A = A.tocsr()
        t_build = time.perf_counter() - t
        t = time.perf_counter()
        S, F_igl = igl_operator(F, model.n_vertices, level)
        t_build_igl = time.perf_counter() - t
        n = A.shape[0]
        # the same figures the timed calls produce, checked once
        P = pose_vertices(model, thetas[0])
        X = A @ P
        ev = surf.evaluate(f0, b0, P)
        d_eval = float(np.abs(ev.points - X).max())
        X_sub = S @ P
        X_loop, _ = igl.loop(P, F, level)
        # igl's vertex order may differ from ours: compare as point sets
        d_sub = cKDTree(X).query(X_sub)[0]
        d_loop = float(np.abs(X_loop - X_sub).max())

        # tangent operators (dS/dv, dS/dw over the control vertices) for normals by sparse
        # products: the same stencils as A, their u-derivative columns
        st = surf.stencils(f0, b0)
        Av = surf.stencil_matrix(st, "dw", 0)
        Aw = surf.stencil_matrix(st, "dw", 1)

        def with_normals_op(th):
            P = pose_vertices(model, th)
            X, Tv, Tw = A @ P, (Av @ P).T, (Aw @ P).T
            N = np.empty_like(X)
            N[:, 0] = Tv[1] * Tw[2] - Tv[2] * Tw[1]
            N[:, 1] = Tv[2] * Tw[0] - Tv[0] * Tw[2]
            N[:, 2] = Tv[0] * Tw[1] - Tv[1] * Tw[0]
            N /= np.sqrt(np.einsum("ij,ij->i", N, N))[:, None]
            return X, N

        _, N_op = with_normals_op(thetas[0])
        d_nrm = float(np.abs(N_op - ev.normals).max())

        lim = per_call(lambda th: A @ pose_vertices(model, th), thetas, R)
        nop = per_call(with_normals_op, thetas, R)
        nrm = per_call(lambda th: surf.evaluate(f0, b0, pose_vertices(model, th)), thetas, R)
        bS = per_call(lambda th: S @ pose_vertices(model, th), thetas, R)
        bL = per_call(lambda th: igl.loop(pose_vertices(model, th), F, level), thetas, R)
        print(f"level {level}: {n} limit-mesh vertices, {len(Fl)} triangles "
              f"(A: {A.nnz} nnz, built in {t_build:.2f} s; igl S: {S.nnz} nnz, {t_build_igl:.2f} s)")
        rows = [("pose + A @ P (limit mesh)", lim), ("pose + evaluate (points, dS/du, normals)", nrm),
                ("pose + A, Av, Aw @ P + cross (points, normals)", nop),
                ("baseline pose + igl S @ P (subdivided, not limit)", bS),
                ("baseline pose + igl.loop from scratch", bL)]
        for name, (best, med) in rows:
            print(f"  {name:50s} {1e3 * best:8.3f} ms best, {1e3 * med:8.3f} ms median, "
                  f"{1 / best:8.0f} /s")
        print(f"  checks: |evaluate - A @ P| max {d_eval:.1e} m, normals by operators vs "
              f"evaluate max {d_nrm:.1e}; igl subdivided mesh is "
              f"{1e3 * d_sub.mean():.3f} mm mean / {1e3 * d_sub.max():.3f} mm max off the limit "
              f"mesh; igl.loop vs igl S @ P {d_loop:.1e} m")
        key = f"L{level}"
        out[f"{key}_vertices"] = int(n)
        out[f"{key}_triangles"] = int(len(Fl))
        out[f"{key}_operator_nnz"] = int(A.nnz)
        out[f"{key}_tangent_operators_nnz"] = int(Av.nnz + Aw.nnz)
        for name, (best, med) in (("limit", lim), ("normals", nrm), ("normals_operators", nop),
                                  ("baseline_igl_S", bS),
                                  ("baseline_igl_loop", bL)):
            out[f"{key}_{name}_ms"] = round(1e3 * best, 4)
            out[f"{key}_{name}_ms_median"] = round(1e3 * med, 4)
            out[f"{key}_{name}_per_s"] = round(1 / best, 1)
        out[f"{key}_ratio_limit_over_igl_S"] = round(lim[0] / bS[0], 3)
        out[f"{key}_ratio_limit_over_igl_loop"] = round(lim[0] / bL[0], 4)
        out[f"{key}_ratio_normals_over_igl_loop"] = round(nrm[0] / bL[0], 4)
        out[f"{key}_evaluate_vs_A_max_m"] = float(f"{d_eval:.3e}")
        out[f"{key}_normals_operators_vs_evaluate_max"] = float(f"{d_nrm:.3e}")
        out[f"{key}_igl_subdivided_off_limit_mean_mm"] = round(1e3 * float(d_sub.mean()), 4)
        out[f"{key}_igl_subdivided_off_limit_max_mm"] = round(1e3 * float(d_sub.max()), 4)
        out[f"{key}_goal_met"] = bool(1e3 * lim[0] < GOAL_MS)
        out[f"{key}_goal_met_with_normals_evaluate"] = bool(1e3 * nrm[0] < GOAL_MS)
        out[f"{key}_goal_met_with_normals_operators"] = bool(1e3 * nop[0] < GOAL_MS)

    out["goal_ms"] = GOAL_MS
    out["goal_level"] = GOAL_LEVEL
    out["goal_met"] = out[f"L{GOAL_LEVEL}_goal_met"]
    out["loadavg_end"] = load_report()["loadavg"]
    print(f"goal: full posed limit surface (level {GOAL_LEVEL}, {out[f'L{GOAL_LEVEL}_vertices']} "
          f"vertices) under {GOAL_MS:.0f} ms: {'MET' if out['goal_met'] else 'NOT met'} "
          f"({out[f'L{GOAL_LEVEL}_limit_ms']:.2f} ms; with normals: evaluate "
          f"{out[f'L{GOAL_LEVEL}_normals_ms']:.2f} ms, tangent operators "
          f"{out[f'L{GOAL_LEVEL}_normals_operators_ms']:.2f} ms)")
    print(f"load average at the end: {out['loadavg_end']}")
    emit(out)


if __name__ == "__main__":
    main()
