"""``ici evaluate DISP GT``: score a disparity map against ground truth (bad-T, mean, RMS, density)."""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import ListOf, emit


@click.command(context_settings={"show_default": True})
@click.argument("disparity", type=click.Path(dir_okay=False))
@click.argument("truth", type=click.Path(dir_okay=False))
@click.option("--format", "disparity_format", type=click.Choice(["tiff", "pfm", "middlebury", "kitti"]), default=None,
              help="Format of DISPARITY (default: by suffix).")
@click.option("--gt-format", type=click.Choice(["tiff", "pfm", "middlebury", "kitti"]), default=None,
              help="Format of GT (default: by suffix; a PNG is KITTI when 16-bit and no --scale is given).")
@click.option("--scale", type=float, default=None, help="GT PNG value per px of disparity (Middlebury: see info.txt).")
@click.option("--mask", type=click.Path(dir_okay=False), default=None,
              help="Evaluation mask image: its white pixels are scored (Middlebury nonocc.png, mask0nocc.png; "
                   "their grey 128, occluded pixels, is not).")
@click.option("--threshold", "thresholds", type=ListOf(float), default="0.5,1,2,4",
              help="Error thresholds in px for bad-T, comma-separated.")
@click.option("--border", type=int, default=0, help="Leave out this many px at each image border.")
@click.pass_context
def evaluate(ctx, disparity, truth, disparity_format, gt_format, scale, mask, thresholds, border) -> None:
    """Score DISPARITY against the ground truth GT.

    Reports, on the mask (if given) and on every pixel with ground truth: bad-T for each threshold
    with invalid pixels counted as errors ("dense") and left out ("valid only"), mean and RMS error of
    the valid pixels, MSE×100 (the HCI light-field figure) and density. Use --json for a document.

    \b
    Examples:
      ici evaluate out/match/disparity.tif truth/disp0.pfm --mask truth/mask0nocc.png
    """
    import numpy as np

    from ici_cli.errors import InputError
    from ici_cli.evaluate import evaluate as score, scored_pixels
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    estimate = read_map(disparity, format=disparity_format)
    truth_map = read_map(truth, format=gt_format, scale=scale)
    region = None
    if mask is not None:
        try:
            region = scored_pixels(read_image(mask, grayscale=True))
        except ValueError as exc:
            raise InputError(str(exc), path=mask) from exc
    if border > 0:
        keep = np.zeros(truth_map.shape, bool)
        keep[border:-border, border:-border] = True
        region = keep if region is None else (region & keep)
        truth_map = np.where(keep, truth_map, np.nan)
    try:
        scores = score(estimate, truth_map, mask=region, thresholds=tuple(thresholds))
    except ValueError as exc:
        raise InputError(str(exc), path=f"{disparity}, {truth}") from exc
    lines = [f"{Path(disparity).name} against {Path(truth).name}"]
    header = f"{'region':<8}{'pixels':>9}{'density %':>11}" + "".join(
        f"{'bad ' + format(t, 'g') + ' dense/valid %':>22}" for t in thresholds) + f"{'mean px':>10}{'rms px':>9}"
    lines.append(header)
    for name, s in scores.items():
        label = "mask" if name == "mask" else "all GT"
        row = f"{label:<8}{s['pixels']:>9}{s['density_percent']:>11.2f}"
        for t in thresholds:
            bad = s[f"bad_{t:g}"]
            row += f"{bad['dense_percent']:>13.2f} /{bad['valid_only_percent']:>7.2f}"
        row += f"{s['mean_abs_px']:>10.3f}{s['rms_px']:>9.3f}"
        lines.append(row)
    emit(ctx, {"disparity": str(disparity), "truth": str(truth), "scores": scores}, lines)
