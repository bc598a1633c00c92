"""Exports of a result folder: NWB (ndx-pose) and movement (netCDF), read back and compared."""

from __future__ import annotations

import csv
import dataclasses
import datetime
import logging
import re
import shutil
import sys

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from octojax.errors import InputError
from octojax.geometry import Camera, Rig
from octojax.io import read_npz, write_calibration, write_npz
from octojax.io.results import write_result
from octojax.pipeline import Result

pynwb = pytest.importorskip("pynwb")
ndx_pose = pytest.importorskip("ndx_pose")
xr = pytest.importorskip("xarray")
movement_filtering = pytest.importorskip("movement.filtering")

from octojax.io.movement import (  # noqa: E402
    read_movement,
    to_movement_dataset,
    to_movement_views,
    write_movement,
)
from octojax.io.nwb import read_nwb, write_nwb  # noqa: E402

V, T, N = 2, 5, 8
NAMES = ("top", "left")  # not in alphabetical order: the order must survive
SIZES = ((640, 480), (800, 600))
FPS = 25.0
START = 10
FAILED = 2  # the frame with no 3D backbone
NODES = [f"p{k:03d}" for k in range(N)]
START_TIME = datetime.datetime(2024, 5, 1, 12, 0, tzinfo=datetime.UTC)


def make_rig() -> Rig:
    rng = np.random.default_rng(3)
    cams = Camera(jnp.asarray(rng.uniform(800, 1200, (V, 2))),
                  jnp.asarray(rng.uniform(300, 500, (V, 2))),
                  jnp.asarray(rng.normal(0, 0.3, (V, 3))),
                  jnp.asarray(rng.normal(0, 50, (V, 3)) + [0, 0, 1000]),
                  skew=jnp.asarray([0.5, -1.0]),
                  distortion=jnp.asarray(rng.normal(0, 0.03, (V, 5))))
    return Rig(cams, NAMES, SIZES, units="mm")


def make_result() -> Result:
    rng = np.random.default_rng(0)
    points3d = rng.uniform(-50, 50, (T, N, 3))
    valid3d = np.ones((T, N), bool)
    points3d[FAILED] = np.nan
    valid3d[FAILED] = False
    valid3d[0, 7] = False  # finite value but invalid: must be exported as NaN
    valid3d[4, 0] = False
    error = rng.uniform(0, 2, (T, N))
    error[FAILED] = np.nan
    points2d = rng.uniform(0, 480, (V, T, N, 2))
    valid2d = np.ones((V, T, N), bool)
    valid2d[1, FAILED] = False
    points2d[1, FAILED] = np.nan
    valid2d[0, 1, 3] = False
    flags3d = np.zeros(T, np.int32)
    flags3d[FAILED] = 1
    reasons = [[] for _ in range(T)]
    reasons[FAILED] = ["left: empty"]
    return Result(points3d=points3d, valid3d=valid3d, reprojection_error=error,
                  time=(START + np.arange(T)) / FPS, frame=START + np.arange(T),
                  points2d=points2d, valid2d=valid2d, masks=np.zeros((V, T, 4, 4), bool),
                  flags2d=np.zeros((V, T), np.int32), flags3d=flags3d, reasons=reasons,
                  names=NAMES, units="mm")


def expected(points, valid):
    return np.where(valid[..., None], points, np.nan)


@pytest.fixture(scope="module")
def rig():
    return make_rig()


@pytest.fixture(scope="module")
def result():
    return make_result()


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory, rig, result):
    root = tmp_path_factory.mktemp("export")
    calib = write_calibration(rig, root / "calibration.toml")
    write_result(result, root / "result", {"calibration": str(calib), "fps": FPS})
    return root / "result"


@pytest.fixture(scope="module")
def nwb_path(result_dir, tmp_path_factory):
    path = tmp_path_factory.mktemp("nwb") / "arm.nwb"
    write_nwb(result_dir, path, identifier="octojax-test", session_start_time=START_TIME)
    return path


