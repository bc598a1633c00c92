"""The ``octojax`` command line.

``octojax demo``                      render a synthetic recording, track it, print its accuracy
``octojax segment CONFIG --out DIR``  SWA silhouettes of a config's videos + pyramid pictures
``octojax track CONFIG --out DIR``    3D backbones of a recording described by a TOML config
``octojax report DIR``                overlays, 3D figure, kinematics and report.html of a result
``octojax export DIR --nwb F --movement F``  a result as NWB (ndx-pose) / movement (netCDF)
``octojax batch DATASET --out DIR``   ``track`` on every recording of a folder or manifest CSV
``octojax refine CONFIG --out DIR``   refine a config's calibration from its tracked backbones
``octojax evaluate DIR --truth FILE`` accuracy of a result against a ground truth (.npz)
``octojax synth OUTDIR``              render a synthetic recording with ground truth
``octojax calibrate checkerboard``    a rig from checkerboard images (one image list per camera)
``octojax calibrate object``          cameras from a calibration object's 3D points and 2D marks
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from octojax.errors import InputError

log = logging.getLogger("octojax")
# calibrate object warns when a standard error of fx, fy, cx or cy exceeds this share of the focal
# length (5 %: a focal length off by that scales every depth by as much)
UNCERTAIN_INTRINSICS = 0.05


def _setup(verbose: bool, x64: bool) -> None:
    import jax

    # Calibration works in pixels and millimetres: float64 keeps the DLT and LM well conditioned.
    # Rendering and tracking are fine (and twice as fast) in float32.
    jax.config.update("jax_enable_x64", x64)
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(message)s")
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "no TPU" chatter
    from octojax.io.jax_cache import enable_compilation_cache

    enable_compilation_cache()  # later runs of the same sizes skip most compiling


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--board must look like 9x6 (inner corners per row x per column); got {text!r}"
        ) from None
    return cols, rows


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        w = h = 0
    if not (w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"must be WIDTHxHEIGHT positive integers, e.g. "
                                         f"640x480; got {text!r}")
    return w, h


def _port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        port = -1
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"must be a port number, 0-65535 (0: a free one); "
                                         f"got {text!r}")
    return port


def _print_table(rows: list[tuple], header: tuple) -> None:
    cells = [tuple(str(c) for c in r) for r in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for k, r in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
        if k == 0:
            print("  ".join("-" * w for w in widths))


class _Progress:
    """Per-stage progress on stderr: ``[2D backbones] 1/2``."""

    def __init__(self):
        self.t0, self.stage = None, None

    def __call__(self, stage: str, done: int, total: int) -> None:
        import time

        if done == 0 or stage != self.stage:
            self.t0, self.stage = time.perf_counter(), stage
        bar = "#" * int(20 * done / max(total, 1))
        end = "\n" if done >= total else ""
        took = f" {time.perf_counter() - self.t0:.1f} s" if done >= total else ""
        print(f"\r[{stage}] {bar:<20} {done}/{total}{took}", end=end, file=sys.stderr,
              flush=True)


def _print_evaluation(report: dict, names, units: str | None = "mm") -> None:
    from octojax.metrics import accuracy_tables

    rows3d, rows2d = accuracy_tables(report, names)
    unit = units or "world units"
    print(f"\n3D backbone accuracy over {report['frames']} frames (world units = "
          f"{units or 'unknown: the calibration does not say'}):")
    _print_table(rows3d, ("error", unit, "% of arm length"))
    print(f"\nvalid frames {100 * report['valid_frames']:.1f} %, valid points "
          f"{100 * report['valid_points']:.1f} %")
    if rows2d:
        print()
        _print_table(rows2d, ("view", "2D median (px)", "2D p95 (px)", "silhouette IoU"))


def _print_timings(timings: dict) -> None:
    rows = [(k, f"{timings['wall_s'][k]:.2f}", f"{timings['compile_s'].get(k, 0.0):.2f}",
             f"{timings['warm_s'][k]:.2f}") for k in timings["wall_s"]]
    print()
    _print_table(rows, ("stage", "wall (s)", "compiling (s)", "warm (s)"))


def cmd_demo(args) -> int:
    from octojax.demo import run_demo
    from octojax.io.results import check_output_folder

    check_output_folder(args.out)  # before the rendering, not after it
    log.info("demo: rendering a synthetic %s (%s) recording, 2 views x %d frames, seed %d",
             args.preset, args.difficulty, args.frames, args.seed)
    report = run_demo(args.out, args.preset, args.difficulty, args.seed, args.frames,
                      progress=_Progress())
    print("silhouettes: the renderer's masks (SWA is not accurate enough on rendered arms yet)")
    _print_evaluation(report, ("cam0", "cam1"))
    _print_timings(report["timings"])
    print("\nwrote:\n  " + "\n  ".join(report["files"]))
    return 0


def cmd_track(args) -> int:
    from octojax.pipeline import track_config

    result, files = track_config(args.config, args.out, _Progress(), report=args.report)
    n = len(result.frame)
    print(f"3D backbones in {int(result.valid_frames.sum())}/{n} frames")
    bad = [(int(result.frame[t]), "; ".join(result.reasons[t])) for t in range(n)
           if not result.valid_frames[t]]
    for frame, why in bad[:10]:
        print(f"  frame {frame}: {why}")
    if len(bad) > 10:
        print(f"  … {len(bad) - 10} more in run.json")
    _print_timings(result.timings)
    print("\nwrote:\n  " + "\n  ".join(str(p) for p in files.values()))
    return 0


def cmd_annotate(args) -> int:
    import faulthandler
    import signal
    import webbrowser

    from octojax.io.annotate import AnnotationServer, AnnotationSession

    if args.port:  # a port in use stops here, not after the pyramids
        import socket

        with socket.socket() as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
            try:
                probe.bind(("127.0.0.1", args.port))
            except OSError as e:
                raise InputError(f"--port {args.port}: cannot serve on 127.0.0.1:{args.port} "
                                 f"({e.strerror}); choose another port, or leave --port out "
                                 "for a free one.") from None
    print(f"octojax annotate: reading {args.config} and building each view's SWA pyramid …")
    session = AnnotationSession(args.config, progress=_Progress())
    for text in session.warnings:
        print(f"octojax annotate: warning: {text}", file=sys.stderr)
    for view in session.views:
        if view.error is not None:
            print(f"octojax annotate: error: {view.error}", file=sys.stderr)
    server = AnnotationServer(session, port=args.port)
    if hasattr(signal, "SIGUSR1"):  # `kill -USR1 PID` prints every thread's stack: a stuck stop
        faulthandler.register(signal.SIGUSR1, all_threads=True)
    print(f"octojax annotate: serving {args.config} on {server.url} (this machine only); "
          "Ctrl-C stops")
    for view, url in zip(session.views, server.view_urls(), strict=True):
        print(f"  {view.name}: {url}", flush=True)
    if args.browser:
        webbrowser.open(server.view_urls()[0])
    _serve_until_stopped(server)
    print("octojax annotate: stopped; " + ("the config holds the saved annotations" if
                                            server.saved.is_set() else "nothing was saved"),
          flush=True)
    return 0


def _serve_until_stopped(server) -> None:
    """Serve until Ctrl-C (SIGINT) or SIGTERM. The server runs in a thread; the main thread
    waits on a pipe the signal writes into (``signal.set_wakeup_fd``) from whichever thread
    the kernel hands it to, so the stop never depends on KeyboardInterrupt reaching the main
    thread's select loop (a stop once hung there under load)."""
    import select
    import signal
    import socket

    wake, wake_in = socket.socketpair()
    wake_in.setblocking(False)
    stops = (signal.SIGINT, signal.SIGTERM)
    before = {sig: signal.signal(sig, lambda *_: None) for sig in stops}
    previous = signal.set_wakeup_fd(wake_in.fileno(), warn_on_full_buffer=False)
    server.start()
    try:
        select.select([wake], [], [])
    finally:
        server.stop()
        signal.set_wakeup_fd(previous)
        for sig, handler in before.items():
            signal.signal(sig, handler)
        wake.close()
        wake_in.close()


