"""`handstudio fit DATASET` (engine.jobs.dataset_fit) on a LocalCluster of 2 worker processes:
each subject's result equals the one-subject command's, an interrupted run keeps what
finished and the same call fits only the rest, a results folder of other settings is
refused, summary.json / summary.csv, the command line."""
import csv
import json
import shutil

import numpy as np
import pytest

from handstudio.app import cli
from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.cluster import Cluster
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.jobs.dataset_fit import SUMMARY_CSV, SUMMARY_JSON, fit_dataset, read_summary
from handstudio.engine.fit.result import load_result
from handstudio.engine.formats.recording import is_dataset_folder

POINTS = 120


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """3 synthetic subjects x 1 frame of 120 full 3D points."""
    from handstudio.engine.data.synth import generate_dataset
    out = tmp_path_factory.mktemp("fitds") / "ds"
    generate_dataset(out, 3, 1, kind="3d", n_points=POINTS, seed=3)
    return out


@pytest.fixture(scope="module")
def client():
    with Cluster(None, 2, processes=True) as c:
        yield c


@pytest.fixture(scope="module")
def fitted(dataset, client, tmp_path_factory):
    out = tmp_path_factory.mktemp("fitres") / "results"
    seen = []
    summary = fit_dataset(dataset, out, schedule="quick", points=POINTS, scheduler=client,
                          progress=lambda step, total, info: seen.append((step, total, info)))
    return out, summary, seen


def test_dataset_folder_is_told_from_subject_and_recording_folders(dataset):
    assert is_dataset_folder(dataset)
    assert not is_dataset_folder(dataset / "subject-000")
    assert not is_dataset_folder(dataset / "subject-000" / "recording")


def test_each_subject_equals_the_one_subject_command(dataset, fitted, tmp_path):
    out, summary, seen = fitted
    assert summary["done"] == 3 and summary["failed"] == 0 and summary["pending"] == 0
    assert [s for s, _, _ in seen] == [1, 2, 3] and all(i["status"] == "done" for *_, i in seen)
    for name in ("subject-000", "subject-001", "subject-002"):
        one = tmp_path / f"{name}.npz"
        assert cli.main(["fit", str(dataset / name), "--out", str(one), "--schedule", "quick",
                         "--points", str(POINTS), "--quiet"]) == 0
        a, b = load_result(out / f"{name}.npz"), load_result(one)
        assert a.n_frames == b.n_frames == 1
        assert np.allclose(a.thetas, b.thetas, rtol=0, atol=1e-7)
        assert np.allclose(a.beta, b.beta, rtol=0, atol=1e-9)
        assert np.array_equal(a.points[0], b.points[0])
        assert a.report["rmse_mm"] == pytest.approx(b.report["rmse_mm"], rel=1e-6)
        # synthetic data: the ground truth is scored as the one-subject command scores it
        assert a.report["ground_truth"]["surface_rmse_mm"] == pytest.approx(
            b.report["ground_truth"]["surface_rmse_mm"], rel=1e-6)
        assert a.report["dataset_fit"]["subject"] == name


