"""Calibration files: round trips through every format, cross-format chains, error messages."""

from __future__ import annotations

import re
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomlkit

from octojax.errors import CalibrationFileError, InputError
from octojax.geometry import Camera, Rig, normalize_projection, project
from octojax.io import CALIBRATION_FORMATS, read_calibration, write_calibration
from octojax.io.points import read_points_csv

SIZES = [(1280, 1024), (640, 480), (1920, 1080), (800, 600)]


def random_rig(V=2, seed=0, *, distortion=True, first_at_origin=False, sizes=True, names=None):
    """V cameras about 1000 world units from the origin, looking at it."""
    rng = np.random.default_rng(seed)
    focal = rng.uniform(800.0, 1200.0, (V, 2))
    principal = rng.uniform(300.0, 700.0, (V, 2))
    skew = rng.uniform(-2.0, 2.0, V)
    rotation = rng.normal(0.0, 0.3, (V, 3))
    translation = rng.normal(0.0, 50.0, (V, 3)) + np.array([0.0, 0.0, 1000.0])
    dist = rng.normal(0.0, 0.03, (V, 5)) if distortion else np.zeros((V, 5))
    if first_at_origin:
        rotation[0] = 0.0
        translation[0] = 0.0
    cams = Camera(jnp.asarray(focal), jnp.asarray(principal), jnp.asarray(rotation),
                  jnp.asarray(translation), skew=jnp.asarray(skew), distortion=jnp.asarray(dist))
    names = names or [f"view {chr(65 + i)}" for i in range(V)]
    return Rig(cams, names, SIZES[:V] if sizes else None)


_P = jax.jit(lambda cameras: normalize_projection(cameras.P))
_project = jax.jit(lambda rig, X: rig.project(X))


def P_normalized(rig):
    return np.asarray(_P(rig.cameras))


def assert_same_P(a, b, rtol=1e-9):
    Pa, Pb = P_normalized(a), P_normalized(b)
    assert Pa.shape == Pb.shape
    for pa, pb in zip(Pa, Pb, strict=True):
        np.testing.assert_allclose(pb, pa, rtol=0, atol=rtol * np.abs(pa).max())


def assert_identical(a, b):
    assert a.names == b.names and a.image_sizes == b.image_sizes
    for la, lb in zip(jax.tree.leaves(a.cameras), jax.tree.leaves(b.cameras), strict=True):
        assert lb.dtype == np.float64
        np.testing.assert_array_equal(np.asarray(lb), np.asarray(la))


def world_points(n=20, seed=1):
    return np.random.default_rng(seed).uniform(-100.0, 100.0, (n, 3))


# ------------------------------------------------------------------------------ round trips
def test_formats_listed():
    assert set(CALIBRATION_FORMATS) == {"octojax", "dlt", "anipose", "opencv"}


@pytest.mark.parametrize("V", [2, 3])
@pytest.mark.parametrize("fmt", ["octojax", "anipose"])
def test_toml_roundtrip_is_exact(tmp_path, fmt, V):
    rig = random_rig(V, seed=V)
    path = write_calibration(rig, tmp_path / "calib.toml", fmt)
    assert path == tmp_path / "calib.toml"
    assert_identical(rig, read_calibration(path))  # kind inferred from the content
    assert_identical(rig, read_calibration(str(path), fmt))


def test_octojax_file_layout(tmp_path):
    rig = random_rig(2, sizes=False).replace(units="mm")
    path = write_calibration(rig, tmp_path / "c.toml")
    text = path.read_text()
    assert text.startswith("#") and "rotation" in text.split("format")[0]
    doc = tomllib.loads(text)
    assert (doc["format"], doc["version"], doc["units"]) == ("octojax-calibration", 1, "mm")
    cam = doc["camera"][1]
    assert "size" not in cam and cam["name"] == "view B"
    assert np.shape(cam["matrix"]) == (3, 3) and len(cam["distortion"]) == 5
    assert read_calibration(path).image_sizes == (None, None)


