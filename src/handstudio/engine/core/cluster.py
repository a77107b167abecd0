"""The one way HandStudio reaches a Dask cluster (evaluation, dataset fits, training).

    with Cluster(scheduler, n_workers=2, what="the dataset fit") as client:
        ...

`scheduler` is None (a LocalCluster of `n_workers` processes, one thread each, started
here and closed on exit), a scheduler address ("tcp://host:8786": a lab's cluster, whose
workers need HandStudio installed) or a distributed.Client (used as it is and left open).
Work polls a distributed Event through `event_token` to stop early; `as_finished` waits
for futures, polling the caller's cancel token. Dask is imported only when a cluster is
used.

A lost worker (its process killed, its machine gone) loses what it held. Input sent with
`hold` (a task that returns the value, so the scheduler can make it again elsewhere) and
tasks whose inputs are held or computed survive it: Dask runs the lost tasks again on the
living workers (a nanny restarts a local worker), and their results equal the first run's.
Data sent with `client.scatter` has no such recipe: its loss cancels every task that needs
it, so HandStudio's fits and evaluations never scatter their inputs. A local cluster has at
most as many workers as this process may use cores (`local_workers`).
"""
from __future__ import annotations

import logging
import os
import signal
import threading
import uuid
import warnings

from handstudio.engine.core.cancel import Cancelled, PolledToken, is_cancelled
from handstudio.engine.core.errors import HandStudioError

ENVIRON = "distributed.nanny.pre-spawn-environ"
# a worker samples its threads' stacks every 10 ms for the dashboard's profile (none is
# shown here): off in the local cluster, where it cost the fits CPU time (issue 16)
PROFILE = "distributed.worker.profile.enabled"


def worker_environ() -> dict:
    """The environment Dask's nannies give new worker processes, less its
    MALLOC_TRIM_THRESHOLD_: any value of it turns off glibc's adaptive mmap threshold, so
    every large numpy temporary is mapped and unmapped again; a subject's fit then made
    ~900,000 page faults instead of ~100 and took 1.3-1.5x the CPU time it takes in this
    process (measured on a 1-frame fit, issue 16). The thread-count variables (one BLAS/
    OpenMP thread per worker) are kept."""
    import dask
    env = dict(dask.config.get(ENVIRON, {}) or {})
    env.pop("MALLOC_TRIM_THRESHOLD_", None)
    return env


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, else os.cpu_count())."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def local_workers(n: int) -> tuple:
    """(workers, note) for a local cluster asked for `n` worker processes: at most one per
    usable core (more only compete for the cores, and each costs a process's start and
    memory: 1000 of them on 2 cores were still starting after a minute); note is the one
    line saying so when n was capped, else None. A remote scheduler's size is its own."""
    n = int(n)
    cores = usable_cores()
    if n <= cores:
        return n, None
    return cores, (f"--workers {n} capped to {cores}: this machine has {cores} usable "
                   f"core{'s' if cores != 1 else ''} (one worker process each)")


def _value(x):
    """A held value's task (module level, so workers import it by name)."""
    return x


def hold(client, value, name: str = "input"):
    """`value` on the cluster as a future that survives the loss of the worker holding it:
    a task returning it (pure=False, a key of its own), so the scheduler runs it again on
    another worker when needed, which `client.scatter` cannot (module docstring). The
    value travels in the task, so the scheduler keeps a copy as long as the future lives."""
    return client.submit(_value, value, key=f"{name}-{uuid.uuid4().hex}", pure=False)


class sigint_ignored:
    """Ignore SIGINT while worker processes are spawned (main thread only; else no-op)."""

    def __init__(self, active: bool):
        self.active, self.old = active, None

    def __enter__(self):
        if self.active and threading.current_thread() is threading.main_thread():
            self.old = signal.signal(signal.SIGINT, signal.SIG_IGN)
        return self

    def __exit__(self, *exc):
        if self.old is not None:
            signal.signal(signal.SIGINT, self.old)