# ------------------------------------------------------------------------------------- NWB
def test_read_backbones_sources(result_dir, result):
    from octojax.io.results import read_backbones, read_result

    folder = read_backbones(result_dir)
    assert folder["names"] == NAMES and folder["run"]["config"]["fps"] == FPS
    plain = read_backbones(read_result(result_dir))
    assert plain["names"] == ("cam0", "cam1") and plain["run"] == {}
    for got in (folder, plain, read_backbones(result)):
        np.testing.assert_array_equal(got["points3d"], result.points3d)
        np.testing.assert_array_equal(got["valid2d"], result.valid2d)
    with pytest.raises(InputError, match="no backbone3d.npz"):
        read_backbones(result_dir.parent)


def test_nwb_file_is_valid(nwb_path):
    assert pynwb.validate(path=str(nwb_path)) == []


def test_nwb_read_with_pynwb(nwb_path, result, rig):
    with pynwb.NWBHDF5IO(str(nwb_path), "r") as io:
        nwb = io.read()
        assert nwb.identifier == "octojax-test" and nwb.session_start_time == START_TIME
        behavior = nwb.processing["behavior"]
        skeleton = behavior["Skeletons"]["backbone"]
        assert list(skeleton.nodes[:]) == NODES
        np.testing.assert_array_equal(skeleton.edges[:], [[k, k + 1] for k in range(N - 1)])
        multi = behavior["backbone"]
        assert isinstance(multi, ndx_pose.MultiCameraPoseEstimation)
        assert multi.skeleton is skeleton and multi.source_software == "octojax"
        want3d = expected(result.points3d, result.valid3d)
        for k, node in enumerate(NODES):
            s = multi.pose_estimation_series[node]
            assert s.unit == "millimeters"
            np.testing.assert_array_equal(s.data[:], want3d[:, k])
            np.testing.assert_array_equal(s.confidence[:], result.valid3d[:, k])
            np.testing.assert_array_equal(s.timestamps[:], result.time)
        assert sorted(multi.pose_estimations) == sorted(NAMES)
        for v, name in enumerate(NAMES):
            pe = multi.pose_estimations[name]
            assert pe.device is nwb.devices[name] and pe.skeleton is skeleton
            want2d = expected(result.points2d[v], result.valid2d[v])
            for k, node in enumerate(NODES):
                s = pe.pose_estimation_series[node]
                assert s.unit == "pixels"
                np.testing.assert_array_equal(s.data[:], want2d[:, k])
                np.testing.assert_array_equal(s.confidence[:], result.valid2d[v, :, k])
                np.testing.assert_array_equal(s.timestamps[:], result.time)
            cam = nwb.devices[name]
            assert isinstance(cam, ndx_pose.CalibratedCamera)
            np.testing.assert_array_equal(cam.intrinsic_matrix[:], np.asarray(rig.cameras.K[v]))
            np.testing.assert_allclose(cam.rotation_matrix[:], np.asarray(rig.cameras.R[v]),
                                       rtol=0, atol=1e-12)
            np.testing.assert_array_equal(cam.translation_vector[:], rig.cameras.translation[v])
            np.testing.assert_array_equal(cam.distortion_coefficients[:],
                                          rig.cameras.distortion[v])
        np.testing.assert_array_equal(behavior["reprojection_error"].data[:],
                                      result.reprojection_error)
        np.testing.assert_array_equal(behavior["video_frame"].data[:], result.frame)


