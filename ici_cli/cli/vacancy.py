"""``ici vacancy``: which parking spaces are free (Wah 2014), and ``ici vacancy fit`` for its model.

``ici vacancy --spaces spaces.json (--cloud CLOUD.ply | --pair LEFT RIGHT --calib calib.json) -o OUTDIR``
writes OUTDIR/vacancy.json and vacancy.csv (per space: id, permit, points inside, normalised count, visible
fraction, probability, status), totals per permit class, overlay.png (where a reference image and its
camera are known) and manifest.json. See docs/vacancy.md.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
from pathlib import Path

import click

from ici_cli.cli.common import choose_rig, emit, overwrite_option, run_into_folder

log = logging.getLogger("ici_cli")

CLEARANCE_FRACTION = 0.12  # of the prism height: 0.3 m of a 2.5 m prism, above kerb stones and ground noise


def _decisions_document(decisions, totals, extra: dict) -> dict:
    def clean(v):
        return None if isinstance(v, float) and math.isnan(v) else (round(v, 4) if isinstance(v, float) else v)

    return {"spaces": [{k: clean(v) for k, v in vars(d).items()} for d in decisions], "totals": totals, **extra}


def _csv(decisions) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["id", "permit", "inside", "through", "in_front", "normalised", "visible", "probability", "status"])
    for d in decisions:
        writer.writerow([d.id, d.permit, d.inside, d.through, d.in_front,
                         *("" if math.isnan(v) else f"{v:.4f}" for v in (d.normalised, d.visible, d.probability)),
                         d.status])
    return buffer.getvalue()


@click.group(invoke_without_command=True, context_settings={"show_default": True})
@click.option("--spaces", "spaces_path", type=click.Path(dir_okay=False), help="Spaces file (ici-spaces JSON).")
@click.option("--cloud", type=click.Path(dir_okay=False), default=None,
              help="A point cloud (PLY/PCD) in the reference camera frame (as `ici export-pointcloud` writes it).")
@click.option("--pair", "pair_images", nargs=2, type=click.Path(dir_okay=False), default=None,
              callback=lambda ctx, param, value: _two_images(value),
              help="The raw LEFT RIGHT images of a calibrated pair: reconstruct the points here.")
@click.option("--calib", "calib_path", type=click.Path(dir_okay=False), default=None,
              help="Calibration: the rig (and its ground frame) of the pair or of the cloud.")
@click.option("--rig", "rig_name", default=None, help="The rig (default: the only one).")
@click.option("--reconstruction", type=click.Choice(["dense", "sparse", "sparse-uncalibrated"]), default="dense",
              help="With --pair: dense (rectify → match → points), sparse (Harris + RANSAC F, calibrated "
                   "triangulation) or sparse-uncalibrated (F only, upgraded by --control-points).")
@click.option("--control-points", type=click.Path(dir_okay=False), default=None,
              help="sparse-uncalibrated: five known 3-D points (no four coplanar) with their pixels in both images.")
@click.option("--cloud-frame", type=click.Choice(["camera", "ground"]), default="camera",
              help="With --cloud: the frame its points are in (`ici export-pointcloud --frame ground` writes ground).")
@click.option("--image", type=click.Path(dir_okay=False), default=None,
              help="With --cloud: the reference image for the overlay (raw, as the calibration's camera sees it).")
@click.option("--clearance", type=float, default=None,
              help=f"Raise each prism's floor by this much (spaces' unit; default {CLEARANCE_FRACTION:g} × its height).")
@click.option("--model", "model_path", type=click.Path(dir_okay=False), default=None,
              help="Occupancy model from `ici vacancy fit` (default: the built-in one, docs/vacancy.md).")
@click.option("-o", "--output", "outdir", type=click.Path(file_okay=False), help="Output folder.")
@overwrite_option
@click.pass_context
def vacancy(ctx, spaces_path, cloud, pair_images, calib_path, rig_name, reconstruction, control_points, cloud_frame,
            image, clearance, model_path, outdir, overwrite):
    """Decide which parking spaces are vacant from the 3-D points inside each space's prism."""
    if ctx.invoked_subcommand is not None:
        return
    import numpy as np

    from ici_cli.errors import InputError, ProcessingError
    from ici_cli.io.spaces import read_model, read_spaces
    from ici_cli.vacancy import OccupancyModel

    if not spaces_path or not outdir:
        raise click.UsageError("give --spaces and -o (and --cloud, or --pair with --calib)")
    if (cloud is None) == (pair_images is None):
        raise click.UsageError("give either --cloud CLOUD or --pair LEFT RIGHT")
    if pair_images and not calib_path and reconstruction != "sparse-uncalibrated":  # (there: lenses only, optional)
        raise click.UsageError("--pair needs --calib (or --reconstruction sparse-uncalibrated)")
    if reconstruction == "sparse-uncalibrated" and not control_points:
        raise click.UsageError("--reconstruction sparse-uncalibrated needs --control-points")
    model = read_model(model_path) if model_path else OccupancyModel()
    frame, prisms = read_spaces(spaces_path)
    calibration = rig = None
    if calib_path:
        from ici_cli.io.calibration import read_calibration

        calibration = read_calibration(calib_path)
        _, rig = choose_rig(calibration, rig_name, calib_path)
    needs_ground = frame == "ground" and reconstruction != "sparse-uncalibrated"
    if needs_ground and (rig is None or "ground" not in rig.frames):
        raise InputError("the spaces are in the ground frame but no calibration with a rig frame 'ground' was "
                         "given (--calib)", path=spaces_path)
    if cloud is not None and cloud_frame == "ground" and frame != "ground":
        raise click.UsageError("--cloud-frame ground needs spaces in the ground frame")
    if reconstruction == "sparse-uncalibrated" and frame != "ground":
        raise InputError("sparse-uncalibrated points are in the control points' frame: give the spaces in the "
                         "ground frame", path=spaces_path)
    inputs = [Path(spaces_path)] + [Path(p) for p in (cloud, calib_path, control_points, image, model_path) if p] + \
        [Path(p) for p in (pair_images or ())]

    def work(out, manifest):
        from ici_cli.io.atomic import atomic_write_text
        from ici_cli.io.images import read_image, write_image
        from ici_cli.vacancy import count_points, decide, make_prism, totals
        from ici_cli.vacancy.overlay import overlay

        nonlocal prisms
        found = {}  # results beyond the decisions (the fitted ground plane)
        reference_image = None
        camera_centre = np.zeros(3)  # the reference camera, in its own frame
        with manifest.stage("reconstruct"):
            if cloud is not None:
                from ici_cli.pointcloud import read_point_cloud

                try:
                    points = read_point_cloud(cloud)
                except ValueError as exc:
                    raise InputError(str(exc).split(": ", 1)[-1], path=cloud) from exc
                if image:
                    reference_image = read_image(image)
            else:
                points, camera_centre, reference_image = _reconstruct(pair_images, rig, calibration, reconstruction,
                                                                      control_points, prisms, frame, calib_path)
        if not np.isfinite(points).all(axis=-1).any():
            raise ProcessingError("no 3-D point was reconstructed")
        with manifest.stage("count"):
            to_spaces = None
            if needs_ground:
                to_spaces = rig.frames["ground"].inverse()
                if not (cloud is not None and cloud_frame == "ground"):
                    points = to_spaces.apply(points.reshape(-1, 3))
                camera_centre = to_spaces.apply(camera_centre[None])[0]
            elif frame == "camera":
                up, plane = _ground_normal(points.reshape(-1, 3), camera_centre)
                found["ground_plane"] = plane
                prisms = [make_prism({"id": p.id, "permit": p.permit, "corners": p.corners.tolist(),
                                      "height_mm": p.height}, up=up) for p in prisms]
            heights = np.array([p.height for p in prisms])
            floors = heights * CLEARANCE_FRACTION if clearance is None else np.full(len(prisms), clearance)
            counts = count_points(points.reshape(-1, 3), camera_centre, prisms, clearance=floors)
            decisions = decide(prisms, counts, model)
        per_permit = totals(decisions)
        with manifest.stage("write"):
            extra = {"frame": frame, "reconstruction": "cloud" if cloud else reconstruction,
                     "points": int(np.isfinite(points).all(axis=-1).sum()), "clearance": floors.round(4).tolist(),
                     "model": vars(model)}
            atomic_write_text(out.path("vacancy.json"),
                              json.dumps(_decisions_document(decisions, per_permit, extra), indent=2) + "\n")
            atomic_write_text(out.path("vacancy.csv"), _csv(decisions))
            project = _projector(rig, calibration, frame, reconstruction, to_spaces)
            if reference_image is not None and project is not None:
                write_image(out.path("overlay.png"), overlay(reference_image, prisms, decisions, project))
        return {"totals": per_permit, "status": {d.id: d.status for d in decisions},
                "unknown": sum(d.status == "unknown" for d in decisions),
                **found}

    summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite,
                              parameters={"reconstruction": reconstruction if pair_images else "cloud",
                                          "cloud_frame": cloud_frame if cloud else None,
                                          "rig": rig_name, "clearance": clearance, "model": vars(model)},
                              inputs=inputs, work=work)
    res = summary["results"]
    if summary["status"] == "skipped":
        lines = [f"{outdir}: up to date (same inputs and parameters)"]
    else:
        lines = [f"{permit}: {t['vacant']} vacant, {t['occupied']} occupied, {t['unknown']} unknown"
                 for permit, t in res["totals"].items()]
        stages = ", ".join(f"{stage} {seconds:.2f} s" for stage, seconds in summary["timings_s"].items())
        lines.append(f"written to {outdir} ({stages})")
    emit(ctx, summary, lines)


