"""``ici match``: disparity of a rectified pair, or of several views along one axis.

Writes OUTDIR/disparity.tif (float32 px, dense unless --no-fill; NaN = invalid), valid.tif (255 where
the pixel passed the checks before filling), score.tif (our matching cost at the chosen disparity,
0 = perfect … 1 = no evidence), confidence.tif (0..1), disparity.png (preview) and manifest.json.
"""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import dataclass_options, emit, overwrite_option, run_into_folder
from ici_cli.match import MatchParameters  # the command's options come from it (NumPy loads with `ici match`)

HELP = {
    "min_disparity": "Smallest disparity in px (x_right = x_left − d; negative allowed).",
    "max_disparity": "Largest disparity in px (inclusive).",
    "disparity_step": "Spacing of the disparity labels in px (e.g. 0.05 for light fields).",
    "cost": "Matching cost: census or ad_census.",
    "census_window": "Census window width,height (odd; at most 64 neighbours).",
    "cost_window": "Box-average the costs over this odd window before SGM (1 = off).",
    "paths": "SGM path directions: 4, 8 or 16.",
    "p1": "SGM penalty for a one-label change (cost units, costs run 0..127).",
    "p2": "SGM penalty for larger jumps (cost units, at most 127).",
    "p2_gamma": "Lower P2 across intensity edges: P2·γ/(γ + |ΔI|), γ in grey levels (0 = constant P2).",
    "subpixel": "Refine the disparity by a parabola through the neighbouring costs.",
    "lr_check": "Left-right check tolerance in labels (negative = off; pairs with whole-pixel labels only).",
    "uniqueness": "Percent the second-best cost must exceed the best by (0 = off).",
    "speckle_size": "Invalidate connected regions up to this many px that differ from their surroundings.",
    "speckle_range": "Disparity difference (px) that separates speckle regions.",
    "median": "Median filter size on the disparity (1, 3 or 5).",
    "fill": "Fill invalid pixels (from the background side) for a dense map.",
    "denoise": "Edge-aware denoising of the dense map: none or weighted_median (guided by the reference).",
    "denoise_radius": "Window radius of the weighted median, px.",
    "max_memory": "Memory budget in bytes for the volumes; larger images run in overlapping strips.",
    "strip_overlap": "Rows of context above and below each strip.",
    "occlusion": "Multi-view: 'sides' uses one side's views where the other side is occluded; 'none'.",
    "occlusion_margin": "Multi-view: cost units a side must beat the mean of all views by.",
    "subpixel_census": "Sub-pixel labels: census of the resampled image (exact); --no-subpixel-census takes the "
                       "nearest whole shift's census (faster; only where shifts are resampled exactly, i.e. with "
                       "--shift-phases 0 or few fractions).",
    "shift_phases": "Sub-pixel shifts: resample each view at this many phases per px and interpolate the costs "
                    "(0 = every shift exactly; 16 about halves the time with uneven multi-view baselines, at some "
                    "accuracy where the labels are much finer than 1/16 px).",
    "baseline_weight": "Multi-view: weight each view's cost by |baseline|^this (wider views pin the disparity finer).",
    "opencv_mode": "OpenCV backend: sgbm, hh, 3way or hh4.",
    "block_size": "OpenCV backend: SGBM block size (odd).",
    "bit_depth": "Significant bits of the grey values (8 to 16); 0 = detect: uint8 is 8 bits, 16-bit files take "
                 "the smallest of 8/10/12/14/16 bits that holds their largest value, floats in 0..1 are × 255.",
}


def _stack_geometry(files: list[Path]) -> dict | None:
    """The baselines and reference view of a rectified stack from its sidecar (``rectified.json``), if any."""
    from ici_cli.io.capture import read_rectified_sidecar

    found = read_rectified_sidecar(files[0]) if len(files) == 1 else None
    if found is None or "baselines" not in found[1]:
        return None
    sidecar, data = found
    return {"path": sidecar, "baselines": data["baselines"], "reference_view": data["reference_view"]}


def _write_result(out, result) -> dict:
    import numpy as np

    from ici_cli.io.images import write_tiff
    from ici_cli.io.maps import write_map, write_preview

    write_map(out.path("disparity.tif"), result.disparity, metadata={"units": "px", "invalid": "NaN"})
    write_tiff(out.path("valid.tif"), result.valid.astype(np.uint8) * 255)
    write_map(out.path("score.tif"), result.score, metadata={"meaning": "matching cost at the chosen disparity, 0..1"})
    write_map(out.path("confidence.tif"), result.confidence)
    write_preview(out.path("disparity.png"), result.disparity)
    finite = np.isfinite(result.disparity)
    return {
        "size": [int(result.disparity.shape[1]), int(result.disparity.shape[0])],
        "valid_percent": round(100.0 * float(result.valid.mean()), 2),
        "disparity_range_px": [round(float(np.nanmin(result.disparity)), 3), round(float(np.nanmax(result.disparity)), 3)]
        if finite.any() else None,
        "strips": result.strips,
        "bit_depth": result.grey_levels.bits if result.grey_levels else None,
        "grey_levels": result.grey_levels.describe() if result.grey_levels else None,
        "match_timings_s": result.timings_s,
    }


