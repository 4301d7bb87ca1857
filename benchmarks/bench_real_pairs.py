"""The matcher on real pairs: Middlebury v2 and the Middlebury 2014 pairs with a right view under another
exposure and other lighting, against OpenCV StereoSGBM (MODE_HH) in the same run; the radiometric sweep
(gain, offset, gamma, vignetting, a lighting gradient applied to the right view); sub-pixel bias on real
images shifted by known fractions and on a slanted plane; how well the confidence orders the errors; speed on
Teddy.

Run: .venv/bin/python benchmarks/bench_real_pairs.py [--quick | --only-confidence]   (reads ../shared/data; skips what is absent)
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import best_of_interleaved, table  # noqa: E402

DATA = Path(os.environ.get("ICI_SHARED_DATA", ROOT.parent / "shared" / "data"))
V2 = {"tsukuba": 16, "venus": 8, "teddy": 4, "cones": 4}  # GT scale (PROVENANCE.md)
PAIRS_2014 = [("Motorcycle", "im1.png"), ("Motorcycle", "im1E.png"), ("Piano", "im1.png"), ("Piano", "im1L.png")]


def real_pairs() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]]:
    """(name, left, right, GT disparity px (NaN unknown), non-occluded mask, largest disparity) of every pair."""
    from ici_cli.evaluate import scored_pixels
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    pairs = []
    for scene, scale in V2.items():
        folder = DATA / "middlebury_v2" / scene
        if not folder.is_dir():
            continue
        truth = read_map(folder / "groundtruth.png", format="middlebury", scale=scale)
        labels = int((folder / "info.txt").read_text().split()[1])
        pairs.append((scene, read_image(folder / "imL.png"), read_image(folder / "imR.png"), truth,
                      scored_pixels(read_image(folder / "nonocc.png", grayscale=True)), labels - 1))
    for scene, right in PAIRS_2014:
        folder = DATA / "middlebury_2014" / scene
        if not folder.is_dir():
            continue
        truth = read_map(folder / "disp0.pfm")
        ndisp = int(next(line for line in (folder / "calib.txt").read_text().splitlines()
                         if line.startswith("ndisp")).split("=")[1])
        pairs.append((f"{scene} im0/{right[:-4]}", read_image(folder / "im0.png"), read_image(folder / right),
                      np.where(np.isfinite(truth), truth, np.nan),
                      scored_pixels(read_image(folder / "mask0nocc.png", grayscale=True)), ndisp - 1))
    return pairs


def bad1(disparity, truth, mask) -> float:
    """Dense bad-1.0 % on the mask's pixels with GT (a pixel without an estimate counts as an error)."""
    known = mask & np.isfinite(truth) & (truth > 0)
    error = np.abs(np.nan_to_num(disparity, nan=1e6) - truth)
    return 100.0 * float(np.mean(error[known] > 1.0))


def _match(left, right, largest, backend="numpy", **options):
    from ici_cli.match import MatchParameters, match_pair

    params = MatchParameters(min_disparity=0, max_disparity=largest, **options)
    if backend == "opencv":  # OpenCV's own output: its holes, its sub-pixel, the rows as given
        params = MatchParameters(min_disparity=0, max_disparity=largest, fill=False, refinement="parabola",
                                 align_rows=False, **options)
    return match_pair(left, right, params, backend=backend)


def rows(pairs) -> str:
    """The offset of each pair's rows that its first match measures, and the dense bad-1 without and with the
    re-alignment: as given, and with the right view moved by a rectification error of +0.5 and −1 px."""
    from ici_cli.match.alignment import resample_rows

    cells = []
    for name, left, right, truth, mask, largest in pairs:
        result = _match(left, right, largest)
        row = [name, f"{result.row_offset_measured_px:+.3f}", f"{result.row_offset_px:+.3f}",
               f"{bad1(_match(left, right, largest, align_rows=False).disparity, truth, mask):.2f}",
               f"{bad1(result.disparity, truth, mask):.2f}"]
        for offset in (0.5, -1.0):
            moved = resample_rows(right, offset)
            row.append(f"{bad1(_match(left, moved, largest, align_rows=False).disparity, truth, mask):.2f} → "
                       f"{bad1(_match(left, moved, largest).disparity, truth, mask):.2f}")
        cells.append(row)
    return ("Rows: the offset across the epipolar lines measured at the first match (px; the second view moved by "
            "'applied' before the final match), dense bad-1.0 % with --no-align-rows and by default; then the right "
            "view moved by a rectification error (Lanczos-3 down its columns), --no-align-rows → default\n\n"
            + table(["pair", "measured", "applied", "--no-align-rows", "default", "moved +0.5 px", "moved −1 px"],
                    cells))