def cmd_report(args) -> int:
    from octojax.io.report import write_report

    files = write_report(args.dir, truth=args.truth, overlays=args.overlays,
                         progress=_Progress())
    print("wrote:\n  " + "\n  ".join(str(p) for p in files.values()))
    return 0


def cmd_export(args) -> int:
    import datetime

    from octojax.io.results import check_output_files

    files = check_output_files({"--nwb": args.nwb, "--movement": args.movement,
                                "--movement-views": args.movement_views})
    if not files:
        raise InputError("say what to write: --nwb FILE.nwb, --movement FILE.nc and/or "
                         "--movement-views FILE.nc")
    start = None
    if args.session_start is not None:
        try:
            start = datetime.datetime.fromisoformat(args.session_start)
        except ValueError:
            raise InputError(f"--session-start must be an ISO date and time such as "
                             f"2024-05-01T12:00:00+00:00; got {args.session_start!r}") from None
    from octojax.io import movement, nwb

    # every package a requested file needs, before any file is written
    if args.nwb is not None:
        nwb.require_modules()
    if args.movement is not None or args.movement_views is not None:
        movement.require_modules()
    written = []
    if args.nwb is not None:
        written.append(nwb.write_nwb(args.dir, args.nwb, rig=args.calibration,
                                     session_start_time=start, world_unit=args.units))
    if args.movement is not None or args.movement_views is not None:
        written += movement.write_movement(args.dir, args.movement,
                                           views_path=args.movement_views,
                                           world_unit=args.units).values()
    print("wrote:\n  " + "\n  ".join(str(p) for p in written))
    return 0


_SLURM_DEFAULTS = {"jobs": 1, "slurm_cores": 4, "slurm_memory": "16GB",
                   "slurm_walltime": "01:00:00"}