@click.command(context_settings={"show_default": True})
@click.argument("left", required=False, type=click.Path(dir_okay=False))
@click.argument("right", required=False, type=click.Path(dir_okay=False))
@click.option("-o", "--output", "outdir", required=True, type=click.Path(file_okay=False), help="Output folder.")
@click.option("--backend", type=click.Choice(["numpy", "opencv"]), default="numpy", help="Matcher implementation.")
@click.option("--vertical", is_flag=True,
              help="The pair (or the views) are stacked vertically: the other camera is below the reference "
                   "(y_other = y_ref − d); matched by transposing.")
@click.option("--views", "views", type=str, default=None,
              help="Match several views along one axis instead of a pair: a multi-page TIFF, folder or glob.")
@click.option("--reference", "reference_index", type=int, default=None,
              help="With --views: index of the reference view (default: the middle one).")
@click.option("--baselines", type=str, default=None,
              help="With --views: comma-separated baseline of every view, or 'regular' (view i at i − reference). "
                   "Default: the stack's own, from the rectified.json `ici rectify` writes beside it, else regular.")
@overwrite_option
@click.pass_context
def match(ctx: click.Context, left, right, outdir, backend, vertical, views, reference_index, baselines, overwrite,
          **values) -> None:
    """Compute the disparity of LEFT (reference) against RIGHT, both rectified.

    Or, with --views STACK, of the reference view of a stack against all its other views: the cost of
    a disparity is the mean of the views' costs at disparity × baseline (sub-pixel shifts interpolated),
    then SGM on the mean. Disparities are in px of the unit baseline.
    """
    from ici_cli.errors import InputError
    from ici_cli.io.images import read_image, read_stack
    from ici_cli.match import match_pair, match_views

    params = MatchParameters(**values)
    parameters = {"backend": backend, "vertical": vertical, **values}
    if views is None:
        if not (left and right):
            raise click.UsageError("give LEFT and RIGHT, or --views STACK")
        inputs = [Path(left), Path(right)]
    else:
        if left or right:
            raise click.UsageError("give either LEFT and RIGHT or --views STACK, not both")
        if backend != "numpy":
            raise click.UsageError("--views is matched by the numpy backend only")
        from ici_cli.io.images import expand_inputs

        inputs = expand_inputs(views)
        geometry = _stack_geometry(inputs) if baselines is None else None
        if geometry is not None:
            # a rectified line-scan stack knows its views' baselines; with a skewed transport they are not
            # regular (up to 2 % off at 5°) and regular ones would scale every height by that much
            inputs.append(geometry["path"])
            baselines = ",".join(repr(float(b)) for b in geometry["baselines"])
            if reference_index is None:
                reference_index = int(geometry["reference_view"])
            parameters["baselines_from"] = str(geometry["path"])
        if baselines == "regular":
            baselines = None

    def work(out, manifest):
        with manifest.stage("read"):
            if views is None:
                reference_image = read_image(left)
                other_image = read_image(right)
            else:
                stack, _ = read_stack(views, grayscale=False)
        with manifest.stage("match"):
            if views is None:
                try:
                    result = match_pair(reference_image, other_image, params, backend=backend, transpose=vertical)
                except ValueError as exc:
                    raise InputError(str(exc), path=f"{left}, {right}") from exc
            else:
                n = stack.shape[0]
                ref = n // 2 if reference_index is None else reference_index
                if not 0 <= ref < n:
                    raise InputError(f"--reference {ref} is outside the stack of {n} views", path=views)
                if baselines is None:
                    offsets = [float(i - ref) for i in range(n)]
                else:
                    try:
                        offsets = [float(v) for v in baselines.split(",")]
                    except ValueError:
                        raise InputError(f"--baselines {baselines!r} is not a list of numbers") from None
                    if len(offsets) != n:
                        raise InputError(f"--baselines names {len(offsets)} views but the stack has {n}", path=views)
                others = [stack[i] for i in range(n) if i != ref]
                others_baselines = [offsets[i] - offsets[ref] for i in range(n) if i != ref]
                try:
                    result = match_views(stack[ref], others, others_baselines, params, transpose=vertical)
                except ValueError as exc:
                    raise InputError(str(exc), path=views) from exc
                parameters["reference_view"] = ref
                parameters["view_baselines"] = offsets
        with manifest.stage("write"):
            return _write_result(out, result)

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite, parameters=parameters,
                              inputs=inputs, work=work)
    results = summary["results"]
    if summary["status"] == "skipped":
        lines = [f"{outdir}: up to date (same inputs and parameters); nothing matched"]
    else:
        lines = [f"matched into {outdir}: {results['size'][0]}×{results['size'][1]} px, "
                 f"{results['valid_percent']} % valid before filling, disparity {results['disparity_range_px']} px, "
                 f"{summary['timings_s'].get('match', 0):.2f} s"]
    emit(ctx, summary, lines)


# the matcher's own options, generated from MatchParameters (before --overwrite in --help)
for _option in dataclass_options(MatchParameters, HELP):
    match.params.insert(len(match.params) - 1, _option)
