"""``ici match``: disparity of a rectified pair, or of several views along one axis.

Writes OUTDIR/disparity.tif (float32 px, dense unless --no-fill; NaN = invalid), valid.tif (255 where
the pixel passed the checks before filling), validity.tif (uint16: one bit per reason a pixel is or is not
valid, docs/matching.md), score.tif (our matching cost at the chosen disparity, 0 = perfect … 1 = no
evidence), confidence.tif (0..1), disparity.png (preview) and manifest.json.
"""

from __future__ import annotations

import logging
from pathlib import Path

import click

from ici_cli.cli.common import dataclass_options, emit, overwrite_option, run_into_folder
from ici_cli.match import MatchParameters  # the command's options come from it (NumPy loads with `ici match`)

log = logging.getLogger("ici_cli")

HELP = {
    "min_disparity": "Smallest disparity in px (x_right = x_left − d; negative allowed).",
    "max_disparity": "Largest disparity in px (inclusive).",
    "disparity_step": "Spacing of the disparity labels in px (e.g. 0.05 for light fields).",
    "cost": "Matching cost: auto (ad_census where the views agree on grey levels, census, which only compares their "
            "order, where exposure, gain or lighting differ; then, where a smooth local gain and offset explain "
            "the second view's grey levels, that view corrected and matched again with ad_census), census or "
            "ad_census.",
    "census_window": "Census window width,height (odd; at most 64 neighbours).",
    "cost_window": "Box-average the costs over this odd window before SGM (1 = off).",
    "paths": "SGM path directions: 4, 8 or 16.",
    "p1": "SGM penalty for a one-label change (cost units, costs run 0..127).",
    "p2": "SGM penalty for larger jumps (cost units, at most 127).",
    "p2_gamma": "Lower P2 across intensity edges: P2·γ/(γ + |ΔI|), γ in grey levels (0 = constant P2).",
    "subpixel": "Sub-pixel disparities (--no-subpixel: whole labels).",
    "refinement": "Sub-pixel refinement of a pair: parabola (through the aggregated costs; biased towards whole "
                  "pixels by up to 0.25 px) or continuous (then Gauss-Newton on the locally normalised images: bias "
                  "≤ 0.02 px, for point clouds and fusion; a little more bad-1 at depth edges).",
    "lr_check": "Left-right check tolerance in labels (negative = off; pairs with whole-pixel labels only).",
    "uniqueness": "Percent the second-best cost must exceed the best by (0 = off).",
    "speckle_size": "Invalidate connected regions up to this many px that differ from their surroundings.",
    "speckle_range": "Disparity difference (px) that separates speckle regions.",
    "median": "Median filter size on the disparity (1, 3 or 5).",
    "fill": "Fill invalid pixels for a dense map: occlusions from the background side, mismatches from their "
            "four nearest valid neighbours (Hirschmüller 2008).",
    "denoise": "Edge-aware denoising of the dense map: none or weighted_median (guided by the reference).",
    "denoise_radius": "Window radius of the weighted median, px.",
    "max_memory": "Memory budget in bytes for the volumes; larger images run in overlapping strips.",
    "strip_overlap": "Rows of context above and below each strip.",
    "strip_length": "No strip longer than this many rows (triggers of a line-scan stack; 0 = as the memory budget "
                    "allows): the strips are the tasks several processes match at once; the result does not depend "
                    "on how many.",
    "workers": "Processes that match the strips (0 = one per core; 1 inside an `ici run` worker).",
    "occlusion": "Multi-view: 'sides' uses one side's views where the other side is occluded; 'none'.",
    "occlusion_margin": "Multi-view: cost units a side must beat the mean of all views by.",
    "subpixel_census": "Sub-pixel labels: census of the resampled image (exact); --no-subpixel-census takes the "
                       "nearest whole shift's census (faster; only where shifts are resampled exactly, i.e. with "
                       "--shift-phases 0 or few fractions).",
    "shift_phases": "Sub-pixel shifts: resample each view at this many phases per px and interpolate the costs "
                    "(0 = every shift exactly; 16 about halves the time with uneven multi-view baselines, at some "
                    "accuracy where the labels are much finer than 1/16 px).",
    "search": "Multi-view: coarse-to-fine (SGM on labels one px of the widest view apart, then a continuous "
              "Gauss-Newton refinement: time independent of the label step), full (every label searched), or auto "
              "(coarse-to-fine where the labels are finer than its grid and four or more views lie on both sides of "
              "the reference).",
    "refine_iterations": "Coarse-to-fine: Gauss-Newton steps of the refinement.",
    "refine_window": "Coarse-to-fine: σ in px of the Gaussian window the refinement sums the residuals over.",
    "baseline_weight": "Multi-view: weight each view's cost by |baseline|^this (wider views pin the disparity finer).",
    "opencv_mode": "OpenCV backend: sgbm, hh, 3way or hh4.",
    "block_size": "OpenCV backend: SGBM block size (odd).",
    "align_rows": "Pairs: measure how far the views' rows are apart at the first match (no rectification is exact: "
                  "0.26 px gave Middlebury's Motorcycle 1.7× the errors) and, from 0.15 px, match again with the "
                  "second view moved by that much (the manifest's row_offset_px).",
    "bit_depth": "Significant bits of the grey values (8 to 16); 0 = detect: uint8 is 8 bits, 16-bit files take "
                 "the smallest of 8/10/12/14/16 bits that holds their largest value, floats in 0..1 are × 255.",
}


