"""``ici simulate KIND OUTDIR``: render a sample capture with its calibration and ground truth.

One subcommand per registered kind; its options are generated from the kind's parameter dataclass,
so a new kind needs no CLI code. Options use the dataclass field names with dashes.
"""

from __future__ import annotations

import time
from pathlib import Path

import click

from ici_cli.errors import InputError

from ici_cli.cli.common import dataclass_options, emit, overwrite_option, run_into_folder

#: help texts for parameter names (shared across kinds); units are part of the name or stated here
HELP = {
    "seed": "Random seed: texture, poses, noise and layout.",
    "width": "Image width in px (ici: capture width across the belt).",
    "height": "Image height in px.",
    "focal_px": "Focal length in px.",
    "baseline_mm": "Distance between the camera centres of a pair, mm.",
    "noise": "Sensor noise, standard deviation in grey levels (8-bit).",
    "boards": "Number of checkerboard calibration views.",
    "distortion": "Scale of the default lens distortion (0 = ideal lens).",
    "samples": "Rays per pixel along each axis (anti-aliasing).",
    "rows": "Number of sensor rows read out (views).",
    "row_spacing_px": "Distance between read-out sensor rows in px (0 = spread over 880 px).",
    "skew_deg": "Transport direction turned across the belt, degrees.",
    "t3": "Transport direction's depth component before normalising (stage not parallel to the sensor).",
    "transport_sign": "1: the belt carries objects towards +v (down the image); -1: towards -v.",
    "stage_roll_deg": "Stage rolled about the transport direction, degrees.",
    "mounting": "upright, rotated-180 (the camera turned by 180° about its optical axis over the belt) or mirrored "
                "(it looks through a fold mirror, or reads its columns reversed: every image mirrored left-right).",
    "row_order": "The capture's views in sensor-row order: ascending or descending.",
    "sensor_rows": "The read-out sensor rows, px, comma-separated, any spacing (replaces --rows/--row-spacing-px).",
    "lens_distortion": "The lens's k1,k2,p1,p2,k3 (replaces the default lens and --distortion; e.g. a "
                       "narrow-field lens with strong k2: -0.25,0.4,0,0,0).",
    "board_tilt_deg": "Largest tilt of the area-mode intrinsics board views, degrees.",
    "distance_mm": "Camera-to-stage distance, mm.",
    "step_mm": "Transport per trigger, mm.",
    "step_heights_mm": "Staircase step heights, mm, comma-separated.",
    "intrinsics_boards": "Number of area-mode board views for the intrinsics.",
    "transport_positions": "Trigger counts of the board-on-stage views, comma-separated (none: five over 40 mm of "
                           "stage, less for a narrower field of view; the board's squares then shrink likewise, "
                           "8 mm for the sample's field: see calibration_images/transport/positions.json).",
    "spaces_per_row": "Parking spaces per row (two rows).",
    "occupancy": "Probability that a space holds a car.",
    "space_width_mm": "Width of a parking space, mm.",
    "space_length_mm": "Length of a parking space, mm.",
    "lane_mm": "Width of the lane between the rows, mm.",
    "prism_height_mm": "Height of each space's prism in the spaces file, mm.",
    "camera_height_mm": "Camera height above the ground, mm.",
    "camera_offset_mm": "Camera position on the ground (x, y) from the lot's first corner, mm.",
}


def _make_command(kind: str, parameters_type: type) -> click.Command:
    def run(outdir: str, overwrite: bool, **values) -> None:
        ctx = click.get_current_context()
        from ici_cli.io.sample import write_sample
        from ici_cli.simulate import simulate

        def work(out, manifest):
            with manifest.stage("render"):
                try:
                    sample = simulate(kind, **values)
                except ValueError as exc:  # the simulators check their options while building the scene
                    raise InputError(f"simulate {kind}: {exc}") from exc
            with manifest.stage("write"):
                write_sample(out, sample)
            return {"kind": kind, **sample.summary}

        start = time.perf_counter()
        summary = run_into_folder(ctx, outdir=Path(outdir), overwrite=overwrite, parameters={"kind": kind, **values},
                                  inputs=[], work=work)
        took = time.perf_counter() - start
        if summary["status"] == "skipped":
            lines = [f"{outdir}: up to date (same parameters); nothing rendered"]
        else:
            from ici_cli.words import in_words

            details = ", ".join(f"{k.replace('_', ' ')} {in_words(v)}" for k, v in summary["results"].items()
                                if k != "kind")
            lines = [f"simulated {kind} into {outdir} in {took:.1f} s: {details}"]
        emit(ctx, summary, lines)

    params = [click.Argument(["outdir"], type=click.Path(file_okay=False))]
    params += dataclass_options(parameters_type, HELP)
    params.append(overwrite_option(lambda: None).__click_params__[0])
    doc = (parameters_type.__doc__ or "").strip().splitlines()[0]
    # the module's docstring is the help: its reST literals (``x``) read as plain words on a terminal
    module_doc = (__import__(f"ici_cli.simulate.{kind}", fromlist=["x"]).__doc__ or "").strip().replace("``", "")
    example = f"\n\n\b\nExample:\n  ici simulate {kind} out/{kind}" + (" --skew-deg 5 --rows 13" if kind == "ici" else "")
    return click.Command(kind, params=params, callback=run, help=(module_doc or doc) + example,
                         short_help=module_doc.split(":")[1].strip().split(".")[0] if ":" in module_doc else doc)


class SimulateGroup(click.Group):
    """Subcommands come from the simulate registry, built when first asked for."""

    def _kinds(self):
        from ici_cli.simulate import load_kinds

        return load_kinds()

    def list_commands(self, ctx):
        return sorted(self._kinds())

    def get_command(self, ctx, name):
        kinds = self._kinds()
        if name not in kinds:
            return None
        command = _make_command(name, kinds[name][0])
        from ici_cli.cli.main import check_config_table

        sub_ctx_map = (ctx.default_map or {}).get(name)
        if sub_ctx_map:
            probe = click.Context(command, parent=ctx, info_name=name, default_map=sub_ctx_map)
            check_config_table(probe, command)
        return command


@click.group(cls=SimulateGroup)
def simulate() -> None:
    """Render a sample capture (images, calibration, ground truth) into OUTDIR.

    KIND is one of: stereo, orthogonal, ici, parking. Each writes calibration.json (the true rig),
    its images, ground_truth/ and manifest.json. See docs/simulator.md for the scenes and conventions.
    """