def _two_images(value):
    """--pair takes two images: with one, click would take the next option (``-o``) as the second."""
    if value and any(str(v).startswith("-") for v in value):
        image = next((v for v in value if not str(v).startswith("-")), None)
        raise click.BadParameter(f"takes two images, LEFT RIGHT; got {image or 'none'} and the option "
                                 f"{next(v for v in value if str(v).startswith('-'))}", param_hint="--pair")
    return value


def _reconstruct(pair_images, rig, calibration, reconstruction, control_points, prisms, frame, calib_path):
    """Points (N, 3), camera centre (3,) in their frame, and the raw reference image."""
    import numpy as np

    from ici_cli.errors import InputError, ProcessingError
    from ici_cli.io.images import read_image
    from ici_cli.vacancy import reconstruct

    left_path, right_path = pair_images
    left, right = read_image(left_path), read_image(right_path)
    if left.shape[:2] != right.shape[:2]:
        raise InputError(f"is {right.shape[1]}x{right.shape[0]} but {left_path} is {left.shape[1]}x{left.shape[0]}",
                         path=right_path)
    if reconstruction == "sparse-uncalibrated":
        from ici_cli.io.spaces import read_control_points

        names = ("left", "right")
        if rig is not None:
            pair = next(iter(rig.pairs.values()))
            names = (pair.reference, pair.other)
        pl, pr, xyz = read_control_points(control_points, *names)
        try:
            matches = reconstruct.harris_matches(left, right)
            if calibration is not None and all(n in calibration.cameras for n in names):
                # the lenses are known (each camera calibrated alone), the rig is not: remove the distortion,
                # which the projective model cannot absorb, and use nothing else of the calibration
                a, b = (calibration.cameras[n] for n in names)
                u = reconstruct.undistorted_pixels
                matches = reconstruct.SparseMatches(u(a, matches.left), u(b, matches.right), None)
                matches.F = reconstruct.fundamental_matrix(matches.left, matches.right)
                pl, pr = u(a, pl), u(b, pr)
            else:
                # measured on the parking sample: raw pixels put the points 10× farther off than with the lenses'
                # distortion removed (docs/benchmarks.md), enough to flip spaces; the user must know
                log.warning("%s: the lenses are unknown (no --calib with the cameras' intrinsics): raw pixels are "
                            "used and lens distortion is not modelled, so the points can be off by tens of mm and "
                            "spaces misjudged", left_path)
            points, centre = reconstruct.uncalibrated_points(matches, pl, pr, xyz)
        except ValueError as exc:
            raise ProcessingError(f"{control_points}: {exc}") from exc
        return points, centre, left
    if len(rig.pairs) != 1:
        raise InputError(f"the rig has pairs {', '.join(rig.pairs)}; vacancy uses a rig with one pair", path=calib_path)
    pair = next(iter(rig.pairs.values()))
    reference, other = calibration.cameras[pair.reference], calibration.cameras[pair.other]
    if tuple(left.shape[1::-1]) != tuple(reference.image_size):
        raise InputError(f"is {left.shape[1]}x{left.shape[0]} but camera {pair.reference!r} is "
                         f"{reference.image_size[0]}x{reference.image_size[1]}", path=left_path)
    pose = rig.poses[pair.other].compose(rig.poses[pair.reference].inverse())
    try:
        if reconstruction == "dense":
            corners = np.concatenate([np.vstack([p.corners, p.corners + p.up * p.height]) for p in prisms])
            if frame == "ground":
                corners = rig.frames["ground"].apply(corners)
            low, high = reconstruct.disparity_range(reference, other, pose, corners)
            points, _ = reconstruct.dense_points(left, right, reference, other, pose, min_disparity=low,
                                                 max_disparity=high)
        else:
            points = reconstruct.calibrated_points(reconstruct.harris_matches(left, right), reference, other, pose)
    except ValueError as exc:
        raise ProcessingError(f"{left_path}: {exc}") from exc
    return points, np.zeros(3), left


