"""Units of an evaluation's work, kept as they finish, run on Dask; a rerun continues.

    store = UnitStore(REPORT / "units", fingerprint, "the evaluation")
    results = run_units(client, units, store, progress, cancel, event, t0)

An evaluation (engine.evaluate.protocol, engine.evaluate.joints) is a graph of units: one
initial pose search, one training run, one test fit, one chunk of frames. `units` maps each
unit's key (a tuple) to a Unit (a task function, its arguments, its progress info); an
argument may be a Ref to another unit's result (the task takes the whole result) or Data
(an input sent once), inside lists or tuples too. run_units submits every unit whose
result the store does not hold yet, with the results the store holds sent to the cluster
by engine.core.cluster.hold, so that a lost worker loses nothing Dask cannot make again:
lost tasks run again on the living workers and give the same results. Each result is
written to the store as soon as it arrives (one atomic .npz per unit), so an interrupted
run (Ctrl-C, a crash, a lost cluster) keeps every finished unit and the same call runs
only the rest.

A unit file (kind "handstudio-eval-unit") holds its value as plain arrays and one JSON
text: numbers, strings, lists, tuples, dicts with string keys, numpy arrays and HandModels
(as engine.model.hand_model.model_arrays); it is read through engine.core.guard, and a unit
of another run's settings or data (another fingerprint) is refused, never mixed in.
"""
from __future__ import annotations

import hashlib
import json
import math
import re
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from handstudio.engine.core import guard
from handstudio.engine.core.atomic_file import atomic_write_bytes
from handstudio.engine.core.cancel import Cancelled, is_cancelled
from handstudio.engine.core.cluster import as_finished, hold, task_error
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.npz import check_kind, open_npz, write_npz_atomic
from handstudio.engine.model.hand_model import (HandModel, model_arrays, model_from_arrays,
                                                read_model_arrays)

KIND = "handstudio-eval-unit"
VERSION = 1
RUN_FILE = "run.json"
UNIT_LIMITS = guard.Limits(max_file=1 * guard.GiB, max_members=4096, max_member=1 * guard.GiB,
                           max_total=2 * guard.GiB)


