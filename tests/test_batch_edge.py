"""`octojax batch`: edge cases a researcher can hit (one test per defect found in review).

The recordings are configs alone, without videos or annotations: each fails in milliseconds
(no compiling), which is all these tests need of a recording.
"""

import csv
import json
import os
import stat
import time

import pytest

from octojax.batch import DONE, _digest, find_recordings, run_batch, slurm_cluster
from octojax.cli import main
from octojax.errors import InputError

CONFIG = '[recording]\nvideos = ["cam0.avi", "cam1.avi"]\ncalibration = "calibration.toml"\n'


def _dataset(root, names):
    for name in names:
        (root / name).mkdir(parents=True)
        (root / name / "config.toml").write_text(CONFIG)
    return root


def _statuses(out):
    with (out / "summary.csv").open(newline="", encoding="utf-8") as fh:
        return [r["status"] for r in csv.DictReader(fh)]


def test_out_below_a_file_is_named(tmp_path):
    """Defect: an OUT that cannot be made (below a file; or not writable) raised a raw
    NotADirectoryError / PermissionError from mkdir instead of an InputError naming it."""
    data = _dataset(tmp_path / "data", ["a"])
    (tmp_path / "results.csv").write_text("")
    with pytest.raises(InputError, match=r"results.csv/out: cannot be made, .* not a folder"):
        run_batch(data, tmp_path / "results.csv" / "out")


def test_a_manifest_saved_in_a_spreadsheets_legacy_encoding_is_named(tmp_path):
    """Defect: a manifest that is not UTF-8 (Excel's "CSV" on Windows writes cp1252, e.g. a
    name "bras_é") raised a raw UnicodeDecodeError."""
    (tmp_path / "runs.csv").write_bytes("name,config\nbras_é,a/config.toml\n".encode("cp1252"))
    with pytest.raises(InputError, match=r"runs.csv: the manifest is not UTF-8 .*CSV UTF-8"):
        find_recordings(tmp_path / "runs.csv")


def test_names_differing_only_in_case_are_refused(tmp_path):
    """Defect: recordings named "Rec1" and "rec1" were accepted; on a case-insensitive file
    system (macOS, Windows, their shares) they are one output folder, so the second overwrote
    the first's results, and both rows said "ok"."""
    _dataset(tmp_path, ["a", "b"])
    (tmp_path / "runs.csv").write_text("name,config\nRec1,a/config.toml\nrec1,b/config.toml\n")
    with pytest.raises(InputError, match=r"'Rec1' and 'rec1' \(one folder where case is"):
        find_recordings(tmp_path / "runs.csv")


def test_a_skipped_recording_without_valid_points_prints(tmp_path, capsys):
    """Defect: a completed recording whose accuracy is undefined (no valid 3D point: NaN,
    which done.json stores as null) came back on a rerun as "skipped" with None figures, and
    `octojax batch` then crashed printing its table (TypeError formatting None)."""
    data = _dataset(tmp_path / "data", ["a"])
    config = (data / "a" / "config.toml").resolve()
    (tmp_path / "out" / "a").mkdir(parents=True)
    nan = dict.fromkeys(("median_3d_mm", "p95_3d_mm", "median_3d_percent", "p95_3d_percent",
                         "tip_median_mm"))
    (tmp_path / "out" / "a" / DONE).write_text(json.dumps(
        {"status": "ok", "config": str(config), "config_sha256": _digest(config), "frames": 4,
         "valid_frames": 0, "accuracy": nan, "wall_s": 2.0, "track_s": 1.5, "compile_s": 1.0}))
    assert main(["batch", str(data), "--out", str(tmp_path / "out")]) == 0
    assert "0 tracked, 1 skipped" in capsys.readouterr().out
    assert _statuses(tmp_path / "out") == ["skipped"]


def test_an_interrupt_stops_local_worker_processes(tmp_path):
    """Defect: with --workers N, Ctrl-C (a KeyboardInterrupt in the main process) left the
    process pool, which first ran every recording still queued: the batch went on to the
    end, unreported, before the command stopped."""
    names = [f"r{i:02d}" for i in range(12)]
    data = _dataset(tmp_path / "data", names)

    def interrupt(record):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_batch(data, tmp_path / "out", workers=2, on_record=interrupt)
    tried = [n for n in names if (tmp_path / "out" / n / "error.txt").exists()]
    assert len(tried) < len(names)
    assert _statuses(tmp_path / "out").count("pending") == len(names) - 1  # one reported


@pytest.fixture
def no_dashboard():
    return {"scheduler_options": {"dashboard_address": None}}


def test_slurm_without_sbatch_is_named(tmp_path, monkeypatch, no_dashboard):
    """Defect: --slurm where `sbatch` is not on PATH (a laptop, a node without SLURM) logged a
    FileNotFoundError traceback from Dask's loop and then waited for workers forever."""
    pytest.importorskip("dask_jobqueue")
    monkeypatch.setenv("PATH", str(tmp_path))  # no sbatch there
    with pytest.raises(InputError, match=r"`sbatch`, which is not on this machine's PATH"):
        slurm_cluster(jobs=1, **no_dashboard)


