"""`handstudio screenshot OUT.png`: render the window, or one of its views, to a PNG.

    handstudio screenshot OUT.png [--open FILE] [--fit | --fit-all] [--panel PANEL]
                                  [--size WxH] [--axes pair:I,J|pca|matrix]

opens FILE as the window does (a recording or dataset folder, a project, a fit result, a
model, a point cloud or depth image), optionally fits its selected subject (--fit, as Fit
subject) or every subject (--fit-all, as Fit all subjects, into a temporary results
folder on a local Dask cluster of 2 workers), then renders PANEL at WxH: the 3D view
("view"), the basis explorer's small multiples ("basis"), the shape-space plot
("scatter"), the fit inspection's table and residual histogram ("residuals") or the
energy curve ("energy"); without --panel, the whole window. A file that does not open or
a fit that fails ends it with one line and exit status 2. Figures for papers, and the
guide's pictures.

Needs a display (under CI: xvfb-run). Qt is imported only inside run(); the window it
makes uses a settings file of its own, so neither the user's window layout nor recent
files are read or changed.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError

PANELS = ("view", "basis", "scatter", "residuals", "energy")
DOCKS = {"basis": "basis_dock", "scatter": "scatter_dock", "residuals": "inspect_dock",
         "energy": "energy_dock"}
FIT_TIMEOUT_S = 3600.0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("screenshot", help="render the window or one of its views to a "
                                                 "PNG, after opening (and fitting) a file "
                                                 "(needs a display)")
    p.add_argument("out", help="the PNG file to write")
    p.add_argument("--open", dest="open_path", metavar="FILE",
                   help="a file or folder to open first, as the window opens it")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--fit", action="store_true", help="fit the opened subject first")
    how.add_argument("--fit-all", action="store_true",
                     help="fit every opened subject first (Fit all subjects, 2 local workers)")
    p.add_argument("--panel", choices=PANELS,
                   help="render only this view: the 3D view, the basis explorer, the shape "
                        "space, the fit's residuals or the energy curve (default: the window)")
    p.add_argument("--results", metavar="DIR",
                   help="--fit-all: the results folder (default: a temporary one)")
    p.add_argument("--save-project", metavar="PROJECT.hsproj",
                   help="also save the session (after --fit / --fit-all) as a project: the "
                        "next pictures open it instead of fitting again")
    p.add_argument("--axes", default=None, metavar="pair:I,J|pca|matrix",
                   help="the shape-space axes (default: beta_2 against beta_3)")
    p.add_argument("--schedule", default=None, help="the fit schedule (default: the window's)")
    p.add_argument("--model", help="a model file to show instead of the template")
    p.add_argument("--size", default="1400x900", help="picture size WxH (default 1400x900)")
    p.add_argument("--view-only", action="store_true",
                   help="only the 3D view, not the window (= --panel view)")
    p.add_argument("--control-mesh", action="store_true", help="show the control mesh")
    p.add_argument("--skeleton", action="store_true", help="show the skeleton")
    p.add_argument("--finger-handles", action="store_true",
                   help="show the finger handles (drag a tip or joint)")
    p.add_argument("--set", action="append", default=[], metavar="DOF=DEG",
                   help="set a joint angle in degrees (or beta_k=value), repeatable")
    p.set_defaults(run=run)


def _parse_size(text: str):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise HandStudioError(f"--size: expected WxH like 1400x900, got {text!r}") from None
    if not (100 <= w <= 8000 and 100 <= h <= 8000):
        raise HandStudioError(f"--size: {text} is out of range")
    return w, h


def _parse_axes(text):
    from handstudio.app.state import ScatterAxes

    if text is None:
        return None
    t = text.strip().lower()
    if t in ("pca", "matrix"):
        return ScatterAxes(t)
    head, _, tail = t.partition(":")
    try:
        i, j = (int(v) for v in (tail if head == "pair" else t).split(","))
    except ValueError:
        raise HandStudioError(f"--axes: expected pair:I,J, pca or matrix, got {text!r}") from None
    if i < 1 or j < 1 or i == j:
        raise HandStudioError(f"--axes: two different components 1..K, got {text!r}")
    return ScatterAxes("pair", i, j)


def _wait(app, condition, timeout_s: float) -> bool:
    end = time.perf_counter() + timeout_s
    while not condition():
        if time.perf_counter() > end:
            return False
        app.processEvents()
        time.sleep(0.01)
    return True


def _settle(app, window, seconds: float = 0.3) -> None:
    _wait(app, lambda: False, seconds)
    window.scene.update_now()
    app.processEvents()


def _first_line(messages) -> str:
    """The first warning's text, one line ("" when there was none)."""
    for title, text in messages:
        return (text or "").splitlines()[0] if text else title
    return ""