# ---- values as arrays and JSON ----------------------------------------------------------
def encode(value) -> tuple:
    """(JSON-able tree, {name: array}) of a value (module docstring)."""

    arrays = {}

    def enc(v):
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, np.bool_):
            return bool(v)
        if isinstance(v, (int, np.integer)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            v = float(v)
            return v if math.isfinite(v) else {"$f": repr(v)}
        if isinstance(v, np.ndarray):
            if v.dtype == object:
                raise HandStudioError("an evaluation unit holds an object array")
            name = f"a{len(arrays)}"
            arrays[name] = v
            return {"$a": name}
        if isinstance(v, HandModel):
            prefix = f"m{len(arrays)}/"
            arrays.update(model_arrays(v, prefix))
            return {"$m": prefix}
        if isinstance(v, tuple):
            return {"$t": [enc(x) for x in v]}
        if isinstance(v, list):
            return [enc(x) for x in v]
        if isinstance(v, dict):
            if not all(isinstance(k, str) for k in v):
                raise HandStudioError("an evaluation unit holds a dict with a non-string key")
            return {"$d": {k: enc(x) for k, x in v.items()}}
        raise HandStudioError(f"an evaluation unit holds a {type(v).__name__}")

    return enc(value), arrays


def decode(tree, z, where):
    """The value of encode's tree, its arrays read from the open archive `z`."""

    def bad(what):
        raise HandStudioError(f"{where}: not an evaluation unit ({what})")

    def dec(t, depth=0):
        if depth > 32:
            bad("nested too deeply")
        if t is None or isinstance(t, (bool, int, float, str)):
            return t
        if isinstance(t, list):
            return [dec(x, depth + 1) for x in t]
        if not isinstance(t, dict) or len(t) != 1:
            bad("an unknown entry")
        (tag, v), = t.items()
        if tag == "$f" and v in ("nan", "inf", "-inf"):
            return float(v)
        if tag == "$a" and isinstance(v, str) and re.fullmatch(r"a\d+", v):
            a = z.array(v, kinds="biuf", what=f"array {v}")
            return a
        if tag == "$m" and isinstance(v, str) and re.fullmatch(r"m\d+/", v):
            return model_from_arrays(read_model_arrays(z, where, v), where)
        if tag == "$t" and isinstance(v, list):
            return tuple(dec(x, depth + 1) for x in v)
        if tag == "$d" and isinstance(v, dict):
            return {k: dec(x, depth + 1) for k, x in v.items()}
        bad(f"entry {tag!r}")

    return dec(tree)


# ---- the store ----------------------------------------------------------------------------
def unit_name(key) -> str:
    """A unit's file name stem: its key in plain characters and a short hash of it (two
    keys never share a file)."""
    text = "-".join(str(k) for k in key)
    plain = re.sub(r"[^A-Za-z0-9.]+", "_", text).strip("_")[:80]
    return f"{plain}-{hashlib.sha256(repr(key).encode()).hexdigest()[:8]}"


class UnitStore:
    """The finished units of one run (fingerprint) in `folder` (module docstring). `what`
    names the run in messages ("the evaluation"); `check(key, value)` (optional) raises
    HandStudioError for a loaded value of the wrong form."""

    def __init__(self, folder, fingerprint: str, what: str = "the evaluation", check=None,
                 settings=None):
        self.folder, self.fingerprint, self.what = Path(folder), str(fingerprint), what
        self.check = check
        self.settings = settings or {}
        run = self.folder / RUN_FILE
        if run.exists() or run.is_symlink():
            doc = guard.read_json(run, "evaluation units file", 1 << 20)
            if not isinstance(doc, dict) or doc.get("kind") != KIND + "s":
                raise HandStudioError(f"{run}: not the units file of an evaluation; give "
                                      f"another report folder, or remove {self.folder}")
            if doc.get("fingerprint") != self.fingerprint:
                raise HandStudioError(f"{self.folder}: the finished work of {what} with other "
                                      f"settings or data; give another report folder, or "
                                      f"remove {self.folder}")
        elif self.folder.exists() and any(self.folder.iterdir()):
            raise HandStudioError(f"{self.folder}: exists and is not the units folder of "
                                  f"{what} (no {RUN_FILE}); give another report folder, or "
                                  f"remove it")

    def path(self, key) -> Path:
        return self.folder / f"{unit_name(key)}.npz"

    def has(self, key) -> bool:
        return self.path(key).is_file()

    def count(self, keys) -> int:
        return sum(self.has(k) for k in keys)

    def _start(self) -> None:
        run = self.folder / RUN_FILE
        if not run.is_file():
            self.folder.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(run, json.dumps({"kind": KIND + "s", "fingerprint": self.fingerprint,
                                                "settings": self.settings}, indent=1,
                                               default=str).encode())

    def save(self, key, value) -> None:
        """The unit's value, atomically (engine.core.npz.write_npz_atomic)."""

        self._start()
        tree, arrays = encode(value)
        arrays.update(kind=np.array(KIND), format_version=np.array(VERSION, np.int64),
                      fingerprint=np.array(self.fingerprint), unit=np.array(repr(key)),
                      tree_json=np.array(json.dumps(tree)))
        write_npz_atomic(self.path(key), arrays)

    def load(self, key):
        """The unit's value (HandStudioError naming the file if it is not this run's)."""

        p = self.path(key)
        with guard.memory_guard(p), open_npz(p, UNIT_LIMITS, "evaluation unit") as z:
            version = check_kind(z, KIND, p)
            if version != VERSION:
                raise HandStudioError(f"{p}: evaluation unit version {version} is not "
                                      f"supported (this HandStudio reads {VERSION})")
            if z.string("fingerprint", 4096, "fingerprint") != self.fingerprint:
                raise HandStudioError(f"{p}: the finished work of {self.what} with other "
                                      f"settings or data; remove it, or give another report "
                                      f"folder")
            if z.string("unit", 4096, "unit name") != repr(key):
                raise HandStudioError(f"{p}: holds another unit of the work than its name says")
            tree = guard.parse_json(z.string("tree_json", 64 << 20, "unit contents"), p,
                                    "unit contents")
            value = decode(tree, z, p)
        if self.check is not None:
            try:
                self.check(key, value)
            except (KeyError, IndexError, TypeError, ValueError, AttributeError) as exc:
                raise HandStudioError(f"{p}: not a finished {key[0]} unit ({type(exc).__name__}: "
                                      f"{exc}); remove it to run it again") from None
        return value


# ---- the graph on the cluster ------------------------------------------------------------
@dataclass(frozen=True)
class Ref:
    """Unit `key`'s result as an argument (the task takes the whole result: no task of its
    own derives a part of it, which Dask's cancel could not follow, dask/distributed's
    stimulus_cancel asserting that every dependent of a cancelled key is wanted)."""

    key: tuple


class Data:
    """An input value (a subject's frames) as an argument: sent to the cluster once, by
    engine.core.cluster.hold, and only if a unit still to run needs it."""

    def __init__(self, value, name: str = "input"):
        self.value, self.name = value, name


@dataclass
class Unit:
    """A task: fn(*args) (args may hold Refs), its progress info, its Dask priority."""

    fn: object
    args: tuple
    info: dict
    priority: int = 0
    name: str = field(default="unit")


def run_on_cluster(units: dict, store, scheduler, n_workers: int, processes: bool, what: str,
                   progress, cancel, event_name: str, t_start: float, notice=None) -> dict:
    """run_units on a Cluster (engine.core.cluster: `scheduler`'s, or a local one of
    n_workers, capped by the cores, notice(text) told so) with a distributed.Event named
    event_name for the workers' cancellation; `what` names the work in its messages."""
    from distributed import Event

    from handstudio.engine.core.cluster import Cluster

    cluster = Cluster(scheduler, n_workers, processes, what)
    if cluster.note and notice is not None:
        notice(cluster.note)
    with cluster as client:
        event = Event(event_name, client=client)
        results = run_units(client, units, store, progress, cancel, event, t_start)
        del event
    return results


def run_units(client, units: dict, store=None, progress=None, cancel=None, event=None,
              t0: float = 0.0) -> dict:
    """Every unit's result {key: value}: those of `store` read, the rest computed on the
    cluster (in `units`' order, a unit after those it refers to) and written to `store` as
    each finishes (module docstring). progress(done, total, info) after each finished unit;
    a failed unit raises HandStudioError naming its task (what finished is kept), a cancel
    raises Cancelled."""

    results = {}
    if store is not None:
        for key in units:
            if store.has(key):
                results[key] = store.load(key)
    total = len(units)
    made = {}               # inputs and finished results held for the units to run

    def arg(a):
        if isinstance(a, Data):
            if id(a) not in made:
                made[id(a)] = (hold(client, a.value, a.name), a)
            return made[id(a)][0]
        if isinstance(a, Ref):
            if a.key not in results:
                return futures[a.key]
            if a.key not in made:
                made[a.key] = hold(client, results[a.key], "held-" + unit_name(a.key))
            return made[a.key]
        if isinstance(a, list):
            return [arg(x) for x in a]
        if isinstance(a, tuple):
            return tuple(arg(x) for x in a)
        return a

    futures, key_of, f = {}, {}, None
    for key, u in units.items():
        if key in results:
            continue
        f = client.submit(u.fn, *arg(u.args), key=f"{u.name}-{uuid.uuid4().hex[:12]}",
                          pure=False, priority=u.priority)
        futures[key] = f
        key_of[f] = key
    made.clear()           # the scheduler keeps what pending tasks need; a lost worker's
    del f                  # finished results are made again only while something needs them
    if progress is not None and results:
        progress(len(results), total, dict(next(iter(units.values())).info, stage="resumed",
                                           task=f"{len(results)} of {total} finished before",
                                           seconds=time.perf_counter() - t0))
    for f in as_finished(client, list(futures.values()), cancel, event):
        key = key_of.pop(f)
        info = units[key].info
        if f.status != "finished":
            exc = task_error(f)
            if event is not None:
                event.set()
            client.cancel(list(key_of))
            if isinstance(exc, Cancelled) or is_cancelled(cancel):
                raise Cancelled()
            if isinstance(exc, HandStudioError):
                raise HandStudioError(f"evaluation task {info['task']}: {exc}") from None
            raise HandStudioError(f"evaluation task {info['task']} failed on a Dask worker: "
                                  f"{type(exc).__name__}: {exc}") from None
        value = f.result()
        del futures[key]
        f.release()
        if store is not None:
            store.save(key, value)
        results[key] = value
        if progress is not None:
            progress(len(results), total, dict(info, seconds=time.perf_counter() - t0))
    return results
