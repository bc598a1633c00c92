"""`octojax batch`: runs over a dataset, on a local Dask cluster and locally, resumable, with a
summary CSV; and the mistakes a user makes in a dataset.

The recordings are a small scene (reach, medium, 2 views × 4 frames, 320×240, seed 0): the
batch tracks them six times, and at the demo's 640×480 running the kernels took longer than
compiling them. The good recordings are copies of one rendered scene, so the pipeline compiles
once for them (another seed pads to other sizes and compiles again).
"""

import csv
import json
import os
import shutil
import sys

import numpy as np
import pytest
import tomlkit

from octojax.batch import DONE, SUMMARY_COLUMNS, find_recordings, run_batch, slurm_cluster
from octojax.cli import main
from octojax.errors import InputError
from octojax.io import read_npz, write_npz

TRACK_FILES = {"backbone3d.npz", "backbone2d.npz", "silhouettes.npz", "backbone3d.csv",
               "run.json"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A folder of three recordings: rec0, rec1 (fine) and rec2_broken (cam1.avi missing),
    each with the renderer's silhouettes as masks (as the demo) and its truth.npz."""
    from octojax.io.scene import write_scene
    from octojax.synth import make_scene

    root = tmp_path_factory.mktemp("dataset")
    scene = make_scene("reach", "medium", views=2, frames=4, size=(320, 240), seed=0)
    first = root / "rec0"
    files = write_scene(scene, first)
    masks = [write_npz(first / f"masks_{n}.npz", masks=scene.masks[v]).name
             for v, n in enumerate(scene.rig.names)]
    doc = tomlkit.parse(files["config"].read_text())
    doc.add("segmentation", {"masks": masks})
    files["config"].write_text(tomlkit.dumps(doc))
    shutil.copytree(first, root / "rec1")
    shutil.copytree(first, root / "rec2_broken")
    (root / "rec2_broken" / "cam1.avi").unlink()
    (root / "notes").mkdir()  # a sub-folder without a config is not a recording
    return root


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, processes=False, threads_per_worker=1,
                                  protocol="tcp", dashboard_address=":0") as c:
        yield c


@pytest.fixture(scope="module")
def first_run(dataset, cluster, tmp_path_factory):
    """The dataset run on the cluster through its tcp:// address, as `--scheduler` does: in
    float32, the CLI's precision (its kernels are then the ones the CLI tests here compile;
    the conftest restores x64 after the first test)."""
    import jax

    out = tmp_path_factory.mktemp("batch") / "out"
    calls, finished = [], []
    jax.config.update("jax_enable_x64", False)
    records = run_batch(dataset, out, scheduler=cluster.scheduler_address, pictures=False,
                        progress=lambda *a: calls.append(a), on_record=finished.append)
    return out, records, calls, finished


def _summary(out):
    with (out / "summary.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        return reader.fieldnames, list(reader)


def test_cluster_run_tracks_two_and_records_the_broken_one(first_run, dataset):
    out, records, calls, finished = first_run
    assert [r.name for r in records] == ["rec0", "rec1", "rec2_broken"]
    assert [r.status for r in records] == ["ok", "ok", "failed"]
    assert "cam1.avi: video not found" in records[2].error
    assert calls[0] == ("recordings", 0, 3) and calls[-1] == ("recordings", 3, 3)
    assert sorted(r.name for r in finished) == ["rec0", "rec1", "rec2_broken"]
    for name in ("rec0", "rec1"):  # what `octojax track` writes, evaluation, marker last
        assert {p.name for p in (out / name).iterdir()} == TRACK_FILES | {"evaluation.json",
                                                                           DONE}
        assert json.loads((out / name / DONE).read_text())["status"] == "ok"
    assert not (out / "rec2_broken" / DONE).exists()
    assert "video not found" in (out / "rec2_broken" / "error.txt").read_text()

    columns, rows = _summary(out)
    assert tuple(columns) == SUMMARY_COLUMNS
    assert [r["status"] for r in rows] == ["ok", "ok", "failed"]
    for row in rows[:2]:
        assert row["frames"] == "4" and row["valid_frames"] == "4" and not row["error"]
        assert float(row["median_3d_percent"]) <= 1.0  # the demo's target on this scene
        assert 0 < float(row["median_3d_mm"]) <= float(row["p95_3d_mm"])
        assert float(row["tip_median_mm"]) >= 0
        assert float(row["wall_s"]) >= float(row["track_s"]) >= float(row["compile_s"]) >= 0
        assert row["config"] == str(dataset / row["name"] / "config.toml")
    broken = rows[2]
    assert "cam1.avi: video not found" in broken["error"] and "\n" not in broken["error"]
    assert broken["median_3d_mm"] == "" and broken["frames"] == "" and broken["wall_s"]


def test_rerun_skips_the_finished_and_retries_the_broken(first_run, dataset, cluster,
                                                          capsys):
    out, before = first_run[0], first_run[1]
    stamps = {n: (out / n / "backbone3d.npz").stat().st_mtime_ns for n in ("rec0", "rec1")}
    assert main(["batch", str(dataset), "--out", str(out), "--scheduler",
                 cluster.scheduler_address]) == 1  # one failed
    printed = capsys.readouterr()
    assert "0 tracked, 2 skipped" in printed.out and "1 failed" in printed.out
    assert "rec2_broken: failed" in printed.err and "[recordings]" in printed.err
    _, rows = _summary(out)
    assert [r["status"] for r in rows] == ["skipped", "skipped", "failed"]
    # a skipped row keeps the figures of the completed run in its folder
    assert rows[0]["median_3d_mm"] == before[0].row()["median_3d_mm"] != ""
    records = run_batch(dataset, out, scheduler=cluster)  # a cluster object works too
    assert [r.status for r in records] == ["skipped", "skipped", "failed"]
    assert "cam1.avi: video not found" in records[2].error
    assert records[0].accuracy == before[0].accuracy
    for n, stamp in stamps.items():
        assert (out / n / "backbone3d.npz").stat().st_mtime_ns == stamp  # not rewritten


def test_outputs_are_what_track_writes(first_run, dataset, tmp_path):
    out = first_run[0]
    assert main(["track", str(dataset / "rec0" / "config.toml"), "--out",
                 str(tmp_path / "t"), "--no-report"]) == 0
    assert {p.name for p in (tmp_path / "t").iterdir()} == TRACK_FILES
    for name in ("backbone3d.npz", "backbone2d.npz"):
        a, b = read_npz(tmp_path / "t" / name), read_npz(out / "rec0" / name)
        assert a.keys() == b.keys()
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-6, atol=1e-6)
    run_a = json.loads((tmp_path / "t" / "run.json").read_text())
    run_b = json.loads((out / "rec0" / "run.json").read_text())
    assert run_a["config"] == run_b["config"] and run_a["frames"] == run_b["frames"]


