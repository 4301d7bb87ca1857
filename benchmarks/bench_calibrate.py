"""Calibration and rectification benchmarks: OpenCV's stereo set against Bouguet's figures,
a simulated stereo rig, and the multi-line-scan transport over a sweep of skews.

Run: .venv/bin/python benchmarks/bench_calibrate.py
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import run_ici as ici, table  # noqa: E402

DATA = Path(os.environ.get("ICI_SHARED_DATA", ROOT.parent / "shared" / "data"))



def chessboard(work: Path) -> str:
    from ici_cli.calibrate.boards import Chessboard
    from ici_cli.io.images import read_image

    folder = DATA / "opencv_stereo_chessboard"
    if not folder.is_dir():
        return "OpenCV stereo set: skipped (no ../shared/data)"
    start = time.perf_counter()
    report = ici("calibrate", "stereo", "--camera", f"left={folder}/left*.jpg", "--camera", f"right={folder}/right*.jpg",
                 "--square-mm", 30, "-o", work / "cb.json", "--overwrite")["report"]
    took = time.perf_counter() - start
    ici("rectify", "--calib", work / "cb.json", "--camera", f"left={folder}/left*.jpg", "--camera",
        f"right={folder}/right*.jpg", "-o", work / "cb_rect", "--overwrite")
    board = Chessboard((9, 6), 30.0)
    dy = []
    for left in sorted((work / "cb_rect/main/left").glob("*.png")):
        a = board.detect(read_image(left))
        b = board.detect(read_image(work / "cb_rect/main/right" / left.name.replace("left", "right")))
        dy.append(a.pixels[:, 1] - b.pixels[:, 1])
    dy_rms = float(np.sqrt(np.mean(np.concatenate(dy) ** 2)))
    pair = report["pairs"]["main"]
    rows = [
        ["pairs used", f"{pair['frames']} of 13", "all 13", "yes" if pair["frames"] == 13 else "NO"],
        ["RMS left / right (px)", f"{report['cameras']['left']['rms_px']} / {report['cameras']['right']['rms_px']}",
         "OpenCV left 0.393", "—"],
        ["stereo RMS (px)", pair["rms_px"], "≤ 0.45", "yes" if pair["rms_px"] <= 0.45 else "NO"],
        ["baseline ‖T‖ (mm)", pair["baseline_mm"], "99.81 ± 0.5 % (Bouguet)",
         "yes" if abs(pair["baseline_mm"] / 99.808 - 1) < 0.005 else "NO"],
        ["rectified corner rows, Δy RMS (px)", f"{dy_rms:.3f}", "≤ 0.3", "yes" if dy_rms <= 0.3 else "NO"],
        ["calibration time (s)", f"{took:.1f}", "", ""],
    ]
    return "OpenCV stereo chessboard set (13 pairs, 9×6, 30 mm)\n\n" + table(["figure", "ours", "target", "met"], rows)


def line_scan(work: Path) -> str:
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.sample import write_sample
    from ici_cli.rectify.linescan import plan, rectified_position
    from ici_cli.simulate import simulate
    from ici_cli.cameras import stage_frame

    rows = []
    for skew, t3 in ((0.0, 0.0), (1.0, 0.01), (2.0, 0.02), (3.5, 0.035), (5.0, 0.05)):
        sample = simulate("ici", width=96, rows=9, skew_deg=skew, t3=t3)
        folder = work / f"ici_{skew}"
        with OutputFolder(folder, overwrite=True) as out:
            write_sample(out, sample)
        ici("calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--transport",
            folder / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture",
            folder / "capture.tif", "-o", folder / "calib.json", "--overwrite")
        ours = read_calibration(folder / "calib.json").line_scan_cameras["ici"]
        true = sample.calibration.line_scan_cameras["ici"]
        angle = float(np.degrees(np.arccos(np.clip(ours.transport_direction @ true.transport_direction, -1, 1))))
        step = 100 * (ours.step_mm / true.step_mm - 1)
        basis, origin = stage_frame(true)
        rng = np.random.default_rng(0)
        points = origin + np.stack([rng.uniform(-5, 5, 300), rng.uniform(-30, 10, 300), np.zeros(300)], 1) @ basis
        triggers, columns = true.track(points)
        drift = []
        for calibrated in (True, False):
            rect = plan(ours, calibrated=calibrated)
            u = np.array([rectified_position(rect, i, triggers[i], columns[i])[1] for i in range(true.n_views)])
            drift.append(float(np.sqrt(np.mean((u - u.mean(axis=0)) ** 2))))
        fx = 100 * (ours.camera.K[0, 0] / true.camera.K[0, 0] - 1)
        sigma = json.loads((folder / "calib.json").read_text())["info"]["report"]["transport"]["direction_sigma_deg"]
        rows.append([f"{skew}°", t3, f"{fx:+.3f}", f"{angle:.4f}", f"{sigma:.4f}", "yes" if angle < 0.01 else "NO",
                     f"{step:+.4f}",
                     "yes" if abs(step) < 0.1 else "NO", f"{drift[0]:.4f}", f"{drift[1]:.2f}"])
    return ("Multi-line-scan calibration on simulated captures (9 rows, 12 + 5 board views); the u' spread is the RMS "
            "over views of where one stage point lands after rectification\n\n"
            + table(["skew", "t3", "fx error %", "t error (°)", "t 1σ reported (°)", "< 0.01°", "step error %", "< 0.1 %",
                     "u' spread calibrated (px)", "u' spread uncalibrated (px)"], rows))


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        print(chessboard(work))
        print()
        print(line_scan(work))


if __name__ == "__main__":
    main()
