"""``ici inspect PATH...``: read every file of a dataset or output folder, check it, report what it holds.

For each folder: the manifest (and whether its outputs still match their recorded sha256), the
calibration, image sets, line-scan captures with their sidecars, maps; for simulated samples also the
ground-truth consistency (warping the other view by the GT disparity must reproduce the reference).
Exit code 2 when any file fails to read or a check fails, so cron jobs and CI can use it.
"""

from __future__ import annotations

from pathlib import Path

import click

from ici_cli.cli.common import emit


def _describe_calibration(path: Path) -> dict:
    from ici_cli.io.calibration import read_calibration

    calibration = read_calibration(path)
    info = {"cameras": {}, "rigs": {}, "line_scan_cameras": {}}
    for name, camera in calibration.cameras.items():
        info["cameras"][name] = {"size": list(camera.image_size), "focal_px": round(camera.focal_px[0], 2)}
    for name, rig in calibration.rigs.items():
        info["rigs"][name] = {pair: round(rig.baseline_mm(pair), 3) for pair in rig.pairs}
    for name, cam in calibration.line_scan_cameras.items():
        info["line_scan_cameras"][name] = {"views": cam.n_views, "step_mm": cam.step_mm,
                                           "transport_direction": [round(v, 5) for v in cam.transport_direction]}
    return info


def _check_pair(folder: Path, reference: str, other: str, disparity: str, mask: str, vertical: bool = False) -> dict:
    from ici_cli.groundtruth import warp_error
    from ici_cli.io.images import read_image
    from ici_cli.io.maps import read_map

    error = warp_error(read_image(folder / reference, grayscale=True), read_image(folder / other, grayscale=True),
                       read_map(folder / disparity), read_image(folder / mask, grayscale=True) > 0,
                       vertical=vertical)
    return {"median_abs_grey": round(error.median_abs, 3), "p95_abs_grey": round(error.p95_abs, 3),
            "pixels": error.pixels}


def _is_stack(shape: tuple[int, ...]) -> bool:
    """A multi-page TIFF of grey views (N, H, W), not one colour image (H, W, 3)."""
    return len(shape) == 3 and shape[0] > 1 and shape[-1] != 3


