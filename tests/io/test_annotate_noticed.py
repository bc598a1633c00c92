"""`octojax annotate` without a browser: defects noticed in review — saving through a symlinked
config, a fractional frame sent to the toggle request, and one bad saved click."""

import json
import math
import urllib.error
import urllib.request

import numpy as np
import pytest
import tomlkit

from octojax.io.annotate import AnnotationServer, AnnotationSession
from octojax.io.config import load_config
from octojax.io.scene import write_scene
from octojax.synth import make_scene


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A tiny recording (4 frames of 160×120, two views) with its saved annotation."""
    scene = make_scene("swing", "easy", views=2, frames=4, size=(160, 120), seed=0)
    out = tmp_path_factory.mktemp("annotate_noticed")
    write_scene(scene, out)
    return out


def _call(server, path, body=None):
    """(status, JSON reply) of a GET (no body) or a JSON POST."""
    req = urllib.request.Request(f"{server.url}{path}", body,
                                 {"Content-Type": "application/json"},
                                 method="GET" if body is None else "POST")
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def _copy_config(folder, cfg, edit=None):
    """The folder's config at ``cfg`` (its paths made absolute), after ``edit(doc)``."""
    doc = tomlkit.parse((folder / "config.toml").read_text())
    doc["recording"]["videos"] = [str(folder / "cam0.avi"), str(folder / "cam1.avi")]
    doc["recording"]["calibration"] = str(folder / "calibration.toml")
    if edit is not None:
        edit(doc)
    cfg.write_text(tomlkit.dumps(doc))
    return cfg


def test_save_through_a_symlink_updates_its_target_and_keeps_the_link(folder, tmp_path):
    """Defect: saving replaced a symlinked config with a regular file (os.replace onto the
    link), so the link was lost and the file it named kept the old annotations."""
    real = _copy_config(folder, tmp_path / "real.toml")
    link = tmp_path / "config.toml"
    link.symlink_to("real.toml")
    session = AnnotationSession(link)
    a = session.info()["views"][0]["clickable"][0]
    clicks = [[20.0, 30.0, float(a)]]
    session.update(0, {"clicks": clicks})
    assert session.save() == link
    assert link.is_symlink() and link.readlink().name == "real.toml"
    assert load_config(real).annotations[0].clicks.tolist() == clicks
    assert not list(tmp_path.glob(".*.tmp"))


def test_toggle_rounds_a_fractional_frame_as_clicks_are_rounded(folder, tmp_path):
    """Defect: the toggle request truncated a fractional frame (2.7 → 2) where a click's frame
    is rounded to the nearest everywhere else (io.config.check_clicks, the segmentation's
    clicked_voxels); a frame that rounds outside the clickable frames is refused."""
    session = AnnotationSession(_copy_config(folder, tmp_path / "config.toml"))
    server = AnnotationServer(session, log=lambda text: None).start()
    try:
        lo, hi = session.info()["views"][0]["clickable"]
        assert hi - lo >= 2
        assert _call(server, "/api/view/0/state", b'{"clicks": []}')[0] == 200
        body = json.dumps({"x": 40, "y": 60, "frame": lo + 0.7}).encode()
        status, reply = _call(server, "/api/view/0/toggle", body)
        assert status == 200, reply
        assert reply["clicks"] == [[40.0, 60.0, float(lo + 1)]]
        before = session.state(0)
        body = json.dumps({"x": 40, "y": 60, "frame": hi - 0.3}).encode()  # frame hi, rounded
        status, reply = _call(server, "/api/view/0/toggle", body)
        assert status == 400 and f"frame {hi}" in reply["error"], reply
        assert session.state(0) == before
    finally:
        server.stop()


@pytest.mark.parametrize("bad, said", [
    ([500.0, 10.0, 1.0], "click (500, 10) lies outside the 160×120 image"),
    ([math.nan, 10.0, 1.0], "[nan, 10.0, 1.0] is not a number"),
    ([10.0, 10.0, 40.0], "click frame 40 lies outside"),
])
def test_one_bad_saved_click_drops_only_that_click(folder, tmp_path, bad, said):
    """Defect: one bad click in a view's saved [[annotation]] (outside the image or the
    frames, or NaN) dropped all that view's clicks (NaN: every view's whole annotation). Now
    only the bad click is dropped, and a warning names it and its table."""
    good = load_config(folder / "config.toml").annotations

    def add_bad(doc):
        doc["annotation"][0]["clicks"].insert(1, bad)

    session = AnnotationSession(_copy_config(folder, tmp_path / "config.toml", add_bad))
    assert session.state(0)["clicks"] == np.round(good[0].clicks, 2).tolist()
    assert session.state(1)["clicks"] == np.round(good[1].clicks, 2).tolist()
    assert session.state(0)["note"] == "from the config's saved annotation"
    warned = [w for w in session.warnings if "annotation[0].clicks" in w]
    assert len(warned) == 1 and said in warned[0] and "dropped" in warned[0], session.warnings
