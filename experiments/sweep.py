"""Parameter sweeps: the pipeline's accuracy against the truth over a grid of parameter values.

Run from the repository root::

    python experiments/sweep.py CONFIG --param skeleton.threshold=1,2,3,4 \\
        --param reconstruction.smoothing=0.03,0.3,3 [--out out/sweep] [--truth FILE] [--no-vmap]
    python experiments/sweep.py demo --param ...             # render a small reach scene first
    python experiments/sweep.py --synthetic curl --param ... # the same with another preset
        # (--frames 4 --difficulty medium --seed 0: the scene's size and movement)

CONFIG is an ``octojax track`` config whose folder holds ``truth.npz`` (as ``octojax synth``
and the demo write it; else give ``--truth``). ``demo`` / ``--synthetic PRESET`` renders
``make_scene(PRESET, difficulty, views=2, frames, seed)`` into ``OUT/scene`` as ``octojax demo``
does (the renderer's silhouettes as ``[segmentation] masks``) and sweeps that.

``--param TABLE.KEY=V1,V2,...`` names a key of the config's schema (``skeleton.threshold``,
``backbone.th_dist``, ``reconstruction.smoothing``, ...; an unknown one stops with the list of
valid keys) and its values (numbers; ``true``/``false`` for switches). The grid is the
cartesian product of all ``--param`` options, in the order given; every other parameter keeps
the config's value. Written to OUT: ``sweep.csv``, one row per grid point (the parameter
values; ``median_3d_mm``, ``p95_3d_mm``, ``median_3d_percent``, ``p95_3d_percent`` of the true
arm length, ``tip_median_percent``, pooled over valid points/frames as
:func:`octojax.metrics.evaluate` gives them; ``median_2d_px``, ``p95_2d_px``: the mean over
views of evaluate's per-view 2D backbone errors; ``valid_frames`` (fraction with a 3D
backbone); ``seconds``: wall time of the stage calls that produced the row, JAX compilation
included — a call shared by several rows, cached or vmapped, is split evenly among them, so
the column sums to the sweep's total; ``error``: empty, or why the point failed — its stage's
message, its metrics NaN; the sweep goes on, and stops only when every point failed), rewritten
as rows finish (an interrupted sweep keeps them), and ``sweep.png``, the accuracy against each
parameter (one line per combination of the other parameters; matplotlib when installed, else
drawn with OpenCV).

How each parameter is evaluated
-------------------------------
The pipeline (:func:`octojax.pipeline.track`) runs five stages; a stage's output is cached per
combination of the values of its own and earlier stages' parameters, so sweeping a late stage
never recomputes an early one: silhouettes (config masks or SWA) → Poisson solution U →
skeletal points → 2D backbones → 3D backbones (+ evaluation).

*Vmapped* (all values of the stage's swept parameters, their cartesian product, in ONE
``jax.vmap`` call of the stage's kernel, the values passed as float32 arrays via
``eqx.tree_at``):

- ``skeleton.threshold``: it is only compared with κ̃ (``skeletal_points``); U, κ̃ and the
  ridge maxima do not depend on it, so under the vmap they are computed once.
- ``backbone.`` max_turn, gap_turn, smoothing, min_length, reach, min_used, max_jump (the
  non-static float fields of ``BackboneParams``) through ``track_backbones``, per view.
- ``reconstruction.`` min_angle, smoothing, min_matched, max_error, max_view_error (the
  non-static float fields of ``ReconstructionParams`` but one) through ``reconstruct``.

Why it pays: one batched call runs every value. (A re-run with a new value of such a field
does not recompile either: ``track_backbones`` and ``reconstruct`` pass their float fields to
the kernel as traced scalars, :func:`octojax.params.traced_floats`.)

*Cached and re-run* (one stage call per value, on the cached outputs of the earlier stages):

- ``reconstruction.`` smoothing_2d (``_smooth_2d`` branches in Python on ``smoothing_2d <=
  0``), n_points, max_candidates, n_basis, robust_iterations and the static ``backbone.``
  fields (th_dist, gap_dist, prune_length, history, max_points, n_starts, n_points, n_basis,
  trim_ends): static — they set shapes, loop counts or a Python branch, so each value is its
  own compiled program; ``backbone.temporal`` picks a vmap or a
  scan over frames.
- ``skeleton.rtol``: the Poisson solve (``jax.jit``) already traces it, so a re-run does not
  recompile; a vmap would compile a batched solve and run every value for the tightest one's
  CG steps. ``skeleton.levels`` and ``max_steps`` are static (band layout, loop bound).
- ``segmentation.*`` (SWA, only for configs without ``masks``): host-side Python over pyramid
  levels and windows.

If a kernel turns out not to accept a traced value after all (a Python branch added later), the
stage falls back to re-running, with a warning. ``--no-vmap`` re-runs every value (same
numbers: ``tests/test_sweep.py`` checks a vmapped row against :func:`octojax.pipeline.run`).
The script runs JAX in float32, like ``octojax track``.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import difflib
import itertools
import logging
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from octojax.errors import InputError

log = logging.getLogger("octojax.sweep")

STAGES = ("silhouettes", "poisson", "points", "backbones", "reconstruction")

#: metric columns of the CSV, in order
METRICS = ("median_3d_mm", "p95_3d_mm", "median_3d_percent", "p95_3d_percent",
           "tip_median_percent", "median_2d_px", "p95_2d_px", "valid_frames")

@dataclass(frozen=True)
class Knob:
    """A sweepable config key: where it lives, its type, its stage and how it is swept."""

    name: str  # "table.key", as in the config
    table: str
    key: str
    type: type
    stage: str
    vmap: bool
    why: str


def knobs() -> dict[str, Knob]:
    """Every key of the config schema's parameter tables ([segmentation], [skeleton],
    [backbone], [reconstruction]; see :mod:`octojax.io.config`) as a :class:`Knob`."""
    from octojax.io.config import SEGMENTATION_KEYS, SKELETON_KEYS, _stage_keys
    from octojax.reconstruct import ReconstructionParams
    from octojax.segment import SWAParams
    from octojax.skeleton import BackboneParams

    out = {}

    def add(table, key, typ, stage, vmap, why):
        out[f"{table}.{key}"] = Knob(f"{table}.{key}", table, key, typ, stage, vmap, why)

    for key, typ in (SEGMENTATION_KEYS | _stage_keys(SWAParams)).items():
        add("segmentation", key, typ, "silhouettes", False, "SWA runs host-side Python")
    for key, typ in SKELETON_KEYS.items():
        if key == "threshold":
            add("skeleton", key, typ, "points", True, "compared with κ̃ only")
        elif key == "rtol":
            add("skeleton", key, typ, "poisson", False,
                "traced by jax.jit (a re-run does not recompile); a vmap runs every value "
                "for the tightest one's CG steps")
        else:
            add("skeleton", key, typ, "poisson", False, "static (band layout, loop bound)")
    for table, cls, stage in (("backbone", BackboneParams, "backbones"),
                              ("reconstruction", ReconstructionParams, "reconstruction")):
        static = {f.name for f in dataclasses.fields(cls) if f.metadata.get("static", False)}
        for key, typ in _stage_keys(cls).items():
            if key in static:
                add(table, key, typ, stage, False,
                    "static (shapes, loop counts or a Python branch)")
            else:
                add(table, key, typ, stage, typ is float, "traced float")
    add("backbone", "temporal", bool, "backbones", False, "picks a vmap or a scan over frames")
    return out


def _parse_value(text: str, knob: Knob, option: str):
    t = text.strip()
    if not t:
        raise InputError(f"{option}: an empty value for {knob.name} (a stray or trailing "
                         "comma?); give the values separated by single commas.")
    if knob.type is bool:
        if t.lower() in ("true", "1"):
            return True
        if t.lower() in ("false", "0"):
            return False
        raise InputError(f"{option}: {knob.name} is a switch; give true or false, not {t!r}.")
    if knob.type is str:
        raise InputError(f"{option}: {knob.name} takes a name (it picks a method), so it is "
                         "not swept; set it in the config.")
    try:
        number = float(t)
    except ValueError:
        raise InputError(f"{option}: {t!r} is not a number ({knob.name} takes "
                         f"{knob.type.__name__} values).") from None
    if not np.isfinite(number):
        raise InputError(f"{option}: {knob.name} must be finite; got {t!r}.")
    if knob.type is int:
        if number != int(number):
            raise InputError(f"{option}: {knob.name} takes whole numbers; got {t!r}.")
        return int(number)
    return number


def _valid_keys_listing(table: dict[str, Knob]) -> str:
    groups = {}
    for k in table.values():
        groups.setdefault(k.table, []).append(k.key)
    return "; ".join(f"[{t}] " + ", ".join(sorted(keys)) for t, keys in groups.items())


def parse_params(options: list[str], config=None) -> dict[str, list]:
    """``["skeleton.threshold=1,2", ...]`` → ``{"skeleton.threshold": [1.0, 2.0], ...}``,
    validated against the config schema (key names, value types) and, with ``config``, against
    the parameter classes' ranges (every grid point is built once). Raises
    :class:`InputError` naming the option."""
    table = knobs()
    grid: dict[str, list] = {}
    for option in options:
        where = f"--param {option}"
        name, sep, values = option.partition("=")
        name = name.strip()
        if not sep or not values.strip():
            raise InputError(f"{where}: give KEY=V1,V2,... (e.g. skeleton.threshold=1,2,3).")
        if name not in table:
            hint = difflib.get_close_matches(name, table, n=1, cutoff=0.0)
            by_key = [n for n in table if n.split(".")[-1] == name.split(".")[-1]]
            guess = " or ".join(by_key or hint[:1])  # every section that has the key
            raise InputError(f"{where}: {name!r} is not a config parameter"
                             + (f" (did you mean {guess}?)" if guess else "")
                             + f". Valid keys: {_valid_keys_listing(table)}.")
        if name in grid:
            raise InputError(f"{where}: {name} is given twice; list all its values in one "
                             "--param.")
        parsed = [_parse_value(v, table[name], where) for v in values.split(",")]
        if len(set(parsed)) != len(parsed):
            raise InputError(f"{where}: a value is repeated.")
        grid[name] = parsed
    if not grid:
        raise InputError("give at least one --param KEY=V1,V2,...")
    if config is not None:
        seg = [n for n in grid if table[n].stage == "silhouettes"]
        if seg and config.masks is not None:
            raise InputError(f"--param {seg[0]}: no effect, the config gives silhouettes "
                             "([segmentation] masks), so SWA does not run.")
        for point in grid_points(grid):
            try:
                _params_for(config, point, table)
            except (InputError, ValueError) as e:
                where = ", ".join(f"{k}={v}" for k, v in point.items())
                raise InputError(f"--param grid point {where}: {e}") from None
    return grid


def grid_points(grid: dict[str, list]) -> list[dict]:
    """The cartesian product of a grid, first parameter slowest."""
    names = list(grid)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*grid.values())]


def _apply(config, point: dict, table: dict[str, Knob]):
    """A copy of ``config`` with the grid point's values in its parameter tables."""
    tables = {t: dict(getattr(config, t)) for t in ("segmentation", "skeleton", "backbone",
                                                   "reconstruction")}
    temporal = config.temporal
    for name, value in point.items():
        k = table[name]
        if name == "backbone.temporal":
            temporal = bool(value)
        else:
            tables[k.table][k.key] = float(value) if k.type is float else value
    return dataclasses.replace(config, temporal=temporal, **tables)


