"""Synthetic demonstration data for the app's tests and screenshots (NOT a learned model).

`demo_basis_model` turns the template (K = 1) into a K = 3 model whose extra components are
smooth made-up offsets, so the basis view (Fig. 7) and the shape scatter (Fig. 6) have
something to show before a model has been trained:
    V_2, L_2 : stretch along the hand's length (wrist -> middle fingertip), 10% per unit
    V_3, L_3 : widening across the palm that fades towards the fingertips
Every point p (control vertex or joint) moves by the same function of its rest position, so
the skeleton stays consistent with the surface. The model's meta says "synthetic demo".

`demo_dataset` writes a small synthetic dataset (engine.data.synth.generate_dataset, 3-D clouds).
"""
from __future__ import annotations

import numpy as np


def _length_axis(model):
    L1 = model.L[0]
    names = list(model.bone_names)
    tip = next((i for i, n in enumerate(names) if "middle" in n and ("tip" in n or "distal" in n)),
               int(np.argmax(np.linalg.norm(L1 - L1[0], axis=1))))
    e = L1[tip] - L1[0]
    return L1[0], e / np.linalg.norm(e), float(np.linalg.norm(L1[tip] - L1[0]))


def demo_basis_model(model=None):
    """A K = 3 model: the template's V_1, L_1 plus two smooth synthetic components."""
    if model is None:
        from handstudio.engine.model.template import load_template

        model = load_template()
    origin, e, length = _length_axis(model)

    def stretch(p):
        s = (p - origin) @ e                               # (n,) along the hand
        return 0.1 * s[:, None] * e[None, :]

    def widen(p):
        rel = p - origin
        s = rel @ e
        across = rel - s[:, None] * e[None, :]
        fade = np.clip(1.0 - s / length, 0.0, 1.0)[:, None]
        return 0.08 * across * fade

    V1, L1 = model.V[0], model.L[0]
    V = np.stack([V1, stretch(V1), widen(V1)])
    L = np.stack([L1, stretch(L1), widen(L1)])
    meta = dict(model.meta)
    meta.update({"name": "synthetic demo basis (not learned)",
                 "beta_std": [0.05, 1.0, 1.0]})
    return model.with_basis(V, L, meta=meta)


def demo_dataset(folder, n_subjects: int = 3, n_frames: int = 2, n_points: int = 400,
                 seed: int = 0, groups=None) -> dict:
    """Write a small synthetic 3-D dataset to `folder`; returns the generator's summary."""
    from handstudio.engine.data.synth import generate_dataset

    return generate_dataset(folder, n_subjects, n_frames, kind="3d", n_points=n_points,
                            seed=seed, groups=groups)


def write_screenshots(out_dir, work_dir=None, n_points: int = 1000) -> list:
    """Render the app's main views to PNGs in `out_dir` (the README pictures):
    screenshot-fit.png (a fitted synthetic subject: residuals on the points, correspondences),
    screenshot-basis.png (V_1 + t V_2 of the demo basis, coloured by |V_2|),
    screenshot-scatter.png (the beta scatter of demo subjects). Needs a display."""
    import os
    import tempfile
    import time
    from pathlib import Path

    from PySide6 import QtWidgets

    from handstudio.app import session as sess
    from handstudio.app.main_window import MainWindow
    from handstudio.engine.fit.schedules import fit_schedule
    from handstudio.engine.fit.subject import default_options

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(work_dir or tempfile.mkdtemp(prefix="handstudio-shots-"))
    os.environ["HANDSTUDIO_SETTINGS"] = str(work / "settings.ini")   # default layout
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["handstudio"])
    from handstudio.app import main_thread_gc

    main_thread_gc.install()
    ds = work / "dataset"
    if not ds.exists():
        demo_dataset(ds, n_subjects=2, n_frames=2, n_points=n_points, seed=5)

    def settle(w, seconds=0.3):
        t = time.perf_counter()
        while time.perf_counter() - t < seconds:
            app.processEvents()
        w.view.render()
        w.repaint()
        app.processEvents()

    from PySide6 import QtCore

    w = MainWindow()
    w.resize(1500, 950)
    w.show()

    w.energy_dock.raise_()
    settle(w)
    w.files.open_folder(ds)
    w.dataset_panel.select(0, 0)
    w.fit.options_override = default_options(w.model, schedule=fit_schedule("standard"))
    w.fit.start()
    while w.fit.worker is not None:
        app.processEvents()
        time.sleep(0.01)
    w.act_correspondences.setChecked(True)
    w.view.view_from((-0.4, -0.2, -1.0), (0.0, -1.0, 0.0))
    settle(w)
    files = [out / "screenshot-fit.png"]
    w.grab().save(str(files[-1]))

    model = demo_basis_model(w.model)
    w.act_correspondences.setChecked(False)
    w.set_model(model, source="synthetic demo basis")
    w.state.show_frame(None)
    w.view.clear("cloud")
    w.view.clear("correspondences")
    w.basis_panel.show_check.setChecked(True)
    w.basis_panel.k_spin.setValue(2)
    w.basis_panel.set_t(1.5)
    w.basis_dock.raise_()
    w.scene.update_now()
    w.view.view_from(HAND_VIEW, (0.0, -1.0, 0.0))
    settle(w)
    files.append(out / "screenshot-basis.png")
    w.grab().save(str(files[-1]))

    import numpy as np

    rng = np.random.default_rng(7)
    entries = []
    groups = ["woman"] * 8 + ["man"] * 12 + ["child"] * 3
    centre = {"woman": (0.95, -0.6, 0.3), "man": (1.08, 0.5, -0.2), "child": (0.8, -1.5, 0.8)}
    for i, g in enumerate(groups):
        mu = np.array(centre[g])
        entries.append(sess.SubjectEntry(f"demo-{i:02d}", [], g,
                                         beta=mu + rng.normal(0, [0.03, 0.35, 0.35])))
    w.state.add_subjects(entries)
    w.scatter_dock.raise_()
    w.resizeDocks([w.scatter_dock], [380], QtCore.Qt.Vertical)
    settle(w)
    files.append(out / "screenshot-scatter.png")
    w.grab().save(str(files[-1]))
    w.undo_stack.setClean()
    w.state.set_modified(False)             # demo data: nothing to save
    w.close()
    return files


HAND_VIEW = (-1.0, -0.35, -0.75)

if __name__ == "__main__":
    import sys

    for f in write_screenshots(sys.argv[1] if len(sys.argv) > 1 else "docs"):
        print(f"wrote {f}")
