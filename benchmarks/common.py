"""Helpers for the benchmarks: run a function in a fresh process and measure time and peak memory."""

from __future__ import annotations

import json
import multiprocessing as mp
import subprocess
from pathlib import Path
import resource
import time
from collections.abc import Callable


def _child(queue, function, args, kwargs):
    start = time.perf_counter()
    result = function(*args, **kwargs)
    elapsed = time.perf_counter() - start
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB
    queue.put((elapsed, peak_mib, result))


def measure(function: Callable, *args, **kwargs) -> tuple[float, float, object]:
    """(seconds, peak resident memory in MiB, result) of ``function(*args)`` in its own process.

    A fresh process per measurement, so that the peak is this call's and nothing is cached.
    """
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    process = ctx.Process(target=_child, args=(queue, function, args, kwargs))
    process.start()
    elapsed, peak, result = queue.get()
    process.join()
    return elapsed, peak, result


def best_of(function: Callable, repeats: int) -> float:
    """The shortest wall-clock time (s) of ``repeats`` calls of ``function()`` in this process."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def best_of_interleaved(functions: list[Callable], repeats: int) -> list[float]:
    """The shortest wall-clock time (s) of each function over ``repeats`` rounds that call every one in turn:
    a slow minute of the machine (this one's speed moves by ±25 % from minute to minute) then falls on all
    of them, not on whichever was timed in it."""
    times = [[] for _ in functions]
    for _ in range(repeats):
        for function, taken in zip(functions, times):
            start = time.perf_counter()
            function()
            taken.append(time.perf_counter() - start)
    return [min(taken) for taken in times]


def table(headers: list[str], rows: list[list]) -> str:
    """A Markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    lines += ["| " + " | ".join(str(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def dump(name: str, payload: dict) -> None:
    print(f"<!-- {name}: {json.dumps(payload)} -->")


ICI = str(Path(__file__).resolve().parents[1] / ".venv" / "bin" / "ici")


def run_ici(*args) -> dict | None:
    """Run the ``ici`` command of the project's venv with ``--json``; its summary, or RuntimeError with stderr."""
    result = subprocess.run([ICI, "--json", *map(str, args)], capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(result.stderr)
    lines = result.stdout.strip().splitlines()
    return json.loads(lines[-1]) if lines else None