def run(args) -> int:
    import os
    import tempfile

    from handstudio.engine.core.atomic_file import check_outputs

    w, h = _parse_size(args.size)
    panel = "view" if args.view_only else args.panel
    axes = _parse_axes(args.axes)
    if (args.fit or args.fit_all) and not args.open_path:
        raise HandStudioError("--fit and --fit-all need --open FILE (what to fit)")
    if args.open_path is not None and not Path(args.open_path).exists():
        raise HandStudioError(f"{args.open_path}: no such file or folder")
    if args.save_project and not args.save_project.endswith(".hsproj"):
        raise HandStudioError(f"{args.save_project}: a project is a .hsproj file")
    check_outputs([(args.out, {"make_parents": True, "label": "screenshot"}),
                   (args.save_project, {"make_parents": True, "label": "--save-project"})],
                  [args.model, args.open_path])
    settings = []
    for item in args.set:
        name, sep, value = item.partition("=")
        try:
            settings.append((name.strip(), float(value)))
        except ValueError:
            sep = ""
        if not sep:
            raise HandStudioError(f"--set: expected DOF=DEG, got {item!r}")
    from handstudio.app.commands.gui import require_display

    require_display()
    work = tempfile.TemporaryDirectory(prefix="handstudio-screenshot-")
    old = os.environ.get("HANDSTUDIO_SETTINGS")
    os.environ["HANDSTUDIO_SETTINGS"] = str(Path(work.name) / "settings.ini")
    try:
        return _render(args, panel, axes, settings, w, h, Path(work.name))
    finally:
        if old is None:
            os.environ.pop("HANDSTUDIO_SETTINGS", None)
        else:
            os.environ["HANDSTUDIO_SETTINGS"] = old
        work.cleanup()


def _render(args, panel, axes, settings, w, h, work: Path) -> int:
    from PySide6 import QtTest, QtWidgets

    from handstudio.app import main_thread_gc
    from handstudio.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["handstudio"])
    main_thread_gc.install()
    model = None
    if args.model:
        from handstudio.engine.model.hand_model import load_model

        model = load_model(args.model)
    window = MainWindow(model)
    window.save_settings_on_close = False     # its size and hidden docks are not the user's
    window.quiet_warnings = []                # no blocking message boxes: the error line
    try:
        return _render_in(app, window, args, panel, axes, settings, w, h, work,
                          QtTest, QtWidgets)
    finally:
        window.undo_stack.setClean()
        window.state.set_modified(False)      # nothing to save: a throwaway window
        window.close()


