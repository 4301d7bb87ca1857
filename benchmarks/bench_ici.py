"""The ICI chain on the default sample (a preview of the benchmark): calibrated against
uncalibrated, heights against the simulator's ground truth, and the pictures in docs/images/.

Run: .venv/bin/python benchmarks/bench_ici.py   (about a minute; writes docs/images/ici_*.png)
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import run_ici as ici, table  # noqa: E402

SAMPLE = ROOT / "sample_data" / "ici"
IMAGES = ROOT / "docs" / "images"



def regions(grid, objects):
    """Pixel boxes of the GT's steps and coins on our height map's grid (1 mm in from the edges)."""
    def box(a_range, b_range, shrink):
        c0 = int(np.ceil((a_range[0] + shrink - grid.a0_mm) / grid.spacing_mm))
        c1 = int(np.floor((a_range[1] - shrink - grid.a0_mm) / grid.spacing_mm))
        r0 = int(np.ceil((b_range[0] + shrink - grid.b0_mm) / grid.spacing_mm))
        r1 = int(np.floor((b_range[1] - shrink - grid.b0_mm) / grid.spacing_mm))
        return c0, r0, c1, r1

    out = {f"step {s['height_mm']}": box(s["a_range_mm"], s["b_range_mm"], 1.0) for s in objects["steps"]}
    for coin in objects["coins"]:
        a, b = coin["centre_ab_mm"]
        r = (coin["diameter_mm"] / 2 - 1.5) / 1.5
        out[coin["name"]] = box((a - r, a + r), (b - r, b + r), 0.0)
    return out


def coin_thickness_error(grid, coin) -> float:
    """% error of a coin's thickness measured as a user would (`ici measure --reference`): the coin's centre
    against a strip of bare stage just downstream of it (0.5 … 5.5 mm past its edge)."""
    from ici_cli.measure import measure

    a, b = coin["centre_ab_mm"]
    r = coin["diameter_mm"] / 2
    boxes = {"coin": regions(grid, {"steps": [], "coins": [coin]})[coin["name"]],
             "stage": regions(grid, {"steps": [{"height_mm": "s", "a_range_mm": [a - r, a + r],
                                                "b_range_mm": [b + r + 0.5, b + r + 5.5]}], "coins": []})["step s"]}
    near = {x.name: x for x in measure(grid.heights, boxes, "stage")}
    return 100 * (near["coin"].difference_um / 1000 / coin["thickness_mm"] - 1)


def coin_errors(grid, coins) -> list[tuple[float, float]]:
    """% thickness error of each coin, (its centre above the calibrated stage plane, against a strip of bare
    stage just downstream as :func:`coin_thickness_error`). The first is the issue's measure; the second
    extrapolates a plane fitted to a 3 mm strip over 10 mm to the coin's centre and so carries that strip's
    noise, ×3 or more."""
    from ici_cli.measure import measure

    stats = {s.name: s for s in measure(grid.heights, regions(grid, {"steps": [], "coins": coins}))}
    return [(100 * (stats[c["name"]].median_um / 1000 / c["thickness_mm"] - 1), coin_thickness_error(grid, c))
            for c in coins]


def calibrate(output: Path) -> None:
    """`ici calibrate ici` from the sample's board views, as the README's main job runs it."""
    ici("calibrate", "ici", "--intrinsics", f"{SAMPLE}/calibration_images/intrinsics/*.png", "--transport",
        SAMPLE / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture",
        SAMPLE / "capture.tif", "-o", output)


def truth_on_grid(grid, gt, gt_grid):
    """The GT height map resampled (nearest) onto our grid's cells."""
    rows, cols = np.mgrid[0:grid.heights.shape[0], 0:grid.heights.shape[1]]
    a = grid.a0_mm + cols * grid.spacing_mm
    b = grid.b0_mm + rows * grid.spacing_mm
    gc = np.round((a - gt_grid["a0_mm"]) / gt_grid["spacing_mm"]).astype(int)
    gr = np.round((b - gt_grid["b0_mm"]) / gt_grid["spacing_mm"]).astype(int)
    inside = (gr >= 0) & (gr < gt.shape[0]) & (gc >= 0) & (gc < gt.shape[1])
    out = np.full(grid.heights.shape, np.nan, np.float32)
    out[inside] = gt[gr[inside], gc[inside]]
    return out


def render_cloud(points, values, path, size=(900, 600)):
    """An oblique orthographic splat of the point cloud, coloured by height, z-buffered (no display needed)."""
    import cv2

    from ici_cli.io.maps import colorize

    ok = np.all(np.isfinite(points), axis=1) & np.isfinite(values)
    p, v = points[ok], values[ok]
    p = p - p.mean(axis=0)
    angle = np.radians(55)
    R = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    q = p @ R.T
    scale = 0.9 * min(size[0] / np.ptp(q[:, 0]), size[1] / np.ptp(q[:, 1]))
    x = np.round((q[:, 0] - q[:, 0].min()) * scale).astype(int)
    y = np.round((q[:, 1] - q[:, 1].min()) * scale).astype(int)
    depth = q[:, 2]
    order = np.argsort(-depth)  # far first, near points overwrite
    image = np.zeros((y.max() + 1, x.max() + 1, 3), np.uint8)
    colours = colorize(v[order][None, :], vmin=-0.1, vmax=2.7)[0]
    image[y[order], x[order]] = colours
    image = cv2.dilate(image, np.ones((2, 2), np.uint8))
    cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))


