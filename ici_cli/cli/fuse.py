"""``ici fuse H_DIR V_DIR [MORE_DIRS...] --calib calib.json -o OUTDIR``: fuse the matches of pairs that
share a reference camera (Meier et al.'s orthogonal stereo).

Each input is an ``ici match`` output folder (disparity.tif + score.tif) of one named pair of the rig,
in the order of ``--pairs``. A vertical pair matched with ``--vertical`` is already in the reference
orientation; one matched on the transposed rectified images (``ici rectify`` stores vertical pairs
transposed) is transposed back. Disparities are brought into the first pair's units by the ratio of f·B.
Writes OUTDIR/disparity.tif (first pair's units, px, NaN = invalid), confidence.tif (0..1), score.tif (the
final score), fault_<pair>.tif per pair (methods ``evidence`` and ``fault``), risk_<pair>.tif and texture_<pair>.tif
(``evidence``), source.tif (uint8: the index in ``--pairs`` each pixel came from, N = an average of agreeing pairs,
255 = invalid), valid.tif (255 where the value rests on a pixel that passed its pair's checks, when every pair
has a valid.tif), colour previews of the disparity and of every intermediate map, and manifest.json.
"""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import ListOf, choose_rig, dataclass_options, emit, overwrite_option, run_into_folder
from ici_cli.fuse import METHODS, FuseParameters

HELP = {
    "score_sigma": "σ (px) of the Gaussian on each score image (the paper's 3, the scale of the median filter).",
    "sobel_size": "Taps of the 1-D Sobel derivative across the epipolar line (1, 3, 5 or 7).",
    "grow_sigma": "σ (px) of the Gaussian that grows each fault region.",
    "fault_weight": "s in the final score c = m + s·f.",
    "agreement": "fault: relative disparity difference under which agreeing pairs are averaged by their scores.",
    "pair_cost_weight": "evidence: weight of ln(the pair's median matching cost) in its risk (a blurred, noisier or "
                        "aliased view raises it everywhere).",
    "degraded_ratio": "evidence: a pair whose median matching cost is this many times the best pair's is degraded: "
                      "used only where it is the pair chosen, never averaged in.",
    "degraded_roughness": "evidence: … likewise a pair whose disparity noise (px², against its 5×5 median) is this "
                          "many times the smoothest pair's.",
    "texture_weight": "evidence: weight of −ln(the reference's gradient energy along the pair's baseline) in its "
                      "risk.",
    "texture_sigma": "evidence: σ (px) of the window of the texture evidence.",
    "fault_evidence": "evidence: weight of Meier et al.'s fault score (above the pair's median) in its risk.",
    "checks_weight": "evidence: weight of the share of nearby pixels that failed the matcher's checks (valid.tif; "
                     "left-right, uniqueness, speckles).",
    "agreement_px": "evidence: pairs within this many px (first pair's units) of the chosen one are averaged.",
    "blend_temperature": "evidence: where sound pairs disagree they are blended by exp(−risk/τ) (0 = the lowest "
                         "risk alone).",
}


def _read_pair(folder: Path, name: str, epipolar: str, scale: float, transposed_rectification: bool,
               expected_shape: tuple[int, int] | None):
    """One pair's maps in the reference orientation, disparity × scale, with its valid.tif where there is one;
    one-line errors on bad input."""
    import numpy as np

    from ici_cli.errors import InputError
    from ici_cli.fuse import PairMaps
    from ici_cli.io.images import read_tiff
    from ici_cli.io.manifest import read_manifest
    from ici_cli.io.maps import read_map

    disparity = read_map(folder / "disparity.tif")
    score = read_map(folder / "score.tif")
    if disparity.ndim != 2 or score.shape != disparity.shape:
        raise InputError(f"score.tif is {score.shape} but disparity.tif is {disparity.shape}", path=folder)
    checked = read_tiff(folder / "valid.tif") > 0 if (folder / "valid.tif").is_file() else None
    manifest = read_manifest(folder) or {}
    cost = str((manifest.get("results") or {}).get("cost") or "")
    if checked is not None and checked.shape != disparity.shape:
        raise InputError(f"valid.tif is {checked.shape} but disparity.tif is {disparity.shape}", path=folder)
    if epipolar == "vertical":
        matched_vertical = (manifest.get("parameters") or {}).get("vertical")
        if matched_vertical is None and not transposed_rectification:
            matched_vertical = True  # an unrectified (already aligned) vertical pair can only be matched so
        if matched_vertical is None:
            if expected_shape is None or expected_shape[0] == expected_shape[1]:
                raise InputError("has no manifest.json to tell whether the vertical pair's maps are transposed",
                                 path=folder)
            matched_vertical = disparity.shape == expected_shape
        if not matched_vertical:
            disparity, score = np.ascontiguousarray(disparity.T), np.ascontiguousarray(score.T)
            checked = None if checked is None else np.ascontiguousarray(checked.T)
    if expected_shape is not None and disparity.shape != expected_shape:
        raise InputError(f"pair {name!r} is {disparity.shape[1]}x{disparity.shape[0]} in the reference orientation "
                         f"but the first pair is {expected_shape[1]}x{expected_shape[0]}", path=folder)
    return PairMaps(name, disparity.astype(np.float64) * scale, score.astype(np.float64), epipolar, checked, cost)