def test_cli_local_manifest_force_and_an_interrupted_run(dataset, tmp_path, capsys):
    """A manifest (paths relative to its folder, one named row), run locally by the CLI;
    --force reruns a finished recording; a folder without the marker is tracked again."""
    rel = os.path.relpath(dataset, tmp_path)
    manifest = tmp_path / "runs.csv"
    manifest.write_text(f"name,config\nfirst,{rel}/rec0/config.toml\n"
                        f",{rel}/rec2_broken/config.toml\n")
    out = tmp_path / "out"
    assert main(["batch", str(manifest), "--out", str(out)]) == 1  # one failed
    assert (out / "first" / "report.html").is_file()  # as `octojax track` writes it
    printed = capsys.readouterr()
    assert "[recordings]" in printed.err and "rec2_broken: failed" in printed.err
    assert "1 tracked, 0 skipped" in printed.out and "1 failed" in printed.out
    _, rows = _summary(out)
    assert [(r["name"], r["status"]) for r in rows] == [("first", "ok"), ("rec2_broken",
                                                                          "failed")]
    assert rows[0]["config"] == str(dataset / "rec0" / "config.toml")

    stamp = (out / "first" / "backbone3d.npz").stat().st_mtime_ns
    assert main(["batch", str(manifest), "--out", str(out), "--force", "--no-report"]) == 1
    assert "first: ok" in capsys.readouterr().err
    assert (out / "first" / "backbone3d.npz").stat().st_mtime_ns != stamp

    # killed after the result files but before the marker: not taken as complete
    (out / "first" / DONE).unlink()
    seen = []  # the summary as each recording finishes: this batch's rows, not the last one's
    records = run_batch(manifest, out, pictures=False,
                        on_record=lambda r: seen.append([x["status"] for x in _summary(out)[1]]))
    assert [r.status for r in records] == ["ok", "failed"]
    assert seen == [["ok", "pending"], ["ok", "failed"]]
    assert (out / "first" / DONE).is_file()
    (out / "first" / DONE).write_text('{"status": "o')  # a marker cut short
    assert run_batch(manifest, out, pictures=False)[0].status == "ok"


def test_local_processes_run_one_task_each(dataset, tmp_path):
    """--workers 2: spawned processes; a recording that fails in one is recorded."""
    data = tmp_path / "data"
    for name in ("a", "b"):  # configs whose videos are not there: fail fast, no compiling
        (data / name).mkdir(parents=True)
        shutil.copy(dataset / "rec0" / "config.toml", data / name / "config.toml")
    records = run_batch(data, tmp_path / "out", workers=2)
    assert [r.status for r in records] == ["failed", "failed"]
    assert all("cam0.avi: video not found" in r.error for r in records)
    assert (tmp_path / "out" / "b" / "error.txt").is_file()