def cmd_batch(args) -> int:
    from octojax.batch import find_recordings, run_batch, slurm_cluster

    def on_record(rec) -> None:
        took = f" in {rec.wall_s:.1f} s" if rec.status != "skipped" and rec.wall_s else ""
        why = f": {rec.error}" if rec.error else ""
        print(f"\r{rec.name}: {rec.status}{took}{why}".ljust(50), file=sys.stderr, flush=True)

    if args.workers is not None and (args.slurm or args.scheduler is not None):
        raise InputError("--workers is for local runs; a Dask cluster (--scheduler, --slurm) "
                         "has its own workers: leave --workers out, or run locally.")
    given = [f"--{k.replace('_', '-')}" for k in (*_SLURM_DEFAULTS, "slurm_queue",
                                                  "slurm_account", "slurm_extra")
             if getattr(args, k) is not None]
    if given and not args.slurm:
        raise InputError(f"{', '.join(given)}: options of the SLURM jobs, which only --slurm "
                         "starts; add --slurm, or leave them out.")
    for k, default in _SLURM_DEFAULTS.items():
        setattr(args, k, default if getattr(args, k) is None else getattr(args, k))
    if args.slurm and not (args.jobs >= 1 and args.slurm_cores >= 1):
        raise InputError(f"--jobs and --slurm-cores must be at least 1; got --jobs {args.jobs},"
                         f" --slurm-cores {args.slurm_cores}.")
    scheduler, cluster = args.scheduler, None
    if args.slurm:
        find_recordings(args.dataset)  # a mistake in the dataset stops before any job starts
        log.info("starting %d SLURM job(s) of %d cores, %s, %s", args.jobs, args.slurm_cores,
                 args.slurm_memory, args.slurm_walltime)
        cluster = scheduler = slurm_cluster(
            jobs=args.jobs, cores=args.slurm_cores, memory=args.slurm_memory,
            walltime=args.slurm_walltime, queue=args.slurm_queue, account=args.slurm_account,
            job_extra=tuple(args.slurm_extra or ()))
    try:
        records = run_batch(args.dataset, args.out, scheduler=scheduler, workers=args.workers,
                            force=args.force, pictures=args.report, progress=_Progress(),
                            on_record=on_record)
    finally:
        if cluster is not None:
            cluster.close()
    rows = [(r.name, r.status,
             "-" if r.frames is None else f"{r.valid_frames}/{r.frames}",
             f"{r.accuracy['median_3d_mm']:.2f}" if "median_3d_mm" in r.accuracy else "-",
             "-" if r.wall_s is None else f"{r.wall_s:.1f}") for r in records]
    print()
    _print_table(rows, ("recording", "status", "valid frames", "3D median (mm)", "wall (s)"))
    counts = {s: sum(r.status == s for r in records) for s in ("ok", "skipped", "failed")}
    print(f"\n{counts['ok']} tracked, {counts['skipped']} skipped (already complete; --force "
          f"reruns them), {counts['failed']} failed")
    print(f"wrote {args.out / 'summary.csv'}")
    return 1 if counts["failed"] else 0