def test_units_are_read_written_and_kept_not_assumed(tmp_path):
    rig = random_rig(2).replace(units="m")
    assert read_calibration(write_calibration(rig, tmp_path / "m.toml")).units == "m"
    # a rig that does not know its unit is not written as mm, nor read as mm
    unknown = write_calibration(random_rig(2), tmp_path / "unknown.toml")
    assert "units" not in tomllib.loads(unknown.read_text())
    assert read_calibration(unknown).units is None
    # formats without a unit field give None; image sizes merged keep the unit
    for fmt, name in (("opencv", "c.yml"), ("anipose", "a.toml")):
        assert read_calibration(write_calibration(rig, tmp_path / name, fmt)).units is None
    sized = read_calibration(write_calibration(random_rig(2, sizes=False).replace(units="cm"),
                                               tmp_path / "s.toml"), image_sizes=SIZES[:2])
    assert sized.units == "cm" and sized.image_sizes == tuple(SIZES[:2])
    for bad in ("", "  ", 3):
        with pytest.raises(InputError, match="units"):
            rig.replace(units=bad)
    with pytest.raises(InputError, match=r"unknown field\(s\) \['unit'\]"):
        rig.replace(unit="mm")
    text = (tmp_path / "m.toml").read_text().replace('units = "m"', 'units = ""')
    (tmp_path / "blank.toml").write_text(text)
    with pytest.raises(InputError, match="field `units` must be a string"):
        read_calibration(tmp_path / "blank.toml")


def test_anipose_file_layout(tmp_path):
    path = write_calibration(random_rig(2), tmp_path / "calibration.toml", "anipose")
    doc = tomllib.loads(path.read_text())
    assert set(doc) == {"cam_0", "cam_1", "metadata"}
    assert doc["metadata"] == {"adjusted": False, "error": 0.0}
    assert doc["cam_1"]["size"] == [640, 480] and len(doc["cam_1"]["distortions"]) == 5


def test_anipose_orders_cameras_numerically_and_accepts_nested_distortions(tmp_path):
    rig = random_rig(11, seed=3, sizes=False, names=[f"c{i}" for i in range(11)])
    path = write_calibration(rig, tmp_path / "calibration.toml", "anipose")
    doc = tomlkit.parse(path.read_text())
    doc["cam_10"]["distortions"] = [list(doc["cam_10"]["distortions"])]  # 1×5, as old files
    shuffled = tomlkit.document()
    for key in ["metadata", "cam_10", "cam_2"] + [f"cam_{i}" for i in (9, 1, 0, 3, 4, 5, 6, 7, 8)]:
        shuffled[key] = doc[key]
    path.write_text(tomlkit.dumps(shuffled))
    assert_identical(rig, read_calibration(path))


def test_anipose_fisheye_must_be_a_bool_and_unknown_fields_are_named(tmp_path, caplog):
    path = write_calibration(random_rig(2), tmp_path / "calibration.toml", "anipose")
    doc = tomlkit.parse(path.read_text())
    doc["cam_0"]["fisheye"] = "no"
    path.write_text(tomlkit.dumps(doc))
    with pytest.raises(CalibrationFileError, match="`fisheye` must be true or false"):
        read_calibration(path)
    doc["cam_0"]["fisheye"] = False
    doc["cam_1"]["sise"] = doc["cam_1"].pop("size")  # a misspelt optional key
    path.write_text(tomlkit.dumps(doc))
    with caplog.at_level("WARNING"):
        rig = read_calibration(path)
    assert rig.image_sizes[1] is None and "ignoring unknown field(s) 'sise'" in caplog.text


@pytest.mark.parametrize("suffix", [".yml", ".yaml", ".xml"])
def test_opencv_roundtrip(tmp_path, suffix):
    rig = random_rig(2, seed=5, first_at_origin=True)
    back = read_calibration(write_calibration(rig, tmp_path / f"stereo{suffix}"))
    assert_same_P(rig, back)
    np.testing.assert_array_equal(np.asarray(back.cameras.distortion),
                                  np.asarray(rig.cameras.distortion))
    assert back.names == rig.names and back.image_sizes == rig.image_sizes
    np.testing.assert_array_equal(np.asarray(back.cameras.rotation[0]), 0.0)


def test_opencv_equal_sizes_use_image_width_height(tmp_path):
    rig = Rig(random_rig(2).cameras, ["l", "r"], [(640, 480), (640, 480)])
    path = write_calibration(rig, tmp_path / "s.yml")
    text = path.read_text()
    assert "image_width: 640" in text and "image_size_1" not in text
    assert read_calibration(path).image_sizes == ((640, 480), (640, 480))
    unknown = Rig(rig.cameras, ["l", "r"], [None, (320, 240)])
    assert read_calibration(write_calibration(unknown, path)).image_sizes == (None, (320, 240))


