"""Pictures and report.html of a result folder: overlays, 3D figure, kinematics, the page."""

from __future__ import annotations

import base64
import io
import json
import pickle
import re

import cv2
import numpy as np
import pytest
from PIL import Image

from octojax.cli import main
from octojax.demo import demo_rig
from octojax.errors import InputError
from octojax.io import read_npz, write_video
from octojax.io.report import write_report
from octojax.io.results import write_result
from octojax.pipeline import Result
from octojax.viz import overlay_frame

V, T, N = 2, 5, 30
FAILED = 3


def _arm(t: int) -> np.ndarray:
    """A bending arm (N, 3) mm in front of the demo rig."""
    u = np.linspace(0.0, 1.0, N)
    bend = 0.5 + 0.3 * t
    return np.stack([120 * np.sin(bend * u) / bend - 60, 20 * u,
                     120 * (1 - np.cos(bend * u)) / bend + 20], axis=1)


@pytest.fixture(scope="module")
def result_dir(tmp_path_factory):
    """A small tracked recording written as `octojax track` would: 2 views × 5 frames, one
    failed frame, real videos next to it."""
    out = tmp_path_factory.mktemp("result")
    rig = demo_rig()
    W, H = rig.image_sizes[0]
    points3d = np.stack([_arm(t) for t in range(T)])
    points2d = np.moveaxis(np.asarray(rig.project(points3d)), -2, 0)  # (V, T, N, 2)
    masks = np.zeros((V, T, H, W), bool)
    videos = np.full((V, T, H, W), 0.3, np.float32)
    for v in range(V):
        for t in range(T):
            canvas = np.zeros((H, W), np.uint8)
            cv2.polylines(canvas, [np.round(points2d[v, t]).astype(np.int32)], False, 1, 15)
            masks[v, t] = canvas > 0
            videos[v, t][masks[v, t]] = 0.8
    valid3d = np.ones((T, N), bool)
    valid3d[FAILED] = False
    points3d[FAILED] = np.nan
    valid2d = np.ones((V, T, N), bool)
    valid2d[1, FAILED, :] = False
    valid2d[0, 1, -4:] = False  # four flagged points at the tip
    reasons = [[] for _ in range(T)]
    reasons[FAILED] = ["cam1: empty", "3d: too_few_views"]
    paths = [str(write_video(out / "videos" / f"cam{v}.avi", videos[v], 10.0))
             for v in range(V)]
    result = Result(points3d=points3d, valid3d=valid3d,
                    reprojection_error=np.where(valid3d, 0.4, np.nan), time=np.arange(T) / 10.0,
                    frame=np.arange(T), points2d=points2d, valid2d=valid2d, masks=masks,
                    flags2d=np.zeros((V, T), np.int32), flags3d=np.zeros(T, np.int32),
                    reasons=reasons, names=("cam0", "cam1"))
    write_result(result, out, {"videos": paths, "calibration": "calibration.toml",
                               "frames": None, "annotations": []})
    out.joinpath("result.pkl").write_bytes(pickle.dumps(result))
    return out


def _data_uris(page: str) -> list[tuple[str, bytes]]:
    return [(m.group(1), base64.b64decode(m.group(2)))
            for m in re.finditer(r'src="data:(image/[a-z]+);base64,([A-Za-z0-9+/=]+)"', page)]


def test_report_files_and_page(result_dir, images_in_chromium):
    files = write_report(result_dir, turn_frames=4)
    for name in ("overlay_cam0", "overlay_cam1", "overlay_all", "backbone3d_png",
                 "backbone3d_turn", "kinematics", "kinematics_png", "quality_png", "report"):
        assert files[name].is_file() and files[name].stat().st_size > 0, name
    for name, width in (("overlay_cam0", 640), ("overlay_all", 1280)):
        cap = cv2.VideoCapture(str(files[name]))
        frames = []
        while (got := cap.read())[0]:
            frames.append(got[1])
        assert len(frames) == T and frames[0].shape == (480, width, 3)
    assert Image.open(files["backbone3d_turn"]).n_frames == 4

    kin = read_npz(files["kinematics"])
    assert kin["curvature"].shape == (T, N) and kin["bend_s"].shape == (T,)
    assert np.all(np.isnan(kin["length"][FAILED]))
    ok = np.arange(T) != FAILED
    assert np.allclose(kin["length"][ok], np.hypot(120.0, 20.0), rtol=0.01)  # _arm's length

    page = files["report"].read_text()
    for heading in ("Inputs", "Segmentation", "Silhouettes and 2D backbones", "3D backbones",
                    "Kinematics", "Quality per frame", "Timings"):
        assert f"<h2>{heading}</h2>" in page
    assert "Accuracy" not in page  # no truth here
    assert "cam1: empty; 3d: too_few_views" in page  # the failed frame's reasons
    uris = _data_uris(page)
    assert len(uris) == 5  # contact sheet, 3D figure, turning GIF, kinematics, quality
    for mime, data in uris:  # every embedded picture decodes
        img = Image.open(io.BytesIO(data))
        img.load()
        assert img.format.lower() == mime.split("/")[1] and min(img.size) > 100
    assert "<script" not in page and "http" not in page.split("<h2>Files</h2>")[0]

    seen = images_in_chromium(files["report"])
    assert seen == {"images": 5, "broken": []}