def cmd_refine(args) -> int:
    import jax
    import numpy as np
    import optimistix as optx

    from octojax.io import read_calibration, write_calibration
    from octojax.io.arrays import json_text
    from octojax.io.config import load_config
    from octojax.io.results import check_output_folder
    from octojax.pipeline import PipelineParams, load_recording, load_silhouettes, track
    from octojax.refine import refine_rig

    if args.length is not None and not args.length > 0:
        raise InputError(f"--length must be the backbone's length in world units (mm), a "
                         f"positive number; got {args.length}.")
    if args.max_steps < 1:
        raise InputError(f"--max-steps must be at least 1; got {args.max_steps}.")
    if (args.points_world is None) != (args.points_image is None):
        raise InputError("give --points-world and --points-image together (the markers' world"
                         " points, and their pixels in each camera's image).")
    if args.points_world is not None and args.length is not None:
        raise InputError("give --length or calibration points, not both: the points fix the "
                         "scale.")
    if not (np.isfinite(args.marker_weight) and args.marker_weight > 0):
        raise InputError(f"--marker-weight must be a positive number; got "
                         f"{args.marker_weight}.")
    check_output_folder(args.out)  # before the minutes of tracking, not after them
    config = load_config(args.config)
    markers = {}
    if args.points_world is not None:  # read before the minutes of tracking
        markers = _read_markers(args.points_world, args.points_image, len(config.videos))
    recording = load_recording(config)
    progress = _Progress()
    masks = load_silhouettes(config, recording, progress)
    params = PipelineParams.from_config(config)
    # tracked as `octojax track` tracks (float32: the same 2D backbones, the same compiled
    # kernels); the LM on camera parameters wants float64
    result = track(recording, list(config.annotations), masks, params, progress)
    jax.config.update("jax_enable_x64", True)
    rig = read_calibration(config.calibration)
    progress("refining the cameras", 0, 1)
    fit = refine_rig(rig, np.asarray(result.points2d, np.float64), result.valid2d,
                     known_length=args.length, params=params.reconstruction,
                     max_steps=args.max_steps, method=args.method,
                     calibration_weight=args.marker_weight, **markers)
    progress("refining the cameras", 1, 1)
    args.out.mkdir(parents=True, exist_ok=True)
    path = write_calibration(fit.rig, args.out / "calibration_refined.toml")
    before, after = rig.cameras, fit.rig.cameras
    changes = {
        name: {"focal_%": (100 * (np.asarray(after.focal[v]) / np.asarray(before.focal[v]) - 1)
                           ).tolist(),
               "principal_px": np.asarray(after.principal[v] - before.principal[v]).tolist(),
               "centre_mm": float(np.linalg.norm(np.asarray(after.center[v] - before.center[v])))}
        for v, name in enumerate(rig.names)}
    report = {"config": str(args.config), "method": args.method, "known_length": args.length,
              "scale": fit.scale,
              "markers": None if not markers else {
                  "points": len(markers["points_world"]), "weight": args.marker_weight,
                  "rms_px": np.asarray(fit.calibration_rms).tolist()},
              "residuals_before_px": fit.before, "residuals_after_px": fit.after,
              "steps": int(fit.num_steps), "solver": str(fit.result), "cameras": changes}
    (args.out / "refine.json").write_text(json_text(report) + "\n", encoding="utf-8")
    print(f"backbone residuals: curve {fit.before['curve_px']:.2f} → {fit.after['curve_px']:.2f}"
          f" px, base/tip {fit.before['ends_px']:.2f} → {fit.after['ends_px']:.2f} px over "
          f"{fit.before['frames']} → {fit.after['frames']} frames ({int(fit.num_steps)} steps)")
    if fit.after["frames"] < fit.before["frames"]:
        log.warning("the refined cameras reconstruct %d frames, the initial %d: the residuals "
                    "after are over fewer frames", fit.after["frames"], fit.before["frames"])
    if args.length is not None and not np.isfinite(fit.scale):
        log.warning("the refined cameras reconstruct no frame, so --length could not set the "
                    "scale: the calibration written keeps the fit's (camera 0 to 1)")
    if not bool(fit.result == optx.RESULTS.successful):
        log.warning("the refinement did not converge (%s); the cameras written are its last "
                    "step's: check refine.json, or give --max-steps more", fit.result)
    rows = [(n, " ".join(f"{x:+.2f}" for x in c["focal_%"]),
             " ".join(f"{x:+.1f}" for x in c["principal_px"]), f"{c['centre_mm']:.1f}")
            for n, c in changes.items()]
    _print_table(rows, ("camera", "focal change %", "principal change px", "centre moved"))
    if markers:
        print("marker reprojection error (px): " + ", ".join(
            f"{n} {r:.2f}" for n, r in zip(rig.names, np.asarray(fit.calibration_rms),
                                       strict=True)))
    elif args.length is None:
        print("no --length given: the scale is the initial calibration's (camera 0 to 1).")
    print(f"\nwrote {path} and {args.out / 'refine.json'}; to track with it, set "
          f'recording.calibration = "{path.resolve()}" in the config.')
    return 0


def cmd_segment(args) -> int:
    from octojax.io import write_npz
    from octojax.io.config import load_config
    from octojax.io.report import write_pyramid_pictures, write_segment_tables
    from octojax.io.results import check_output_folder
    from octojax.pipeline import load_recording, segment_views

    config = load_config(args.config)
    check_output_folder(args.out)
    recording = load_recording(config)
    names, saved = recording.rig.names, []
    frame = recording.start + np.arange(recording.videos.shape[1])

    def save(v, seg):  # each view's silhouettes as soon as they are made
        saved.append(write_npz(args.out / f"masks_{names[v]}.npz", masks=seg.masks,
                               frame=frame))

    try:
        segs = segment_views(config, recording, _Progress(), done=save)
    except InputError as e:
        if not saved:
            raise
        raise InputError(f"{e}\n(the views segmented before it are written: "
                         f"{', '.join(str(p) for p in saved)})") from None
    written = saved + write_pyramid_pictures(segs, names, args.out)
    written += write_segment_tables(segs, names, args.out, recording.start)
    for name, seg in zip(names, segs, strict=True):
        spans = [(a + recording.start, b + recording.start) for a, b in seg.windows]
        print(f"{name}: levels {seg.levels} in windows {spans} (video frames), "
              f"{seg.n_segments} segments chosen, silhouettes in "
              f"{100 * seg.masks.any(axis=(1, 2)).mean():.0f}% of frames")
    print("\nwrote:\n  " + "\n  ".join(str(p) for p in written))
    print("to track with these silhouettes, set in the config:\n  [segmentation]\n  masks = ["
          + ", ".join(f'"{(args.out / f"masks_{n}.npz").resolve()}"' for n in names)
          + "]")
    return 0


def cmd_evaluate(args) -> int:
    from octojax.io import read_npz
    from octojax.io.arrays import json_text
    from octojax.io.results import read_result, read_run
    from octojax.metrics import evaluate

    result = read_result(args.result)
    truth = read_npz(args.truth, required=("backbone3d",))
    try:
        report = evaluate(result, truth)
    except ValueError as e:  # the result's own problems name the result, the others the truth
        where = args.result if str(e).startswith("the result") else args.truth
        raise InputError(f"{where}: {e}") from None
    run = read_run(args.result)
    _print_evaluation(report, run.get("cameras", []), run.get("units"))
    path = args.result / "evaluation.json"
    path.write_text(json_text(report) + "\n", encoding="utf-8")
    print(f"\nwrote {path}")
    return 0