def _params_for(config, point, table):
    from octojax.pipeline import PipelineParams
    from octojax.segment import segmentation_params

    cfg = _apply(config, point, table)
    segmentation_params(cfg.segmentation)
    return cfg, PipelineParams.from_config(cfg)


# ---------------------------------------------------------------------------------------------
# Stage calls. Each gets the previous stage's output, the config and parameters of one grid
# point (its re-run values), the names of the stage's vmapped fields and their value
# combinations, and returns one output per combination.


def _with(module, fields: tuple[str, ...], values: tuple):
    """``module`` with the named fields replaced (``eqx.tree_at``: no ``__check_init__``; the
    values were checked on the grid's Python floats)."""
    import equinox as eqx

    return eqx.tree_at(lambda m: tuple(getattr(m, f) for f in fields), module, values)


def _as_arrays(combos: list[tuple]) -> tuple:
    import jax.numpy as jnp

    # float32: the 2D stage's working precision; a float64 value would promote its arrays
    return tuple(jnp.asarray(col, jnp.float32) for col in zip(*combos, strict=True))


def _stage_silhouettes(prev, ctx, cfg, params, fields, combos):
    from octojax.pipeline import check_annotations, load_silhouettes

    masks = np.asarray(load_silhouettes(cfg, ctx.recording), bool)
    rig = ctx.recording.rig
    for v in range(masks.shape[0]):
        if not masks[v].any():
            raise InputError(f"the silhouettes of view {v} ({rig.names[v]}) are empty in every"
                             " frame; check the masks or the segmentation choice.")
    check_annotations(list(cfg.annotations), masks, rig.names, ctx.recording.start)
    return [masks]


