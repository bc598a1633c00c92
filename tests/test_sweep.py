"""experiments/sweep.py: a 2 × 2 grid (a vmapped reconstruction parameter × the vmapped
skeletal threshold) on the demo-sized scene (reach, medium, 2 views × 4 frames, 640×480, the
shapes test_pipeline's demo compiles), its CSV and plot, the vmapped rows against a plain
pipeline run, and the parameter checks."""

import csv
import importlib.util
import sys
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.io.config import load_config

_SCRIPT = Path(__file__).resolve().parents[1] / "experiments" / "sweep.py"
_spec = importlib.util.spec_from_file_location("octojax_sweep_script", _SCRIPT)
sweep_script = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = sweep_script  # dataclasses look their module up there
_spec.loader.exec_module(sweep_script)

GRID = ["reconstruction.smoothing=0.3,30", "skeleton.threshold=2,3"]


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """The command on `demo`, then a plain `octojax.pipeline.run` of the default config —
    all in float32, as the command and `octojax track` run (the conftest restores x64 after
    the first test)."""
    from octojax.metrics import evaluate
    from octojax.pipeline import run
    from octojax.skeleton import skeletal_points_from_masks, track_backbones

    out = tmp_path_factory.mktemp("sweep")
    result = sweep_script.command(["demo", "--frames", "4", "--out", str(out), *[
        a for p in GRID for a in ("--param", p)]])
    config = load_config(out / "scene" / "config.toml")
    truth = dict(np.load(out / "scene" / "truth.npz"))
    # the re-run path: the pipeline itself at the defaults (smoothing 0.3, threshold 2) ...
    plain = run(config)
    plain_row = sweep_script.metrics_row(evaluate(
        {"frame": plain.frame, "points3d": plain.points3d, "valid3d": plain.valid3d,
         "points2d": plain.points2d, "valid2d": plain.valid2d}, truth))
    # ... and the 2D backbones at threshold 3 without the cached Poisson solution or a vmap
    masks = plain.masks
    points = np.asarray(skeletal_points_from_masks(masks, 3.0))
    curves3 = np.stack([np.asarray(track_backbones(
        points[v], masks[v], a.proximal_polygon, a.distal_polygon).curve)
        for v, a in enumerate(config.annotations)])
    return {"out": out, "result": result, "plain": plain, "plain_row": plain_row,
            "curves3": curves3}


def _row(result, smoothing, threshold):
    (i,) = [i for i, r in enumerate(result.rows) if r["reconstruction.smoothing"] == smoothing
            and r["skeleton.threshold"] == threshold]
    return i


def test_csv_rows_columns_and_plot(swept):
    with (swept["out"] / "sweep.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["reconstruction.smoothing", "skeleton.threshold",
                             *sweep_script.METRICS, "seconds", "error"]
    assert [(float(r["reconstruction.smoothing"]), float(r["skeleton.threshold"]))
            for r in rows] == [(0.3, 2), (0.3, 3), (30, 2), (30, 3)]
    for r in rows:
        assert float(r["valid_frames"]) == 1.0 and float(r["seconds"]) > 0
        assert 0 < float(r["median_3d_percent"]) <= float(r["p95_3d_percent"]) < 5
    for r, again in zip(rows, swept["result"].rows, strict=True):
        for c in sweep_script.METRICS:
            assert float(r[c]) == pytest.approx(again[c], rel=1e-5)
    img = cv2.imread(str(swept["out"] / "sweep.png"))
    assert img is not None and img.shape[0] > 400 and img.shape[1] >= 2 * 400
    assert img.std() > 10  # something drawn on the white page


