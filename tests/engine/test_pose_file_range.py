"""Pose files of impossible values (issue 20 item 9): 1e300 or 1e308 anywhere, 1e6 rad
joint angles, a translation of kilometres are one line naming the file, the frame and the
DOF; joint angles within a turn but beyond the model's limits are brought to them."""
import json

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.formats.pose_file import clamp_to_limits, load_pose_file
from handstudio.engine.model.template import load_template


@pytest.fixture(scope="module")
def model():
    return load_template()


@pytest.mark.parametrize("k, value, cause", [(10, 1e300, "rad is no angle"),
                                             (0, 1e308, "rad is no angle"),
                                             (7, 1e6, "rad is no angle"),
                                             (4, 1e3, "m is no translation"),
                                             (5, -1e308, "m is no translation")])
def test_impossible_values_are_one_line(model, tmp_path, k, value, cause):
    th = np.zeros((2, model.n_dofs))
    th[1, k] = value
    f = tmp_path / "pose.json"
    f.write_text(json.dumps({"theta": th.tolist()}))
    with pytest.raises(HandStudioError) as e:
        load_pose_file(f, model.n_dofs, model.dof_names)
    msg = str(e.value)
    assert msg.startswith(f"{f}: frame 1, {model.dof_names[k]}: ") and cause in msg
    np.save(tmp_path / "pose.npy", th[1])
    with pytest.raises(HandStudioError, match=cause):
        load_pose_file(tmp_path / "pose.npy", model.n_dofs)


def test_joint_angles_beyond_the_limits_are_brought_to_them(model):
    th = np.zeros((1, model.n_dofs))
    th[0, 6] = model.theta_max[6] + 1.0
    th[0, 7] = model.theta_min[7] - 0.5
    th[0, 0] = 3.0                                     # a global rotation: left alone
    out, moved = clamp_to_limits(th, model)
    assert moved == 2 and out[0, 6] == model.theta_max[6] and out[0, 7] == model.theta_min[7]
    assert out[0, 0] == 3.0 and th[0, 6] == model.theta_max[6] + 1.0     # input untouched
    assert clamp_to_limits(np.zeros(model.n_dofs), model)[1] == 0
