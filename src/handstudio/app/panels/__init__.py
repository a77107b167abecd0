"""Dock panels of the main window (Qt widgets; no VTK, no maths). Each panel holds its
widgets and exposes what the window needs as signals and methods; the window and the
controllers do not reach into its widgets."""


def set_checked_quietly(box, on: bool) -> None:
    """Check or uncheck a QCheckBox (or QAction) without emitting its toggled signal (the
    window mirrors a setting held elsewhere)."""
    blocked = box.blockSignals(True)
    box.setChecked(bool(on))
    box.blockSignals(blocked)


TOOLTIP_WRAP = 70          # characters: a longer tooltip is wrapped into a paragraph


def wrapped_tooltip(text: str) -> str:
    """A long plain tooltip as rich text, which Qt wraps (a plain one is one line, 1000+
    pixels wide for a sentence or two)."""
    import html

    if not text or len(text) <= TOOLTIP_WRAP or text.lstrip().startswith("<"):
        return text
    return "<p>" + html.escape(text).replace("\n", "<br>") + "</p>"


def wrap_tooltips(root) -> None:
    """Wrap every long tooltip of `root`'s widgets and actions (wrapped_tooltip)."""
    from PySide6 import QtGui, QtWidgets

    for obj in [root] + root.findChildren(QtWidgets.QWidget) + root.findChildren(QtGui.QAction):
        tip = obj.toolTip()
        new = wrapped_tooltip(tip)
        if new != tip:
            obj.setToolTip(new)
