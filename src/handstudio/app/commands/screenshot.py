"""`handstudio screenshot OUT.png`: render the window (or only its 3D view) to a PNG.

Needs a display (under CI: xvfb-run). Used for the README pictures; Qt is imported only
inside run().
"""
from __future__ import annotations

import math
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("screenshot", help="render the window or its 3D view to a PNG "
                                                 "(needs a display)")
    p.add_argument("out", help="the PNG file to write")
    p.add_argument("--model", help="a model file to show instead of the template")
    p.add_argument("--size", default="1400x900", help="window size WxH (default 1400x900)")
    p.add_argument("--view-only", action="store_true", help="only the 3D view, not the window")
    p.add_argument("--control-mesh", action="store_true", help="show the control mesh")
    p.add_argument("--skeleton", action="store_true", help="show the skeleton")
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


def run(args) -> int:
    from handstudio.engine.core.atomic_file import check_outputs

    w, h = _parse_size(args.size)
    check_outputs([(args.out, {"make_parents": True, "label": "screenshot"})], [args.model])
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
    from PySide6 import QtWidgets

    from handstudio.app.main_window import MainWindow

    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication(["handstudio"])
    model = None
    if args.model:
        from handstudio.engine.model.hand_model import load_model

        model = load_model(args.model)
    window = MainWindow(model)
    window.save_settings_on_close = False     # its size and hidden docks are not the user's
    if args.view_only:        # the view is the picture: WxH, not what the docks leave of it
        for dock in window.findChildren(QtWidgets.QDockWidget):
            dock.hide()
        window.menuBar().hide()
        window.statusBar().hide()
    window.resize(w, h)
    window.show()
    from PySide6 import QtTest

    QtTest.QTest.qWaitForWindowExposed(window, 5000)
    app.processEvents()
    window.resize(w, h)                         # again: the hidden docks' minimum is gone now
    target = window.view if args.view_only else window
    for _ in range(200):                        # the window manager's resize, ~2 s at most
        app.processEvents()
        if (target.width(), target.height()) == (w, h):
            break
        QtTest.QTest.qWait(10)
    for name, value in settings:
        try:
            row = window.panel.row(name)
        except KeyError:
            raise HandStudioError(f"--set: the model has no DOF or shape coefficient {name!r} "
                                  f"(DOFs: {', '.join(window.model.dof_names)})") from None
        row.set_value(value if name.startswith("beta_") else math.radians(value))
    window.act_control_mesh.setChecked(args.control_mesh)
    window.act_skeleton.setChecked(args.skeleton)
    window.scene.update_now()
    for _ in range(5):
        app.processEvents()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from handstudio.engine.core.atomic_file import atomic_write

    if args.view_only:
        from PIL import Image

        image = Image.fromarray(window.view.screenshot())
        atomic_write(out, lambda fh: image.save(fh, format="PNG"))
    else:
        window.view.render()
        from PySide6 import QtCore

        buf = QtCore.QBuffer()
        buf.open(QtCore.QIODevice.WriteOnly)
        if not window.grab().save(buf, "PNG"):
            raise HandStudioError(f"{out}: could not render the screenshot")
        data = bytes(buf.data())
        atomic_write(out, lambda fh: fh.write(data))
    window.close()
    print(f"wrote {out}")
    return 0
