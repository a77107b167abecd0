"""Loop limit-surface evaluation speed for a fixed V, one core (issue 2, "Measured").

    python -m benchmarks.surface [--points 1000000] [--repeat 5] [--seed 0]

The template's control mesh V (engine.model.template), Q random surface coordinates u (seeded;
uniform faces, uniform barycentrics on the triangle). After a warm-up call (numba compile or
cache load), points + dS/du (+ unit normals) per second through
  (a) LoopSurface.fixed_evaluator(V)(face, bary): regular patches in polynomial form
      (the one-off conversion is timed separately),
  (b) LoopSurface.evaluate(face, bary, V): the general fused kernel (includes V1 = S1 @ V),
  (c) LoopSurface.stencils(face, bary): weights and their u-derivatives only, what fitting
      uses (no points).
Baseline in the same process: igl.loop_matrix subdivision to levels 4 and 5 (about 0.3 M and
1.2 M vertices), the operators precomputed, applied to V: refined vertices per second (no
derivatives, and they are not on the limit surface). Applied level by level (S5 @ ... @ S1 @ V)
and as one precomputed product matrix; the faster of the two is the baseline.

Agreement check: at the dyadic surface coordinates of the level-4 and level-5 vertices, (a),
(b) and the stencils equal igl's refined vertices pushed to the limit with
engine.surface.topology.limit_matrix (max abs difference, metres; passes under 1e-12).

Timings: best and median of --repeat rounds, process pinned to one CPU with all thread
pools at one thread. Prints one JSON line at the end.
"""
import argparse  # noqa: E402
import time  # noqa: E402

import igl  # noqa: E402
import numpy as np  # noqa: E402
import scipy.sparse as sp  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from benchmarks._common import emit, header, load_report, pin_one_core, timings  # first: thread env
from handstudio.engine.model.template import load_template  # noqa: E402
from handstudio.engine.surface.loop import surface_for  # noqa: E402
from handstudio.engine.surface.topology import limit_matrix, subdivide  # noqa: E402

GOAL_POINTS_PER_S = 2e6
TOL = 1e-12


def random_u(n_faces: int, n: int, seed: int):
    """n surface coordinates: uniform face index, uniform point of the triangle."""
    rng = np.random.default_rng(seed)
    face = rng.integers(0, n_faces, n)
    b = rng.random((n, 2))
    flip = b.sum(1) > 1.0
    b[flip] = 1.0 - b[flip]
    return face, b


def igl_levels(F, M, levels: int):
    """igl.loop_matrix per level: ([S_1 .. S_levels] CSR, faces at the last level)."""
    mats = []
    for _ in range(levels):
        S, F = igl.loop_matrix(np.ascontiguousarray(F, dtype=np.int64), M)
        S = sp.csr_matrix(S)
        mats.append(S)
        M = S.shape[0]
    return mats, F


def apply_levels(mats, V):
    X = V
    for S in mats:
        X = S @ X
    return X


