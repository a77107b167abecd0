"""One run per results folder (engine.core.folder_lock, issue 20 item 4): a second run is
refused naming who holds the lock, a dead local holder's lock is taken over and said so, a
lock of another host never is, nested locks in one process are one lock."""
import json
import os
import socket
import subprocess
import sys

import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.folder_lock import LOCK_NAME, folder_lock, lock_holder


def _dead_pid() -> int:
    """The pid of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_the_lock_names_its_holder_and_goes_on_release(tmp_path):
    with folder_lock(tmp_path / "out", "handstudio fit DATASET") as lock:
        doc = lock_holder(tmp_path / "out")
        assert doc["pid"] == os.getpid() and doc["host"] == socket.gethostname()
        assert doc["what"] == "handstudio fit DATASET" and doc["started"]
        assert lock.note is None
    assert not (tmp_path / "out" / LOCK_NAME).exists()
    assert not (tmp_path / "out").exists()           # made for the run, left empty: removed


def test_a_second_run_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "out"
    code = ("import sys, time; from handstudio.engine.core.folder_lock import folder_lock\n"
            "with folder_lock(sys.argv[1], 'handstudio eval'):\n"
            "    print('held', flush=True); sys.stdin.readline()\n")
    holder = subprocess.Popen([sys.executable, "-c", code, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(HandStudioError) as e:
            with folder_lock(out, "handstudio eval"):
                pass
        msg = str(e.value)
        assert f"in use by another run (process {holder.pid} on {socket.gethostname()}" in msg
        assert "running handstudio eval" in msg and "\n" not in msg
    finally:
        holder.stdin.write("\n")
        holder.stdin.close()
        holder.wait(60)
    with folder_lock(out):                            # released by the holder: free again
        pass


def test_a_stale_lock_of_a_dead_process_is_taken_over_and_said(tmp_path):
    pid = _dead_pid()
    (tmp_path / LOCK_NAME).write_text(json.dumps(
        {"pid": pid, "host": socket.gethostname(), "started": "2026-01-01 10:00:00",
         "what": "handstudio fit DATASET", "token": "x"}))
    with folder_lock(tmp_path) as lock:
        assert lock_holder(tmp_path)["pid"] == os.getpid()
        assert f"took over the lock of process {pid}" in lock.note
        assert "no longer runs" in lock.note
    assert not (tmp_path / LOCK_NAME).exists()
    assert tmp_path.is_dir()                          # not made by the lock: kept


def test_a_lock_of_another_host_is_never_taken_over(tmp_path):
    (tmp_path / LOCK_NAME).write_text(json.dumps(
        {"pid": _dead_pid(), "host": "elsewhere.example", "started": "x", "what": "y",
         "token": "t"}))
    with pytest.raises(HandStudioError, match=r"elsewhere\.example.*if that run is over, remove"):
        with folder_lock(tmp_path):
            pass
    assert (tmp_path / LOCK_NAME).exists()
    (tmp_path / LOCK_NAME).write_text("not json")
    with pytest.raises(HandStudioError, match="does not say who holds it"):
        with folder_lock(tmp_path):
            pass


def test_nested_locks_of_one_process_are_one(tmp_path):
    with folder_lock(tmp_path, "outer") as a:
        with folder_lock(tmp_path, "inner"):
            assert lock_holder(tmp_path)["what"] == "outer"
        assert lock_holder(tmp_path)["what"] == "outer"   # the inner release keeps it
        assert a.note is None
    assert lock_holder(tmp_path) is None
