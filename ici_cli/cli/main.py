"""``ici``: the command group, global options, configuration files and error handling."""

from __future__ import annotations

import importlib
import json
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import click

from ici_cli import __version__
from ici_cli.errors import STOP_SIGNALS, ExitCode, IciError, Terminated

#: subcommand name -> "module:attribute"; modules are imported only when the command is used
COMMANDS = {
    "simulate": ("ici_cli.cli.simulate:simulate", "Render a sample capture with ground truth."),
    "inspect": ("ici_cli.cli.inspect:inspect", "Check datasets and outputs and print what they hold."),
    "calibrate": ("ici_cli.cli.calibrate:calibrate", "Calibrate rigs and the line-scan transport; import/export."),
    "rectify": ("ici_cli.cli.rectify:rectify", "Rectify pairs and line-scan stacks with a calibration."),
    "match": ("ici_cli.cli.match:match", "Disparity of a rectified pair or of several views (SGM)."),
    "fuse": ("ici_cli.cli.fuse:fuse", "Fuse the disparities of pairs with perpendicular baselines (Meier et al. 2014)."),
    "evaluate": ("ici_cli.cli.evaluate:evaluate", "Score a disparity map against ground truth."),
    "export-pointcloud": ("ici_cli.cli.export:export_pointcloud", "Point clouds and depth/height maps from disparity."),
    "measure": ("ici_cli.cli.measure:measure", "Heights of regions of a height map (steps, coins) in µm."),
    "vacancy": ("ici_cli.cli.vacancy:vacancy", "Which parking spaces are free, from 3-D points per space (Wah 2014)."),
    "run": ("ici_cli.cli.run:run", "Run a pipeline over capture folders into a workspace (batch, cron)."),
    "report": ("ici_cli.cli.report:report", "One HTML page of an output folder or a workspace (maps, tables)."),
    "completion": ("ici_cli.cli.completion:completion", "Print the shell completion script."),
}

log = logging.getLogger("ici_cli")


@dataclass
class Settings:
    """Global options, available to every command as ``ctx.obj``."""

    json: bool = False
    debug: bool = False
    verbosity: int = 0
    config: Path | None = None
    recompute: bool = False  # outputs that are up to date are computed again (and replaced)


def _load_config(ctx: click.Context, _param: click.Parameter, value: str | None) -> str | None:
    """Read a TOML config (one table per subcommand) into click's default_map."""
    if not value:
        return value
    import tomllib

    path = Path(value)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise click.BadParameter(f"{path}: no such file", param_hint="--config") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise click.BadParameter(f"{path}: cannot read ({exc})", param_hint="--config") from None
    except tomllib.TOMLDecodeError as exc:
        raise click.BadParameter(f"{path}: not valid TOML ({exc})", param_hint="--config") from None
    for name, table in data.items():
        if name not in COMMANDS or not isinstance(table, dict):
            raise click.BadParameter(f"{path}: [{name}] is not a table of an ici command "
                                     f"(known: {', '.join(sorted(COMMANDS))})", param_hint="--config")
    ctx.default_map = {**(ctx.default_map or {}), **_normalise_keys(data)}
    ctx.meta["ici.config_path"] = path
    return value


def _normalise_keys(table: dict) -> dict:
    """Config keys may be spelled like options (``max-disparity``) or parameters (``max_disparity``)."""
    return {k.replace("-", "_"): (_normalise_keys(v) if isinstance(v, dict) else v) for k, v in table.items()}


def check_config_table(ctx: click.Context, command: click.Command) -> None:
    """Refuse keys in a command's config table that name no option (typos would be silently ignored)."""
    table = ctx.default_map or {}
    names = {p.name for p in command.params}
    unknown = []
    for key, value in table.items():
        if isinstance(command, click.Group) and isinstance(value, dict):
            continue  # a table of a sub-subcommand, checked when that one runs
        if key not in names:
            unknown.append(key)
    if unknown:
        path = ctx.find_root().meta.get("ici.config_path", "config")
        table_name = ".".join(ctx.command_path.split()[1:])
        raise click.BadParameter(f"{path}: [{table_name}] has no option {', '.join(sorted(unknown))}",
                                 param_hint="--config")