def _stage_poisson(masks, ctx, cfg, params, fields, combos):
    import jax

    from octojax.skeleton import solve_poisson_stack

    U = jax.block_until_ready(solve_poisson_stack(masks, params.poisson).U)
    return [(masks, U)]


def _stage_points(prev, ctx, cfg, params, fields, combos):
    """Skeletal points as :func:`~octojax.skeleton.skeletal_points_from_masks` computes them,
    from the cached Poisson solution; vmapped over ``threshold``."""
    import jax
    import jax.numpy as jnp

    from octojax.skeleton import skeletal_measure, skeletal_points

    masks, U = prev
    shape = U.shape
    Uf = U.reshape((-1,) + shape[-2:])
    mf = jnp.asarray(masks, bool).reshape(Uf.shape)

    def at(threshold):
        return jax.vmap(lambda u, m: skeletal_points(skeletal_measure(u)[1], m, threshold,
                                                     U=u))(Uf, mf).reshape(shape)

    if not fields:
        return [(masks, np.asarray(at(params.threshold)))]
    (th,) = _as_arrays(combos)
    pts = np.asarray(jax.vmap(at)(th))
    return [(masks, p) for p in pts]


def _stage_backbones(prev, ctx, cfg, params, fields, combos):
    """2D backbones of every view (:func:`~octojax.skeleton.track_backbones`), usable curves as
    :func:`octojax.pipeline.track` keeps them; vmapped over BackboneParams float fields."""
    import jax

    from octojax.pipeline import _INVALID_2D  # the same rule as the pipeline's
    from octojax.skeleton import track_backbones

    masks, points = prev
    K = max(len(combos), 1)
    curves, valid, flags = [], [], []
    for v, note in enumerate(cfg.annotations):
        def trace(*values, v=v, note=note):
            p = _with(params.backbone, fields, values) if fields else params.backbone
            return track_backbones(points[v], masks[v], note.proximal_polygon,
                                   note.distal_polygon, p, params.temporal)

        bb = jax.vmap(trace)(*_as_arrays(combos)) if fields else jax.tree.map(
            lambda a: a[None], trace())
        curves.append(np.asarray(bb.curve))
        valid.append(np.asarray(bb.valid))
        flags.append(np.asarray(bb.flags))
    curves, valid, flags = (np.stack(a, axis=1) for a in (curves, valid, flags))  # (K, V, ...)
    usable = valid & ((flags & _INVALID_2D) == 0)[..., None]
    return [(curves[k], usable[k]) for k in range(K)]


