"""``ici completion SHELL``: print the completion script (``eval "$(ici completion bash)"``)."""

from __future__ import annotations

import click


@click.command()
@click.argument("shell", type=click.Choice(["bash", "zsh", "fish"]))
def completion(shell: str) -> None:
    """Print the shell completion script for SHELL.

    Add to your shell's start-up file, e.g. for bash: eval "$(ici completion bash)".

    \b
    Examples:
      eval "$(ici completion bash)"
    """
    from click.shell_completion import get_completion_class

    from ici_cli.cli.main import cli

    completion_class = get_completion_class(shell)
    click.echo(completion_class(cli, {}, "ici", "_ICI_COMPLETE").source())
