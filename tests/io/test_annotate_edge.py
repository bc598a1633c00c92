"""`octojax annotate` without a browser, on edge cases: odd numbers and bodies sent to the
server, and saving when the config on disk changed or the write fails. Each must answer a
clear 4xx JSON error (never a 500) and leave the config as it was."""

import json
import math
import socket
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import tomlkit

from octojax.errors import InputError
from octojax.io.annotate import AnnotationServer, AnnotationSession
from octojax.io.config import load_config
from octojax.io.scene import write_scene
from octojax.synth import make_scene


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A tiny recording (4 frames of 160×120, two views) with its saved annotation."""
    scene = make_scene("swing", "easy", views=2, frames=4, size=(160, 120), seed=0)
    out = tmp_path_factory.mktemp("annotate_edge")
    write_scene(scene, out)
    return out


@pytest.fixture(scope="module")
def session(folder):
    return AnnotationSession(folder / "config.toml")


@pytest.fixture(scope="module")
def server(session):
    logged = []
    srv = AnnotationServer(session, log=logged.append).start()
    srv.logged = logged
    yield srv
    srv.stop()


@pytest.fixture
def config(session):
    """The session's config, put back as it was after the test."""
    text = session.path.read_text()
    yield session.path
    session.path.write_text(text)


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


HUGE = b"1" + b"0" * 400  # a JSON integer too large for a float


@pytest.mark.parametrize("path, body", [
    ("state", b'{"clicks": [[10, 20, ' + HUGE + b"]]}"),
    ("state", b'{"proximal_polygon": [[' + HUGE + b", 2], [3, 4], [5, 6]]}"),
    ("state", b'{"level": ' + HUGE + b"}"),
    ("toggle", b'{"x": ' + HUGE + b', "y": 20, "frame": 1}'),
    ("toggle", b'{"x": 10, "y": 20, "frame": 1e400}'),
    ("state", b"\x80not utf-8"),
    ("state", b"\xff\xfe\xfa"),
    ("state", b"[" * 100_000 + b"]" * 100_000),
])
def test_odd_numbers_and_bodies_answer_400(server, session, path, body):
    before = session.state(0)
    status, reply = _call(server, f"/api/view/0/{path}", body)
    assert status == 400, reply
    assert "internal error" not in reply["error"]
    assert session.state(0) == before


def test_a_huge_content_length_answers_413_at_once(server):
    port = server.httpd.server_address[1]
    with socket.create_connection(("127.0.0.1", port), timeout=5) as conn:
        conn.sendall(b"POST /api/view/0/state HTTP/1.1\r\nHost: 127.0.0.1:%d\r\n"
                     b"Content-Type: application/json\r\nContent-Length: 1000000000000\r\n\r\n"
                     b"{}" % port)
        reply = b""
        while b"}" not in reply:
            chunk = conn.recv(4096)
            if not chunk:
                break
            reply += chunk
    head, _, body = reply.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 413"), reply
    assert "too large" in json.loads(body)["error"]


def test_save_refuses_a_config_broken_or_removed_on_disk(session, config):
    text = config.read_text()
    config.write_text(text + "\n[oops\n")
    with pytest.raises(InputError, match="not saved: .*no longer valid TOML"):
        session.save()
    assert config.read_text() == text + "\n[oops\n"
    config.unlink()
    with pytest.raises(InputError, match="not saved: .*config.toml"):
        session.save()
    assert not config.exists()
    assert not list(config.parent.glob(".*tmp*"))


def test_save_refuses_when_the_recording_changed_on_disk(session, config):
    """Frames or segmentation changed meanwhile: the clicks and level meant something else."""
    doc = tomlkit.parse(config.read_text())
    doc["recording"]["frames"] = [0, 2]
    changed = tomlkit.dumps(doc)
    config.write_text(changed)
    with pytest.raises(InputError, match=r"not saved: .*\[recording\] or \[segmentation\]"):
        session.save()
    assert config.read_text() == changed


def test_save_keeps_other_edits_made_on_disk(session, config):
    doc = tomlkit.parse(config.read_text())
    doc["reconstruction"]["n_points"] = 80
    doc["reconstruction"]["n_points"].comment("edited while annotating")
    config.write_text("# a new comment\n" + tomlkit.dumps(doc))
    session.save()
    text = config.read_text()
    assert text.startswith("# a new comment") and "edited while annotating" in text
    assert load_config(config).reconstruction["n_points"] == 80


def test_a_write_failing_halfway_leaves_the_config_and_no_temporary_file(session, config,
                                                                         monkeypatch):
    before = config.read_bytes()
    write = Path.write_text

    def disk_full(self, data, *args, **kwargs):
        write(self, data[: len(data) // 2], *args, **kwargs)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", disk_full)
    with pytest.raises(InputError, match="not saved: .*No space left on device"):
        session.save()
    monkeypatch.undo()
    assert config.read_bytes() == before
    assert not list(config.parent.glob(".*tmp*"))


def test_two_tabs_at_once(server, session, config):
    """Edits, clicks and saves from several threads: each answers 200 or 400, and the saved
    config loads and holds the last state."""
    info = session.info()["views"]
    replies, errors = [], []

    def tab(v):
        try:
            a = info[v]["clickable"][0]
            for k in range(6):
                replies.append(_call(server, f"/api/view/{v}/toggle",
                                     json.dumps({"x": 30 + 10 * k, "y": 60, "frame": a})
                                     .encode())[0])
                replies.append(_call(server, f"/api/view/{v}/state",
                                     json.dumps({"level": 1 + k % 2}).encode())[0])
                replies.append(_call(server, "/api/save", b"{}")[0])
        except Exception as err:  # noqa: BLE001 (reported below)
            errors.append(err)

    threads = [threading.Thread(target=tab, args=(v % 2,)) for v in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and set(replies) <= {200, 400}, (errors, replies)
    session.save()
    saved = load_config(config)
    for v in range(2):
        assert saved.annotations[v].level == session.state(v)["level"]
        assert saved.annotations[v].clicks.tolist() == session.state(v)["clicks"]
    for v in range(2):
        session.propose(v)


def test_a_saved_level_above_the_pyramid_is_said(folder, tmp_path):
    """The pyramid changed (here: a level no pyramid of this scene reaches): the session
    uses the top level and says so, rather than quietly changing the saved level."""
    cfg = tmp_path / "config.toml"
    doc = tomlkit.parse((folder / "config.toml").read_text())
    doc["recording"]["videos"] = [str(folder / "cam0.avi"), str(folder / "cam1.avi")]
    doc["recording"]["calibration"] = str(folder / "calibration.toml")
    doc["annotation"][0]["level"] = 99
    cfg.write_text(tomlkit.dumps(doc))
    session = AnnotationSession(cfg)
    n = session.views[0].n_levels
    assert session.state(0)["level"] == n
    assert any("level 99" in w and f"{n}" in w for w in session.warnings), session.warnings


# defects noticed in review: saving through a symlinked config, a fractional frame sent to
# the toggle request, and one bad saved click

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
    assert not list(tmp_path.glob(".*tmp*"))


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
