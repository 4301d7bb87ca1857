"""Fusion benchmarks: Meier et al.'s fault-predicted fusion against each pair, the score-weighted
average and the lowest-score selection, on HCI antinous (real light field: horizontal pair Cam040→Cam041,
vertical pair Cam040→Cam049, and the same at step 2) and on the simulated orthogonal rig (thin horizontal and
vertical structures); plus the depth accuracy of pinhole point clouds on the simulated stereo rig.

Run: .venv/bin/python benchmarks/bench_fuse.py   (reads ../shared/data for HCI; skips it when absent)
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import table  # noqa: E402

DATA = os.environ.get("ICI_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ("average", "lowest-score", "fault")


def _fused(pairs):
    from ici_cli.fuse import fuse

    out, seconds = {}, {}
    for method in METHODS:
        start = time.perf_counter()
        out[method] = fuse(pairs, method=method).disparity
        seconds[method] = time.perf_counter() - start
    return out, seconds


def light_field() -> str:
    from ici_cli.fuse import PairMaps
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm
    from ici_cli.match import MatchParameters, match_views

    folder = os.path.join(DATA, "hci_4d_lf", "antinous")
    truth = read_pfm(os.path.join(folder, "gt_disp_lowres.pfm"))
    view = lambda i: read_image(os.path.join(folder, f"input_Cam{i:03d}.png"))  # noqa: E731
    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, p2=120)
    border = 15  # the HCI evaluation leaves out a 15 px border

    def scores(d):
        error = np.abs(d - truth)[border:-border, border:-border]
        return [f"{100 * np.mean(error > 0.07):.2f}", f"{100 * np.mean(error > 0.3):.2f}", f"{100 * np.mean(error**2):.2f}"]

    rows, verdicts = [], []
    for step in (1, 2):
        start = time.perf_counter()
        # PROVENANCE.md: I_{row,col}(y − d·(row−4), x − d·(col−4)) = I_040(y, x): Cam040+9k is k rows below
        h = match_views(view(40), [view(40 + step)], [step], params)
        v = match_views(view(40), [view(40 + 9 * step)], [step], params, transpose=True)
        match_s = time.perf_counter() - start
        pairs = [PairMaps("horizontal", h.disparity, h.score, "horizontal"),
                 PairMaps("vertical", v.disparity, v.score, "vertical")]
        fused, seconds = _fused(pairs)
        rows.append([f"step {step}: horizontal Cam040→Cam{40 + step:03d}", *scores(h.disparity), f"{match_s / 2:.1f}"])
        rows.append([f"step {step}: vertical Cam040→Cam{40 + 9 * step:03d}", *scores(v.disparity), f"{match_s / 2:.1f}"])
        for method in METHODS:
            rows.append([f"step {step}: {method}", *scores(fused[method]), f"{seconds[method]:.2f}"])
        bad = lambda d: 100 * np.mean((np.abs(d - truth) > 0.07)[border:-border, border:-border])  # noqa: E731
        better = min(bad(h.disparity), bad(v.disparity))
        verdicts.append(f"step {step}: fused / better pair = {bad(fused['fault']) / better:.2f} (goal ≤ 0.75); "
                        f"fused {bad(fused['fault']):.2f} vs naive average {bad(fused['average']):.2f} (goal: below)")
    return ("HCI 4D light field, antinous; BadPix(0.07) %, BadPix(0.3) %, MSE×100 on the centre view (15 px border "
            "left out); labels −3.5..3.5 px in 0.05\n\n"
            + table(["input", "BadPix(0.07)", "BadPix(0.3)", "MSE×100", "seconds"], rows)
            + "\n\n" + "\n".join(f"- {v}" for v in verdicts))


def orthogonal() -> str:
    import cv2

    from ici_cli.fuse import PairMaps
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map
    from ici_cli.match import MatchParameters, match_pair

    folder = os.path.join(REPO, "sample_data", "orthogonal")
    gt = os.path.join(folder, "ground_truth")
    mask = lambda n: read_image(os.path.join(gt, n), grayscale=True) > 0  # noqa: E731
    truth = read_map(os.path.join(gt, "disparity_horizontal.tif"))
    both = mask("nonocc_horizontal.png") & mask("nonocc_vertical.png")
    structures = mask("horizontal_structures.png") | mask("vertical_structures.png")
    horizontal, vertical = mask("horizontal_structures.png") & both, mask("vertical_structures.png") & both
    far = both & (cv2.dilate(structures.astype(np.uint8), np.ones((51, 51), np.uint8)) == 0)
    reference = read_image(os.path.join(folder, "reference.png"))
    params = MatchParameters(min_disparity=8, max_disparity=43)  # as in scripts/demo.sh
    h = match_pair(reference, read_image(os.path.join(folder, "right.png")), params)
    v = match_pair(reference, read_image(os.path.join(folder, "bottom.png")), params, transpose=True)
    pairs = [PairMaps("horizontal", h.disparity, h.score, "horizontal"),
             PairMaps("vertical", v.disparity, v.score, "vertical")]
    fused, seconds = _fused(pairs)

    def cells(d, where):
        e = np.abs(d - truth)[where]
        return f"{np.mean(e):.3f} / {100 * np.mean(e > 1):.1f}"

    rows = [[name, cells(d, horizontal), cells(d, vertical), cells(d, far), f"{seconds.get(name, 0) * 1000:.0f}"]
            for name, d in [("horizontal pair", h.disparity), ("vertical pair", v.disparity), *fused.items()]]
    mae = lambda d, w: float(np.mean(np.abs(d - truth)[w]))  # noqa: E731
    return ("Simulated orthogonal rig (sample_data/orthogonal, 512×384, B = 120 mm both); mean |error| px / bad-1 % "
            "on the thin horizontal structures, the vertical ones, and well-textured areas 25 px from any structure "
            f"({far.sum()} px)\n\n"
            + table(["input", "horizontal structures", "vertical structures", "texture", "fuse ms"], rows)
            + f"\n\n- horizontal structures: fused / horizontal pair = {mae(fused['fault'], horizontal) / mae(h.disparity, horizontal):.3f} "
              "(goal ≤ 0.25)"
            + f"\n- vertical structures: fused / vertical pair = {mae(fused['fault'], vertical) / mae(v.disparity, vertical):.3f}"
            + f"\n- texture: fused {mae(fused['fault'], far):.4f} vs pairs {mae(h.disparity, far):.4f} / "
              f"{mae(v.disparity, far):.4f} px (goal: not worse)")


def point_cloud() -> str:
    import cv2

    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map
    from ici_cli.match import MatchParameters, match_pair
    from ici_cli.pointcloud import pinhole_points
    from ici_cli.rig import Rectification

    g = os.path.join(REPO, "sample_data", "stereo", "ground_truth")
    left, right = read_image(os.path.join(g, "rectified", "left.png")), read_image(os.path.join(g, "rectified", "right.png"))
    truth = read_map(os.path.join(g, "rectified", "disparity.tif"))
    nonocc = read_image(os.path.join(g, "rectified", "nonocc.png"), grayscale=True) > 0
    scene = json.load(open(os.path.join(g, "scene.json")))["rectified"]
    K, B = np.array(scene["K"]), scene["baseline_mm"]
    size = (left.shape[1], left.shape[0])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), size, np.eye(3),
                                                np.array([[-B], [0.0], [0.0]]), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    disparity = match_pair(left, right, MatchParameters(min_disparity=16, max_disparity=71)).disparity
    points = pinhole_points(disparity, Rectification(R1, R2, P1, P2, Q, size))
    relative = np.abs(points[..., 2] / (K[0, 0] * B / truth) - 1)
    rows = []
    for label, where in (("non-occluded", nonocc & np.isfinite(relative)),
                         ("non-occluded, disparity within 0.5 px", nonocc & (np.abs(disparity - truth) <= 0.5))):
        r = relative[where]
        rows.append([label, f"{100 * where.mean():.1f}", f"{100 * np.median(r):.3f}", f"{100 * np.percentile(r, 90):.3f}",
                     f"{100 * np.mean(r < 0.005):.1f}"])
    return ("Pinhole point cloud, simulated stereo rig (sample_data/stereo ideal rectified pair, matched): relative "
            "depth error against the ray-cast depth\n\n"
            + table(["pixels", "% of image", "median %", "90th pct %", "% within 0.5 %"], rows))


def main() -> None:
    sections = [orthogonal(), point_cloud()]
    if os.path.isdir(os.path.join(DATA, "hci_4d_lf")):
        sections.insert(0, light_field())
    else:
        sections.insert(0, f"HCI light field skipped: no data at {DATA}")
    print("\n\n".join(sections))


if __name__ == "__main__":
    main()
