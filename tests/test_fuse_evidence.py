"""The default fusion (``evidence``): a pair that is worse as a whole — one view blurred, noisier or aliased, or a
0.5 % baseline error — must not make the fused map worse than the better pair; N pairs with the same code; the
CLI's intermediate maps and its word on a degraded pair.

Targets (the fusion issue, docs/benchmarks.md): fused never worse than the better pair by more than 2 %
(relative); on HCI antinous at step 2 below the naive average and ≤ 0.75× the better pair.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import rig_calibration, shared_dataset
from ici_cli.cli.main import cli
from ici_cli.fuse import FuseParameters, PairMaps, fuse, pair_cost, pair_roughness, texture_along
from ici_cli.simulate.radiometry import ONE_CAMERA_WORSE


#: one camera of a pair worse as a whole (ici_cli.simulate.radiometry): out of focus, noisier, aliased
DEGRADE = {p.name: p for p in ONE_CAMERA_WORSE}


@pytest.fixture(scope="module")
def plane_scene():
    from ici_cli.simulate.orthogonal import plane_triplet

    return plane_triplet()


def _bad(d, truth, threshold, where=np.s_[20:-20, 30:-30]):
    error = np.abs(d - truth)[where]
    return 100 * float(np.mean(~(error <= threshold)))  # NaN counts as bad


@pytest.mark.parametrize("case", ["clean", "blurred right", "blurred bottom", "noisier right", "noisier bottom",
                                  "aliased right", "aliased bottom", "baseline 0.5 % off"])
def test_a_pair_worse_as_a_whole_does_not_pull_the_fusion_down(plane_scene, case):
    """The whole-pair cases of the fusion issue on a simulated plane: fused bad-0.25 px ≤ 1.02× the better
    pair's (its target: never worse than the better pair by more than 2 %), and the worse pair named degraded."""
    from ici_cli.match import MatchParameters, match_pair

    reference, right, bottom, truth = plane_scene
    kind, _, camera = case.partition(" ")
    if kind in DEGRADE:
        right, bottom = (DEGRADE[kind](right), bottom) if camera == "right" else (right, DEGRADE[kind](bottom))
    params = MatchParameters(min_disparity=0, max_disparity=23)
    h, v = match_pair(reference, right, params), match_pair(reference, bottom, params, transpose=True)
    v_disparity = v.disparity * (1.005 if kind == "baseline" else 1.0)  # the calibration's vertical baseline off
    pairs = [PairMaps("horizontal", h.disparity, h.score, "horizontal", h.valid, h.cost),
             PairMaps("vertical", v_disparity, v.score, "vertical", v.valid, v.cost)]
    fused = fuse(pairs, reference=reference)
    better = min(_bad(h.disparity, truth, 0.25), _bad(v_disparity, truth, 0.25))
    assert _bad(fused.disparity, truth, 0.25) <= 1.02 * better + 1e-9
    expected = {"right": ("horizontal",), "bottom": ("vertical",)}.get(camera, ()) if kind in DEGRADE else ()
    assert fused.degraded == expected
    if kind == "clean":  # two sound pairs are averaged: better than either
        assert _bad(fused.disparity, truth, 0.25) < 0.5 * better


def test_each_evidence_term_can_be_turned_off_and_the_pair_statistics_mean_what_they_say(plane_scene):
    reference, right, bottom, truth = plane_scene
    # the texture along a baseline: a pattern of vertical stripes varies along x only
    stripes = np.tile((128 + 60 * np.sin(np.arange(64) / 3))[None, :], (48, 1)).astype(np.uint8)
    assert texture_along(stripes, "vertical", 3.0).max() < 1e-6 < texture_along(stripes, "horizontal", 3.0).min()
    flat = PairMaps("a", np.full((40, 40), 5.0), np.full((40, 40), 0.2), "horizontal")
    rng = np.random.default_rng(0)
    rough = PairMaps("b", 5.0 + rng.normal(0, 0.3, (40, 40)), np.full((40, 40), 0.2), "vertical")
    assert pair_cost(flat) == pytest.approx(0.2) and pair_roughness(flat) == 0.0
    assert 0.02 < pair_roughness(rough) < 0.2  # ~(0.3 px)² less what the 5×5 median follows
    fused = fuse([flat, rough])
    assert fused.degraded == ("b",) and np.allclose(fused.disparity, 5.0)  # the noisy pair is not averaged in
    off = FuseParameters(pair_cost_weight=0, texture_weight=0, fault_evidence=0, checks_weight=0,
                         degraded_ratio=1e9, degraded_roughness=1e9)
    assert fuse([flat, rough], off).degraded == ()
    with pytest.raises(ValueError, match="degraded ratio must be ≥ 1"):
        FuseParameters(degraded_ratio=0.5)
    with pytest.raises(ValueError, match="reference image is 64x48"):
        fuse([flat, rough], reference=stripes)


def test_four_pairs_with_one_failing_everywhere():
    """N pairs, the same code: three pairs agree on a plane, the fourth is off by 3 px everywhere with a higher
    cost; the fused map is the three's mean and the fourth is named degraded."""
    rng = np.random.default_rng(1)
    truth = np.full((50, 60), 20.0)
    good = [PairMaps(n, truth + rng.normal(0, 0.1, truth.shape), np.full(truth.shape, 0.1), e)
            for n, e in (("right", "horizontal"), ("down", "vertical"), ("left", "horizontal"))]
    bad = PairMaps("up", truth + 3 + rng.normal(0, 0.1, truth.shape), np.full(truth.shape, 0.3), "vertical")
    fused = fuse(good + [bad])
    assert fused.degraded == ("up",)
    assert np.allclose(fused.disparity, np.mean([p.disparity for p in good], axis=0))
    assert (fused.source == 4).all()  # an average of agreeing pairs everywhere


