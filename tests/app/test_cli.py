"""The `handstudio` command line (headless: no display needed)."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

from handstudio.app import cli

QT_MODULES = ("PySide6", "vtk", "vtkmodules", "pyvista", "pyvistaqt", "qtpy")


def _run(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "handstudio.app.cli", *args], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def test_help_lists_commands():
    r = _run("--help")
    assert r.returncode == 0
    for mod in cli.COMMANDS:
        name = mod.rsplit(".", 1)[1].replace("_", "-")     # eval_joints.py: `eval-joints`
        assert f"\n    {name}" in r.stdout, r.stdout


def test_every_command_module_has_the_interface():
    names = set()
    for mod in cli._load_commands():
        assert callable(mod.add_parser) and callable(mod.run), mod.__name__
    parser = cli.build_parser()
    names = cli._command_names(parser)
    assert {"gui", "info"} <= names


def test_info_json_of_template(capsys):
    from handstudio.engine.model.template import load_template

    assert cli.main(["info", "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    m = load_template()
    assert facts["control_vertices"] == m.n_vertices
    assert facts["triangles"] == len(m.faces)
    assert facts["closed_manifold"] is True
    assert facts["bones"] == m.n_bones and facts["dofs"] == m.n_dofs and facts["K"] == 1
    assert facts["side"] == "right"
    lts = facts["limit_to_source_mm"]
    assert lts is not None and 0 <= lts["mean"] <= lts["max"] and lts["mean"] < 2.0


def test_info_text_and_left(capsys):
    assert cli.main(["info", "--left"]) == 0
    out = capsys.readouterr().out
    assert "side:              left" in out
    assert "closed manifold:   yes" in out
    assert "limit surface to source mesh:" in out


def test_info_of_model_file_and_broken_mesh(tmp_path, capsys):
    from handstudio.engine.model.hand_model import save_model
    from handstudio.engine.model.template import load_template

    m = load_template()
    path = tmp_path / "open.npz"
    # remove one triangle: no longer closed
    save_model(__import__("dataclasses").replace(m, faces=m.faces[1:]), path)
    assert cli.main(["info", str(path), "--json"]) == 0
    facts = json.loads(capsys.readouterr().out)
    assert facts["triangles"] == len(m.faces) - 1
    assert facts["closed_manifold"] is False


def test_errors_are_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\x00garbage")
    for args in (["info", str(bad)], ["info", str(tmp_path / "missing.npz")],
                 [str(tmp_path / "missing.ply")]):
        r = _run(*args)
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("handstudio: error: "), r.stderr
        assert "Traceback" not in r.stderr


def test_headless_commands_import_no_qt():
    code = textwrap.dedent(f"""
        import sys, io, contextlib
        from handstudio.app import cli
        with contextlib.redirect_stdout(io.StringIO()):
            assert cli.main(["info", "--json"]) == 0
            try:
                cli.main(["--help"])
            except SystemExit:
                pass
        bad = sorted(m for m in sys.modules if m.split(".")[0] in {QT_MODULES!r})
        print(",".join(bad))
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"headless CLI imported GUI modules: {r.stdout}"


def test_window_without_display_is_a_clear_error(tmp_path):
    import os

    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    for args in ([], ["screenshot", str(tmp_path / "x.png")]):
        r = subprocess.run([sys.executable, "-m", "handstudio.app.cli", *args], capture_output=True,
                           text=True, timeout=120, env=env)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.strip().splitlines() == [
            "handstudio: error: no display: DISPLAY is not set; the window needs a desktop "
            "session (or a virtual screen: xvfb-run -a handstudio ...)"]


def test_fit_progress_shows_the_initialisation_per_frame_then_the_fit(tmp_path, capsys):
    """handstudio fit's progress line: 'initialising frame i of n: <stage>' (or, while
    frames are searched side by side, 'initialising frames 1 (<stage>), 2 (<stage>) of n')
    in stage order for each frame, then the LM's iterations; each phase ends its own
    line."""
    from pathlib import Path

    real = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"
    out = tmp_path / "r.npz"
    code = cli.main(["fit", str(real / "30.png"), str(real / "70.png"), "--camera", "sr305",
                     "--points", "300", "--out", str(out)])
    assert code == 0 and out.exists()
    err = capsys.readouterr().err
    updates = [u.strip() for u in err.replace("\n", "\r").split("\r") if u.strip()]
    init = [u for u in updates if "initialising" in u]
    fit = [u for u in updates if "iteration" in u]
    assert init and fit
    assert updates.index(init[-1]) < updates.index(fit[0])
    from tests.app.test_fit_progress import _frame_stages

    pairs = [_frame_stages(u) for u in init]
    assert all(pairs), init            # each names its frame(s) and stage(s)
    for f in (1, 2):                   # (searched side by side: their texts interleave)
        stages = [st for p in pairs for g, st in p if g == f]
        assert stages[0] == "orienting" and "articulating" in stages, stages
        assert stages == sorted(stages, key=("orienting", "articulating", "refining").index)
    # the initialisation's line is ended before the fit's starts
    assert "\n" in err[err.rindex("initialising"):err.index("iteration")]