def _reference_image(folder: Path, given: str | None, shape: tuple[int, int]):
    """The reference image for the texture evidence: ``given``, else the left image of the first pair's match
    (its manifest names it), else None (with a warning: the texture term is left out)."""
    from ici_cli.cli.common import log
    from ici_cli.errors import InputError
    from ici_cli.io.images import read_image
    from ici_cli.io.manifest import read_manifest

    path = Path(given) if given else None
    if path is None:
        named = ((read_manifest(folder) or {}).get("results") or {}).get("reference_image")
        path = Path(named) if named and Path(named).is_file() else None
        if path is None:
            log.warning("%s: its manifest names no reference image that exists; fusing without the texture evidence "
                        "(give --reference)", folder)
            return None, None
    image = read_image(path)
    if image.shape[:2] != shape and not given:
        log.warning("%s: is %dx%d, not the maps' %dx%d; fusing without the texture evidence (give --reference)",
                    path, image.shape[1], image.shape[0], shape[1], shape[0])
        return None, None
    if image.shape[:2] != shape:
        raise InputError(f"is {image.shape[1]}x{image.shape[0]} but the maps are {shape[1]}x{shape[0]} (the "
                         "reference image in the first pair's orientation)", path=path)
    return image, path


@click.command(context_settings={"show_default": True})
@click.argument("match_dirs", nargs=-1, required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False),
              help="Calibration with the rig and its named pairs (baselines, orientation).")
@click.option("--rig", "rig_name", default=None, help="The rig (default: the only one).")
@click.option("--pairs", "pair_names", type=ListOf(str), default=None,
              help="Pair names, one per MATCH_DIR in order (default: horizontal,vertical).")
@click.option("--method", type=click.Choice(list(METHODS)), default="evidence",
              help="evidence: Meier et al.'s failure prediction with whole-pair, texture and check evidence; "
                   "fault: Meier et al. 2014 exactly; average: score-weighted average; lowest-score.")