def _write_result(out, result) -> dict:
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from ici_cli.io.images import write_tiff
    from ici_cli.io.maps import write_map, write_preview
    from ici_cli.match.validity import legend, summary

    # the preview (colour map and PNG, in OpenCV without the GIL) is drawn while the maps are compressed
    with ThreadPoolExecutor(max_workers=1) as pool:
        preview = pool.submit(write_preview, out.path("disparity.png"), result.disparity)
        write_map(out.path("disparity.tif"), result.disparity, metadata={"units": "px", "invalid": "NaN"})
        write_tiff(out.path("valid.tif"), result.valid.astype(np.uint8) * 255)
        if result.validity is not None:
            write_tiff(out.path("validity.tif"), result.validity, metadata={"bits": legend()})
        write_map(out.path("score.tif"), result.score,
                  metadata={"meaning": "matching cost at the chosen disparity, 0..1"})
        write_map(out.path("confidence.tif"), result.confidence)
        preview.result()
    finite = np.isfinite(result.disparity)
    return {
        "size": [int(result.disparity.shape[1]), int(result.disparity.shape[0])],
        "valid_percent": round(100.0 * float(result.valid.mean()), 2),
        "validity_percent": summary(result.validity) if result.validity is not None else None,
        "disparity_range_px": [round(float(np.nanmin(result.disparity)), 3), round(float(np.nanmax(result.disparity)), 3)]
        if finite.any() else None,
        "strips": result.strips,
        "cost": result.cost or None,
        "grey_level_fit": result.radiometry.describe() if result.radiometry is not None else None,
        "row_offset_px": result.row_offset_px,
        "row_offset_measured_px": result.row_offset_measured_px,
        "view_offsets_px": list(result.view_drift.offsets_px) if result.view_drift else None,
        "view_weights": [round(w, 3) for w in result.view_weights] if result.view_weights else None,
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
                   "(y_other = y_ref − d); matched by transposing. Implied for a stack `ici rectify` wrote "
                   "(its views shift along the triggers).")
@click.option("--views", "views", type=str, default=None,
              help="Match several views along one axis instead of a pair: a multi-page TIFF, folder or glob.")
@click.option("--reference", "reference_index", type=int, default=None,
              help="With --views: index of the reference view (default: the middle one).")
@click.option("--height-range-mm", type=str, default=None,
              help="With --views on a rectified line-scan stack: the heights above the stage to search, "
                   "H0,H1 in mm (instead of --min/--max-disparity; from the stack's rectified.json).")
@click.option("--height-step-um", type=float, default=None,
              help="With --height-range-mm: the label step in µm of height (default 25; the coarse-to-fine "
                   "search refines continuously, so it sets the full search's labels).")
@click.option("--baselines", type=str, default=None,
              help="With --views: comma-separated baseline of every view, or 'regular' (view i at i − reference). "
                   "Default: the stack's own, from the rectified.json `ici rectify` writes beside it, else regular.")
@click.option("--mask-left", type=click.Path(dir_okay=False), default=None,
              help="Image of LEFT's pixels with data (0 = no data: never matched, no disparity even filled).")
@click.option("--mask-right", type=click.Path(dir_okay=False), default=None,
              help="Image of RIGHT's pixels with data (0 = no data: never taken as a match).")
