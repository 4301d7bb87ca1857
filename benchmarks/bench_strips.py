"""One long capture across processes: `ici match` of a 20 000-trigger stack with one strip worker against two
(its strips of at most 2500 triggers, the default, are tasks of a process pool; the one worker single-threaded, as
the workers are, and as a lone command runs it, with two cost threads), the maps compared bit for bit; beside it, two
independent single-threaded matches of one strip run alone and at once, which shows what two processes on this
machine's two cores cost each other (memory bandwidth and caches shared).

Run: .venv/bin/python benchmarks/bench_strips.py [--repeats 3]   (about 3 minutes)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_ici import _timed, calibrate  # noqa: E402
from benchmarks.bench_inline import HEIGHTS, _long_capture  # noqa: E402
from benchmarks.common import ICI, table  # noqa: E402


def _match(stack: Path, out: Path, workers: int, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([ICI, "-q", "match", "--views", str(stack), "--vertical", "--height-range-mm", HEIGHTS,
                             "--workers", str(workers), "-o", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, env={**os.environ, **(env or {})})


def _wait(process: subprocess.Popen) -> None:
    if process.wait() != 0:
        raise RuntimeError(process.stderr.read().decode())


def _strip_seconds(out: Path) -> float:
    """The matcher's own time (s) summed over the strips, from the manifest."""
    timings = json.loads((out / "manifest.json").read_text())["results"]["match_timings_s"]
    return sum(timings[k] for k in ("cost", "aggregate", "refine", "refine_continuous") if k in timings)


def main() -> None:
    import tifffile

    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        calibrate(work / "calib.json")
        _timed("rectify", _long_capture(work / "long", 20000), "--calib", work / "calib.json", "-o", work / "r")
        stack = work / "r" / "rectified.tif"
        # the unit a scale-out counts in is a single-threaded worker (as `ici run`'s and Dask's workers are);
        # "1 worker" is also measured as a lone `ici match --workers 1` runs, its strips in its own process with
        # two cost threads. Runs taken in turn, so that the machine's drift falls on every kind alike.
        kinds = {"1, one thread": (1, {"ICI_THREADS": "1"}), "1": (1, None), "2": (2, None)}
        times = {kind: [] for kind in kinds}
        strip_s = {kind: [] for kind in kinds}
        for repeat in range(args.repeats):
            for k, (kind, (workers, env)) in enumerate(kinds.items()):
                out = work / f"m{k}_{repeat}"
                start = time.perf_counter()
                _wait(_match(stack, out, workers, env))
                times[kind].append(time.perf_counter() - start)
                strip_s[kind].append(_strip_seconds(out))
        best = {kind: min(times[kind]) for kind in kinds}
        rows = [[kind, f"{best[kind]:.1f}", f"{np.median(times[kind]):.1f}", f"{np.median(strip_s[kind]):.1f}"]
                for kind in kinds]
        same = all(np.array_equal(tifffile.imread(work / f"m{k}_0" / name), tifffile.imread(work / "m2_0" / name),
                                  equal_nan=True) for k in (0, 1)
                   for name in ("disparity.tif", "confidence.tif", "validity.tif"))

        # one 5000-trigger strip, single-threaded: alone, then two at once in separate processes
        pages = tifffile.imread(stack)
        (work / "s").mkdir()
        tifffile.imwrite(work / "s" / "rectified.tif", np.ascontiguousarray(pages[:, :5000]), compression="zlib")
        (work / "s" / "rectified.json").write_text((work / "r" / "rectified.json").read_text())
        one = {"ICI_THREADS": "1"}
        alone, together = [], []
        for repeat in range(args.repeats):
            _wait(_match(work / "s" / "rectified.tif", work / f"a{repeat}", 1, one))
            alone.append(_strip_seconds(work / f"a{repeat}"))
            pair = [_match(work / "s" / "rectified.tif", work / f"t{repeat}{k}", 1, one) for k in (0, 1)]
            for process in pair:
                _wait(process)
            together += [_strip_seconds(work / f"t{repeat}{k}") for k in (0, 1)]
        dask_lines = _on_dask(work, args.repeats, work / "m2_0")
    print("ici match of a 20 000-trigger capture (9 views × 421 px, heights −0.5 … 3.0 mm, coarse to fine), 8 strips "
          f"of at most 2500 triggers; whole command wall clock, {args.repeats} runs\n")
    print(table(["strip workers", "best s", "median s", "matcher's own time summed over strips, s"], rows))
    median = {kind: float(np.median(times[kind])) for kind in kinds}
    print(f"\n- 2 single-thread workers / 1 single-thread worker: {best['1, one thread'] / best['2']:.2f}× best, "
          f"{median['1, one thread'] / median['2']:.2f}× median (goal ≥ 1.7×); / 1 worker with two cost threads: "
          f"{best['1'] / best['2']:.2f}× best, {median['1'] / median['2']:.2f}× median; maps identical bit for bit: "
          f"{'yes' if same else 'NO'}")
    print(f"- one 5000-trigger strip, one thread: {np.median(alone):.2f} s alone, {np.median(together):.2f} s each "
          f"when two run at once in separate processes ({np.median(together) / np.median(alone):.2f}× slower)")

    print("\n" + dask_lines)