class Cluster:
    """Context manager giving a distributed.Client for `scheduler` (module docstring).
    `what` names the work in error messages ("the evaluation"). A local cluster's
    n_workers is capped by local_workers (self.note then says so)."""

    def __init__(self, scheduler=None, n_workers: int = 2, processes: bool = True,
                 what: str = "this work"):
        self.scheduler, self.n_workers, self.processes = scheduler, int(n_workers), processes
        self.what = what
        self.note = None
        if scheduler is None and self.n_workers >= 1:
            self.n_workers, self.note = local_workers(self.n_workers)
        self.client = self.cluster = None
        self.owned = True

    def __enter__(self):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise HandStudioError(f"{self.what} on Dask needs Dask distributed: pip install "
                                  "'dask[distributed]'") from None
        if self.scheduler is None:
            if self.n_workers < 1:
                raise HandStudioError(f"a local Dask cluster needs at least 1 worker, got "
                                      f"{self.n_workers}")
            try:
                # worker processes inherit an ignored SIGINT (CPython installs its
                # KeyboardInterrupt handler only where SIGINT is at its default), so a Ctrl-C
                # in the terminal reaches only this process, which cancels cleanly
                import dask
                with sigint_ignored(self.processes), warnings.catch_warnings(), \
                        dask.config.set({ENVIRON: worker_environ(), PROFILE: False}):
                    # the scheduler's HTTP endpoint moves to a free port: harmless
                    warnings.filterwarnings("ignore", message="Port .* is already in use")
                    self.cluster = LocalCluster(n_workers=self.n_workers, threads_per_worker=1,
                                                processes=self.processes, dashboard_address=None,
                                                worker_dashboard_address=None)
                self.client = Client(self.cluster)
            except Exception as exc:   # noqa: BLE001
                if self.cluster is not None:
                    self.cluster.close()
                raise HandStudioError(f"cannot start a local Dask cluster ({self.n_workers} "
                                      f"workers): {type(exc).__name__}: {exc} (scripts using "
                                      f"worker processes need an `if __name__ == "
                                      f"'__main__':` guard)") from None
        elif isinstance(self.scheduler, str):
            try:
                self.client = Client(self.scheduler, timeout=20)
            except Exception as exc:   # noqa: BLE001 - OSError, TimeoutError, ...
                raise HandStudioError(f"cannot connect to the Dask scheduler at "
                                      f"{self.scheduler!r}: {exc}") from None
        else:
            self.client = self.scheduler
            self.owned = False
        return self.client

    def __exit__(self, *exc):
        if self.owned:
            # a worker process on a busy machine can take longer than the nanny's 4 s to
            # exit once told to; the nanny then kills it, which is what closing asks for,
            # and warns on stderr: not worth a user's attention here
            nanny = logging.getLogger("distributed.nanny")
            level = nanny.level
            nanny.setLevel(logging.ERROR)
            try:
                self.client.close()
            finally:
                try:
                    if self.cluster is not None:
                        self.cluster.close()
                finally:
                    nanny.setLevel(level)


def event_token(event_name, interval: float = 0.5):
    """The cancel token inside a task: the distributed Event `event_name`, polled at most
    every `interval` seconds (None: a task that cannot be cancelled)."""
    if event_name is None:
        return None
    holder = {}

    def poll() -> bool:
        if "event" not in holder:
            from distributed import Event
            holder["event"] = Event(event_name)
        return holder["event"].is_set()

    return PolledToken(poll, interval)


def as_finished(client, futures, cancel=None, event=None, poll: float = 0.5):
    """Yield each of `futures` (an iterable of distributed Futures) as it finishes
    (finished, erred or cancelled; the caller looks at .status), checking `cancel` every
    `poll` seconds. When it fires: the Event `event` is set (running tasks that poll it
    stop), the pending futures are cancelled, and Cancelled is raised. A cluster that
    loses the work raises HandStudioError."""
    from distributed import wait

    pending = set(futures)
    del futures              # a finished future is the caller's to keep or let go (a held
    while pending:           # one whose worker is lost is computed again while it lives)
        if is_cancelled(cancel):
            if event is not None:
                event.set()
            client.cancel(list(pending))
            raise Cancelled()
        try:
            done, _ = wait(list(pending), timeout=poll, return_when="FIRST_COMPLETED")
        except TimeoutError:
            continue
        except Exception as exc:   # noqa: BLE001 - lost workers, futures cancelled elsewhere
            if is_cancelled(cancel):
                raise Cancelled() from None
            raise HandStudioError(f"the Dask cluster lost the work ({type(exc).__name__}: "
                                  f"{exc})") from None
        for f in done:
            if is_cancelled(cancel):        # cancelled while the caller took the last one:
                break                       # the rest is stopped above
            pending.discard(f)
            yield f


def task_error(future):
    """The exception of a future that did not finish (a cancelled one's too)."""
    try:
        return future.exception()
    except Exception as exc:   # noqa: BLE001 - cancelled futures raise here
        return exc