@overwrite_option
@click.pass_context
def match(ctx: click.Context, left, right, outdir, backend, vertical, views, reference_index, height_range_mm,
          height_step_um, baselines, mask_left, mask_right, overwrite, **values) -> None:
    """Compute the disparity of LEFT (reference) against RIGHT, both rectified.

    Or, with --views STACK, of the reference view of a stack against all its other views: the cost of
    a disparity is the mean of the views' costs at disparity × baseline, then SGM on the mean.
    Disparities are in px of the unit baseline. With labels finer than one px of the widest view, the
    search is coarse to fine (Blaschitz et al.'s inline computational imaging chain): SGM on labels
    one px of the widest view apart, then a continuous refinement of every pixel (--search full
    searches every label instead).

    \b
    Examples:
      ici match left.png right.png --max-disparity 63 -o out/match
      ici match left.png right.png --mask-left left_mask.png --mask-right right_mask.png -o out/match
      ici match --views out/rectified/rectified.tif --vertical --height-range-mm -0.5,3 -o out/heights
    """
    from ici_cli.errors import InputError
    from ici_cli.io.images import read_image, read_stack
    from ici_cli.match import match_pair, match_views

    parameters = {"backend": backend, "vertical": vertical}
    geometry = None
    if views is None:
        if not (left and right):
            raise click.UsageError("give LEFT and RIGHT, or --views STACK")
        if height_range_mm or height_step_um:
            raise click.UsageError("--height-range-mm / --height-step-um need --views on a rectified line-scan stack")
        inputs = [Path(left), Path(right)] + [Path(m) for m in (mask_left, mask_right) if m]
        parameters.update(mask_left=bool(mask_left), mask_right=bool(mask_right))
    else:
        if left or right:
            raise click.UsageError("give either LEFT and RIGHT or --views STACK, not both")
        if mask_left or mask_right:
            raise click.UsageError("--mask-left / --mask-right are for a pair (LEFT RIGHT), not --views")
        if backend != "numpy":
            raise click.UsageError("--views is matched by the numpy backend only")
        from ici_cli.io.capture import read_rectified_sidecar
        from ici_cli.io.images import expand_inputs, read_stack_shape
        from ici_cli.match.stacks import disparity_range_for_heights, stack_geometry

        inputs = expand_inputs(views)
        found = read_rectified_sidecar(inputs[0]) if len(inputs) == 1 else None  # (path, contents) of rectified.json
        sidecar = found[1] if found else None
        if sidecar is not None and "height_per_disparity_mm" in sidecar and not vertical:
            # a stack `ici rectify` made from a line-scan capture shifts along its triggers (its rows) whatever the
            # rig: matched along its columns instead it gave heights without meaning and no warning
            vertical = True
            parameters["vertical"] = True
            parameters["vertical_from"] = str(found[0])
        offsets = None
        if baselines not in (None, "regular"):
            try:
                offsets = [float(v) for v in baselines.split(",")]
            except ValueError:
                raise InputError(f"--baselines {baselines!r} is not a list of numbers") from None
        elif baselines is None and found is not None and "baselines" in sidecar:
            # a rectified line-scan stack knows its views' baselines; with a skewed transport they are not
            # regular (up to 2 % off at 5°) and regular ones would scale every height by that much
            inputs.append(found[0])
            parameters["baselines_from"] = str(found[0])
        try:
            geometry = stack_geometry(read_stack_shape(views)[0], sidecar if baselines is None else None,
                                      offsets=offsets, reference_view=reference_index)
        except ValueError as exc:
            raise InputError(str(exc), path=views) from exc
        if height_range_mm or height_step_um:
            if _given(ctx, "min_disparity", "max_disparity", "disparity_step"):
                raise click.UsageError("give heights (--height-range-mm, --height-step-um) or disparities "
                                       "(--min/--max-disparity, --disparity-step), not both")
            try:
                heights = tuple(float(v) for v in (height_range_mm or "").split(","))
                if len(heights) != 2:
                    raise ValueError
            except ValueError:
                raise click.BadParameter(f"{height_range_mm!r}: expected H0,H1 in mm",
                                         param_hint="--height-range-mm") from None
            if found is None:
                raise InputError("--height-range-mm needs the rectified.json `ici rectify` writes beside the stack",
                                 path=views)
            step_um = height_step_um or 25.0
            try:
                low, high, step = disparity_range_for_heights(geometry, heights, step_um)
            except ValueError as exc:
                raise InputError(str(exc), path=found[0]) from exc
            values.update(min_disparity=round(low, 6), max_disparity=round(high, 6), disparity_step=round(step, 7))
            parameters.update(height_range_mm=list(heights), height_step_um=step_um)
        elif geometry.height_per_disparity_mm is not None and not _given(ctx, "min_disparity", "max_disparity"):
            # the pairs' default range (0 … 63 px, whole px) means 0 … 160 mm in labels of 2.5 mm on the sample's
            # rig: a height map quantised to the label, 10 times slower than the heights the part has
            per = sum(abs(v) for v in geometry.height_per_disparity_mm) / len(geometry.height_per_disparity_mm)
            raise InputError("a rectified line-scan stack needs the heights to search: --height-range-mm H0,H1 (mm "
                             f"above the stage, e.g. -0.5,3), or --min/--max-disparity and --disparity-step in px "
                             f"of its unit disparity ({per:.4g} mm of height each)", path=views)
        parameters.update(reference_view=geometry.reference_view, view_baselines=list(geometry.offsets))
    params = MatchParameters(**values)
    parameters.update(values)

    def work(out, manifest):
        with manifest.stage("read"):
            if views is None:
                reference_image = read_image(left)
                other_image = read_image(right)
                masks = _read_masks(mask_left, mask_right, reference_image.shape[:2])
            else:
                stack, _ = read_stack(views, grayscale=False)
        with manifest.stage("match"):
            if views is None:
                _warn_if_identical(reference_image, other_image, inputs=f"{left}, {right}")
                try:
                    result = match_pair(reference_image, other_image, params, backend=backend, transpose=vertical,
                                        masks=masks)
                except ValueError as exc:
                    raise InputError(str(exc), path=f"{left}, {right}") from exc
            else:
                if stack.shape[0] != len(geometry.offsets):
                    raise InputError(f"holds {stack.shape[0]} views, its headers {len(geometry.offsets)}", path=views)
                reference_view, others = geometry.split(stack)
                try:
                    result = match_views(reference_view, others, geometry.baselines, params, transpose=vertical)
                except ValueError as exc:
                    raise InputError(str(exc), path=views) from exc
        heights = parameters.get("height_range_mm")
        if heights is not None:  # the heights at the range's smallest and largest disparity
            heights = sorted(heights, reverse=bool(sum(geometry.height_per_disparity_mm) < 0))
        _warn_if_out_of_range(result, params, inputs=f"{left}, {right}" if views is None else str(views),
                              heights=heights, views=views is not None)
        if views is None:
            _warn_if_rows_apart(result, inputs=f"{left}, {right}", vertical=vertical)
            _warn_if_mostly_invalid(result, params, inputs=f"{left}, {right}", vertical=vertical)
        else:
            # the angle needs the stack's own baselines (in its unit_px), not ones given with --baselines
            drift = _transport_drift(result, sidecar if baselines is None else None, inputs=str(views))
            _warn_if_a_view_is_worse(result, reference_index=geometry.reference_view, inputs=str(views))
        with manifest.stage("write"):
            results = _write_result(out, result)
        if views is not None:
            results["transport_drift_deg"] = drift
        if views is None:  # `ici fuse` reads the reference image from here (its texture evidence)
            results["reference_image"] = str(Path(left).resolve())
        return results

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite, parameters=parameters,
                              inputs=inputs, work=work)
    results = summary["results"]
    if summary["status"] == "skipped":
        lines = [f"{outdir}: up to date (same inputs and parameters); nothing matched"]
    else:
        lines = [f"matched into {outdir}: {results['size'][0]}×{results['size'][1]} px, "
                 f"{results['valid_percent']} % valid before filling, disparity "
                 + ("{} … {} px, ".format(*results["disparity_range_px"]) if results["disparity_range_px"] else "none, ")
                 + (f"{results['cost']} cost, " if results.get("cost") else "")
                 + ("second view's grey levels fitted to the first's, "
                    if (results.get("grey_level_fit") or {}).get("matched_again_corrected") else "")
                 + (f"second view moved {results['row_offset_px']:+g} px across the epipolar lines, "
                    if results.get("row_offset_px") else "")
                 + f"{summary['timings_s'].get('match', 0):.2f} s"]
    emit(ctx, summary, lines)


