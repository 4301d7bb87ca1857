"""Fusion benchmarks: the default evidence fusion and Meier et al.'s fault-predicted fusion against each pair, the
score-weighted average and the lowest-score selection — on HCI antinous (real light field: right and down pairs of
the centre view at step 1 and 2, and all four directions), on the simulated orthogonal rig (thin horizontal and
vertical structures), and on the whole-pair cases (one camera blurred, noisier, aliased, or a 0.5 % baseline error;
perturbed HCI views and a simulated plane); each evidence term measured alone; plus the depth accuracy of pinhole
point clouds on the simulated stereo rig.

Run: .venv/bin/python benchmarks/bench_fuse.py   (reads ../shared/data for HCI; skips it when absent)
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import table  # noqa: E402

DATA = os.environ.get("ICI_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
METHODS = ("average", "lowest-score", "fault", "evidence")
#: the evidence fusion with one term of the risk at a time (the degraded-pair tests stay on: they are the
#: whole-pair evidence itself)
ALONE = {
    "whole-pair cost": dict(texture_weight=0, fault_evidence=0, checks_weight=0),
    "texture": dict(pair_cost_weight=0, fault_evidence=0, checks_weight=0),
    "fault score": dict(pair_cost_weight=0, texture_weight=0, checks_weight=0),
    "matcher's checks": dict(pair_cost_weight=0, texture_weight=0, fault_evidence=0),
}


def _fused(pairs, reference):
    from ici_cli.fuse import fuse

    out, seconds = {}, {}
    for method in METHODS:
        start = time.perf_counter()
        out[method] = fuse(pairs, method=method, reference=reference).disparity
        seconds[method] = time.perf_counter() - start
    return out, seconds


def _alone(pairs, reference):
    from ici_cli.fuse import FuseParameters, fuse

    return {name: fuse(pairs, FuseParameters(**kw), reference=reference).disparity for name, kw in ALONE.items()}


def light_field_pairs(folder=None):
    """HCI antinous (``folder``, default ../shared/data's): (truth, reference Cam040, pair(name, view, baseline,
    epipolar, perturb=None) -> PairMaps), the pair matched with light-field labels per view step."""
    from ici_cli.fuse import PairMaps
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm
    from ici_cli.match import MatchParameters, match_views

    folder = str(folder or os.path.join(DATA, "hci_4d_lf", "antinous"))
    truth = read_pfm(os.path.join(folder, "gt_disp_lowres.pfm"))
    view = lambda i: read_image(os.path.join(folder, f"input_Cam{i:03d}.png"))  # noqa: E731
    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, p2=120)
    reference = view(40)

    def pair(name, index, baseline, epipolar, perturb=None):
        # PROVENANCE.md: I_{row,col}(y − d·(row−4), x − d·(col−4)) = I_040(y, x): Cam040+9k is k rows below
        other = view(index) if perturb is None else perturb(view(index))
        r = match_views(reference, [other], [baseline], params, transpose=epipolar == "vertical")
        return PairMaps(name, r.disparity, r.score, epipolar, r.valid, r.cost)

    return truth, reference, pair


def _badpix(truth, threshold=0.07, border=15):
    def bad(d):
        error = np.abs(d - truth)[border:-border, border:-border]
        return 100 * float(np.mean(~(error <= threshold)))  # NaN (no disparity) counts as bad

    return bad


def light_field() -> str:
    truth, reference, pair = light_field_pairs()
    bad = _badpix(truth)

    def scores(d):
        error = np.abs(d - truth)[15:-15, 15:-15]
        return [f"{bad(d):.2f}", f"{100 * np.mean(~(error <= 0.3)):.2f}", f"{100 * np.nanmean(error**2):.2f}"]

    rows, verdicts, alone_rows = [], [], []
    for step in (1, 2):
        start = time.perf_counter()
        right = pair("right", 40 + step, step, "horizontal")
        down = pair("down", 40 + 9 * step, step, "vertical")
        match_s = (time.perf_counter() - start) / 2
        left = pair("left", 40 - step, -step, "horizontal")
        up = pair("up", 40 - 9 * step, -step, "vertical")
        two, four = [right, down], [right, down, left, up]
        for p, index in ((right, 40 + step), (down, 40 + 9 * step), (left, 40 - step), (up, 40 - 9 * step)):
            rows.append([f"step {step}: {p.name} Cam040→Cam{index:03d}", *scores(p.disparity), f"{match_s:.1f}"])
        fused, seconds = _fused(two, reference)
        for method in METHODS:
            rows.append([f"step {step}: {method}, right + down", *scores(fused[method]), f"{seconds[method]:.2f}"])
        fused4, seconds4 = _fused(four, reference)
        for method in ("average", "fault", "evidence"):
            rows.append([f"step {step}: {method}, all four", *scores(fused4[method]), f"{seconds4[method]:.2f}"])
        better, best4 = min(bad(right.disparity), bad(down.disparity)), min(bad(p.disparity) for p in four)
        verdicts.append(f"step {step}, right + down: evidence / better pair = {bad(fused['evidence']) / better:.2f} "
                        f"(fault {bad(fused['fault']) / better:.2f}; goal ≤ 0.75 at step 2); evidence "
                        f"{bad(fused['evidence']):.2f} vs naive average {bad(fused['average']):.2f} (goal: below)")
        verdicts.append(f"step {step}, all four: evidence / best pair = {bad(fused4['evidence']) / best4:.2f}")
        for name, d in _alone(two, reference).items():
            alone_rows.append([f"step {step}", name, f"{bad(d):.2f}", f"{bad(d) / better:.2f}"])
    return ("HCI 4D light field, antinous; BadPix(0.07) %, BadPix(0.3) %, MSE×100 on the centre view (15 px border "
            "left out); labels −3.5..3.5 px per view step in 0.05\n\n"
            + table(["input", "BadPix(0.07)", "BadPix(0.3)", "MSE×100", "seconds"], rows)
            + "\n\n" + "\n".join(f"- {v}" for v in verdicts)
            + "\n\nEach evidence term alone (the evidence fusion of right + down with the other terms' weights 0)\n\n"
            + table(["light field", "term", "BadPix(0.07)", "/ better pair"], alone_rows))


def whole_pair() -> str:
    """One camera of a pair worse as a whole: fused / better pair, never above 1.02 (the goal)."""
    from ici_cli.fuse import PairMaps
    from ici_cli.match import MatchParameters, match_pair
    from ici_cli.simulate.orthogonal import plane_triplet
    from ici_cli.simulate.radiometry import ONE_CAMERA_WORSE

    rows = []

    def add(scene, case, pairs, reference, bad):
        fused, _ = _fused(pairs, reference)
        better = min(bad(p.disparity) for p in pairs)
        rows.append([scene, case, f"{bad(pairs[0].disparity):.2f}", f"{bad(pairs[1].disparity):.2f}",
                     *(f"{bad(fused[m]):.2f}" for m in ("average", "fault", "evidence")),
                     f"{bad(fused['evidence']) / better:.3f}"])

    if os.path.isdir(os.path.join(DATA, "hci_4d_lf")):
        truth, reference, pair = light_field_pairs()
        bad = _badpix(truth)
        right, down = pair("right", 42, 2, "horizontal"), pair("down", 58, 2, "vertical")
        for p in ONE_CAMERA_WORSE:
            add("antinous step 2", f"right view {p.name}", [pair("right", 42, 2, "horizontal", p), down], reference, bad)
            add("antinous step 2", f"down view {p.name}", [right, pair("down", 58, 2, "vertical", p)], reference, bad)
        off = dataclasses.replace(down, disparity=down.disparity * 1.005)
        add("antinous step 2", "down baseline 0.5 % off", [right, off], reference, bad)
    reference, right, bottom, truth = plane_triplet()
    params = MatchParameters(min_disparity=0, max_disparity=23)
    inner = (slice(20, -20), slice(30, -30))

    def bad_plane(d):
        return 100 * float(np.mean(~(np.abs(d - truth)[inner] <= 0.25)))

    def match(r, b):
        h, v = match_pair(reference, r, params), match_pair(reference, b, params, transpose=True)
        return [PairMaps("right", h.disparity, h.score, "horizontal", h.valid, h.cost),
                PairMaps("down", v.disparity, v.score, "vertical", v.valid, v.cost)]

    clean = match(right, bottom)
    add("simulated plane", "clean", clean, reference, bad_plane)
    for p in ONE_CAMERA_WORSE:
        add("simulated plane", f"right view {p.name}", match(p(right), bottom), reference, bad_plane)
        add("simulated plane", f"down view {p.name}", match(right, p(bottom)), reference, bad_plane)
    add("simulated plane", "down baseline 0.5 % off",
        [clean[0], dataclasses.replace(clean[1], disparity=clean[1].disparity * 1.005)], reference, bad_plane)
    worst = max(float(r[-1]) for r in rows if r[1] != "clean")
    return ("Whole-pair cases: one camera out of focus (σ 2 px), noisier (σ 10 grey levels) or aliased (half "
            "resolution, no low-pass), or the calibration's baseline 0.5 % off; BadPix(0.07) % on antinous (per view "
            "step, 15 px border left out), bad-0.25 px % on the simulated plane (disparity 6 … 13 px)\n\n"
            + table(["scene", "case", "right pair", "down pair", "average", "fault", "evidence", "evidence / better"],
                    rows)
            + f"\n\n- worst evidence / better pair over the perturbed cases: {worst:.3f} (goal ≤ 1.02)")


def orthogonal_pairs():
    """The simulated orthogonal rig's (reference image, [horizontal, vertical] PairMaps, true disparity), matched
    as `make demo` does."""
    from ici_cli.fuse import PairMaps
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map
    from ici_cli.match import MatchParameters, match_pair

    folder = os.path.join(REPO, "sample_data", "orthogonal")
    reference = read_image(os.path.join(folder, "reference.png"))
    params = MatchParameters(min_disparity=8, max_disparity=43)  # as in scripts/demo.sh
    h = match_pair(reference, read_image(os.path.join(folder, "right.png")), params)
    v = match_pair(reference, read_image(os.path.join(folder, "bottom.png")), params, transpose=True)
    pairs = [PairMaps("horizontal", h.disparity, h.score, "horizontal", h.valid, h.cost),
             PairMaps("vertical", v.disparity, v.score, "vertical", v.valid, v.cost)]
    return reference, pairs, read_map(os.path.join(folder, "ground_truth", "disparity_horizontal.tif"))


def orthogonal() -> str:
    import cv2

    from ici_cli.io.images import read_image

    gt = os.path.join(REPO, "sample_data", "orthogonal", "ground_truth")
    mask = lambda n: read_image(os.path.join(gt, n), grayscale=True) > 0  # noqa: E731
    both = mask("nonocc_horizontal.png") & mask("nonocc_vertical.png")
    structures = mask("horizontal_structures.png") | mask("vertical_structures.png")
    horizontal, vertical = mask("horizontal_structures.png") & both, mask("vertical_structures.png") & both
    far = both & (cv2.dilate(structures.astype(np.uint8), np.ones((51, 51), np.uint8)) == 0)
    reference, pairs, truth = orthogonal_pairs()
    h, v = pairs
    fused, seconds = _fused(pairs, reference)

    def cells(d, where):
        e = np.abs(d - truth)[where]
        return f"{np.mean(e):.3f} / {100 * np.mean(e > 1):.1f}"

    rows = [[name, cells(d, horizontal), cells(d, vertical), cells(d, far), f"{seconds.get(name, 0) * 1000:.0f}"]
            for name, d in [("horizontal pair", h.disparity), ("vertical pair", v.disparity), *fused.items()]]
    rows += [[f"evidence, {name} alone", cells(d, horizontal), cells(d, vertical), cells(d, far), ""]
             for name, d in _alone(pairs, reference).items()]
    mae = lambda d, w: float(np.mean(np.abs(d - truth)[w]))  # noqa: E731
    verdicts = []
    for method in ("evidence", "fault"):
        d = fused[method]
        verdicts.append(f"{method}: horizontal structures {mae(d, horizontal) / mae(h.disparity, horizontal):.3f}× the "
                        f"horizontal pair, vertical structures {mae(d, vertical) / mae(v.disparity, vertical):.3f}× the "
                        f"vertical pair (goal ≤ 0.25 both); texture {mae(d, far) / min(mae(h.disparity, far), mae(v.disparity, far)):.2f}× "
                        "the better pair (goal ≤ 1.02)")
    return ("Simulated orthogonal rig (sample_data/orthogonal, 512×384, B = 120 mm both); mean |error| px / bad-1 % "
            "on the thin horizontal structures, the vertical ones, and well-textured areas 25 px from any structure "
            f"({far.sum()} px)\n\n"
            + table(["input", "horizontal structures", "vertical structures", "texture", "fuse ms"], rows)
            + "\n\n" + "\n".join(f"- {v}" for v in verdicts))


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
    sections = [orthogonal(), whole_pair(), point_cloud()]
    if os.path.isdir(os.path.join(DATA, "hci_4d_lf")):
        sections.insert(0, light_field())
    else:
        sections.insert(0, f"HCI light field skipped: no data at {DATA}")
    print("\n\n".join(sections))


if __name__ == "__main__":
    main()
