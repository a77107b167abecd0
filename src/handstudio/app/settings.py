"""QSettings for the app: window state, recent files, where Fit all subjects and the
training run (cluster_choice).

HANDSTUDIO_SETTINGS=/path/file.ini redirects them to an INI file (the tests do this, so a
test run never touches the user's settings).
"""
from __future__ import annotations

import os

from PySide6.QtCore import QSettings

ORGANIZATION = "HandStudio"
APPLICATION = "HandStudio"


def settings() -> QSettings:
    path = os.environ.get("HANDSTUDIO_SETTINGS")
    if path:
        return QSettings(path, QSettings.IniFormat)
    return QSettings(ORGANIZATION, APPLICATION)


DEFAULT_WORKERS = 2


def cluster_choice(job: str, default_mode: str):
    """Where the dialog of `job` ("fit_all", "train") last ran it (app.session.ClusterChoice):
    its mode is the job's own; the number of local workers and the scheduler's address are
    shared by both (one home: the "cluster/" keys)."""
    from handstudio.app.session import ClusterChoice
    from handstudio.engine.core.errors import HandStudioError

    s = settings()
    try:
        workers = int(s.value("cluster/workers", DEFAULT_WORKERS))
    except (TypeError, ValueError):
        workers = DEFAULT_WORKERS
    address = str(s.value("cluster/address", "") or "")
    mode = str(s.value(f"cluster/{job}_mode", default_mode) or default_mode)
    try:
        return ClusterChoice(mode, workers, address)
    except HandStudioError:                   # a stale or hand-edited value
        return ClusterChoice(default_mode, DEFAULT_WORKERS, address)


def save_cluster_choice(job: str, choice) -> None:
    s = settings()
    s.setValue(f"cluster/{job}_mode", choice.mode)
    s.setValue("cluster/workers", int(choice.workers))
    s.setValue("cluster/address", choice.address)
    s.sync()
