"""The all-in-focus texture: correspondences from the disparity, gloss seen by one view voted out."""

from __future__ import annotations

import numpy as np
import pytest

from ici_cli.texture import all_in_focus


def _views(disparity, baselines, texture):
    """View i at (k, j) shows the texture at k + d·b_i (so reference pixel k appears at k − d·b_i)."""
    height, width = disparity.shape
    k = np.arange(height, dtype=np.float64)[:, None]
    views = []
    for b in baselines:
        position = k + disparity * b
        views.append(np.stack([np.interp(position[:, j], np.arange(texture.shape[0]), texture[:, j])
                               for j in range(width)], axis=1))
    return np.array(views, np.float32)


def test_views_agree_and_gloss_is_voted_out():
    rng = np.random.default_rng(0)
    texture = rng.uniform(20, 200, (200, 16))
    # whole-pixel shifts, so resampling a view at its correspondence gives the texture sample back exactly
    disparity = np.full((120, 16), 2.0)
    disparity[60:, :] = 1.0
    baselines = [-2.0, -1.0, 0.0, 1.0, 2.0]
    stack = _views(disparity, baselines, texture)
    stack[1, 30:40, 4:8] = 255.0  # a highlight only one view sees
    texture_out = all_in_focus(stack, disparity, baselines, reference=2)
    # away from the borders and the depth edge every view samples the same point: the median is the reference
    rows = np.r_[10:55, 65:110]
    assert np.max(np.abs(texture_out[rows] - stack[2, rows])) < 1e-3
    assert np.all(texture_out[30:40, 4:8] < 250)


def test_reference_gloss_is_replaced_by_the_other_views():
    rng = np.random.default_rng(1)
    texture = rng.uniform(20, 200, (200, 8))
    disparity = np.full((100, 8), 1.0)
    baselines = [-2.0, -1.0, 0.0, 1.0, 2.0]
    stack = _views(disparity, baselines, texture)
    clean = stack[2].copy()
    stack[2, 40:45, 2:5] = 255.0
    out = all_in_focus(stack, disparity, baselines, reference=2)
    assert np.max(np.abs(out[40:45, 2:5] - clean[40:45, 2:5])) < 1e-3


def test_shape_checks():
    with pytest.raises(ValueError, match="baselines"):
        all_in_focus(np.zeros((3, 4, 5)), np.zeros((4, 5)), [0.0, 1.0], reference=0)


@pytest.mark.parametrize("vertical", [True, False])
def test_the_texture_in_blocks_of_rows_is_the_one_in_one_piece(monkeypatch, vertical):
    """A long capture's texture is computed a block of output rows at a time (a sample may lie in any row of a
    view): the same values as one piece, whatever the block (here 5 rows), 8-bit views with holes in the
    disparity."""
    import ici_cli.texture as texture

    rng = np.random.default_rng(2)
    stack = rng.integers(0, 256, (5, 60, 24)).astype(np.uint8)
    disparity = rng.uniform(-2, 3, (60, 24))
    disparity[rng.random(disparity.shape) < 0.1] = np.nan
    baselines = [-2.0, -1.0, 0.0, 1.0, 2.0]
    whole = all_in_focus(stack, disparity, baselines, reference=2, vertical=vertical)
    monkeypatch.setattr(texture, "CHUNK_PIXELS", 5 * 24)
    blocks = all_in_focus(stack, disparity, baselines, reference=2, vertical=vertical)
    assert np.array_equal(whole, blocks)


@pytest.mark.parametrize("views", [1, 2, 3, 5, 8, 9, 11, 16, 17, 24])
def test_the_median_of_views_is_numpys_nanmedian(views):
    """The texture's median (a sorting network, or a sort beyond 16 views, with NaN last) against np.nanmedian,
    the definition: every count of finite views, ties and negative values included."""
    from ici_cli.texture import median_of_views

    rng = np.random.default_rng(3)
    samples = rng.integers(-3, 4, (views, 50, 40)).astype(np.float32) * np.float32(0.75)
    samples[rng.random(samples.shape) < 0.5] = np.nan
    samples[:, 0, :views] = np.nan
    reference = views // 2
    samples[reference] = rng.uniform(0, 255, (50, 40))  # the reference view is always sampled
    assert np.array_equal(median_of_views(samples), np.nanmedian(samples, axis=0))


@pytest.mark.parametrize("n", range(1, 17))
def test_the_sorting_network_sorts_every_input(n):
    """By the 0-1 principle (Knuth, TAOCP vol. 3, 5.3.4): a comparator network sorts every input if it sorts
    every input of zeros and ones; here all 2^n of them."""
    from ici_cli.texture import sorting_network

    values = (np.arange(2 ** n)[:, None] >> np.arange(n)[None, :]) & 1  # row r: the bits of r
    for i, j in sorting_network(n):
        low, high = np.minimum(values[:, i], values[:, j]), np.maximum(values[:, i], values[:, j])
        values[:, i], values[:, j] = low, high
    assert np.all(np.diff(values, axis=1) >= 0)