def test_opencv_reprojects_like_the_original(tmp_path):
    """Camera 1 becomes the world frame: points expressed in it project to the same pixels."""
    rig = random_rig(2, seed=7)  # first camera not at the world origin
    back = read_calibration(write_calibration(rig, tmp_path / "stereo.yml"))
    X = world_points()
    X_cam1 = np.asarray(rig[0].to_camera(jnp.asarray(X)))
    np.testing.assert_allclose(np.asarray(_project(back, X_cam1)), np.asarray(_project(rig, X)),
                               rtol=0, atol=1e-7)


def test_opencv_reads_stereo_sample_style_files(tmp_path):
    """M1/M2 synonyms, 1×8 and 1×4 distortion, no names or sizes (OpenCV 4 header)."""
    rig = random_rig(2, seed=8, first_at_origin=True, distortion=False)
    K = np.asarray(rig.cameras.K)
    R = np.asarray(rig.cameras.R[1])
    T = np.asarray(rig.cameras.translation[1])

    def mat(name, a):
        a = np.atleast_2d(a)
        data = ", ".join(repr(float(x)) for x in a.ravel())
        return (f"{name}: !!opencv-matrix\n   rows: {a.shape[0]}\n   cols: {a.shape[1]}\n"
                f"   dt: d\n   data: [ {data} ]\n")

    d1 = np.array([0.1, -0.2, 0.001, 0.002, 0.05, 0.0, 0.0, 0.0])
    d2 = np.array([0.1, -0.2, 0.001, 0.002])
    text = ("%YAML:1.0\n" + mat("M1", K[0]) + mat("D1", d1) + mat("M2", K[1]) + mat("D2", d2)
            + mat("R", R) + mat("T", T[:, None]) + mat("R1", np.eye(3)))
    path = tmp_path / "sample.yml"
    path.write_text(text)
    back = read_calibration(path)
    assert back.names == ("cam0", "cam1") and back.image_sizes == (None, None)
    assert_same_P(rig, back)
    np.testing.assert_array_equal(np.asarray(back.cameras.distortion),
                                  [d1[:5], [0.1, -0.2, 0.001, 0.002, 0.0]])


@pytest.mark.parametrize("V", [2, 3])
def test_dlt_roundtrip(tmp_path, V):
    rig = random_rig(V, seed=11, distortion=False)
    path = write_calibration(rig, tmp_path / "coefs.csv")
    lines = path.read_text().splitlines()
    assert len(lines) == 11 and all(len(line.split(",")) == V for line in lines)
    back = read_calibration(path, image_sizes=rig.image_sizes)
    assert_same_P(rig, back)
    assert back.names == tuple(f"cam{i}" for i in range(V))
    assert back.image_sizes == rig.image_sizes
    assert read_calibration(path).image_sizes == (None,) * V


def test_dlt_bottom_left_origin_flips_v(tmp_path):
    rig = random_rig(3, seed=12, distortion=False)
    path = write_calibration(rig, tmp_path / "dltdv.csv", dlt_origin="bottom-left")
    back = read_calibration(path, dlt_origin="bottom-left", image_sizes=rig.image_sizes)
    assert_same_P(rig, back)
    raw = read_calibration(path)  # the coefficients as they are: v = height - y
    X = jnp.asarray(world_points())
    P_all, P_raw_all = np.asarray(_P(rig.cameras)), np.asarray(_P(raw.cameras))
    for P, P_raw, (_, height) in zip(P_all, P_raw_all, rig.image_sizes, strict=True):
        xy, xv = np.asarray(project(P, X)), np.asarray(project(P_raw, X))
        np.testing.assert_allclose(xv[:, 0], xy[:, 0], rtol=0, atol=1e-7)
        np.testing.assert_allclose(xv[:, 1], height - xy[:, 1], rtol=0, atol=1e-7)


# ------------------------------------------------------------------------ cross formats
def test_cross_format_chain_with_distortion(tmp_path):
    rig = random_rig(2, seed=21, first_at_origin=True)
    current = rig
    for i, (fmt, name) in enumerate([("octojax", "a.toml"), ("anipose", "b.toml"),
                                     ("opencv", "c.xml"), ("octojax", "d.toml"),
                                     ("opencv", "e.yml"), ("anipose", "f.toml")]):
        current = read_calibration(write_calibration(current, tmp_path / name, fmt))
        assert_same_P(rig, current)
        np.testing.assert_array_equal(np.asarray(current.cameras.distortion),
                                      np.asarray(rig.cameras.distortion), err_msg=f"step {i}")
        assert current.names == rig.names and current.image_sizes == rig.image_sizes