def accuracy(pairs) -> str:
    rows = []
    for name, left, right, truth, mask, largest in pairs:
        ours = bad1(_match(left, right, largest).disparity, truth, mask)
        census = bad1(_match(left, right, largest, cost="census").disparity, truth, mask)
        ad = bad1(_match(left, right, largest, cost="ad_census").disparity, truth, mask)
        cv = bad1(_match(left, right, largest, backend="opencv").disparity, truth, mask)
        rows.append([name, f"{ours:.2f}", f"{census:.2f}", f"{ad:.2f}", f"{cv:.2f}", f"{ours / cv:.2f}",
                     "yes" if ours <= cv / 2 else "no"])
    return ("Real pairs, dense bad-1.0 % on non-occluded pixels (Middlebury v2 GT and the 2014 quarter-size GT); "
            "OpenCV StereoSGBM MODE_HH (its own output, holes = errors) in the same run\n\n"
            + table(["pair", "ici default", "ici --cost census", "ici --cost ad_census", "OpenCV SGBM-HH",
                     "default / OpenCV", "≤ ½ OpenCV"], rows))


def radiometric(pairs, **options) -> str:
    from ici_cli.simulate.radiometry import BETWEEN_VIEWS

    rows = []
    worst = 0.0
    for name, left, right, truth, mask, largest in pairs:
        base = bad1(_match(left, right, largest, **options).disparity, truth, mask)
        cells = [name, f"{base:.2f}"]
        for change in BETWEEN_VIEWS:
            moved = bad1(_match(left, change(right), largest, **options).disparity, truth, mask) - base
            worst = max(worst, abs(moved))
            cells.append(f"{moved:+.2f}")
        rows.append(cells)
    which = ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in options.items()) or "the default matcher"
    return (f"Radiometric sweep: the right view's grey levels changed as another camera would ({which}); "
            "change of the dense bad-1.0 % in points (a gain of 2 or an offset of ±40 saturates part of some "
            "views: the texture there is lost)\n\n"
            + table(["pair", "unchanged", *[c.name for c in BETWEEN_VIEWS]], rows)
            + f"\n\nLargest change: {worst:.2f} points (target ≤ 1)")


def sparsification_auc(confidence: np.ndarray, error: np.ndarray) -> float:
    """Area under the sparsification curve: the bad-1.0 % of the most confident x % of the pixels, averaged over
    x = 5, 10, … 100 % (lower is better; ties in confidence broken at random, seeded)."""
    jitter = np.random.default_rng(0).uniform(0, 1e-6, confidence.size)
    order = np.argsort(-(confidence + jitter), kind="stable")
    wrong = np.cumsum(error[order] > 1.0)
    counts = np.maximum((np.arange(1, 21) / 20 * error.size).astype(int), 1)
    return 100.0 * float(np.mean(wrong[counts - 1] / counts))


def confidence(pairs) -> str:
    """How well each measure orders the pixels by their error: the default matcher's dense map, sparsified by its
    confidence.tif (1 − best / second-best aggregated cost: the cost-curve ratio), by its score (1 − the matching
    cost at the chosen disparity), and by the left-right difference (the pair matched the other way too)."""
    from ici_cli.match import MatchParameters, match_pair

    rows = []
    for name, left, right, truth, mask, largest in pairs:
        params = MatchParameters(min_disparity=0, max_disparity=largest)
        result = match_pair(left, right, params)
        # the right view as reference: both images mirrored, so the other camera is again on the right
        back = match_pair(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), params)
        right_disparity = back.disparity[:, ::-1]
        h, w = result.disparity.shape
        x = np.clip(np.round(np.arange(w)[None, :] - result.disparity), 0, w - 1).astype(int)
        difference = np.abs(result.disparity - right_disparity[np.arange(h)[:, None], x])
        known = mask & np.isfinite(truth) & (truth > 0)
        error = np.abs(result.disparity - truth)[known]
        measures = [result.confidence[known], 1.0 - result.score[known], -difference[known], -error]
        aucs = [sparsification_auc(m, error) for m in measures]
        rows.append([name, f"{100 * np.mean(error > 1):.2f}", *[f"{a:.2f}" for a in aucs]])
    return ("Confidence: area under the sparsification curve (bad-1.0 % of the most confident 5, 10 … 100 % of the "
            "non-occluded pixels, averaged; lower is better) of the default matcher's dense map, by each measure; "
            "'all pixels' is the map's bad-1 (no ordering), 'oracle' orders by the true error (the floor)\n\n"
            + table(["pair", "all pixels", "confidence.tif (cost-curve ratio)", "score (1 − cost)",
                     "left-right difference", "oracle"], rows))


