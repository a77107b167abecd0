"""Where the commands write: a bad --out / --report / OUT is refused in one line before any
work is done (not after a fit, an evaluation or a training run), and never as a traceback."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from handstudio.app import cli

REAL = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"


def _one_line_error(r):
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("handstudio: error: "), r.stderr
    return lines[0]


@pytest.fixture
def never_fit(monkeypatch):
    """Any fit / evaluation / training started fails the test: the output check must come
    first."""
    import handstudio.engine.jobs.evaluation
    import handstudio.engine.fit.subject
    import handstudio.engine.learn.training

    def boom(*_a, **_k):
        raise AssertionError("the work started before the output path was checked")

    monkeypatch.setattr(handstudio.engine.fit.subject, "fit_subject", boom)
    monkeypatch.setattr(handstudio.engine.jobs.evaluation, "evaluate", boom)
    monkeypatch.setattr(handstudio.engine.learn.training, "train_model", boom)


def test_fit_refuses_bad_outputs_before_fitting(tmp_path, capsys, never_fit):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    base = ["fit", str(REAL / "30.png"), "--camera", "sr305", "--quiet"]
    cases = [
        (["--out", str(tmp_path / "r.npz"), "--report", str(tmp_path / "nodir" / "r.json")],
         "nodir"),
        (["--out", str(tmp_path)], "folder"),
        (["--out", str(a_file / "r.npz")], "a_file"),
        (["--out", str(tmp_path / "hand.glb")], "handstudio export"),
    ]
    for extra, word in cases:
        assert cli.main(base + extra) == 2, extra
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("handstudio: error: ") and word in err[0], err
    assert not (tmp_path / "r.npz").exists()           # nothing half-written


def test_train_and_eval_refuse_bad_outputs_before_the_work(tmp_path, capsys, never_fit):
    from handstudio.engine.data.synth import generate_dataset

    ds = tmp_path / "ds"
    generate_dataset(ds, 2, 1, n_points=100, seed=0)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    for args, word in (
            (["train", str(ds), "-K", "2", "--out", str(a_file / "m.npz")], "a_file"),
            (["train", str(ds), "-K", "2", "--out", str(tmp_path / "m.glb")], ".npz"),
            (["eval", str(ds), "-K", "1", "--out", str(a_file)], "not a folder"),
            (["eval", str(ds), "-K", "1", "--out", str(a_file / "rep")], "a_file")):
        assert cli.main(args + ["--quiet"]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("handstudio: error: ") and word in err[0], err


def test_synth_into_a_path_under_a_file_is_one_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    r = subprocess.run([sys.executable, "-m", "handstudio.app.cli", "synth", str(a_file / "ds"),
                        "--subjects", "1", "--frames", "1", "--quiet"],
                       capture_output=True, text=True, timeout=120)
    line = _one_line_error(r)
    assert "a_file" in line and "Traceback" not in r.stderr


def test_check_writable(tmp_path):
    from handstudio.engine.core.atomic_file import check_writable
    from handstudio.engine.core.errors import HandStudioError

    assert check_writable(tmp_path / "x.npz") == tmp_path / "x.npz"
    assert check_writable(tmp_path / "new" / "deeper" / "x.npz", make_parents=True)
    assert not (tmp_path / "new").exists()              # a check, not a mkdir
    with pytest.raises(HandStudioError, match="does not exist"):
        check_writable(tmp_path / "new" / "x.npz")
    (tmp_path / "f").write_text("x")
    with pytest.raises(HandStudioError, match="not a folder"):
        check_writable(tmp_path / "f" / "deeper" / "x.npz", make_parents=True)
    with pytest.raises(HandStudioError, match="is a folder"):
        check_writable(tmp_path)


def test_counts_are_checked_before_the_work(tmp_path, capsys, never_fit):
    """fit --points -5 was a NumPy traceback, --points 0 an unrelated normals error; train
    took --points 0, --iterations 0 (a run that changes nothing) and --max-frames 0 (read
    as 'all frames') without a word, where eval refuses them."""
    from handstudio.engine.data.synth import generate_dataset

    ds = tmp_path / "ds"
    generate_dataset(ds, 2, 1, n_points=100, seed=0)
    out = str(tmp_path / "m.npz")
    for args, word in (
            (["fit", str(REAL / "30.png"), "--points", "-5", "--out", out], "--points"),
            (["fit", str(REAL / "30.png"), "--points", "0", "--out", out], "--points"),
            (["train", str(ds), "--points", "0", "--out", out], "--points"),
            (["train", str(ds), "--iterations", "0", "--out", out], "--iterations"),
            (["train", str(ds), "--repeats", "0", "--out", out], "--repeats"),
            (["train", str(ds), "--max-frames", "0", "--out", out], "--max-frames")):
        assert cli.main(args + ["--quiet"]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("handstudio: error: ") and word in err[0], err


def test_a_pose_file_with_the_wrong_number_of_poses_names_itself(tmp_path, capsys, never_fit):
    import json

    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"theta": [[0.0] * 29] * 3}))
    assert cli.main(["fit", str(REAL), "--init", str(pose), "--out", str(tmp_path / "r.npz"),
                     "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"handstudio: error: {pose}: ") and "3 poses" in err and "4 frames" in err, err
