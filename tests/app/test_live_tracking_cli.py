"""`handstudio track` (a recording to POSES.npz, the report, Ctrl-C) and `handstudio export
POSES.npz` (the animated glTF and the CSV), from the command line. Correctness only."""
from __future__ import annotations

import csv
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from handstudio.app import cli
from handstudio.app.commands import track as track_cmd
from handstudio.engine.files import animation as anim
from tests.engine.test_track_sequence import _rewrite, make_recording

TEMPLATE = str(Path(__file__).resolve().parents[2] / "src" / "handstudio" / "resources"
               / "template_right.npz")
N = 14


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cli") / "take"
    make_recording(folder, n_frames=N, seed=3)
    return folder


@pytest.fixture(scope="module")
def poses(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli-out") / "poses.npz"
    rep = out.with_name("report.json")
    assert cli.main(["track", str(recording), "--out", str(out), "--report", str(rep),
                     "--model", TEMPLATE, "--points", "300", "--quiet"]) == 0
    return out, rep


def test_track_writes_every_frame_and_a_report(poses, capsys):
    out, rep = poses
    seq = anim.load_poses(out)
    assert seq.n_frames == N and seq.complete and list(seq.indices) == list(range(N))
    r = json.loads(rep.read_text())
    assert r == seq.report
    assert r["frames_tracked"] == N and r["frames_dropped"] == 0
    assert r["frames_tracked"] + r["frames_dropped"] + r["frames_without_hand"] == r["frames_selected"]
    assert len(r["per_frame"]) == N and r["rmse_mm"]["median"] is not None
    for k in ("median", "p90"):
        assert r["mae_mm"][k] == pytest.approx(float(np.percentile(seq.mae_mm, 50 if k == "median" else 90)))
    assert r["throughput_fps"] > 0 and r["stopped"] == "finished"


def test_track_frames_selects_a_b_s(recording, tmp_path, capsys):
    out = tmp_path / "sel.npz"
    assert cli.main(["track", str(recording), "--out", str(out), "--frames", "2:12:3",
                     "--model", TEMPLATE, "--points", "300", "--quiet"]) == 0
    seq = anim.load_poses(out)
    assert list(seq.indices) == [2, 5, 8, 11] and seq.timestamps[0] == 0.0
    assert "tracked 4 of 4 frames" in capsys.readouterr().out


def test_ctrl_c_keeps_a_valid_partial_sequence(recording, tmp_path, monkeypatch, capsys):
    """The first Ctrl-C (a real SIGINT, raised here after the third frame) stops after the
    frame being tracked; what was tracked is written, the exit status is 130."""
    real = track_cmd.TrackProgress.__call__

    def progress(self, step, total, info):
        real(self, step, total, info)
        if step == 3:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(track_cmd.TrackProgress, "__call__", progress)
    # Ctrl-C as a terminal gives it (an earlier test in the same process may have left
    # SIGINT ignored; the command must restore whatever it found)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    out = tmp_path / "part.npz"
    rc = cli.main(["track", str(recording), "--out", str(out), "--model", TEMPLATE,
                   "--points", "300"])
    err = capsys.readouterr().err
    assert rc == 130 and "stopping" in err and "kept" in err
    seq = anim.load_poses(out)
    assert seq.n_frames == 3 and not seq.complete and seq.report["stopped"] == "cancelled"
    assert list(seq.indices) == [0, 1, 2]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_export_writes_the_animated_hand_and_the_pose_table(poses, tmp_path, capsys):
    out, _ = poses
    seq = anim.load_poses(out)
    glb = tmp_path / "hand.glb"
    assert cli.main(["export", str(out), "--format", "glb", "--level", "1", "--out", str(glb)]) == 0
    assert f"{N} keys" in capsys.readouterr().out
    import pygltflib

    doc = pygltflib.GLTF2.load_from_bytes(glb.read_bytes())
    assert {doc.accessors[s.input].count for s in doc.animations[0].samplers} == {N}
    table = tmp_path / "poses.csv"
    assert cli.main(["export", str(out), "--out", str(table)]) == 0
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == N and float(rows[-1]["timestamp_s"]) == seq.timestamps[-1]


@pytest.mark.parametrize("argv, words", [
    (["--format", "obj"], "exports as glb or csv, not obj"),
    (["--format", "glb", "--frame", "2"], "--frame is not for a pose sequence"),
])
def test_export_of_poses_refuses_what_does_not_apply(poses, tmp_path, capsys, argv, words):
    out, _ = poses
    rc = cli.main(["export", str(out), "--out", str(tmp_path / "x.glb"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and err.count("\n") == 0
    assert not (tmp_path / "x.glb").exists()


@pytest.mark.parametrize("change, words", [
    ({"thetas": np.zeros((N, 3))}, "expected (frames, "),
    ({"timestamps": np.full(N, np.nan)}, "NaN or infinite"),
    ({"indices": np.arange(N)[::-1].copy()}, "indices must be increasing"),
])
def test_a_hostile_pose_file_gives_one_line_and_status_2(poses, tmp_path, capsys, change, words):
    out, _ = poses
    bad = _rewrite(out, tmp_path / "bad.npz", change)
    target = tmp_path / "hand.glb"
    rc = cli.main(["export", str(bad), "--format", "glb", "--out", str(target)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("handstudio: error: ") and str(bad) in err
    assert words in err and err.count("\n") == 0 and "Traceback" not in err
    assert not target.exists()


@pytest.mark.parametrize("argv, words", [
    (["--out", "x.glb"], "a pose sequence is a .npz file"),
    (["--out", "p.npz", "--points", "5"], "--points must be"),
    (["--out", "p.npz", "--frames", "50:60"], "picks none of its"),
])
def test_track_refuses_bad_arguments_in_one_line(recording, tmp_path, capsys, argv, words):
    argv = [a if not a.endswith((".glb", ".npz")) else str(tmp_path / a) for a in argv]
    rc = cli.main(["track", str(recording), *argv, "--model", TEMPLATE, "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and err.count("\n") == 0


def test_track_of_something_that_is_not_a_recording(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("hello")
    rc = cli.main(["track", str(f), "--out", str(tmp_path / "p.npz"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "not a recording" in err and err.count("\n") == 0


def test_a_damaged_frame_ends_the_track_there_keeping_what_came_before(recording, tmp_path,
                                                                       capsys):
    import shutil

    take = tmp_path / "take"
    shutil.copytree(recording, take)
    (take / "000009.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    out = tmp_path / "p.npz"
    rc = cli.main(["track", str(take), "--out", str(out), "--model", TEMPLATE, "--points",
                   "300", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.count("\n") == 0 and "000009.png" in err and str(out) in err
    seq = anim.load_poses(out)
    assert list(seq.indices) == list(range(9)) and not seq.complete
    assert seq.report["stopped"].startswith("source failed: ")