def test_spawned_workers_use_the_compilation_cache(tmp_path, monkeypatch):
    """A spawned process (as `--workers N` and Dask start them) takes the persistent
    compilation cache from OCTOJAX_JAX_CACHE, as the CLI does."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from octojax.batch import worker_compilation_cache

    monkeypatch.setenv("OCTOJAX_JAX_CACHE", str(tmp_path / "cache"))
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        assert pool.submit(worker_compilation_cache).result() == str(tmp_path / "cache")


def _manifest(text):
    def make(tmp_path):
        (tmp_path / "m.csv").write_text(text)
        return tmp_path / "m.csv"
    return make


def _text_file(tmp_path):
    (tmp_path / "list.txt").write_text("rec0\n")
    return tmp_path / "list.txt"


def _recording_itself(tmp_path):
    (tmp_path / "config.toml").write_text("")
    return tmp_path


@pytest.mark.parametrize("make, message", [
    (lambda p: p / "nope", "nope: dataset not found; give a folder of recordings"),
    (lambda p: p, "no recordings here (no sub-folder holds a config.toml)"),
    (_recording_itself, "run `octojax track` on its config"),
    (_text_file, "list.txt: not a folder or a .csv manifest"),
    (_manifest("name,path\na,a/config.toml\n"), "no `config` column (columns: name, path)"),
    (_manifest("name,config\n"), "the manifest lists no recordings"),
    (_manifest("name,config\na,a/config.toml\nb,\n"), "line 3: empty `config`"),
    (_manifest("config\nx/config.toml\ny/../x/config.toml\n"), "two recordings are named 'x'"),
    (_manifest("name,config\n../up,a.toml\n"), "'../up' is not a plain folder name"),
])
def test_dataset_mistakes_name_the_input(tmp_path, make, message):
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        find_recordings(make(tmp_path))


def test_batch_argument_mistakes(dataset, tmp_path, capsys):
    (tmp_path / "file").write_text("")
    with pytest.raises(InputError, match="file: is a file; the output must be a folder"):
        run_batch(dataset, tmp_path / "file")
    with pytest.raises(InputError, match="workers must be a whole number ≥ 1; got 0"):
        run_batch(dataset, tmp_path / "o", workers=0)
    with pytest.raises(InputError, match="workers is for local runs"):
        run_batch(dataset, tmp_path / "o", workers=2, scheduler="tcp://127.0.0.1:8786")
    # the CLI: one message on stderr, exit status 2
    assert main(["batch", str(tmp_path / "nope"), "--out", str(tmp_path / "o")]) == 2
    assert "nope: dataset not found" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # nothing written before the inputs are checked


def test_missing_cluster_extra_is_named(dataset, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` fails
    monkeypatch.setitem(sys.modules, "dask_jobqueue", None)
    with pytest.raises(InputError, match=r'pip install "octojax\[cluster\]"'):
        run_batch(dataset, tmp_path / "o", scheduler="tcp://127.0.0.1:8786")
    with pytest.raises(InputError, match=r'dask-jobqueue.*pip install "octojax\[cluster\]"'):
        slurm_cluster()
    assert main(["batch", str(dataset), "--out", str(tmp_path / "o"), "--slurm"]) == 2
    assert 'pip install "octojax[cluster]"' in capsys.readouterr().err


def test_unreachable_scheduler_is_named(dataset, tmp_path):
    dask = pytest.importorskip("dask")
    pytest.importorskip("distributed")
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        with pytest.raises(InputError, match="tcp://127.0.0.1:9: no Dask scheduler answers"):
            run_batch(dataset, tmp_path / "o", scheduler="tcp://127.0.0.1:9")


def test_slurm_cluster_writes_the_job_options():
    pytest.importorskip("dask_jobqueue")
    cluster = slurm_cluster(jobs=0, cores=8, memory="4GB", walltime="00:30:00", account="lab",
                            queue="gpu", job_extra=("--gres=gpu:1",),
                            scheduler_options={"dashboard_address": None})
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    for line in ("--cpus-per-task=8", "-t 00:30:00", "-A lab", "-p gpu", "--gres=gpu:1",
                 "--mem="):
        assert line in script
    assert "--nthreads 1" in script  # one recording at a time per job, on all its cores


def test_a_finished_recording_is_skipped_only_for_the_same_config(tmp_path):
    """done.json records the config's path and digest: a manifest row pointed at another
    config, or a config edited since, is tracked again; markers written before the digest
    was recorded are matched by path."""
    from octojax.batch import BatchItem, _completed, _digest

    config = tmp_path / "config.toml"
    config.write_text("[recording]\n")
    (tmp_path / "out" / "a").mkdir(parents=True)
    marker = {"status": "ok", "config": str(config), "config_sha256": _digest(config),
              "frames": 4}
    (tmp_path / "out" / "a" / DONE).write_text(json.dumps(marker))
    item = BatchItem("a", config)
    assert _completed(item, tmp_path / "out").status == "skipped"
    assert _completed(BatchItem("a", tmp_path / "other.toml"), tmp_path / "out") is None
    config.write_text("[recording]\nfps = 30.0\n")
    assert _completed(item, tmp_path / "out") is None
    del marker["config_sha256"]
    (tmp_path / "out" / "a" / DONE).write_text(json.dumps(marker))
    assert _completed(item, tmp_path / "out").status == "skipped"


def test_a_recording_may_not_be_named_like_the_summary(tmp_path):
    (tmp_path / "m.csv").write_text("name,config\nsummary.csv,x/config.toml\n")
    with pytest.raises(InputError, match="summary file"):
        find_recordings(tmp_path / "m.csv")
