"""Readers and writers. Everything that touches the file system lives here (and in ``ici_cli.cli``)."""