def _stage_reconstruction(prev, ctx, cfg, params, fields, combos):
    """3D backbones (:func:`~octojax.reconstruct.reconstruct`) and their evaluation; vmapped
    over ReconstructionParams float fields."""
    import jax
    import jax.numpy as jnp

    from octojax.reconstruct import reconstruct

    curves, usable = prev
    rig = ctx.recording.rig
    x = jnp.asarray(np.where(usable[..., None], curves, 0.0))
    ok = jnp.asarray(usable)

    def build(*values):
        p = _with(params.reconstruction, fields, values) if fields else params.reconstruction
        b3 = reconstruct(rig, x, ok, p)
        return b3.points, b3.valid

    if fields:
        points3d, valid3d = (np.asarray(a) for a in jax.vmap(build)(*_as_arrays(combos)))
    else:
        points3d, valid3d = (np.asarray(a)[None] for a in build())
    T = curves.shape[1]
    frame = ctx.recording.start + np.arange(T)
    return [{"frame": frame, "points3d": points3d[k], "valid3d": valid3d[k],
             "points2d": curves, "valid2d": usable} for k in range(len(points3d))]


_STAGE_CALLS = {"silhouettes": _stage_silhouettes, "poisson": _stage_poisson,
                "points": _stage_points, "backbones": _stage_backbones,
                "reconstruction": _stage_reconstruction}


def _is_tracer_error(e: Exception) -> bool:
    import jax

    return isinstance(e, jax.errors.ConcretizationTypeError | jax.errors.TracerBoolConversionError
                      | jax.errors.TracerIntegerConversionError)


@dataclass
class _Context:
    recording: object


@dataclass
class Sweep:
    """A finished sweep: ``names`` (the swept keys, in order), ``rows`` (one dict per grid
    point: the values, :data:`METRICS`, ``seconds``, ``error``: why the point failed, else
    ""), ``results`` (per row, the arrays that :func:`octojax.metrics.evaluate` was given;
    None where it failed), ``modes`` (key → "vmap" or "rerun"),
    ``stage_calls`` (stage → number of kernel calls), ``stage_seconds`` (stage → wall time)
    and ``seconds`` (total)."""

    names: list[str]
    rows: list[dict]
    results: list[dict]
    modes: dict[str, str]
    stage_calls: dict[str, int] = field(default_factory=dict)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0


def metrics_row(report: dict) -> dict:
    """The CSV's metric columns from an :func:`octojax.metrics.evaluate` report."""
    b3 = report["backbone3d"]
    b2 = report.get("backbone2d", [])
    return {"median_3d_mm": b3["median"], "p95_3d_mm": b3["p95"],
            "median_3d_percent": b3["median_percent"], "p95_3d_percent": b3["p95_percent"],
            "tip_median_percent": report["tip"]["median_percent"],
            "median_2d_px": float(np.mean([v["median"] for v in b2])) if b2 else float("nan"),
            "p95_2d_px": float(np.mean([v["p95"] for v in b2])) if b2 else float("nan"),
            "valid_frames": report["valid_frames"]}


def _where(point: dict) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in point.items())


def _reason(stage: str, e: Exception) -> str:
    what = " ".join(str(e).split())
    return f"{stage}: " + (what if isinstance(e, InputError) else f"{type(e).__name__}: {what}")