def test_values_differ_where_they_should(swept):
    res = swept["result"]
    rows = res.rows
    for th in (2.0, 3.0):  # the 3D smoothing changes the 3D curves, not the 2D ones
        a, b = rows[_row(res, 0.3, th)], rows[_row(res, 30.0, th)]
        assert a["median_2d_px"] == b["median_2d_px"]
        assert a["p95_3d_percent"] != pytest.approx(b["p95_3d_percent"], rel=1e-3)
        assert a["tip_median_percent"] < b["tip_median_percent"]  # a stiffer curve misses tips
    i2, i3 = _row(res, 0.3, 2.0), _row(res, 0.3, 3.0)
    assert not np.allclose(res.results[i2]["points2d"], res.results[i3]["points2d"],
                           equal_nan=True)
    assert res.modes == {"reconstruction.smoothing": "vmap", "skeleton.threshold": "vmap"}
    # one Poisson solve and one vmapped points call for both thresholds; the 3D stage once
    # per threshold (both smoothings in one vmap)
    assert res.stage_calls == {"silhouettes": 1, "poisson": 1, "points": 1, "backbones": 2,
                               "reconstruction": 2}


def test_vmapped_rows_equal_the_pipeline_rerun(swept):
    res, plain = swept["result"], swept["plain"]
    i = _row(res, 0.3, 2.0)
    got = res.results[i]
    np.testing.assert_allclose(got["points2d"], plain.points2d, atol=1e-4)
    np.testing.assert_array_equal(got["valid3d"], plain.valid3d)
    # float32: the batched spline solves may round differently from the single ones
    np.testing.assert_allclose(got["points3d"], plain.points3d, atol=5e-3)  # mm
    for c in sweep_script.METRICS:
        assert res.rows[i][c] == pytest.approx(swept["plain_row"][c], rel=1e-3, abs=1e-6)
    # threshold 3, vmapped beside 2 on one cached Poisson solution = the plain 2D stage
    np.testing.assert_allclose(res.results[_row(res, 0.3, 3.0)]["points2d"], swept["curves3"],
                               atol=1e-4)


def test_parameter_names_and_values_are_checked(swept):
    with pytest.raises(InputError, match=r"'curve.th_dist' is not a config parameter \(did "
                       r"you mean backbone.th_dist\?\).*\[reconstruction\].*smoothing"):
        sweep_script.parse_params(["curve.th_dist=2,3"])
    # a key in two sections: both named (only the first was)
    with pytest.raises(InputError, match=r"did you mean backbone.smoothing or "
                                         r"reconstruction.smoothing\?"):
        sweep_script.parse_params(["skeleton.smoothing=1"])
    with pytest.raises(InputError, match="'abc' is not a number"):
        sweep_script.parse_params(["skeleton.threshold=1,abc"])
    for values in ("1,2,", "1,,2"):
        with pytest.raises(InputError, match="empty value for skeleton.threshold"):
            sweep_script.parse_params([f"skeleton.threshold={values}"])
    with pytest.raises(InputError, match="whole numbers"):
        sweep_script.parse_params(["reconstruction.n_basis=32.5"])
    with pytest.raises(InputError, match="KEY=V1,V2"):
        sweep_script.parse_params(["skeleton.threshold"])
    assert sweep_script.parse_params(["backbone.temporal=true,false", "skeleton.levels=3"]) == {
        "backbone.temporal": [True, False], "skeleton.levels": [3]}
    config = load_config(swept["out"] / "scene" / "config.toml")
    with pytest.raises(InputError, match="backbone.th_dist=0.*th_dist must be finite and ≥ 1"):
        sweep_script.parse_params(["backbone.th_dist=0,3"], config)
    with pytest.raises(InputError, match="segmentation.masks|masks"):
        sweep_script.parse_params(["segmentation.scale=0.5"], config)


def test_which_parameters_are_vmapped():
    k = sweep_script.knobs()
    vmapped = {n for n, v in k.items() if v.vmap}
    assert {"skeleton.threshold", "reconstruction.smoothing", "reconstruction.min_angle",
            "reconstruction.max_error", "backbone.smoothing", "backbone.max_turn"} <= vmapped
    assert not vmapped & {"reconstruction.smoothing_2d", "reconstruction.n_points",
                          "backbone.th_dist", "backbone.temporal", "skeleton.rtol",
                          "skeleton.levels", "segmentation.scale"}
    assert sweep_script.main(["demo", "--param", "curve.th_dist=2"]) == 2


