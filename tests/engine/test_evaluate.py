"""The evaluation protocol (engine.evaluate.protocol, `handstudio eval`): split, report, figures, Dask."""
import json
from pathlib import Path

import numpy as np
import pytest

from handstudio.engine.core.cancel import Cancelled
from handstudio.engine.core.errors import HandStudioError
from handstudio.engine.core.cluster import Cluster
from handstudio.engine.evaluate.protocol import (FIGURES, EvalOptions, frames_to_wire,
                                                 parse_components, parse_floats, saturation,
                                                 save_evaluation, split_subjects)
from handstudio.engine.jobs.evaluation import evaluate, task_fit, wait_all

distributed = pytest.importorskip("distributed")

REAL = Path(__file__).resolve().parents[2] / "examples" / "sr305-right-open-hand"
TINY = EvalOptions(points=120, iterations=2, repeats=1, init="rigid", noise_sweep=(0.0, 3.0),
                   noise_K=2, pcg_iterations=10)
# The TINY evaluation's figures (deterministic: seeded data, split and fits; measured
# RMSE / MAE, mm): synthetic test subjects ours 5.67 / 2.87 (K=1), 5.46 / 2.62 (K=2),
# baseline 5.63 / 2.84, 5.50 / 2.74; the real recordings 5.80-5.87 / 3.05-3.11. A fit with
# two LM iterations from a rigid start is rough; the bounds keep a margin of ~1.3x and fail
# when a stage stops doing its work (the test fits left at their start: synthetic RMSE 11.0
# mm, real MAE 4.7 mm).
SYNTH_RMSE_MM, SYNTH_MAE_MM = 7.0, 3.5
REAL_RMSE_MM, REAL_MAE_MM = 7.5, 4.0


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from handstudio.engine.data.synth import generate_dataset
    out = tmp_path_factory.mktemp("eval") / "synth3d"
    generate_dataset(out, 5, 2, kind="3d", n_points=200, seed=1)
    return out


@pytest.fixture(scope="module")
def client():
    """Threads-only local cluster (fast to start; the numerical kernels release the GIL)."""
    with Cluster(None, 2, False) as c:
        yield c


@pytest.fixture(scope="module")
def evaluation(dataset, client):
    steps = []
    ev = evaluate(dataset, components=(1, 2), train_fraction=0.6, seed=3, options=TINY,
                  scheduler=client, progress=lambda i, n, info: steps.append((i, n, info)),
                  real=(REAL,))
    return ev, steps


def test_parse_components():
    assert parse_components("1..5") == (1, 2, 3, 4, 5)
    assert parse_components("1,2,3") == (1, 2, 3)
    assert parse_components(" 3,1 ") == (1, 3)
    assert parse_components("2..2") == (2,)
    for bad in ("a..b", "0", "5..1", "1..x", "", "1;2", "-1,2"):
        with pytest.raises(HandStudioError):
            parse_components(bad)
    assert parse_floats("0,1,2,4") == (0.0, 1.0, 2.0, 4.0)
    assert parse_floats(None) == ()
    for bad in ("1,x", "-1", "nan"):
        with pytest.raises(HandStudioError):
            parse_floats(bad)


def test_split_is_by_subject_and_deterministic():
    tr, te = split_subjects(50, 0.6, seed=0)
    assert (len(tr), len(te)) == (30, 20)                # the paper's 30 / 20
    assert not set(tr) & set(te) and set(tr) | set(te) == set(range(50))
    assert split_subjects(50, 0.6, seed=0) == (tr, te)
    assert split_subjects(50, 0.6, seed=1) != (tr, te)
    tr, te = split_subjects(2, 0.9, seed=5)
    assert len(tr) == 1 and len(te) == 1                 # both sets never empty
    with pytest.raises(HandStudioError, match="at least 2 subjects"):
        split_subjects(1)
    with pytest.raises(HandStudioError, match="train fraction"):
        split_subjects(10, 1.0)