def _warn_if_out_of_range(result, params, *, inputs: str, heights, views: bool = False) -> None:
    """A warning when many pixels lie at one end of the range searched: the scene's disparities lie beyond it, or
    the two views are swapped (which makes them negative). ``heights``: (height at the smallest disparity, at
    the largest) in mm for a line-scan stack matched in heights, else None; ``views``: a stack, not a pair."""
    from ici_cli.match.validity import SUSPECT_END_SHARE, SUSPECT_VALID_SHARE, range_end_shares

    valid = float(result.valid.mean())
    low, high = range_end_shares(result.disparity, params.min_disparity, params.max_disparity, params.disparity_step)
    # a pair's far background (the sky, a distant wall) lies at disparity 0 and rightly piles up there when the
    # range starts at 0: there only a low share of valid pixels (the left-right check failing) says "swapped". A
    # stack's matches have no left-right check to fail (a light field matched from 0 px: 66 % of HCI antinous,
    # behind its focal plane, clamped at 0 with 99.7 % valid), so a stack gets the warning in any case
    far_background = not views and heights is None and params.min_disparity <= 0 and valid >= SUSPECT_VALID_SHARE
    share, end = max((0.0 if far_background else low, "low"), (high, "high"))
    if share <= SUSPECT_END_SHARE:
        return
    start = f"{inputs}: {100 * share:.0f} % of the pixels lie at the "
    if heights is not None:
        height = heights[0] if end == "low" else heights[1]
        if height == min(heights):
            log.warning(start + f"lowest height searched ({height:g} mm), clamped there: parts of the scene may lie "
                                "below it; lower the first value of --height-range-mm")
        else:
            log.warning(start + f"highest height searched ({height:g} mm), clamped there: parts of the scene may lie "
                                "above it; raise the second value of --height-range-mm")
    elif end == "low" and views:
        log.warning(start + f"smallest disparity searched ({params.min_disparity:g} px), clamped there: a far "
                            "background rightly lies at 0 px, but a light field's disparities go below 0 (points "
                            "behind its focal plane); give a --min-disparity below the scene's")
    elif end == "low":
        log.warning(start + f"smallest disparity searched ({params.min_disparity:g} px) and {100 * valid:.0f} % are "
                            "valid: are the two views swapped (the reference must be the left, or the upper with "
                            "--vertical), or do disparities go below --min-disparity?")
    else:
        log.warning(start + f"largest disparity searched ({params.max_disparity:g} px): nearer parts of the scene "
                            "may need a larger --max-disparity")


