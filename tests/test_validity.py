"""What each pixel's validity means (validity.tif) and input masks: checked against the Middlebury v2 occlusion
masks and against pairs of a real image with a known whole-pixel shift, where the geometry says which pixels can
have a match."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ici_cli.match import MatchParameters, match_pair
from ici_cli.match.validity import BIT, Masks, invalidating

from conftest import shared_dataset

SHIFT = 12  # px, the known disparity of the shifted pairs: right(x) = left(x + SHIFT)


def _scene(name):
    from ici_cli.io.images import read_image

    folder = shared_dataset("middlebury_v2") / name
    # PROVENANCE.md: nonocc.png 255 = non-occluded with ground truth; all.png 255 = evaluated incl. half-occluded
    nonocc = read_image(folder / "nonocc.png", grayscale=True) == 255
    everything = read_image(folder / "all.png", grayscale=True) == 255
    return read_image(folder / "imL.png"), read_image(folder / "imR.png"), nonocc, everything


def _shifted_teddy():
    from ici_cli.io.images import read_image

    return _with_shifted_right(read_image(shared_dataset("middlebury_v2") / "teddy" / "imL.png", grayscale=True))


def _with_shifted_right(left):
    """``left`` and a right view that is it moved by SHIFT px (a whole-pixel shift is exact; its last SHIFT
    columns are new)."""
    right = np.empty_like(left)
    right[:, : -SHIFT] = left[:, SHIFT:]
    right[:, -SHIFT:] = left[:, -1:]
    return left, right


@pytest.mark.parametrize("scene, disparities", [("teddy", 59), ("cones", 59), ("tsukuba", 15), ("venus", 19)])
def test_occluded_pixels_are_the_ones_middlebury_marks_occluded(scene, disparities):
    """The left-right check's "occluded" bit lands on Middlebury's half-occluded pixels (all.png minus nonocc.png):
    measured 6.5-15× their share of the image, finding 48-79 % of them."""
    left, right, nonocc, everything = _scene(scene)
    result = match_pair(left, right, MatchParameters(max_disparity=disparities))
    truly = everything & ~nonocc
    flagged = (result.validity & BIT["occluded"]) != 0
    assert truly[flagged].mean() >= 5 * truly.mean()
    assert flagged[truly].mean() >= 0.4


def test_the_range_bits_follow_the_geometry():
    """With disparities 20…40 the reference columns 0…19 have no match inside the other image, 20…39 only part of
    the range: both bits exactly there, and the first pixels are invalid (then filled)."""
    left, right = _shifted_teddy()
    result = match_pair(left, right, MatchParameters(min_disparity=20, max_disparity=40, lr_check=-1))
    none = (result.validity & BIT["no_match_in_range"]) != 0
    part = (result.validity & BIT["range_incomplete"]) != 0
    assert none[:, :20].all() and not none[:, 20:].any()
    assert part[:, 20:40].all() and not part[:, :20].any() and not part[:, 40:].any()
    assert not result.valid[:, :20].any()
    assert ((result.validity[:, :20] & BIT["filled"]) != 0).all()


def test_filled_and_border_and_low_texture_bits():
    left, right = _shifted_teddy()
    left = left.copy()
    left[150:200, 200:260] = 128  # a patch without texture
    right[150:200, 200 - SHIFT: 260 - SHIFT] = 128
    result = match_pair(left, right, MatchParameters(max_disparity=31))
    codes = result.validity
    assert np.array_equal((codes & BIT["filled"]) != 0, ~result.valid & np.isfinite(result.disparity))
    flat = (codes & BIT["low_texture"]) != 0
    assert flat[160:190, 210:250].all()  # inside the patch, the census window sees one grey level
    assert flat[:, 300:].mean() < 0.2  # Teddy's textured right part
    border = (codes & BIT["border"]) != 0  # census window 9 × 7: 4 columns and 3 rows at each edge
    assert border[:, :4].all() and border[:3].all() and not border[3:-3, 4:-4].any()
    assert not np.any(result.valid & invalidating(codes))  # a valid pixel carries no invalidating reason


def test_masked_reference_pixels_have_no_disparity_even_filled():
    left, right = _shifted_teddy()
    mask = np.ones(left.shape, bool)
    mask[100:140, 150:230] = False
    for backend in ("numpy", "opencv"):
        result = match_pair(left, right, MatchParameters(max_disparity=31), backend=backend, masks=Masks(mask, None))
        assert np.isnan(result.disparity[~mask]).all(), backend
        assert not result.valid[~mask].any(), backend
        assert ((result.validity[~mask] & BIT["masked_reference"]) != 0).all(), backend
        assert np.isfinite(result.disparity[mask]).all(), backend  # the rest is still dense


def test_masked_pixels_of_the_other_image_are_never_a_match():
    """A band of the right image without data: pixels whose true match lies in it lose their evidence, become
    invalid (mostly occluded by the left-right check) instead of matching something in the band; elsewhere the
    result is the true shift as without the mask."""
    left, right = _shifted_teddy()
    band = np.ones(right.shape, bool)
    band[:, 200:240] = False
    params = MatchParameters(max_disparity=31)
    result = match_pair(left, right, params, masks=Masks(None, band))
    matched_in_band = np.zeros(left.shape, bool)
    matched_in_band[:, 200 + SHIFT: 240 + SHIFT] = True  # their true match x − SHIFT is in the band
    inner = matched_in_band.copy()
    inner[:, : 200 + SHIFT + 4] = inner[:, 240 + SHIFT - 4:] = False  # census window half-width
    assert result.valid[inner].mean() < 0.1
    x = np.arange(left.shape[1])[None, :] - np.round(result.disparity)
    lands = (x >= 200) & (x < 240)
    assert not np.any(result.valid & lands)
    away = np.zeros(left.shape, bool)
    away[10:-10, 300:420] = True
    unmasked = match_pair(left, right, params)
    error = np.abs(result.disparity[away] - SHIFT)
    assert np.mean(error > 1) <= np.mean(np.abs(unmasked.disparity[away] - SHIFT) > 1) + 0.002


def test_opencv_reports_its_invalid_pixels_as_rejected():
    left, right = _shifted_teddy()
    result = match_pair(left, right, MatchParameters(max_disparity=31), backend="opencv")
    rejected = (result.validity & BIT["rejected"]) != 0
    assert rejected.any()
    assert np.array_equal(rejected, ~result.valid)


def _ici(*args):
    return subprocess.run([sys.executable, "-m", "ici_cli", *map(str, args)], capture_output=True, text=True)


def test_cli_writes_validity_and_checks_masks(tmp_path):
    import cv2
    import tifffile

    folder = shared_dataset("middlebury_v2") / "teddy"
    mask = np.full((375, 450), 255, np.uint8)
    mask[100:150, 200:260] = 0
    cv2.imwrite(str(tmp_path / "mask.png"), mask)
    cv2.imwrite(str(tmp_path / "small.png"), mask[:10, :10])
    run = _ici("match", folder / "imL.png", folder / "imR.png", "--max-disparity", 59, "--mask-left",
               tmp_path / "mask.png", "-o", tmp_path / "m")
    assert run.returncode == 0, run.stderr
    with tifffile.TiffFile(tmp_path / "m" / "validity.tif") as tif:
        codes = tif.asarray()
        assert codes.dtype == np.uint16
        assert "masked_reference" in tif.shaped_metadata[0]["bits"]["256"]
    assert ((codes[100:150, 200:260] & BIT["masked_reference"]) != 0).all()
    bad = _ici("match", folder / "imL.png", folder / "imR.png", "--mask-right", tmp_path / "small.png",
               "-o", tmp_path / "m2")
    assert bad.returncode == 2
    assert bad.stderr.strip().count("\n") == 0 and "small.png" in bad.stderr and "10x10" in bad.stderr
    assert not (tmp_path / "m2").exists()


@pytest.mark.parametrize("transpose", [False, True])
def test_codes_computed_in_strips_are_those_of_the_whole_image(transpose):
    """A long image is matched in strips (a vertical line-scan stack: strips of its rows, each transposed in its
    worker); its validity codes are computed in the strips. The border is only at the image's own edges (a
    strip's cut is none), and border and low texture, which depend on the reference alone, equal one piece's."""
    rng = np.random.default_rng(5)
    import cv2

    texture = cv2.GaussianBlur(rng.random((600, 96)).astype(np.float32) * 255, (0, 0), 1.2)
    texture = np.clip((texture - texture.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    texture[250:300, 30:60] = 128  # a patch without texture that a strip's cut crosses
    # 600 rows: strips of rows, or (transposed, the shifts along the rows) strips of the problem's columns
    views = [np.roll(texture, -s, axis=0 if transpose else 1) for s in (0, 1, 2)]
    params = MatchParameters(min_disparity=0, max_disparity=3, disparity_step=0.25, search="full")
    from ici_cli.match import match_views

    whole = match_views(views[0], views[1:], [1.0, 2.0], params, transpose=transpose)
    for overlap in (48, 2):  # 2: a strip's cut lies within the census window of the pixels it keeps
        strips = match_views(views[0], views[1:], [1.0, 2.0], dataclasses.replace(
            params, strip_length=200, strip_overlap=overlap, workers=1), transpose=transpose)
        assert np.array_equal(whole.validity & BIT["border"], strips.validity & BIT["border"])
        if overlap >= 4:  # the window's context (9 × 7) inside the strip
            assert np.array_equal(whole.validity & BIT["low_texture"], strips.validity & BIT["low_texture"])
        filled = (strips.validity & BIT["filled"]) != 0
        assert np.array_equal(filled, ~strips.valid & np.isfinite(strips.disparity))


def _textured_pair():
    """A synthetic pair (no shared data needed, so that CI runs the strip tests): blurred noise, its right view
    the left one shifted by SHIFT px."""
    import cv2

    rng = np.random.default_rng(7)
    texture = cv2.GaussianBlur(rng.random((375, 450)).astype(np.float32) * 255, (0, 0), 1.5)
    return _with_shifted_right(np.clip((texture - texture.mean()) * 5 + 128, 0, 255).astype(np.uint8))


@pytest.mark.parametrize("shared_memory", [True, False])
def test_a_masked_pair_matched_in_strips_by_two_processes_equals_one_process(monkeypatch, shared_memory):
    """Strip workers read the images and masks from shared memory and write the maps there (or, where /dev/shm
    cannot hold them, send them through the pool's pipes): the maps and codes of a masked pair equal one
    process's bit for bit, and no shared block is left behind."""
    from ici_cli.match import shared

    if not shared_memory:
        monkeypatch.setattr(shared, "available", lambda: False)
    left, right = _textured_pair()
    mask = np.ones(left.shape, bool)
    mask[100:140, 150:230] = False
    band = np.ones(right.shape, bool)
    band[:, 200:240] = False
    params = MatchParameters(max_disparity=31, strip_length=120, strip_overlap=24)
    one = match_pair(left, right, dataclasses.replace(params, workers=1), masks=Masks(mask, band))
    two = match_pair(left, right, dataclasses.replace(params, workers=2), masks=Masks(mask, band))
    assert one.strips == two.strips >= 3
    for name in ("disparity", "valid", "score", "confidence", "validity"):
        assert np.array_equal(getattr(one, name), getattr(two, name), equal_nan=True), name
    assert not list(shared.SHARED_FOLDER.glob(f"{shared.PREFIX}{os.getpid()}-*"))


def test_shared_memory_that_cannot_hold_the_strips_falls_back_to_the_pipes(monkeypatch):
    """/dev/shm full (a default Docker container has 64 MiB): reserving the block fails with ENOSPC instead of
    killing the process with SIGBUS at first touch, and the strips go through the pipes with the same maps."""
    import errno

    from ici_cli.match import shared

    left, right = _textured_pair()
    params = MatchParameters(max_disparity=31, strip_length=120, strip_overlap=24)
    expected = match_pair(left, right, dataclasses.replace(params, workers=1))

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    result = match_pair(left, right, dataclasses.replace(params, workers=2))
    assert np.array_equal(expected.disparity, result.disparity, equal_nan=True)
    assert not list(shared.SHARED_FOLDER.glob(f"{shared.PREFIX}{os.getpid()}-*"))


def test_the_shared_blocks_of_a_process_that_is_gone_are_removed():
    """A parent killed outright (SIGKILL, the kernel's out-of-memory killer) cannot remove its blocks; the next
    match removes those whose process no longer runs and leaves a running one's alone."""
    from ici_cli.match import shared

    if not shared.available():
        pytest.skip("no writable /dev/shm on this machine")
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()
    orphan = shared.SHARED_FOLDER / f"{shared.PREFIX}{gone}-maps-0000"
    alive = shared.SHARED_FOLDER / f"{shared.PREFIX}{os.getppid()}-maps-0000"
    orphan.write_bytes(b"x")
    alive.write_bytes(b"x")
    try:
        block, views = shared.create_block({"disparity": ((4, 5), np.float32)}, "maps")
        assert views["disparity"].shape == (4, 5) and not views["disparity"].any()
        shared.remove_block(block)
        assert not orphan.exists() and alive.exists() and not Path(block.path).exists()
    finally:
        for path in (orphan, alive):
            path.unlink(missing_ok=True)