def test_cross_format_chain_through_dlt(tmp_path):
    rig = random_rig(3, seed=22, distortion=False)
    current = rig
    for fmt, name in [("octojax", "a.toml"), ("dlt", "b.csv"), ("anipose", "c.toml"),
                      ("dlt", "d.csv"), ("octojax", "e.toml")]:
        current = read_calibration(write_calibration(current, tmp_path / name, fmt),
                                   image_sizes=current.image_sizes)
        assert_same_P(rig, current)
    assert current.image_sizes == rig.image_sizes


# ------------------------------------------------------------------------------- errors
def test_missing_file(tmp_path):
    for name in ["nope.toml", "nope.csv", "nope.yml"]:
        with pytest.raises(CalibrationFileError, match=re.escape(name)):
            read_calibration(tmp_path / name)


@pytest.mark.parametrize("fmt", ["octojax", "anipose"])
def test_missing_field_names_file_camera_and_field(tmp_path, fmt):
    path = write_calibration(random_rig(2, names=["left", "right"]), tmp_path / "calib.toml",
                             fmt)
    doc = tomlkit.parse(path.read_text())
    table = doc["camera"][1] if fmt == "octojax" else doc["cam_1"]
    del table["matrix"]
    path.write_text(tomlkit.dumps(doc))
    with pytest.raises(CalibrationFileError) as err:
        read_calibration(path)
    msg = str(err.value)
    assert "calib.toml" in msg and "'right'" in msg and "`matrix`" in msg and "3×3" in msg


@pytest.mark.parametrize(("field", "value", "expect"), [
    ("rotation", [0.1, 0.2], r"`rotation` has shape \(2,\)"),
    ("distortion", [0.1, 0.2, 0.0, 0.0], r"`distortion` has shape \(4,\)"),
    ("matrix", [[1.0, 0.0, 2.0], [0.0, 1.0, 3.0]], r"`matrix` has shape \(2, 3\)"),
    ("matrix", [[1.0, 0.0, 2.0], [0.5, 1.0, 3.0], [0.0, 0.0, 1.0]], "upper-triangular"),
    ("translation", ["a", 0.0, 1.0], "`translation` must hold numbers"),
    ("size", [640], "`size` must be"),
    ("size", [float("inf"), 480], "`size` must be"),
    ("size", [640, float("nan")], "`size` must be"),
    ("size", [2_000_000, 480], "`size` must be .* up to 1000000"),
])
def test_wrong_shape_or_value(tmp_path, field, value, expect):
    path = write_calibration(random_rig(2), tmp_path / "calib.toml")
    doc = tomlkit.parse(path.read_text())
    doc["camera"][0][field] = value
    path.write_text(tomlkit.dumps(doc))
    with pytest.raises(CalibrationFileError, match=expect):
        read_calibration(path)


def test_unknown_format_and_suffix(tmp_path):
    rig = random_rig(2)
    with pytest.raises(InputError, match="supported formats: 'octojax', 'dlt', 'anipose'"):
        write_calibration(rig, tmp_path / "x.toml", "matlab")
    with pytest.raises(InputError, match="opencv"):
        read_calibration(tmp_path / "x.toml", "json")
    (tmp_path / "x.txt").write_text("1\n")
    with pytest.raises(InputError, match="cannot infer"):
        read_calibration(tmp_path / "x.txt")
    with pytest.raises(InputError, match="dlt_origin"):
        write_calibration(rig, tmp_path / "x.csv", dlt_origin="top")


def test_toml_of_unknown_kind(tmp_path):
    path = tmp_path / "other.toml"
    path.write_text('title = "not a calibration"\n')
    with pytest.raises(CalibrationFileError, match=r"\[\[camera\]\].*cam_0"):
        read_calibration(path)
    path.write_text("not = [toml\n")
    with pytest.raises(CalibrationFileError, match="not valid TOML"):
        read_calibration(path)


def test_dlt_refuses_distortion(tmp_path):
    with pytest.raises(InputError, match="distortion.*'octojax' or 'anipose'"):
        write_calibration(random_rig(2), tmp_path / "c.csv")