def test_overlay_draws_outline_backbone_and_flags():
    H, W = 120, 160
    mask = np.zeros((H, W), bool)
    mask[40:80, 20:140] = True
    pts = np.stack([np.linspace(30, 130, 11), np.full(11, 60.0)], 1)
    valid = np.ones(11, bool)
    valid[-2:] = False
    img = overlay_frame(np.full((H, W), 0.5), mask, pts, valid, "cam0", "cam0: short")
    b, g, r = (img[..., k].astype(int) for k in range(3))
    assert g[40, 70] > 150 and r[40, 70] < 150  # outline on the mask's top edge
    assert b[60, 40] > 150 and r[60, 40] < 120  # base end blue
    assert r[60, 110] > 150 and b[60, 110] < 120  # towards the tip red
    assert r[60, 130] > 200 and g[60, 130] < 80  # a flagged point: red cross
    assert r[H - 14:H - 6, 8:60].max() > 200  # the reason printed in red at the bottom


def test_report_without_videos_and_with_truth(result_dir, tmp_path, capsys):
    import shutil

    copy = tmp_path / "r"
    shutil.copytree(result_dir, copy, ignore=shutil.ignore_patterns("overlay_*"))
    run = json.loads((copy / "run.json").read_text())
    run["config"]["videos"] = [str(tmp_path / "moved" / f"cam{v}.avi") for v in range(V)]
    (copy / "run.json").write_text(json.dumps(run))
    truth = tmp_path / "truth.npz"
    np.savez(truth, backbone3d=np.stack([_arm(t) for t in range(T)]))
    assert main(["report", str(copy), "--truth", str(truth), "--no-overlays"]) == 0
    assert "report.html" in capsys.readouterr().out
    page = (copy / "report.html").read_text()
    assert "video frames not available" in page  # said, and drawn on the silhouettes instead
    assert "<h2>Accuracy against the ground truth</h2>" in page
    assert not list(copy.glob("overlay_*.mp4"))
    assert json.loads((copy / "run.json").read_text()) == run  # run.json untouched


def test_a_failed_report_keeps_the_results(result_dir, tmp_path, monkeypatch, caplog):
    """`octojax track`: the numbers are written first; a report that fails is a warning."""
    import types

    import octojax.io.report
    import octojax.pipeline

    result = pickle.loads((result_dir / "result.pkl").read_bytes())
    config = types.SimpleNamespace(to_dict=lambda: {})
    monkeypatch.setattr(octojax.pipeline, "load_config", lambda path: config)
    monkeypatch.setattr(octojax.pipeline, "run",
                        lambda config, progress=None, silhouettes_made=None: result)

    def broken(*args, **kwargs):
        raise RuntimeError("no fonts")

    monkeypatch.setattr(octojax.io.report, "write_report", broken)
    _, files = octojax.pipeline.track_config("config.toml", tmp_path / "out")
    assert (tmp_path / "out" / "backbone3d.npz").is_file() and "report" not in files
    assert "the report failed (RuntimeError: no fonts)" in caplog.text


def _snapshot(folder) -> dict:
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*")}


@pytest.mark.parametrize("cli", [False, True])
def test_a_bad_truth_is_refused_before_writing(result_dir, tmp_path, capsys, cli):
    """As `octojax evaluate` refuses it: a missing file, or fewer frames than the result."""
    import shutil

    copy = tmp_path / "r"
    shutil.copytree(result_dir, copy)
    short = tmp_path / "short.npz"
    np.savez(short, backbone3d=np.stack([_arm(t) for t in range(T - 2)]))
    for truth, message in ((tmp_path / "missing.npz", "missing.npz: file not found"),
                           (short, f"short.npz: the result has frame {T - 1} but the truth only"
                                   f" {T - 2} frames")):
        before = _snapshot(copy)
        if cli:
            assert main(["report", str(copy), "--truth", str(truth)]) == 2
            assert message in capsys.readouterr().err
        else:
            with pytest.raises(InputError, match=re.escape(message)):
                write_report(copy, truth=truth, turn_frames=4)
        assert _snapshot(copy) == before