def _warn_if_a_view_is_worse(result, *, reference_index: int, inputs: str) -> None:
    """A warning naming the views the multi-view match weighted down (noisier, blurred or otherwise unlike the
    others at the coarse match): the heights hold, but a camera, a sensor row or the lens wants a look."""
    if not result.view_weights or min(result.view_weights) >= 1:
        return
    # the weights are the other views', in stack order; views are counted from 0 as in --reference
    stack_index = [i for i in range(len(result.view_weights) + 1) if i != reference_index]
    weak = [f"view {stack_index[k]} (weight {w:.2f})" for k, w in enumerate(result.view_weights) if w < 1]
    log.warning(f"{inputs}: {', '.join(weak)} matched the reference much worse than the other views (noise, "
                "blur or dirt there) and counted less; check that camera or sensor row")


def _warn_if_mostly_invalid(result, params, *, inputs: str, vertical: bool = False) -> None:
    """A warning when most of a pair's pixels failed the checks (left-right, uniqueness), whatever piles where:
    a scene nearer than the range searched spreads its wrong matches over the whole range."""
    import numpy as np

    from ici_cli.match.validity import BIT, MOSTLY_INVALID_SHARE

    # of the pixels with data: a reference masked out (--mask-left) is not a failure of the match
    considered = (np.ones(result.valid.shape, bool) if result.validity is None
                  else (result.validity & BIT["masked_reference"]) == 0)
    if not considered.any():
        return
    valid = float(result.valid[considered].mean())
    if valid >= MOSTLY_INVALID_SHARE:
        return
    log.warning(f"{inputs}: only {100 * valid:.0f} % of the pixels passed the left-right and uniqueness checks (the "
                "rest is filled from their neighbours): a scene nearer than the disparities searched "
                f"({params.min_disparity:g} … {params.max_disparity:g} px: raise --max-disparity), views that are not "
                "rectified or are swapped (the reference is the left view, or the upper with --vertical), "
                + ("two views side by side matched with --vertical, " if vertical else
                   "a pair one above the other matched without --vertical, ")
                + "or large areas without texture give that")


