"""``ici run`` throughput: 20 simulated line-scan captures through rectify → match → export-pointcloud
with the serial executor, a process pool of 2 workers and a local Dask cluster of 2 workers; captures per
minute and the speed-up over serial, in the same run. Also checks that the three give identical outputs.

Run: .venv/bin/python benchmarks/bench_run.py [--captures 20] [--repeats 4] [--width 160]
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

import numpy as np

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
    parser.add_argument("--repeats", type=int, default=4, help="runs of each parallel executor, taken in turn")
    parser.add_argument("--width", type=int, default=160, help="px across the belt of each simulated capture")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sample = simulate("ici", width=args.width, rows=9, intrinsics_boards=0, transport_positions=())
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

        def run(executor: str) -> tuple[float, list[str]]:
            ws = root / f"ws_{executor}"
            shutil.rmtree(ws, ignore_errors=True)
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
            return seconds, [hashlib.sha256((ws / f"cap{i:02d}" / "match" / "disparity.tif").read_bytes()).hexdigest()
                             for i in range(args.captures)]

        for executor in ("serial", "serial-1"):
            seconds, digests = run(executor)
            results[executor] = ([seconds], digests)
        # the two parallel executors in turn, both orders: this machine's speed moves by ±20 % between runs,
        # more than the difference asked about
        for k in range(args.repeats):
            for executor in (("process", "dask") if k % 2 == 0 else ("dask", "process")):
                seconds, digests = run(executor)
                times, first = results.setdefault(executor, ([], digests))
                times.append(seconds)
                if digests != first:
                    results[executor] = (times, None)
        median = {name: float(np.median(times)) for name, (times, _) in results.items()}
        serial, single = median["serial"], median["serial-1"]
        for executor, (times, digests) in results.items():
            label = "serial, one cost thread" if executor == "serial-1" else executor
            seconds = median[executor]
            spread = f"{seconds:.1f}" if len(times) == 1 else f"{seconds:.1f} ({min(times):.1f}–{max(times):.1f})"
            rows.append([label, 1 if executor.startswith("serial") else 2, spread,
                         f"{60 * args.captures / seconds:.1f}", f"{serial / seconds:.2f}", f"{single / seconds:.2f}",
                         "yes" if digests == results["serial"][1] else "NO"])
    print(f"ici run over {args.captures} simulated captures (9 views × {args.width} px × {pages[1] if pages else '?'} triggers, "
          "rectify → match 37 labels → export-pointcloud), whole command wall clock including start-up; "
          f"the process pool and Dask {args.repeats} times each in turn, median (range)\n")
    print(table(["executor", "workers", "seconds", "captures / min", "speed-up vs serial",
                 "vs serial with one cost thread", "outputs identical"], rows))
    print(f"\n- process pool, 2 workers on 2 cores: {serial / median['process']:.2f}× serial, "
          f"{single / median['process']:.2f}× serial with one cost thread (goal ≥ 1.6×)")
    print(f"- local Dask cluster, 2 single-thread workers: {median['process'] / median['dask']:.2f}× the process "
          "pool's throughput (goal ≥ 0.9×; the cluster's start-up included)")


if __name__ == "__main__":
    main()