def _ground_normal(points, camera_centre):
    """The ground's unit normal (towards the camera) by RANSAC (Open3D segment_plane) and the plane a, b, c, d."""
    import numpy as np

    from ici_cli.errors import ProcessingError
    from ici_cli.simulate.render import import_open3d

    o3d = import_open3d()
    finite = points[np.all(np.isfinite(points), axis=1)]
    if len(finite) < 3:
        raise ProcessingError("too few points to fit the ground plane")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(finite))
    # inlier band: 0.5 % of the typical viewing distance (disparity noise grows with distance)
    band = 0.005 * float(np.median(np.linalg.norm(finite - camera_centre, axis=1)))
    plane, _ = cloud.segment_plane(distance_threshold=band, ransac_n=3, num_iterations=1000)
    normal = np.array(plane[:3])
    normal /= np.linalg.norm(normal)
    if normal @ camera_centre + plane[3] / np.linalg.norm(plane[:3]) < 0:
        normal = -normal
    return normal, [round(float(v), 6) for v in plane]


def _projector(rig, calibration, frame, reconstruction, to_spaces):
    """Points in the spaces' frame → raw reference pixels, where the camera is known."""
    if rig is None or reconstruction == "sparse-uncalibrated":
        return None
    pair = next(iter(rig.pairs.values()))
    camera = calibration.cameras[pair.reference]
    if frame == "ground":
        to_camera = to_spaces.inverse()
        return lambda pts: camera.project(to_camera.apply(pts))
    return camera.project