PIPELINE = """
[pipeline]
steps = ["rectify", "match"]
calib = "{calib}"

[match]
height-range-mm = [-0.5, 3.0]
"""


def _on_dask(work: Path, repeats: int, reference: Path) -> str:
    """`ici run --executor dask` of the one 20 000-trigger capture on a local cluster of 1 and of 2 single-threaded
    workers, whose match hands its strips to the cluster: the match step's seconds and the capture's, runs taken
    in turn; the maps against `ici match`'s own (``reference``) bit for bit."""
    import importlib.util

    import tifffile

    if importlib.util.find_spec("distributed") is None:
        return "Dask: skipped, Dask distributed is not installed (pip install -e '.[dask]')"
    (work / "pipeline.toml").write_text(PIPELINE.format(calib=work / "calib.json"))
    times = {1: [], 2: []}
    for repeat in range(repeats):
        for workers in (1, 2):
            ws = work / f"ws{workers}_{repeat}"
            start = time.perf_counter()
            done = subprocess.run([ICI, "--json", "run", str(work / "pipeline.toml"), str(work / "long"), "-o", str(ws),
                                   "--executor", "dask", "--workers", str(workers)], capture_output=True, text=True)
            seconds = time.perf_counter() - start
            if done.returncode != 0:
                raise RuntimeError(done.stderr)
            record = next(json.loads(line) for line in done.stdout.splitlines() if '"capture"' in line)
            times[workers].append((seconds, record["steps"]["match"]))
    same = all(np.array_equal(tifffile.imread(work / f"ws{w}_0" / "long" / "match" / name),
                              tifffile.imread(reference / name), equal_nan=True)
               for w in (1, 2) for name in ("disparity.tif", "confidence.tif", "validity.tif"))
    rows = [[f"{w}", f"{min(t[1] for t in times[w]):.1f}", f"{np.median([t[1] for t in times[w]]):.1f}",
             f"{min(t[0] for t in times[w]):.1f}"] for w in (1, 2)]
    best = {w: min(t[1] for t in times[w]) for w in (1, 2)}
    median = {w: float(np.median([t[1] for t in times[w]])) for w in (1, 2)}
    return ("One long capture across the workers of a Dask cluster: `ici run --executor dask` of the 20 000-trigger "
            "capture (rectify → match) on a local cluster of single-threaded workers, the match's 8 strips tasks of "
            f"the cluster; {repeats} runs of each, taken in turn\n\n"
            + table(["Dask workers", "match step, best s", "match step, median s", "whole run (start-up, rectify), "
                     "best s"], rows)
            + f"\n\n- match step, 2 workers / 1 worker: {best[1] / best[2]:.2f}× best, {median[1] / median[2]:.2f}× "
            f"median (goal ≥ 1.7×); maps identical bit "
            f"for bit to `ici match`'s: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
