"""The coarse-to-fine multi-view search (SGM on a coarse grid, then a continuous Gauss-Newton refinement):
against known sub-pixel disparities, against the full search on the line-scan sample's heights, strips,
threads, the label step, and heights in the user's units."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.images import read_tiff, write_tiff
from ici_cli.match import MatchParameters, match_views
from ici_cli.match.coarse_to_fine import coarse_parameters, uses_coarse_to_fine
from ici_cli.match.stacks import disparity_range_for_heights, stack_geometry

from conftest import REPO

S = REPO / "sample_data" / "ici"


def _texture(shape, seed):
    import cv2

    rng = np.random.default_rng(seed)
    noise = cv2.GaussianBlur(rng.random(shape).astype(np.float32) * 255, (0, 0), 1.3)
    return np.clip((noise - noise.mean()) * 4 + 128, 0, 255).astype(np.float32)


def _views(disparity, baselines, seed=0, noise=0.5, gains=None):
    """Views of one texture: view k at (y, x_v) shows the reference pixel x_r with x_v = x_r − d(y, x_r)·b_k
    (solved by fixed-point iteration; d varies slowly), resampled and rounded to 8 bits like a camera."""
    import cv2

    h, w = disparity.shape
    pad = 32
    texture = _texture((h, w + 2 * pad), seed)
    rng = np.random.default_rng(seed + 1)
    ys = np.repeat(np.arange(h, dtype=np.float32)[:, None], w, 1)
    views = []
    for k, b in enumerate(baselines):
        xv = np.repeat(np.arange(w, dtype=np.float32)[None, :], h, 0)
        xr = xv.copy()
        for _ in range(30):
            d = cv2.remap(disparity.astype(np.float32), xr, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            xr = xv + d * b
        # Lanczos: OpenCV's cubic remap blurs each fraction of a shift differently, a bias of the rendering itself
        view = cv2.remap(texture, xr + pad, ys, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT)
        gain = 1.0 if gains is None else gains[k]
        views.append(np.clip(np.round(view * gain + rng.normal(0, noise, view.shape)), 0, 255).astype(np.uint8))
    return views


def test_the_coarse_grid_is_one_pixel_of_the_widest_view():
    params = MatchParameters(min_disparity=-0.2, max_disparity=1.2, disparity_step=0.01)
    coarse = coarse_parameters(params, [-4.0, -2.0, 2.0, 4.0])
    assert coarse.disparity_step == pytest.approx(0.25)
    assert coarse.min_disparity <= -0.2 - 0.25 + 1e-9 and coarse.max_disparity >= 1.2 + 0.25 - 1e-9
    assert uses_coarse_to_fine(params, [-4.0, -2.0, 2.0, 4.0])
    assert not uses_coarse_to_fine(MatchParameters(disparity_step=1.0), [-2.0, -1.0, 1.0, 2.0])  # nothing finer
    # too few views, or all on one side, for the refinement to beat the full search (docs/matching.md)
    assert not uses_coarse_to_fine(params, [-4.0, 4.0])
    assert not uses_coarse_to_fine(params, [1.0, 2.0, 3.0, 4.0])
    assert uses_coarse_to_fine(dataclasses.replace(params, search="coarse-to-fine"), [2.0])
    with pytest.raises(ValueError, match="unknown search"):
        uses_coarse_to_fine(MatchParameters(search="fast"), [1.0])


def test_slanted_plane_is_recovered_without_pixel_locking():
    """A plane whose disparity sweeps 0.3 … 2.7 px (every fraction) seen by 9 views of a row."""
    h, w = 96, 240
    truth = np.repeat(np.linspace(0.3, 2.7, w, dtype=np.float32)[None, :], h, 0)
    baselines = [-4, -3, -2, -1, 0, 1, 2, 3, 4]
    views = _views(truth, baselines)
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02)
    result = match_views(views[4], views[:4] + views[5:], [-4, -3, -2, -1, 1, 2, 3, 4], params)
    inner = np.s_[12:-12, 40:-40]
    error = (result.disparity - truth)[inner]
    # a continuous refinement has no preferred fraction: mean |error| well below the label step and no
    # correlation with the fractional part of the widest view's shift (the bounds the matcher's sub-pixel
    # targets set for pairs: mean |error| ≤ 0.10 px, |corr| < 0.2; here in px of the unit baseline)
    assert np.mean(np.abs(error)) < 0.01
    fraction = np.mod(truth[inner] * 4, 1.0)
    assert abs(np.corrcoef(error.ravel(), fraction.ravel())[0, 1]) < 0.2


def test_rows_remapped_in_pieces_are_those_of_one_remap(monkeypatch):
    """The view weights sample whole rows through OpenCV's remap, which takes images under 32767 px a side: in
    pieces of a few hundred columns (here; 16k in use) the values are those of one call, at the image's edges
    and beyond them too."""
    import cv2

    from ici_cli.match import coarse_to_fine

    rng = np.random.default_rng(5)
    image = rng.uniform(0, 255, (6, 3000)).astype(np.float32)
    x = rng.uniform(-6, 3006, (6, 2500)).astype(np.float32)
    x[:, :300] = np.sort(x[:, :300])  # a piece within the image's first columns, another beyond its edges
    rows = np.repeat(np.arange(6, dtype=np.float32)[:, None], 2500, axis=1)
    monkeypatch.setattr(coarse_to_fine, "REMAP_COLUMNS", 256)
    for interpolation in (cv2.INTER_NEAREST, cv2.INTER_CUBIC):
        whole = cv2.remap(image, x, rows, interpolation, borderMode=cv2.BORDER_REPLICATE)
        assert np.array_equal(coarse_to_fine._remap_rows(image, x, rows, interpolation), whole)


def test_refinement_of_an_image_a_few_rows_high_and_very_wide():
    """3 rows × 40 000 columns (a stack of a few sensor columns, matched along its triggers): the refinement's
    tiles stay under OpenCV's 32767 px limit of the remap that samples the views (one tile of all columns made
    it fail), and the known disparity of 1 px is reached from a start 0.3 px off."""
    from ici_cli.match.coarse_to_fine import refine

    h, w, pad = 3, 40_000, 8
    texture = _texture((h, w + 2 * pad), seed=3)
    reference = texture[:, pad: pad + w]
    baselines = [-2.0, -1.0, 1.0, 2.0]
    # view b at x shows the reference pixel x + 1·b: it sees the reference pixel x at x − d·b with d = 1
    others = [texture[:, pad + int(b): pad + int(b) + w] for b in baselines]
    start = np.full((h, w), 0.7, np.float32)
    refined = refine(reference, others, baselines, start, low=-3.0, high=3.0)
    assert np.median(np.abs(refined[:, 16:-16] - 1.0)) < 0.01


@pytest.mark.parametrize("baseline", [2.0, -1.0])
def test_one_view_coarse_to_fine_refines_beyond_its_coarse_grid(baseline):
    """One view of baseline 2 (or −1) searched coarse to fine: the coarse grid is 0.5 (1) px apart and the
    refinement must reach every fraction between (it was held within half a fine label of the coarse
    label, an error of up to a quarter of a coarse label: 0.12 px here)."""
    h, w = 96, 240
    truth = np.repeat(np.linspace(0.3, 2.7, w, dtype=np.float32)[None, :], h, 0)
    reference, view = _views(truth, [0.0, baseline])
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02, search="coarse-to-fine")
    result = match_views(reference, [view], [baseline], params)
    error = (result.disparity - truth)[12:-12, 40:-40]
    # one view is noisier than nine (< 0.01 px above); a sub-pixel match still has mean |error| ≤ 0.05 px
    assert np.mean(np.abs(error)) < 0.05


def test_a_gain_between_views_does_not_bias_the_refinement():
    """Views 20 % brighter or darker than the reference (exposure, lighting angle): the local normalisation
    cancels a gain, so the disparity stays what it is with equal views."""
    h, w = 80, 200
    truth = np.full((h, w), 1.37, np.float32)
    baselines = [-2, -1, 0, 1, 2]
    gains = [0.8, 1.2, 1.0, 0.85, 1.15]
    views = _views(truth, baselines, gains=gains)
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02)
    result = match_views(views[2], views[:2] + views[3:], [-2, -1, 1, 2], params)
    assert np.median(np.abs(result.disparity - truth)[10:-10, 20:-20]) < 0.01


def test_noise_on_a_faint_texture_does_not_hold_the_refinement_at_its_start():
    """A plane half-way between two coarse labels (1.375 px: 5.5 labels of 0.25), seen by 9 views of a faint
    texture (a fifth of the contrast) with noise of 2 grey levels. A view's own noisy slope squared inflates
    the Gauss-Newton normal equations and shortens every step, so the result stayed 0.011 px towards its
    whole-label start (with each view's own slope; 0.004 with the template slope)."""
    h, w = 96, 240
    truth = np.full((h, w), 1.375, np.float32)
    baselines = [-4, -3, -2, -1, 0, 1, 2, 3, 4]
    views = _views(truth, baselines, noise=2.0, gains=[0.2] * 9)
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02)
    result = match_views(views[4], views[:4] + views[5:], [-4, -3, -2, -1, 1, 2, 3, 4], params)
    assert abs(np.median((result.disparity - truth)[12:-12, 20:-20])) < 0.006