def test_read_nwb_gives_octojax_layout(nwb_path, result, rig):
    got = read_nwb(nwb_path)
    assert got["names"] == list(NAMES) and got["nodes"] == NODES and got["unit"] == "millimeters"
    np.testing.assert_array_equal(got["points3d"], expected(result.points3d, result.valid3d))
    np.testing.assert_array_equal(got["valid3d"], result.valid3d)
    np.testing.assert_array_equal(got["points2d"], expected(result.points2d, result.valid2d))
    np.testing.assert_array_equal(got["valid2d"], result.valid2d)
    np.testing.assert_array_equal(got["time"], result.time)
    np.testing.assert_array_equal(got["frame"], result.frame)
    np.testing.assert_array_equal(got["reprojection_error"], result.reprojection_error)
    np.testing.assert_array_equal(got["image_sizes"], SIZES)
    np.testing.assert_array_equal(got["K"], np.asarray(rig.cameras.K))
    np.testing.assert_array_equal(got["t"], np.asarray(rig.cameras.translation))
    np.testing.assert_array_equal(got["distortion"], np.asarray(rig.cameras.distortion))
    # the stored cameras rebuild the rig: same projection matrices
    back = Camera.from_krt(jnp.asarray(got["K"]), jnp.asarray(got["R"]), jnp.asarray(got["t"]),
                           jnp.asarray(got["distortion"]))
    np.testing.assert_allclose(np.asarray(back.P), np.asarray(rig.P), rtol=1e-12)


def test_nwb_from_result_object_and_rig(tmp_path, result, rig):
    path = write_nwb(result, tmp_path / "sub" / "r.nwb", rig=rig, session_start_time=START_TIME)
    got = read_nwb(path)
    np.testing.assert_array_equal(got["points3d"], expected(result.points3d, result.valid3d))
    np.testing.assert_allclose(got["R"], np.stack([cv2.Rodrigues(np.asarray(r))[0] for r in
                                                   rig.cameras.rotation]), rtol=0, atol=1e-15)


def test_nwb_without_calibration_warns_and_writes_plain_devices(tmp_path, result, caplog):
    with caplog.at_level(logging.WARNING, logger="octojax.io.nwb"):
        path = write_nwb(result, tmp_path / "r.nwb", session_start_time=START_TIME)
    assert "no calibration" in caplog.text
    got = read_nwb(path)
    assert np.isnan(got["K"]).all() and got["K"].shape == (V, 3, 3)
    np.testing.assert_array_equal(got["image_sizes"], -np.ones((V, 2)))
    np.testing.assert_array_equal(got["points2d"], expected(result.points2d, result.valid2d))


def test_nwb_rig_of_wrong_size(tmp_path, result, rig):
    one = Rig(Camera(rig.cameras.focal[:1], rig.cameras.principal[:1], rig.cameras.rotation[:1],
                     rig.cameras.translation[:1]))
    with pytest.raises(InputError, match="1 cameras but the result 2 views"):
        write_nwb(result, tmp_path / "r.nwb", rig=one, session_start_time=START_TIME)


@pytest.mark.parametrize("module", ["pynwb", "movement"])
def test_missing_extra_says_what_to_install(monkeypatch, tmp_path, result, module):
    for name in ("pynwb", "ndx_pose") if module == "pynwb" else ("movement.io",):
        monkeypatch.setitem(sys.modules, name, None)
    extra = "nwb" if module == "pynwb" else "movement"
    with pytest.raises(InputError, match=rf'pip install "octojax\[{extra}\]"'):
        if module == "pynwb":
            write_nwb(result, tmp_path / "r.nwb")
        else:
            to_movement_dataset(result)


# -------------------------------------------------------------------------------- movement
def test_movement_dataset_layout(result_dir, result):
    ds = to_movement_dataset(result_dir)
    assert ds.attrs["space_unit"] == "mm"  # run.json's, the calibration's
    assert ds.position.dims == ("time", "space", "keypoints", "individuals")
    assert ds.confidence.dims == ("time", "keypoints", "individuals")
    assert list(ds.space.values) == ["x", "y", "z"] and list(ds.individuals.values) == ["arm"]
    assert list(ds.keypoints.values) == NODES
    assert ds.attrs["source_software"] == "octojax" and ds.attrs["ds_type"] == "poses"
    assert ds.attrs["fps"] == FPS and ds.attrs["time_unit"] == "seconds"
    np.testing.assert_array_equal(ds.time.values, result.time)
    np.testing.assert_array_equal(ds.frame.values, result.frame)
    want = expected(result.points3d, result.valid3d)
    np.testing.assert_array_equal(ds.position.sel(individuals="arm").transpose(
        "time", "keypoints", "space").values, want)
    np.testing.assert_array_equal(ds.confidence.values[..., 0], result.valid3d)
    np.testing.assert_array_equal(ds.reprojection_error.values[..., 0], result.reprojection_error)


