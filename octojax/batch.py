"""Runs over datasets: ``octojax track`` on every recording of a folder or a manifest CSV,
locally or on a Dask cluster (``octojax batch DATASET --out OUT``).

A dataset is either a folder whose sub-folders each hold a recording's ``config.toml``, or a
manifest CSV with a ``config`` column (paths relative to the CSV's folder) and an optional
``name`` column (:func:`find_recordings`). :func:`run_batch` runs one task per recording; each
writes ``OUT/<name>/`` exactly as ``octojax track`` does (:func:`track_config`, the command's
own code path), plus ``evaluation.json`` when a ground truth ``truth.npz`` lies beside the
config, and last ``done.json``, the marker of a completed result. ``OUT/summary.csv`` has one
row per recording (:data:`SUMMARY_COLUMNS`), written before any work with "pending" rows and
rewritten as each one finishes.

Where the tasks run:

* locally (the default), ``workers`` = 1: one after another in this process. One JAX process
  already spreads a recording over all CPU cores (XLA's threads), and on a GPU each process
  claims most of its memory, so more processes rarely help; in one process a batch of
  recordings of one size also compiles the kernels once, not once per recording.
* locally, ``workers`` = N > 1: N processes (``concurrent.futures.ProcessPoolExecutor``,
  started with "spawn": JAX is not fork-safe), for many short recordings on a machine with many
  cores. Plain processes, not a Dask ``LocalCluster``, so that a local run needs no dependency
  beyond octojax's own. Each starts by importing the calling script: call ``run_batch`` under
  ``if __name__ == "__main__":`` there (without, the workers refuse, naming it).
* on a Dask cluster (``scheduler``: an address such as ``"tcp://host:8786"``, a
  ``distributed.Client`` or a cluster object such as :func:`slurm_cluster`'s): one Dask task per
  recording. Workers need octojax installed and OUT on a file system they share with this
  machine. Dask is optional: ``pip install "octojax[cluster]"``.

Every task turns on JAX's persistent compilation cache in its process first
(:func:`worker_compilation_cache`: ``OCTOJAX_JAX_CACHE`` or ``~/.cache/octojax/jax``), so the
processes of one machine, or of a cluster sharing a home folder, compile each size once.

Resuming: a recording whose folder holds ``done.json`` for the same config (its path and, for
markers that record it, the SHA-256 of its bytes) is skipped (unless ``force``); the
marker is written only after every other file, and removed before a recording is (re)run, so a
run interrupted at any point never leaves a folder that looks complete. Failures: whatever goes
wrong in one recording (a user mistake in its config, a missing video, a bug) is recorded with
its message in the summary and the traceback in ``OUT/<name>/error.txt``; the other recordings
go on. Mistakes in the dataset itself (a missing folder, a manifest without a ``config``
column, two recordings of one name, or of names differing only in case, OUT a file) stop
before any work with one :class:`~octojax.errors.InputError`.

Each task runs in float32, as ``octojax track`` does, whatever the worker's global JAX setting
(a thread-local ``jax.enable_x64(False)``). A process runs one task at a time, even a Dask
worker with several threads: two JAX computations running at once in one process can deadlock
XLA's CPU thread pool (both of its threads waiting inside batched LAPACK calls; seen on a
2-core machine), and one recording already keeps every core busy. This module writes files but
prints nothing: progress goes through callbacks.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import shutil
import threading
import time
import traceback as tb
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from octojax.errors import InputError
from octojax.io.arrays import json_text
from octojax.io.results import check_output_folder, write_replacing
from octojax.pipeline import track_config

#: the marker of a completed result in ``OUT/<name>/``, written last
DONE = "done.json"
#: the summary file in ``OUT``
SUMMARY = "summary.csv"
#: accuracy columns of the summary: (column, key of evaluate()'s report, key inside it)
_ACCURACY = (
    ("median_3d_mm", "backbone3d", "median"),
    ("p95_3d_mm", "backbone3d", "p95"),
    ("median_3d_percent", "backbone3d", "median_percent"),
    ("p95_3d_percent", "backbone3d", "p95_percent"),
    ("tip_median_mm", "tip", "median"),
)
#: one recording at a time per process: XLA's CPU runtime can deadlock when two threads run
#: computations at once (both intra-op pool threads waiting in batched LAPACK calls; seen with
#: jaxlib 0.10.2 on 2 cores, a batched jnp.linalg.solve in two threads suffices)
_ONE_AT_A_TIME = threading.Lock()
#: columns of ``OUT/summary.csv``
SUMMARY_COLUMNS = ("name", "config", "status", "error", "frames", "valid_frames",
                   *(c for c, _, _ in _ACCURACY), "wall_s", "track_s", "compile_s")
_CLUSTER_EXTRA = 'pip install "octojax[cluster]"'

Progress = Callable[[str, int, int], None]  # (stage, done, total), as the pipeline's


@dataclass(frozen=True)
class BatchItem:
    """One recording of a dataset: ``name`` (its output folder ``OUT/<name>``) and the
    absolute path of its ``config``."""

    name: str
    config: Path


@dataclass(frozen=True)
class BatchRecord:
    """What became of one recording; one row of ``summary.csv``.

    status : "ok" (tracked now), "skipped" (a completed result was already there; the figures
    are that run's), "failed" (``error`` says why, ``traceback`` where) or, in the summary of
    a batch still running or interrupted, "pending" (not finished). frames,
    valid_frames : frames tracked and those with a 3D backbone. accuracy : the
    :data:`SUMMARY_COLUMNS` accuracy figures against ``truth.npz`` beside the config (world
    units, % of the true arm length), empty without a truth. wall_s : seconds for the whole
    task (read, track, write, evaluate); track_s, compile_s : the pipeline's total and the part
    JAX spent compiling.
    """

    name: str
    config: Path
    status: str
    error: str = ""
    frames: int | None = None
    valid_frames: int | None = None
    accuracy: dict[str, float] = field(default_factory=dict)
    wall_s: float | None = None
    track_s: float | None = None
    compile_s: float | None = None
    traceback: str = ""

    def row(self) -> dict[str, str]:
        """The summary CSV row: {column: text}, empty where there is no value."""
        def fmt(v, nd):
            return "" if v is None else f"{v:.{nd}f}"

        row = {"name": self.name, "config": str(self.config), "status": self.status,
               "error": " ".join(self.error.split()),
               "frames": "" if self.frames is None else str(self.frames),
               "valid_frames": "" if self.valid_frames is None else str(self.valid_frames)}
        row |= {c: fmt(self.accuracy.get(c), 4) for c, _, _ in _ACCURACY}
        row |= {k: fmt(getattr(self, k), 2) for k in ("wall_s", "track_s", "compile_s")}
        return row


def _dataset_help() -> str:
    return ("give a folder of recordings (each a sub-folder with a config.toml) or a manifest "
            "CSV with a `config` column")


def _default_name(config: Path) -> str:
    return config.parent.name if config.stem == "config" else config.stem


def _read_manifest(path: Path) -> list[BatchItem]:
    try:
        return _read_manifest_rows(path)
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: the manifest is not UTF-8 text ({e.reason} at byte "
                         f"{e.start}); save it as UTF-8 (in a spreadsheet: \"CSV UTF-8\")."
                         ) from None


def _read_manifest_rows(path: Path) -> list[BatchItem]:
    with path.open(newline="", encoding="utf-8-sig") as fh:
        reader = csv.DictReader(fh)
        columns = [c.strip() for c in reader.fieldnames or []]
        if "config" not in columns:
            raise InputError(f"{path}: the manifest has no `config` column (columns: "
                             f"{', '.join(columns) or 'none'}); its first line must name the "
                             "columns, e.g. `name,config`, one recording per line below.")
        items = []
        for row in reader:
            row = {(k or "").strip(): (v or "").strip() for k, v in row.items()
                   if isinstance(v, str) or v is None}
            where = f"{path}, line {reader.line_num}"
            if not row.get("config"):
                raise InputError(f"{where}: empty `config`; give the path of the recording's "
                                 "config.toml (relative to the manifest's folder).")
            config = Path(row["config"]).expanduser()
            config = (config if config.is_absolute() else path.parent / config).resolve()
            name = row.get("name") or _default_name(config)
            if name in (".", "..") or "/" in name or "\\" in name or name.startswith("."):
                raise InputError(f"{where}: the name {name!r} is not a plain folder name; "
                                 "give a `name` without '/', '\\' or a leading '.'.")
            if name == SUMMARY:
                raise InputError(f"{where}: the name {name!r} is the batch's summary file; "
                                 "give the recording another `name`.")
            items.append(BatchItem(name, config))
    if not items:
        raise InputError(f"{path}: the manifest lists no recordings; add one line per "
                         "recording under the header (`name,config`).")
    return items


def find_recordings(dataset: str | Path) -> list[BatchItem]:
    """The recordings of a dataset, in order: a folder's sub-folders holding a
    ``config.toml`` (sorted by name; the name is the sub-folder's), or the rows of a manifest
    CSV (``config`` relative to the CSV's folder; ``name`` optional, by default the config's
    folder name, or the file's stem when it is not called config.toml).

    Raises :class:`InputError` for a missing dataset, a folder without recordings, a manifest
    without a ``config`` column or rows or not UTF-8, and two recordings with one name (or
    names differing only in case: one folder on macOS's and Windows' file systems).
    """
    path = Path(dataset).expanduser()
    if not path.exists():
        raise InputError(f"{path}: dataset not found; {_dataset_help()}.")
    if path.is_dir():
        items = [BatchItem(p.name, (p / "config.toml").resolve()) for p in sorted(path.iterdir())
                 if p.is_dir() and not p.name.startswith(".") and (p / "config.toml").is_file()]
        if not items:
            hint = (" It is one recording itself: run `octojax track` on its config, or give the"
                    " folder above it." if (path / "config.toml").is_file() else "")
            raise InputError(f"{path}: no recordings here (no sub-folder holds a config.toml);"
                             f" {_dataset_help()}.{hint}")
    elif path.suffix.lower() == ".csv":
        items = _read_manifest(path)
    else:
        raise InputError(f"{path}: not a folder or a .csv manifest; {_dataset_help()}.")
    # names differing only in case are one folder on macOS's and Windows' file systems
    seen: dict[str, BatchItem] = {}
    for item in items:
        other = seen.setdefault(item.name.casefold(), item)
        if other is not item:
            names = (repr(item.name) if other.name == item.name
                     else f"{other.name!r} and {item.name!r} (one folder where case is ignored)")
            raise InputError(f"{path}: two recordings are named {names} ({other.config}"
                             f" and {item.config}); their outputs would overwrite each other. "
                             "Give each a distinct value in a `name` column.")
    return items


def _completed(item: BatchItem, out: Path) -> BatchRecord | None:
    """The record of a completed result in ``out/<name>/`` (status "skipped"), else None."""
    try:
        done = json.loads((out / item.name / DONE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(done, dict) or done.get("status") != "ok":
        return None
    # done for this config, as it is now (markers written before the digest: the path alone)
    digest = _digest(item.config)
    if done.get("config") != str(item.config) or done.get("config_sha256", digest) != digest:
        return None
    keep = {k: done.get(k) for k in ("frames", "valid_frames", "wall_s", "track_s", "compile_s")}
    # json_text wrote an undefined figure (NaN: no valid point) as null: NaN again, as the
    # "ok" record had it
    accuracy = {k: float("nan") if v is None else v
                for k, v in (done.get("accuracy") or {}).items()}
    return BatchRecord(item.name, item.config, "skipped", accuracy=accuracy, **keep)


def _digest(config: Path) -> str | None:
    """The SHA-256 of a config file's bytes (None when it cannot be read)."""
    try:
        return hashlib.sha256(config.read_bytes()).hexdigest()
    except OSError:
        return None


def _accuracy(item: BatchItem, folder: Path) -> dict[str, float]:
    """evaluate() against truth.npz beside the config (as `octojax evaluate` does, writing
    evaluation.json); {} when there is no truth."""
    from octojax.io import read_npz
    from octojax.io.results import read_result
    from octojax.metrics import evaluate

    truth_path = item.config.parent / "truth.npz"
    if not truth_path.is_file():
        return {}
    truth = read_npz(truth_path, required=("backbone3d",))
    try:
        report = evaluate(read_result(folder), truth)
    except ValueError as e:
        raise InputError(f"{truth_path}: {e}") from None
    (folder / "evaluation.json").write_text(json_text(report) + "\n", encoding="utf-8")
    return {c: float(report[part][key]) for c, part, key in _ACCURACY}


def _run_task(item: BatchItem, out: Path, report: bool = True) -> BatchRecord:
    """Track one recording into ``out/<name>/``; never raises for the recording's own errors
    (one Dask or process-pool task). One task at a time per process (see the module
    docstring)."""
    with _ONE_AT_A_TIME:
        worker_compilation_cache()
        return _track_one(item, out, report)


def worker_compilation_cache() -> str | None:
    """JAX's persistent compilation cache in this process, as ``octojax`` commands have it
    (:mod:`octojax.io.jax_cache`), unless one is set already: spawned processes and Dask
    workers start without it, and would otherwise compile every kernel afresh. Recordings of
    one size then compile once per machine (per shared cache folder). Returns the folder."""
    import jax

    from octojax.io.jax_cache import enable_compilation_cache

    if jax.config.jax_compilation_cache_dir is None:
        enable_compilation_cache()
    return jax.config.jax_compilation_cache_dir


def _track_one(item: BatchItem, out: Path, report: bool = True) -> BatchRecord:
    import jax

    t0 = time.perf_counter()
    folder = out / item.name
    try:
        folder.mkdir(parents=True, exist_ok=True)
        for stale in (DONE, "evaluation.json", "error.txt"):
            (folder / stale).unlink(missing_ok=True)
        with jax.enable_x64(False):  # as `octojax track` runs, whatever this worker's setting
            result, _ = track_config(item.config, folder, report=report)
        accuracy = _accuracy(item, folder)
        record = BatchRecord(item.name, item.config, "ok", frames=len(result.frame),
                             valid_frames=int(result.valid_frames.sum()), accuracy=accuracy,
                             wall_s=time.perf_counter() - t0,
                             track_s=float(result.timings["total_wall_s"]),
                             compile_s=float(result.timings["total_compile_s"]))
        done = asdict(record) | {"config": str(item.config),
                                 "config_sha256": _digest(item.config),
                                 "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        write_replacing(folder / DONE, lambda f: f.write_text(json_text(done) + "\n",
                                                              encoding="utf-8"))
        return record
    except Exception as e:  # a batch goes on whatever one recording does
        message = str(e) if isinstance(e, InputError) else f"{type(e).__name__}: {e}"
        trace = tb.format_exc()
        try:
            (folder / "error.txt").write_text(f"{item.config}\n{trace}", encoding="utf-8")
        except OSError:
            pass
        return BatchRecord(item.name, item.config, "failed", error=message,
                           wall_s=time.perf_counter() - t0, traceback=trace)


_BROKEN_POOL = (
    "a worker process died (killed, out of memory, or a script calling run_batch without "
    "an `if __name__ == \"__main__\":` guard: see the workers' errors above), and every "
    "recording not finished by then fails with it; run the batch again, the completed ones "
    "are skipped")


def _lost(item: BatchItem, e: BaseException, where: str, hint: str = "") -> BatchRecord:
    """The record of a task whose worker died or could not run it."""
    return BatchRecord(item.name, item.config, "failed",
                       error=f"{where} running it failed ({type(e).__name__}: {e})"
                       + (f": {hint}" if hint else ""),
                       traceback="".join(tb.format_exception(e)))


def _write_summary(path: Path, records: list[BatchRecord]) -> None:
    def write(tmp):  # a temporary file of its own: another batch writing into this folder at
        # the same time cannot move (or overwrite) this one's half-written summary
        with tmp.open("w", newline="", encoding="utf-8") as fh:
            w = csv.DictWriter(fh, fieldnames=SUMMARY_COLUMNS)
            w.writeheader()
            for r in records:
                w.writerow(r.row())

    write_replacing(path, write)


def _import_distributed():
    try:
        import distributed
    except ImportError:
        raise InputError("running on a Dask cluster needs Dask's distributed scheduler, which "
                         f"is not installed; install the cluster extra: {_CLUSTER_EXTRA}"
                         ) from None
    return distributed


_NO_MAIN_GUARD = (
    "run_batch(workers > 1) ran again inside one of its worker processes: they start by "
    "importing the script that calls it, which then calls it again. Put the call under "
    "`if __name__ == \"__main__\":` in that script.")


def _in_spawned_start() -> bool:
    """Whether this is a spawned process still importing its parent's main script (the test
    multiprocessing makes before refusing to start processes then)."""
    import multiprocessing

    return bool(getattr(multiprocessing.current_process(), "_inheriting", False))


def _run_local(pending, out: Path, workers: int, report, pictures: bool) -> None:
    if workers == 1:
        for i, item in pending:
            report(i, _run_task(item, out, pictures))
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_run_task, item, out, pictures): (i, item)
                   for i, item in pending}
        try:
            for fut in as_completed(futures):
                i, item = futures[fut]
                try:
                    record = fut.result()
                except BrokenProcessPool as e:  # every task not finished fails with it
                    record = _lost(item, e, "the worker process", _BROKEN_POOL)
                except Exception as e:  # the task could not be sent or its result returned
                    record = _lost(item, e, "the worker process")
                report(i, record)
        except BaseException:
            # interrupted (Ctrl-C): drop the tasks not started yet, else leaving the pool would
            # wait for every one of them (running ones finish, unreported)
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _run_dask(pending, out: Path, scheduler, report, pictures: bool) -> None:
    import uuid

    distributed = _import_distributed()
    own = not isinstance(scheduler, distributed.Client)
    if isinstance(scheduler, str):
        try:
            client = distributed.Client(scheduler, set_as_default=False)
        except OSError as e:
            raise InputError(f"{scheduler}: no Dask scheduler answers there ({e}); start one "
                             "(`dask scheduler`) or check the address.") from None
        except ValueError as e:  # no port, the dashboard's http:// link
            raise InputError(f"{scheduler!r}: not a Dask scheduler's address ({e}); give the "
                             "one the scheduler prints, e.g. tcp://host:8786 (not its "
                             "dashboard's http:// link).") from None
    else:
        client = scheduler if not own else distributed.Client(scheduler, set_as_default=False)
    futures = {}
    try:
        run = uuid.uuid4().hex[:8]
        for i, item in pending:
            fut = client.submit(_run_task, item, out, pictures,
                                key=f"octojax-{item.name}-{run}",
                                pure=False)
            futures[fut.key] = (i, item, fut)
        done = distributed.as_completed([f for _, _, f in futures.values()], loop=client.loop)
        for fut in done:
            i, item, _ = futures[fut.key]
            try:
                record = fut.result()
            except Exception as e:  # the worker died (KilledWorker), or the task was lost
                record = _lost(item, e, "the Dask worker")
            report(i, record)
    finally:
        # interrupted: drop the tasks not started yet (a running one finishes, unmarked)
        left = [f for _, _, f in futures.values() if not f.done()]
        if left:
            client.cancel(left)
        if own:
            client.close()