@pytest.mark.parametrize("truth_px", [1.3, 1.375])
def test_pixels_of_a_faint_texture_are_not_sent_back_to_their_start(truth_px):
    """The same faint, noisy texture, a fifth of a coarse label (1.3 px) and half a label (1.375) from the
    coarse grid. Away from depth edges every pixel takes the last Gauss-Newton iterate: when each pixel kept
    whichever iterate fit best in a σ 1 px window, noise alone made the start look better at 14 % of the pixels
    (1.3 px), which stayed 0.03–0.05 px off; the refinement's own spread here is ~0.01 px, so almost no pixel
    may be 0.03 px off."""
    h, w = 96, 240
    truth = np.full((h, w), truth_px, np.float32)
    views = _views(truth, [-4, -3, -2, -1, 0, 1, 2, 3, 4], noise=2.0, gains=[0.2] * 9)
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02)
    result = match_views(views[4], views[:4] + views[5:], [-4, -3, -2, -1, 1, 2, 3, 4], params)
    error = np.abs(result.disparity - truth)[12:-12, 20:-20]
    assert np.mean(error > 0.03) < 0.01


def test_results_do_not_depend_on_the_number_of_threads(monkeypatch):
    truth = np.repeat(np.linspace(0.5, 2.0, 180, dtype=np.float32)[None, :], 70, 0)
    views = _views(truth, [-2, -1, 0, 1, 2], seed=4)
    params = MatchParameters(min_disparity=0.0, max_disparity=3.0, disparity_step=0.02)
    maps = []
    for threads in ("1", "2"):
        monkeypatch.setenv("ICI_THREADS", threads)
        maps.append(match_views(views[2], views[:2] + views[3:], [-2, -1, 1, 2], params).disparity)
    assert np.array_equal(maps[0], maps[1])