def inspect_folder(folder: Path) -> tuple[dict, list[str], list[str]]:
    """Report of one folder: (facts, report lines, problems)."""
    from ici_cli.errors import IciError
    from ici_cli.io.capture import read_capture
    from ici_cli.io.images import IMAGE_SUFFIXES, TIFF_SUFFIXES, read_image, read_stack_shape, read_tiff
    from ici_cli.io.manifest import read_manifest, sha256_file
    from ici_cli.io.maps import read_map

    facts: dict = {"path": str(folder)}
    lines = [f"{folder}"]
    problems: list[str] = []
    manifest = read_manifest(folder) if folder.is_dir() else None
    if folder.is_file():  # one file: its own checks, and its entry in the manifest of its folder
        entry = (read_manifest(folder.parent) or {}).get("outputs", {}).get(folder.name)
        if entry is not None and sha256_file(folder) != entry.get("sha256"):
            problems.append(f"{folder}: differs from its manifest (sha256)")
    if manifest:
        outputs = manifest.get("outputs", {})
        missing = [rel for rel in outputs if not (folder / rel).is_file()]
        changed = [rel for rel, entry in outputs.items()
                   if rel not in missing and sha256_file(folder / rel) != entry.get("sha256")]
        facts["manifest"] = {"command": manifest.get("command"), "version": manifest.get("version"),
                             "outputs": len(outputs), "changed": changed, "missing": missing}
        state = ", ".join(part for part in (f"{len(changed)} changed since written" if changed else "",
                                            f"{len(missing)} missing" if missing else "") if part) or "all intact"
        lines.append(f"  manifest      ici {manifest.get('command')} (version {manifest.get('version')}), "
                     f"{len(outputs)} outputs, {state}")
        problems += [f"{folder / rel}: missing (its manifest lists it)" for rel in missing]
        problems += [f"{folder / rel}: differs from its manifest (sha256)" for rel in changed]
    if folder.is_dir() and (folder / "calibration.json").exists():
        try:
            calibration = _describe_calibration(folder / "calibration.json")
            facts["calibration"] = calibration
            parts = [f"{len(calibration['cameras'])} cameras"] if calibration["cameras"] else []
            parts += [f"rig {name} (" + ", ".join(f"{p} baseline {b} mm" for p, b in pairs.items()) + ")"
                      for name, pairs in calibration["rigs"].items()]
            parts += [f"line-scan {name}: {c['views']} views, {c['step_mm']} mm/trigger"
                      for name, c in calibration["line_scan_cameras"].items()]
            lines.append("  calibration   " + "; ".join(parts))
        except IciError as error:
            problems.append(str(error))
    images, maps, stacks, captures = 0, 0, 0, []
    map_types: set[str] = set()
    sizes = set()
    files = [folder] if folder.is_file() else folder.rglob("*")
    for path in sorted(p for p in files if p.is_file() and not p.name.startswith(".")):
        suffix = path.suffix.lower()
        try:
            if suffix in TIFF_SUFFIXES and path.with_suffix(".json").exists():
                capture = read_capture(path)
                captures.append({"file": path.name if folder.is_file() else str(path.relative_to(folder)),
                                 "views": capture.n_views,
                                 "triggers": capture.n_triggers, "width": capture.width,
                                 "dtype": str(capture.images.dtype)})
            elif suffix in TIFF_SUFFIXES and _is_stack(read_stack_shape(path)):
                read_tiff(path)  # a stack of views without its sidecar: every page must still read
                stacks += 1
            elif suffix in TIFF_SUFFIXES:
                read_map(path)
                import tifffile

                with tifffile.TiffFile(path) as tif:  # the stored type (read_map gives floats)
                    map_types.add(str(tif.pages[0].dtype))
                maps += 1
            elif suffix in IMAGE_SUFFIXES:
                image = read_image(path)
                sizes.add(f"{image.shape[1]}×{image.shape[0]} {image.dtype}")
                images += 1
        except IciError as error:
            problems.append(str(error))
    facts.update({"images": images, "maps": maps, "stacks": stacks, "captures": captures})
    if images:
        lines.append(f"  images        {images} ({', '.join(sorted(sizes))})")
    if maps:
        lines.append(f"  maps          {maps} TIFF ({', '.join(sorted(map_types))})")
    if stacks:
        lines.append(f"  stacks        {stacks} multi-page TIFF without a sidecar")
    for capture in captures:
        lines.append(f"  capture       {capture['file']}: {capture['views']} views × {capture['triggers']} "
                     f"triggers × {capture['width']} px ({capture['dtype']})")
    checks = {}
    try:
        gt = folder / "ground_truth"
        if (gt / "rectified" / "disparity.tif").exists():
            checks["rectified pair"] = _check_pair(gt / "rectified", "left.png", "right.png", "disparity.tif",
                                                   "nonocc.png")
        if (gt / "disparity_horizontal.tif").exists():
            checks["horizontal pair"] = _check_pair(folder, "reference.png", "right.png",
                                                    "ground_truth/disparity_horizontal.tif",
                                                    "ground_truth/nonocc_horizontal.png")
            checks["vertical pair"] = _check_pair(folder, "reference.png", "bottom.png",
                                                  "ground_truth/disparity_vertical.tif",
                                                  "ground_truth/nonocc_vertical.png", vertical=True)
    except IciError as error:
        problems.append(str(error))
    for name, check in checks.items():
        lines.append(f"  ground truth  {name}: warped view differs by {check['median_abs_grey']} grey levels "
                     f"(median; 95th percentile {check['p95_abs_grey']}) on {check['pixels']} non-occluded px")
        if not check["median_abs_grey"] <= 3.0:  # sensor noise is ~1 grey level: larger means the GT is off
            problems.append(f"{folder}: {name} ground truth does not reproduce the reference view")
    facts["checks"] = checks
    return facts, lines, problems


@click.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(exists=True))
@click.pass_context
def inspect(ctx: click.Context, paths: tuple[str, ...]) -> None:
    """Check every dataset or output folder (or single file) in PATHS and report what it holds.

    Reads every image, map, capture and calibration file; checks manifests against their outputs and
    simulated ground truth against its images. Exit code 2 if anything fails.

    \b
    Examples:
      ici inspect sample_data/ici out/heights/disparity.tif
    """
    from ici_cli.errors import InputError

    reports, lines, problems = [], [], []
    for path in paths:
        facts, folder_lines, folder_problems = inspect_folder(Path(path))
        reports.append(facts)
        lines += folder_lines
        problems += folder_problems
    lines.append(f"{len(paths)} path(s) checked, " + ("no problem found" if not problems
                                                        else f"{len(problems)} problem(s)"))
    if problems:
        for line in lines[:-1] + [f"  problem: {problem}" for problem in problems]:
            click.echo(line, err=True)
        raise InputError(problems[0] + (f" (and {len(problems) - 1} more, listed above)" if len(problems) > 1 else ""))
    emit(ctx, {"folders": reports}, lines)
