"""Python's cyclic garbage collector, run only in the GUI thread.

CPython runs an automatic collection in whichever thread happens to allocate when a
generation's count passes its threshold. In this app that can be a worker's QThread (fit
relay, tracking) or a Dask thread, and the garbage it frees can hold Qt objects of the GUI
(closed dialogs, replaced widgets): their C++ destructors then run outside the GUI thread.
`QObject::~QObject` takes Qt's connection locks and calls back into Python for the GIL,
while the GUI thread, holding the GIL, deletes a connected object and waits for the same
lock: a deadlock (seen in the test suite: the main thread in `QObject::~QObject` waiting on
a `QBasicMutex`, a Dask IO thread in `QObject::~QObject` waiting for the GIL).

`install()` turns the automatic collector off and collects from a GUI-thread timer instead,
by the collector's own rule: generation 0 when its count passes threshold 0, and the older
generations when theirs do too. Garbage made by other threads simply waits (at most one
interval) for the GUI thread.
"""
from __future__ import annotations

import gc

from PySide6 import QtCore

INTERVAL_MS = 500


class MainThreadCollector(QtCore.QObject):
    """Collects in the thread that owns it (the GUI thread), every `interval_ms`."""

    def __init__(self, interval_ms: int = INTERVAL_MS, parent=None):
        super().__init__(parent)
        self.threshold = gc.get_threshold()       # (gen0, gen1, gen2), Python's defaults
        self.was_enabled = gc.isenabled()
        self.collections = [0, 0, 0]              # how many of each generation ran here
        gc.disable()
        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(interval_ms))
        self.timer.timeout.connect(self.check)
        self.timer.start()

    def check(self) -> None:
        """One tick: collect the generations whose counts passed their thresholds."""
        counts = gc.get_count()
        oldest = -1                       # the oldest generation past its threshold, as
        for generation in range(3):       # Python picks it (a collection of generation g
            if counts[generation] <= self.threshold[generation]:   # includes the younger)
                break
            oldest = generation
        if oldest >= 0:
            gc.collect(oldest)
            self.collections[oldest] += 1

    def close(self) -> None:
        """Stop collecting here and give the collector back to Python."""
        self.timer.stop()
        if self.was_enabled:
            gc.enable()


_installed: list[MainThreadCollector] = []


def install(interval_ms: int = INTERVAL_MS) -> MainThreadCollector:
    """Collect only in the calling (GUI) thread from now on; idempotent. Needs a
    QApplication (the timer runs in its event loop)."""
    if not _installed:
        _installed.append(MainThreadCollector(interval_ms))
    return _installed[0]


def uninstall() -> None:
    """Back to Python's automatic collection (tests; the app keeps it until exit)."""
    while _installed:
        _installed.pop().close()