def test_movement_netcdf_round_trip_and_filters(result_dir, result, tmp_path):
    from movement.validators.datasets import ValidPosesInputs

    paths = write_movement(result_dir, tmp_path / "arm.nc", views_path=tmp_path / "views.nc")
    ds = read_movement(paths["movement"])
    ValidPosesInputs.validate(xr.open_dataset(paths["movement"]))
    xr.testing.assert_identical(ds, to_movement_dataset(result_dir))
    want = expected(result.points3d, result.valid3d)
    pos = ds.position.sel(individuals="arm").transpose("time", "keypoints", "space").values
    np.testing.assert_array_equal(pos, want)

    # movement's filters run on it, along the time axis
    kept = movement_filtering.filter_by_confidence(ds.position, ds.confidence, threshold=0.5)
    np.testing.assert_array_equal(kept.values, ds.position.values)
    filled = movement_filtering.interpolate_over_time(ds.position, max_gap=1)
    filled = filled.sel(individuals="arm").transpose("time", "keypoints", "space").values
    np.testing.assert_allclose(filled[FAILED, 1:7], (want[FAILED - 1, 1:7] + want[FAILED + 1, 1:7])
                               / 2, rtol=1e-12)

    views = read_movement(paths["movement_views"])
    assert list(views.view.values) == list(NAMES)
    assert list(views.space.values) == ["x", "y"]
    for v, name in enumerate(NAMES):
        got = views.position.sel(view=name, individuals="arm").transpose(
            "time", "keypoints", "space").values
        np.testing.assert_array_equal(got, expected(result.points2d[v], result.valid2d[v]))
        np.testing.assert_array_equal(views.confidence.sel(view=name).values[..., 0],
                                      result.valid2d[v])


def test_movement_views_from_result_object(result):
    views = to_movement_views(result)
    assert views.position.sizes == {"view": V, "time": T, "space": 2, "keypoints": N,
                                    "individuals": 1}
    np.testing.assert_array_equal(views.time.values, result.time)


def test_read_movement_refuses_other_netcdf(tmp_path):
    path = tmp_path / "other.nc"
    xr.Dataset({"a": ("x", np.arange(3.0))}).to_netcdf(path)
    with pytest.raises(InputError, match="not a movement poses dataset"):
        read_movement(path)


def test_export_command(result_dir, result, tmp_path, capsys):
    from octojax.cli import main

    assert main(["export", str(result_dir), "--nwb", str(tmp_path / "a.nwb"), "--movement",
                 str(tmp_path / "a.nc"), "--session-start", "2024-05-01T12:00:00+00:00"]) == 0
    assert "a.nwb" in capsys.readouterr().out
    back = read_nwb(tmp_path / "a.nwb")
    np.testing.assert_array_equal(back["points3d"], expected(result.points3d, result.valid3d))
    ds = read_movement(tmp_path / "a.nc")
    np.testing.assert_array_equal(ds.position.sel(individuals="arm").transpose(
        "time", "keypoints", "space").values, expected(result.points3d, result.valid3d))
    assert main(["export", str(result_dir)]) == 2  # nothing asked for: one message
    assert "--movement-views" in capsys.readouterr().err


def swapped(rig, names=NAMES[::-1]) -> Rig:
    """``rig`` with its cameras in the other order, named ``names``."""
    return Rig.from_cameras([rig[1], rig[0]], names, SIZES[::-1])