#: px: rows this far apart are a rectification to look at, not only noise it leaves
ROWS_APART_WARNING = 0.5


def _warn_if_identical(reference, other, *, inputs: str) -> None:
    """A warning when the two views hold the same pixels (the same file given twice, a camera read twice): their
    disparity is 0 everywhere and every check passes, so nothing else would say so."""
    import numpy as np

    if reference.shape == other.shape and np.array_equal(reference, other):
        log.warning(f"{inputs}: the two images are identical (the same view twice?): every disparity is 0")


def _warn_if_rows_apart(result, *, inputs: str, vertical: bool) -> None:
    """A warning when the pair's rows were far apart: the match allowed for it, but the rectification (or the
    calibration it came from) is off, and everything else made from it (fused maps, point clouds) may be too."""
    offset = result.row_offset_px
    if offset is None or abs(offset) < ROWS_APART_WARNING:
        return
    across = "columns" if vertical else "rows"
    log.warning(f"{inputs}: the two views' {across} are {abs(offset):.2f} px apart (matched after moving the "
                f"second view by {offset:+.2f} px); check the rectification and the calibration it came from")


#: px: a line-scan stack whose outer views lie this far across the belt from the reference was rectified with a
#: transport that is not the rig's (0.03° in the belt's plane: 0.2 px on the sample's rig, its heights unchanged;
#: 0.1°: 0.7 px, its steps 1.3 → 6.1 µm RMS)
VIEWS_DRIFT_WARNING = 0.25


def _transport_drift(result, sidecar, *, inputs: str) -> float | None:
    """The angle (degrees) by which the transport's direction in the plane of the belt differs from the one the
    stack was rectified with, from its views' drift across the belt (None: not a rectified line-scan stack, or
    not measured); a warning when the outer views drift VIEWS_DRIFT_WARNING px or more."""
    import numpy as np

    drift = result.view_drift
    if drift is None or drift.per_baseline_px is None or not sidecar or "unit_px" not in sidecar:
        return None
    angle = float(np.degrees(np.arctan(drift.per_baseline_px / float(sidecar["unit_px"]))))
    measured = [o for o in drift.offsets_px if o is not None]
    if max(abs(o) for o in measured) >= VIEWS_DRIFT_WARNING:
        log.warning(f"{inputs}: the outer views lie {' and '.join(f'{o:+.2f}' for o in measured)} px across the belt "
                    f"from the reference: the transport runs {abs(angle):.3f}° off the direction the stack was "
                    "rectified with. Has the camera moved since it was calibrated? Calibrate it again "
                    "(`ici calibrate ici`)")
    return round(angle, 4) + 0.0  # (no −0.0 in the manifest)


def _read_masks(mask_left, mask_right, shape):
    """The pair's input masks (None without any), each checked against the images' size, or a one-line error."""
    from ici_cli.errors import InputError
    from ici_cli.io.images import read_image
    from ici_cli.match.validity import Masks

    if not (mask_left or mask_right):
        return None
    found = []
    for path in (mask_left, mask_right):
        if path is None:
            found.append(None)
            continue
        image = read_image(path)
        if image.shape[:2] != tuple(shape):
            raise InputError(f"mask is {image.shape[1]}x{image.shape[0]} but the images are {shape[1]}x{shape[0]}",
                             path=path)
        data = image.any(axis=2) if image.ndim == 3 else image != 0
        if not data.any():
            raise InputError("mask marks every pixel as without data (0)", path=path)
        found.append(data)
    return Masks(*found)


def _given(ctx: click.Context, *names: str) -> bool:
    """Whether any of the options was set by the user (command line, environment or config), not defaulted."""
    return any(ctx.get_parameter_source(name) not in (None, click.core.ParameterSource.DEFAULT) for name in names)


# the matcher's own options, generated from MatchParameters (before --overwrite in --help)
for _option in dataclass_options(MatchParameters, HELP):
    match.params.insert(len(match.params) - 1, _option)
