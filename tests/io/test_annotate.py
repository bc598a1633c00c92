"""`octojax annotate`: the session (proposals, edits, bad input, saving) and, in a real headless
Chromium driven by Playwright, the page from the first look to `octojax track`."""

import json
import os
import shutil
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest
import tomlkit

from octojax.errors import InputError
from octojax.io.annotate import AnnotationServer, AnnotationSession
from octojax.io.config import load_config
from octojax.io.scene import write_scene
from octojax.synth import make_scene

HEADER = "# a comment the annotator must keep"


@pytest.fixture(scope="module")
def scene():
    """A swinging arm, 10 frames of 320×240 (the quickest scene to segment of those in
    experiments/eval_annotate.py, where the proposals alone track all 10 frames; on the reach
    of 20 frames and the curl they do not), rendered in float32 as `octojax synth` renders it
    (the suite runs in float64)."""
    import jax

    x64 = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", False)
    try:
        return make_scene("swing", "easy", views=2, frames=10, size=(320, 240), seed=0)
    finally:
        jax.config.update("jax_enable_x64", x64)


def _fresh_config(scene, folder):
    """The scene's recording as a user has it before annotating: no [[annotation]] tables."""
    files = write_scene(scene, folder)
    cfg = files["config"]
    doc = tomlkit.parse(cfg.read_text())
    doc.remove("annotation")
    doc["recording"]["fps"].comment("frames per second, kept by the annotator")
    cfg.write_text(HEADER + "\n" + tomlkit.dumps(doc))
    return cfg


def _session(cfg) -> AnnotationSession:
    """A session built as `octojax annotate` builds it: in float32 (the CLI's precision; SWA's
    segments on this scene change with the rounding)."""
    import jax

    x64 = jax.config.read("jax_enable_x64")
    jax.config.update("jax_enable_x64", False)
    try:
        return AnnotationSession(cfg)
    finally:
        jax.config.update("jax_enable_x64", x64)


@pytest.fixture(scope="module")
def session(scene, tmp_path_factory):
    return _session(_fresh_config(scene, tmp_path_factory.mktemp("annotate")))


def _inside(polygon, point) -> float:
    """Signed distance (px) of a point to a polygon, positive inside."""
    return cv2.pointPolygonTest(np.asarray(polygon, np.float32).reshape(-1, 1, 2),
                                (float(point[0]), float(point[1])), True)


def test_proposals_fill_every_view(session, scene):
    """A fresh config: each view starts from the automatic proposal — a level in range,
    clicks inside the true arm, the true base inside/near the proximal polygon in every frame
    and nearer it than the distal one, and the true tip nearer the distal polygon in most
    frames (the distal polygon surrounds the end of the SWA silhouette, which can miss a thin
    tip)."""
    assert session.warnings == []
    for v, view in enumerate(session.views):
        assert view.error is None
        st = session.state(v)
        assert 1 <= st["level"] <= view.n_levels
        assert st["chosen"] and st["note"].startswith("proposed")
        for x, y, f in st["clicks"]:
            assert scene.masks[v, int(f), int(round(y)), int(round(x))], (v, x, y, f)
        a, b = view.window
        prox, dist = st["proximal_polygon"], st["distal_polygon"]
        tip_side = []
        for f in range(a, b):
            base, tip = scene.backbone2d[v, f, 0], scene.backbone2d[v, f, -1]
            assert _inside(prox, base) > -6 and _inside(prox, base) > _inside(dist, base)
            tip_side.append(_inside(dist, tip) > _inside(prox, tip))
        assert np.mean(tip_side) > 0.5, (v, tip_side)


