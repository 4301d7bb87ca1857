"""Inline speed of the line-scan chain: the coarse-to-fine search against the exhaustive one (--search full),
measured in the same run, with OpenCV's StereoSGBM on the widest pair as the reference; heights on the
sample and over a sweep of rigs; light-field rows and columns.

Run: .venv/bin/python benchmarks/bench_inline.py [--quick]   (about 15 minutes; --quick skips the full
search on the 20 000-trigger capture and the sweep)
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

from benchmarks.bench_ici import SAMPLE, _timed, calibrate  # noqa: E402
from benchmarks.common import run_ici as ici, table  # noqa: E402

DATA = Path(os.environ.get("ICI_SHARED_DATA", ROOT.parent / "shared" / "data"))
HEIGHTS = "-0.5,3.0"  # mm above the stage: the sample's staircase (0.5 … 2.5 mm) and coins with room


def _long_capture(folder: Path, triggers: int) -> Path:
    """The sample capture tiled along the transport to ``triggers`` triggers (a long part)."""
    import tifffile

    from ici_cli.io.capture import read_sidecar

    pages = tifffile.imread(SAMPLE / "capture.tif")
    long = np.concatenate([pages] * int(np.ceil(triggers / pages.shape[1])), axis=1)[:, :triggers]
    folder.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(folder / "capture.tif", long, compression="zlib")
    (folder / "capture.json").write_text(json.dumps(read_sidecar(SAMPLE / "capture.json")))
    return folder / "capture.tif"


def _opencv_reference(stack: Path) -> float:
    """Seconds of cv2.StereoSGBM (MODE_HH, 5×5 blocks) on the reference and the widest view of a rectified
    stack, over the whole-pixel disparities of the same height range: the speed reference of one pair."""
    import cv2
    import tifffile

    views = tifffile.imread(stack)
    sidecar = json.loads(stack.with_suffix(".json").read_text())
    ref = int(sidecar["reference_view"])
    widest = int(np.argmax(np.abs(np.asarray(sidecar["baselines"]) - sidecar["baselines"][ref])))
    baseline = abs(sidecar["baselines"][widest] - sidecar["baselines"][ref])
    per = float(np.mean(sidecar["height_per_disparity_mm"]))
    count = 16 * int(np.ceil((3.5 / per * baseline + 2) / 16))
    left, right = (np.ascontiguousarray(views[i].T) for i in (ref, widest))
    if sidecar["baselines"][widest] < sidecar["baselines"][ref]:
        left, right = right, left
    matcher = cv2.StereoSGBM_create(minDisparity=-int(np.ceil(0.5 / per * baseline)) - 1, numDisparities=count,
                                    blockSize=5, P1=200, P2=800, mode=cv2.STEREO_SGBM_MODE_HH)
    start = time.perf_counter()
    matcher.compute(left, right)
    return time.perf_counter() - start


def throughput(quick: bool) -> str:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        calibrate(work / "calib.json")
        captures = [("sample", SAMPLE / "capture.tif"), ("20 000 triggers", _long_capture(work / "long", 20000))]
        ratios = {}
        for name, capture in captures:
            tag = name.split()[0]
            t_r, m_r = _timed("rectify", capture, "--calib", work / "calib.json", "-o", work / f"r{tag}")
            stack = work / f"r{tag}" / "rectified.tif"
            t_cv = _opencv_reference(stack)
            runs = [("coarse-to-fine", 25), ("coarse-to-fine", 10), ("full", 25)]
            if name == "sample":
                runs.append(("full", 10))
            elif quick:
                runs = runs[:2]
            for search, step in runs:
                out = work / f"m{tag}{search}{step}"
                t_m, m_m = _timed("match", "--views", stack, "--vertical", "--height-range-mm", HEIGHTS,
                                  "--height-step-um", step, "--search", search, "-o", out)
                t_e, m_e = _timed("export-pointcloud", out, "--calib", work / "calib.json", "-o", work / f"e{out.name}")
                size = json.loads((out / "manifest.json").read_text())["results"]["size"]
                px = size[0] * size[1]
                total = t_r + t_m + t_e
                ratios[(name, search, step)] = t_m
                rows.append([name, f"{size[0]}×{size[1]}", f"{search}, {step} µm", f"{t_r:.1f} / {t_m:.1f} / {t_e:.1f}",
                             f"{px / total / 1e6:.3f}", f"{px / t_m / 1e6:.3f}", f"{t_m / t_cv:.1f}×",
                             f"{max(m_r, m_m, m_e):.0f}"])
    lines = [f"- {name}: time of 10 µm labels / 25 µm labels, {search}: "
             f"{ratios[(name, search, 10)] / ratios[(name, search, 25)]:.2f}×"
             for name in ("sample", "20 000 triggers") for search in ("coarse-to-fine", "full")
             if (name, search, 10) in ratios and (name, search, 25) in ratios]
    return ("Throughput of the line-scan chain: rectify + match (9 views, heights −0.5 … 3.0 mm) + export-pointcloud, "
            "each a command of its own (start-up included); Mpx of height map per second; the reference is OpenCV "
            "StereoSGBM (MODE_HH) on the reference and widest view of the same stack, whole pixels, in the same run\n\n"
            + table(["capture", "height map px", "search, label", "seconds rectify / match / export", "chain Mpx/s",
                     "match Mpx/s", "match / OpenCV SGBM pair", "peak RSS MiB"], rows)
            + "\n\n" + "\n".join(lines))


def _heights(work: Path, calib: Path, match: Path, objects: dict) -> tuple[float, list[tuple[float, float]]]:
    """Steps RMS error above the stage plane (µm) and each coin's thickness error (%), above the calibrated stage
    plane and against the nearby stage."""
    from benchmarks.bench_ici import coin_errors, regions
    from ici_cli.heights import height_map, line_scan_points
    from ici_cli.io.calibration import read_calibration
    from ici_cli.io.maps import read_map
    from ici_cli.measure import measure
    from ici_cli.rectify.linescan import plan

    rect = plan(read_calibration(calib).line_scan_cameras["ici"])
    points, heights = line_scan_points(read_map(match / "disparity.tif").astype(np.float64), rect)
    grid = height_map(points, heights, rect.camera)
    stats = {s.name: s for s in measure(grid.heights, regions(grid, objects))}
    errors = [stats[f"step {s['height_mm']}"].median_um / 1000 - s["height_mm"] for s in objects["steps"]]
    coins = coin_errors(grid, objects["coins"])
    return 1000 * float(np.sqrt(np.mean(np.square(errors)))), coins


def accuracy(quick: bool) -> str:
    """Steps and coins on the sample and over the sweep of rigs, both searches on the same rectified stack."""
    rigs = [("sample", None)] + ([] if quick else [(f"skew {s}°, {r} rows", (s, r))
                                                  for s, r in ((0.0, 9), (2.0, 9), (5.0, 9), (2.0, 5), (2.0, 13))])
    rows = []
    within = within_near = 0
    coins_total = 0
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for name, rig in rigs:
            folder = SAMPLE if rig is None else work / f"s{rig[0]}_{rig[1]}"
            if rig is not None:
                ici("simulate", "ici", folder, "--skew-deg", rig[0], "--t3", round(rig[0] / 100, 4), "--rows", rig[1])
            calib = work / f"{folder.name}_calib.json"
            ici("calibrate", "ici", "--intrinsics", f"{folder}/calibration_images/intrinsics/*.png", "--transport",
                folder / "calibration_images/transport/positions.json", "--square-mm", 8, "--capture",
                folder / "capture.tif", "-o", calib)
            objects = json.loads((folder / "ground_truth/objects.json").read_text())["objects"]
            stack = work / f"{folder.name}_r" / "rectified.tif"
            ici("rectify", folder / "capture.tif", "--calib", calib, "-o", stack.parent)
            cells = [name]
            for search, extra in (("coarse-to-fine", []), ("full", [])):
                out = work / f"{folder.name}_{search}{len(extra)}"
                ici("match", "--views", stack, "--vertical", "--height-range-mm", HEIGHTS, "--height-step-um", 25,
                    "--search", search, *extra, "-o", out)
                rms, coins = _heights(work, calib, out, objects)
                if search == "coarse-to-fine" and not extra:
                    within += sum(abs(plane) <= 1.0 for plane, _ in coins)
                    within_near += sum(abs(near) <= 1.0 for _, near in coins)
                    coins_total += len(coins)
                cells += [f"{rms:.1f}", " / ".join(f"{plane:+.2f} %" for plane, _ in coins),
                          " / ".join(f"{near:+.2f} %" for _, near in coins)]
            rows.append(cells)
    return ("Heights (estimated calibration, labels of 25 µm; steps above the calibrated stage plane; coins 10 c / "
            "2 c above the calibrated stage plane, and against a strip of bare stage just downstream as `ici measure "
            "--reference` does), coarse-to-fine against the full search on the same stack\n\n"
            + table(["rig", "coarse-to-fine: steps RMS µm", "coarse-to-fine: coins vs stage plane",
                     "coarse-to-fine: coins vs nearby stage", "full: steps RMS µm", "full: coins vs stage plane",
                     "full: coins vs nearby stage"], rows)
            + f"\n\nCoins within 1 % with coarse-to-fine: {within} of {coins_total} against the stage plane, "
            f"{within_near} of {coins_total} against the nearby stage")


def light_field() -> str:
    """HCI antinous: the 9 views of the centre row and of the centre column against each 2-view pair."""
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm
    from ici_cli.match import MatchParameters, match_views

    folder = DATA / "hci_4d_lf" / "antinous"
    if not folder.is_dir():
        return f"Light field: skipped, no HCI data at {folder}"
    truth = read_pfm(folder / "gt_disp_lowres.pfm")

    def bad(disparity):  # HCI's BadPix(0.07), 15 px border left out
        return 100 * float(np.mean(np.abs(disparity - truth)[15:-15, 15:-15] > 0.07))

    rows = []
    for axis, ids in (("row", [36 + i for i in range(9)]), ("column", [4 + 9 * i for i in range(9)])):
        views = {i: read_image(folder / f"input_Cam{i:03d}.png") for i in ids}
        baselines = {i: ids.index(i) - 4 for i in ids}
        others = [i for i in ids if i != 40]
        pairs = {}
        for i in others:
            params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, search="full")
            pairs[i] = bad(match_views(views[40], [views[i]], [baselines[i]], params,
                                       transpose=axis == "column").disparity)
        best = min(pairs, key=pairs.get)
        if axis == "row":
            row_pairs = dict(pairs)
        for search in ("coarse-to-fine", "full"):
            params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, search=search)
            start = time.perf_counter()
            result = match_views(views[40], [views[i] for i in others], [baselines[i] for i in others], params,
                                 transpose=axis == "column")
            seconds = time.perf_counter() - start
            score = bad(result.disparity)
            rows.append([axis, search, f"{score:.2f}", f"Cam040/Cam{best:03d}: {pairs[best]:.2f}",
                         f"{pairs[best] / score:.2f}×", f"{seconds:.1f}"])
    return ("HCI 4D light field, antinous: all 9 views of the centre row / column against the best 2-view pair "
            "(BadPix(0.07) %, 15 px border left out; labels −3.5 … 3.5 px in 0.05)\n\n"
            + table(["views", "search", "9 views BadPix(0.07)", "best pair", "better by", "seconds"], rows)
            + "\n\n" + _one_view_worse(folder, bad, row_pairs))


def _one_view_worse(folder: Path, bad, pairs: dict) -> str:
    """The centre row with one end view (Cam044, the widest on its side) worse than the others, as one camera of
    a rig or one row of a line-scan sensor can be: all 9 views against the 8 clean ones and the best clean pair."""
    import cv2

    from ici_cli.io.images import read_image
    from ici_cli.match import MatchParameters, match_views

    ids = [36 + i for i in range(9)]
    views = {i: read_image(folder / f"input_Cam{i:03d}.png") for i in ids}
    rng = np.random.default_rng(1)
    cases = [("sensor noise σ 10", lambda v: np.clip(v + rng.normal(0, 10, v.shape), 0, 255).astype(np.float32)),
             ("out of focus σ 2 px", lambda v: cv2.GaussianBlur(np.asarray(v, np.float32), (0, 0), 2.0)),
             ("30 % brighter", lambda v: np.clip(np.asarray(v, np.float32) * 1.3, 0, 255))]
    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, search="coarse-to-fine")
    clean = [i for i in ids if i not in (40, 44)]
    eight = bad(match_views(views[40], [views[i] for i in clean], [ids.index(i) - 4 for i in clean], params).disparity)
    best = min(score for i, score in pairs.items() if i != 44)
    rows = []
    for name, change in cases:
        worse = {**views, 44: change(views[44])}
        others = [i for i in ids if i != 40]
        nine = bad(match_views(worse[40], [worse[i] for i in others], [ids.index(i) - 4 for i in others],
                               params).disparity)
        rows.append([name, f"{nine:.2f}", f"{eight:.2f}", f"{best:.2f}", f"{best / nine:.2f}×"])
    return ("The centre row with one end view (Cam044) worse than the others: BadPix(0.07) % of all 9 views, of the "
            "8 clean ones, and of the best of the 7 clean pairs\n\n"
            + table(["Cam044", "9 views", "8 clean views", "best clean pair", "9 views better than the pair by"], rows))


def main() -> None:
    quick = "--quick" in sys.argv
    sections = [throughput, accuracy, light_field]
    if "--no-throughput" in sys.argv:  # the accuracy tables alone
        sections = sections[1:]
    print("\n\n".join(section(quick) if section is not light_field else section() for section in sections))


if __name__ == "__main__":
    main()