def test_saturation_finds_the_first_small_gain():
    s = saturation([1, 2, 3, 4], [4.0, 2.0, 1.95, 1.94])
    assert s["saturates_at_K"] == 2                      # 2 -> 3 improves 2.5 % < 5 %
    assert s["steps"][0]["relative_gain"] == pytest.approx(0.5)
    assert saturation([1, 2], [4.0, 2.0])["saturates_at_K"] is None


def _fake(rmse, auc=0.9):
    return {"rmse_mm": rmse, "auc_10mm": auc, "within_2mm": auc}


def test_claims_are_judged_honestly():
    from handstudio.engine.evaluate.protocol import _claims, claims_text
    ours = {1: _fake(2.0, 0.8), 2: _fake(1.5), 3: _fake(1.2)}
    base = {1: _fake(2.1), 2: _fake(1.9), 3: _fake(1.3)}
    b90 = dict(_fake(1.3, 0.85), K=3)
    c = {x["claim"].split(" (")[0]: x for x in _claims(ours, base, b90, [1, 2, 3], [])}
    first = next(v for k, v in c.items() if k.startswith("ours at K=3 beats"))
    assert first["holds"] and first["relative_difference"] == pytest.approx(0.1 / 1.3)
    k1 = next(v for k, v in c.items() if k.startswith("ours with K=1"))
    assert k1["holds"] is False                             # 0.8 < 0.85
    sat = next(v for k, v in c.items() if k.startswith("ours saturates"))
    assert sat["saturates_at_K"] is None and sat["holds"] is None   # gains 25 %, 20 %: K=3 max
    ours[4] = _fake(1.19)
    sat = [x for x in _claims(ours, base, b90, [1, 2, 3, 4], []) if "saturates" in x["claim"]][0]
    assert sat["saturates_at_K"] == 3 and sat["holds"] is True
    lines = claims_text({"claims": _claims(ours, base, b90, [1, 2, 3, 4], [])})
    assert lines[0].startswith("[HOLDS] ours at K=3")


def test_bad_input_is_a_clear_error(tmp_path, client):
    with pytest.raises(HandStudioError, match="does not exist"):
        evaluate(tmp_path / "nope", options=TINY, scheduler=client)
    from handstudio.engine.data.synth import generate_dataset
    generate_dataset(tmp_path / "one", 1, 1, kind="3d", n_points=50, seed=0)
    with pytest.raises(HandStudioError, match="at least 2 subjects"):
        evaluate(tmp_path / "one", options=TINY, scheduler=client)
    with pytest.raises(HandStudioError, match="components"):
        evaluate(tmp_path / "one", components="1..x", options=TINY, scheduler=client)
    from dataclasses import replace
    with pytest.raises(HandStudioError, match="ARAP weights"):
        evaluate(tmp_path / "one", options=replace(TINY, l_offset=-1.0), scheduler=client)


