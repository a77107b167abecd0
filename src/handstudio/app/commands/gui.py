"""`handstudio gui [FILE]`: open the window (also what `handstudio` and `handstudio FILE` do)."""
from __future__ import annotations

import os
import sys
from pathlib import Path

from handstudio.engine.core.errors import HandStudioError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("gui", help="open the window (the default with no command)",
                              description="Open the HandStudio window, optionally with a file or "
                                          "folder: a project (.hsproj), a fit result (.npz from "
                                          "`handstudio fit --out`), a model file, a point cloud "
                                          "or depth image, or a recording/dataset folder.")
    p.add_argument("file", nargs="?", help="a file or folder to open in the window")
    p.set_defaults(run=run)


def require_display() -> None:
    """Fail with one clear line, not a Qt abort, when no display is reachable (Linux)."""
    if not sys.platform.startswith("linux"):
        return
    platform = os.environ.get("QT_QPA_PLATFORM", "")
    if platform and not platform.startswith(("xcb", "wayland")):
        return                      # offscreen, vnc, eglfs ...: the user chose it
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise HandStudioError("no display: DISPLAY is not set; the window needs a desktop "
                              "session (or a virtual screen: xvfb-run -a handstudio ...)")


def run(args) -> int:
    if args.file is not None and not Path(args.file).exists():
        raise HandStudioError(f"{args.file}: no such file")
    require_display()
    from handstudio.app.main_window import run_app  # Qt is imported only here

    return run_app(args.file)
