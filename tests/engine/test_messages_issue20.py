"""Messages that say what is wrong and what to do (issue 20 item 14): a string
schema_version is named as such, not "missing"; a millimetre cloud names the command
line's flag, which then reads it."""
import io
import json
import zipfile

import numpy as np
import pytest

from handstudio.app.cli import main
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.data.synth import sample_3d, sample_pose
from handstudio.engine.files.project import Project, load_project, save_project
from handstudio.engine.formats.clouds import load_points, save_points
from handstudio.engine.model.store import default_model


def _with_manifest(src, dst, **change):
    with zipfile.ZipFile(src) as zi:
        members = {i.filename: zi.read(i) for i in zi.infolist()}
    doc = json.loads(members["project.json"])
    doc.update(change)
    for k, v in change.items():
        if v is None:
            del doc[k]
    members["project.json"] = json.dumps(doc).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zo:
        for n, c in members.items():
            zo.writestr(n, c)
    dst.write_bytes(buf.getvalue())


def test_a_string_schema_version_is_named_as_such(tmp_path):
    good = tmp_path / "p.hsproj"
    save_project(good, Project())
    for value, want in (("1", "schema_version must be an integer, got '1' (str)"),
                        (None, "schema_version is missing")):
        bad = tmp_path / "bad.hsproj"
        _with_manifest(good, bad, schema_version=value)
        with pytest.raises(HandStudioError) as e:
            load_project(bad)
        assert want in str(e.value) and str(bad) in str(e.value)


def test_a_millimetre_cloud_names_the_flag_that_reads_it(tmp_path, capsys):
    m = default_model()
    rng = np.random.default_rng(0)
    d = sample_3d(m, sample_pose(m, rng), 300, rng)
    cloud = tmp_path / "mm.ply"
    save_points(cloud, d["points"] * 1000.0, d["normals"])
    with pytest.raises(HandStudioError, match="give --cloud-units mm"):
        load_points(cloud)
    out = tmp_path / "r.npz"
    assert main(["fit", str(cloud), "--out", str(out), "--schedule", "quick", "--quiet"]) == 2
    assert "--cloud-units mm" in capsys.readouterr().err
    assert main(["fit", str(cloud), "--out", str(out), "--schedule", "quick", "--quiet",
                 "--cloud-units", "mm", "--no-side-check"]) == 0
    assert out.is_file()