@vacancy.command("fit")
@click.option("--labelled", "labelled", nargs=2, multiple=True, required=True,
              type=click.Path(exists=True), metavar="VACANCY_DIR LABELS.json",
              help="An `ici vacancy` output and the true status of its spaces ({\"status\": {id: vacant|occupied}}); "
                   "repeat for every capture of the labelled set.")
@click.option("-o", "--output", "output", required=True, type=click.Path(dir_okay=False), help="Model file to write.")
@overwrite_option
@click.pass_context
def fit(ctx, labelled, output, overwrite):
    """Learn the occupancy model (logistic slope and threshold) from labelled captures.

    \b
    Examples:
      ici vacancy fit --labelled run1 labels1.json --labelled run2 labels2.json -o model.json
    """
    import numpy as np

    from ici_cli.errors import InputError, ProcessingError
    from ici_cli.io.atomic import atomic_write_text
    from ici_cli.io.documents import read_json
    from ici_cli.io.spaces import model_document
    from ici_cli.vacancy import fit_model

    x, y = [], []
    for folder, labels_path in labelled:
        result = read_json(Path(folder) / "vacancy.json", "vacancy result")
        labels = read_json(labels_path, "labels")
        status = labels.get("status") if isinstance(labels, dict) else None
        if not isinstance(status, dict):
            raise InputError("expected {\"status\": {space id: vacant|occupied}}", path=labels_path)
        for space in result.get("spaces", []):
            truth = status.get(space["id"])
            if truth not in ("vacant", "occupied"):
                raise InputError(f"space {space['id']} has no vacant/occupied label", path=labels_path)
            if space["normalised"] is not None and space["status"] != "unknown":
                x.append(space["normalised"])
                y.append(truth == "occupied")
    try:
        model = fit_model(np.array(x), np.array(y))
    except ValueError as exc:
        raise ProcessingError(str(exc)) from exc
    atomic_write_text(output, model_document(model, trained_on={"captures": len(labelled), "spaces": len(x)}),
                      overwrite=overwrite)
    emit(ctx, {"output": output, "model": vars(model), "spaces": len(x)},
         [f"fitted on {len(x)} spaces of {len(labelled)} captures: slope {model.slope:.3g}, threshold "
          f"{model.threshold:.3g} → {output}"])