def _csv(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_a_failing_grid_point_is_recorded_and_the_sweep_goes_on(swept, tmp_path):
    # n_basis 200 passes the parameter check but exceeds the 2D curves' 100 points: the 3D
    # stage refuses it when traced; the other point's row must survive, the failure recorded
    config = swept["out"] / "scene" / "config.toml"
    result = sweep_script.command([str(config), "--out", str(tmp_path),
                                   "--param", "reconstruction.n_basis=32,200"])
    rows = _csv(tmp_path / "sweep.csv")
    assert [r["reconstruction.n_basis"] for r in rows] == ["32", "200"]
    assert rows[0]["error"] == "" and float(rows[0]["valid_frames"]) == 1.0
    assert "n_basis" in rows[1]["error"] and "reconstruction" in rows[1]["error"]
    assert np.isnan(float(rows[1]["median_3d_mm"])) and float(rows[1]["valid_frames"]) == 0
    assert result.rows[0]["median_3d_mm"] > 0 and result.results[1] is None
    # every point failed: a mistake, not a result — exit status 2, the row still written
    assert sweep_script.main([str(config), "--out", str(tmp_path),
                              "--param", "reconstruction.n_basis=200"]) == 2
    assert [r["reconstruction.n_basis"] for r in _csv(tmp_path / "sweep.csv")] == ["200"]


def test_a_failing_vmapped_value_fails_alone(swept, tmp_path, monkeypatch):
    # a vmapped call that fails is re-run value by value: only the failing value's row fails
    real = sweep_script._STAGE_CALLS["reconstruction"]

    def fragile(prev, ctx, cfg, params, fields, combos):
        if fields or params.reconstruction.min_angle == 20:
            raise RuntimeError("out of memory")
        return real(prev, ctx, cfg, params, fields, combos)

    monkeypatch.setitem(sweep_script._STAGE_CALLS, "reconstruction", fragile)
    config = load_config(swept["out"] / "scene" / "config.toml")
    truth = dict(np.load(swept["out"] / "scene" / "truth.npz"))
    jax.config.update("jax_enable_x64", False)  # as the command runs (conftest restores it)
    res = sweep_script.sweep(config, truth, {"reconstruction.min_angle": [5.0, 20.0]})
    assert [r["error"] for r in res.rows] == [
        "", "reconstruction: RuntimeError: out of memory"]
    assert res.rows[0]["valid_frames"] == 1.0 and res.stage_calls["reconstruction"] == 1


def test_an_interrupted_sweep_keeps_its_finished_rows_not_an_earlier_table(swept, tmp_path,
                                                                          monkeypatch):
    # an earlier sweep's table (other columns) and plot in OUT; this sweep is interrupted
    # (Ctrl-C) in its second 3D call: the CSV must hold the finished row, not the old table
    (tmp_path / "sweep.csv").write_text("backbone.th_dist,median_3d_mm\n2,0.5\n")
    (tmp_path / "sweep.png").write_bytes(b"old")
    real = sweep_script._STAGE_CALLS["reconstruction"]

    def interrupted(prev, ctx, cfg, params, fields, combos):
        if params.reconstruction.n_basis == 24:
            raise KeyboardInterrupt
        return real(prev, ctx, cfg, params, fields, combos)

    monkeypatch.setitem(sweep_script._STAGE_CALLS, "reconstruction", interrupted)
    config = swept["out"] / "scene" / "config.toml"
    with pytest.raises(KeyboardInterrupt):
        sweep_script.command([str(config), "--out", str(tmp_path),
                              "--param", "reconstruction.n_basis=32,24"])
    rows = _csv(tmp_path / "sweep.csv")
    assert [r["reconstruction.n_basis"] for r in rows] == ["32"]
    assert list(rows[0])[:2] == ["reconstruction.n_basis", "median_3d_mm"]
    assert float(rows[0]["valid_frames"]) == 1.0
    assert not (tmp_path / "sweep.png").exists()


def test_a_key_that_takes_a_name_is_refused_plainly():
    # segmentation.galerkin takes "auto", "scipy" or "table": not "is not a number (... takes
    # str values)", nor a number accepted as a float
    for values in ("table,scipy", "1,2"):
        with pytest.raises(InputError, match="segmentation.galerkin takes a name.*not swept"):
            sweep_script.parse_params([f"segmentation.galerkin={values}"])
