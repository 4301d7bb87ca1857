"""``ici run`` throughput: 20 simulated line-scan captures through rectify → match → export-pointcloud
with the serial executor, a process pool of 2 workers and a local Dask cluster of 2 workers; captures per
minute and the speed-up over serial, in the same run. Also checks that the three give identical outputs.

Run: .venv/bin/python benchmarks/bench_run.py [--captures 20]
"""

from __future__ import annotations

import argparse
import hashlib
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.common import ICI, table  # noqa: E402

PIPELINE = """
[pipeline]
steps = ["rectify", "match", "export-pointcloud"]
calib = "sample/calibration.json"

[match]
min-disparity = -0.4
max-disparity = 1.4
disparity-step = 0.05
"""


def main() -> None:
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.sample import write_sample
    from ici_cli.simulate import simulate

    parser = argparse.ArgumentParser()
    parser.add_argument("--captures", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sample = simulate("ici", width=160, rows=9, intrinsics_boards=0, transport_positions=())
        with OutputFolder(root / "sample") as out:
            write_sample(out, sample)
        for i in range(args.captures):
            folder = root / "captures" / f"cap{i:02d}"
            folder.mkdir(parents=True)
            for name in ("capture.tif", "capture.json"):
                shutil.copy(root / "sample" / name, folder / name)
        (root / "pipeline.toml").write_text(PIPELINE)
        pages = sample.captures["capture.tif"].images.shape if hasattr(sample, "captures") else None
        rows, results = [], {}
        import os

        for executor in ("serial", "serial-1", "process", "dask"):
            ws = root / f"ws_{executor}"
            # serial-1: the serial executor with the matcher's cost threads pinned to one, the unit that the
            # executors scale (plain serial already runs the costs in two threads)
            env = {**os.environ, **({"ICI_THREADS": "1", "OMP_NUM_THREADS": "1"} if executor == "serial-1" else {})}
            start = time.perf_counter()
            done = subprocess.run([ICI, "-q", "run", root / "pipeline.toml", str(root / "captures" / "*"), "-o", ws,
                                   "--executor", executor.split("-")[0], "--workers", "2"], capture_output=True,
                                  text=True, env=env)
            seconds = time.perf_counter() - start
            if done.returncode != 0:
                raise RuntimeError(done.stderr)
            digests = [hashlib.sha256((ws / f"cap{i:02d}" / "match" / "disparity.tif").read_bytes()).hexdigest()
                       for i in range(args.captures)]
            results[executor] = (seconds, digests)
        serial, single = results["serial"][0], results["serial-1"][0]
        for executor, (seconds, digests) in results.items():
            label = "serial, one cost thread" if executor == "serial-1" else executor
            rows.append([label, 1 if executor.startswith("serial") else 2, f"{seconds:.1f}",
                         f"{60 * args.captures / seconds:.1f}", f"{serial / seconds:.2f}", f"{single / seconds:.2f}",
                         "yes" if digests == results["serial"][1] else "NO"])
    print(f"ici run over {args.captures} simulated captures (9 views × 160 px × {pages[1] if pages else '?'} triggers, "
          "rectify → match 37 labels → export-pointcloud), whole command wall clock including start-up\n")
    print(table(["executor", "workers", "seconds", "captures / min", "speed-up vs serial",
                 "vs serial with one cost thread", "outputs identical"], rows))
    print(f"\n- process pool, 2 workers on 2 cores: {serial / results['process'][0]:.2f}× serial, "
          f"{single / results['process'][0]:.2f}× serial with one cost thread (goal ≥ 1.6×)")
    print(f"- local Dask cluster, 2 single-thread workers: {results['process'][0] / results['dask'][0]:.2f}× the process "
          "pool's throughput (goal ≥ 0.9×; the cluster's start-up included)")


if __name__ == "__main__":
    main()
