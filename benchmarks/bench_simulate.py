"""Render time and peak memory of each default simulated sample (target: each under 20 s here).

Run: .venv/bin/python benchmarks/bench_simulate.py
"""

from __future__ import annotations

import os
import platform
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import measure, table  # noqa: E402


def render(kind: str) -> dict:
    from ici_cli.simulate import simulate

    sample = simulate(kind)
    pixels = sum(image.size for image in sample.images.values())
    pixels += sum(capture.images.size for capture in sample.captures.values())
    return {"pixels": pixels, "files": len(sample.images) + len(sample.maps) + len(sample.captures)}


def main() -> None:
    rows = []
    for kind in ("stereo", "orthogonal", "ici", "parking"):
        seconds, peak, result = measure(render, kind)
        rows.append([kind, f"{seconds:.1f}", f"{result['pixels'] / 1e6:.1f}", f"{result['pixels'] / seconds / 1e6:.2f}",
                     f"{peak:.0f}", "yes" if seconds < 20 else "NO"])
    print(f"Simulator, default samples ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)\n")
    print(table(["kind", "render s", "Mpx written", "Mpx/s", "peak MiB", "< 20 s"], rows))


if __name__ == "__main__":
    main()