def _render_in(app, window, args, panel, axes, settings, w, h, work, QtTest, QtWidgets) -> int:
    if panel == "view":       # the view is the picture: WxH, not what the docks leave of it
        for dock in window.findChildren(QtWidgets.QDockWidget):
            dock.hide()
        window.menuBar().hide()
        window.statusBar().hide()
    window.resize(w, h)
    window.show()
    QtTest.QTest.qWaitForWindowExposed(window, 5000)
    app.processEvents()
    window.resize(w, h)                         # again: the hidden docks' minimum is gone now
    target = window.view if panel == "view" else window
    _wait(app, lambda: (target.width(), target.height()) == (w, h), 2.0)
    if args.schedule:
        combo = window.fit_panel.schedule_combo
        i = combo.findData(args.schedule)
        if i < 0:
            raise HandStudioError(f"--schedule: unknown schedule {args.schedule!r}")
        combo.setCurrentIndex(i)
    if args.open_path is not None:
        if not window.files.open_path(args.open_path):
            raise HandStudioError(_first_line(window.quiet_warnings)
                                  or f"{args.open_path}: could not open it")
    if args.fit:
        _fit(app, window)
    elif args.fit_all:
        _fit_all(app, window, Path(args.results) if args.results else work / "results")
    if axes is not None:
        window.state.set_scatter(axes)
    if args.save_project:
        if not window.files.save_to(args.save_project):
            raise HandStudioError(_first_line(window.quiet_warnings)
                                  or f"{args.save_project}: could not save the project")
        window.state.status.say("")           # (the picture is not about saving it)
    for name, value in settings:
        try:
            row = window.panel.row(name)
        except KeyError:
            raise HandStudioError(f"--set: the model has no DOF or shape coefficient {name!r} "
                                  f"(DOFs: {', '.join(window.model.dof_names)})") from None
        row.set_value(value if name.startswith("beta_") else math.radians(value))
    window.act_control_mesh.setChecked(args.control_mesh)
    window.act_skeleton.setChecked(args.skeleton)
    window.panel.handles_check.setChecked(args.finger_handles)
    if panel == "basis" and window.model.K < 2:
        raise HandStudioError("--panel basis: the model has one shape component (K = 1); "
                              "give a learned model (--model) or a project with one")
    _settle(app, window)
    return _save(app, window, args.out, panel, w, h)


def _fit(app, window) -> None:
    if not window.fit.start():
        raise HandStudioError("--fit: " + (_first_line(window.quiet_warnings)
                                            or "nothing to fit"))
    si = window.fit.subject_index
    if not _wait(app, lambda: not window.fit.running, FIT_TIMEOUT_S):
        raise HandStudioError("--fit: the fit did not end")
    res = window.session.subjects[si].result
    if res is None:
        raise HandStudioError("fit failed: " + (_first_line(window.quiet_warnings)
                                               or "no result"))


def _fit_all(app, window, results: Path) -> None:
    from handstudio.app.session import ClusterChoice

    if not window.fit_all.start(results, ClusterChoice("local", 2)):
        raise HandStudioError("--fit-all: " + (_first_line(window.quiet_warnings)
                                                or "nothing to fit"))
    if not _wait(app, lambda: not window.fit_all.running, FIT_TIMEOUT_S):
        raise HandStudioError("--fit-all: the fits did not end")
    failed = window.fit_all.failed
    if failed or not window.fit_all.attached:
        name, err = failed[0] if failed else ("", _first_line(window.quiet_warnings))
        raise HandStudioError(f"fit failed: {name}: {(err or 'no result').splitlines()[0]}"
                              .replace(": : ", ": "))
    sel = window.state.selection
    if sel is not None:
        window.dataset.select_frame(sel[0], max(sel[1], 0))


def _save(app, window, out, panel, w, h) -> int:
    from PySide6 import QtCore

    from handstudio.engine.core.atomic_file import atomic_write

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if panel == "view":
        from PIL import Image

        image = Image.fromarray(window.view.screenshot())
        atomic_write(out, lambda fh: image.save(fh, format="PNG"))
        print(f"wrote {out}")
        return 0
    if panel is None:
        window.view.render()
        widget = window
    else:
        dock = getattr(window, DOCKS[panel])
        dock.show()
        dock.setFloating(True)
        dock.setGeometry(window.x(), window.y(), w, h)
        widget = dock.widget()
        _wait(app, lambda: (dock.width(), dock.height()) == (w, h), 2.0)
        # the picture is the panel at WxH: the dock's title bar and frame come on top
        dw, dh = dock.width() - widget.width(), dock.height() - widget.height()
        dock.resize(w + dw, h + dh)
        _wait(app, lambda: (widget.width(), widget.height()) == (w, h), 2.0)
        if panel == "basis":
            window.basis.refresh(force=True)
        _wait(app, lambda: False, 0.3)
    buf = QtCore.QBuffer()
    buf.open(QtCore.QIODevice.WriteOnly)
    if not widget.grab().save(buf, "PNG"):
        raise HandStudioError(f"{out}: could not render the screenshot")
    data = bytes(buf.data())
    atomic_write(out, lambda fh: fh.write(data))
    print(f"wrote {out}")
    return 0
