"""JSON documents of the project (calibration, spaces, control points, occupancy models): strict reading with
one-line errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ici_cli.errors import InputError


def read_json(path: Path | str, kind: str) -> Any:
    """Parse a JSON file; a missing, unreadable or invalid file (NaN and Infinity included) is an InputError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        raise InputError(f"no such {kind} file", path=path) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {kind} file ({exc})", path=path) from exc

    def reject(name: str) -> None:
        # NaN and Infinity are not JSON; refuse them instead of letting Python's parser accept them
        raise InputError(f"contains {name}, which is neither valid JSON nor a valid {kind} value", path=path)

    try:
        return json.loads(text, parse_constant=reject)
    except json.JSONDecodeError as exc:
        raise InputError(f"not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})", path=path) from exc