def test_dlt_bad_layout(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("\n".join(",".join(["1.0"] * 11) for _ in range(2)) + "\n")
    with pytest.raises(CalibrationFileError, match="transpose"):
        read_calibration(path)
    path.write_text("L1,L2\n" + "1.0,2.0\n" * 10)
    with pytest.raises(CalibrationFileError, match="line 1"):
        read_calibration(path)


def test_bottom_left_needs_image_sizes(tmp_path):
    rig = random_rig(2, distortion=False, sizes=False)
    with pytest.raises(InputError, match="image height"):
        write_calibration(rig, tmp_path / "c.csv", dlt_origin="bottom-left")
    path = write_calibration(rig, tmp_path / "c.csv")
    with pytest.raises(InputError, match="image_sizes"):
        read_calibration(path, dlt_origin="bottom-left")
    with pytest.raises(InputError, match="image_sizes"):
        read_calibration(path, dlt_origin="bottom-left", image_sizes=[(640, 480), None])
    with pytest.raises(InputError, match="one .* per camera"):
        read_calibration(path, image_sizes=[(640, 480)])


def test_image_sizes_must_agree_with_file(tmp_path):
    rig = random_rig(2)
    path = write_calibration(rig, tmp_path / "c.toml")
    assert read_calibration(path, image_sizes=[None, (640, 480)]).image_sizes == rig.image_sizes
    with pytest.raises(InputError, match="contradicts"):
        read_calibration(path, image_sizes=[(1, 1), None])
    unsized = write_calibration(random_rig(2, sizes=False), tmp_path / "u.toml")
    assert read_calibration(unsized, image_sizes=SIZES[:2]).image_sizes == tuple(SIZES[:2])


def test_non_finite_image_sizes_are_refused(tmp_path):
    path = write_calibration(random_rig(2), tmp_path / "s.yml")
    text = path.read_text()
    path.write_text(re.sub(r"image_size_1: \[.*\]", "image_width: .inf\nimage_height: 480", text))
    with pytest.raises(CalibrationFileError, match="`image_width` must be a positive integer"):
        read_calibration(path)
    path.write_text(re.sub(r"image_size_1: \[.*\]", "image_size_1: [ .nan, 480 ]", text))
    with pytest.raises(CalibrationFileError, match="`image_size_1` must be"):
        read_calibration(path)
    unsized = write_calibration(random_rig(2, sizes=False), tmp_path / "u.toml")
    with pytest.raises(InputError, match=r"`image_sizes\[0\]` must be"):
        read_calibration(unsized, image_sizes=[(float("inf"), 480), None])


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_opencv_keeps_names_yaml_would_change(tmp_path, suffix):
    for names in (["true", "null"], ["1", "a b"], ["false", "x "]):
        path = write_calibration(random_rig(2, names=names), tmp_path / f"s{suffix}")
        assert read_calibration(path).names == tuple(names)
    with pytest.raises(InputError, match="cannot store camera 0's name"):
        write_calibration(random_rig(2, names=['"q"', "b"]), tmp_path / f"q{suffix}")
    assert not (tmp_path / f"q{suffix}").exists()


def test_points_csv_blank_rows_and_bom(tmp_path):
    path = tmp_path / "p.csv"
    path.write_text("x,y\n10,20\n\n30,40\n,\n\n\n")
    np.testing.assert_array_equal(read_points_csv(path, 2),
                                  [[10, 20], [np.nan, np.nan], [30, 40], [np.nan, np.nan]])
    path.write_text("1,2,3\n4,5,6\n", encoding="utf-8-sig")  # Excel's "CSV UTF-8"
    np.testing.assert_array_equal(read_points_csv(path, 3), [[1, 2, 3], [4, 5, 6]])


def test_opencv_needs_two_cameras(tmp_path):
    with pytest.raises(InputError, match="exactly 2 cameras.*3"):
        write_calibration(random_rig(3), tmp_path / "s.yml")


def test_opencv_missing_and_bad_fields(tmp_path):
    path = tmp_path / "s.yml"
    write_calibration(random_rig(2, first_at_origin=True), path)
    text = path.read_text()
    no_T = re.sub(r"\nT: !!opencv-matrix\n(   .*\n)+", "\n", text)
    assert no_T != text
    path.write_text(no_T)
    with pytest.raises(CalibrationFileError, match="`T`.*extrinsics"):
        read_calibration(path)
    bad_D = re.sub(r"(D2: !!opencv-matrix\n   rows: 1\n   cols: )5(\n   dt: d\n   data: \[)",
                   r"\g<1>8\g<2> 0.0, 0.0, 0.5,", text)
    assert bad_D != text
    path.write_text(bad_D)
    with pytest.raises(InputError, match="`D2`.*k6"):
        read_calibration(path)
    path.write_text("%YAML:1.0\nfoo: 1\n")
    with pytest.raises(CalibrationFileError, match="`K1` or `M1`"):
        read_calibration(path)
