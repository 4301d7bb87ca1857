"""Write a simulated :class:`~ici_cli.simulate.Sample` into an output folder."""

from __future__ import annotations

import json

from ici_cli.io.atomic import OutputFolder, atomic_write_text
from ici_cli.io.calibration import write_calibration
from ici_cli.io.capture import write_capture
from ici_cli.io.images import write_image
from ici_cli.io.maps import write_map


def write_sample(out: OutputFolder, sample) -> list[str]:
    """Write every part of ``sample`` under the staged folder ``out``; returns the relative paths."""
    write_calibration(out.path("calibration.json"), sample.calibration)
    for relative, image in sample.images.items():
        write_image(out.path(relative), image)
    for relative, array in sample.maps.items():
        write_map(out.path(relative), array, metadata={"invalid": "NaN"})
    for relative, capture in sample.captures.items():
        write_capture(out.path(relative), capture)
    for relative, document in sample.documents.items():
        atomic_write_text(out.path(relative), json.dumps(document, indent=2, default=_plain) + "\n")
    return out.files()


def _plain(value):
    """JSON for numpy scalars/arrays and tuples inside documents."""
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