def run_batch(
    dataset: str | Path,
    out: str | Path,
    *,
    scheduler=None,
    workers: int | None = None,
    force: bool = False,
    pictures: bool = True,
    progress: Progress | None = None,
    on_record: Callable[[BatchRecord], None] | None = None,
) -> list[BatchRecord]:
    """Track every recording of ``dataset`` (:func:`find_recordings`) into ``out/<name>/``
    and write ``out/summary.csv``; returns one :class:`BatchRecord` per recording, in the
    dataset's order.

    scheduler : None runs locally (see the module docstring); else a Dask scheduler address
        (``"tcp://host:8786"``), a ``distributed.Client``, or a cluster (``LocalCluster``,
        :func:`slurm_cluster`), one task per recording. Needs ``octojax[cluster]``.
    workers : local processes (default 1: in this process); only for local runs.
    force : rerun recordings that already hold a completed result (else they are skipped).
    pictures : write each recording's overlays, figures and report.html, as ``octojax track``
        does (:func:`octojax.io.report.write_report`); False leaves them for ``octojax report``.
    progress : ``progress("recordings", done, total)`` as recordings finish (skipped ones
        first); on_record : called with each finished recording's record.

    A recording that fails is recorded as "failed" with its error and the batch goes on;
    mistakes in the dataset or ``out`` raise :class:`InputError` before any work. A summary
    that cannot be rewritten midway (open in a spreadsheet) does not stop the batch: an
    InputError at the end names it.
    """
    items = find_recordings(dataset)
    out = Path(out).expanduser().resolve()
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file; the output must be a folder (it gets one "
                         f"sub-folder per recording and {SUMMARY}).")
    check_output_folder(out)  # below a file, or not writable: named before any work
    if scheduler is None:
        workers = 1 if workers is None else workers
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise InputError(f"workers must be a whole number ≥ 1; got {workers!r}.")
        if workers > 1 and _in_spawned_start():
            raise InputError(_NO_MAIN_GUARD)
    else:
        if workers is not None:
            raise InputError("workers is for local runs; a Dask cluster has its own workers "
                             "(leave workers out, or scheduler to run locally).")
        if isinstance(scheduler, str) and not scheduler.strip():
            raise InputError("the Dask scheduler's address is empty; give the one the "
                             "scheduler prints, e.g. tcp://host:8786.")
        _import_distributed()  # a clear message before any work
    out.mkdir(parents=True, exist_ok=True)

    # every row from the start, "pending" until its recording finishes: the summary of an
    # earlier batch in OUT never stands for this one's
    done = [None if force else _completed(item, out) for item in items]
    records = [BatchRecord(item.name, item.config, "pending") for item in items]
    summary = out / SUMMARY
    try:
        _write_summary(summary, records)
    except OSError as e:
        raise InputError(_unwritable(summary, e)) from None
    count, unwritten = 0, None

    def report(i: int, record: BatchRecord) -> None:
        nonlocal count, unwritten
        records[i] = record
        count += 1
        try:
            _write_summary(summary, records)
            unwritten = None
        except OSError as e:  # e.g. open in a spreadsheet, which locks it on Windows:
            unwritten = e     # the batch goes on, and tries again with the next recording
        if on_record is not None:
            on_record(record)
        if progress is not None:
            progress("recordings", count, len(items))

    if progress is not None:
        progress("recordings", 0, len(items))
    pending = []
    for i, item in enumerate(items):
        if done[i] is not None:
            report(i, done[i])
        else:
            pending.append((i, item))
    if pending:
        if scheduler is None:
            _run_local(pending, out, workers, report, pictures)
        else:
            _run_dask(pending, out, scheduler, report, pictures)
    if unwritten is not None:
        try:
            _write_summary(summary, records)
        except OSError as e:
            raise InputError(f"{_unwritable(summary, e)} The recordings' results are in their "
                             "folders: run the same command again to write it (finished "
                             "recordings are skipped).") from None
    return list(records)


