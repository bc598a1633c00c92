"""Edge cases of the NWB and movement exports: camera names, frame rates, files replaced or
not readable. The ordinary layouts and round trips are in test_exports.py."""

from __future__ import annotations

import dataclasses
import datetime

import numpy as np
import pytest

from octojax.errors import InputError
from octojax.pipeline import Result

pynwb = pytest.importorskip("pynwb")
ndx_pose = pytest.importorskip("ndx_pose")
xr = pytest.importorskip("xarray")
pytest.importorskip("movement.io")

from octojax.io.movement import (  # noqa: E402
    read_movement,
    to_movement_dataset,
    to_movement_views,
    write_movement,
)
from octojax.io.nwb import read_nwb, write_nwb  # noqa: E402

V, T, N = 2, 5, 4
FPS = 25.0
START_TIME = datetime.datetime(2024, 5, 1, 12, 0, tzinfo=datetime.UTC)


def make_result(names=("top", "left"), frame=None) -> Result:
    rng = np.random.default_rng(1)
    frame = np.arange(T) if frame is None else np.asarray(frame)
    V = len(names)
    return Result(points3d=rng.uniform(-50, 50, (T, N, 3)), valid3d=np.ones((T, N), bool),
                  reprojection_error=rng.uniform(0, 2, (T, N)), time=frame / FPS, frame=frame,
                  points2d=rng.uniform(0, 480, (V, T, N, 2)), valid2d=np.ones((V, T, N), bool),
                  masks=np.zeros((V, T, 4, 4), bool), flags2d=np.zeros((V, T), np.int32),
                  flags3d=np.zeros(T, np.int32), reasons=[[] for _ in range(T)],
                  names=tuple(names), units="mm")


@pytest.fixture(scope="module")
def result():
    return make_result()


# ------------------------------------------------------------------------------------- NWB
@pytest.mark.parametrize("name", ["cam/1", "cam:1", ""])
def test_nwb_refuses_camera_names_nwb_cannot_hold(tmp_path, name):
    """Defect: a camera named with "/" or ":" (or an empty name) crashed inside hdmf with a raw
    ValueError ("name 'cam/1' cannot contain a '/' or ':'") instead of an InputError naming
    the camera."""
    with pytest.raises(InputError, match=r"camera name .*cannot be stored in an NWB file"):
        write_nwb(make_result((name, "left")), tmp_path / "a.nwb", session_start_time=START_TIME)
    assert not (tmp_path / "a.nwb").exists()


@pytest.mark.parametrize("name", ["p000", "p003", "backbone", "description", "source_software"])
def test_nwb_refuses_camera_names_that_collide_with_its_objects(tmp_path, name):
    """Defect: each camera's PoseEstimation is stored in the MultiCameraPoseEstimation group
    beside the 3D series "p000"…, the skeleton link "backbone" and the datasets description,
    source_software. A camera named "p000" gave a file that passed pynwb.validate but that
    pynwb could not read back (ConstructError); "backbone" / "description" crashed while
    writing with a raw ValueError and left a truncated file behind."""
    with pytest.raises(InputError, match=rf"camera name '{name}'.*rename the camera"):
        write_nwb(make_result((name, "left")), tmp_path / "a.nwb", session_start_time=START_TIME)
    assert not (tmp_path / "a.nwb").exists()


def test_duplicate_camera_names_refused(tmp_path, result):
    """Defect: a result whose camera names repeat (a hand-edited run.json, a dict given with
    `names`) crashed the NWB export with pynwb's raw "Cannot add Device 'a' ... already
    exists", and gave a movement views dataset with two views of the same name."""
    twice = dataclasses.replace(result, names=("a", "a"))
    with pytest.raises(InputError, match="camera names must be unique"):
        write_nwb(twice, tmp_path / "a.nwb", session_start_time=START_TIME)
    with pytest.raises(InputError, match="camera names must be unique"):
        to_movement_views(twice)