@click.option("--reference", "reference_path", type=click.Path(dir_okay=False, exists=True), default=None,
              help="The reference image, in the first pair's orientation, for the texture evidence (default: the "
                   "left image of the first pair's `ici match`, from its manifest).")
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@overwrite_option
@click.pass_context
def fuse(ctx, match_dirs, calib_path, rig_name, pair_names, method, reference_path, outdir, overwrite, **values):
    """Fuse the disparity maps of two (or more) pairs that share the reference camera.

    Per pixel the pair least likely to have failed, averaged with the pairs that agree with it. The default
    (evidence) weighs Meier et al.'s 2014 fault score (the gradient of the SGM score image across the epipolar
    line) with the texture along each baseline and the matcher's checks, and treats a pair that is worse as a
    whole (higher matching cost or noisier disparities everywhere: a view out of focus, noisy, aliased) as
    degraded: it fills in only where the others fail. --method fault is Meier et al.'s method exactly.

    \b
    Examples:
      ici fuse out/h out/v --calib calibration.json -o out/fused
      ici fuse out/right out/down out/left out/up --pairs right,down,left,up --calib lf.json -o out/fused
    """
    import numpy as np

    from ici_cli.errors import InputError
    from ici_cli.io.calibration import read_calibration

    try:
        params = FuseParameters(**values)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    folders = [Path(d) for d in match_dirs]
    if len(folders) < 2:
        raise click.UsageError("give at least two match folders (the horizontal and the vertical pair)")
    calibration = read_calibration(calib_path)
    name, rig = choose_rig(calibration, rig_name, calib_path)
    names = list(pair_names) if pair_names else ["horizontal", "vertical"]
    if len(names) != len(folders):
        raise click.UsageError(f"{len(folders)} match folders but {len(names)} pair names (--pairs)")
    missing = [n for n in names if n not in rig.pairs]
    if missing:
        raise InputError(f"rig {name!r} has no pair {', '.join(map(repr, missing))} (it has "
                         f"{', '.join(rig.pairs) or 'none'})", path=calib_path)
    for folder in folders:
        for file in ("disparity.tif", "score.tif"):
            if not (folder / file).is_file():
                raise InputError(f"has no {file}: fusion needs an `ici match` output with its score map", path=folder)
    unit = calibration.disparity_per_inverse_depth(name, names[0])
    scales = [unit / calibration.disparity_per_inverse_depth(name, pair) for pair in names]  # into pair 1's px
    inputs = [Path(calib_path)] + [f / file for f in folders for file in ("disparity.tif", "score.tif", "valid.tif")
                                   if (f / file).is_file()]
    if reference_path:
        inputs.append(Path(reference_path))

    def work(out, manifest):
        from ici_cli.fuse import fuse as fuse_maps, measured
        from ici_cli.io.images import write_tiff
        from ici_cli.io.maps import write_map, write_preview

        with manifest.stage("read"):
            pairs, shape = [], None
            for folder, pair, scale in zip(folders, names, scales):
                rect = rig.pairs[pair].rectification
                maps = _read_pair(folder, pair, rig.epipolar(pair), scale, bool(rect is not None and rect.transposed),
                                  shape)
                shape = maps.disparity.shape
                pairs.append(maps)
            reference, used = (_reference_image(folders[0], reference_path, shape) if method == "evidence"
                               else (None, None))
        with manifest.stage("fuse"):
            fused = fuse_maps(pairs, params, method=method, reference=reference)
        with manifest.stage("write"):
            write_map(out.path("disparity.tif"), fused.disparity,
                      metadata={"units": f"px of pair {names[0]}", "invalid": "NaN"})
            write_map(out.path("confidence.tif"), fused.confidence)
            meaning = ("final score c = m + s·f, lower is better" if method == "fault" else
                       "matching cost of the pairs taken, lower is better")
            write_map(out.path("score.tif"), fused.score, metadata={"meaning": meaning})
            write_tiff(out.path("source.tif"), np.where(fused.source < 0, 255, fused.source).astype(np.uint8))
            checked = measured(pairs, fused.source)
            if checked is not None:  # as `ici match` writes it: `ici export-pointcloud` leaves the rest out
                write_tiff(out.path("valid.tif"), checked.astype(np.uint8) * 255)
            write_preview(out.path("disparity.png"), fused.disparity)
            for pair, fault in fused.fault_scores.items():
                write_map(out.path(f"fault_{pair}.tif"), fault, metadata={"meaning": "epipolar fault score"})
                write_preview(out.path(f"fault_{pair}.png"), fault)
            meanings = {"risk": "risk of the pair (lower is better)",
                        "texture": "share of the gradient energy along the pair's baseline"}
            for key, value in fused.maps.items():
                write_map(out.path(f"{key}.tif"), value, metadata={"meaning": meanings[key.split("_", 1)[0]]})
                write_preview(out.path(f"{key}.png"), value)
        finite = np.isfinite(fused.disparity)
        extra = {} if method != "evidence" else {
            "reference_image": str(used) if used else None,
            "median_cost": {p: round(v, 4) for p, v in fused.pair_costs.items()},
            "degraded_pairs": list(fused.degraded), "costs_comparable": fused.costs_comparable,
            "pair_costs": [f"{p.name} {p.cost or 'unknown'}" for p in pairs]}
        return {
            **extra,
            "method": method, "pairs": names,
            "scale_to_first_pair": [round(v, 6) for v in scales],
            "valid_percent": round(100 * float(finite.mean()), 2),
            "taken_percent": {p: round(100 * float((fused.source == i).mean()), 2) for i, p in enumerate(names)},
            "averaged_percent": round(100 * float((fused.source == len(names)).mean()), 2),
            "measured_percent": None if checked is None else round(100 * float(checked.mean()), 2),
        }

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"rig": name, "pairs": names, "method": method, **values},
                              inputs=inputs, work=work)
    res = summary["results"]
    lines = ([f"{outdir}: up to date (same inputs and parameters)"] if summary["status"] == "skipped" else
             [f"fused {len(names)} pairs ({method}) into {outdir}: {res['valid_percent']} % valid"
              + (f" ({res['measured_percent']} % measured, the rest filled)" if res.get("measured_percent") is not None
                 else "") + "; taken from "
              + ", ".join(f"{p} {v} %" for p, v in res["taken_percent"].items())
              + f", averaged {res['averaged_percent']} %"])
    if summary["status"] != "skipped":
        if res.get("costs_comparable") is False:
            lines.append("the pairs were matched with different costs (" + ", ".join(res["pair_costs"])
                         + "): their matching costs were not compared, only their disparity noise; match them with "
                           "the same --cost to compare them")
        for pair in res.get("degraded_pairs", []):
            others = ", ".join(f"{p} {c:.2f}" for p, c in res["median_cost"].items() if p != pair)
            lines.append(f"pair {pair} looks degraded (median matching cost {res['median_cost'][pair]:.2f}; {others}, "
                         "or noisier disparities): it fills in only where the other pairs fail; check its focus, "
                         "exposure and calibration")
    emit(ctx, summary, lines)


for _option in dataclass_options(FuseParameters, HELP):
    fuse.params.insert(len(fuse.params) - 1, _option)
