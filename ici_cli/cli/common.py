"""What every command shares: the --overwrite option, reporting, and running into an output folder."""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from pathlib import Path

import click

log = logging.getLogger("ici_cli")

_SOURCES = {"COMMANDLINE": "command line", "ENVIRONMENT": "environment", "DEFAULT_MAP": "config file",
            "DEFAULT": "default", "PROMPT": "prompt"}

overwrite_option = click.option("--overwrite", is_flag=True,
                                help="Replace an existing output (it is kept until the new one is complete).")


def settings(ctx: click.Context):
    from ici_cli.cli.main import Settings

    return ctx.find_object(Settings) or Settings()


def parameter_sources(ctx: click.Context) -> dict[str, str]:
    """Where each parameter's value came from (for the manifest)."""
    sources = {}
    for name in ctx.params:
        source = ctx.get_parameter_source(name)
        sources[name] = _SOURCES.get(source.name, source.name.lower()) if source else "default"
    return sources


def emit(ctx: click.Context, summary: dict, lines: list[str]) -> None:
    """Print the result: the JSON summary with --json, else the human-readable lines (stdout)."""
    if settings(ctx).json:
        click.echo(json.dumps({"ok": True, **summary}, default=str))
    else:
        for line in lines:
            click.echo(line)


def run_into_folder(ctx: click.Context, *, outdir: Path, overwrite: bool, parameters: dict,
                    inputs: list[Path], work: Callable) -> dict:
    """Run ``work(out, manifest) -> results`` into a staged output folder with its manifest.

    A folder whose manifest has the same job hash (parameters + input contents) and intact outputs
    is skipped; an existing different folder is refused unless ``overwrite``. Returns the summary:
    ``{"status": "done"|"skipped", "output": ..., "results": ..., "timings_s": ...}``.
    """
    from ici_cli.io.atomic import OutputFolder
    from ici_cli.io.manifest import Manifest, is_up_to_date, read_manifest

    command = " ".join(ctx.command_path.split()[1:])
    manifest = Manifest(command=command, parameters=parameters, parameter_sources=parameter_sources(ctx))
    manifest.add_inputs(inputs)
    log.debug("%s parameters: %s", command, ", ".join(f"{k}={v}" for k, v in parameters.items()))
    if is_up_to_date(outdir, manifest.job_hash) and settings(ctx).recompute:
        overwrite = True  # the same job again: replacing its output loses nothing
    elif is_up_to_date(outdir, manifest.job_hash):
        previous = read_manifest(outdir) or {}
        log.info("%s is up to date (same inputs and parameters); skipped", outdir)
        return {"status": "skipped", "output": str(outdir), "results": previous.get("results", {}),
                "timings_s": {}}
    with OutputFolder(outdir, overwrite=overwrite) as out:
        results = work(out, manifest)
        manifest.results = results
        manifest.write(out.staging, out.files())
    return {"status": "done", "output": str(outdir), "results": results, "timings_s": manifest.timings_s}


def choose_rig(calibration, rig_name: str | None, calib_path) -> tuple[str, object]:
    """(name, rig) named by --rig, or the calibration's only rig; a one-line input error otherwise."""
    from ici_cli.errors import InputError

    rigs = calibration.rigs
    name = rig_name or (next(iter(rigs)) if len(rigs) == 1 else None)
    if name not in rigs:
        raise InputError(f"has rigs {', '.join(rigs) or 'none'}: name one with --rig", path=calib_path)
    return name, rigs[name]


class ListOf(click.ParamType):
    """Comma-separated numbers, e.g. ``0.5,1,1.5`` (also accepts a list from a TOML config)."""

    name = "LIST"

    def __init__(self, element: type) -> None:
        self.element = element

    def convert(self, value, param, ctx):
        if isinstance(value, (tuple, list)):
            return tuple(self.element(v) for v in value)
        try:
            return tuple(self.element(v) for v in str(value).replace("x", ",").split(",") if v.strip())
        except ValueError:
            self.fail(f"{value!r} is not a comma-separated list of {self.element.__name__}s", param, ctx)


def _element_type(field: dataclasses.Field) -> type:
    """The element type of a tuple field with an empty default, from its annotation (a string under
    ``from __future__ import annotations``): int or str where it says so, float otherwise."""
    annotation = str(field.type)
    return int if "tuple[int" in annotation else str if "tuple[str" in annotation else float


def dataclass_options(parameters_type: type, help_texts: dict[str, str], *,
                      exclude: tuple[str, ...] = ()) -> list[click.Option]:
    """One click option per field of a parameter dataclass, defaults and types from the fields.

    ``--field-name`` for numbers and text, ``--field/--no-field`` for booleans, comma-separated lists
    for tuples. Keeping the options generated means a new parameter needs no CLI code.
    """
    options = []
    for field in dataclasses.fields(parameters_type):
        if field.name in exclude:
            continue
        default = field.default
        name = field.name.replace("_", "-")
        help_text = help_texts.get(field.name, "")
        if isinstance(default, bool):
            options.append(click.Option([f"--{name}/--no-{name}", field.name], default=default, show_default=True,
                                        help=help_text))
            continue
        if isinstance(default, tuple):
            kind = ListOf(type(default[0]) if default else _element_type(field))
            shown: object = ",".join(str(v) for v in default)
        else:
            kind, shown = type(default), True
        options.append(click.Option([f"--{name}", field.name], type=kind, default=default, show_default=shown,
                                    help=help_text))
    return options