def report_error(ctx: click.Context, error: BaseException, code: int) -> None:
    """One line on stderr (and a JSON object on stdout with --json)."""
    message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
    click.echo(f"ici: error: {message}", err=True)
    settings = ctx.find_object(Settings)
    if settings is not None and settings.json:
        click.echo(json.dumps({"ok": False, "error": message, "exit_code": code}))


class IciGroup(click.Group):
    """A group whose subcommands load on first use and whose errors become one line + exit code."""

    def __init__(self, *args, commands_table: dict | None = None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lazy = commands_table or {}

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(self.lazy) | set(self.commands))

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        command = self.commands.get(name)
        if command is None:
            if name not in self.lazy:
                return None
            module_name, attribute = self.lazy[name][0].split(":")
            command = getattr(importlib.import_module(module_name), attribute)
            self.commands[name] = command
        # every time, not only on first load: a process may run several commands (ici run, tests)
        table = (ctx.default_map or {}).get(name)
        if table:
            check_config_table(click.Context(command, parent=ctx, info_name=name, default_map=table), command)
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        # short help from the table: listing the commands must not import them
        rows = [(name, self.lazy[name][1]) for name in self.list_commands(ctx) if name in self.lazy]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def make_context(self, info_name, args, parent=None, **extra):
        # the group's own options (--config above all) are parsed here, before invoke(): their errors too are
        # one line, and JSON with --json, instead of click's usage block
        try:
            return super().make_context(info_name, list(args), parent=parent, **extra)
        except click.UsageError as error:
            if "--debug" in args:
                import traceback

                traceback.print_exc(file=sys.stderr)
            context = click.Context(self, info_name=info_name, obj=Settings(json="--json" in args, debug=False,
                                                                           verbosity=0, config=None))
            report_error(context, RuntimeError(error.format_message()), int(ExitCode.USAGE_OR_INPUT))
            raise click.exceptions.Exit(int(ExitCode.USAGE_OR_INPUT)) from None

    def invoke(self, ctx: click.Context):
        try:
            return super().invoke(ctx)
        except IciError as error:
            _traceback_if_debug(ctx)
            report_error(ctx, error, int(error.exit_code))
            ctx.exit(int(error.exit_code))
        except click.UsageError as error:
            # one line like every other error (click would print the usage block and a hint first)
            _traceback_if_debug(ctx)
            command = " ".join(part for part in (error.ctx.command_path if error.ctx else "ici").split()[1:])
            hint = f" (see: ici {command} --help)" if command else ""
            report_error(ctx, RuntimeError(error.format_message() + _value_source(error) + hint),
                         int(ExitCode.USAGE_OR_INPUT))
            ctx.exit(int(ExitCode.USAGE_OR_INPUT))
        except (click.exceptions.Exit, click.exceptions.Abort, click.ClickException):
            raise
        except Terminated as stop:
            # cron, systemd and CI stop jobs with SIGTERM: the with-blocks have removed what was staged
            click.echo(f"ici: stopped by {stop.name}; no partial output was left", err=True)
            ctx.exit(128 + stop.signum)
        except KeyboardInterrupt:
            click.echo("ici: interrupted; no partial output was left", err=True)
            ctx.exit(130)
        except BrokenPipeError:
            # the reader went away (`ici ... | head`): stop quietly, as a SIGPIPE would
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            ctx.exit(141)
        except MemoryError as error:
            _traceback_if_debug(ctx)
            report_error(ctx, MemoryError(f"out of memory ({error}); lower --max-memory or the image size"), 1)
            ctx.exit(int(ExitCode.PROCESSING_FAILED))
        except Exception as error:
            if STOP_SIGNALS:  # the signal landed in a C extension (an import, say), which re-raised it as its own
                click.echo(f"ici: stopped by {Terminated(STOP_SIGNALS[0]).name}; no partial output was left",
                           err=True)
                ctx.exit(128 + STOP_SIGNALS[0])
            # an internal error: still one line, the traceback only with --debug
            _traceback_if_debug(ctx)
            report_error(ctx, RuntimeError(f"internal error: {type(error).__name__}: {error} "
                                           "(run with --debug for the traceback)"), 1)
            ctx.exit(int(ExitCode.PROCESSING_FAILED))


