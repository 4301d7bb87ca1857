"""10-, 12-, 16-bit and float images give the result of their 8-bit equivalent: pairs (both backends),
stacks (``--views``) and the line-scan chain end to end; and a grey view beside a colour one gives the result of
two grey views. Industrial cameras write these depths into 16-bit files; read as stored, every grey-level
constant of the matcher (0..255) is wrong by the factor."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.images import read_image, read_tiff, write_image, write_tiff
from ici_cli.levels import grey_levels, on_8bit_scale

from conftest import REPO, shared_dataset

# an 8-bit image stored at other depths, as a camera would write it: 10/12/16 bits = the 8-bit value shifted up
# by 2/4/8 bits (the lowest bits of a deeper camera are what its 8-bit output drops); float = value / 255
DEPTHS = {
    "10-bit": (lambda v: (v.astype(np.uint16) << 2), ".png"),
    "12-bit": (lambda v: (v.astype(np.uint16) << 4), ".png"),
    "16-bit": (lambda v: (v.astype(np.uint16) << 8), ".png"),
    "float": (lambda v: v.astype(np.float32) / 255.0, ".tif"),
}


def _store(path, image):
    (write_tiff if path.suffix == ".tif" else write_image)(path, image)
    return path


def run(*args):
    result = CliRunner().invoke(cli, ["--json", *map(str, args)])
    assert result.exit_code == 0, result.output
    return json.loads(result.output.strip().splitlines()[-1])


@pytest.mark.parametrize("values, bits", [
    (np.array([0, 255], np.uint8), 8),
    (np.array([0, 200], np.uint16), 8),        # 8-bit data in a 16-bit file
    (np.array([3, 1020], np.uint16), 10),
    (np.array([3, 4080], np.uint16), 12),
    (np.array([3, 16000], np.uint16), 14),
    (np.array([3, 65280], np.uint16), 16),
    (np.array([0.0, 0.5, 1.0], np.float32), 8),  # unit-range float
    (np.array([0.0, 254.0], np.float32), 8),
])
def test_detected_depth(values, bits):
    levels = grey_levels([values])
    assert levels.bits == bits
    assert on_8bit_scale(values, levels).max() <= 255.0


def test_the_8bit_equivalent_is_exact_for_shifted_values():
    v = np.arange(256, dtype=np.uint8)
    for make, _ in DEPTHS.values():
        stored = make(v)
        np.testing.assert_allclose(on_8bit_scale(stored, grey_levels([stored])), v, atol=1e-4)
    # a given depth overrides the detection (a dark 12-bit image whose values stay below 256)
    dark = np.array([10, 200], np.uint16)
    assert grey_levels([dark], bits=12).scale == 1 / 16
    with pytest.raises(ValueError, match="bit depth"):
        grey_levels([dark], bits=20)


def _bad1(disparity_path, folder, scale=4):
    truth = read_image(folder / "groundtruth.png", grayscale=True).astype(np.float32) / scale
    mask = (read_image(folder / "nonocc.png", grayscale=True) > 0) & (truth > 0)
    d = read_tiff(disparity_path)
    return 100.0 * np.mean(np.abs(np.nan_to_num(d, nan=-1e3) - truth)[mask] > 1.0)


@pytest.mark.shared_data
@pytest.mark.parametrize("backend", ["numpy", "opencv"])
def test_every_depth_of_teddy_matches_like_8_bits(tmp_path, backend):
    folder = shared_dataset("middlebury_v2") / "teddy"
    left8 = read_image(folder / "imL.png")  # colour, as `ici match` reads it
    right8 = read_image(folder / "imR.png")
    options = ["--max-disparity", 59, "--backend", backend]
    run("match", folder / "imL.png", folder / "imR.png", "-o", tmp_path / "8", *options)
    reference = _bad1(tmp_path / "8" / "disparity.tif", folder)
    # the 8-bit result on Teddy is the one the other tests bound (≤ 6.5 % dense bad-1 for ours)
    assert reference < (6.5 if backend == "numpy" else 20.0)
    for name, (make, suffix) in DEPTHS.items():
        left = _store(tmp_path / f"l{name}{suffix}", make(left8))
        right = _store(tmp_path / f"r{name}{suffix}", make(right8))
        summary = run("match", left, right, "-o", tmp_path / name, *options)
        # the bound: within 0.3 points of bad-1 of the 8-bit equivalent
        assert abs(_bad1(tmp_path / name / "disparity.tif", folder) - reference) <= 0.3, name
        manifest = json.loads((tmp_path / name / "manifest.json").read_text())
        expected = {"10-bit": 10, "12-bit": 12, "16-bit": 16, "float": 8}[name]
        assert summary["results"]["bit_depth"] == manifest["results"]["bit_depth"] == expected


@pytest.mark.shared_data
def test_a_grey_view_beside_a_colour_view_matches_like_two_grey_views(tmp_path):
    """A monochrome camera beside a colour one: the colour view is compared by its luma (it was a crash)."""
    import cv2

    folder = shared_dataset("middlebury_v2") / "teddy"
    grey = {side: _store(tmp_path / f"{side}.png", cv2.cvtColor(read_image(folder / f"im{side}.png"),
                                                                cv2.COLOR_RGB2GRAY)) for side in "LR"}
    scores = {}
    for name, left, right in (("grey", grey["L"], grey["R"]), ("grey-colour", grey["L"], folder / "imR.png"),
                              ("colour-grey", folder / "imL.png", grey["R"])):
        run("match", left, right, "--max-disparity", 59, "-o", tmp_path / name)
        scores[name] = _bad1(tmp_path / name / "disparity.tif", folder)
    assert scores["grey"] < 6.5  # the bound of the other Teddy tests (published SGM on the Middlebury v2 table: 6.02 %)
    for name in ("grey-colour", "colour-grey"):
        assert abs(scores[name] - scores["grey"]) <= 0.3, (name, scores)


def test_views_of_every_depth_match_like_8_bits(tmp_path):
    """A small light-field row (3 views, regular baselines) built from one texture with a known disparity."""
    import cv2

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur(rng.random((80, 200)).astype(np.float32) * 255, (0, 0), 1.5)
    texture = np.clip((texture - texture.mean()) * 4 + 128, 0, 255)
    truth = 3.0
    views = []
    for b in (-1, 0, 1):  # view b sees the reference's x at x − d·b
        x = np.arange(200, dtype=np.float32)[None, :].repeat(80, 0) + truth * b
        y = np.arange(80, dtype=np.float32)[:, None].repeat(200, 1)
        views.append(np.clip(np.round(cv2.remap(texture, x, y, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)),
                             0, 255).astype(np.uint8))
    stack8 = np.stack(views)
    maps = {}
    for name, make in [("8-bit", lambda v: v)] + [(n, m) for n, (m, _) in DEPTHS.items()]:
        write_tiff(tmp_path / f"{name}.tif", make(stack8))
        summary = run("match", "--views", tmp_path / f"{name}.tif", "--max-disparity", 8, "-o", tmp_path / name)
        assert summary["results"]["bit_depth"] == {"10-bit": 10, "12-bit": 12, "16-bit": 16}.get(name, 8)
        maps[name] = read_tiff(tmp_path / name / "disparity.tif")
    inner = np.s_[10:-10, 20:-20]
    assert np.nanmedian(np.abs(maps["8-bit"][inner] - truth)) < 0.1  # the 8-bit result is right
    for name, disparity in maps.items():
        assert np.mean(np.abs(disparity - maps["8-bit"])[inner] > 0.05) < 0.01, name
S = REPO / "sample_data" / "ici"


@pytest.mark.slow
@pytest.mark.parametrize("shift", [4, 8], ids=["12-bit", "16-bit"])
def test_line_scan_chain_with_deep_captures(tmp_path, shift):
    """The sample capture stored as 12- and 16-bit values gives the 8-bit chain's heights (steps 0.5 … 2.5 mm
    above the stage, ground_truth/objects.json): rectify → match --views → export → measure."""
    capture = read_tiff(S / "capture.tif")
    folder = tmp_path / "deep"
    folder.mkdir()
    write_tiff(folder / "capture.tif", capture.astype(np.uint16) << shift)
    (folder / "capture.json").write_text((S / "capture.json").read_text())
    objects = json.loads((S / "ground_truth" / "objects.json").read_text())["objects"]
    heights = {}
    for name, source in (("8", S / "capture.tif"), ("deep", folder / "capture.tif")):
        run("rectify", source, "--calib", S / "calibration.json", "-o", tmp_path / f"r{name}")
        summary = run("match", "--views", tmp_path / f"r{name}" / "rectified.tif", "--vertical", "--height-range-mm",
                      "-0.5,3.0", "--height-step-um", 25, "-o", tmp_path / f"m{name}")
        assert summary["results"]["bit_depth"] == (8 if name == "8" else 8 + shift)
        run("export-pointcloud", tmp_path / f"m{name}", "--calib", S / "calibration.json", "--stack",
            tmp_path / f"r{name}" / "rectified.tif", "-o", tmp_path / f"p{name}")
        args = []
        for s in objects["steps"]:
            (a0, a1), (b0, b1) = s["a_range_mm"], s["b_range_mm"]
            args += ["--roi-mm", f"step_{s['height_mm']}={a0 + 1},{b0 + 1},{a1 - 1},{b1 - 1}"]
        regions = run("measure", tmp_path / f"p{name}" / "height_map.tif", *args)["regions"]
        heights[name] = {r["name"]: r["median_um"] for r in regions}
    for s in objects["steps"]:
        key = f"step_{s['height_mm']}"
        assert abs(heights["deep"][key] - 1000 * s["height_mm"]) <= 10.0, key  # the chain's bound (µm)
        assert abs(heights["deep"][key] - heights["8"][key]) <= 2.0, key  # and the 8-bit chain's result
