"""``ici fuse H_DIR V_DIR [MORE_DIRS...] --calib calib.json -o OUTDIR``: fuse the matches of pairs that
share a reference camera (Meier et al.'s orthogonal stereo).

Each input is an ``ici match`` output folder (disparity.tif + score.tif) of one named pair of the rig,
in the order of ``--pairs``. A vertical pair matched with ``--vertical`` is already in the reference
orientation; one matched on the transposed rectified images (``ici rectify`` stores vertical pairs
transposed) is transposed back. Disparities are brought into the first pair's units by the ratio of f·B.
Writes OUTDIR/disparity.tif (first pair's units, px, NaN = invalid), confidence.tif (0..1), score.tif (the
final score c = m + s·f), fault_<pair>.tif per pair (method ``fault``), source.tif (uint8: the index in ``--pairs`` each
pixel came from, N = an average of agreeing pairs, 255 = invalid), colour previews of the disparity and the fault maps, and manifest.json.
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
    "agreement": "Relative disparity difference under which agreeing pairs are averaged by their scores.",
}


def _read_pair(folder: Path, name: str, epipolar: str, scale: float, transposed_rectification: bool,
               expected_shape: tuple[int, int] | None):
    """One pair's maps in the reference orientation, disparity × scale; one-line errors on bad input."""
    import numpy as np

    from ici_cli.errors import InputError
    from ici_cli.fuse import PairMaps
    from ici_cli.io.manifest import read_manifest
    from ici_cli.io.maps import read_map

    disparity = read_map(folder / "disparity.tif")
    score = read_map(folder / "score.tif")
    if disparity.ndim != 2 or score.shape != disparity.shape:
        raise InputError(f"score.tif is {score.shape} but disparity.tif is {disparity.shape}", path=folder)
    if epipolar == "vertical":
        matched_vertical = ((read_manifest(folder) or {}).get("parameters") or {}).get("vertical")
        if matched_vertical is None and not transposed_rectification:
            matched_vertical = True  # an unrectified (already aligned) vertical pair can only be matched so
        if matched_vertical is None:
            if expected_shape is None or expected_shape[0] == expected_shape[1]:
                raise InputError("has no manifest.json to tell whether the vertical pair's maps are transposed",
                                 path=folder)
            matched_vertical = disparity.shape == expected_shape
        if not matched_vertical:
            disparity, score = np.ascontiguousarray(disparity.T), np.ascontiguousarray(score.T)
    if expected_shape is not None and disparity.shape != expected_shape:
        raise InputError(f"pair {name!r} is {disparity.shape[1]}x{disparity.shape[0]} in the reference orientation "
                         f"but the first pair is {expected_shape[1]}x{expected_shape[0]}", path=folder)
    return PairMaps(name, disparity.astype(np.float64) * scale, score.astype(np.float64), epipolar)


@click.command(context_settings={"show_default": True})
@click.argument("match_dirs", nargs=-1, required=True, type=click.Path(file_okay=False, exists=True))
@click.option("--calib", "calib_path", required=True, type=click.Path(dir_okay=False),
              help="Calibration with the rig and its named pairs (baselines, orientation).")
@click.option("--rig", "rig_name", default=None, help="The rig (default: the only one).")
@click.option("--pairs", "pair_names", type=ListOf(str), default=None,
              help="Pair names, one per MATCH_DIR in order (default: horizontal,vertical).")
@click.option("--method", type=click.Choice(list(METHODS)), default="fault",
              help="fault: Meier et al.'s failure prediction; average: score-weighted average; lowest-score.")
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@overwrite_option
@click.pass_context
def fuse(ctx, match_dirs, calib_path, rig_name, pair_names, method, outdir, overwrite, **values):
    """Fuse the disparity maps of two (or more) pairs that share the reference camera.

    Per pixel the pair least likely to have failed (Meier et al. 2014: a fault score from the gradient of the
    SGM score image across the epipolar line), averaged with the pairs that agree with it.

    \b
    Examples:
      ici fuse out/h out/v --calib calibration.json -o out/fused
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
    inputs = [Path(calib_path)] + [f / file for f in folders for file in ("disparity.tif", "score.tif")]

    def work(out, manifest):
        from ici_cli.fuse import fuse as fuse_maps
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
        with manifest.stage("fuse"):
            fused = fuse_maps(pairs, params, method=method)
        with manifest.stage("write"):
            write_map(out.path("disparity.tif"), fused.disparity,
                      metadata={"units": f"px of pair {names[0]}", "invalid": "NaN"})
            write_map(out.path("confidence.tif"), fused.confidence)
            write_map(out.path("score.tif"), fused.score, metadata={"meaning": "final score c = m + s·f, lower is better"})
            write_tiff(out.path("source.tif"), np.where(fused.source < 0, 255, fused.source).astype(np.uint8))
            write_preview(out.path("disparity.png"), fused.disparity)
            for pair, fault in fused.fault_scores.items():
                write_map(out.path(f"fault_{pair}.tif"), fault, metadata={"meaning": "epipolar fault score"})
                write_preview(out.path(f"fault_{pair}.png"), fault)
        finite = np.isfinite(fused.disparity)
        return {
            "method": method, "pairs": names,
            "scale_to_first_pair": [round(v, 6) for v in scales],
            "valid_percent": round(100 * float(finite.mean()), 2),
            "taken_percent": {p: round(100 * float((fused.source == i).mean()), 2) for i, p in enumerate(names)},
            "averaged_percent": round(100 * float((fused.source == len(names)).mean()), 2),
        }

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"rig": name, "pairs": names, "method": method, **values},
                              inputs=inputs, work=work)
    res = summary["results"]
    lines = ([f"{outdir}: up to date (same inputs and parameters)"] if summary["status"] == "skipped" else
             [f"fused {len(names)} pairs ({method}) into {outdir}: {res['valid_percent']} % valid; taken from "
              + ", ".join(f"{p} {v} %" for p, v in res["taken_percent"].items())
              + f", averaged {res['averaged_percent']} %"])
    emit(ctx, summary, lines)


for _option in dataclass_options(FuseParameters, HELP):
    fuse.params.insert(len(fuse.params) - 1, _option)