def _unwritable(summary: Path, e: OSError) -> str:
    return (f"{summary}: cannot be written ({e.strerror or e}); close it where it is open (a "
            "spreadsheet locks the file) or make it writable.")


def slurm_cluster(
    *,
    jobs: int = 1,
    cores: int = 4,
    memory: str = "16GB",
    walltime: str = "01:00:00",
    queue: str | None = None,
    account: str | None = None,
    job_extra: tuple[str, ...] = (),
    **kwargs,
):
    """A Dask cluster of ``jobs`` SLURM jobs (dask-jobqueue ``SLURMCluster``) for
    :func:`run_batch`'s ``scheduler``: each job is one Dask worker with ``cores`` CPUs
    (``--cpus-per-task``), ``memory`` (``--mem``) and ``walltime`` (``-t``), running one
    recording at a time on all its cores. ``queue`` (``-p``), ``account`` (``-A``),
    ``job_extra`` (more ``#SBATCH`` lines, e.g. ``"--gres=gpu:1"``) and ``kwargs`` (other
    ``SLURMCluster`` arguments, e.g. ``interface="ib0"``) as the lab's cluster needs. The jobs
    are submitted (``sbatch``) when it returns; close it when done. Needs ``octojax[cluster]``.
    """
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError:
        raise InputError("running on SLURM needs dask-jobqueue, which is not installed; "
                         f"install the cluster extra: {_CLUSTER_EXTRA}") from None
    if jobs < 0 or cores < 1:
        raise InputError(f"a SLURM cluster needs jobs ≥ 0 and cores ≥ 1; got jobs={jobs}, "
                         f"cores={cores}.")
    from dask.utils import parse_bytes

    try:
        parse_bytes(memory)
    except (TypeError, ValueError):
        raise InputError(f"memory per SLURM job {memory!r} (--slurm-memory): not an amount of "
                         "memory; give e.g. 16GB.") from None
    if jobs and shutil.which("sbatch") is None:  # else the batch would wait for no worker
        raise InputError("running on SLURM submits jobs with `sbatch`, which is not on this "
                         "machine's PATH; run the batch on the cluster's login node (where "
                         "`sbatch` works), or give a running Dask scheduler (--scheduler).")
    # one Dask thread per job (cores=1): a recording already uses every core through XLA
    cluster = SLURMCluster(cores=1, processes=1, job_cpu=cores, memory=memory,
                           walltime=walltime, queue=queue, account=account,
                           job_extra_directives=list(job_extra), **kwargs)
    if jobs:
        # cluster.scale(jobs=jobs), but submitting now (scale only schedules it, and a failed
        # sbatch is then logged from Dask's loop while the batch waits for workers forever)
        correct = getattr(cluster, "_correct_state", None)  # distributed's SpecCluster
        try:
            if correct is None:  # another distributed: scale (a refusal is then only logged)
                cluster.scale(jobs=jobs)
            else:
                while len(cluster.worker_spec) < jobs:
                    cluster.worker_spec.update(cluster.new_worker_spec())
                cluster.sync(correct)
        except Exception as e:
            from distributed.core import Status

            for job in cluster.workers.values():  # the refused one never started: closing
                if job.status == Status.created:  # asserts on it unless it is marked failed
                    job.status = Status.failed
            with contextlib.suppress(Exception):  # the message below is the one that matters
                cluster.close()
            why = str(e).partition("stderr:")[2].strip() or f"{type(e).__name__}: {e}"
            raise InputError(f"SLURM did not take the job(s): {' '.join(why.split())}; check "
                             "the --slurm-* options (partition, account, memory, walltime)."
                             ) from None
    return cluster