def test_bad_edits_are_refused_and_nothing_is_written(session):
    cfg = session.path
    before = cfg.read_bytes()
    state = session.state(0)
    n = session.views[0].n_levels
    with pytest.raises(InputError, match=f"level {n + 1} is out of range.*levels 1–{n}"):
        session.update(0, {"level": n + 1})
    with pytest.raises(InputError, match="level nan is out of range"):
        session.update(0, {"level": float("nan")})
    with pytest.raises(InputError, match="level must be a number.*got '2'"):
        session.update(0, {"level": "2"})
    with pytest.raises(InputError, match="outside the 320×240 image"):
        session.update(0, {"clicks": [[400.0, 10.0, 3]]})
    with pytest.raises(InputError, match=r"clicks must be a list of \[x, y, frame\]"):
        session.update(0, {"clicks": [[10.0, 10.0], [1, 2, 3]]})
    with pytest.raises(InputError, match="unknown field.*the fields are level"):
        session.update(0, {"levle": 3})
    T = session.views[0].video.shape[0]
    with pytest.raises(InputError, match=f"click frame {T - 0.3:g} lies outside"):
        session.update(0, {"clicks": [[10.0, 10.0, T - 0.3]]})  # frame T, once rounded
    a = session.views[0].start + session.views[0].clickable[0]
    for x, y in ((float("nan"), 10.0), (10.0, float("inf")), (1000.0, 10.0)):
        with pytest.raises(InputError, match="outside the 320×240 image"):
            session.toggle(0, x, y, a)
    assert session.state(0) == state  # unchanged
    session.update(0, {"distal_polygon": [[10.0, 10.0], [30.0, 12.0]]})
    with pytest.raises(InputError, match="distal \\(tip\\) polygon has 2 points; draw at least 3"):
        session.save()
    with pytest.raises(InputError, match="draw at least 3"):
        session.preview(0)
    assert cfg.read_bytes() == before and not list(cfg.parent.glob(".*tmp*"))
    session.propose(0)
    assert session.state(0)["distal_polygon"] == state["distal_polygon"]


def test_missing_video_shows_in_the_page_and_on_the_terminal(scene, tmp_path):
    cfg = _fresh_config(scene, tmp_path)
    (tmp_path / "cam1.avi").unlink()
    before = cfg.read_bytes()
    session = _session(cfg)
    assert session.views[0].error is None
    assert "cam1.avi: video not found" in session.views[1].error
    logged = []
    server = AnnotationServer(session, log=logged.append).start()
    try:
        info = json.loads(urllib.request.urlopen(f"{server.url}/api/session").read())
        assert "video not found" in info["views"][1]["error"]
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(_post(f"{server.url}/api/save"))
        assert err.value.code == 400
        assert "not saved: " in json.loads(err.value.read())["error"]
        assert any("video not found" in line for line in logged)
    finally:
        server.stop()
    assert cfg.read_bytes() == before


def _post(url, body=b"{}"):
    return urllib.request.Request(url, body, {"Content-Type": "application/json"},
                                  method="POST")


def _browser():
    """Playwright with Debian's Chromium; skipped here without them, failed in CI."""
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        sync_playwright = None
    if exe is None or sync_playwright is None:
        why = ("headless Chromium is not installed (`apt-get install chromium`)" if exe is None
               else "Playwright is not installed (`pip install playwright`)")
        if os.environ.get("OCTOJAX_REQUIRE_CHROMIUM"):
            pytest.fail(why)
        pytest.skip(why)
    return sync_playwright, exe