def test_cli_rejects_bad_components(tmp_path, capsys):
    from handstudio.app.cli import main
    assert main(["eval", str(tmp_path), "--components", "3..1", "--out", str(tmp_path / "r")]) == 2
    assert "components" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "missing"), "--components", "1", "--out",
                 str(tmp_path / "r")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_report_has_both_methods_for_every_k(evaluation):
    ev, steps = evaluation
    rep = ev.report
    tr, te = rep["split"]["train"], rep["split"]["test"]
    assert len(tr) == 3 and len(te) == 2 and not set(tr) & set(te)
    assert sorted(tr + te) == sorted(rep["dataset"]["names"])
    for K in (1, 2):
        for method in ("ours", "baseline"):
            r = rep[method][str(K)]
            assert 0 < r["mae_mm"] <= r["rmse_mm"]
            assert r["rmse_mm"] < SYNTH_RMSE_MM and r["mae_mm"] < SYNTH_MAE_MM, (method, K, r)
            assert r["n_points"] == 2 * 2 * 120             # 2 test subjects x 2 frames
    # a second component helps ours on the test subjects (5.46 vs 5.67 mm)
    assert rep["ours"]["2"]["rmse_mm"] < rep["ours"]["1"]["rmse_mm"]
    assert rep["dataset"]["synthetic"] == {"kind": "3d", "noise_mm": 0.0}
    assert 1 <= rep["baseline"]["90%"]["K"] <= 3
    assert rep["baseline"]["90%"]["explained_variance"] >= 0.9
    # per-point errors agree with the summary
    e = ev.errors_mm["ours K=2"]
    assert np.sqrt(np.mean(e ** 2)) == pytest.approx(rep["ours"]["2"]["rmse_mm"])
    # the noise sweep: 0 mm reuses the clean run, 3 mm is a new training run
    sw = rep["noise_sweep"]
    assert [p["noise_mm"] for p in sw] == [0.0, 3.0]
    assert sw[0]["reused_clean_run"] and not sw[1]["reused_clean_run"]
    assert sw[0]["rmse_mm"] == rep["ours"]["2"]["rmse_mm"]
    assert ev.betas.shape == (3, 2)
    assert {c["claim"].split(" ")[0] for c in rep["claims"]} >= {"ours"}
    # progress: every task reported once, in order
    assert [s[0] for s in steps] == list(range(1, len(steps) + 1))
    assert {s[2]["stage"] for s in steps} >= {"initial poses", "training", "test fit",
                                               "baseline personalisation", "baseline PCA"}


def test_real_recordings_are_extra_test_subjects_reported_apart(evaluation):
    ev, steps = evaluation
    rep = ev.report
    real = rep["real"]
    assert real["subjects"] == [REAL.name] and real["frames"] == 4
    assert REAL.name not in rep["split"]["train"] + rep["split"]["test"]   # never trained on
    # the frames as the evaluation reads them: 120 points each, less the odd sampled pixel
    # without depth neighbours for a normal (engine.data.depth.depth_to_frame drops it)
    from handstudio.engine.evaluate.protocol import load_real

    n_real = sum(f.n_points for f in load_real([REAL], TINY)[1][0])
    assert 4 * 115 <= n_real <= 4 * 120 and real["points"] == n_real
    for K in (1, 2):
        for method in ("ours", "baseline"):
            r = real[method][str(K)]
            assert 0 < r["mae_mm"] <= r["rmse_mm"] and r["n_points"] == n_real
            assert r["rmse_mm"] < REAL_RMSE_MM and r["mae_mm"] < REAL_MAE_MM, (method, K, r)
        e = ev.errors_mm[f"real ours K={K}"]
        assert np.sqrt(np.mean(e ** 2)) == pytest.approx(real["ours"][str(K)]["rmse_mm"])
        # the synthetic test errors do not include the real points
        assert ev.errors_mm[f"ours K={K}"].size == 2 * 2 * 120
    b = real["baseline"]["90%"]
    assert ev.errors_mm[f"real baseline K={b['K']}"].size == n_real
    claim = [c for c in rep["claims"] if c["claim"].startswith("on the real recordings")]
    assert len(claim) == 1 and claim[0]["holds"] == (claim[0]["ours_rmse_mm"] <
                                                     claim[0]["baseline_rmse_mm"])
    assert "real recording fit" in {s[2]["stage"] for s in steps}


def test_real_recording_that_does_not_exist_is_a_clear_error(tmp_path):
    from handstudio.engine.evaluate.protocol import load_real
    with pytest.raises(HandStudioError, match="does not exist"):
        load_real([tmp_path / "nope"], TINY)
    (tmp_path / "empty").mkdir()
    with pytest.raises(HandStudioError, match="no subjects"):
        load_real([tmp_path / "empty"], TINY)


def test_split_in_report_is_deterministic(dataset, evaluation):
    from handstudio.engine.evaluate.protocol import load_subjects
    names, _, _ = load_subjects(dataset, TINY, 3)
    tr, te = split_subjects(len(names), 0.6, 3)
    assert evaluation[0].report["split"]["train"] == [names[i] for i in tr]
    assert evaluation[0].report["split"]["test"] == [names[i] for i in te]