def cmd_synth(args) -> int:
    import time

    from octojax.io.scene import write_scene
    from octojax.synth import make_scene

    _check_synth_folder(args.outdir)
    t0 = time.perf_counter()
    log.info("rendering %s (%s), %d views x %d frames, seed %d", args.preset, args.difficulty,
             args.views, args.frames, args.seed)
    scene = make_scene(args.preset, args.difficulty, views=args.views, frames=args.frames,
                       fps=args.fps, size=args.size, distortion=args.distortion,
                       baseline_deg=args.baseline, seed=args.seed)
    t1 = time.perf_counter()
    files = write_scene(scene, args.outdir, video_format=args.video_format,
                        preview=args.preview)
    t2 = time.perf_counter()
    print(f"rendered in {t1 - t0:.1f} s, wrote in {t2 - t1:.1f} s:")
    for path in files.values():
        print(f"  {path}")
    print(f"next: octojax track {Path(args.outdir) / 'config.toml'} --out RESULTS")
    return 0


def _check_synth_folder(out: Path) -> None:
    """Refuse to write a scene over files that are not an earlier scene's (no scene.json
    there): a user's recording, say. An earlier scene is written over, as documented."""
    from octojax.io.scene import scene_files

    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: exists and is not a folder; give a new or empty folder.")
    if not out.is_dir() or (out / "scene.json").is_file():
        return
    clash = sorted((str(p.relative_to(out)) for p in scene_files(out)),
                   key=lambda name: (name.startswith("cam"), name))  # the config first
    if clash:
        raise InputError(f"{out}: holds {', '.join(clash)}, not an earlier `octojax synth` "
                         "scene's (no scene.json); the scene would overwrite them. Give a new "
                         "or empty folder.")


def _camera_names(names: str | None, n_cameras: int, per: str) -> list[str] | None:
    """``--names`` a,b,… as a list of one name per camera (None when not given)."""
    if not names:
        return None
    out = [n.strip() for n in names.split(",")]
    if len(out) != n_cameras or not all(out):
        raise InputError(f"--names gives {len(out)} name(s) for {n_cameras} cameras (one "
                         f"{per} each); give one name per camera, comma-separated.")
    return out


def _check_calibration_out(args) -> None:
    """``--out`` checked before the fit, not after it: a file in an existing folder, of a
    format its suffix names (or --format gives)."""
    from octojax.io.calibration import SUFFIX_FORMATS

    out = args.out
    if out.is_dir():
        raise InputError(f"{out}: is a folder; give --out a calibration file (.toml, .csv, "
                         ".yml/.xml).")
    if not out.parent.is_dir():
        raise InputError(f"{out}: its folder {out.parent} does not exist; make it, or give "
                         "--out a file in an existing folder.")
    if args.format is None and out.suffix.lower() not in SUFFIX_FORMATS:
        raise InputError(f"{out}: no calibration format has the suffix {out.suffix!r}; give "
                         "--out a .toml, .csv, .yml or .xml file, or give --format.")


def _check_can_store_distortion(args) -> None:
    """Refuse a DLT output (which holds no lens distortion) before the fit, not after it."""
    if args.format == "dlt" or args.format is None and args.out.suffix.lower() == ".csv":
        alternative = ", or fit with --distortion none" if hasattr(args, "distortion") else ""
        raise InputError(f"{args.out}: the DLT format (.csv) cannot store lens distortion; "
                         f"write a .toml (or .yml/.xml) file instead{alternative}.")


_INTRINSICS_HEADER = ("focal fx, fy (px)", "principal cx, cy (px)")


def _intrinsics_cells(name: str, camera, std, rms) -> tuple[str, str]:
    """A calibrated camera's K with its standard errors, as two table cells; a warning when
    a standard error passes UNCERTAIN_INTRINSICS of the focal length."""
    f, c, std = (np.asarray(a, float) for a in (camera.focal, camera.principal, std))
    if not np.all(std <= UNCERTAIN_INTRINSICS * f.mean()):
        log.warning("camera %s: these marks leave its intrinsics uncertain (standard errors "
                    "fx ± %.0f, fy ± %.0f, cx ± %.0f, cy ± %.0f px at an RMS of %.2f px): a "
                    "small RMS does not make K right. Use marks (an object, or board poses) "
                    "that span the working volume in depth and fill the view, or more of them",
                    name, *std, float(rms))
    return (f"{f[0]:.1f} ± {std[0]:.1f}, {f[1]:.1f} ± {std[1]:.1f}",
            f"{c[0]:.1f} ± {std[2]:.1f}, {c[1]:.1f} ± {std[3]:.1f}")


def _write_and_report(rig, rms_rows, args, extra_header: tuple = ()) -> int:
    from octojax.geometry import distortion_folds_inside
    from octojax.io import write_calibration

    _print_table(rms_rows, ("camera", "images/points used", "RMS reprojection (px)",
                            *extra_header))
    for v, size in enumerate(rig.image_sizes):
        if size is not None and distortion_folds_inside(rig[v], size):
            log.warning("camera %s: the fitted lens distortion folds inside the %dx%d image, "
                        "so pixels near its corners cannot be undistorted (NaN); mark points "
                        "nearer the corners, or fit with less distortion", rig.names[v], *size)
    path = write_calibration(rig, args.out, format=args.format)
    print(f"\nwrote {path}")
    return 0