def test_summary_json_and_csv(fitted):
    out, summary, _ = fitted
    doc = read_summary(out)
    assert doc["fingerprint"] == summary["fingerprint"] and doc["total"] == 3
    rows = doc["subjects"]
    assert [r["subject"] for r in rows] == ["subject-000", "subject-001", "subject-002"]
    for r in rows:
        rep = load_result(out / r["result"]).report
        assert r["points"] == POINTS and r["frames"] == 1
        assert r["rmse_mm"] == pytest.approx(rep["rmse_mm"]) and len(r["beta"]) == len(rep["beta"])
        assert isinstance(r["warnings"], list) and r["seconds"] > 0
    with open(out / SUMMARY_CSV, newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [t["subject"] for t in table] == [r["subject"] for r in rows]
    assert float(table[1]["rmse_mm"]) == pytest.approx(rows[1]["rmse_mm"], rel=1e-5)
    assert all(t["status"] == "done" for t in table)


def test_interrupted_run_keeps_what_finished_and_resumes_the_rest(dataset, fitted, client,
                                                                  tmp_path):
    out = tmp_path / "results"
    with pytest.raises(Cancelled):       # cancelled once the first subject has finished
        fit_dataset(dataset, out, schedule="quick", points=POINTS, scheduler=client,
                    cancel=lambda: (out / SUMMARY_JSON).is_file()
                    and read_summary(out)["done"] >= 1)
    first = read_summary(out)
    done = {r["subject"] for r in first["subjects"] if r["status"] == "done"}
    assert done and first["done"] == len(done)
    for r in first["subjects"]:          # a result file exactly for every finished subject
        assert (out / f"{r['subject']}.npz").is_file() == (r["subject"] in done)
    stamps = {n: (out / f"{n}.npz").stat().st_mtime_ns for n in done}
    seen = []
    summary = fit_dataset(dataset, out, schedule="quick", points=POINTS, scheduler=client,
                          progress=lambda step, total, info: seen.append(info))
    assert {i["subject"] for i in seen if i["status"] == "resumed"} == done
    assert {i["subject"] for i in seen if i["status"] == "done"} == \
        {"subject-000", "subject-001", "subject-002"} - done
    assert summary["done"] == 3 and summary["pending"] == 0
    assert {n: (out / f"{n}.npz").stat().st_mtime_ns for n in done} == stamps   # untouched
    # the same results as the uninterrupted run
    for n in ("subject-000", "subject-001", "subject-002"):
        a, b = load_result(out / f"{n}.npz"), load_result(fitted[0] / f"{n}.npz")
        assert np.allclose(a.thetas, b.thetas, rtol=0, atol=1e-7)
    # a finished folder: nothing to fit, no cluster needed
    again = fit_dataset(dataset, out, schedule="quick", points=POINTS, scheduler=client)
    assert all(r["resumed"] for r in again["subjects"])


def test_results_of_other_settings_are_refused(dataset, fitted, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(fitted[0], out)
    with pytest.raises(HandStudioError, match=r"summary\.json: the results of a fit with another"):
        fit_dataset(dataset, out, schedule="quick", points=POINTS + 1)
    (out / SUMMARY_JSON).unlink()        # the result files say it too
    with pytest.raises(HandStudioError, match=r"subject-000\.npz: a fit with another model"):
        fit_dataset(dataset, out, schedule="fast", points=POINTS)
    with pytest.raises(HandStudioError, match="is the dataset folder"):
        fit_dataset(dataset, dataset, schedule="quick")
    with pytest.raises(HandStudioError, match="inside the subject folder"):
        fit_dataset(dataset, dataset / "subject-001" / "res", schedule="quick")


def test_results_of_another_dataset_are_refused(dataset, fitted, tmp_path):
    """A results folder resumes by subject name: another dataset's same-named subjects
    must not take its results."""
    other = tmp_path / "other"
    shutil.copytree(dataset, other)
    out = tmp_path / "copy"
    shutil.copytree(fitted[0], out)
    with pytest.raises(HandStudioError, match=r"summary\.json: the results of another dataset"):
        fit_dataset(other, out, schedule="quick", points=POINTS)
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in fitted[0].iterdir())


def test_summary_of_another_kind_is_refused(dataset, tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / SUMMARY_JSON).write_text(json.dumps({"kind": "something else"}))
    with pytest.raises(HandStudioError, match=r"summary\.json: not a dataset fit summary"):
        fit_dataset(dataset, out, schedule="quick")


def test_command_line_fits_a_dataset(dataset, fitted, tmp_path, capsys):
    out = tmp_path / "cli"
    shutil.copytree(fitted[0], out)
    (out / "subject-002.npz").unlink()           # one subject left to fit
    rc = cli.main(["fit", str(dataset), "--out", str(out), "--schedule", "quick", "--points",
                   str(POINTS), "--workers", "1"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "fitted 3 of 3 subjects (2 from an earlier run)" in cap.out
    assert "3/3 subjects  subject-002: rmse" in cap.err
    assert read_summary(out)["done"] == 3


def test_command_line_refuses_options_that_do_not_apply(dataset, tmp_path, capsys):
    for extra, msg in ((["--report", str(tmp_path / "r.json")], "--report is not for a dataset"),
                       (["--camera", "kinect2"], "--camera is not for a dataset"),
                       (["--workers", "0"], "--workers must be at least 1"),
                       (["--workers", "2", "--scheduler", "tcp://x:1"], "either --workers")):
        assert cli.main(["fit", str(dataset), "--out", str(tmp_path / "o"), *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("handstudio: error: ") and msg in err and err.count("\n") == 1
    one = dataset / "subject-000"
    assert cli.main(["fit", str(one), "--out", str(tmp_path / "x.npz"), "--workers", "2"]) == 2
    assert "--workers and --scheduler are for a dataset folder" in capsys.readouterr().err
    assert cli.main(["fit", str(dataset), "--out", str(tmp_path / "x.npz")]) == 2
    assert "a dataset's results are a folder" in capsys.readouterr().err


def test_warnings_name_what_needs_a_look():
    from handstudio.engine.jobs.dataset_fit import subject_warnings
    good = {"converged": True, "within_5mm": 0.99,
            "per_frame": [{"rmse_mm": 1.0}, {"rmse_mm": 1.2}, {"rmse_mm": 1.1}]}
    assert subject_warnings(good) == []
    bad = {"converged": False, "stopped": "iterations", "within_5mm": 0.5,
           "per_frame": [{"rmse_mm": 1.0}, {"rmse_mm": 9.0}, {"rmse_mm": 1.2}]}
    w = subject_warnings(bad)
    assert w == ["did not converge (stopped: iterations)", "only 50% of points within 5 mm",
                 "frame 1: rmse 9.0 mm (median 1.2; check its pose)"]
    # a frame twice as bad but within 5 mm is not flagged
    assert subject_warnings({"per_frame": [{"rmse_mm": 1.0}, {"rmse_mm": 4.0}]}) == []


class _HeldSubject:
    """A subject whose frames are held in memory (as the window's are): no folder."""

    def __init__(self, name, frames):
        self.name, self.path, self._frames = name, None, list(frames)

    def frames(self, options=None):
        return iter(self._frames)


def test_subjects_held_in_memory_are_fitted_as_from_their_folder(dataset, fitted, client,
                                                                  tmp_path):
    """A Dataset without a folder, its subject's frames in memory (the window's "Fit all
    subjects"): the same result as the folder's subject."""
    from handstudio.engine.data.depth import DepthOptions
    from handstudio.engine.formats.recording import Dataset, read_subject

    frames = list(read_subject(dataset / "subject-001").frames(DepthOptions(max_points=POINTS)))
    ds = Dataset(None, (_HeldSubject("subject-001", frames),))
    summary = fit_dataset(ds, tmp_path / "held", schedule="quick", points=POINTS,
                          scheduler=client)
    assert summary["done"] == 1 and summary["dataset"] is None
    a = load_result(tmp_path / "held" / "subject-001.npz")
    b = load_result(fitted[0] / "subject-001.npz")
    assert np.allclose(a.thetas, b.thetas, rtol=0, atol=1e-7)
    assert a.report["dataset_fit"]["dataset"] is None


@pytest.mark.parametrize("name", ["../up", "a/b", "a\\b", ".hidden", "", " "])
def test_a_subject_name_that_cannot_name_a_file_is_refused(name, tmp_path):
    from handstudio.engine.formats.recording import Dataset

    ds = Dataset(None, (_HeldSubject(name, []),))
    with pytest.raises(HandStudioError, match="cannot name a result file"):
        fit_dataset(ds, tmp_path / "out", schedule="quick")
    assert not (tmp_path / "out").exists()