def main() -> None:
    from ici_cli.heights import height_map, line_scan_points
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.images import write_image
    from ici_cli.io.maps import colorize, read_map
    from ici_cli.measure import measure
    from ici_cli.rectify.linescan import plan

    IMAGES.mkdir(parents=True, exist_ok=True)
    objects = json.loads((SAMPLE / "ground_truth" / "objects.json").read_text())
    gt = read_map(SAMPLE / "ground_truth" / "height_map.tif")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        calibrate(work / "calib.json")
        camera = read_calibration(work / "calib.json").line_scan_cameras["ici"]
        for label, flag in (("calibrated", []), ("uncalibrated", ["--uncalibrated"])):
            start = time.perf_counter()
            ici("rectify", SAMPLE / "capture.tif", "--calib", work / "calib.json", *flag, "-o", work / f"r_{label}")
            t_rectify = time.perf_counter() - start
            start = time.perf_counter()
            ici("match", "--views", work / f"r_{label}/rectified.tif", "--vertical", "--min-disparity", -0.4,
                "--max-disparity", 1.4, "--disparity-step", 0.02, "--p1", 8, "-o", work / f"m_{label}")
            t_match = time.perf_counter() - start
            disparity = read_map(work / f"m_{label}/disparity.tif").astype(np.float64)
            rect = plan(camera, calibrated=(label == "calibrated"))
            points, heights = line_scan_points(disparity, rect)
            grid = height_map(points, heights, rect.camera)
            stats = {s.name: s for s in measure(grid.heights, regions(grid, objects["objects"]))}
            steps = [s for s in objects["objects"]["steps"]]
            errors = [stats[f"step {s['height_mm']}"].median_um / 1000 - s["height_mm"] for s in steps]
            # above the stage plane, and as a user measures a coin: against bare stage just downstream (--reference)
            both = dict(zip([c["name"] for c in objects["objects"]["coins"]],
                            coin_errors(grid, objects["objects"]["coins"])))
            coins = {name: e[0] for name, e in both.items()}
            relative = {name: e[1] for name, e in both.items()}
            truth = truth_on_grid(grid, gt, objects["height_map_grid"])
            error = grid.heights - truth
            inner = np.isfinite(error)
            px = disparity.size
            rows.append([label, f"{1000 * np.sqrt(np.mean(np.square(errors))):.1f}",
                         f"{coins['10c']:+.2f} % / {relative['10c']:+.2f} %",
                         f"{coins['2c']:+.2f} % / {relative['2c']:+.2f} %",
                         f"{1000 * np.nanmedian(np.abs(error[inner])):.1f}",
                         f"{100 * np.mean(np.abs(error[inner]) > 0.05):.1f}",
                         f"{px / (t_rectify + t_match) / 1e6:.3f}"])
            write_image(IMAGES / f"ici_height_map_{label}.png", colorize(grid.heights, vmin=-0.1, vmax=2.7), overwrite=True)
            write_image(IMAGES / f"ici_error_map_{label}.png", colorize(error, vmin=-0.1, vmax=0.1), overwrite=True)
            if label == "calibrated":
                render_cloud(points.reshape(-1, 3), heights.reshape(-1), IMAGES / "ici_point_cloud.png")
    print("ICI chain on sample_data/ici (calibrate ici → rectify → match --views --vertical → heights → measure);"
          " errors against the simulator's height map\n")
    print(table(["rectification", "step RMS error µm", "10 c: above stage plane / above nearby stage",
                 "2 c: above stage plane / above nearby stage", "median |Δh| µm",
                 "cells off by > 50 µm %", "rectify + match Mpx/s"], rows))
    print()
    print(switches())
    print()
    print(throughput())


