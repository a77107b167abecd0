"""A cloud of random noise is not a hand, and not a hand of the other side (issue 20 item
13): the warning names the likely causes in order of evidence, the points forming no
surface first, and suggests no side (nor runs the mirrored fit) for a shapeless cloud."""
import json

import numpy as np

from handstudio.app.cli import main
from handstudio.engine.data.synth import sample_3d, sample_pose
from handstudio.engine.fit.plausibility import SURFACE_MAX, surface_score
from handstudio.engine.formats.clouds import save_points
from handstudio.engine.model.store import default_model


def test_surface_score_tells_a_hand_from_noise():
    m = default_model()
    rng = np.random.default_rng(2)
    for n in (150, 400, 1000):
        hand = sample_3d(m, sample_pose(m, rng), n, rng)["points"]
        assert surface_score(hand) < SURFACE_MAX
        assert surface_score(hand + rng.normal(0, 0.002, hand.shape)) < SURFACE_MAX
        assert surface_score(rng.uniform(-0.08, 0.08, (n, 3))) > SURFACE_MAX
        assert surface_score(rng.normal(0, 0.05, (n, 3))) > SURFACE_MAX
    xy = rng.uniform(-0.3, 0.3, (500, 2))
    assert surface_score(np.c_[xy, np.full(500, 0.7)]) < 1e-12      # a plane


def test_a_noise_cloud_is_named_as_such_with_no_side(tmp_path, capsys):
    rng = np.random.default_rng(0)
    cloud = tmp_path / "noise.ply"
    save_points(cloud, rng.uniform(-0.08, 0.08, (1500, 3)) + [0, 0, 0.5])
    rep = tmp_path / "r.json"
    assert main(["fit", str(cloud), "--out", str(tmp_path / "r.npz"), "--report", str(rep),
                 "--schedule", "quick", "--cloud-points", "400", "--quiet"]) == 0
    err = capsys.readouterr().err
    report = json.loads(rep.read_text())
    (w,) = [w for w in report["warnings"] if w["code"] == "not-a-hand"]
    assert w["cause"].startswith("the points form no surface")
    assert "left hand" not in err and "--left" not in err
    assert not any(x["code"] == "side" for x in report["warnings"])
    assert "side_check" not in report
