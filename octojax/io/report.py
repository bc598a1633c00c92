"""Pictures and the report of a result folder (``octojax report DIR``; ``octojax track`` and
``octojax demo`` write them by default).

Files added to ``DIR``::

    pyramid_<camera>.png   when SWA made the silhouettes: the level used and its neighbours
    segments_<camera>.csv  (``octojax segment``) the segments of that level: statistics, box
    overlay_<camera>.mp4   each view: frame, silhouette outline, 2D backbone base (blue) → tip
                           (red), invalid points as red crosses, a failed frame's reasons
    overlay_all.mp4        the views side by side
    backbone3d.png         the 3D backbones of all frames in one plot, colour = time (Fig. 10)
    backbone3d_turn.gif    the same plot turning round
    kinematics.npz         arc length, curvature, torsion, bend point, speeds, length
                           (:func:`octojax.analysis.kinematics`)
    kinematics.png         curvature and torsion heat maps over (s, t), bend point, tip speed,
                           arm length
    quality.png            per-frame reprojection error and valid points
    report.html            one self-contained page with all of it (images embedded)
"""

from __future__ import annotations

import base64
import html
import json
import logging
from contextlib import ExitStack
from pathlib import Path
from urllib.parse import quote

import numpy as np

from octojax.errors import InputError
from octojax.io.arrays import read_npz, write_npz
from octojax.io.results import read_result, read_run

log = logging.getLogger(__name__)


def _noop(stage: str, done: int, total: int) -> None:
    pass


def _reasons(run: dict, T: int) -> list[list[str]]:
    frames = run.get("frames", [])
    return [frames[t].get("reasons", []) if t < len(frames) else [] for t in range(T)]


def _backgrounds(run: dict, res: dict, wanted: list[int], notes: list[str]) -> list:
    """Per view, an iterator of the images (H, W) to draw the frames at positions ``wanted``
    on: the recording's frames, re-read one at a time (a long recording never sits in memory)
    from the videos the config names, at the result's frame indices; where they cannot be
    read, the silhouettes stand in (and ``notes`` says so)."""
    import cv2

    from octojax.io.video import iter_frames

    paths = run.get("config", {}).get("videos") or []
    masks = res["masks"]
    V, _, H, W = masks.shape
    frames = [int(res["frame"][t]) for t in wanted]

    def fallback(err) -> None:
        log.warning("report: drawing on the silhouettes, not the video frames (%s)", err)
        notes.append(f"video frames not available ({err})")

    def view(v: int):
        done = 0
        if len(paths) != V:
            if v == 0:
                fallback(f"run.json names {len(paths)} videos for {V} views")
        else:
            try:
                for img in iter_frames(paths[v], frames):
                    if img.shape != (H, W):
                        raise InputError(f"{paths[v]}: frames of {img.shape[1]}×{img.shape[0]},"
                                         f" the result's {W}×{H}")
                    yield img
                    done += 1
                return
            except (InputError, OSError, ValueError, IndexError, cv2.error) as err:
                fallback(err)
        for t in wanted[done:]:
            yield masks[v, t].astype(np.float32) * 0.35

    return [view(v) for v in range(V)]


def _plain_text(name: str) -> str:
    """A camera name for matplotlib text: its ``$`` escaped, since two of them start maths
    text (``a$^$`` raised, ``$x$`` drew an italic x)."""
    return name.replace("$", r"\$")


#: what :func:`write_report` writes into a result folder (globs)
REPORT_FILES = ("report.html", "overlay_*.mp4", "backbone3d.png", "backbone3d_turn.gif",
                "kinematics.npz", "kinematics.png", "quality.png")


def report_files(out_dir: str | Path) -> list[Path]:
    """The files of a report in ``out_dir`` (:data:`REPORT_FILES`), e.g. an earlier run's."""
    return sorted({p for pattern in REPORT_FILES for p in Path(out_dir).glob(pattern)
                   if p.is_file()})