def agreement(surf, fixed, V, level: int, mats, F_igl) -> dict:
    """Max |S(u) - limit_matrix(F_L) @ V_L^igl| at the level-`level` vertices' dyadic u."""
    V_igl = apply_levels(mats, V)
    X_igl = limit_matrix(F_igl, V_igl.shape[0]) @ V_igl
    # our level-`level` control points (engine.surface.topology.subdivide, same vertex order as
    # limit_mesh_operator) matched to igl's by position, then their surface coordinates
    _, _, f0, b0 = surf.limit_mesh_operator(level)
    Fe, Me, Ve = surf.faces, surf.n_vertices, V
    for _ in range(level):
        sd = subdivide(Fe, Me)
        Ve, Fe, Me = sd.S @ Ve, sd.faces, sd.S.shape[0]
    d_match, j = cKDTree(Ve).query(V_igl)
    fu, bu = f0[j], b0[j]
    st = surf.stencils(fu, bu)
    V1 = surf.refine(V)
    p_st = np.einsum("qs,qsk->qk", st.w, V1[st.idx])
    return {
        "vertices": int(V_igl.shape[0]),
        "igl_vs_engine_subdivision_max_m": float(d_match.max()),
        "fixed_max_abs_m": float(np.abs(fixed(fu, bu).points - X_igl).max()),
        "evaluate_max_abs_m": float(np.abs(surf.evaluate(fu, bu, V).points - X_igl).max()),
        "stencils_max_abs_m": float(np.abs(p_st - X_igl).max()),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    pin = pin_one_core()
    header("surface", pin)

    model = load_template()
    V = np.ascontiguousarray(model.V[0], dtype=float)
    F = model.faces
    surf = surface_for(model)
    Q, R = args.points, args.repeat
    face, bary = random_u(len(F), Q, args.seed)
    child = np.where(bary[:, 0] >= 0.5, 1, np.where(bary[:, 1] >= 0.5, 2,
                     np.where(bary.sum(1) < 0.5, 0, 3)))
    ev_share = float(np.mean(surf.patch_valence[4 * face + child] != 0))
    print(f"template: {model.n_vertices} control vertices, {len(F)} triangles; "
          f"{Q} random surface coordinates (seed {args.seed}), "
          f"{100 * ev_share:.1f}% on extraordinary (Stam) patches")

    # warm-up: numba compile / cache load of every kernel, on a small batch
    t0 = time.perf_counter()
    fixed = surf.fixed_evaluator(V)
    fixed(face[:1000], bary[:1000])
    surf.evaluate(face[:1000], bary[:1000], V)
    surf.stencils(face[:1000], bary[:1000])
    print(f"warm-up (compile or cache load): {time.perf_counter() - t0:.2f} s")

    out = {"benchmark": "surface", "points": Q, "seed": args.seed, "repeat": R,
           "extraordinary_share": round(ev_share, 4),
           "threads": 1, "pinned_cpu": pin["pinned_cpu"], **load_report()}

    conv_best, conv_med = timings(lambda: surf.fixed_evaluator(V), R)
    res = {}
    res["fixed"] = timings(lambda: fixed(face, bary), R)
    res["evaluate"] = timings(lambda: surf.evaluate(face, bary, V), R)
    res["stencils"] = timings(lambda: surf.stencils(face, bary, order=1), R)
    print(f"fixed_evaluator(V) conversion (one-off per V): best {1e3 * conv_best:.2f} ms, "
          f"median {1e3 * conv_med:.2f} ms")
    out["fixed_conversion_ms"] = round(1e3 * conv_best, 3)
    out["fixed_conversion_ms_median"] = round(1e3 * conv_med, 3)
    labels = {"fixed": "(a) fixed_evaluator: points + dS/du + normals",
              "evaluate": "(b) evaluate (general): points + dS/du + normals",
              "stencils": "(c) stencils: weights + dw/du (no points)"}
    for k, (best, med) in res.items():
        print(f"{labels[k]:52s} {Q / best / 1e6:7.2f} M/s best, {Q / med / 1e6:7.2f} M/s median "
              f"({1e3 * best:.1f} ms per {Q})")
        out[f"points_per_s_{k}"] = round(Q / best)
        out[f"points_per_s_{k}_median"] = round(Q / med)

    # baseline: igl.loop_matrix dense subdivision applied to V
    base = {}
    for level in (4, 5):
        t = time.perf_counter()
        mats, F_igl = igl_levels(F, model.n_vertices, level)
        build = time.perf_counter() - t
        t = time.perf_counter()
        Sprod = mats[0]
        for S in mats[1:]:
            Sprod = (S @ Sprod).tocsr()
        build_prod = time.perf_counter() - t
        n = mats[-1].shape[0]
        seq = timings(lambda: apply_levels(mats, V), R)
        prod = timings(lambda: Sprod @ V, R)
        best_kind = "levels" if seq[0] <= prod[0] else "product"
        b = seq if best_kind == "levels" else prod
        print(f"baseline igl.loop_matrix level {level} ({n} vertices, no derivatives): "
              f"level by level {n / seq[0] / 1e6:.2f} M/s (median {n / seq[1] / 1e6:.2f}), "
              f"product matrix ({Sprod.nnz} nnz) {n / prod[0] / 1e6:.2f} M/s "
              f"(median {n / prod[1] / 1e6:.2f}); operators built in {build:.2f} s "
              f"+ product {build_prod:.2f} s")
        base[level] = n / b[0]
        out[f"baseline_L{level}_vertices"] = int(n)
        out[f"baseline_L{level}_points_per_s_levels"] = round(n / seq[0])
        out[f"baseline_L{level}_points_per_s_levels_median"] = round(n / seq[1])
        out[f"baseline_L{level}_points_per_s_product"] = round(n / prod[0])
        out[f"baseline_L{level}_points_per_s_product_median"] = round(n / prod[1])
        out[f"baseline_L{level}_points_per_s"] = round(n / b[0])
        out[f"baseline_L{level}_best_kind"] = best_kind
        ag = agreement(surf, fixed, V, level, mats, F_igl)
        print(f"  agreement at the {ag['vertices']} dyadic u of level {level}: "
              f"|S(u) - limit(igl refined)| max fixed {ag['fixed_max_abs_m']:.2e} m, "
              f"evaluate {ag['evaluate_max_abs_m']:.2e} m, stencils {ag['stencils_max_abs_m']:.2e} m "
              f"(igl vs engine subdivision {ag['igl_vs_engine_subdivision_max_m']:.1e} m)")
        for k, v in ag.items():
            out[f"agree_L{level}_{k}"] = v if k == "vertices" else float(f"{v:.3e}")
        del mats, Sprod

    base_best = max(base.values())
    for k in res:
        out[f"ratio_{k}_over_baseline"] = round(out[f"points_per_s_{k}"] / base_best, 3)
    out["baseline_points_per_s"] = round(base_best)
    agree_max = max(out[f"agree_L{lv}_{k}_max_abs_m"] for lv in (4, 5)
                    for k in ("fixed", "evaluate", "stencils"))
    out["agreement_max_abs_m"] = agree_max
    out["agreement_tol_m"] = TOL
    out["agreement_ok"] = bool(agree_max < TOL)
    out["goal_points_per_s"] = GOAL_POINTS_PER_S
    out["goal_met"] = bool(out["points_per_s_fixed"] >= GOAL_POINTS_PER_S)
    out["goal_met_general_evaluate"] = bool(out["points_per_s_evaluate"] >= GOAL_POINTS_PER_S)
    out["loadavg_end"] = load_report()["loadavg"]
    print(f"goal {GOAL_POINTS_PER_S / 1e6:.0f} M points with dS/du per second on one core: "
          f"fixed {'MET' if out['goal_met'] else 'NOT met'}, general evaluate "
          f"{'MET' if out['goal_met_general_evaluate'] else 'NOT met'}; "
          f"ratios over the igl baseline ({base_best / 1e6:.2f} M/s, no derivatives): "
          + ", ".join(f"{k} {out[f'ratio_{k}_over_baseline']}" for k in res)
          + f"; agreement {'ok' if out['agreement_ok'] else 'FAILED'} (max {agree_max:.1e} m)")
    print(f"load average at the end: {out['loadavg_end']}")
    emit(out)


if __name__ == "__main__":
    main()
