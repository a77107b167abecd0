"""Things an object derives from itself and keeps: built on first use, once.

A `Memo` is a small store an immutable object holds (a `HandModel` its limit surface,
kinematic chain and stencils; a `LoopSurface` its limit-mesh operators), in place of
process-wide caches keyed on array bytes: what is built lives as long as the object
that owns it, and two objects never share an entry by accident.

    memo = Memo()
    surf = memo.get("loop_surface", lambda: LoopSurface.build(faces, n))

Thread-safe: threads asking at once for an entry not built yet wait for one build (each
key has its own lock, so a long build of one entry does not hold up the others); an
entry built is returned without a lock. A build that raises leaves no entry (the next
call tries again). A pickled or copied Memo is empty (the owner rebuilds what it needs:
entries may be large, and the locks cannot be pickled).
"""
from __future__ import annotations

import threading

__all__ = ["Memo"]

_MISSING = object()


class Memo:
    """Entries built once on first use, by key (any hashable)."""

    __slots__ = ("_items", "_building", "_lock")

    def __init__(self):
        self._items = {}
        self._building = {}
        self._lock = threading.Lock()

    def get(self, key, build):
        """The entry `key`, made by build() (no arguments) the first time it is asked for."""
        value = self._items.get(key, _MISSING)
        if value is not _MISSING:
            return value
        with self._lock:
            lock = self._building.setdefault(key, threading.Lock())
        with lock:
            value = self._items.get(key, _MISSING)
            if value is _MISSING:
                value = build()
                self._items[key] = value
        with self._lock:
            self._building.pop(key, None)
        return value

    def __contains__(self, key) -> bool:
        return key in self._items

    def __len__(self) -> int:
        return len(self._items)

    def __reduce__(self):
        return (Memo, ())

    def __copy__(self):
        return Memo()

    def __deepcopy__(self, memo):
        return Memo()

    def __repr__(self) -> str:
        return f"Memo({len(self._items)} entries)"