def cmd_calibrate_checkerboard(args) -> int:
    from octojax.geometry.checkerboard import calibrate_checkerboard
    from octojax.io.images import read_gray_images

    _check_calibration_out(args)
    names = _camera_names(args.names, len(args.images), "image glob")
    _check_can_store_distortion(args)  # OpenCV's calibration always fits distortion
    images = [read_gray_images(spec) for spec in args.images]
    log.info("finding %dx%d boards in %s images", *args.board,
             " + ".join(str(len(i)) for i in images))
    square = 1.0 if args.square is None else args.square
    units = args.units or ("squares" if args.square is None else "mm")
    res = calibrate_checkerboard(images, board=args.board, square_size=square, names=names)
    rows = [(res.rig.names[v], f"{int(res.found[v].sum())}/{res.found.shape[1]}",
             f"{res.rms[v]:.4f}", *_intrinsics_cells(res.rig.names[v], res.rig[v],
                                                     res.intrinsics_std[v], res.rms[v]))
            for v in range(len(res.rig))]
    for v in range(1, len(res.rig)):
        log.info("stereo RMS %s–%s: %.4f px", res.rig.names[0], res.rig.names[v],
                 res.stereo_rms[v])
    return _write_and_report(res.rig.replace(units=units), rows, args, _INTRINSICS_HEADER)


def _read_markers(world_csv, image_csvs, n_cameras: int | None = None) -> dict:
    """Calibration markers: world points (M, 3) from one CSV, pixels (V, M, 2) from one CSV
    per camera (rows matching; blank or nan where not seen), as ``refine_rig`` takes them.
    ``n_cameras``: the count of image CSVs required (None: any)."""
    import numpy as np

    from octojax.io.points import read_points_csv

    if n_cameras is not None and len(image_csvs) != n_cameras:
        raise InputError(f"--points-image: {len(image_csvs)} files for {n_cameras} cameras; "
                         "give one per camera, in calibration order.")
    world = read_points_csv(world_csv, 3)
    missing = np.flatnonzero(~np.all(np.isfinite(world), axis=1))
    if missing.size:
        raise InputError(f"{world_csv}: point {missing[0] + 1} has no (finite) x, y, z; every "
                         "world point must be known (blank rows are for the image CSVs).")
    image = [read_points_csv(p, 2) for p in image_csvs]
    for path, x in zip(image_csvs, image, strict=True):
        if len(x) != len(world):
            raise InputError(f"{path}: {len(x)} image points but {world_csv} has {len(world)}; "
                             "rows must correspond (blank or nan where a point is not seen).")
    return {"points_world": world, "points_image": np.stack(image)}