def _arm_segments(view, scene, v, level):
    """What the "user", who knows the truth, clicks at ``level`` (§3.1: the segments inside
    the arm): per frame of the window, the segments lying at least half inside the true
    silhouette, each as (frame, x, y) in the pyramid's pixels — its most interior pixel
    there — in the first frame it shows in."""
    a, b = view.window
    t, h, w = view.small.shape
    truth = np.stack([cv2.resize(m.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
                      for m in scene.masks[v, a:b]]) > 0.5
    lab = view.labels(level)
    share = np.bincount(lab.ravel(), truth.ravel()) / np.maximum(np.bincount(lab.ravel()), 1)
    seen, out = set(), []
    for f in range(t):
        for k in np.unique(lab[f][truth[f]]):
            if share[k] >= 0.5 and k not in seen:
                inside = cv2.distanceTransform((lab[f] == k).astype(np.uint8), cv2.DIST_L2, 3)
                y, x = np.unravel_index(np.argmax(inside), inside.shape)
                seen.add(k)
                out.append((a + f, int(x), int(y)))
    return out


def _best_level(view, scene, v):
    """The level the "user" picks: the finest at which the arm is a handful of segments (at
    most 8 per frame of the window lie at least half inside it)."""
    frames = view.window[1] - view.window[0]
    return next((s for s in range(1, view.n_levels + 1)
                 if len(_arm_segments(view, scene, v, s)) <= 8 * frames), view.n_levels)


def _wait_level(page, level):
    page.wait_for_function(f"document.getElementById('segments').dataset.level === '{level}'")


def _annotate_in_page(page, session, scene, v, url, logged):
    """One view as a user does it: the level, the arm's segments frame by frame, both
    polygons. View 0 also tries a level out of range first."""
    view = session.views[v]
    page.goto(f"{url}/view/{v}")
    page.wait_for_selector("body[data-ready='1']")
    assert page.locator("#level-number").input_value() == str(session.state(v)["level"])
    level = _best_level(view, scene, v)
    other = 1 if level != 1 else 2
    page.locator("#level").fill(str(other))  # the slider
    _wait_level(page, other)
    assert session.state(v)["level"] == other
    if v == 0:  # a level out of range in the number box: refused, said in the page and terminal
        page.locator("#level-number").fill(str(view.n_levels + 5))
        page.locator("#level-number").dispatch_event("change")
        page.wait_for_function("document.getElementById('status').className === 'error'")
        page.wait_for_function(f"document.getElementById('level-number').value === '{other}'")
        assert "out of range" in page.locator("#status").inner_text()
        assert any("out of range" in line for line in logged)
        assert session.state(v)["level"] == other
    page.locator("#level-number").fill(str(level))
    page.locator("#level-number").dispatch_event("change")
    _wait_level(page, level)
    assert session.state(v)["level"] == level
    # segments: click each of the arm's segments, in the first frame it shows in
    box = page.locator("#segments")
    w = view.small.shape[2]
    scale = box.evaluate("c => c.clientWidth") / w  # CSS px per pyramid pixel
    a = view.window[0]
    lab = view.labels(level)
    shown, n_clicks = None, 0
    for f, xs, ys in _arm_segments(view, scene, v, level):
        if lab[f - a, ys, xs] in session.state(v)["chosen"]:  # (a click left from before)
            continue
        if f != shown:
            page.locator("#frame").fill(str(f))
            page.wait_for_function(f"document.getElementById('segments').dataset.frame === '{f}'")
            shown = f
        before = len(session.state(v)["clicks"])
        box.click(position={"x": (xs + 0.5) * scale, "y": (ys + 0.5) * scale})
        page.wait_for_function("document.getElementById('level-info').textContent"
                               f".includes('· {before + 1} clicks')")
        assert lab[f - a, ys, xs] in session.state(v)["chosen"]
        n_clicks += 1
    # both polygons: the corners of the region the truth's base / tip sweeps
    for kind, corners in (("proximal", scene.annotations[v].proximal_polygon),
                          ("distal", scene.annotations[v].distal_polygon)):
        hull = cv2.convexHull(np.asarray(corners, np.float32))[:, 0]
        page.click(f"#draw-{kind}")
        canvas = page.locator("#composite")
        k = canvas.evaluate("c => c.clientWidth") / view.size[0]
        for cx, cy in hull:
            canvas.click(position={"x": float(cx) * k, "y": float(cy) * k})
        changes = page.evaluate("Number(document.body.dataset.changes || 0)")
        page.click("#finish")
        page.wait_for_function(f"Number(document.body.dataset.changes || 0) > {changes}")
        drawn = np.asarray(session.state(v)[f"{kind}_polygon"])
        assert len(drawn) == len(hull) and np.abs(drawn - hull).max() < 1.5
    # the live preview of what is now chosen
    page.wait_for_function("document.getElementById('preview-status').textContent"
                           " === 'preview up to date'", timeout=240_000)
    assert page.locator("#preview").evaluate("i => i.naturalWidth") == 3 * view.size[0]
    return level, n_clicks


def test_page_end_to_end_then_track(scene, session):
    """In headless Chromium, in each view's page: change the level, click segments, draw both
    polygons; save; the config then holds what was done and keeps its comments, and
    `octojax track` tracks the recording from it. (The module's session, on its fresh config:
    the tests before leave both as they were.)"""
    from octojax.cli import main

    sync_playwright, exe = _browser()
    cfg = session.path
    logged = []
    server = AnnotationServer(session, log=logged.append).start()
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1400, "height": 1000})
            page.set_default_timeout(120_000)  # the first preview compiles the backbone stage
            page_errors = []
            page.on("pageerror", lambda err: page_errors.append(str(err)))
            page.on("console", lambda m: m.type == "error" and "status of 400" not in m.text
                    and page_errors.append(m.text))
            done = [_annotate_in_page(page, session, scene, v, server.url, logged)
                    for v in range(2)]
            assert all(n >= 1 for _, n in done), done
            page.click("#save")
            page.wait_for_function("document.getElementById('status').className === 'ok'")
            assert "saved the annotations of 2 views" in page.locator("#status").inner_text()
            browser.close()
        assert page_errors == []
    finally:
        server.stop()
    text = cfg.read_text()
    assert text.startswith(HEADER) and "frames per second, kept by the annotator" in text
    config = load_config(cfg)
    for v, note in enumerate(config.annotations):
        final = session.state(v)
        assert note.level == final["level"] == done[v][0]
        np.testing.assert_allclose(note.clicks, final["clicks"])
        np.testing.assert_allclose(note.proximal_polygon, final["proximal_polygon"])
        np.testing.assert_allclose(note.distal_polygon, final["distal_polygon"])
    out = cfg.parent / "result"
    assert main(["track", str(cfg), "--out", str(out), "--no-report"]) == 0
    run = json.loads((out / "run.json").read_text())
    assert run["valid_frames"] >= 0.8 * run["n_frames"], run["frames"]