def shifted_pair(image: np.ndarray, shift: float) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) with right(x) = left(x + shift), by an exact Fourier shift of each row (band-limited,
    no interpolation kernel of ours or OpenCV's), cropped away from the wrapped border."""
    from ici_cli.match.costs import grey

    g = grey(image).astype(np.float64)
    w = g.shape[1]
    frequencies = np.fft.fftfreq(w)
    shifted = np.real(np.fft.ifft(np.fft.fft(g, axis=1) * np.exp(2j * np.pi * frequencies * shift)[None, :], axis=1))
    crop = np.s_[:, 24: w - 24]
    return (np.clip(np.round(g[crop]), 0, 255).astype(np.uint8),
            np.clip(np.round(shifted[crop]), 0, 255).astype(np.uint8))


def subpixel() -> str:
    from ici_cli.io.images import read_image

    folder = DATA / "middlebury_v2" / "teddy"
    if not folder.is_dir():
        return "Sub-pixel: skipped, no Middlebury v2 data"
    image = read_image(folder / "imL.png")
    rows = []
    for label, backend, options in (("ici default (parabola)", "numpy", {}),
                                    ("ici --refinement continuous", "numpy", {"refinement": "continuous"}),
                                    ("OpenCV SGBM-HH, its 1/16 px", "opencv", {"fill": True}),
                                    ("OpenCV SGBM-HH + our continuous refinement", "opencv",
                                     {"fill": True, "refinement": "continuous"})):
        from ici_cli.match import MatchParameters, match_pair

        cells = [label]
        for shift in (5.25, 7.3, 9.5, 11.75):
            left, right = shifted_pair(image, shift)
            if backend == "opencv":
                params = MatchParameters(min_disparity=0, max_disparity=31, **{"refinement": "parabola", **options})
            else:
                params = MatchParameters(min_disparity=0, max_disparity=31, **options)
            d = match_pair(left, right, params, backend=backend).disparity[16:-16, 40:-40]
            cells.append(f"{float(np.nanmedian(d)) - shift:+.3f}")
        rows.append(cells)
    return ("Sub-pixel bias on a real image (Teddy's left view) shifted by known fractions (exact Fourier shift): "
            "median disparity − shift, px (target |bias| ≤ 0.05)\n\n"
            + table(["matcher", "5.25", "7.3", "9.5", "11.75"], rows))


def speed(repeats: int) -> str:
    from ici_cli.match import MatchParameters, match_pair

    pairs = {p[0]: p for p in real_pairs()}
    if "teddy" not in pairs:
        return "Speed: skipped, no Teddy"
    _, left, right, _, _, largest = pairs["teddy"]

    ours, cv, unaligned = best_of_interleaved([
        lambda: match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=largest)),
        lambda: match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=largest,
                                                        refinement="parabola", align_rows=False), backend="opencv"),
        lambda: match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=largest, align_rows=False)),
    ], repeats)
    return (f"Speed on Teddy (450×375, disparities 0 … {largest}, 8 paths), best of {repeats} rounds that run "
            f"each in turn: "
            f"ici {ours:.3f} s, OpenCV SGBM-HH {cv:.3f} s, ratio {ours / cv:.2f}× (target ≤ 3×); "
            f"ici --no-align-rows {unaligned:.3f} s ({unaligned / cv:.2f}×: the rows' measure is the difference)")


def main() -> None:
    pairs = real_pairs()
    if not pairs:
        print(f"skipped: no Middlebury data at {DATA}")
        return
    quick = "--quick" in sys.argv
    some = pairs if not quick else pairs[:2]
    sections = [accuracy(pairs), rows(pairs), radiometric(some), radiometric(some, cost="census"), subpixel(),
                confidence(pairs), speed(3 if quick else 7)]
    if "--only-speed" in sys.argv:
        sections = [speed(15)]
    if "--only-rows" in sys.argv:
        sections = [rows(pairs), speed(7)]
    if "--only-confidence" in sys.argv:
        sections = [confidence(pairs)]
    if "--only-census-sweep" in sys.argv:
        sections = [radiometric(some, cost="census")]
    print("\n\n".join(sections))


if __name__ == "__main__":
    main()