def test_nwb_matches_calibration_cameras_by_name(tmp_path, result_dir, rig):
    from octojax.io.results import read_result

    calib = write_calibration(swapped(rig), tmp_path / "swapped.toml")
    got = read_nwb(write_nwb(result_dir, tmp_path / "a.nwb", rig=calib,
                             session_start_time=START_TIME))
    assert got["names"] == list(NAMES)
    np.testing.assert_array_equal(got["K"], np.asarray(rig.cameras.K))
    np.testing.assert_array_equal(got["t"], np.asarray(rig.cameras.translation))
    np.testing.assert_array_equal(got["image_sizes"], SIZES)
    # a result without camera names: the rig's cameras are taken in order
    got = read_nwb(write_nwb(read_result(result_dir), tmp_path / "b.nwb", rig=swapped(rig),
                             session_start_time=START_TIME))
    np.testing.assert_array_equal(got["K"], np.asarray(rig.cameras.K)[::-1])
    with pytest.raises(InputError, match=r"cameras \(left, side\) are not the result's "
                                         r"\(top, left\)"):
        write_nwb(result_dir, tmp_path / "c.nwb", rig=swapped(rig, ("left", "side")),
                  session_start_time=START_TIME)
    assert not (tmp_path / "c.nwb").exists()


@pytest.mark.parametrize("nwb", [False, True])
def test_export_movement_views_alone(result_dir, result, tmp_path, capsys, nwb):
    from octojax.cli import main

    args = ["--nwb", str(tmp_path / "a.nwb"), "--session-start", START_TIME.isoformat()]
    assert main(["export", str(result_dir), "--movement-views", str(tmp_path / "v.nc"),
                 *(args if nwb else [])]) == 0
    assert capsys.readouterr().out.count("\n  ") == 1 + nwb  # the files written
    views = read_movement(tmp_path / "v.nc")
    np.testing.assert_array_equal(views.position.sel(view="left", individuals="arm").transpose(
        "time", "keypoints", "space").values, expected(result.points2d[1], result.valid2d[1]))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.nwb"] * nwb + ["v.nc"]


@pytest.mark.parametrize("outputs, message", [
    (["--movement", "x.nc", "--movement-views", "sub/../x.nc"],
     "--movement and --movement-views name the same file"),
    (["--nwb", "x.nwb", "--movement", "x.nwb"], "--nwb and --movement name the same file"),
    (["--nwb", "x.nwb", "--movement", "folder"], r"folder: is a folder; give --movement a file"),
    (["--nwb", "folder", "--movement", "x.nc"], r"folder: is a folder; give --nwb a file"),
    (["--movement-views", "file.txt/v.nc"], r"file.txt is not a folder; give --movement-views"),
])
def test_export_refuses_bad_outputs_before_writing(result_dir, tmp_path, capsys, monkeypatch,
                                                   outputs, message):
    from octojax.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "folder").mkdir()
    (tmp_path / "file.txt").write_text("")
    assert main(["export", str(result_dir), *outputs]) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and err.count("error") == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder"]


def test_library_writers_refuse_bad_outputs(result, tmp_path):
    with pytest.raises(InputError, match="is a folder; give `path` a file"):
        write_nwb(result, tmp_path, session_start_time=START_TIME)
    with pytest.raises(InputError, match="`path` and `views_path` name the same file"):
        write_movement(result, tmp_path / "x.nc", views_path=tmp_path / "x.nc")
    with pytest.raises(InputError, match="give `path`"):
        write_movement(result)
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def result_copy(result_dir, tmp_path):
    return shutil.copytree(result_dir, tmp_path / "copy")


@pytest.mark.parametrize("text", ['{"config": ', "[1, 2]", '{"config": [1]}',
                                  '{"cameras": "top"}', "\xff"])