# --- HCI 4D light field, antinous: perturbed real views ------------------------------------------------------

@pytest.fixture(scope="module")
def antinous():
    """Step-2 pairs of the centre view Cam040 (right Cam042, down Cam058, left Cam038, up Cam022) matched with
    light-field labels, per view step (benchmarks/bench_fuse.py, as the benchmark matches them)."""
    import sys

    from conftest import REPO

    sys.path.insert(0, str(REPO))
    from benchmarks.bench_fuse import light_field_pairs

    truth, reference, pair = light_field_pairs(shared_dataset("hci_4d_lf") / "antinous")
    return {"truth": truth, "reference": reference, "pair": pair,
            "right": pair("right", 42, 2, "horizontal"), "down": pair("down", 58, 2, "vertical"),
            "left": pair("left", 38, -2, "horizontal"), "up": pair("up", 22, -2, "vertical")}


def _badpix(d, truth):
    """HCI's BadPix(0.07) %, the 15 px border left out (Honauer et al. 2016)."""
    return _bad(d, truth, 0.07, where=np.s_[15:-15, 15:-15])


@pytest.mark.slow
@pytest.mark.parametrize("case", ["blurred right", "blurred down", "noisier right", "noisier down",
                                  "aliased right", "aliased down", "baseline 0.5 % off"])
def test_light_field_pair_worse_as_a_whole(antinous, case):
    """Real views perturbed as a real rig would: fused BadPix(0.07) ≤ 1.02× the better pair (the target)."""
    truth, reference = antinous["truth"], antinous["reference"]
    kind, _, which = case.partition(" ")
    right, down = antinous["right"], antinous["down"]
    if kind in DEGRADE:
        if which == "right":
            right = antinous["pair"]("right", 42, 2, "horizontal", DEGRADE[kind])
        else:
            down = antinous["pair"]("down", 58, 2, "vertical", DEGRADE[kind])
    else:
        down = PairMaps("down", down.disparity * 1.005, down.score, "vertical", down.checked)
    fused = fuse([right, down], reference=reference)
    better = min(_badpix(right.disparity, truth), _badpix(down.disparity, truth))
    assert _badpix(fused.disparity, truth) <= 1.02 * better


@pytest.mark.slow
def test_light_field_two_and_four_directions(antinous):
    truth, reference = antinous["truth"], antinous["reference"]
    two = [antinous["right"], antinous["down"]]
    fused = _badpix(fuse(two, reference=reference).disparity, truth)
    naive = _badpix(fuse(two, method="average").disparity, truth)
    assert fused < naive  # below the naive average (measured 14.01 against 14.12)
    four = two + [antinous["left"], antinous["up"]]
    best = min(_badpix(p.disparity, truth) for p in four)
    assert _badpix(fuse(four, reference=reference).disparity, truth) <= 0.75 * best  # measured 0.65×


@pytest.mark.slow
@pytest.mark.xfail(reason="not met: two step-2 pairs fuse to 0.85× the better pair (docs/fusion.md: their errors "
                          "are correlated sub-pixel noise; no evidence tells which of two close values is right)",
                   strict=True)
def test_light_field_two_pairs_target(antinous):
    truth, reference = antinous["truth"], antinous["reference"]
    two = [antinous["right"], antinous["down"]]
    better = min(_badpix(p.disparity, truth) for p in two)
    assert _badpix(fuse(two, reference=reference).disparity, truth) <= 0.75 * better


# --- the command line ----------------------------------------------------------------------------------------

def test_cli_writes_the_evidence_maps_and_names_a_degraded_pair(tmp_path, plane_scene):
    """`ici match` twice (the bottom view blurred), then `ici fuse`: the reference image comes from the first
    match's manifest, every intermediate map is written, and the blurred pair is named in one line."""
    import cv2

    reference, right, bottom, _ = plane_scene
    for name, image in (("ref.png", reference), ("right.png", right), ("bottom.png", DEGRADE["blurred"](bottom))):
        cv2.imwrite(str(tmp_path / name), image)
    runner = CliRunner()
    for other, out, extra in (("right.png", "h", []), ("bottom.png", "v", ["--vertical"])):
        result = runner.invoke(cli, ["match", str(tmp_path / "ref.png"), str(tmp_path / other), "--min-disparity", "0",
                                     "--max-disparity", "23", "-o", str(tmp_path / out), *extra])
        assert result.exit_code == 0, result.output
    calib = rig_calibration(tmp_path / "c.json", size=(200, 160))
    result = runner.invoke(cli, ["--json", "fuse", str(tmp_path / "h"), str(tmp_path / "v"), "--calib", str(calib),
                                 "-o", str(tmp_path / "fused")])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)["results"]
    assert summary["degraded_pairs"] == ["vertical"] and summary["reference_image"].endswith("ref.png")
    for name in ("disparity", "confidence", "score", "fault_horizontal", "fault_vertical", "risk_horizontal",
                 "risk_vertical", "texture_horizontal", "texture_vertical"):
        assert (tmp_path / "fused" / f"{name}.tif").is_file(), name
    result = runner.invoke(cli, ["fuse", str(tmp_path / "h"), str(tmp_path / "v"), "--calib", str(calib),
                                 "-o", str(tmp_path / "fused2")])
    assert "pair vertical looks degraded" in result.stdout