def _stop_on_signals() -> None:
    """Turn SIGTERM and SIGHUP into :class:`Terminated` in the main thread (the default would kill the process
    with its staging folders still on disk)."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return  # signals can only be caught there

    def stop(signum, frame):
        STOP_SIGNALS.append(signum)
        raise Terminated(signum)

    for signum in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(signum, stop)


def _value_source(error: click.UsageError) -> str:
    """Where a bad option value came from, when not the command line: the ICI_* variable or the config file."""
    param, ctx = getattr(error, "param", None), error.ctx
    if param is None or ctx is None or not param.name:
        return ""
    source = ctx.get_parameter_source(param.name)
    if source is click.core.ParameterSource.ENVIRONMENT:
        names = [param.envvar] if isinstance(param.envvar, str) else list(param.envvar or [])
        if not names and ctx.auto_envvar_prefix:
            names = [f"{ctx.auto_envvar_prefix}_{param.name.upper()}"]
        found = next((n for n in names if n in os.environ), names[0] if names else "the environment")
        return f" (from the environment variable {found})"
    if source is click.core.ParameterSource.DEFAULT_MAP:
        root = ctx.find_root()
        config = root.meta.get("ici.config_path")
        table = ".".join(ctx.command_path.split()[1:])
        return f" (from [{table}] in {config})" if config else f" (from the [{table}] table)"
    return ""


def _traceback_if_debug(ctx: click.Context) -> None:
    """With --debug, the traceback on stderr before the one-line error; the exit code stays the same."""
    if _debug(ctx):
        import traceback

        traceback.print_exc(file=sys.stderr)


def _debug(ctx: click.Context) -> bool:
    settings = ctx.find_object(Settings)
    return bool(settings and settings.debug)


def configure_logging(verbosity: int) -> None:
    """-q → errors only, default → warnings, -v → info, -vv → debug; always on stderr."""
    level = {-1: logging.ERROR, 0: logging.WARNING, 1: logging.INFO}.get(verbosity, logging.DEBUG)
    if verbosity < -1:
        level = logging.CRITICAL
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("ici: %(levelname)s: %(message)s"))
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


@click.group(cls=IciGroup, commands_table=COMMANDS, context_settings={"auto_envvar_prefix": "ICI",
                                                                      "help_option_names": ["-h", "--help"]})
@click.version_option(__version__, "--version", prog_name="ici")
@click.option("-v", "--verbose", count=True, help="More log output on stderr (-vv for debug).")
@click.option("-q", "--quiet", count=True, help="Less log output; no progress bars.")
@click.option("--json", "json_output", is_flag=True, help="Print one machine-readable JSON summary on stdout.")
@click.option("--config", type=click.Path(dir_okay=False), callback=_load_config, is_eager=True,
              expose_value=True, help="TOML file with one table of option defaults per subcommand.")
@click.option("--debug", is_flag=True, help="Show the traceback above the one-line error (same exit code).")
@click.option("--recompute", is_flag=True,
              help="Compute outputs again even when they are up to date (same inputs and parameters) and replace them.")
@click.pass_context
def cli(ctx: click.Context, verbose: int, quiet: int, json_output: bool, config: str | None, debug: bool,
        recompute: bool) -> None:
    """Calibrated 3-D measurements from inspection cameras.

    Steps chain through folders on disk: simulate → calibrate → rectify → match → fuse →
    export-pointcloud, plus vacancy. Option precedence: command line > ICI_* environment variables
    (ICI_<COMMAND>_<OPTION>, e.g. ICI_SIMULATE_ICI_SEED) > --config file > built-in default.

    Exit codes: 0 success, 1 processing failure, 2 usage or input error, 3 no input matched,
    4 partial failure of a batch.
    """
    ctx.obj = Settings(json=json_output, debug=debug, verbosity=verbose - quiet,
                       config=Path(config) if config else None, recompute=recompute)
    configure_logging(verbose - quiet)
    from ici_cli import progress

    progress.enable(verbose - quiet >= 0 and not json_output)


def main() -> None:
    """Console-script entry point."""
    from ici_cli.threads import keep_freed_memory

    _stop_on_signals()
    keep_freed_memory()  # 10-15 % of a long capture's match and export on this kind of machine
    cli.main(prog_name="ici")


if __name__ == "__main__":
    main()