def sweep(config, truth: dict, grid: dict[str, list], vmap: bool = True,
          csv_path: Path | None = None) -> Sweep:
    """Evaluate the pipeline at every point of ``grid`` (key → values, as
    :func:`parse_params` gives it) on the recording of ``config`` (a loaded
    :class:`~octojax.io.config.Config`) against ``truth`` (backbone3d, backbone2d as
    ``octojax synth`` writes them). ``vmap=False`` re-runs each value instead of vmapping
    (the module docstring says which keys are vmapped). A grid point whose stage call fails
    gets a row of NaN metrics and the reason in ``error``, and the sweep goes on (it raises
    only when every point failed). With ``csv_path``, the CSV is rewritten as rows finish,
    so an interrupted sweep keeps them. Changes no global JAX setting."""
    from octojax.metrics import evaluate
    from octojax.pipeline import load_recording

    table = knobs()
    names = list(grid)
    points = grid_points(grid)
    modes = {n: "vmap" if (vmap and table[n].vmap) else "rerun" for n in names}
    ctx = _Context(load_recording(config))
    truth = {k: truth[k] for k in ("backbone3d", "backbone2d") if k in truth}
    seconds = np.zeros(len(points))
    calls, stage_seconds = {}, {}
    cache: dict = {(): None}  # upstream key → the previous stage's output
    rows: list = [None] * len(points)
    results: list = [None] * len(points)
    errors: list[Exception] = []

    def finish(i, result, error=""):
        """Row ``i`` once its last stage ran (or a stage failed); the CSV so far rewritten."""
        t0 = time.perf_counter()
        if result is None:
            metrics = dict.fromkeys(METRICS, float("nan")) | {"valid_frames": 0.0}
        else:
            metrics = metrics_row(evaluate(result, truth))
        seconds[i] += time.perf_counter() - t0
        rows[i] = dict(points[i]) | metrics | {"seconds": float(seconds[i]), "error": error}
        results[i] = result
        if csv_path is not None:
            write_csv(Sweep(names, [r for r in rows if r is not None], [], modes), csv_path)

    if csv_path is not None:
        write_csv(Sweep(names, [], [], modes), csv_path)  # not an earlier sweep's table

    def key(point, stages):
        return tuple((n, point[n]) for n in names if table[n].stage in stages)

    for s, stage in enumerate(STAGES):
        here = [n for n in names if table[n].stage == stage]
        batched = [n for n in here if modes[n] == "vmap"]
        groups: dict = {}
        for i, point in enumerate(points):
            g = (key(point, STAGES[:s]), tuple((n, point[n]) for n in here if n not in batched))
            groups.setdefault(g, []).append(i)
        new_cache = {}
        for (up, _), idx in groups.items():
            if up not in cache:  # an earlier stage failed for these points
                continue
            combos = list(dict.fromkeys(tuple(points[i][n] for n in batched) for i in idx))
            cfg, params = _params_for(config, points[idx[0]], table)
            fields = tuple(table[n].key for n in batched)
            t0 = time.perf_counter()
            log.info("%s%s", stage, "".join(f", {n}={points[idx[0]][n]}" for n in names
                                            if table[n].stage in STAGES[:s + 1]
                                            and n not in batched)
                     + (f" (vmap over {len(combos)} value(s) of {', '.join(batched)})"
                        if batched else ""))

            def call(cfg, params, fields, combos, stage=stage, prev=cache[up]):
                outs = _STAGE_CALLS[stage](prev, ctx, cfg, params, fields, combos)
                calls[stage] = calls.get(stage, 0) + 1
                return outs

            try:
                outs = call(cfg, params, fields, combos)
            except Exception as e:
                if not batched:
                    outs = [e]
                else:
                    if _is_tracer_error(e):
                        log.warning("%s: the kernel does not take %s as a traced value (%s); "
                                    "re-running each value", stage, ", ".join(batched),
                                    type(e).__name__)
                    else:  # find the value(s) that fail
                        log.warning("%s: the vmapped call failed (%s); re-running each value",
                                    stage, _reason(stage, e))
                    outs = []
                    for combo in combos:
                        point = dict(points[idx[0]]) | dict(zip(batched, combo, strict=True))
                        cfg, params = _params_for(config, point, table)
                        try:
                            outs += call(cfg, params, (), [])
                        except Exception as e1:
                            outs.append(e1)
            dt = time.perf_counter() - t0
            seconds[idx] += dt / len(idx)
            stage_seconds[stage] = stage_seconds.get(stage, 0.0) + dt
            for combo, out in zip(combos, outs, strict=True):
                point = dict(points[idx[0]]) | dict(zip(batched, combo, strict=True))
                k = key(point, STAGES[:s + 1])
                mine = [i for i in idx if key(points[i], STAGES[:s + 1]) == k]
                if isinstance(out, Exception):
                    errors.append(out)
                    log.warning("grid point(s) %s failed: %s", "; ".join(
                        _where(points[i]) for i in mine), _reason(stage, out))
                    for i in mine:
                        finish(i, None, _reason(stage, out))
                    continue
                new_cache[k] = out
                if s == len(STAGES) - 1:
                    for i in mine:
                        finish(i, out)
        cache = new_cache

    if errors and all(row["error"] for row in rows):
        raise errors[0]  # nothing worked: a mistake of the config, not of a value
    return Sweep(names, rows, results, modes, calls, stage_seconds, float(seconds.sum()))


# ---------------------------------------------------------------------------------------------
# Output: CSV, plot, printed table


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def write_csv(result: Sweep, path: Path) -> Path:
    """``sweep.csv``: one row per grid point; columns: the swept keys, :data:`METRICS`,
    seconds, error."""
    path.parent.mkdir(parents=True, exist_ok=True)
    columns = [*result.names, *METRICS, "seconds", "error"]
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for row in result.rows:
            w.writerow([_fmt(row[c]) for c in columns])
    return path