def test_corrupt_run_json(result_copy, text):
    from octojax.io.results import read_backbones

    (result_copy / "run.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(InputError, match=r"copy/run.json: not a (readable )?run.json"):
        read_backbones(result_copy)


@pytest.mark.parametrize("file, name, cut", [
    ("backbone3d.npz", "frame", np.s_[:3]), ("backbone3d.npz", "time", np.s_[:3]),
    ("backbone3d.npz", "reprojection_error", np.s_[:3]), ("backbone3d.npz", "valid", np.s_[:, :3]),
    ("backbone3d.npz", "flags", np.s_[:1]), ("backbone3d.npz", "points", np.s_[..., 0]),
    ("backbone2d.npz", "valid", np.s_[:, :3]), ("backbone2d.npz", "flags", np.s_[:1]),
])
def test_read_backbones_checks_every_shape(result_copy, file, name, cut):
    from octojax.io.results import read_backbones

    arrays = read_npz(result_copy / file)
    arrays[name] = arrays[name][cut]
    write_npz(result_copy / file, **arrays)
    with pytest.raises(InputError, match=re.escape(f"{file}: {name} has shape "
                                                   f"{arrays[name].shape}, not (")):
        read_backbones(result_copy)


def test_read_backbones_checks_result_shapes(result):
    from octojax.io.results import read_backbones

    with pytest.raises(InputError, match=r"^frame has shape \(3,\), not \(T,\) = \(5,\)"):
        read_backbones(dataclasses.replace(result, frame=result.frame[:3]))


def test_csv_arc_length_nan_where_point_is_not(result_dir, result):
    with (result_dir / "backbone3d.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    s = np.array([float(r["s"]) for r in rows]).reshape(T, N)
    finite = np.isfinite(result.points3d).all(axis=-1)
    np.testing.assert_array_equal(np.isfinite(s), finite)
    assert s[0, 0] == 0.0


def test_exports_take_the_unit_of_the_calibration_never_assume_mm(tmp_path, result, rig, caplog):
    from octojax.cli import main

    metres = dataclasses.replace(result, units="m")
    folder = tmp_path / "m"
    write_result(metres, folder, {})
    assert read_nwb(write_nwb(folder, tmp_path / "m.nwb", rig=rig.replace(units="m"),
                              session_start_time=START_TIME))["unit"] == "meters"
    assert to_movement_dataset(folder).attrs["space_unit"] == "m"
    with pytest.raises(InputError, match="calibration is in mm but the result was tracked with "
                                         "one in m"):
        write_nwb(folder, tmp_path / "x.nwb", rig=rig, session_start_time=START_TIME)
    # a calibration that does not say (OpenCV, DLT, anipose files): "unknown", with a warning
    unknown = dataclasses.replace(result, units=None)
    with caplog.at_level(logging.WARNING, logger="octojax.io.nwb"):
        got = read_nwb(write_nwb(unknown, tmp_path / "u.nwb", rig=rig.replace(units=None),
                                 session_start_time=START_TIME))
    assert got["unit"] == "unknown" and "does not say its world unit" in caplog.text
    assert to_movement_dataset(unknown).attrs["space_unit"] == "unknown"
    # ... unless the user names it
    write_result(unknown, tmp_path / "u", {})
    assert main(["export", str(tmp_path / "u"), "--movement", str(tmp_path / "u.nc"),
                 "--units", "cm"]) == 0
    assert read_movement(tmp_path / "u.nc").attrs["space_unit"] == "cm"


def test_export_checks_every_package_before_writing_a_file(result_dir, tmp_path, monkeypatch,
                                                           capsys):
    from octojax.cli import main

    monkeypatch.setitem(sys.modules, "movement.io", None)  # movement not installed
    assert main(["export", str(result_dir), "--nwb", str(tmp_path / "a.nwb"),
                 "--session-start", START_TIME.isoformat(),
                 "--movement", str(tmp_path / "a.nc")]) == 2
    assert 'pip install "octojax[movement]"' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # the NWB file was not written first