def test_read_nwb_of_a_file_that_is_not_nwb(tmp_path, result):
    """Defect: read_nwb on a file that is not NWB (a movement .nc, a text file) raised a raw
    TypeError / OSError from pynwb / h5py instead of an InputError naming the file."""
    nc = write_movement(result, tmp_path / "a.nc")["movement"]
    text = tmp_path / "a.txt"
    text.write_text("not hdf5\n")
    for path in (nc, text):
        with pytest.raises(InputError, match=rf"{path.name}: not an NWB file"):
            read_nwb(path)


# -------------------------------------------------------------------------------- movement
def test_movement_fps_of_frames_with_gaps(result):
    """Defect: with no fps given or recorded, the fps was 1 / the median time step, which is
    wrong when frames are missing: frames 3, 4, 7, 8, 20 at 25 fps gave fps 12.5 (the median
    step spans two frames), so movement's time × fps no longer gave the frame numbers."""
    gaps = make_result(frame=[3, 4, 7, 8, 20])
    for ds in (to_movement_dataset(gaps), to_movement_views(gaps)):
        assert ds.attrs["fps"] == FPS and ds.attrs["time_unit"] == "seconds"
        np.testing.assert_allclose(ds.time.values * ds.attrs["fps"], gaps.frame, rtol=1e-12)


@pytest.mark.parametrize("fps", [0, -25.0, float("nan"), float("inf"), "fast", True])
def test_movement_refuses_a_bad_fps(result, fps):
    """Defect: a bad `fps` went to movement, which replaced a non-positive one by None (with a
    log warning), so time_unit said "frames" while the time coordinate stayed in seconds; NaN
    was stored as the fps; a string raised a raw ValueError from float()."""
    with pytest.raises(InputError, match=r"`fps` must be a positive number"):
        to_movement_dataset(result, fps=fps)


@pytest.mark.parametrize("kind", ["nwb", "movement"])
def test_export_replaces_a_file_that_is_open(tmp_path, result, kind):
    """Defect: exporting again to a file still open in the session (xr.open_dataset of the
    last export, a pynwb reader) failed with a raw PermissionError / OSError ("unable to
    truncate a file which is already open"). Exports are now written beside the file and
    moved over it."""
    path = tmp_path / f"a.{'nwb' if kind == 'nwb' else 'nc'}"
    moved = dataclasses.replace(result, points3d=result.points3d + 1.0)
    if kind == "nwb":
        write_nwb(result, path, session_start_time=START_TIME)
        with pynwb.NWBHDF5IO(str(path), "r") as io:
            io.read()
            write_nwb(moved, path, session_start_time=START_TIME)
        got = read_nwb(path)["points3d"]
    else:
        write_movement(result, path)
        with xr.open_dataset(path) as ds:
            ds.position.values  # noqa: B018 (the file is open)
            write_movement(moved, path)
        got = read_movement(path).position.sel(individuals="arm").transpose(
            "time", "keypoints", "space").values
    np.testing.assert_array_equal(got, moved.points3d)
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def test_failed_export_keeps_the_previous_file(tmp_path, result, monkeypatch):
    """Defect: pynwb truncated the output file before building the NWB file, so an export that
    failed while writing destroyed the previous export and left a broken file of a few
    hundred bytes in its place."""
    path = tmp_path / "a.nwb"
    write_nwb(result, path, session_start_time=START_TIME)
    before = path.read_bytes()

    def fail(self, *args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(pynwb.NWBHDF5IO, "write", fail)
    with pytest.raises(RuntimeError, match="disk full"):
        write_nwb(result, path, session_start_time=START_TIME)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.nwb"]


def test_read_movement_of_a_file_that_is_not_netcdf(tmp_path):
    """Defect: read_movement on a file that is not netCDF (the result's backbone3d.csv, say)
    raised xarray's raw ValueError ("did not find a match in any of xarray's currently
    installed IO backends") instead of an InputError naming the file."""
    path = tmp_path / "backbone3d.csv"
    path.write_text("frame,time\n0,0.0\n")
    with pytest.raises(InputError, match=r"backbone3d.csv: not a netCDF file"):
        read_movement(path)
