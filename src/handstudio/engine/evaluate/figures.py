"""The paper's evaluation figures (docs/method.md section 5: Fig. 3, 4, 6, 7) as PNG files.

Every function takes plain arrays, writes one PNG (parent folders created) and returns its
path. matplotlib is imported inside the functions and used through its object API
(`matplotlib.figure.Figure` on an Agg canvas), never through pyplot, so no global figure
state leaks into a caller (the GUI, tests, a Dask worker). Bad input raises
HandStudioError before anything is written.

Errors are in millimetres (the engine works in metres; convert before calling).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from handstudio.engine.core.atomic_file import atomic_write
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.surface.topology import subdivide

DPI = 110
# paper's reading: ours vs baseline; groups of subjects in Fig. 6 (men blue as in the paper)
GROUP_COLOURS = {"woman": "tab:red", "women": "tab:red", "female": "tab:red",
                 "man": "tab:blue", "men": "tab:blue", "male": "tab:blue",
                 "child": "tab:green", "children": "tab:green", "kid": "tab:green"}
OTHER_COLOURS = ("tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:olive",
                 "tab:cyan", "tab:gray")


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, out) -> Path:
    out = Path(out)
    atomic_write(out, lambda fh: fig.savefig(fh, format="png", dpi=DPI), make_parents=True)
    return out


def _vector(values, what: str, allow_empty: bool = False) -> np.ndarray:
    try:
        a = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise HandStudioError(f"{what}: not a list of numbers") from None
    if a.ndim != 1 or (a.size == 0 and not allow_empty):
        raise HandStudioError(f"{what}: expected a non-empty 1-D list of numbers, got shape "
                              f"{a.shape}")
    if not np.all(np.isfinite(a)):
        raise HandStudioError(f"{what}: contains NaN or infinite values")
    return a


def _curves_dict(curves, what: str) -> dict:
    if not isinstance(curves, dict) or not curves:
        raise HandStudioError(f"{what}: need a non-empty dict name -> data")
    return curves


def _split_name(name: str) -> tuple:
    """'ours/3D' -> ('ours', '3D'); 'ours' -> ('ours', '')."""
    method, _, dataset = str(name).partition("/")
    return method.strip(), dataset.strip()


def _method_style(method: str, index: int) -> dict:
    base = method.lower().startswith("baseline") or "pca" in method.lower()
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
    return {"color": "0.35" if base else colours[index % len(colours)],
            "linestyle": "--" if base else "-", "marker": "s" if base else "o",
            "linewidth": 1.8, "markersize": 5}


def _styles(methods) -> dict:
    out, i = {}, 0
    for m in methods:
        if m not in out:
            out[m] = _method_style(m, i)
            i += 0 if out[m]["linestyle"] == "--" else 1
    return out


def plot_error_vs_k(curves: dict, ylabel: str, out, title: str | None = None) -> Path:
    """Fig. 3: test error (RMSE or MAE, mm) against the number of components K.

    curves : {name: (Ks, values)}. A name "method/dataset" (e.g. "ours/3D",
             "baseline/2.5D") puts each dataset in its own panel with one line per method;
             plain names share one panel. Methods whose name starts with "baseline" (or
             contains "pca") are drawn grey and dashed.
    """
    curves = _curves_dict(curves, "plot_error_vs_k")
    data = {}
    for name, pair in curves.items():
        try:
            Ks, vals = pair
        except (TypeError, ValueError):
            raise HandStudioError(f"plot_error_vs_k: curve {name!r} must be (Ks, values)") from None
        Ks = _vector(Ks, f"plot_error_vs_k: Ks of {name!r}")
        vals = _vector(vals, f"plot_error_vs_k: values of {name!r}")
        if len(Ks) != len(vals):
            raise HandStudioError(f"plot_error_vs_k: curve {name!r} has {len(Ks)} K values "
                                  f"and {len(vals)} errors")
        data[name] = (Ks, vals)
    datasets = list(dict.fromkeys(_split_name(n)[1] for n in data))
    styles = _styles(_split_name(n)[0] for n in data)
    n = len(datasets)
    fig = _figure(3.6 * n + 0.6, 3.4)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for ax, ds in zip(axes, datasets):
        for name, (Ks, vals) in data.items():
            method, d = _split_name(name)
            if d != ds:
                continue
            o = np.argsort(Ks)
            ax.plot(Ks[o], vals[o], label=method or name, **styles[method])
        allK = np.concatenate([data[nm][0] for nm in data if _split_name(nm)[1] == ds])
        if np.allclose(allK, np.round(allK)):
            ax.set_xticks(np.unique(np.round(allK)))
        ax.set_xlabel("number of components K")
        ax.set_ylabel(ylabel)
        if ds:
            ax.set_title(ds)
        ax.set_ylim(bottom=0)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, out)


def threshold_fraction(errors_mm, thresholds_mm) -> np.ndarray:
    """Fraction of errors <= each threshold (the y of Fig. 4), (T,)."""
    e = np.sort(np.abs(np.asarray(errors_mm, float)))
    return np.searchsorted(e, np.asarray(thresholds_mm, float), side="right") / max(len(e), 1)


def plot_threshold_curves(curves: dict, out, max_mm: float = 20.0,
                          title: str | None = None) -> Path:
    """Fig. 4 (left): percentage of points whose error is under a threshold, vs threshold.

    curves : {name: errors_mm (N,)}, per-point errors in mm (absolute values used).
    """
    curves = _curves_dict(curves, "plot_threshold_curves")
    if not (np.isfinite(max_mm) and max_mm > 0):
        raise HandStudioError(f"plot_threshold_curves: max_mm must be positive, got {max_mm}")
    data = {name: _vector(np.ravel(e) if np.ndim(e) else e,
                          f"plot_threshold_curves: errors of {name!r}")
            for name, e in curves.items()}
    styles = _styles(data)
    t = np.linspace(0.0, float(max_mm), 401)
    fig = _figure(5.2, 3.8)
    ax = fig.subplots()
    for name, e in data.items():
        st = dict(styles[name])
        st.pop("marker")
        ax.plot(t, 100.0 * threshold_fraction(e, t), label=name, **st)
    ax.set_xlim(0, max_mm)
    ax.set_ylim(0, 100)
    ax.set_xlabel("error threshold (mm)")
    ax.set_ylabel("points with error under threshold (%)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, out)


def plot_noise_sweep(noise_mm, values: dict, out, ylabel: str = "test RMSE (mm)",
                     title: str | None = None) -> Path:
    """Fig. 4 (right): test error against the std of the Gaussian noise added to training.

    noise_mm : (N,) noise standard deviations (mm); values : {name: (N,) errors}.
    """
    noise = _vector(noise_mm, "plot_noise_sweep: noise levels")
    values = _curves_dict(values, "plot_noise_sweep")
    data = {}
    for name, v in values.items():
        v = _vector(v, f"plot_noise_sweep: values of {name!r}")
        if len(v) != len(noise):
            raise HandStudioError(f"plot_noise_sweep: {name!r} has {len(v)} values for "
                                  f"{len(noise)} noise levels")
        data[name] = v
    styles = _styles(data)
    fig = _figure(5.2, 3.8)
    ax = fig.subplots()
    o = np.argsort(noise)
    for name, v in data.items():
        ax.plot(noise[o], v[o], label=name, **styles[name])
    ax.set_xlabel("training noise std (mm)")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return _save(fig, out)


def beta_projection(betas, axes=None) -> tuple:
    """2-D coordinates of Fig. 6 and the (2, K') projection used.

    The shape coefficients beta_2..beta_K (beta_1, the scale, is shown as marker size) are
    centred and projected on their first two principal directions; with K = 2 the full
    beta is used, with K = 1 the scale itself (x) and 0 (y). `axes` (2, K') fixes the
    projection (K' = K - 1 when K >= 3, else K) so several plots share it.
    Returns (xy (S, 2), axes (2, K'), columns used (slice)).
    """
    betas = np.asarray(betas, float)
    S, K = betas.shape
    cols = slice(1, K) if K >= 3 else slice(0, K)
    X = betas[:, cols]
    C = X - X.mean(axis=0)
    if axes is None:
        if S >= 2:
            _, _, Wt = np.linalg.svd(C, full_matrices=False)
        else:
            Wt = np.eye(X.shape[1])
        Wt = np.vstack([Wt, np.zeros((2, X.shape[1]))])[:2]
        if X.shape[1] == 1 and K == 1:
            Wt = np.array([[1.0], [0.0]])
            C = X
        flip = np.where(Wt.sum(axis=1) < 0, -1.0, 1.0)   # deterministic signs
        axes = Wt * flip[:, None]
    axes = np.asarray(axes, float)
    if axes.shape != (2, X.shape[1]):
        raise HandStudioError(f"plot_beta_scatter: axes must be (2, {X.shape[1]}), got "
                              f"{axes.shape}")
    return C @ axes.T, axes, cols


def plot_beta_scatter(betas, groups, out, axes=None, title: str | None = None) -> Path:
    """Fig. 6: subjects' beta on their first two principal directions.

    betas  : (S, K) learned shape coefficients, beta_1 = scale
    groups : (S,) str, e.g. "woman", "man", "child" (coloured red, blue, green; any other
             label gets its own colour); legend shows groups and three marker sizes.
    Marker area grows linearly with beta_1 between the smallest and largest subject.
    """
    betas = np.asarray(betas, dtype=float) if np.ndim(betas) else np.zeros((0, 0))
    if betas.ndim != 2 or betas.shape[0] == 0 or betas.shape[1] == 0:
        raise HandStudioError(f"plot_beta_scatter: betas must be (S, K) with S, K >= 1, got "
                              f"{betas.shape}")
    if not np.all(np.isfinite(betas)):
        raise HandStudioError("plot_beta_scatter: betas contain NaN or infinite values")
    groups = [str(g) for g in np.asarray(groups, dtype=object).ravel()]
    if len(groups) != len(betas):
        raise HandStudioError(f"plot_beta_scatter: {len(groups)} group labels for "
                              f"{len(betas)} subjects")
    xy, _, cols = beta_projection(betas, axes)
    b1 = betas[:, 0]
    lo, hi = float(b1.min()), float(b1.max())
    span = hi - lo if hi > lo else 1.0

    def size(v):
        return 25.0 + 275.0 * (np.asarray(v) - lo) / span

    fig = _figure(5.6, 4.6)
    ax = fig.subplots()
    colours, others = {}, iter(OTHER_COLOURS * 10)
    for g in dict.fromkeys(groups):
        colours[g] = GROUP_COLOURS.get(g.lower()) or next(others)
    garr = np.array(groups, dtype=object)
    for g, c in colours.items():
        sel = garr == g
        ax.scatter(xy[sel, 0], xy[sel, 1], s=size(b1[sel]), c=c, alpha=0.7,
                   edgecolors="k", linewidths=0.5, label=f"{g} ({int(sel.sum())})")
    from matplotlib.lines import Line2D
    proxies = [Line2D([], [], linestyle="none", marker="o", markersize=8, color=c,
                      markeredgecolor="k", markeredgewidth=0.5, alpha=0.7)
               for c in colours.values()]
    leg1 = ax.legend(proxies, [f"{g} ({int(np.sum(garr == g))})" for g in colours],
                     loc="upper left", fontsize=8, title="group", title_fontsize=8)
    ax.add_artist(leg1)
    handles = [ax.scatter([], [], s=size(v), c="none", edgecolors="k", linewidths=0.8)
               for v in (lo, 0.5 * (lo + hi), hi)]
    ax.legend(handles, [f"{v:.2f}" for v in (lo, 0.5 * (lo + hi), hi)], loc="lower right",
              fontsize=8, title="beta_1 (scale)", title_fontsize=8, labelspacing=1.2,
              borderpad=0.9)
    which = "beta_2..beta_K" if cols.start == 1 else "beta"
    ax.set_xlabel(f"principal direction 1 of {which}")
    ax.set_ylabel(f"principal direction 2 of {which}")
    ax.axhline(0, color="0.8", linewidth=0.8, zorder=0)
    ax.axvline(0, color="0.8", linewidth=0.8, zorder=0)
    ax.margins(0.15)
    ax.set_title(title or f"subjects' shape coefficients (S = {len(betas)}, K = {betas.shape[1]})",
                 fontsize=10)
    fig.tight_layout()
    return _save(fig, out)


def _pieces(faces: np.ndarray, sel: np.ndarray) -> int:
    """Number of connected pieces of the mesh restricted to the selected vertices."""
    idx = np.flatnonzero(sel)
    if idx.size == 0:
        return 0
    remap = -np.ones(len(sel), np.int64)
    remap[idx] = np.arange(idx.size)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = remap[e]
    e = e[(e >= 0).all(axis=1)]
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(idx.size, idx.size))
    return int(connected_components(g, directed=False)[0])


def _view_frames(verts: np.ndarray, faces: np.ndarray, up=None) -> list:
    """Two orthographic views of a hand: along its thinnest principal axis (the palm
    normal) from either side, with `up` pointing up. By default `up` is the longest
    principal axis, signed towards the fingers: the end whose outer 15 % slab falls apart
    into more pieces (separate fingertips) than the other (one wrist stump).
    Each frame is (right, up, toward_viewer) unit rows."""
    C = verts - verts.mean(axis=0)
    _, _, Wt = np.linalg.svd(C, full_matrices=False)
    normal = Wt[2]
    if up is None:
        up = Wt[0]
        proj = C @ up
        lo, hi = proj.min(), proj.max()
        slab = 0.15 * (hi - lo)
        if _pieces(faces, proj < lo + slab) > _pieces(faces, proj > hi - slab):
            up = -up
    else:
        up = np.asarray(up, float).ravel()
        if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) == 0:
            raise HandStudioError("plot_offset_components: up must be a non-zero 3-vector")
        up = up / np.linalg.norm(up)
        normal = normal - (normal @ up) * up
        if np.linalg.norm(normal) < 1e-6:               # up along the thin axis: any other
            normal = Wt[1] - (Wt[1] @ up) * up
        normal /= np.linalg.norm(normal)
    frames = []
    for towards in (normal, -normal):
        right = np.cross(up, towards)
        frames.append(np.stack([right, up, towards]))
    return frames


def _outward_sign(verts, faces) -> float:
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    return 1.0 if vol >= 0 else -1.0


def _draw_mesh(ax, verts, faces, face_values, frame, cmap, norm):
    from matplotlib.collections import PolyCollection
    P = verts @ frame.T                                   # (N, 3): x right, y up, z to viewer
    tri = P[faces]                                        # (F, 3, 3)
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    n *= _outward_sign(verts, faces)
    nn = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    facing = nn @ frame[2]                                # cos of angle to the viewer
    vis = facing > 0                                      # back faces culled
    order = np.argsort(tri[vis, :, 2].mean(axis=1))       # painter: far first
    idx = np.flatnonzero(vis)[order]
    rgba = cmap(norm(face_values[idx]))
    shade = 0.55 + 0.45 * facing[idx]                     # Lambert light from the viewer
    rgba[:, :3] *= shade[:, None]
    pc = PolyCollection(tri[idx, :, :2], facecolors=rgba, edgecolors=rgba, linewidths=0.2)
    ax.add_collection(pc)
    lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
    pad = 0.03 * (hi - lo).max()
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_axis_off()


def plot_offset_components(model_vertices_per_k, titles, out,
                           label: str = "offset magnitude (mm)", up=None) -> Path:
    """Fig. 7: offset components drawn on the hand, coloured green (small) to red (large).

    model_vertices_per_k : list of (verts (N, 3), faces (F, 3) int, magnitude (N,)), one
                           per component: a surface to draw (e.g. the mean hand, or the
                           mean plus the offset) and each vertex's offset length |V_k[m]|
                           (in the unit of `label`).
    titles               : one title per component.
    up                   : optional (3,) world direction drawn upwards (e.g. wrist to
                           middle fingertip); default: the hand's long axis, fingers up.
    Each component gets a row with two orthographic views (the two sides of the palm,
    fingers up) and its own colour bar from 0 to its largest magnitude. Faces take the
    mean of their vertices' magnitudes, with light Lambert shading for the shape.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    items = list(model_vertices_per_k) if model_vertices_per_k is not None else []
    titles = list(titles) if titles is not None else []
    if not items:
        raise HandStudioError("plot_offset_components: need at least one component")
    if len(titles) != len(items):
        raise HandStudioError(f"plot_offset_components: {len(titles)} titles for "
                              f"{len(items)} components")
    checked = []
    for i, item in enumerate(items):
        try:
            verts, faces, mag = item
        except (TypeError, ValueError):
            raise HandStudioError(f"plot_offset_components: component {i} must be "
                                  "(verts, faces, magnitude)") from None
        verts = np.asarray(verts, float)
        faces = np.asarray(faces)
        mag = np.asarray(mag, float)
        if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3:
            raise HandStudioError(f"plot_offset_components: component {i}: verts must be "
                                  f"(N, 3), got {verts.shape}")
        if (faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0
                or not np.issubdtype(faces.dtype, np.integer)
                or faces.min() < 0 or faces.max() >= len(verts)):
            raise HandStudioError(f"plot_offset_components: component {i}: faces must be "
                                  f"(F, 3) integer indices into {len(verts)} vertices")
        if mag.shape != (len(verts),):
            raise HandStudioError(f"plot_offset_components: component {i}: magnitude must be "
                                  f"({len(verts)},), got {mag.shape}")
        if not (np.all(np.isfinite(verts)) and np.all(np.isfinite(mag))):
            raise HandStudioError(f"plot_offset_components: component {i} has NaN or "
                                  "infinite values")
        checked.append((verts, faces.astype(np.int64), np.abs(mag)))
    cmap = colormaps["RdYlGn_r"]
    n = len(checked)
    fig = _figure(7.4, 4.2 * n)
    grid = fig.subplots(n, 2, squeeze=False)
    for row, ((verts, faces, mag), title) in enumerate(zip(checked, titles)):
        vmax = float(mag.max()) if mag.max() > 0 else 1.0
        norm = Normalize(0.0, vmax)
        fvals = mag[faces].mean(axis=1)
        for col, (frame, side) in enumerate(zip(_view_frames(verts, faces, up), ("side A", "side B"))):
            ax = grid[row, col]
            _draw_mesh(ax, verts, faces, fvals, frame, cmap, norm)
            ax.set_title(f"{title} - {side}", fontsize=10)
        sm = ScalarMappable(norm=norm, cmap=cmap)
        sm.set_array([])
        cb = fig.colorbar(sm, ax=list(grid[row]), fraction=0.04, pad=0.02)
        cb.set_label(label, fontsize=9)
    return _save(fig, out)


def offset_items(model, ks=(1, 2), levels: int = 1) -> tuple:
    """Fig. 7 input from a HandModel: the mean hand V_1 coloured by |V_k[m]| in mm per unit
    beta_k, for 0-based components `ks` (default (1, 2): the paper's k = 2, 3).

    The control mesh is Loop-subdivided `levels` times (positions and magnitudes both
    mapped by the subdivision matrix) so the picture looks like the smooth surface.
    Returns (items, titles) for `plot_offset_components`.
    """
    ks = [int(k) for k in ks]
    if not ks or min(ks) < 1 or max(ks) >= model.K:
        raise HandStudioError(f"offset_items: components {ks} are not offsets of a K = "
                              f"{model.K} model (use 1..{model.K - 1})")
    faces = np.asarray(model.faces, np.int64)
    verts = np.asarray(model.V[0], float)
    mags = [1e3 * np.linalg.norm(model.V[k], axis=1) for k in ks]
    n = len(verts)
    for _ in range(int(levels)):
        sub = subdivide(faces, n)
        verts = sub.S @ verts
        mags = [sub.S @ m for m in mags]
        faces, n = sub.faces, len(verts)
    items = [(verts, faces, m) for m in mags]
    titles = [f"k = {k + 1}" for k in ks]
    return items, titles


FINGER_COLOURS = {"wrist": "tab:gray", "thumb": "tab:red", "index": "tab:orange",
                  "middle": "tab:green", "ring": "tab:blue", "pinky": "tab:purple"}


def plot_joint_errors(per_joint_mm: dict, thresholds_mm, fraction, out, title: str | None = None,
                      mean_mm: float | None = None) -> Path:
    """Joint error against annotations (engine.evaluate.joints), two panels:

    left  : fraction of frames whose worst joint is within X mm, vs X (the curve hand
            tracking papers report), with the 20 mm and 40 mm points labelled
    right : mean error per joint of the 21-point layout (mm), coloured by finger; joints
            the dataset does not annotate are marked "n/a"; a dashed line at the overall
            mean
    per_joint_mm : {joint name: mm or None}, in layout order
    """
    names = list(per_joint_mm)
    if not names:
        raise HandStudioError("plot_joint_errors: no joints")
    t = _vector(thresholds_mm, "plot_joint_errors: thresholds")
    f = _vector(fraction, "plot_joint_errors: fraction")
    if t.shape != f.shape or (f < 0).any() or (f > 1).any():
        raise HandStudioError("plot_joint_errors: fraction must be in [0, 1], one per threshold")
    vals = [per_joint_mm[n] for n in names]
    if any(v is not None and not np.isfinite(v) for v in vals):
        raise HandStudioError("plot_joint_errors: per-joint errors must be finite or None")
    fig = _figure(11.0, 4.2)
    ax1, ax2 = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1, 1.6]})
    ax1.plot(t, 100.0 * f, color="tab:blue", lw=2)
    for x in (20.0, 40.0):
        if t.min() <= x <= t.max():
            y = 100.0 * float(np.interp(x, t, f))
            ax1.plot([x], [y], "o", color="tab:blue")
            ax1.annotate(f"{y:.0f}% within {x:.0f} mm", (x, y), textcoords="offset points",
                         xytext=(6, -12), fontsize=8)
    ax1.set_xlim(t.min(), t.max())
    ax1.set_ylim(0, 100)
    ax1.set_xlabel("max joint error threshold X (mm)")
    ax1.set_ylabel("frames with every joint within X (%)")
    ax1.grid(True, alpha=0.3)
    ax1.set_title("worst joint per frame")
    x = np.arange(len(names))
    colours = [FINGER_COLOURS.get(n.split("_")[0], "tab:gray") for n in names]
    heights = [0.0 if v is None else float(v) for v in vals]
    ax2.bar(x, heights, color=colours)
    top = max(heights + [mean_mm or 0.0, 1.0])
    for i, v in enumerate(vals):
        if v is None:
            ax2.text(i, 0.02 * top, "n/a", ha="center", va="bottom", fontsize=7, rotation=90,
                     color="0.4")
    if mean_mm is not None:
        ax2.axhline(mean_mm, ls="--", color="k", lw=1)
        ax2.text(len(names) - 0.5, mean_mm, f" mean {mean_mm:.1f} mm", va="bottom", ha="right",
                 fontsize=8)
    ax2.set_xticks(x)
    ax2.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    ax2.set_ylabel("mean joint error (mm)")
    ax2.set_ylim(0, 1.15 * top)
    ax2.grid(True, axis="y", alpha=0.3)
    ax2.set_title("per joint")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, out)