#: what the plot shows per row of panels: (column, label, scale, fixed y range or None)
PLOTTED = (("median_3d_percent", "3D error, median (% of length)", 1.0, None),
           ("p95_3d_percent", "3D error, p95 (% of length)", 1.0, None),
           ("tip_median_percent", "tip error, median (% of length)", 1.0, None),
           ("median_2d_px", "2D backbone error, median (px)", 1.0, None),
           ("valid_frames", "valid frames (%)", 100.0, (0.0, 100.0)))


def _short(name: str, names: list[str]) -> str:
    """The key without its table, unless another swept key has the same one."""
    key = name.split(".")[-1]
    return key if sum(n.split(".")[-1] == key for n in names) == 1 else name


def _series(result: Sweep, name: str, column: str, scale: float, max_lines: int = 8):
    """Lines of one panel: per combination of the other swept keys, (label, xs, ys), sorted by
    x; with more than ``max_lines`` combinations, their median (label "median of N") with
    the min and max as a band."""
    others = [n for n in result.names if n != name]
    lines: dict = {}
    for row in result.rows:
        lines.setdefault(tuple(row[o] for o in others), []).append(
            (float(row[name]), float(row[column]) * scale))
    out = []
    for combo, pts in lines.items():
        pts.sort()
        label = ", ".join(f"{_short(o, result.names)}={_fmt(v)}"
                          for o, v in zip(others, combo, strict=True))
        out.append((label or "", np.array([p[0] for p in pts]), np.array([p[1] for p in pts]),
                    None))
    if len(out) <= max_lines:
        return out
    xs = np.unique(np.concatenate([s[1] for s in out]))
    ys = np.full((len(out), len(xs)), np.nan)
    for j, s in enumerate(out):
        ys[j, np.searchsorted(xs, s[1])] = s[2]
    with np.errstate(all="ignore"):
        band = (np.nanmin(ys, 0), np.nanmax(ys, 0))
        return [(f"median of {len(out)}", xs, np.nanmedian(ys, 0), band)]


def _log_x(xs) -> bool:
    xs = np.asarray(xs, float)
    return bool(np.all(xs > 0) and xs.max() / xs.min() >= 20)


def plot(result: Sweep, path: Path, backend: str = "auto") -> Path:
    """``sweep.png``: one column of panels per swept key (x: its values), one row per
    :data:`PLOTTED` figure. ``backend``: "matplotlib", "opencv" or "auto" (matplotlib when
    installed)."""
    if backend == "auto":
        try:
            import matplotlib  # noqa: F401

            backend = "matplotlib"
        except ImportError:
            backend = "opencv"
    path.parent.mkdir(parents=True, exist_ok=True)
    if backend == "matplotlib":
        return _plot_matplotlib(result, path)
    if backend == "opencv":
        return _plot_opencv(result, path)
    raise InputError(f"plot backend must be auto, matplotlib or opencv; got {backend!r}.")


def _plot_matplotlib(result: Sweep, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    P = len(result.names)
    fig = Figure(figsize=(4.2 * P, 2.4 * len(PLOTTED)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(PLOTTED), P, squeeze=False, sharex="col")
    for c, name in enumerate(result.names):
        for r, (column, label, scale, fixed) in enumerate(PLOTTED):
            ax = axes[r, c]
            for j, (lab, xs, ys, band) in enumerate(_series(result, name, column, scale)):
                ax.plot(xs, ys, "o-", label=lab or None, markersize=max(6 - j, 2),
                        linewidth=2 if j == 0 else 1.3)
                if band is not None:
                    ax.fill_between(xs, *band, alpha=0.2)
            if _log_x(np.asarray([row[name] for row in result.rows], float)):
                ax.set_xscale("log")
            if fixed is not None:
                ax.set_ylim(fixed[0] - 5, fixed[1] + 5)
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
            if r == len(PLOTTED) - 1:
                ax.set_xlabel(name)
            if r == 0 and any(sr[0] for sr in _series(result, name, column, scale)):
                ax.legend(fontsize=7)
    fig.savefig(path, dpi=100)
    return path


_COLORS = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127))  # BGR, matplotlib's tab10


def _ticks(lo: float, hi: float, n: int = 4) -> np.ndarray:
    span = hi - lo
    step = 10 ** np.floor(np.log10(span / n))
    for m in (1, 2, 5, 10):
        if span / (m * step) <= n:
            step *= m
            break
    ticks = np.arange(np.ceil(lo / step) * step, hi + 1e-9 * span, step)
    return np.where(np.abs(ticks) < 1e-9 * span, 0.0, ticks)  # no "-0"


