"""Vacancy benchmarks: statuses on the default sample and over random seeds with heavy occlusion,
time per stage of one 1280×720 capture in dense mode, and the 3-D error of the sparse reconstructions against
the ray-cast depth of the left camera.

Run: .venv/bin/python benchmarks/bench_vacancy.py [--seeds 20]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import run_ici, table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HEAVY = {"occupancy": 0.75, "camera_height_mm": 200.0}  # lower camera, fuller lot: cars hide their neighbours


def _statuses(folder: Path, out: Path, *extra) -> tuple[dict, dict]:
    summary = run_ici("vacancy", "--spaces", folder / "spaces.json", "--pair", folder / "left.png",
                      folder / "right.png", "--calib", folder / "calibration.json", *extra, "-o", out)
    truth = json.loads((folder / "ground_truth" / "occupancy.json").read_text())["status"]
    return summary, truth


def accuracy(seeds: int) -> str:
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.sample import write_sample
    from ici_cli.simulate import simulate

    rows, total, correct, unknown, wrong = [], 0, 0, 0, 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        summary, truth = _statuses(REPO / "sample_data" / "parking", tmp / "default")
        status = summary["results"]["status"]
        ok = sum(status[i] == s for i, s in truth.items())
        rows.append(["default sample (random seed 0)", len(truth), ok, sum(v == "unknown" for v in status.values()),
                     f"{100 * ok / len(truth):.1f}"])
        folder = REPO / "sample_data" / "parking"
        for label, extra in (("sparse", ["--reconstruction", "sparse"]),
                             ("sparse-uncalibrated, known lenses", ["--reconstruction", "sparse-uncalibrated",
                                                                   "--control-points",
                                                                   folder / "ground_truth" / "control_points.json"])):
            summary, truth = _statuses(folder, tmp / label.replace(" ", "_").replace(",", ""), *extra)
            status = summary["results"]["status"]
            ok = sum(status[i] == s for i, s in truth.items())
            rows.append([f"default sample, {label}", len(truth), ok, sum(v == "unknown" for v in status.values()),
                         f"{100 * ok / len(truth):.1f}"])
        for seed in range(1, seeds + 1):
            sample = simulate("parking", seed=seed, samples=1, **HEAVY)
            with OutputFolder(tmp / f"lot{seed}") as out:
                write_sample(out, sample)
            summary, truth = _statuses(tmp / f"lot{seed}", tmp / f"run{seed}")
            status = summary["results"]["status"]
            total += len(truth)
            correct += sum(status[i] == s for i, s in truth.items())
            unknown += sum(v == "unknown" for v in status.values())
            wrong += sum(status[i] not in (s, "unknown") for i, s in truth.items())
    rows.append([f"{seeds} random seeds, heavy occlusion ({HEAVY})", total, correct, unknown,
                 f"{100 * correct / total:.1f}"])
    decided = total - unknown
    return ("Occupancy statuses (dense mode unless stated, built-in model)\n\n"
            + table(["captures", "spaces", "correct", "unknown", "correct %"], rows)
            + f"\n\n- heavy occlusion: {100 * correct / total:.1f} % correct (goal ≥ 98 %), {100 * unknown / total:.1f} % "
              f"unknown (goal ≤ 5 %), {wrong} wrong of {decided} decided")


def timing() -> str:
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        summary, _ = _statuses(REPO / "sample_data" / "parking", Path(tmp) / "t")
        wall = time.perf_counter() - start
    stages = summary["timings_s"]
    rows = [[k, f"{v:.2f}"] for k, v in stages.items()] + [["whole command (process start to exit)", f"{wall:.2f}"]]
    return ("One 1280×720 capture, dense mode (rectify → match 80 disparities → points → count), seconds\n\n"
            + table(["stage", "s"], rows) + f"\n\n- goal: under 10 s: {'yes' if wall < 10 else 'NO'}")


def sparse_error() -> str:
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.images import read_image
    from ici_cli.io.spaces import read_control_points
    from ici_cli.simulate.parking import ParkingParameters, lot_layout, parking_scene
    from ici_cli.simulate.render import render_pinhole
    from ici_cli.vacancy import reconstruct

    folder = REPO / "sample_data" / "parking"
    calibration = read_calibration(folder / "calibration.json")
    rig = calibration.rigs["parking"]
    left_cam, right_cam = calibration.cameras["left"], calibration.cameras["right"]
    ground = rig.frames["ground"]
    p = ParkingParameters()
    scene, _, _ = parking_scene(p, lot_layout(p), np.random.default_rng(p.seed))  # the sample's scene, rebuilt
    _, depth = render_pinhole(scene, left_cam, ground, samples=1, with_depth=True)
    left, right = read_image(folder / "left.png"), read_image(folder / "right.png")
    matches = reconstruct.harris_matches(left, right)
    px = np.round(matches.left).astype(int)
    z = depth[px[:, 1], px[:, 0]]
    rays = left_cam.unproject(matches.left)
    truth_cam = rays / rays[:, 2:3] * z[:, None]
    truth = ground.inverse().apply(truth_cam)
    centre = ground.inverse().apply(np.zeros((1, 3)))[0]
    ok = np.isfinite(z)
    rows = []

    def row(label, points):
        e = np.linalg.norm(points - truth, axis=1)[ok] / np.linalg.norm(truth - centre, axis=1)[ok]
        rows.append([label, int(ok.sum()), f"{100 * np.median(e):.2f}", f"{100 * np.percentile(e, 90):.2f}"])

    row("sparse, calibrated", ground.inverse().apply(
        reconstruct.calibrated_points(matches, left_cam, right_cam, rig.poses["right"])))
    pl, pr, xyz = read_control_points(folder / "ground_truth" / "control_points.json", "left", "right")
    row("sparse, uncalibrated (5 control points, raw pixels)", reconstruct.uncalibrated_points(matches, pl, pr, xyz)[0])
    u = reconstruct.undistorted_pixels
    lens = reconstruct.SparseMatches(u(left_cam, matches.left), u(right_cam, matches.right), None)
    lens.F = reconstruct.fundamental_matrix(lens.left, lens.right)
    row("sparse, uncalibrated rig, known lenses (pixels undistorted)",
        reconstruct.uncalibrated_points(lens, u(left_cam, pl), u(right_cam, pr), xyz)[0])
    return ("Sparse reconstruction of the default sample: relative 3-D error |X − X_GT| / distance to the camera, "
            "GT from the ray-cast depth at the matched left pixels\n\n"
            + table(["reconstruction", "points", "median %", "worst decile from %"], rows)
            + "\n\n- goal (uncalibrated): median ≤ 5 %")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=20)
    args = parser.parse_args()
    print("\n\n".join([timing(), sparse_error(), accuracy(args.seeds)]))


if __name__ == "__main__":
    main()