def test_figures_exist_and_are_not_blank(evaluation, tmp_path):
    from PIL import Image
    ev, _ = evaluation
    figs = save_evaluation(ev, tmp_path / "report", surface_level=1)
    assert set(figs) == {"error_vs_k", "threshold", "noise", "beta_scatter", "offsets",
                         "error_vs_k_real"}
    for key, path in figs.items():
        assert path.endswith(FIGURES[key])
        img = np.asarray(Image.open(path).convert("L"), float)
        assert img.shape[0] > 100 and img.shape[1] > 100
        assert img.std() > 5, key                          # not a blank canvas
    rep = json.loads((tmp_path / "report" / "report.json").read_text())
    assert rep["figures"]["threshold"] == FIGURES["threshold"]
    from handstudio.engine.model.hand_model import load_model
    m = load_model(tmp_path / "report" / rep["model"])
    assert m.K == 2 and np.allclose(m.V, ev.model.V)
    with np.load(tmp_path / "report" / "errors.npz", allow_pickle=False) as z:
        assert z["ours_K=1"].shape == (480,)
    (tmp_path / "file").write_text("x")
    with pytest.raises(HandStudioError, match="not a folder"):
        save_evaluation(ev, tmp_path / "file")


def test_cli_prints_the_table(evaluation, tmp_path, monkeypatch, capsys):
    import handstudio.engine.jobs.evaluation as E
    from handstudio.app.cli import main
    monkeypatch.setattr(E, "evaluate", lambda *a, **k: evaluation[0])
    assert main(["eval", "anything", "--components", "1,2", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ours RMSE" in out and "baseline at its 90%-variance K" in out
    assert (tmp_path / "r" / "fig3_error_vs_k.png").is_file()


def test_cancel_stops_the_evaluation(dataset, client):
    with pytest.raises(Cancelled):
        evaluate(dataset, components=(1,), options=TINY, scheduler=client, cancel=lambda: True)


def _subject_wire(dataset, n=80):
    from handstudio.engine.evaluate.protocol import load_subjects
    _, _, frames = load_subjects(dataset, EvalOptions(points=n, max_frames=1), 0)
    return frames_to_wire(frames[0])


def test_worker_failure_is_a_clear_error(dataset, client):
    from handstudio.engine.fit.subject import default_options
    from handstudio.engine.model.template import load_template
    T = load_template()
    wire = _subject_wire(dataset)
    bad = client.submit(task_fit, T, wire, np.zeros((1, 3)), 1.0, default_options(T), pure=False)
    with pytest.raises(HandStudioError, match="test fit of X.*initial poses must be"):
        wait_all(client, {"a": (bad, {"task": "test fit of X"})}, None, None, None, 0.0)
    boom = client.submit(task_fit, T, [(1, 2)], np.zeros((1, 3)), 1.0,
                         default_options(T), pure=False)
    with pytest.raises(HandStudioError, match="failed on a Dask worker"):
        wait_all(client, {"b": (boom, {"task": "Y"})}, None, None, None, 0.0)


def test_fit_on_worker_processes(dataset):
    """Model and frames travel to worker processes (dask's serialisation) and back."""
    from handstudio.engine.fit.subject import default_options, fit_subject
    from handstudio.engine.model.template import load_template
    T = load_template()
    wire = _subject_wire(dataset)
    opts = default_options(T)
    th = np.tile(T.zero_pose(), (1, 1))
    with Cluster(None, 1, True) as c:
        f = c.submit(task_fit, T, wire, th, 1.0, opts, pure=False)
        r = wait_all(c, {"fit": (f, {"task": "fit"})}, None, None, None, 0.0)["fit"].result()
    from handstudio.engine.evaluate.protocol import frames_from_wire
    local = fit_subject(T, frames_from_wire(wire), init=th, beta=np.ones(1), options=opts,
                        score_truth=False)
    assert r["rmse_mm"] == pytest.approx(local.report["rmse_mm"], rel=1e-6)
    assert len(r["distances"]) == 1 and r["distances"][0].shape == (80,)
