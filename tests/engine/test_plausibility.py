"""A fit that is not a hand says so (issue 15): the flat wall, the depth image read with a
unit 8x off and the mirrored hand each give a warning naming the likely cause, on the
command line (stderr) and in the report JSON; engine.fit.plausibility's thresholds."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from handstudio.app.cli import main
from handstudio.engine.data.frame import Frame
from handstudio.engine.fit.plausibility import check_fit
from handstudio.engine.formats.clouds import save_points
from handstudio.engine.model.store import default_model
from handstudio.engine.model.template import mirror_model

REAL = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"
FAST = ["--schedule", "quick", "--cloud-points", "400", "--quiet"]


def _fit(tmp_path, capsys, cloud, *extra):
    out, rep = tmp_path / "r.npz", tmp_path / "r.json"
    assert main(["fit", str(cloud), "--out", str(out), "--report", str(rep), *FAST, *extra]) == 0
    err = capsys.readouterr().err
    report = json.loads(rep.read_text())
    return err, report


def test_a_flat_wall_is_not_a_hand(tmp_path, capsys):
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.4, 0.4, size=(2000, 2))
    wall = tmp_path / "wall.ply"
    save_points(wall, np.c_[xy, np.full(len(xy), 0.8)], np.tile([0.0, 0.0, -1.0], (len(xy), 1)))
    err, report = _fit(tmp_path, capsys, wall, "--no-side-check")
    assert "warning: this does not look like a hand" in err and "nothing was segmented" in err
    codes = [w["code"] for w in report["warnings"]]
    assert "not-a-hand" in codes
    assert any("nothing was segmented" in w["cause"] for w in report["warnings"])
    assert report["notes"] == ["wall.ply: 2000 points subsampled to 400"]


def test_a_tilted_wall_is_not_a_hand():
    """The engine check alone, on a FitResult-like fit of a tilted plane."""
    from handstudio.engine.fit.schedules import fit_schedule
    from handstudio.engine.fit.subject import default_options, fit_subject

    m = default_model()
    rng = np.random.default_rng(1)
    uv = rng.uniform(-0.3, 0.3, size=(400, 2))
    p = np.c_[uv[:, 0], uv[:, 1] * np.cos(0.6), 0.7 + uv[:, 1] * np.sin(0.6)]
    res = fit_subject(m, [Frame(points=p, source="tilted")],
                      options=default_options(m, schedule=fit_schedule("quick")))
    w = check_fit(res, [Frame(points=p)])
    assert w and w[0]["code"] == "not-a-hand" and "nothing was segmented" in w[0]["cause"]


def test_depth_read_with_a_unit_8x_off_names_the_depth_unit(tmp_path, capsys):
    # SR305 counts are 0.125 mm; read as 1 mm the hand is 8x too far and too large
    code = main(["fit", str(REAL / "30.png"), "--camera", "sr305", "--depth-unit", "1",
                 "--out", str(tmp_path / "r.npz"), *FAST])
    err = capsys.readouterr().err
    assert code == 2 and "30.png" in err and "wrong depth unit" in err
    assert "--depth-unit" in err and not (tmp_path / "r.npz").exists()


def test_depth_at_a_distance_no_hand_is_held_is_flagged():
    from handstudio.engine.data.camera import camera_preset
    from handstudio.engine.fit.result import FitResult

    m = default_model()
    from handstudio.engine.model.kinematics import pose_vertices

    theta = m.zero_pose()
    theta[5] = 2.4                                     # 2.4 m: beyond an SR305's 1.5 m
    pts = pose_vertices(m, theta, m.default_beta())
    n = len(pts)
    res = FitResult(model=m, beta=m.default_beta(), thetas=theta[None], init_thetas=theta[None],
                    init_method="auto", points=[pts], normals=[None], faces=[np.zeros(n, np.int64)],
                    barys=[np.full((n, 2), 0.3)], distances=[np.full(n, 0.001)],
                    report={"rmse_mm": 1.0, "within_10mm": 1.0})
    w = check_fit(res, [Frame(points=pts, camera=camera_preset("sr305"))])
    assert [x["code"] for x in w] == ["depth-unit"] and "2.4" in w[0]["message"]
    assert check_fit(res, [Frame(points=pts)]) == []   # a plain cloud: no camera to judge by


def test_a_left_hand_fitted_as_a_right_suggests_left(tmp_path, capsys):
    from handstudio.engine.data.synth import sample_3d, sample_pose

    left = mirror_model(default_model())
    rng = np.random.default_rng(0)
    d = sample_3d(left, sample_pose(left, rng), 800, rng)
    cloud = tmp_path / "left.ply"
    save_points(cloud, d["points"], d["normals"])
    err, report = _fit(tmp_path, capsys, cloud)
    assert "--left" in err and "probably a left hand" in err
    side = [w for w in report["warnings"] if w["code"] == "side"]
    assert side and "--left" in side[0]["cause"]
    assert report["side_check"]["mirrored_rmse_mm"] < report["side_check"]["fit_rmse_mm"]


def test_a_right_hand_gives_no_warning(tmp_path, capsys):
    from handstudio.engine.data.synth import sample_3d, sample_pose

    m = default_model()
    rng = np.random.default_rng(3)
    d = sample_3d(m, sample_pose(m, rng), 800, rng)
    cloud = tmp_path / "right.ply"
    save_points(cloud, d["points"], d["normals"])
    err, report = _fit(tmp_path, capsys, cloud)
    assert report["warnings"] == [] and "warning" not in err
