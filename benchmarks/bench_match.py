"""Matcher benchmarks: accuracy on Middlebury v2, speed against OpenCV StereoSGBM in the
same process, linear scaling in H·W·D, peak memory untiled and tiled, and light-field matching on
HCI antinous.

Run: .venv/bin/python benchmarks/bench_match.py [--quick]   (reads ../shared/data; skips what is absent)
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks.common import best_of, measure, table  # noqa: E402

DATA = os.environ.get("ICI_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data"))
MIDDLEBURY = {"tsukuba": (16, 3.26, 3.3), "venus": (8, 1.00, 1.5), "teddy": (4, 6.02, 6.5), "cones": (4, 3.06, 3.5)}


def _load(scene):
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    folder = os.path.join(DATA, "middlebury_v2", scene)
    left, right = read_image(os.path.join(folder, "imL.png")), read_image(os.path.join(folder, "imR.png"))
    truth = read_map(os.path.join(folder, "groundtruth.png"), format="middlebury", scale=MIDDLEBURY[scene][0])
    nonocc = read_image(os.path.join(folder, "nonocc.png"), grayscale=True) > 0
    labels = int(open(os.path.join(folder, "info.txt")).read().split()[1])
    return left, right, truth, nonocc, labels


def _bad1(disparity, truth, mask):
    from ici_cli.evaluate import evaluate

    s = evaluate(disparity, truth, mask=mask, thresholds=(1.0,))["mask"]["bad_1"]
    return s["dense_percent"], s["valid_only_percent"]


def accuracy() -> str:
    from ici_cli.match import MatchParameters, match_pair

    rows = []
    for scene, (_, published, bound) in MIDDLEBURY.items():
        left, right, truth, nonocc, labels = _load(scene)
        params = MatchParameters(min_disparity=0, max_disparity=labels - 1)
        ours = match_pair(left, right, params)
        dense, _ = _bad1(ours.disparity, truth, nonocc)
        raw = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=labels - 1, fill=False,
                                                      opencv_mode="hh"), backend="opencv")
        cv_dense, cv_valid = _bad1(raw.disparity, truth, nonocc)  # SGBM-HH's own output, invalid = error
        filled = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=labels - 1,
                                                         opencv_mode="hh"), backend="opencv")
        cv_filled, _ = _bad1(filled.disparity, truth, nonocc)
        rows.append([scene, f"{dense:.2f}", f"{bound}", f"{published}", "yes" if dense <= bound else "NO",
                     f"{cv_dense:.2f} ({cv_valid:.2f} valid only)", f"{cv_filled:.2f}",
                     f"{dense / cv_dense:.2f}", "yes" if dense <= cv_dense / 2 else "NO"])
    return ("Middlebury v2, non-occluded bad-1.0 %, dense (our holes filled); one parameter set for all scenes\n\n"
            + table(["scene", "numpy SGM", "target ≤", "published SGM", "meets target", "OpenCV SGBM-HH dense",
                     "OpenCV HH + our fill", "ratio to OpenCV dense", "≤ ½ OpenCV"], rows))


def speed(repeats: int) -> str:
    import cv2

    from ici_cli.match import MatchParameters, match_pair

    left, right, _, _, _ = _load("teddy")
    rows = []
    for paths, mode in ((8, "hh"), (4, "hh4"), (16, "hh")):
        ours_params = MatchParameters(min_disparity=0, max_disparity=63, paths=paths)
        cv_params = MatchParameters(min_disparity=0, max_disparity=63, opencv_mode=mode, fill=False)
        matcher = __import__("ici_cli.match.opencv_backend", fromlist=["x"]).sgbm_matcher(cv_params, 3)
        bgr_l, bgr_r = cv2.cvtColor(left, cv2.COLOR_RGB2BGR), cv2.cvtColor(right, cv2.COLOR_RGB2BGR)
        match_pair(left, right, ours_params)  # warm up both
        matcher.compute(bgr_l, bgr_r)
        t_ours = best_of(lambda: match_pair(left, right, ours_params), repeats)
        t_cv = best_of(lambda: matcher.compute(bgr_l, bgr_r), repeats)
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        t_cv1 = best_of(lambda: matcher.compute(bgr_l, bgr_r), repeats)
        cv2.setNumThreads(threads)
        rows.append([f"numpy {paths} paths vs OpenCV {mode.upper()}", f"{t_ours * 1000:.0f}", f"{t_cv * 1000:.0f}",
                     f"{t_ours / t_cv:.2f}", f"{t_cv1 * 1000:.0f}", f"{t_ours / t_cv1:.2f}",
                     ("≤ 5: yes" if t_ours / t_cv <= 5 else "≤ 5: NO") if paths != 16 else "—"])
    return (f"Teddy 450×375, 64 disparities, whole pipeline (cost, SGM, checks, fill), best of {repeats}, same process\n\n"
            + table(["run", "numpy ms", "OpenCV ms", "ratio", "OpenCV 1 thread ms", "ratio to 1 thread", "target"],
                    rows))


def scaling(repeats: int) -> str:
    import cv2

    from ici_cli.match import MatchParameters, match_pair

    left, right, _, _, _ = _load("teddy")
    rows = []
    for scale, labels in ((0.5, 32), (1.0, 64), (1.5, 96), (2.0, 128)):
        size = (int(left.shape[1] * scale), int(left.shape[0] * scale))
        l, r = cv2.resize(left, size), cv2.resize(right, size)
        params = MatchParameters(min_disparity=0, max_disparity=labels - 1)
        match_pair(l, r, params)
        seconds = best_of(lambda: match_pair(l, r, params), max(1, repeats // 2))
        cells = size[0] * size[1] * labels
        rows.append([f"{size[0]}×{size[1]}", labels, f"{cells / 1e6:.1f}", f"{seconds:.3f}",
                     f"{seconds / cells * 1e9:.1f}"])
    return ("Scaling (numpy, 8 paths): time per volume cell should stay flat\n\n"
            + table(["size", "disparities", "Mcells H·W·D", "seconds", "ns per cell"], rows))


def _untiled_peak():
    from ici_cli.match import MatchParameters, match_pair

    left, right, _, _, _ = _load("teddy")
    params = MatchParameters(min_disparity=0, max_disparity=63)
    match_pair(left, right, params)
    tracemalloc.start()
    match_pair(left, right, params)
    _, peak = tracemalloc.get_traced_memory()
    return peak


def _tiled_run():
    from ici_cli.match import MatchParameters, match_pair

    rng = np.random.default_rng(0)
    import cv2

    texture = cv2.GaussianBlur(rng.random((16000, 2048 + 32)).astype(np.float32), (0, 0), 1.0)
    texture = np.clip(texture * 1500 - 600, 0, 255).astype(np.uint8)
    left, right = texture[:, 4: 4 + 2048].copy(), texture[:, 16: 16 + 2048].copy()  # right(x) = left(x + 12): d = 12
    del texture
    start = time.perf_counter()
    result = match_pair(left, right, MatchParameters(min_disparity=0, max_disparity=63))
    seconds = time.perf_counter() - start
    good = float(np.mean(np.abs(result.disparity[:, 80:-16] - 12) <= 1))
    return seconds, result.strips, good


def memory() -> str:
    _, rss, peak = measure(_untiled_peak)
    volume = 450 * 375 * 64 * 2
    rows = [["Teddy untiled, traced NumPy peak", f"{peak / 2**20:.1f}", f"{volume / 2**20:.1f}", f"{peak / volume:.2f}",
             "≤ 3: yes" if peak <= 3 * volume else "≤ 3: NO"]]
    seconds, rss, (took, strips, good) = measure(_tiled_run)
    rows.append([f"16000×2048, 64 disparities, default --max-memory 2 GiB: {strips} strips, {took:.0f} s, "
                 f"{100 * good:.1f} % within 1 px", f"{rss:.0f} (process RSS)", f"{16000 * 2048 * 64 * 2 / 2**20:.0f}",
                 f"{rss * 2**20 / (16000 * 2048 * 64 * 2):.2f}", "volumes ≤ 2 GiB: yes" if rss < 2048 + 1024 else "NO"])
    return ("Memory (peak; the cost volume counted as H·W·D·2 bytes)\n\n"
            + table(["run", "peak MiB", "cost volume MiB", "ratio", "target"], rows))


def light_field() -> str:
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm
    from ici_cli.match import MatchParameters, match_views

    folder = os.path.join(DATA, "hci_4d_lf", "antinous")
    truth = read_pfm(os.path.join(folder, "gt_disp_lowres.pfm"))
    views = {i: read_image(os.path.join(folder, f"input_Cam{i:03d}.png")) for i in range(36, 45)}
    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8, p2=120)
    border = 15  # HCI evaluation leaves out a 15 px border

    def scores(disparity):
        error = np.abs(disparity - truth)[border:-border, border:-border]
        return 100 * np.mean(error > 0.07), 100 * np.mean(error**2)

    rows = []
    start = time.perf_counter()
    nine = match_views(views[40], [views[i] for i in range(36, 45) if i != 40], [i - 40 for i in range(36, 45) if i != 40],
                       params)
    t9 = time.perf_counter() - start
    bad9, mse9 = scores(nine.disparity)
    pairs = {}
    for k in (1, 2, 3, 4):
        start = time.perf_counter()
        result = match_views(views[40], [views[40 + k]], [k], params)
        pairs[k] = (*scores(result.disparity), time.perf_counter() - start)
        rows.append([f"2 views Cam040/Cam{40 + k:03d} (baseline {k}, disparity ÷ {k})", f"{pairs[k][0]:.2f}",
                     f"{pairs[k][1]:.2f}", f"{pairs[k][2]:.1f}"])
    rows.append(["9 views Cam036..Cam044", f"{bad9:.2f}", f"{mse9:.2f}", f"{t9:.1f}"])
    best = min(p[0] for p in pairs.values())
    return ("HCI 4D light field, antinous, centre row; BadPix(0.07) % and MSE×100 on the centre view (15 px border "
            "left out); labels −3.5..3.5 px per view step in 0.05\n\n"
            + table(["input", "BadPix(0.07)", "MSE×100", "seconds"], rows)
            + f"\n\n9 views vs Cam040/Cam041: {pairs[1][0] / bad9:.2f}× better; vs the best pair (≤ {best:.2f}): "
              f"{best / bad9:.2f}× (target ≥ 2×)")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer repeats, no 16000×2048 run")
    parser.add_argument("--only-memory", action="store_true", help="only the memory table")
    args = parser.parse_args()
    if args.only_memory:
        print(memory())
        return
    if not os.path.isdir(os.path.join(DATA, "middlebury_v2")):
        print(f"skipped: no Middlebury data at {DATA}")
        return
    repeats = 3 if args.quick else 7
    sections = [accuracy(), speed(repeats), scaling(repeats)]
    sections.append(memory() if not args.quick else "")
    if os.path.isdir(os.path.join(DATA, "hci_4d_lf")):
        sections.append(light_field())
    print("\n\n".join(s for s in sections if s))


if __name__ == "__main__":
    main()
