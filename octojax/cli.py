"""The ``octojax`` command line.

``octojax demo``                      the built-in demo on a synthetic scene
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


def _setup(verbose: bool, x64: bool) -> None:
    import jax

    # Calibration works in pixels and millimetres: float64 keeps the DLT and LM well conditioned.
    # Rendering and tracking are fine (and twice as fast) in float32.
    jax.config.update("jax_enable_x64", x64)
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(levelname)s %(message)s")
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)  # "no TPU" chatter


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
        raise argparse.ArgumentTypeError(f"--image-size must look like 640x480; got {text!r}")\
            from None
    return w, h


def _print_table(rows: list[tuple], header: tuple) -> None:
    cells = [tuple(str(c) for c in r) for r in [header, *rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for k, r in enumerate(cells):
        print("  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)))
        if k == 0:
            print("  ".join("-" * w for w in widths))


def cmd_demo(args) -> int:
    from octojax.demo import run_geometry_demo

    log.info("geometry demo: synthetic 2-camera rig, calibration frame and a reaching arm")
    res = run_geometry_demo(args.out, seed=args.seed)
    print("\nCalibration from the marked calibration frame (DLT + Levenberg–Marquardt):")
    _print_table(
        [(res.names[v], f"{res.calibration_rms_px[v]:.3f}", f"{res.focal_error_percent[v]:.3f}",
          f"{res.centre_error_mm[v]:.2f}") for v in range(len(res.calibration_rms_px))],
        ("camera", "RMS reprojection (px)", "focal error (%)", "centre error (mm)"),
    )
    print("\n3D backbone error over 20 frames x 100 points (mm):")
    _print_table(
        [("fitted cameras", *(f"{res.backbone_error_mm[k]:.3f}" for k in ("median", "p95", "max"))),
         ("true cameras", *(f"{res.backbone_error_true_cameras_mm[k]:.3f}"
                            for k in ("median", "p95", "max")))],
        ("triangulated with", "median", "p95", "max"),
    )
    print("\nwrote:\n  " + "\n  ".join(res.files))
    return 0


def cmd_synth(args) -> int:
    import time

    from octojax.io.scene import write_scene
    from octojax.synth import make_scene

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


def _write_and_report(rig, rms_rows, args) -> int:
    from octojax.io import write_calibration

    _print_table(rms_rows, ("camera", "images/points used", "RMS reprojection (px)"))
    path = write_calibration(rig, args.out, format=args.format)
    print(f"\nwrote {path}")
    return 0


def cmd_calibrate_checkerboard(args) -> int:
    from octojax.geometry.checkerboard import calibrate_checkerboard
    from octojax.io.images import read_gray_images

    images = [read_gray_images(spec) for spec in args.images]
    names = args.names.split(",") if args.names else None
    log.info("finding %dx%d boards in %s images", *args.board,
             " + ".join(str(len(i)) for i in images))
    res = calibrate_checkerboard(images, board=args.board, square_size=args.square, names=names)
    rows = [(res.rig.names[v], f"{int(res.found[v].sum())}/{res.found.shape[1]}",
             f"{res.rms[v]:.4f}") for v in range(len(res.rig))]
    for v in range(1, len(res.rig)):
        log.info("stereo RMS %s–%s: %.4f px", res.rig.names[0], res.rig.names[v],
                 res.stereo_rms[v])
    return _write_and_report(res.rig, rows, args)


def cmd_calibrate_object(args) -> int:
    from octojax.geometry import Rig
    from octojax.geometry.refine import fit_camera
    from octojax.io.points import read_points_csv

    world = read_points_csv(args.points_world, 3)
    fits, rows = [], []
    for v, path in enumerate(args.points_image):
        image = read_points_csv(path, 2)
        if len(image) != len(world):
            raise InputError(
                f"{path}: {len(image)} image points but {args.points_world} has {len(world)};"
                " rows must correspond (leave a row blank or nan where a point is not marked)."
            )
        ok = np.all(np.isfinite(image), axis=1)
        fit = fit_camera(world[ok], image[ok], distortion=args.distortion)
        fits.append(fit)
        rows.append((f"cam{v}" if not args.names else args.names.split(",")[v],
                     f"{int(ok.sum())}/{len(ok)}", f"{float(fit.rms):.4f}"))
    names = args.names.split(",") if args.names else None
    sizes = [args.image_size] * len(fits) if args.image_size else None
    rig = Rig.from_cameras([f.camera for f in fits], names=names, image_sizes=sizes)
    return _write_and_report(rig, rows, args)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="octojax", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="run the built-in demo on a synthetic scene")
    d.add_argument("--out", type=Path, default=Path("octojax-demo"), help="output folder")
    d.add_argument("--seed", type=int, default=0)
    d.set_defaults(func=cmd_demo)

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

    cb = csub.add_parser("checkerboard", help="from checkerboard images")
    cb.add_argument("--images", action="append", required=True, metavar="GLOB",
                    help="one camera's images: a glob pattern or folder; repeat per camera,"
                         " in camera order (the k-th images of all cameras are simultaneous)")
    cb.add_argument("--board", type=_board, default=(9, 6),
                    help="inner corners per row x per column (default 9x6)")
    cb.add_argument("--square", type=float, default=1.0,
                    help="square size in world units, e.g. mm (default 1)")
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
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _setup(args.verbose, x64=args.command in ("calibrate", "demo"))
    try:
        return args.func(args)
    except InputError as e:
        print(f"octojax: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
