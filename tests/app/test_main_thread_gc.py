"""app.main_thread_gc: with it installed (the app and this test package), cyclic garbage
made by another thread is collected by the GUI thread's timer, never in that thread."""
from __future__ import annotations

import gc
import threading
import weakref

from handstudio.app import main_thread_gc


class _Node:
    pass


def test_worker_thread_garbage_is_collected_in_the_gui_thread(qtbot):
    collector = main_thread_gc.install()        # (the package's fixture installed it)
    assert not gc.isenabled()
    main = threading.get_ident()
    collecting = []

    def seen(phase, info):
        if phase == "start":
            collecting.append(threading.get_ident())

    refs, kept = [], []

    def work():
        for _ in range(20):                      # garbage cycles
            a, b = _Node(), _Node()
            a.other, b.other = b, a
            refs.append(weakref.ref(a))
            del a, b
        # live allocations past generation 0's threshold (the count is allocations minus
        # deallocations, so they stay referenced until the collection)
        kept.extend([_Node()] for _ in range(5 * gc.get_threshold()[0]))

    gc.callbacks.append(seen)
    try:
        t = threading.Thread(target=work)
        t.start()
        t.join()
        assert any(r() is not None for r in refs)        # nothing collected in the thread
        assert main not in collecting and not collecting
        qtbot.waitUntil(lambda: all(r() is None for r in refs), timeout=5000)
    finally:
        gc.callbacks.remove(seen)
        kept.clear()
    assert collecting and set(collecting) == {main}
    assert sum(collector.collections) >= 1


def test_check_collects_the_oldest_generation_past_its_threshold(monkeypatch):
    collector = main_thread_gc.install()
    done = []
    monkeypatch.setattr(gc, "collect", lambda g=2: done.append(g) or 0)
    t0, t1, t2 = collector.threshold
    for counts, want in [((t0 + 1, 0, 0), [0]), ((t0 + 1, t1 + 1, 0), [1]),
                         ((t0 + 1, t1 + 1, t2 + 1), [2]), ((t0, t1 + 1, t2 + 1), [])]:
        done.clear()
        monkeypatch.setattr(gc, "get_count", lambda c=counts: c)
        collector.check()
        assert done == want, counts


def test_uninstall_gives_the_collector_back():
    main_thread_gc.uninstall()
    try:
        assert gc.isenabled()
    finally:
        assert main_thread_gc.install() is not None
        assert not gc.isenabled()