def test_cli_serves_on_loopback_and_saves_polygons_for_masks(scene, tmp_path):
    """`octojax annotate CONFIG --no-browser` with silhouettes from another tool: prints the
    page's loopback address, serves it, proposes the polygons from the masks, saves them
    into the config (no level or clicks: there is no pyramid), and stops on Ctrl-C."""
    import re
    import signal
    import subprocess
    import sys
    import time

    from octojax.io import write_npz

    cfg = _fresh_config(scene, tmp_path)
    doc = tomlkit.parse(cfg.read_text())
    seg = tomlkit.table()
    seg.add("masks", [write_npz(tmp_path / f"masks_cam{v}.npz", masks=scene.masks[v]).name
                      for v in range(2)])
    doc.add("segmentation", seg)
    cfg.write_text(tomlkit.dumps(doc))
    proc = subprocess.Popen([sys.executable, "-m", "octojax.cli", "annotate", str(cfg),
                             "--no-browser"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            found = re.search(r"(http://127\.0\.0\.1:\d+)/view/1", line)
            if found:
                break
        assert found, "".join(lines)
        url = found.group(1)
        page = urllib.request.urlopen(f"{url}/view/1").read().decode()
        assert "<canvas id=\"composite\">" in page
        info = json.loads(urllib.request.urlopen(f"{url}/api/session").read())
        assert [v["segmentation"] for v in info["views"]] == ["masks", "masks"]
        state = json.loads(urllib.request.urlopen(f"{url}/api/view/1/state").read())
        assert state["level"] is None and len(state["proximal_polygon"]) >= 3
        with pytest.raises(urllib.error.HTTPError) as err:  # not JSON: as a form from a site
            urllib.request.urlopen(urllib.request.Request(f"{url}/api/save", b"x=1",
                                                          method="POST"))
        assert err.value.code == 415
        saved = json.loads(urllib.request.urlopen(_post(f"{url}/api/save")).read())
        assert saved["ok"]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rest, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # not left running after a failed test; the
            proc.send_signal(signal.SIGUSR1)  # CLI prints every thread's stack: where it hung
            time.sleep(2)
            proc.kill()
            rest, _ = proc.communicate()
            pytest.fail(f"`octojax annotate` did not stop within 60 s of Ctrl-C:\n{rest}")
    assert proc.returncode == 0 and "the config holds the saved annotations" in rest, rest
    config = load_config(cfg)
    assert config.masks is not None
    for v, note in enumerate(config.annotations):
        assert note.level == "auto" and len(note.clicks) == 0
        base = scene.backbone2d[v, :, 0]
        assert np.mean([_inside(note.proximal_polygon, p) > 0 for p in base]) >= 0.9
