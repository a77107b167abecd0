"""engine.fit.auto_init.search_initial_pose on a frame where it once failed: a synthetic 3D
closed hand with the thumb along the fingers (the 20-subject evaluation's subject-018,
frame 1), which the 'fist' preset started with the thumb tucked 40-90 degrees too far; the
fist-with-the-thumb-out preset finds it."""
import numpy as np

from handstudio.engine.data.synth import generate_dataset
from handstudio.engine.evaluate.protocol import EvalOptions, load_subjects
from handstudio.engine.fit.auto_init import search_initial_pose
from handstudio.engine.fit.subject import default_options
from handstudio.engine.model.template import load_template


def test_closed_hand_with_the_thumb_out_is_found(tmp_path):
    root = tmp_path / "ds"
    generate_dataset(root, 20, 5, kind="3d", n_points=600, seed=11)
    names, _groups, subjects = load_subjects(root, EvalOptions(points=600), seed=0)
    frame = subjects[names.index("subject-018")][1]
    truth = np.load(root / "subject-018" / "truth" / "000001.npz", allow_pickle=False)["theta"]
    model = load_template()
    theta, _beta, info = search_initial_pose(model, frame, options=default_options(model))
    thumb = [i for i, n in enumerate(model.dof_names) if n.startswith("thumb")]
    err = np.degrees(np.abs(theta - truth)[thumb])
    assert info["preset"] == "fist-thumb-out"
    assert err.max() < 25.0, dict(zip([model.dof_names[i] for i in thumb], err.round(1)))
