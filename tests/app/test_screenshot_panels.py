"""`handstudio screenshot OUT --open FILE [--fit | --fit-all] --panel ...` (issue 23 item 7):
each panel rendered at the size asked for after opening a file; a fit that fails ends it
with one line and status 2; the user's settings are not touched."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tests.app.test_window_state import grouped, results  # noqa: F401


@pytest.fixture(scope="module")
def fitted_project(tmp_path_factory, grouped, results):  # noqa: F811
    """A project of `grouped` with each subject's fit result (made without a window)."""
    from handstudio.app import session as sess
    from handstudio.engine.files.project import save_project
    from handstudio.engine.model.store import default_model

    model = default_model()
    entries = sess.entries_for_folder(grouped)
    for e in entries:
        e.result = results[e.name]
    proj = sess.session_to_project(sess.Session(entries), model, model.zero_pose(),
                                   model.default_beta(), sess.FitChoices())
    path = tmp_path_factory.mktemp("shots") / "fitted.hsproj"
    save_project(path, proj)
    return path


def _varied(path) -> float:
    a = np.asarray(Image.open(path).convert("RGB")).astype(int)
    return float((np.abs(a - np.median(a, axis=(0, 1))).sum(-1) > 40).mean())


@pytest.mark.parametrize("panel", ["view", "scatter", "residuals", "basis"])
def test_each_panel_is_rendered_at_the_size_asked_for(fitted_project, tmp_path, panel):
    from handstudio.app import cli
    from handstudio.app.settings import settings

    before = settings().value("files/recent")
    out = tmp_path / f"{panel}.png"
    assert cli.main(["screenshot", str(out), "--open", str(fitted_project), "--panel", panel,
                     "--size", "900x640", "--axes", "pair:1,2"]) == 0
    assert Image.open(out).size == (900, 640)
    assert _varied(out) > 0.01, panel                  # markers, bars, hands: not blank
    assert settings().value("files/recent") == before  # its window's settings are its own


def test_the_energy_of_a_fit_made_for_the_picture(grouped, tmp_path):  # noqa: F811
    from handstudio.app import cli

    out = tmp_path / "energy.png"
    assert cli.main(["screenshot", str(out), "--open", str(grouped), "--fit", "--schedule",
                     "quick", "--panel", "energy", "--size", "800x400"]) == 0
    assert Image.open(out).size == (800, 400) and _varied(out) > 0.002


def test_a_fit_that_fails_exits_with_one_line(tmp_path, capsys):
    from handstudio.app import cli
    from handstudio.engine.formats.clouds import save_points

    tiny = tmp_path / "tiny.ply"
    save_points(tiny, np.random.default_rng(0).normal([0, 0, 0.5], 0.02, (6, 3)))
    out = tmp_path / "never.png"
    assert cli.main(["screenshot", str(out), "--open", str(tiny), "--fit"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handstudio: error: fit failed: ")
    assert "at least 10 points" in err[0]
    assert not out.exists()


def test_a_file_that_does_not_open_exits_with_one_line(tmp_path, capsys):
    from handstudio.app import cli

    bad = tmp_path / "broken.ply"
    bad.write_bytes(b"ply\nformat nonsense\n")
    assert cli.main(["screenshot", str(tmp_path / "x.png"), "--open", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.ply" in err[0]