@pytest.fixture(scope="module")
def sample_stack(tmp_path_factory):
    work = tmp_path_factory.mktemp("c2f")
    result = CliRunner().invoke(cli, ["rectify", str(S / "capture.tif"), "--calib", str(S / "calibration.json"),
                                      "-o", str(work / "rectified")])
    assert result.exit_code == 0, result.output
    return work / "rectified" / "rectified.tif"


def _sample_match(stack, **options):
    stack_views = read_tiff(stack)
    sidecar = json.loads(stack.with_suffix(".json").read_text())
    geometry = stack_geometry(stack_views.shape[0], sidecar)
    low, high, step = disparity_range_for_heights(geometry, (-0.5, 3.0), options.pop("step_um", 25.0))
    params = MatchParameters(min_disparity=low, max_disparity=high, disparity_step=step, **options)
    reference, others = geometry.split(stack_views)
    result = match_views(reference, others, geometry.baselines, params, transpose=True)
    return result, np.asarray(geometry.height_per_disparity_mm)


@pytest.mark.slow
def test_strips_do_not_step_at_their_seams(sample_stack):
    """The sample in strips of a few hundred triggers (a small --max-memory) against one piece: the heights
    agree at and between the seams (within 1 µm in the median, 5 µm at the 99th percentile)."""
    whole, per = _sample_match(sample_stack)
    strips, _ = _sample_match(sample_stack, max_memory=48 << 20)
    assert strips.strips > 2
    difference_um = np.abs(whole.disparity - strips.disparity) * per[None, :] * 1000  # (T, W) maps; per column
    assert np.median(difference_um) <= 1.0
    assert np.percentile(difference_um, 99) <= 5.0


