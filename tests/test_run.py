"""``ici run``: pipelines over capture folders, skipping, failures that do not stop a batch, the workspace
lock, JSON lines, and identical results across the serial, process and Dask executors."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli

from conftest import LINE_SCAN_PIPELINE

PIPELINE = LINE_SCAN_PIPELINE.format(calib="sample/calibration.json")



def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def _batch(root: Path, sample: Path, names=("c1", "c2", "c3")) -> Path:
    shutil.copytree(sample, root / "sample", dirs_exist_ok=True)
    for name in names:
        folder = root / "captures" / name
        folder.mkdir(parents=True)
        for file in ("capture.tif", "capture.json"):
            shutil.copy(sample / file, folder / file)
    (root / "pipeline.toml").write_text(PIPELINE)
    return root / "pipeline.toml"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_batch_skips_done_captures_and_survives_a_bad_one(tmp_path, small_ici):
    pipeline = _batch(tmp_path, small_ici)
    (tmp_path / "captures" / "c2" / "capture.tif").write_bytes(b"")  # a zero-byte capture in the middle
    ws = tmp_path / "ws"
    result = run("--json", "run", pipeline, str(tmp_path / "captures" / "*"), "-o", ws)
    assert result.exit_code == 4, result.output  # partial failure
    lines = [json.loads(line) for line in result.output.splitlines() if line.startswith("{")]
    records = {r["capture"]: r for r in lines if "capture" in r}
    assert records["c1"]["status"] == records["c3"]["status"] == "done"
    assert records["c2"]["status"] == "failed" and records["c2"]["step"] == "rectify"
    assert "c2/capture.tif" in records["c2"]["error"] and "\n" not in records["c2"]["error"]
    assert lines[-1]["final"] and lines[-1]["summary"] == {"done": 2, "skipped": 0, "failed": 1}
    assert json.loads((ws / "c2" / "failure.json").read_text())["step"] == "rectify"
    assert not (ws / "c2" / "rectify").exists()  # nothing partial
    first = _digest(ws / "c1" / "export-pointcloud" / "height_map.tif")
    # fixed: the next run redoes only c2; c1 and c3 are skipped
    shutil.copy(small_ici / "capture.tif", tmp_path / "captures" / "c2" / "capture.tif")
    result = run("--json", "run", pipeline, str(tmp_path / "captures" / "*"), "-o", ws)
    assert result.exit_code == 0, result.output
    statuses = {r["capture"]: r["status"] for r in map(json.loads, result.output.splitlines()) if "capture" in r}
    assert statuses == {"c1": "skipped", "c2": "done", "c3": "skipped"}
    assert not (ws / "c2" / "failure.json").exists()
    before = {step: (ws / "c1" / step / "manifest.json").stat().st_mtime_ns for step in ("rectify", "match")}
    result = run("--json", "run", pipeline, tmp_path / "captures" / "c1", "-o", ws, "--force")
    assert json.loads(result.output.splitlines()[0])["status"] == "done"
    for step, written in before.items():  # every step computed again, not skipped as up to date
        assert (ws / "c1" / step / "manifest.json").stat().st_mtime_ns != written, step
    assert _digest(ws / "c1" / "export-pointcloud" / "height_map.tif") == first  # the same result again


def test_a_stray_folder_among_the_captures_is_skipped_with_a_warning(tmp_path, small_ici):
    """A folder of notes beside the captures, found by the pattern, is not a capture: the cron job warns and
    processes the others (exit 0); named on the command line it is an error, as the user meant it."""
    pipeline = _batch(tmp_path, small_ici, names=("c1",))
    (tmp_path / "captures" / "notes").mkdir()
    (tmp_path / "captures" / "notes" / "todo.txt").write_text("calibrate again on Monday\n")
    result = run("--json", "run", pipeline, str(tmp_path / "captures" / "*"), "-o", tmp_path / "ws")
    assert result.exit_code == 0, result.output
    records = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [r["capture"] for r in records if "capture" in r] == ["c1"]
    assert "notes" in result.stderr and "skipped" in result.stderr
    named = run("run", pipeline, tmp_path / "captures" / "notes", "-o", tmp_path / "ws2")
    assert named.exit_code == 2 and "notes" in named.output
    assert not (tmp_path / "ws2").exists()


def test_validate_checks_everything_before_compute(tmp_path, small_ici):
    pipeline = _batch(tmp_path, small_ici, names=("c1", "c2"))
    (tmp_path / "captures" / "c2" / "capture.json").unlink()
    result = run("run", pipeline, str(tmp_path / "captures" / "*"), "-o", tmp_path / "ws", "--validate")
    assert result.exit_code == 2 and "c2/capture" in result.output and "1 problem found" in result.output
    assert not (tmp_path / "ws").exists()


@pytest.mark.parametrize("text, message", [
    ("[pipeline]\nsteps = ['rectify', 'smooth']\ncalib = 'c.json'\n", "unknown step 'smooth'"),
    ("[pipeline]\nsteps = ['match']\n[match]\nmax-disparityy = 3\n", "max-disparityy: no such option"),
    ("[pipeline]\nsteps = ['match']\n[match]\nviews = 'x.tif'\n", "views: set by the pipeline's wiring"),
    ("[pipeline]\nsteps = ['match']\n[rectify]\nalpha = 0\n", "[rectify] is not a step of this pipeline"),
    ("[pipeline]\nsteps = ['rectify']\n", "needs calib"),
    ("[pipeline\nsteps = 1", "not valid TOML"),
])
def test_bad_pipeline_files(tmp_path, text, message):
    (tmp_path / "p.toml").write_text(text)
    (tmp_path / "cap").mkdir()
    result = run("run", tmp_path / "p.toml", tmp_path / "cap", "-o", tmp_path / "ws")
    assert result.exit_code == 2 and message in result.output and "p.toml" in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1


def test_no_capture_matched(tmp_path):
    (tmp_path / "p.toml").write_text("[pipeline]\nsteps = ['match']\n")
    result = run("run", tmp_path / "p.toml", str(tmp_path / "none" / "*"), "-o", tmp_path / "ws")
    assert result.exit_code == 3 and "matched no capture" in result.output


def test_executors_give_identical_results(tmp_path, small_ici):
    pipeline = _batch(tmp_path, small_ici, names=("c1", "c2"))
    digests = {}
    for executor in ("serial", "process", "dask"):
        ws = tmp_path / f"ws_{executor}"
        result = run("run", pipeline, str(tmp_path / "captures" / "*"), "-o", ws, "--executor", executor,
                     "--workers", 2)
        assert result.exit_code == 0, result.output
        digests[executor] = [_digest(ws / c / "match" / "disparity.tif") for c in ("c1", "c2")]
    assert digests["serial"] == digests["process"] == digests["dask"]


def test_a_second_run_on_a_locked_workspace_says_so(tmp_path):
    from ici_cli.run.workspace import WorkspaceLock

    (tmp_path / "p.toml").write_text("[pipeline]\nsteps = ['match']\n")
    (tmp_path / "cap").mkdir()
    (tmp_path / "cap" / "left.png").write_bytes(b"")
    (tmp_path / "cap" / "right.png").write_bytes(b"")
    with WorkspaceLock(tmp_path / "ws"):
        result = run("run", tmp_path / "p.toml", tmp_path / "cap", "-o", tmp_path / "ws")
        assert result.exit_code == 2 and "in use by another `ici run`" in result.output and "--wait" in result.output
        started = time.monotonic()
        result = run("run", tmp_path / "p.toml", tmp_path / "cap", "-o", tmp_path / "ws", "--wait", 0.5)
        assert result.exit_code == 2 and time.monotonic() - started >= 0.5


def _ici(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "ici_cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kwargs)


def test_sigkill_leaves_no_partial_output_and_the_next_run_completes(tmp_path, small_ici):
    import signal

    pipeline = _batch(tmp_path, small_ici, names=("c1",))
    ws = tmp_path / "ws"
    process = _ici("run", pipeline, tmp_path / "captures" / "c1", "-o", ws)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (ws / "c1" / "rectify").exists():
        time.sleep(0.02)  # kill it once the first step is in place, while the next one is being written
    time.sleep(0.3)
    process.send_signal(signal.SIGKILL)
    process.wait()
    for step in ("match", "export-pointcloud"):
        folder = ws / "c1" / step
        assert not folder.exists() or (folder / "manifest.json").is_file()  # absent or complete, never partial
    assert not (ws / "c1" / "manifest.json").exists() or (ws / "c1" / "export-pointcloud").is_dir()
    result = run("--json", "run", pipeline, tmp_path / "captures" / "c1", "-o", ws)
    assert result.exit_code == 0, result.output
    assert (ws / "c1" / "export-pointcloud" / "height_map.tif").is_file()
    assert not [p for p in (ws / "c1").iterdir() if p.name.startswith(".")]  # the killed run's staging is gone


def test_two_runs_started_together_do_not_corrupt_the_workspace(tmp_path, small_ici):
    pipeline = _batch(tmp_path, small_ici, names=("c1", "c2"))
    ws = tmp_path / "ws"
    spec = str(tmp_path / "captures" / "*")
    first, second = _ici("run", pipeline, spec, "-o", ws), _ici("run", pipeline, spec, "-o", ws)
    codes = sorted([first.wait(), second.wait()])
    outputs = first.stderr.read() + second.stderr.read()
    # the later one finds the workspace held (or, started after the first finished, skips everything)
    assert codes in ([0, 2], [0, 0])
    assert codes == [0, 0] or "in use by another `ici run`" in outputs
    result = run("--json", "run", pipeline, spec, "-o", ws, "--wait", 30)
    statuses = [json.loads(line)["status"] for line in result.output.splitlines() if '"capture"' in line]
    assert statuses == ["skipped", "skipped"]  # what the winner wrote is complete and intact


def test_a_pair_capture_through_the_vacancy_step(tmp_path):
    # a cron job on a parking camera: every capture folder holds left.png / right.png
    from conftest import REPO

    lot = REPO / "sample_data" / "parking"
    (tmp_path / "captures" / "0800").mkdir(parents=True)
    for side in ("left", "right"):
        shutil.copy(lot / f"{side}.png", tmp_path / "captures" / "0800" / f"{side}.png")
    (tmp_path / "p.toml").write_text(f'[pipeline]\nsteps = ["vacancy"]\ncalib = "{lot / "calibration.json"}"\n'
                                     f'[vacancy]\nspaces = "{lot / "spaces.json"}"\n')
    result = run("run", tmp_path / "p.toml", tmp_path / "captures" / "0800", "-o", tmp_path / "ws")
    assert result.exit_code == 0, result.output
    statuses = {s["id"]: s["status"] for s in json.loads((tmp_path / "ws" / "0800" / "vacancy" / "vacancy.json")
                                                         .read_text())["spaces"]}
    assert statuses == json.loads((lot / "ground_truth" / "occupancy.json").read_text())["status"]


def test_local_dask_workers_do_not_trim_malloc():
    """Dask's nanny sets MALLOC_TRIM_THRESHOLD_ in its workers, which made every capture 1.8× slower there (1.31 s
    against 0.72 s, docs/benchmarks.md): the local cluster of `--executor dask` must start them without it."""
    import os

    pytest.importorskip("dask.distributed")
    from ici_cli.run.executors import _dask_client

    client, cluster = _dask_client(1, None)
    try:
        values = client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_")
        assert values and all(v is None for v in values.values())
        assert all(v == "1" for v in client.run(os.environ.get, "ICI_THREADS").values())
        # forked from the fork server: its environment is theirs, and BLAS must have been pinned before NumPy
        for variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            assert all(v == "1" for v in client.run(os.environ.get, variable).values()), variable
    finally:
        client.close()
        cluster.close()


def test_the_shipped_dask_config_unsets_malloc_trimming_for_workers_started_by_hand():
    """scripts/dask/ici.yaml (DASK_CONFIG) is how docs/operations.md starts remote workers: it must remove the
    variable from the nanny's environment (an environment variable cannot: Dask lower-cases its name)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("dask.distributed")
    from conftest import REPO

    code = ("import dask, distributed; e = dask.config.get('distributed.nanny.pre-spawn-environ'); "
            "print(e.get('MALLOC_TRIM_THRESHOLD_'), dask.config.get('distributed.worker.profile.enabled'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env={**os.environ, "DASK_CONFIG": str(REPO / "scripts" / "dask")}, check=True).stdout
    assert out.split() == ["None", "False"]


def test_a_long_capture_is_matched_on_every_dask_worker(tmp_path, small_ici):
    """A capture longer than one of the matcher's strips: with the Dask executor its strips are tasks of the
    cluster, matched on its workers and stitched into the same maps, bit for bit, as the serial executor's."""
    pytest.importorskip("dask.distributed")
    from dask.distributed import Client, LocalCluster, get_task_stream

    pipeline = _batch(tmp_path, small_ici, names=("long",))
    pipeline.write_text(pipeline.read_text() + "strip-length = 300\n")  # the sample's triggers in 5 strips
    serial = run("run", pipeline, tmp_path / "captures" / "long", "-o", tmp_path / "ws_serial")
    assert serial.exit_code == 0, serial.output
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=50) as cluster, Client(cluster) as client:
        with get_task_stream(client) as stream:
            result = run("run", pipeline, tmp_path / "captures" / "long", "-o", tmp_path / "ws_dask", "--executor",
                         "dask", "--scheduler", cluster.scheduler_address)
        assert result.exit_code == 0, result.output
    strips = [t for t in stream.data if str(t["key"]).startswith("_match_strip")]
    manifest = json.loads((tmp_path / "ws_dask" / "long" / "match" / "manifest.json").read_text())
    assert len(strips) == manifest["results"]["strips"] >= 4
    assert len({t["worker"] for t in strips}) == 2  # both workers matched strips of the one capture
    for name in ("disparity.tif", "confidence.tif", "validity.tif"):
        assert _digest(tmp_path / "ws_dask" / "long" / "match" / name) == \
            _digest(tmp_path / "ws_serial" / "long" / "match" / name), name
