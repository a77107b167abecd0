"""What `handstudio fit` accepts as FRAMES, as a user names them: a subject folder (its
recordings), a depth image inside a recording folder (the folder's camera.json), and a
dataset folder (refused: a fit is of one subject, with the subject folders named)."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.inputs import load_frames

REAL = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset

    out = tmp_path_factory.mktemp("fi") / "ds"
    generate_dataset(out, 2, 2, n_points=120, seed=4)
    return out


def test_a_subject_folder_gives_its_recordings_frames(ds):
    sub = ds / "subject-001"
    frames = load_frames([sub])
    direct = load_frames([sub / "recording"])
    assert len(frames) == len(direct) == 2
    for a, b in zip(frames, direct):
        assert np.allclose(a.points, b.points) and a.source == b.source


def test_a_dataset_folder_is_refused_naming_its_subjects(ds):
    with pytest.raises(HandStudioError, match=r"dataset folder \(2 subjects\).*subject-000"):
        load_frames([ds])


def test_a_depth_image_in_a_recording_uses_its_camera(tmp_path):
    frames = load_frames([REAL / "110.png"])                 # no --camera
    rec = [f for f in load_frames([REAL]) if f.source.endswith("110.png")]
    assert len(frames) == 1 and len(rec) == 1
    assert frames[0].camera is not None and frames[0].camera.name == rec[0].camera.name
    assert np.allclose(frames[0].points, rec[0].points)
    # a depth image with no camera.json beside it still needs one named
    lone = tmp_path / "110.png"
    shutil.copy(REAL / "110.png", lone)
    with pytest.raises(HandStudioError, match="needs a camera"):
        load_frames([lone])
