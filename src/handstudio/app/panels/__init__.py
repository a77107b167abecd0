"""Dock panels of the main window (Qt widgets; no VTK, no maths). Each panel holds its
widgets and exposes what the window needs as signals and methods; the window and the
controllers do not reach into its widgets."""


def set_checked_quietly(box, on: bool) -> None:
    """Check or uncheck a QCheckBox (or QAction) without emitting its toggled signal (the
    window mirrors a setting held elsewhere)."""
    blocked = box.blockSignals(True)
    box.setChecked(bool(on))
    box.blockSignals(blocked)