def cmd_calibrate_object(args) -> int:
    from octojax.geometry import Rig
    from octojax.geometry.refine import fit_camera

    _check_calibration_out(args)
    if any(args.out.resolve() == p.resolve() for p in [args.points_world, *args.points_image]):
        raise InputError(f"{args.out}: is one of the input files (--points-world, "
                         "--points-image); the calibration would replace it. Give --out "
                         "another file.")
    markers = _read_markers(args.points_world, args.points_image)
    world, images = markers["points_world"], markers["points_image"]
    names = _camera_names(args.names, len(images), "--points-image")
    if args.distortion != "none":
        _check_can_store_distortion(args)
    marked = np.all(np.isfinite(images), axis=-1)  # (V, M)
    for path, n in zip(args.points_image, marked.sum(axis=1), strict=True):
        if n < 6:
            raise InputError(f"{path}: only {n} of {len(world)} points marked; the DLT needs at "
                             "least 6 per camera (a blank or nan row is a point not marked).")
    fits, rows = [], []
    for v, (image, ok) in enumerate(zip(images, marked, strict=True)):
        fit = fit_camera(world[ok], image[ok], distortion=args.distortion)
        fits.append(fit)
        name = f"cam{v}" if names is None else names[v]
        rows.append((name, f"{int(ok.sum())}/{len(ok)}", f"{float(fit.rms):.4f}",
                     *_intrinsics_cells(name, fit.camera, fit.intrinsics_std, fit.rms)))
    sizes = [args.image_size] * len(fits) if args.image_size else None
    rig = Rig.from_cameras([f.camera for f in fits], names=names, image_sizes=sizes,
                           units=args.units or "mm")
    return _write_and_report(rig, rows, args, _INTRINSICS_HEADER)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="octojax", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="render a synthetic recording, track it, print accuracy")
    d.add_argument("--out", type=Path, default=Path("octojax-demo"), help="output folder")
    d.add_argument("--preset", choices=("reach", "curl", "swing"), default="reach",
                   help="movement model (default reach)")
    d.add_argument("--difficulty", choices=("easy", "medium", "hard"), default="medium")
    d.add_argument("--frames", type=int, default=20, help="frames (default 20)")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=cmd_demo)

    tr = sub.add_parser("track", help="3D backbones of a recording described by a config")
    tr.add_argument("config", type=Path, help="the run's TOML config")
    tr.add_argument("--out", type=Path, required=True, help="output folder")
    tr.add_argument("--no-report", dest="report", action="store_false",
                    help="skip the pictures and report.html (`octojax report DIR` makes them "
                         "later)")
    tr.set_defaults(func=cmd_track)

    an = sub.add_parser("annotate", help="the two user actions of every view in a browser "
                                         "(segments, base and tip polygons), saved into a config")
    an.add_argument("config", type=Path, help="the run's TOML config ([[annotation]] tables "
                                              "may be missing: they are written)")
    an.add_argument("--port", type=_port, default=0, help="port on 127.0.0.1 (default: a free one)")
    an.add_argument("--no-browser", dest="browser", action="store_false",
                    help="only print the page's address")
    an.set_defaults(func=cmd_annotate)

    rp = sub.add_parser("report", help="pictures, kinematics and report.html of a result folder")
    rp.add_argument("dir", type=Path, help="an `octojax track --out` folder")
    rp.add_argument("--truth", type=Path, default=None,
                    help="ground truth .npz (as `octojax synth` writes) for an accuracy table")
    rp.add_argument("--no-overlays", dest="overlays", action="store_false",
                    help="skip the overlay videos")
    rp.set_defaults(func=cmd_report)

    ex = sub.add_parser("export", help="a result folder as NWB (ndx-pose) and/or a movement "
                                       "dataset (netCDF)")
    ex.add_argument("dir", type=Path, help="an `octojax track --out` folder")
    ex.add_argument("--nwb", type=Path, default=None,
                    help="write this .nwb file (needs octojax[nwb])")
    ex.add_argument("--movement", type=Path, default=None,
                    help="write the 3D backbones as a movement dataset, this .nc file (needs "
                         "octojax[movement])")
    ex.add_argument("--movement-views", type=Path, default=None,
                    help="write the per-view 2D backbones as a movement dataset, this .nc "
                         "file (needs octojax[movement])")
    ex.add_argument("--calibration", type=Path, default=None,
                    help="the cameras for the NWB file (default: the calibration run.json names)")
    ex.add_argument("--session-start", default=None,
                    help="the NWB session's start, ISO 8601 (default: now, with a warning)")
    ex.add_argument("--units", default=None,
                    help="the world unit of the 3D points (default: the calibration's, as "
                         "run.json records it)")
    ex.set_defaults(func=cmd_export)

    ba = sub.add_parser("batch", help="track every recording of a dataset, locally or on a"
                        " Dask cluster, with a summary CSV")
    ba.add_argument("dataset", type=Path, help="a folder of recordings (each a sub-folder with "
                    "a config.toml) or a manifest CSV (columns config and, optional, name)")
    ba.add_argument("--out", type=Path, required=True,
                    help="output folder: OUT/<name>/ per recording, OUT/summary.csv")
    ba.add_argument("--force", action="store_true",
                    help="rerun recordings that already hold a completed result")
    ba.add_argument("--no-report", dest="report", action="store_false",
                    help="skip each recording's pictures and report.html")
    ba.add_argument("--workers", type=int, default=None,
                    help="local processes (default 1: in this process)")
    where = ba.add_mutually_exclusive_group()
    where.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="a Dask scheduler, e.g. tcp://host:8786 (needs octojax[cluster])")
    where.add_argument("--slurm", action="store_true",
                       help="start Dask workers as SLURM jobs (dask-jobqueue, octojax[cluster])")
    # None: not given (the defaults are _SLURM_DEFAULTS), so that they can be refused
    # without --slurm instead of being ignored
    ba.add_argument("--jobs", type=int, default=None, help="SLURM jobs (Dask workers, default 1)")
    ba.add_argument("--slurm-cores", type=int, default=None, help="CPUs per job (default 4)")
    ba.add_argument("--slurm-memory", default=None, help="memory per job (default 16GB)")
    ba.add_argument("--slurm-walltime", default=None,
                    help="time limit per job, HH:MM:SS (default 01:00:00)")
    ba.add_argument("--slurm-queue", default=None, help="SLURM partition (-p)")
    ba.add_argument("--slurm-account", default=None, help="SLURM account (-A)")
    ba.add_argument("--slurm-extra", action="append", metavar="DIRECTIVE",
                    help="another #SBATCH line, e.g. --slurm-extra=--gres=gpu:1; repeatable")
    ba.set_defaults(func=cmd_batch)

    rf = sub.add_parser("refine", help="refine a config's calibration so that the 3D backbones"
                        " reproject onto the tracked 2D backbones in every view")
    rf.add_argument("config", type=Path, help="the run's TOML config")
    rf.add_argument("--out", type=Path, required=True,
                    help="output folder: calibration_refined.toml, refine.json")
    rf.add_argument("--length", type=float, default=None,
                    help="the length of the tracked backbone (proximal polygon to tip) in "
                    "world units (mm): fixes the scale; default: the calibration's baseline")
    rf.add_argument("--max-steps", type=int, default=50,
                    help="Levenberg–Marquardt steps (default 50)")
    rf.add_argument("--method", choices=("reconstruction", "curves"), default="reconstruction",
                    help="reconstruction: the 3D backbones are reconstructed from the current "
                    "cameras inside the fit (default); curves: they are free points fitted with "
                    "the cameras (better with three or more views)")
    rf.add_argument("--points-world", type=Path, default=None,
                    help="CSV of markers' known world points (x,y,z; mm), e.g. a calibration "
                    "object left in view: they join the fit and fix the scale and world frame")
    rf.add_argument("--points-image", type=Path, nargs="+", default=None,
                    help="one CSV per camera (calibration order) of the markers' pixels (x,y;"
                    " rows as in --points-world, blank or nan where not seen)")
    rf.add_argument("--marker-weight", type=float, default=10.0,
                    help="weight of a marker's residual against one backbone point's "
                    "(default 10, refine_rig's: tracked backbones disagree by pixels at "
                    "their ends)")
    rf.set_defaults(func=cmd_refine)

    sg = sub.add_parser("segment", help="SWA silhouettes of a config's videos, and pictures "
                        "of each view's pyramid for choosing the level")
    sg.add_argument("config", type=Path, help="the run's TOML config (clicks, level)")
    sg.add_argument("--out", type=Path, required=True, help="output folder")
    sg.set_defaults(func=cmd_segment)

    ev = sub.add_parser("evaluate", help="accuracy of a result folder against a ground truth")
    ev.add_argument("result", type=Path, help="an `octojax track --out` folder")
    ev.add_argument("--truth", type=Path, required=True,
                    help="truth .npz (backbone3d, optionally backbone2d and masks), as"
                         " `octojax synth` writes")
    ev.set_defaults(func=cmd_evaluate)

    sy = sub.add_parser("synth", help="render a synthetic recording with ground truth")
    sy.add_argument("outdir", type=Path, help="output folder")
    sy.add_argument("--preset", choices=("reach", "curl", "swing"), default="reach",
                    help="movement model (default reach)")
    sy.add_argument("--difficulty", choices=("easy", "medium", "hard"), default="medium")
    sy.add_argument("--views", type=int, default=2, help="cameras (default 2)")
    sy.add_argument("--frames", type=int, default=20, help="frames (default 20)")
    sy.add_argument("--fps", type=float, default=20.0, help="frames per second (default 20)")
    sy.add_argument("--size", type=_size, default=(640, 480), help="WIDTHxHEIGHT (640x480)")
    sy.add_argument("--baseline", type=float, default=80.0,
                    help="degrees between neighbouring cameras, 60-100 (default 80)")
    sy.add_argument("--distortion", action="store_true", help="lenses with radial distortion")
    sy.add_argument("--video-format", choices=("avi", "images"), default="avi",
                    help="FFV1 .avi videos (default) or PNG image folders")
    sy.add_argument("--preview", action="store_true", help="also write preview.png")
    sy.add_argument("--seed", type=int, default=0)
    sy.set_defaults(func=cmd_synth)

    c = sub.add_parser("calibrate", help="calibrate cameras")
    csub = c.add_subparsers(dest="source", required=True)
    formats = ("octojax", "dlt", "anipose", "opencv")

    def common(q):
        q.add_argument("--out", type=Path, required=True,
                       help="calibration file to write (.toml, .csv, .yml/.xml)")
        q.add_argument("--format", choices=formats, default=None,
                       help="file format (default: from the extension; .toml → octojax)")
        q.add_argument("--names", default=None, help="camera names, comma separated")
        q.add_argument("--units", default=None,
                       help="the world unit, stored in the calibration and every export "
                            "(default mm; squares for a checkerboard without --square)")

    cb = csub.add_parser("checkerboard", help="from checkerboard images")
    cb.add_argument("--images", action="append", required=True, metavar="GLOB",
                    help="one camera's images: a glob pattern or folder; repeat per camera,"
                         " in camera order (the k-th images of all cameras are simultaneous)")
    cb.add_argument("--board", type=_board, default=(9, 6),
                    help="inner corners per row x per column (default 9x6)")
    cb.add_argument("--square", type=float, default=None,
                    help="square size in world units (--units, default mm); without it the "
                         "unit is one square")
    common(cb)
    cb.set_defaults(func=cmd_calibrate_checkerboard)

    ob = csub.add_parser("object", help="from a calibration object (3D points + marked 2D points)")
    ob.add_argument("--points-world", type=Path, required=True,
                    help="CSV of the object's 3D points (x, y, z), one row per point")
    ob.add_argument("--points-image", type=Path, action="append", required=True,
                    help="CSV of marked pixels (x, y) in one camera, rows matching"
                         " --points-world; repeat per camera")
    ob.add_argument("--distortion", choices=("none", "radial", "radial3", "full"),
                    default="none", help="lens distortion terms to fit (default none)")
    ob.add_argument("--image-size", type=_size, default=None, help="WIDTHxHEIGHT of the images")
    common(ob)
    ob.set_defaults(func=cmd_calibrate_object)
    # -v after the command too (octojax track config.toml -v); not given there, the main's stays
    for q in [*sub.choices.values(), *csub.choices.values()]:
        q.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                       help="debug logging")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup(args.verbose, x64=args.command == "calibrate")
    try:
        return args.func(args)
    except InputError as e:
        print(f"octojax: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: one line, not a traceback
        print("\noctojax: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