def switches() -> str:
    """Depth denoising and sub-trigger refinement switched on and off (estimated calibration, the sample)."""
    from ici_cli.heights import height_map, line_scan_points
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.maps import read_map
    from ici_cli.measure import measure
    from ici_cli.rectify.linescan import plan

    objects = json.loads((SAMPLE / "ground_truth" / "objects.json").read_text())["objects"]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        calibrate(work / "calib.json")
        rect = plan(read_calibration(work / "calib.json").line_scan_cameras["ici"])
        ici("rectify", SAMPLE / "capture.tif", "--calib", work / "calib.json", "-o", work / "r")
        for label, extra in (("default (parabola sub-trigger refinement, median 5)", []),
                             ("--denoise weighted_median (radius 7)", ["--denoise", "weighted_median"]),
                             ("--no-subpixel (whole labels of 50 µm)", ["--no-subpixel"]),
                             ("--no-subpixel-census (faster)", ["--no-subpixel-census"])):
            tag = str(len(rows))
            start = time.perf_counter()
            ici("match", "--views", work / "r/rectified.tif", "--vertical", "--min-disparity", -0.4, "--max-disparity",
                1.4, "--disparity-step", 0.02, "--p1", 8, *extra, "-o", work / f"m{tag}")
            seconds = time.perf_counter() - start
            points, heights = line_scan_points(read_map(work / f"m{tag}/disparity.tif").astype(np.float64), rect)
            grid = height_map(points, heights, rect.camera)
            stats = {x.name: x for x in measure(grid.heights, regions(grid, objects))}
            errors = [stats[f"step {s['height_mm']}"].median_um / 1000 - s["height_mm"] for s in objects["steps"]]
            coins = [100 * (stats[c["name"]].median_um / 1000 / c["thickness_mm"] - 1) for c in objects["coins"]]
            flatness = np.mean([stats[f"step {s['height_mm']}"].flatness_rms_um for s in objects["steps"]])
            rows.append([label, f"{1000 * np.sqrt(np.mean(np.square(errors))):.1f}", f"{coins[0]:+.2f} %",
                         f"{coins[1]:+.2f} %", f"{flatness:.1f}", f"{seconds:.1f}"])
    return ("Switches (estimated calibration; heights above the stage plane; flatness = mean RMS of the five step "
            "regions about their robust planes)\n\n"
            + table(["matching", "step RMS error µm", "10 c", "2 c", "flatness RMS µm", "match s"], rows))


def _timed(*args) -> tuple[float, float]:
    """(seconds, peak RSS MiB) of one ``ici`` command in its own process."""
    import os
    import subprocess

    from benchmarks.common import ICI

    start = time.perf_counter()
    process = subprocess.Popen([ICI, "-q", *map(str, args)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - start
    if status != 0:
        raise RuntimeError(process.stderr.read().decode())
    return seconds, usage.ru_maxrss / 1024


def throughput() -> str:
    """rectify + match + export for 9 views and 32 disparities, Mpx/s of height map; the same on a long capture
    (the sample tiled to 20 000 triggers) run in memory-bounded strips."""
    import tifffile

    from ici_cli.io.capture import read_sidecar

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        calibrate(work / "calib.json")
        pages = tifffile.imread(SAMPLE / "capture.tif")
        reps = int(np.ceil(20000 / pages.shape[1]))
        long = np.concatenate([pages] * reps, axis=1)[:, :20000]
        (work / "long").mkdir()
        tifffile.imwrite(work / "long" / "capture.tif", long, compression="zlib")
        (work / "long" / "capture.json").write_text(json.dumps(read_sidecar(SAMPLE / "capture.json")))
        labels = ["--min-disparity", -0.2, "--max-disparity", 1.35, "--disparity-step", 0.05]  # 32 labels
        for name, capture, extra in (("sample, 32 labels", SAMPLE / "capture.tif", []),
                                     ("sample, 32 labels, --no-subpixel-census", SAMPLE / "capture.tif",
                                      ["--no-subpixel-census"]),
                                     ("20 000 triggers, 32 labels, default --max-memory 2 GiB",
                                      work / "long" / "capture.tif", []),
                                     ("20 000 triggers, 32 labels, --max-memory 512 MiB",
                                      work / "long" / "capture.tif", ["--max-memory", 512 * 2**20])):
            tag = str(abs(hash(name)))
            t_r, m_r = _timed("rectify", capture, "--calib", work / "calib.json", "-o", work / f"r{tag}")
            t_m, m_m = _timed("match", "--views", work / f"r{tag}" / "rectified.tif", "--vertical", *labels, "--p1", 8,
                              *extra, "-o", work / f"m{tag}")
            t_e, m_e = _timed("export-pointcloud", work / f"m{tag}", "--calib", work / "calib.json", "-o",
                              work / f"e{tag}")
            manifest = json.loads((work / f"m{tag}" / "manifest.json").read_text())
            size = manifest["results"]["size"]
            strips = manifest["results"]["strips"]
            px = size[0] * size[1]
            total = t_r + t_m + t_e
            rows.append([name, f"{size[0]}×{size[1]}", strips, f"{t_r:.1f} / {t_m:.1f} / {t_e:.1f}",
                         f"{px / total / 1e6:.3f}", f"{max(m_r, m_m, m_e):.0f}"])
    return ("Throughput: rectify + match (9 views) + export-pointcloud, each a command of its own (start-up "
            "included); Mpx/s of height map (goal ≥ 0.3)\n\n"
            + table(["capture", "height map px", "strips", "seconds rectify / match / export", "Mpx/s",
                     "peak RSS MiB"], rows))


if __name__ == "__main__":
    if "--throughput" in sys.argv:  # only the throughput and long-capture table
        print(throughput())
    else:
        main()