def test_strips_matched_by_two_processes_equal_one_process_bit_for_bit(sample_stack):
    """One long capture across workers: the sample in strips of 400 triggers (tasks), matched by one process
    and by two, gives the same maps bit for bit (the strips do not depend on the number of workers)."""
    one, _ = _sample_match(sample_stack, strip_length=400, workers=1)
    two, _ = _sample_match(sample_stack, strip_length=400, workers=2)
    assert one.strips == two.strips >= 3
    for name in ("disparity", "valid", "score", "confidence"):
        assert np.array_equal(getattr(one, name), getattr(two, name), equal_nan=True), name


def test_the_strip_workers_serve_match_after_match_and_a_dead_one_is_replaced(sample_stack):
    """A batch matches capture after capture in one process: the second match runs on the same strip workers
    with the same maps; when a worker dies the match reports it and the next match starts fresh workers."""
    import os
    import signal
    from concurrent.futures.process import BrokenProcessPool

    from ici_cli.match.numpy_backend import strip_pool

    first, _ = _sample_match(sample_stack, strip_length=400, workers=2)
    pool = strip_pool(2)
    second, _ = _sample_match(sample_stack, strip_length=400, workers=2)
    assert strip_pool(2) is pool
    assert np.array_equal(first.disparity, second.disparity, equal_nan=True)
    for pid in list(pool._processes):  # a worker killed (out of memory, say) between two matches
        os.kill(pid, signal.SIGKILL)
    with pytest.raises(BrokenProcessPool):
        _sample_match(sample_stack, strip_length=400, workers=2)
    third, _ = _sample_match(sample_stack, strip_length=400, workers=2)
    assert strip_pool(2) is not pool
    assert np.array_equal(first.disparity, third.disparity, equal_nan=True)


@pytest.mark.slow
def test_the_label_step_does_not_change_the_heights(sample_stack):
    """10 µm and 25 µm labels: the coarse grid is the same, so are the heights (to 0.5 µm in the median)."""
    fine, per = _sample_match(sample_stack, step_um=10.0)
    coarse, _ = _sample_match(sample_stack, step_um=25.0)
    assert np.median(np.abs(fine.disparity - coarse.disparity) * per[None, :] * 1000) <= 0.5


