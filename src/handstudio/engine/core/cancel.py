"""Cancellation and progress: the one shape every long engine function takes.

Long work (a fit, a training, an evaluation, writing a synthetic dataset) takes

    progress(step: int, total: int, info: dict) -> None    (or None)
    cancel: a CancelToken, anything with a `cancelled` attribute, or a callable -> bool

and checks the token at least once per LM iteration (or per frame, per subject). When the
token fires, the LM loops raise `Cancelled` carrying the newest accepted state, so the
caller keeps the work done so far; other loops return early with what they have.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Optional, Protocol, Union


class Progress(Protocol):
    """`progress(step, total, info)`: step of total done; info a small dict of plain values
    (e.g. {"stage": "orienting", "frame": 2, "frames": 4})."""

    def __call__(self, step: int, total: int, info: dict) -> None: ...


class CancelToken:
    """A cancel flag, set from another thread (the GUI, a signal handler); `time` is when
    it was first set (time.perf_counter()), for measuring how fast work stops."""

    def __init__(self):
        self.cancelled = False
        self.time: Optional[float] = None

    def cancel(self) -> None:
        if not self.cancelled:
            self.time = time.perf_counter()
        self.cancelled = True


class PolledToken:
    """A cancel token whose state lives elsewhere (a distributed Event, a file): `poll()`
    is asked at most every `interval` seconds, and once it says True the token stays set.
    An exception from `poll` (nothing reachable to ask) counts as not cancelled."""

    def __init__(self, poll: Callable[[], bool], interval: float = 0.5):
        self._poll = poll
        self._interval = float(interval)
        self._last = -float("inf")
        self._set = False
        self._lock = threading.Lock()

    @property
    def cancelled(self) -> bool:
        if self._set:
            return True
        with self._lock:
            now = time.monotonic()
            if now - self._last >= self._interval:
                self._last = now
                try:
                    self._set = bool(self._poll())
                except Exception:   # noqa: BLE001 - nothing to ask: nothing to cancel
                    self._set = False
        return self._set


Cancel = Union[CancelToken, PolledToken, Callable[[], bool], None]


class Cancelled(Exception):
    """Raised when a cancel token fires. `state` (if given) is the newest accepted state of
    the LM loop that was running and `iterations` the LM iterations it had done, so the
    caller can keep the work done so far."""

    def __init__(self, *args, state=None, iterations: int = 0):
        super().__init__(*args)
        self.state = state
        self.iterations = iterations


def is_cancelled(cancel) -> bool:
    """True if `cancel` (a token, a callable or None) says stop."""
    if cancel is None:
        return False
    if callable(cancel):
        return bool(cancel())
    return bool(getattr(cancel, "cancelled", False))


def report(progress, step: int, total: int, info: dict | None = None) -> None:
    """Call `progress(step, total, info)` if a callback was given."""
    if progress is not None:
        progress(step, total, {} if info is None else info)