def write_pyramid_pictures(segmentations, names, out_dir: str | Path) -> list[Path]:
    """``pyramid_<camera>.png`` per view (:func:`octojax.viz.pyramid_figure`): the SWA level
    used and its neighbours (rows) for the first, middle and last frame of the first window
    (columns), the clicks as white rings. Returns the paths."""
    import cv2

    from octojax.viz import pyramid_figure

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, seg in zip(names, segmentations, strict=True):
        pyr = seg.pyramid
        lv = seg.levels[seg.first]
        levels = [s for s in (lv - 1, lv, lv + 1) if 1 <= s <= pyr.n_levels]
        T = pyr.shape[0]
        img = pyramid_figure(pyr, levels, sorted({0, T // 2, T - 1}), clicks=seg.clicks)
        path = out / f"pyramid_{name}.png"
        if not cv2.imwrite(str(path), img):
            raise InputError(f"{path}: could not write the picture; is the folder writable?")
        written.append(path)
    return written


SEGMENT_COLUMNS = ("segment", "chosen", "volume", "gamma", "intensity", "intensity_std", "x",
                   "y", "frame", "spread_x", "spread_y", "spread_t", "vx", "vy", "x_min",
                   "y_min", "frame_min", "x_max", "y_max", "frame_max")


def _cell(value: float, fmt: str) -> str:
    """A CSV cell: the number, or empty when it is not defined (NaN)."""
    return "" if np.isnan(value) else format(value, fmt)


def write_segment_tables(segmentations, names, out_dir: str | Path,
                         first_frame: int = 0) -> list[Path]:
    """``segments_<camera>.csv`` per view: one row per segment of the level used in the first
    window segmented (the one ``pyramid_<camera>.png`` shows; :func:`octojax.segment.segments`)
    — whether the silhouette holds it (``chosen``: it holds a click), its volume (voxels of
    the pyramid), saliency Γ and, over its voxels (empty when it has none), the mean and
    standard deviation of the intensity, centroid and spread (standard deviation) in video
    pixels and frames, velocity (video pixels per frame; empty for a segment in one frame)
    and bounding box (its first and last pixel and frame). Frames are the video's: the
    segmented clip's first is ``first_frame`` (the recording's start). Returns the paths."""
    import csv

    from octojax.segment import clicked_segments, segments

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, seg in zip(names, segmentations, strict=True):
        pyr = seg.pyramid
        (h, w), (H, W) = pyr.shape[1:], seg.masks.shape[1:]
        sx, sy = (w - 1) / max(W - 1, 1), (h - 1) / max(H - 1, 1)
        start = first_frame + seg.windows[seg.first][0]
        table = segments(pyr, seg.levels[seg.first])
        chosen = np.zeros(len(table.volume), bool)
        chosen[clicked_segments(table.labels, seg.clicks)] = True
        to_video = np.array([1 / sx, 1 / sy, 1.0])
        centroid = table.centroid * to_video + [0, 0, start]
        box = table.box.astype(float) - [0, 0, 0, 1, 1, 1]  # the last voxels, not stops
        box[:, [0, 3]] /= sx
        box[:, [1, 4]] /= sy
        box[:, [2, 5]] += start
        path = out / f"segments_{name}.csv"
        with path.open("w", newline="", encoding="utf-8") as fh:
            wr = csv.writer(fh)
            wr.writerow(SEGMENT_COLUMNS)
            for k in range(len(table.volume)):
                wr.writerow([k, int(chosen[k]), _cell(table.volume[k], ".1f"),
                             _cell(table.gamma[k], ".4g"), _cell(table.intensity[k], ".4f"),
                             _cell(table.intensity_std[k], ".4f"),
                             *(_cell(v, ".2f") for v in centroid[k]),
                             *(_cell(v, ".2f") for v in table.spread[k] * to_video),
                             *(_cell(v, ".3f") for v in table.velocity[k] * to_video[:2]),
                             *(_cell(v, ".1f") if table.box[k, 0] >= 0 else ""
                               for v in box[k])])
        written.append(path)
    return written


def _png_uri(data: bytes, mime: str = "image/png") -> str:
    return f"data:{mime};base64," + base64.b64encode(data).decode("ascii")


def _bgr_png(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise InputError("could not encode a picture as PNG")
    return buf.tobytes()


def _write_gif(path: Path, frames: list[np.ndarray], fps: float = 12.0) -> Path:
    from PIL import Image

    images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
              for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                   duration=int(round(1000 / fps)), optimize=True)
    return path


def _table(rows: list[tuple], header: tuple) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _figure_html(uri: str, alt: str, caption: str = "") -> str:
    cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{uri}" alt="{html.escape(alt)}">{cap}</figure>'


def _inputs_html(run: dict) -> str:
    cfg = run.get("config", {})
    rows = [("videos", ", ".join(cfg.get("videos", []) or ["?"])),
            ("calibration", cfg.get("calibration", "?")),
            ("cameras", ", ".join(run.get("cameras", []))),
            ("frames", cfg.get("frames") or "all"),
            ("fps", cfg.get("fps") or "from the videos"),
            ("silhouettes", "masks: " + ", ".join(cfg["masks"]) if cfg.get("masks")
             else "SWA segmentation from the annotation clicks")]
    for stage in ("segmentation", "skeleton", "backbone", "reconstruction"):
        if cfg.get(stage):
            rows.append((f"[{stage}]", ", ".join(f"{k} = {v}" for k, v in cfg[stage].items())))
    if "temporal" in cfg:
        rows.append(("temporal", cfg["temporal"]))
    for v, note in enumerate(cfg.get("annotations", [])):
        rows.append((f"annotation {v}", f"level {note.get('level')}, "
                     f"{len(note.get('clicks', []))} clicks, proximal polygon "
                     f"{len(note.get('proximal_polygon', []))} vertices, distal polygon "
                     f"{len(note.get('distal_polygon', []))} vertices"))
    versions = run.get("versions", {})
    rows.append(("versions", ", ".join(f"{k} {v}" for k, v in versions.items())))
    return _table(rows, ("input", "value"))


def _accuracy_html(report: dict, names) -> str:
    from octojax.metrics import accuracy_tables

    rows3d, rows2d = accuracy_tables(report, names)
    out = _table(rows3d, ("3D error", "world units", "% of arm length"))
    out += (f"<p>valid frames {100 * report['valid_frames']:.1f} %, valid points "
            f"{100 * report['valid_points']:.1f} % over {report['frames']} frames</p>")
    if rows2d:
        out += _table(rows2d, ("view", "2D median (px)", "2D p95 (px)", "silhouette IoU"))
    return out


def _frames_html(res: dict, reasons: list[list[str]]) -> str:
    err = np.where(res["valid3d"], res["reprojection_error"], np.nan)
    rows = []
    for t in range(len(res["frame"])):
        e = err[t][np.isfinite(err[t])]
        rows.append((int(res["frame"][t]), f"{res['time'][t]:.3f}",
                     "yes" if res["valid3d"][t].any() else "NO",
                     f"{100 * res['valid3d'][t].mean():.0f}",
                     f"{np.median(e):.2f}" if e.size else "-", "; ".join(reasons[t]) or "-"))
    return _table(rows, ("frame", "time (s)", "3D backbone", "valid points %",
                         "median reprojection error (px)", "flags"))


def _timings_html(timings: dict) -> str:
    if not timings.get("wall_s"):
        return "<p>no timings recorded</p>"
    rows = [(k, f"{timings['wall_s'][k]:.2f}", f"{timings.get('compile_s', {}).get(k, 0.0):.2f}",
             f"{timings.get('warm_s', {}).get(k, 0.0):.2f}") for k in timings["wall_s"]]
    return _table(rows, ("stage", "wall (s)", "compiling (s)", "warm (s)"))


_CSS = """
body { font-family: system-ui, sans-serif; max-width: 1100px; margin: 2em auto; color: #222;
       padding: 0 1em; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
td, th { border: 1px solid #ccc; padding: .25em .6em; text-align: left; vertical-align: top; }
th { background: #f3f3f3; }
figure { margin: 1em 0; } img { max-width: 100%; } figcaption { color: #555; font-size: .9em; }
.summary { font-size: 1.1em; } .warn { color: #b00; }
"""


def write_report(result_dir: str | Path, *, truth: str | Path | None = None,
                 overlays: bool = True, turn_frames: int = 36, sheet_frames: int = 3,
                 progress=None) -> dict[str, Path]:
    """Pictures, kinematics and ``report.html`` of a result folder (module docstring).

    ``truth``: a ground truth .npz (as ``octojax synth`` writes) for the accuracy table,
    checked before anything is written; by default ``evaluation.json`` in the folder is used
    when present. ``overlays=False`` skips the
    videos; ``turn_frames`` views make the turning GIF; ``sheet_frames`` frames per view are
    shown in the page. ``progress(stage, done, total)`` is told about each step.
    Returns {name: path written}.
    """
    from octojax import viz
    from octojax.analysis import kinematics
    from octojax.io.video import colour_video_writer
    from octojax.metrics import evaluate

    progress = _noop if progress is None else progress
    out = Path(result_dir)
    res = read_result(out)
    run = read_run(out)
    V, T = res["points2d"].shape[:2]
    names = tuple(run.get("cameras") or (f"view{v}" for v in range(V)))
    truth_arrays = read_npz(truth, required=("backbone3d",)) if truth is not None else None
    if truth_arrays is not None:  # checked before anything is written, as `evaluate` does
        try:
            accuracy = evaluate(res, truth_arrays)
        except ValueError as e:
            raise InputError(f"{truth}: {e}") from None
    elif (out / "evaluation.json").is_file():
        accuracy = json.loads((out / "evaluation.json").read_text(encoding="utf-8"))
    else:
        accuracy = None
    reasons = _reasons(run, T)
    fps = float(1.0 / np.median(np.diff(res["time"]))) if T > 1 else 1.0
    steps = iter(range(5))

    def step():
        progress("report", next(steps), 5)

    files: dict[str, Path] = {}
    step()  # overlays
    sheet = sorted({int(round(x)) for x in np.linspace(0, T - 1, min(sheet_frames, T))})
    notes: list[str] = []
    backgrounds = _backgrounds(run, res, list(range(T)) if overlays else sheet, notes)
    view_reasons = [[[r for r in rs if r.startswith(f"{name}:") or r.startswith("3d:")]
                     for rs in reasons] for name in names]

    def overlay(v: int, t: int) -> np.ndarray:
        return viz.overlay_frame(next(backgrounds[v]), res["masks"][v, t],
                                 res["points2d"][v, t], res["valid2d"][v, t],
                                 f"{names[v]}  frame {res['frame'][t]}",
                                 "; ".join(view_reasons[v][t]))

    shown = {}  # the sheet's overlays, (v, t) → image
    if overlays:  # frame by frame: a long recording's overlays never sit in memory
        paths = [out / f"overlay_{name}.mp4" for name in names] + [out / "overlay_all.mp4"]
        with ExitStack() as stack:
            writers = [stack.enter_context(colour_video_writer(p, fps)) for p in paths]
            for t in range(T):
                views = [overlay(v, t) for v in range(V)]
                for write, frame in zip(writers[:-1], views, strict=True):
                    write(frame)
                writers[-1](viz.side_by_side([f[None] for f in views])[0])
                if t in sheet:
                    shown |= {(v, t): views[v] for v in range(V)}
        files |= {p.stem: p for p in paths}
    else:
        shown = {(v, t): overlay(v, t) for t in sheet for v in range(V)}
    video_note = notes[0] if notes else ""

    step()
    truth3d = truth_arrays["backbone3d"][res["frame"]] if truth_arrays is not None else None
    fig3d = viz.backbones_3d(res["points3d"], res["time"], truth=truth3d)
    png3d = viz.figure_png(fig3d)
    files["backbone3d_png"] = out / "backbone3d.png"
    files["backbone3d_png"].write_bytes(png3d)

    step()
    files["backbone3d_turn"] = _write_gif(out / "backbone3d_turn.gif",
                                          viz.turning_frames(res["points3d"], res["time"],
                                                             turn_frames))

    step()
    kin = kinematics(res["points3d"], res["time"], res["valid3d"])
    kin_arrays = {k: np.asarray(getattr(kin, k)) for k in
                  ("s", "length", "curvature", "torsion", "bend_s", "bend_speed", "tip_speed")}
    files["kinematics"] = write_npz(out / "kinematics.npz", time=res["time"],
                                    frame=res["frame"], **kin_arrays)
    kin_png = viz.figure_png(viz.kinematics_figure(kin, res["time"]))
    files["kinematics_png"] = out / "kinematics.png"
    files["kinematics_png"].write_bytes(kin_png)
    quality_png = viz.figure_png(viz.quality_figure(res["time"], res["reprojection_error"],
                                                    res["valid3d"], res["valid2d"],
                                                    tuple(map(_plain_text, names))))
    files["quality_png"] = out / "quality.png"
    files["quality_png"].write_bytes(quality_png)

    step()
    sheet_img = np.concatenate([np.concatenate([shown[v, t] for t in sheet], axis=1)
                                for v in range(V)], axis=0)
    shrink = min(1.0, 1100 / sheet_img.shape[1])  # the page's width
    if shrink < 1.0:
        import cv2

        sheet_img = cv2.resize(sheet_img, None, fx=shrink, fy=shrink,
                               interpolation=cv2.INTER_AREA)
    pyramids = sorted(out.glob("pyramid_*.png"))
    valid = int(np.any(res["valid3d"], axis=1).sum())
    title = html.escape(Path(run.get("config", {}).get("source") or out.resolve()).name)
    length = kin_arrays["length"]
    peak_tip = kin_arrays["tip_speed"]
    parts = [
        f"<h1>octojax report: {title}</h1>",
        f'<p class="summary">3D backbones in <b>{valid} of {T}</b> frames; {V} views '
        f"({html.escape(', '.join(names))}); {res['points3d'].shape[1]} points per curve; "
        f"{T / fps:.2f} s at {fps:.3g} frames/s.</p>",
        f'<p class="warn">{html.escape(video_note)}</p>' if video_note else "",
        "<h2>Inputs</h2>", _inputs_html(run),
        "<h2>Segmentation</h2>",
        "".join(_figure_html(_png_uri(p.read_bytes()), p.stem,
                             f"{p.stem}: SWA pyramid levels (rows) for a few frames (columns)")
                for p in pyramids)
        or "<p>Silhouettes given by another tool (the config's [segmentation] masks); no SWA "
           "pyramid for this run.</p>",
        "<h2>Silhouettes and 2D backbones</h2>",
        _figure_html(_png_uri(_bgr_png(sheet_img)), "silhouettes and backbones",
                     f"frames {', '.join(str(int(res['frame'][t])) for t in sheet)} (columns) "
                     f"of each view (rows): silhouette outline in green, backbone from base "
                     "(blue) to tip (red), invalid points as red crosses"),
        "<h2>3D backbones</h2>",
        _figure_html(_png_uri(png3d), "3D backbones",
                     "every frame's 3D backbone, colour = time, base marked in black"
                     + ("; the truth in grey" if truth3d is not None else "")),
        _figure_html(_png_uri((out / "backbone3d_turn.gif").read_bytes(), "image/gif"),
                     "3D backbones turning", "the same, turning round"),
        "<h2>Kinematics</h2>",
        _figure_html(_png_uri(kin_png), "kinematics",
                     "curvature and torsion along the arm over time (heat maps; the bend point "
                     "in cyan), bend point position and speed, tip speed, arm length; numbers "
                     "in kinematics.npz"),
        _table([("arm length (min / median / max)",
                 " / ".join(f"{x:.1f}" for x in np.nanpercentile(length, [0, 50, 100]))
                 if np.isfinite(length).any() else "-"),
                ("peak tip speed", f"{np.nanmax(peak_tip):.1f} per s"
                 if np.isfinite(peak_tip).any() else "-")], ("figure", "value (world units)")),
        "<h2>Quality per frame</h2>",
        _figure_html(_png_uri(quality_png), "quality per frame"),
        _frames_html(res, reasons),
    ]
    if accuracy is not None:
        parts += ["<h2>Accuracy against the ground truth</h2>", _accuracy_html(accuracy, names)]
    parts += ["<h2>Timings</h2>", _timings_html(run.get("timings", {})),
              "<h2>Files</h2><ul>"
              + "".join(f'<li><a href="{html.escape(quote(p.name))}">{html.escape(p.name)}</a>'
                        "</li>" for p in sorted(out.iterdir())
                        if p.is_file() and p.name != "report.html")
              + '<li><a href="report.html">report.html</a></li></ul>']
    page = ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>octojax report: {title}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(parts) + "\n</body></html>\n")
    files["report"] = out / "report.html"
    files["report"].write_text(page, encoding="utf-8")
    progress("report", 5, 5)
    return files