def test_heights_in_mm_become_the_stacks_disparities(tmp_path, sample_stack):
    sidecar = json.loads(sample_stack.with_suffix(".json").read_text())
    per = np.asarray(sidecar["height_per_disparity_mm"])
    result = CliRunner().invoke(cli, ["--json", "match", "--views", str(sample_stack), "--vertical",
                                      "--height-range-mm", "-0.5,3", "--height-step-um", "25",
                                      "--max-memory", str(64 << 20), "-o", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    parameters = json.loads((tmp_path / "m" / "manifest.json").read_text())["parameters"]
    values = {k: v["value"] if isinstance(v, dict) else v for k, v in parameters.items()}
    # the range holds -0.5 … 3 mm in every column, in labels of at most 25 µm of height
    assert values["min_disparity"] <= -0.5 / per.max() + 1e-6 and values["max_disparity"] >= 3.0 / per.min() - 1e-6
    assert values["disparity_step"] * per.max() == pytest.approx(0.025, rel=1e-4)


@pytest.mark.parametrize("args, message", [
    (["PAIR", "--height-range-mm", "0,1"], "need --views"),
    (["--height-range-mm", "0,1", "--min-disparity", "0"], "not both"),
    (["--height-range-mm", "1"], "expected H0,H1"),
    # no range at all: the pairs' default (0 … 63 px, whole px) is 0 … 160 mm in 2.5 mm labels on this rig
    ([], "needs the heights to search: --height-range-mm"),
])
def test_height_options_refuse_what_they_cannot_do(tmp_path, sample_stack, args, message):
    if args and args[0] == "PAIR":
        args = [str(sample_stack), str(sample_stack), *args[1:]]
    else:
        args = ["--views", str(sample_stack), "--vertical", *args]
    result = CliRunner().invoke(cli, ["match", *args, "-o", str(tmp_path / "m")])
    assert result.exit_code == 2
    assert message in result.output
    assert not (tmp_path / "m").exists()


def test_height_options_need_the_rectified_sidecar(tmp_path):
    write_tiff(tmp_path / "stack.tif", np.zeros((3, 40, 60), np.uint8))
    result = CliRunner().invoke(cli, ["match", "--views", str(tmp_path / "stack.tif"), "--height-range-mm", "0,1",
                                      "-o", str(tmp_path / "m")])
    assert result.exit_code == 2
    assert "rectified.json" in result.output and "stack.tif" in result.output


def test_a_rerun_of_match_views_is_skipped(tmp_path, sample_stack):
    """Every parameter (reference view, the stack's baselines, the heights' disparities) is known before the job
    hash is taken, so the same command again does nothing and says so."""
    args = ["--json", "match", "--views", str(sample_stack), "--vertical", "--height-range-mm", "-0.5,3",
            "-o", str(tmp_path / "m")]
    first = CliRunner().invoke(cli, args)
    assert first.exit_code == 0, first.output
    again = CliRunner().invoke(cli, args)
    assert again.exit_code == 0, again.output
    assert json.loads(again.output.strip().splitlines()[-1])["status"] == "skipped"


def _per_view_volume(reference, others, baselines, params):
    """The coarse volume the long way: every view's whole-shift cost volume, summed per side (the definition
    that :func:`multi_view_volume`'s band-by-band computation must reproduce bit for bit)."""
    from ici_cli.match import numpy_backend as nb

    negative, positive = nb._sides(baselines)
    cache: dict = {}
    if params.occlusion == "sides" and negative and positive:
        left, right = (nb._mean_volume(reference, [others[i] for i in side], [baselines[i] for i in side], params,
                                       cache, True) for side in (negative, positive))
        return nb._both_sides(left, right, len(negative), len(positive), params.occlusion_margin)
    return nb._mean_volume(reference, others, baselines, params, cache, True)


@pytest.mark.parametrize("cost, occlusion, baselines, colour, fractional", [
    ("ad_census", "sides", [-3, -1.5, 1, 2.5], False, False),
    ("ad_census", "sides", [-2, -1, 1, 2], True, False),
    ("census", "none", [-2, 1, 2], False, False),
    ("ad_census", "sides", [1, 2, 3], False, True),
])
def test_the_coarse_volume_band_by_band_equals_the_views_volumes_summed(cost, occlusion, baselines, colour,
                                                                        fractional):
    from ici_cli.match.numpy_backend import multi_view_volume

    truth = np.repeat(np.linspace(0.2, 1.8, 150, dtype=np.float32)[None, :], 90, 0)
    views = _views(truth, [0.0, *baselines], seed=7)
    if colour:
        views = [np.stack([v, np.roll(v, 1, 0), 255 - v], axis=2) for v in views]
    if fractional:  # a 12- or 16-bit capture reaches the matcher as float grey levels on the 8-bit scale
        views = [v.astype(np.float32) * np.float32(0.97) + np.float32(3.3) for v in views]
    params = coarse_parameters(MatchParameters(min_disparity=0.0, max_disparity=2.0, disparity_step=0.02,
                                               cost=cost, occlusion=occlusion), baselines)
    reference, others = views[0], views[1:]
    fast = multi_view_volume(reference, others, baselines, params, whole_shifts=True)
    assert np.array_equal(fast, _per_view_volume(reference, others, baselines, params))


def test_the_narrow_normalisation_next_to_depth_edges_equals_it_over_the_whole_image():
    """The edge-aware normalisation computes the narrow window only in the runs of columns next to a depth edge
    of the start; there it must equal the narrow window over the whole image blended by the same weight."""
    import cv2

    from ici_cli.match import coarse_to_fine as c2f

    start = np.zeros((60, 400), np.float32)
    start[:, 120:180] = 1.0  # two depth edges across every row, the rest flat
    start[20:30, 330:340] = 0.75
    views = _views(start, [0.0, -2, -1, 1, 2], seed=3)
    baselines = [-2, -1, 1, 2]
    reference, views_n = c2f.edge_aware_normalised(views[0], views[1:], baselines, start, 3.0)
    # the definition, over the whole image
    h, w = start.shape
    widest = 2
    jump = np.zeros((h, w), bool)
    across = np.abs(np.diff(start, axis=1)) > 1.0 / widest
    along = np.abs(np.diff(start, axis=0)) > 1.0 / widest
    jump[:, :-1] |= across
    jump[:, 1:] |= across
    jump[:-1, :] |= along
    jump[1:, :] |= along
    band = cv2.dilate(jump.astype(np.uint8), np.ones((19, 19), np.uint8))
    weight = cv2.GaussianBlur(band.astype(np.float32), (0, 0), c2f.EDGE_FADE_SIGMA, borderType=cv2.BORDER_REFLECT)

    def blend(image, near):
        wide = c2f.normalised(image, 3.0)
        return wide + near * (c2f.normalised(image, c2f.EDGE_NORMALISE_SIGMA) - wide)

    columns = np.arange(w, dtype=np.float32)[None, :]
    expected = [blend(v, np.take_along_axis(weight, np.clip(np.round(columns + start * np.float32(b)), 0, w - 1)
                                            .astype(np.int64), axis=1)) for v, b in zip(views[1:], baselines)]
    np.testing.assert_allclose(reference, blend(views[0], weight), rtol=0, atol=1e-6)
    for got, want in zip(views_n, expected):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def test_the_weighted_median_in_tiles_is_the_same_in_a_strip_as_in_the_whole_image():
    """The denoising after the refinement filters tiles at fixed places of the whole image (OpenCV's filter bins
    each call's values): a strip with an overlap that holds a tile and the filter's window gives the whole
    image's values bit for bit in its interior, whatever its first column."""
    from ici_cli.match.refine import weighted_median

    rng = np.random.default_rng(5)
    disparity = np.cumsum(rng.normal(0, 0.05, (60, 400)), axis=1).astype(np.float32)
    guide = rng.integers(0, 256, (60, 400)).astype(np.uint8)
    whole = weighted_median(disparity, guide, radius=6, tile=40, axis=1, origin=0)
    for start in (0, 37, 101):
        stop = start + 200
        strip = weighted_median(disparity[:, start:stop], guide[:, start:stop], radius=6, tile=40, axis=1,
                                origin=start)
        inner = slice(46 if start else 0, 200 - 46)  # 40-column tiles and 6 columns of window from each cut
        assert np.array_equal(strip[:, inner], whole[:, start:stop][:, inner]), start
    rows = weighted_median(disparity.T.copy(), guide.T.copy(), radius=6, tile=40, axis=0, origin=0)
    assert np.array_equal(rows, whole.T)


@pytest.mark.slow
@pytest.mark.shared_data
def test_all_nine_views_of_a_light_field_row_and_column_beat_the_best_pair_twice():
    """HCI antinous: the 9 views of the centre row, and of the centre column, matched coarse to fine with the
    defaults, and with the weighted median after the refinement (``--denoise weighted_median --denoise-radius
    6``), are at least 2× better in BadPix(0.07) than the best of the 8 pairs with the reference (the target of
    the multi-view search; the HCI benchmark's BadPix(0.07), 15 px border): the defaults 2.10× / 2.13× (with
    AD-census as the coarse cost, before census became the default there, 2.07× / 1.99×)."""
    from conftest import shared_dataset
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm
    from ici_cli.match import match_views

    folder = shared_dataset("hci_4d_lf") / "antinous"
    truth = read_pfm(folder / "gt_disp_lowres.pfm")

    def bad(d):
        return 100 * float(np.mean(~(np.abs(d - truth)[15:-15, 15:-15] <= 0.07)))

    for axis, ids in (("row", [36 + i for i in range(9)]), ("column", [4 + 9 * i for i in range(9)])):
        views = {i: read_image(folder / f"input_Cam{i:03d}.png") for i in ids}
        others = [i for i in ids if i != 40]
        baselines = [ids.index(i) - 4 for i in others]  # PROVENANCE.md: view k steps from Cam040 shift by k·d
        params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8,
                                 denoise="weighted_median", denoise_radius=6)
        pairs = [bad(match_views(views[40], [views[i]], [b], dataclasses.replace(params, search="full", denoise="none"),
                                 transpose=axis == "column").disparity) for i, b in zip(others, baselines)]
        for nine_views in (dataclasses.replace(params, denoise="none"), params):
            nine = bad(match_views(views[40], [views[i] for i in others], baselines, nine_views,
                                   transpose=axis == "column").disparity)
            assert nine * 2 <= min(pairs), (axis, nine_views.denoise, nine, min(pairs))


def test_a_match_stopped_by_sigterm_leaves_no_shared_memory_behind(sample_stack, tmp_path):
    """The strip workers share the images and maps through files in /dev/shm: a match stopped by SIGTERM (cron,
    systemd, CI) while its workers run says so, exits 143 and leaves neither its output nor any of those files."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from ici_cli.match import shared

    if not shared.available():
        pytest.skip("no writable /dev/shm on this machine: the strips go through the pipes")
    out = tmp_path / "m"
    process = subprocess.Popen([sys.executable, "-m", "ici_cli", "match", "--views", str(sample_stack), "--vertical",
                                "--height-range-mm", "-0.5,3.0", "--strip-length", "200", "--workers", "2",
                                "-o", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pattern = f"{shared.PREFIX}{process.pid}-*"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None and not list(shared.SHARED_FOLDER.glob(pattern)):
        time.sleep(0.02)
    assert list(shared.SHARED_FOLDER.glob(pattern)), "the match never made its shared blocks"
    time.sleep(0.3)  # the workers have strips in hand
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, stderr
    assert "stopped by SIGTERM" in stderr and "Traceback" not in stderr
    assert not list(shared.SHARED_FOLDER.glob(pattern))
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".m")]
    assert os.path.exists(sample_stack)


def test_heights_clamped_at_an_end_of_their_range_are_pointed_out(tmp_path, sample_stack):
    """The sample's stage lies at 0 mm: searched from 0.5 mm up, its heights are clamped at 0.5 mm, and the
    command says which value of --height-range-mm to change; searched from −0.5 mm, nothing is said."""
    def match(heights, name):
        result = CliRunner().invoke(cli, ["match", "--views", str(sample_stack), "--vertical", "--height-range-mm",
                                          heights, "-o", str(tmp_path / name)])
        assert result.exit_code == 0, result.output
        return result.output

    assert "lowest height searched (0.5 mm), clamped there" in match("0.5,3", "high")
    assert "WARNING" not in match("-0.5,3", "whole")


def test_a_view_much_noisier_than_the_others_is_weighted_down():
    """view_weights: views of one texture as clean as each other count fully; a view with sensor noise of
    σ 12 grey levels (the others 0.5) counts less than a tenth."""
    from ici_cli.match.coarse_to_fine import view_weights

    truth = np.full((96, 240), 3.0, np.float32)
    baselines = [-2.0, -1.0, 0.0, 1.0, 2.0]
    views = _views(truth, baselines, seed=4)
    reference, others = views[2], [views[k] for k in (0, 1, 3, 4)]
    assert view_weights(reference, others, [-2.0, -1.0, 1.0, 2.0], truth) == [1.0] * 4
    rng = np.random.default_rng(9)
    others[3] = np.clip(others[3] + rng.normal(0, 12, others[3].shape), 0, 255).astype(np.uint8)
    weights = view_weights(reference, others, [-2.0, -1.0, 1.0, 2.0], truth)
    assert weights[:3] == [1.0] * 3 and weights[3] < 0.1, weights


@pytest.mark.shared_data
def test_one_noisy_view_of_a_light_field_row_does_not_pull_the_others_down():
    """HCI antinous, the centre row: with one end view given sensor noise of σ 10 grey levels, the 9 views stay
    within 10 % of the 8 clean ones in BadPix(0.07) (HCI's measure against its ground truth, 15 px border):
    6.61 % for the 8 clean views, 6.65 % for all 9 with the noisy one weighted down; summed with equal weights
    the noisy view took the 9 to 10.81 %."""
    from conftest import shared_dataset
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm

    folder = shared_dataset("hci_4d_lf") / "antinous"
    truth = read_pfm(folder / "gt_disp_lowres.pfm")

    def bad(d):
        return 100 * float(np.mean(~(np.abs(d - truth)[15:-15, 15:-15] <= 0.07)))

    ids = [36 + i for i in range(9)]
    views = {i: read_image(folder / f"input_Cam{i:03d}.png") for i in ids}
    rng = np.random.default_rng(1)
    views[44] = np.clip(views[44] + rng.normal(0, 10, views[44].shape), 0, 255).astype(np.float32)
    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8)
    scores = {}
    for name, others in (("clean", [i for i in ids if i not in (40, 44)]), ("all", [i for i in ids if i != 40])):
        # PROVENANCE.md: view k steps from Cam040 shifts by k·d
        result = match_views(views[40], [views[i] for i in others], [ids.index(i) - 4 for i in others], params)
        scores[name] = bad(result.disparity)
    assert scores["all"] <= 1.1 * scores["clean"], scores


@pytest.mark.shared_data
def test_each_view_under_its_own_lighting_does_not_change_a_light_field_row():
    """HCI antinous, the centre row, each view under a lighting gradient of its own (±10 % across the image, in
    a direction 40° further round per view, as the lamps of a rig or the sensor rows of a line-scan camera see
    the part): the default matches the 9 views within 0.5 points of BadPix(0.07) of the views as recorded
    (HCI's measure against its ground truth, 15 px border): 5.88 → 6.17 %. With AD-census as the coarse cost,
    which the views' histograms alone would choose (they hardly move), 5.98 → 7.38 %."""
    from conftest import shared_dataset
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_pfm

    folder = shared_dataset("hci_4d_lf") / "antinous"
    truth = read_pfm(folder / "gt_disp_lowres.pfm")

    def bad(d):
        return 100 * float(np.mean(~(np.abs(d - truth)[15:-15, 15:-15] <= 0.07)))

    ids = [36 + i for i in range(9)]
    views = {i: read_image(folder / f"input_Cam{i:03d}.png").astype(np.float32) for i in ids}
    h, w = views[40].shape[:2]
    y, x = np.mgrid[0:h, 0:w]

    def lit(view, k):
        angle = np.deg2rad(40 * k)
        gain = 1 + 0.1 * ((x - w / 2) * np.cos(angle) + (y - h / 2) * np.sin(angle)) / (max(h, w) / 2)
        return np.clip(view * (gain[..., None] if view.ndim == 3 else gain), 0, 255)

    params = MatchParameters(min_disparity=-3.5, max_disparity=3.5, disparity_step=0.05, p1=8)
    others = [i for i in ids if i != 40]
    scores = []
    for stack in (views, {i: lit(views[i], n) for n, i in enumerate(ids)}):
        # PROVENANCE.md: view k steps from Cam040 shifts by k·d
        result = match_views(stack[40], [stack[i] for i in others], [ids.index(i) - 4 for i in others], params)
        assert result.cost == "census"
        scores.append(bad(result.disparity))
    assert scores[1] <= scores[0] + 0.5, scores


def test_a_noisy_sensor_row_is_weighted_down_and_named(tmp_path, sample_stack):
    """The sample's rectified stack with its last view (one sensor row) given noise of σ 12 grey levels where
    it has data: `ici match --views` names that view in a warning and records every view's weight, and the
    heights stay within 40 µm RMS of the clean stack's (measured 29 µm; with the views' costs summed with equal
    weights 61 µm, the refinement's own noise on the bare stage ~30 µm, docs/matching.md)."""
    import shutil

    clean, per = _sample_match(sample_stack)
    views = read_tiff(sample_stack).astype(np.float32)
    rng = np.random.default_rng(3)
    views[8] = np.clip(views[8] + rng.normal(0, 12, views[8].shape) * (views[8] > 0), 0, 255)
    noisy = tmp_path / "noisy" / "rectified.tif"
    noisy.parent.mkdir()
    write_tiff(noisy, np.round(views).astype(np.uint8))
    shutil.copy(sample_stack.with_suffix(".json"), noisy.with_suffix(".json"))
    result = CliRunner().invoke(cli, ["match", "--views", str(noisy), "--vertical", "--height-range-mm", "-0.5,3",
                                      "-o", str(tmp_path / "m")])
    assert result.exit_code == 0, result.output
    assert "view 8 (weight" in result.output and "view 7" not in result.output, result.output
    weights = json.loads((tmp_path / "m" / "manifest.json").read_text())["results"]["view_weights"]
    assert len(weights) == 8 and weights[:7] == [1.0] * 7 and weights[7] < 0.1, weights
    noisy_disparity = read_tiff(tmp_path / "m" / "disparity.tif")
    assert noisy_disparity.shape == clean.disparity.shape
    difference_um = (noisy_disparity - clean.disparity) * per[None, :] * 1000
    assert np.sqrt(np.mean(difference_um[50:-80] ** 2)) <= 40.0  # the ends: triggers some views never saw
