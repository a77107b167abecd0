"""The second hostile pass on the command line (issue 20 items 1, 2, 4, 5, 6): a results
folder's foreign files are never replaced, one unreadable subject fails alone, a locked
folder is refused naming its holder, local workers are capped by the cores, non-finite
float flags are refused. Each refusal is one line `handstudio: error: ...`, exit 2."""
import json
import os
import shutil
import socket

import pytest

from handstudio.app import cli
from handstudio.engine.core.cluster import Cluster, local_workers, usable_cores
from handstudio.engine.core.folder_lock import LOCK_NAME

POINTS = 60


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset
    out = tmp_path_factory.mktemp("clirob") / "ds"
    generate_dataset(out, 2, 1, kind="3d", n_points=POINTS, seed=4)
    return out


def one_error(capsys, *needles) -> str:
    err = capsys.readouterr().err
    assert err.startswith("handstudio: error: ") and err.count("\n") == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err
    return err


def test_a_foreign_summary_csv_is_never_replaced(dataset, tmp_path, capsys):
    out = tmp_path / "U"
    out.mkdir()
    (out / "summary.csv").write_text("a,b\n")
    assert cli.main(["fit", str(dataset), "--out", str(out), "--workers", "2", "--quiet"]) == 2
    one_error(capsys, "summary.csv: exists and is not from a dataset fit")
    assert (out / "summary.csv").read_text() == "a,b\n"
    assert sorted(p.name for p in out.iterdir()) == ["summary.csv"]


def _held(folder):
    """A lock of a live process (pid 1) of this host in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / LOCK_NAME).write_text(json.dumps(
        {"pid": 1, "host": socket.gethostname(), "started": "2026-01-01 09:00:00 +0000",
         "what": "handstudio fit DATASET", "token": "other"}))


def test_a_locked_folder_is_refused_naming_its_holder(dataset, tmp_path, capsys):
    out = tmp_path / "R"
    _held(out)
    assert cli.main(["fit", str(dataset), "--out", str(out), "--quiet"]) == 2
    one_error(capsys, f"in use by another run (process 1 on {socket.gethostname()}",
              "started 2026-01-01 09:00:00")
    assert cli.main(["eval", str(dataset), "--out", str(out), "--components", "1",
                     "--quiet"]) == 2
    one_error(capsys, "in use by another run (process 1")
    assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]


def test_report_folders_of_other_files_are_refused(dataset, tmp_path, capsys):
    out = tmp_path / "E"
    out.mkdir()
    (out / "fig3_error_vs_k.png").write_bytes(b"mine")
    assert cli.main(["eval", str(dataset), "--out", str(out), "--components", "1",
                     "--quiet"]) == 2
    one_error(capsys, "fig3_error_vs_k.png: exists and is not from a report")
    (out / "fig3_error_vs_k.png").unlink()
    (out / "report.json").write_text(json.dumps({"kind": "my-notes"}))
    assert cli.main(["eval", str(dataset), "--out", str(out), "--components", "1",
                     "--quiet"]) == 2
    one_error(capsys, "report.json: exists and is not the report of this command")
    assert (out / "report.json").read_text() == json.dumps({"kind": "my-notes"})


@pytest.mark.parametrize("argv, flag", [
    (["train", "DS", "--out", "M.npz", "--l-skin", "nan"], "--l-skin"),
    (["train", "DS", "--out", "M.npz", "--l-skin=-inf"], "--l-skin"),
    (["eval", "DS", "--out", "R", "--l-offset", "inf"], "--l-offset"),
    (["eval", "DS", "--out", "R", "--train-fraction", "nan"], "--train-fraction"),
    (["fit", "DS", "--out", "F.npz", "--depth-unit", "nan"], "--depth-unit"),
])
def test_non_finite_float_flags_are_refused(argv, flag, dataset, tmp_path, capsys):
    argv = [str(dataset) if a == "DS" else str(tmp_path / a) if a[0].isupper() else a
            for a in argv]
    assert cli.main(argv) == 2
    one_error(capsys, f"{flag} must be a finite number")
    assert list(tmp_path.iterdir()) == []


def test_local_workers_are_capped_by_the_cores():
    cores = usable_cores()
    assert cores == len(os.sched_getaffinity(0))
    assert local_workers(cores) == (cores, None)
    n, note = local_workers(1000)
    assert n == cores and note.startswith(f"--workers 1000 capped to {cores}")
    c = Cluster(None, 1000)
    assert c.n_workers == cores and c.note == note
    remote = Cluster("tcp://127.0.0.1:1", 1000)          # a scheduler's size is its own
    assert remote.n_workers == 1000 and remote.note is None


def test_an_unreadable_subject_fails_alone_and_workers_are_capped(dataset, tmp_path, capsys):
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    bad = ds / "subject-001" / "recording" / "camera.json"
    assert bad.is_file()
    bad.write_text('{"format": "handstudio-recording", "kind": "points", "frames": [')
    out = tmp_path / "out"
    rc = cli.main(["fit", str(ds), "--out", str(out), "--workers", "1000", "--schedule",
                   "quick", "--points", str(POINTS), "--quiet"])
    cap = capsys.readouterr()
    assert rc == 2
    assert f"note: --workers 1000 capped to {usable_cores()}" in cap.err
    last = cap.err.strip().splitlines()[-1]
    assert last.startswith("handstudio: error: 1 of 2 subjects failed") and "camera.json" in last
    from handstudio.engine.jobs.dataset_fit import read_summary
    rows = {r["subject"]: r for r in read_summary(out)["subjects"]}
    assert rows["subject-000"]["status"] == "done" and (out / "subject-000.npz").is_file()
    assert rows["subject-001"]["status"] == "failed" and "camera.json" in rows["subject-001"]["error"]
    assert not (out / LOCK_NAME).exists()
