"""The whole method (paper Fig. 1): videos + calibration + the user's two actions → a 3D
backbone for every frame.

Stages, each one batched call over all views and frames:

1. silhouettes (V, T, H, W): SWA segmentation (§3.1, from the clicks) or masks from another tool;
2. skeletal points: Poisson solve + curvature measure (§3.2.1), all frames of all views at once;
3. 2D backbones (§3.2.2): one ``vmap`` over frames per view (each view has its own polygons;
   a loop over the V views was 13 % faster than a ``vmap`` over them on a 2-core CPU, with
   identical curves);
4. 3D backbones (§3.3): epipolar matching + triangulation, ``vmap`` over frames.

A frame that fails in any stage is flagged with its reasons and the run goes on; user mistakes
(files, sizes, annotations) stop it with one clear message before any work is done.
:func:`run` does everything from a :class:`~octojax.io.config.Config`; :func:`track` is the
same on arrays already in memory.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from octojax.errors import InputError
from octojax.geometry import Rig
from octojax.io.config import Config, ViewAnnotation, check_clicks, load_config
from octojax.io.results import write_result
from octojax.io.timing import StageTimer
from octojax.reconstruct import FLAGS as FLAGS3D
from octojax.reconstruct import ReconstructionParams, reconstruct
from octojax.skeleton import FLAGS as FLAGS2D
from octojax.skeleton import BackboneParams, PoissonParams, describe_flags
from octojax.skeleton.measure import check_threshold

log = logging.getLogger(__name__)

#: 2D backbone flags that make a frame's curve unusable in a view
_INVALID_2D = FLAGS2D["empty"] | FLAGS2D["short"]


@dataclass(frozen=True)
class Recording:
    """Synchronised videos of a calibrated rig.

    videos : (V, T, H, W) float32 in [0, 1]; rig : the V cameras, in video order; fps : frames
    per second; start : index of the first frame in the video files.
    """

    videos: np.ndarray
    rig: Rig
    fps: float
    start: int = 0

    @property
    def time(self) -> np.ndarray:
        """(T,) seconds from the start of the video files."""
        return (self.start + np.arange(self.videos.shape[1])) / self.fps


@dataclass(frozen=True)
class PipelineParams:
    """Every stage's parameters; defaults are the method's documented values."""

    poisson: PoissonParams = field(default_factory=PoissonParams)
    threshold: float = 2.0  # skeletal points: κ̃ above this (§3.2.1)
    backbone: BackboneParams = field(default_factory=BackboneParams)
    temporal: bool = False  # use the previous frame's 2D curve (ours; off like the paper)
    reconstruction: ReconstructionParams = field(default_factory=ReconstructionParams)

    def __post_init__(self):
        check_threshold(self.threshold)

    @classmethod
    def from_config(cls, config: Config) -> PipelineParams:
        skel = dict(config.skeleton)
        threshold = skel.pop("threshold", 2.0)
        return cls(PoissonParams(**skel), threshold, BackboneParams(**config.backbone),
                   config.temporal, ReconstructionParams(**config.reconstruction))


@dataclass
class Result:
    """A recording's result (DESIGN.md). Shapes: V views, T frames, N points per curve.

    points3d (T, N, 3) world units (NaN where the frame failed), valid3d (T, N),
    reprojection_error (T, N) px, time (T,) s, frame (T,) indices in the video files,
    points2d (V, T, N, 2) px, valid2d (V, T, N), masks (V, T, H, W) bool, flags2d (V, T) and
    flags3d (T,) bitmasks, reasons: per frame the list of what went wrong ("cam0: empty", …),
    timings: seconds per stage (wall, compile, warm), segmentations: what SWA found per view
    (for the pyramid pictures; None when the silhouettes came from another tool), units: the
    calibration's world unit of points3d (None when it does not say).
    """

    points3d: np.ndarray
    valid3d: np.ndarray
    reprojection_error: np.ndarray
    time: np.ndarray
    frame: np.ndarray
    points2d: np.ndarray
    valid2d: np.ndarray
    masks: np.ndarray
    flags2d: np.ndarray
    flags3d: np.ndarray
    reasons: list[list[str]]
    names: tuple[str, ...]
    timings: dict = field(default_factory=dict)
    segmentations: list | None = None  # SWA's VideoSegmentation per view, when SWA ran
    units: str | None = None

    @property
    def valid_frames(self) -> np.ndarray:
        """(T,) frames with a 3D backbone."""
        return np.any(self.valid3d, axis=1)


Progress = Callable[[str, int, int], None]  # (stage, done, total)


def _no_progress(stage: str, done: int, total: int) -> None:
    pass


def check_annotations(annotations, masks: np.ndarray, names, start: int = 0) -> None:
    """User mistakes in the annotations → one :class:`InputError`: a click outside the image
    or the frame range, a polygon outside the image or not overlapping the arm."""
    import cv2

    V, T, H, W = masks.shape
    if len(annotations) != V:
        raise InputError(f"{len(annotations)} annotations for {V} views; give one per view.")
    for v, note in enumerate(annotations):
        who = f"annotation[{v}] ({names[v]})"
        check_clicks(who, note.clicks, (W, H), start, T)
        union = np.any(masks[v], axis=0)
        for kind in ("proximal_polygon", "distal_polygon"):
            poly = np.asarray(getattr(note, kind), float)
            inside_image = ((poly[:, 0] >= 0) & (poly[:, 0] < W) & (poly[:, 1] >= 0)
                            & (poly[:, 1] < H))
            if not inside_image.any():
                raise InputError(f"{who}: {kind} lies entirely outside the {W}×{H} image.")
            if union.any():
                canvas = np.zeros((H, W), np.uint8)
                cv2.fillPoly(canvas, [np.round(poly).astype(np.int32)], 1)
                if not np.any(canvas.astype(bool) & union):
                    raise InputError(f"{who}: {kind} does not overlap the arm's silhouette in "
                                     "any frame; draw it where the "
                                     f"{'base' if kind.startswith('prox') else 'tip'} moves.")


def track(
    recording: Recording,
    annotations: list[ViewAnnotation],
    masks: np.ndarray,
    params: PipelineParams | None = None,
    progress: Progress | None = None,
) -> Result:
    """Silhouettes (V, T, H, W) of a recording → 2D and 3D backbones (stages 2–4).

    ``masks`` come from SWA or another tool. Progress is reported per stage (and per view
    for the 2D curves) through ``progress(stage, done, total)``.
    """
    import jax.numpy as jnp

    from octojax.skeleton import RESULT_MAX_STEPS, skeletal_points_and_solution, track_backbones

    params = PipelineParams() if params is None else params
    progress = _no_progress if progress is None else progress
    rig = recording.rig
    V, T = recording.videos.shape[:2]
    masks = np.asarray(masks, bool)
    if masks.shape != recording.videos.shape:
        raise InputError(f"silhouettes have shape {masks.shape} but the videos "
                         f"{recording.videos.shape}; give one mask per frame of every view.")
    for v in range(V):
        if not masks[v].any():
            raise InputError(f"the silhouettes of view {v} ({rig.names[v]}) are empty in every"
                             " frame; check the masks or the segmentation choice.")
    check_annotations(annotations, masks, rig.names, recording.start)
    timer = StageTimer()

    progress("skeletal points", 0, 1)
    with timer.stage("skeletal_points"):
        points, poisson = skeletal_points_and_solution(masks, params.threshold, params.poisson)
        points = np.asarray(points)
        unconverged = ((np.asarray(poisson.result) == RESULT_MAX_STEPS)
                       & ~np.asarray(poisson.empty))  # (V, T)
    progress("skeletal points", 1, 1)

    curves, valid2d, flags2d = [], [], []
    with timer.stage("backbones_2d"):
        for v in range(V):
            progress("2D backbones", v, V)
            note = annotations[v]
            bb = track_backbones(points[v], masks[v], note.proximal_polygon, note.distal_polygon,
                                 params.backbone, params.temporal)
            curves.append(np.asarray(bb.curve))
            valid2d.append(np.asarray(bb.valid))
            flags2d.append(np.asarray(bb.flags)
                           | np.where(unconverged[v], FLAGS2D["poisson_max_steps"], 0))
        progress("2D backbones", V, V)
    curves, valid2d, flags2d = np.stack(curves), np.stack(valid2d), np.stack(flags2d)

    progress("3D backbones", 0, 1)
    with timer.stage("backbones_3d"):
        usable = valid2d & ((flags2d & _INVALID_2D) == 0)[..., None]
        b3 = reconstruct(rig, jnp.asarray(np.where(usable[..., None], curves, 0.0)),
                         jnp.asarray(usable), params.reconstruction)
        points3d = np.asarray(b3.points)
    progress("3D backbones", 1, 1)

    flags3d = np.asarray(b3.flags)
    reasons = []
    for f in range(T):
        r = [f"{rig.names[v]}: {name}" for v in range(V)
             for name in describe_flags(int(flags2d[v, f]))]
        r += [f"3d: {name}" for name, bit in FLAGS3D.items() if int(flags3d[f]) & bit]
        reasons.append(r)
    n_bad = int(np.sum(~np.any(np.asarray(b3.valid), axis=1)))
    if n_bad:
        log.warning("%d of %d frames have no 3D backbone; their reasons are in run.json",
                    n_bad, T)
    return Result(
        points3d=points3d, valid3d=np.asarray(b3.valid),
        reprojection_error=np.asarray(b3.reprojection_error), time=recording.time,
        frame=recording.start + np.arange(T), points2d=curves, valid2d=usable, masks=masks,
        flags2d=flags2d, flags3d=flags3d, reasons=reasons, names=tuple(rig.names),
        timings=timer.summary(), units=rig.units)


def load_recording(config: Config) -> Recording:
    """Read the videos and the calibration of a config, checking that they fit together."""
    from octojax.io import read_calibration, read_video, video_info

    for p in config.videos:
        if not p.exists():
            raise InputError(f"{p}: video not found (recording.videos in {config.source}).")
    if not config.calibration.exists():
        raise InputError(f"{config.calibration}: calibration file not found "
                         f"(recording.calibration in {config.source}).")
    rig = read_calibration(config.calibration)
    if len(rig) != len(config.videos):
        raise InputError(f"{config.calibration} holds {len(rig)} cameras but the config lists "
                         f"{len(config.videos)} videos; give one video per camera, in "
                         "calibration order.")
    for name in rig.names:  # each names result files: overlay_<name>.mp4, masks_<name>.npz …
        if name in ("", ".", "..", "all") or any(c in name for c in "/\\\0"):
            raise InputError(f"{config.calibration}: the camera name {name!r} cannot name its "
                             "result files (overlay_<name>.mp4; \"all\" is the views side by "
                             "side); rename the camera in the calibration file.")
    fps = config.fps
    if fps is None:
        known = [(p, r) for p in config.videos if (r := video_info(p)[3]) is not None and r > 0]
        rates = [r for _, r in known]
        if rates and max(rates) - min(rates) > 1e-3 * max(rates):
            listing = ", ".join(f"{p}: {r:g}" for p, r in known)
            raise InputError(f"the videos' frame rates differ ({listing} fps); give videos "
                             "recorded at one rate, or set recording.fps if they are "
                             "synchronised frame by frame.")
        fps = rates[0] if rates else None
    if fps is None or not fps > 0:
        raise InputError(f"{config.source}: the videos do not say their frame rate; set "
                         "recording.fps.")
    frames = config.frames
    videos = [read_video(p, frames) for p in config.videos]
    shapes = {tuple(v.shape) for v in videos}
    if len(shapes) != 1:
        listing = ", ".join(f"{p.name}: {v.shape[0]} frames of {v.shape[2]}×{v.shape[1]}"
                            for p, v in zip(config.videos, videos, strict=True))
        raise InputError(f"the videos differ in length or size ({listing}); give synchronised "
                         "videos of one size, or set recording.frames to a common range.")
    T, H, W = videos[0].shape
    for v, size in enumerate(rig.image_sizes):
        if size is not None and tuple(size) != (W, H):
            raise InputError(f"camera {rig.names[v]} was calibrated for {size[0]}×{size[1]} "
                             f"images but its video is {W}×{H}.")
    start = 0 if frames is None else frames[0]
    return Recording(np.stack(videos), rig, float(fps), start)


def load_silhouettes(config: Config, recording: Recording, progress: Progress | None = None
                     ) -> np.ndarray:
    """The silhouettes (V, T, H, W) of a config: masks from another tool when given, else SWA
    (§3.1) on each view's video from its annotation's level and clicks."""
    from octojax.io.masks import read_masks

    if config.masks is not None:
        T = recording.videos.shape[1]
        masks = []
        for p, name in zip(config.masks, recording.rig.names, strict=True):
            masks.append(read_masks(p, (recording.start, recording.start + T)))
            if masks[-1].shape != recording.videos.shape[1:]:
                raise InputError(f"{p} (camera {name}): masks of shape {masks[-1].shape} for "
                                 f"frames of shape {recording.videos.shape[1:]} (T, H, W); "
                                 "give one mask per video frame, of the video's size.")
        return np.stack(masks)
    return np.stack([seg.masks for seg in segment_views(config, recording, progress)])


def segment_views(config: Config, recording: Recording, progress: Progress | None = None,
                  done=None) -> list:
    """SWA (§3.1) on each view's video from its annotation's level and clicks: one
    :class:`~octojax.segment.VideoSegmentation` per view. ``done(v, segmentation)``, if
    given, is called as each view is finished (to save it before the next view, which may
    fail)."""
    from octojax.segment import segment_video, segmentation_params

    params = segmentation_params(config.segmentation)
    for v, note in enumerate(config.annotations):
        if len(note.clicks) == 0:
            raise InputError(
                f"annotation[{v}] ({recording.rig.names[v]}): no clicks for the SWA "
                "segmentation; add clicks = [[x, y, frame], ...] inside the arm, or give "
                "silhouettes from another tool in [segmentation] masks = [...].")
    # clicks outside the image or the frames stop here, before any pyramid is built
    check_annotations(config.annotations, np.broadcast_to(True, recording.videos.shape),
                      recording.rig.names, recording.start)
    out = []
    if progress is not None:
        progress("SWA segmentation", 0, len(config.annotations))
    for v, note in enumerate(config.annotations):
        clicks = np.asarray(note.clicks, float) - [0.0, 0.0, recording.start]
        out.append(segment_video(recording.videos[v], clicks, note.level, params))
        if done is not None:
            done(v, out[-1])
        if progress is not None:
            progress("SWA segmentation", v + 1, len(config.annotations))
    return out


def run(config: Config, progress: Progress | None = None, silhouettes_made=None) -> Result:
    """The whole pipeline from a config: read, segment, skeletonise, reconstruct.
    ``silhouettes_made(recording, masks, segmentations)``, if given, is called once the
    silhouettes are made (``segmentations``: None when they came from another tool), before
    the stages that may refuse them."""
    timer = StageTimer()
    with timer.stage("read"):
        recording = load_recording(config)
    segmentations = None
    with timer.stage("silhouettes"):
        if config.masks is None:
            segmentations = segment_views(config, recording, progress)
            masks = np.stack([seg.masks for seg in segmentations])
        else:
            masks = load_silhouettes(config, recording, progress)
    if silhouettes_made is not None:
        silhouettes_made(recording, masks, segmentations)
    result = track(recording, list(config.annotations), masks,
                   PipelineParams.from_config(config), progress)
    result.segmentations = segmentations
    before = timer.summary()
    for key in ("wall_s", "compile_s", "warm_s"):
        result.timings[key] = before[key] | result.timings[key]
    for key in ("total_wall_s", "total_compile_s"):
        result.timings[key] = before[key] + result.timings[key]
    return result


def track_config(config_path: str | Path, out: str | Path, progress: Progress | None = None,
                 report: bool = True):
    """What ``octojax track CONFIG --out OUT`` does: read and validate the config, run the
    pipeline, write every result file into ``out`` and, with ``report``, the pictures and
    ``report.html`` (:func:`octojax.io.report.write_report`). Returns (Result, {name: path
    written})."""
    from octojax.io import write_npz
    from octojax.io.report import report_files, write_pyramid_pictures, write_report
    from octojax.io.results import check_output_folder

    config = load_config(config_path)
    out = check_output_folder(out)
    made = {}

    def keep(recording, masks, segmentations):
        made.update(rec=recording, masks=masks, segs=segmentations)

    try:
        result = run(config, progress, keep)
    except InputError as err:
        if made.get("segs") is None:
            raise
        # SWA's silhouettes may be what the later stages refused: keep them to look at
        frame = made["rec"].start + np.arange(made["masks"].shape[1])
        kept = [write_npz(out / "silhouettes.npz", masks=made["masks"], frame=frame),
                *write_pyramid_pictures(made["segs"], made["rec"].rig.names, out)]
        raise InputError(f"{err}\n(the silhouettes came from the SWA segmentation and may be "
                         "what is wrong; they are written to "
                         f"{', '.join(str(p) for p in kept)}: if they miss the arm, choose "
                         "another level or other clicks, e.g. with `octojax annotate`)") from None
    made.clear()  # the recording's videos, no longer needed: not held through the report
    # an earlier run's evaluation, pyramid pictures and report would pass for this run's
    # (with --no-report, or a camera renamed, nothing would overwrite them)
    for stale in [out / "evaluation.json", *out.glob("pyramid_*.png"), *report_files(out)]:
        stale.unlink(missing_ok=True)
    files = write_result(result, out, config.to_dict())
    if result.segmentations is not None:
        for path in write_pyramid_pictures(result.segmentations, result.names, out):
            files[path.stem] = path
    if report:
        try:
            files |= write_report(out, progress=progress)
        except Exception as err:  # the results are on disk: a failed picture must not lose them
            log.warning("the report failed (%s: %s); the results are written, and `octojax "
                        "report %s` tries the pictures again", type(err).__name__, err, out)
    return result, files