def _plot_opencv(result: Sweep, path: Path) -> Path:
    import cv2

    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (200, 200, 200)
    pw, ph = 440, 230  # panel
    left, top, bottom = 70, 34, 46  # margins inside a panel
    P, R = len(result.names), len(PLOTTED)
    legend = {}
    for name in result.names:
        for s in _series(result, name, PLOTTED[0][0], 1.0):
            if s[0]:
                legend.setdefault(name, []).append(s[0])
    leg_h = 18 * max((len(v) for v in legend.values()), default=0) + (10 if legend else 0)
    img = np.full((ph * R + leg_h + 10, pw * P, 3), 255, np.uint8)
    for c, name in enumerate(result.names):
        values = np.asarray([row[name] for row in result.rows], float)
        logx = _log_x(values)
        tx = np.log10 if logx else (lambda a: np.asarray(a, float))
        x_lo, x_hi = float(tx(values.min())), float(tx(values.max()))
        if x_hi == x_lo:
            x_lo, x_hi = x_lo - 1, x_hi + 1
        for r, (column, label, scale, fixed) in enumerate(PLOTTED):
            x0, y0 = c * pw + left, r * ph + top
            w, h = pw - left - 16, ph - top - bottom
            series = _series(result, name, column, scale)
            ys_all = np.concatenate([s[2] for s in series] + [b for s in series if s[3]
                                                              for b in s[3]])
            ys_all = ys_all[np.isfinite(ys_all)]
            cv2.putText(img, label, (c * pw + 10, r * ph + 20), font, 0.45, black, 1,
                        cv2.LINE_AA)
            cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), black, 1)
            if ys_all.size == 0:
                cv2.putText(img, "no data", (x0 + w // 3, y0 + h // 2), font, 0.5, black, 1,
                            cv2.LINE_AA)
                continue
            y_lo, y_hi = fixed or (float(ys_all.min()), float(ys_all.max()))
            pad = 0.08 * (y_hi - y_lo) if y_hi > y_lo else max(abs(y_hi) * 0.1, 1e-3)
            y_lo, y_hi = y_lo - pad, y_hi + pad

            def to_px(xv, yv, x0=x0, y0=y0, w=w, h=h, y_lo=y_lo, y_hi=y_hi, tx=tx,
                      x_lo=x_lo, x_hi=x_hi):
                u = (tx(xv) - x_lo) / (x_hi - x_lo)
                return (int(round(x0 + 10 + u * (w - 20))),
                        int(round(y0 + h - (yv - y_lo) / (y_hi - y_lo) * h)))

            for t in _ticks(y_lo, y_hi):
                _, py = to_px(values.min(), t)
                cv2.line(img, (x0, py), (x0 + w, py), grey, 1)
                cv2.putText(img, f"{t:g}", (c * pw + 6, py + 4), font, 0.38, black, 1,
                            cv2.LINE_AA)
            for v in np.unique(values):
                px, _ = to_px(v, y_lo)
                cv2.line(img, (px, y0 + h), (px, y0 + h + 4), black, 1)
                cv2.putText(img, f"{v:g}", (px - 10, y0 + h + 17), font, 0.38, black, 1,
                            cv2.LINE_AA)
            if r == R - 1:
                cv2.putText(img, name + (" (log)" if logx else ""), (x0 + w // 3, y0 + h + 36),
                            font, 0.45, black, 1, cv2.LINE_AA)
            for j, (_, xs, ys, band) in enumerate(series):
                color = _COLORS[j % len(_COLORS)]
                pts = [to_px(xv, yv) if np.isfinite(yv) else None for xv, yv in zip(xs, ys,
                                                                                    strict=True)]
                # later lines thinner, so that a line hidden under another one shows
                for a, b in itertools.pairwise(pts):
                    if a and b:
                        cv2.line(img, a, b, color, 3 if j == 0 else 2, cv2.LINE_AA)
                for p in pts:
                    if p:
                        cv2.circle(img, p, max(6 - j, 2), color, -1, cv2.LINE_AA)
                if band is not None:
                    for xv, lo, hi in zip(xs, *band, strict=True):
                        if np.isfinite(lo) and np.isfinite(hi):
                            cv2.line(img, to_px(xv, lo), to_px(xv, hi), color, 1)
        for j, lab in enumerate(legend.get(name, [])):
            y = ph * R + 14 + 18 * j
            color = _COLORS[j % len(_COLORS)]
            cv2.line(img, (c * pw + left, y - 4), (c * pw + left + 24, y - 4), color,
                     3 if j == 0 else 2)
            cv2.putText(img, lab, (c * pw + left + 32, y), font, 0.42, black, 1, cv2.LINE_AA)
    if not cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise InputError(f"{path}: could not write the plot.")
    return path


def print_table(result: Sweep, file=sys.stdout) -> None:
    """The CSV as a Markdown table (errors in % of the true arm length, 2D in px)."""
    head = [*result.names, "median 3D %", "p95 3D %", "tip %", "median 2D px", "valid %",
            "s"]
    print("| " + " | ".join(head) + " |", file=file)
    print("|" + "|".join("---:" for _ in head) + "|", file=file)
    for row in result.rows:
        cells = [_fmt(row[n]) for n in result.names]
        cells += [f"{row[c]:.3f}" for c in ("median_3d_percent", "p95_3d_percent",
                                            "tip_median_percent", "median_2d_px")]
        cells += [f"{100 * row['valid_frames']:.0f}", f"{row['seconds']:.1f}"]
        print("| " + " | ".join(cells) + " |", file=file)


# ---------------------------------------------------------------------------------------------
# Command line


def write_synthetic(out: Path, preset: str = "reach", difficulty: str = "medium",
                    frames: int = 4, seed: int = 0) -> Path:
    """Render ``make_scene(preset, difficulty, views=2, frames, seed)`` into ``out`` as
    ``octojax demo`` does (recording, truth.npz, config with the renderer's silhouettes as
    ``[segmentation] masks``); returns the config's path."""
    import tomlkit

    from octojax.io import write_npz
    from octojax.io.scene import write_scene
    from octojax.synth import make_scene

    scene = make_scene(preset, difficulty, views=2, frames=frames, seed=seed)
    files = write_scene(scene, out)
    masks = [write_npz(out / f"masks_{name}.npz", masks=scene.masks[v]).name
             for v, name in enumerate(scene.rig.names)]
    cfg = files["config"]
    doc = tomlkit.parse(cfg.read_text(encoding="utf-8"))
    seg = tomlkit.table()
    seg.add("masks", masks)
    doc.add("segmentation", seg)
    cfg.write_text(tomlkit.dumps(doc), encoding="utf-8")
    return cfg


def command(argv: list[str] | None = None) -> Sweep:
    """The command line's work (see the module docstring): parse, render when asked, sweep,
    write ``sweep.csv`` and ``sweep.png`` into ``--out``, print the table; returns the
    :class:`Sweep`. A user mistake raises :class:`InputError`. Sets JAX to float32."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config", nargs="?", help="an octojax track config with truth.npz beside "
                    "it, or `demo` to render a small synthetic recording first")
    ap.add_argument("--param", action="append", default=[], metavar="TABLE.KEY=V1,V2,...",
                    help="a config key and its values; repeat for a grid (cartesian product)")
    ap.add_argument("--synthetic", metavar="PRESET", help="render this movement preset "
                    "(reach, curl, swing, ...) first, as `demo` does")
    ap.add_argument("--frames", type=int, default=4, help="frames of the synthetic recording")
    ap.add_argument("--difficulty", default="medium")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--truth", type=Path, help="ground truth (default: truth.npz beside CONFIG)")
    ap.add_argument("--out", type=Path, default=Path("out/sweep"), help="output folder")
    ap.add_argument("--no-vmap", action="store_true", help="re-run every value (for timing)")
    ap.add_argument("--plot", choices=("auto", "matplotlib", "opencv"), default="auto")
    args = ap.parse_args(argv)

    import jax

    from octojax.io.config import load_config

    jax.config.update("jax_enable_x64", False)  # float32, as `octojax track` runs
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    logging.getLogger("jax._src.xla_bridge").setLevel(logging.WARNING)
    parse_params(args.param)  # names and numbers first: a typo costs no rendering
    if args.synthetic or args.config == "demo":
        if args.synthetic and args.config not in (None, "demo"):
            raise InputError("give CONFIG or --synthetic PRESET, not both.")
        preset = args.synthetic or "reach"
        log.info("rendering %s (%s), 2 views x %d frames, seed %d", preset,
                 args.difficulty, args.frames, args.seed)
        cfg_path = write_synthetic(args.out / "scene", preset, args.difficulty,
                                   args.frames, args.seed)
    elif args.config is None:
        raise InputError("give CONFIG (a track config with truth.npz beside it), `demo`, "
                         "or --synthetic PRESET.")
    else:
        cfg_path = Path(args.config)
    config = load_config(cfg_path)
    truth_path = args.truth or cfg_path.parent / "truth.npz"
    if not truth_path.is_file():
        raise InputError(f"{truth_path}: no ground truth; a sweep measures accuracy, so "
                         "give --truth FILE (as `octojax synth` writes it).")
    grid = parse_params(args.param, config)
    csv_path = args.out / "sweep.csv"
    (args.out / "sweep.png").unlink(missing_ok=True)  # not an earlier sweep's plot
    result = sweep(config, dict(np.load(truth_path)), grid, vmap=not args.no_vmap,
                   csv_path=csv_path)
    png = plot(result, args.out / "sweep.png", args.plot)
    T = len(next(r for r in result.results if r is not None)["frame"])
    print(f"\n{cfg_path}: {len(result.rows)} grid points, {T} frames, "
          f"{result.seconds:.1f} s in all (compiling included); stage calls (seconds): "
          + ", ".join(f"{k} {v} ({result.stage_seconds[k]:.1f})"
                      for k, v in result.stage_calls.items()))
    for n in result.names:
        print(f"  {n}: {result.modes[n]} ({knobs()[n].why})")
    print()
    print_table(result)
    for row in result.rows:
        if row["error"]:
            print(f"failed: {_where({n: row[n] for n in result.names})}: {row['error']}")
    print(f"\nwrote {csv_path}\n      {png}")
    return result


def main(argv: list[str] | None = None) -> int:
    """:func:`command`; exit status 2 with one message on a user mistake."""
    try:
        command(argv)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