def test_a_job_slurm_refuses_is_named(tmp_path, monkeypatch, no_dashboard):
    """Defect: when sbatch refuses the job (a wrong partition or account) the error was only
    logged from Dask's loop, and the batch waited for workers forever."""
    pytest.importorskip("dask_jobqueue")
    sbatch = tmp_path / "sbatch"
    sbatch.write_text("#!/bin/sh\necho 'sbatch: error: invalid partition specified: gpu' >&2\n"
                      "exit 1\n")
    sbatch.chmod(sbatch.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("PATH", f"{tmp_path}{os.pathsep}{os.environ['PATH']}")
    t0 = time.perf_counter()
    with pytest.raises(InputError, match="SLURM did not take the job.*invalid partition"):
        slurm_cluster(jobs=1, queue="gpu", **no_dashboard)
    assert time.perf_counter() - t0 < 60


def test_a_memory_slurm_cannot_read_is_named(no_dashboard):
    """Defect: --slurm-memory with a typo (e.g. "lots", "16 gigs") raised Dask's raw
    ValueError ("Could not interpret 'lots' as a byte unit") instead of naming the option."""
    pytest.importorskip("dask_jobqueue")
    with pytest.raises(InputError, match=r"'lots' \(--slurm-memory\): not an amount of memory"):
        slurm_cluster(jobs=0, memory="lots", **no_dashboard)


@pytest.mark.parametrize("address, message", [
    ("http://127.0.0.1:8787/status", "not a Dask scheduler's address .*unknown address scheme"),
    ("tcp://127.0.0.1", "not a Dask scheduler's address .*missing port"),
    ("  ", "the Dask scheduler's address is empty"),
])
def test_a_malformed_scheduler_address_is_named(tmp_path, address, message):
    """Defect: --scheduler given the dashboard's http:// link or an address without a port
    raised a raw ValueError (an empty one an AssertionError after 10 s)."""
    pytest.importorskip("distributed")
    data = _dataset(tmp_path / "data", ["a"])
    with pytest.raises(InputError, match=message):
        run_batch(data, tmp_path / "out", scheduler=address)


def test_a_summary_that_cannot_be_replaced_does_not_stop_the_batch(tmp_path, monkeypatch):
    """Defect: summary.csv open in a spreadsheet (Windows then refuses to replace it) or made
    read-only: the first failed rewrite raised a raw PermissionError that stopped the batch
    midway; now the others go on, and one InputError at the end names the file."""
    import octojax.batch as batch

    data = _dataset(tmp_path / "data", ["a", "b", "c"])
    write, calls = batch._write_summary, []

    def locked_after_the_first(path, records):
        calls.append(path)
        if len(calls) > 1:
            raise PermissionError(13, "Permission denied")
        write(path, records)

    monkeypatch.setattr(batch, "_write_summary", locked_after_the_first)
    with pytest.raises(InputError, match=r"summary.csv: cannot be written .*close it where .*"
                                         r"run the same command again"):
        run_batch(data, tmp_path / "out")
    for name in ("a", "b", "c"):  # every recording ran
        assert (tmp_path / "out" / name / "error.txt").is_file()

    def locked(path, records):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(batch, "_write_summary", locked)
    with pytest.raises(InputError, match="summary.csv: cannot be written"):  # before any work
        run_batch(data, tmp_path / "out2")
    assert not (tmp_path / "out2" / "a").exists()


def test_a_summary_written_beside_another_batchs_leaves_it_alone(tmp_path):
    """Defect: every batch wrote its summary through one temporary name, ``.summary.csv.tmp``,
    so two batches into one folder overwrote and moved each other's half-written file (or
    failed to find it). Each write now has a temporary file of its own."""
    from pathlib import Path

    from octojax.batch import BatchRecord, _write_summary

    other = tmp_path / ".summary.csv.tmp"
    other.write_text("another batch, half-way\n", encoding="utf-8")
    _write_summary(tmp_path / "summary.csv", [BatchRecord("rec", Path("rec/config.toml"), "ok")])
    assert other.read_text(encoding="utf-8") == "another batch, half-way\n"
    with (tmp_path / "summary.csv").open(newline="", encoding="utf-8") as fh:
        assert [r["name"] for r in csv.DictReader(fh)] == ["rec"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [".summary.csv.tmp", "summary.csv"]


def test_workers_from_a_script_without_a_main_guard_say_so(tmp_path):
    """Defect: `run_batch(workers=2)` from a script without ``if __name__ == "__main__":``
    ran the batch again inside each spawned worker (they import the script first), which
    died in multiprocessing's bootstrap; every recording failed with a bare
    BrokenProcessPool. The worker now stops with an InputError that names the guard, and each
    recording's error says what breaks a pool and that a rerun skips the completed ones."""
    import subprocess
    import sys

    data = _dataset(tmp_path / "data", ["a", "b"])
    script = tmp_path / "batch_script.py"
    script.write_text("from octojax.batch import run_batch\n"
                      f"records = run_batch({str(data)!r}, {str(tmp_path / 'out')!r}, "
                      "workers=2)\n"
                      "print('STATUS', [r.status for r in records])\n"
                      "print('ERROR', records[0].error)\n", encoding="utf-8")
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                         timeout=300, cwd=tmp_path)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "STATUS ['failed', 'failed']" in run.stdout, run.stdout
    assert "BrokenProcessPool" in run.stdout and 'if __name__ == "__main__":' in run.stdout
    assert "run the batch again" in run.stdout
    assert "ran again inside one of its worker processes" in run.stderr, run.stderr[-3000:]
