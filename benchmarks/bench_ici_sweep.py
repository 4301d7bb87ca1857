"""The ICI chain over a sweep of transport skews and sensor-row counts (the sweep; a preview).

Each configuration is simulated, calibrated with `ici calibrate ici`, rectified, matched and measured;
step heights and coin thicknesses (against the nearby stage) are compared with the simulator's truth,
calibrated and uncalibrated. Run: .venv/bin/python benchmarks/bench_ici_sweep.py  (about 4 minutes)
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.bench_ici import coin_errors, regions  # noqa: E402
from benchmarks.common import run_ici as ici, table  # noqa: E402




def match_range(rectified: Path, heights_mm=(-0.5, 3.0), label_um: float = 25.0) -> list:
    """``ici match`` range options for a height range and a label size in µm of height, from the rectification's
    height per unit disparity (docs/calibration.md: how a user picks them)."""
    per_px = float(np.mean(json.loads((rectified / "rectified.json").read_text())["height_per_disparity_mm"]))
    step = round(label_um / 1000 / per_px, 5)
    return ["--min-disparity", round(heights_mm[0] / per_px, 4), "--max-disparity", round(heights_mm[1] / per_px, 4),
            "--disparity-step", step]


def run(work: Path, skew: float, rows: int) -> list:
    from ici_cli.heights import height_map, line_scan_points
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.maps import read_map
    from ici_cli.measure import measure
    from ici_cli.rectify.linescan import plan

    folder = work / f"s{skew}_r{rows}"
    ici("simulate", "ici", folder, "--skew-deg", skew, "--t3", round(skew / 100, 4), "--rows", rows)
    objects = json.loads((folder / "ground_truth/objects.json").read_text())["objects"]
    ici("calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--transport",
        folder / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture", folder / "capture.tif",
        "-o", folder / "calib.json")
    camera = read_calibration(folder / "calib.json").line_scan_cameras["ici"]
    out = []
    for label, flag in (("calibrated", []), ("uncalibrated", ["--uncalibrated"])):
        ici("rectify", folder / "capture.tif", "--calib", folder / "calib.json", *flag, "-o", folder / f"r_{label}")
        ici("match", "--views", folder / f"r_{label}/rectified.tif", "--vertical", *match_range(folder / f"r_{label}"),
            "--p1", 8, "-o", folder / f"m_{label}")
        rect = plan(camera, calibrated=(label == "calibrated"))
        points, heights = line_scan_points(read_map(folder / f"m_{label}/disparity.tif").astype(np.float64), rect)
        grid = height_map(points, heights, rect.camera)
        boxes = regions(grid, {"steps": objects["steps"], "coins": objects["coins"]})
        stats = {s.name: s for s in measure(grid.heights, boxes)}
        above = [stats[f"step {s['height_mm']}"].median_um / 1000 - s["height_mm"] for s in objects["steps"]]
        first = objects["steps"][0]
        base = stats[f"step {first['height_mm']}"].median_um / 1000
        # each step's median height minus the first step's (no plane extrapolated over 24 mm), against the truth
        errors = [stats[f"step {s['height_mm']}"].median_um / 1000 - base - (s["height_mm"] - first["height_mm"])
                  for s in objects["steps"][1:]]
        plane, coins = zip(*coin_errors(grid, objects["coins"]))
        out.append([f"{skew}°", rows, label, f"{1000 * np.sqrt(np.mean(np.square(above))):.1f}",
                    f"{1000 * np.sqrt(np.mean(np.square(errors))):.1f}",
                    f"{coins[0]:+.2f} % / {plane[0]:+.2f} %", f"{coins[1]:+.2f} % / {plane[1]:+.2f} %"])
    return out


def main() -> None:
    rows_out = []
    with tempfile.TemporaryDirectory() as tmp:
        for skew, rows in ((0.0, 9), (2.0, 9), (5.0, 9), (2.0, 5), (2.0, 13)):
            rows_out += run(Path(tmp), skew, rows)
    print("ICI sweep (t3 = skew/100; disparity labels of 25 µm of height over −0.5..3.0 mm, from rectified.json; "
          "step heights as region medians above the calibrated stage plane and as differences to the first step; "
          "coins against a strip of stage just downstream and against the calibrated stage plane)\n")
    print(table(["skew", "rows", "rectification", "steps above the stage plane: RMS error µm",
                 "step differences to the first step: RMS error µm", "10 c: vs nearby stage / vs stage plane",
                 "2 c: vs nearby stage / vs stage plane"], rows_out))


if __name__ == "__main__":
    main()
