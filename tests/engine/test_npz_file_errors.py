"""What a user is told when the file given as a model or a fit result is something else: a
fit result where a model is wanted, a text file, a lone .npy, an .npz with object arrays.
The message names the file and says what it is, without NumPy's advice to load pickles."""
from __future__ import annotations

import numpy as np
import pytest

from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.fit.result import load_result
from handstudio.engine.model.hand_model import load_model, save_model


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("npz")
    (d / "text.npz").write_text("hello, I am not an archive\n")
    np.save(d / "lone.npy", np.zeros((3, 3)))
    (d / "lone.npy").rename(d / "lone.npz")
    np.savez(d / "objects.npz", a=np.array([{"x": 1}], dtype=object))
    (d / "empty.npz").write_bytes(b"")
    return d


@pytest.mark.parametrize("loader", [load_model, load_result])
@pytest.mark.parametrize("name, words", [
    ("text.npz", "not a NumPy .npz archive"),
    ("lone.npz", "a single NumPy array (.npy)"),
    ("objects.npz", "object arrays"),
    ("empty.npz", "empty"),
])
def test_unreadable_files_say_what_they_are(files, loader, name, words):
    with pytest.raises(HandStudioError) as e:
        loader(files / name)
    msg = str(e.value)
    assert msg.startswith(str(files / name)) and words in msg, msg
    assert "allow_pickle" not in msg and "pickle.load" not in msg


def test_a_fit_result_given_as_a_model_says_so(tmp_path):
    from handstudio.engine.model.template import load_template

    m = load_template()
    fake_fit = tmp_path / "fit.npz"
    np.savez(fake_fit, kind=np.array("handstudio-fit"), format_version=np.array(1))
    with pytest.raises(HandStudioError, match="is a fit result, not a model file.*export"):
        load_model(fake_fit)
    save_model(m, tmp_path / "m.npz")
    with pytest.raises(HandStudioError, match="is a model file, not a fit result"):
        load_result(tmp_path / "m.npz")
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(2))
    with pytest.raises(HandStudioError, match="no kind tag"):
        load_model(other)
