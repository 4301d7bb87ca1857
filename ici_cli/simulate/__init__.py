"""Simulated captures with ground truth: one module per kind, chosen by name from :data:`KINDS`.

Each kind is a function ``params -> Sample``; the sample holds arrays and documents keyed by their
relative path in the output folder, so the core never touches the file system (``ici_cli.io.sample``
writes it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ici_cli.rig import Calibration


@dataclass
class Sample:
    """A simulated dataset. Keys are POSIX paths relative to the output folder.

    ``images``: uint8/uint16 images (PNG); ``maps``: float32 maps (TIFF, NaN = invalid);
    ``captures``: multi-line-scan captures (TIFF + sidecar); ``documents``: JSON documents;
    ``calibration``: the true calibration of the rig (``calibration.json``); ``summary``: a few
    numbers for the command's report.
    """

    kind: str
    calibration: Calibration
    images: dict[str, np.ndarray] = field(default_factory=dict)
    maps: dict[str, np.ndarray] = field(default_factory=dict)
    captures: dict[str, object] = field(default_factory=dict)
    documents: dict[str, dict] = field(default_factory=dict)
    summary: dict = field(default_factory=dict)


#: name -> (parameter dataclass, simulate function); filled by the kind modules' @register
KINDS: dict[str, tuple[type, Callable]] = {}


def register(name: str, parameters: type) -> Callable[[Callable], Callable]:
    """Register ``function(params) -> Sample`` as simulate kind ``name`` with its parameter dataclass."""

    def decorate(function: Callable) -> Callable:
        KINDS[name] = (parameters, function)
        return function

    return decorate


def load_kinds() -> dict[str, tuple[type, Callable]]:
    """Import every kind module (they register themselves) and return the registry."""
    from ici_cli.simulate import ici, orthogonal, parking, stereo  # noqa: F401

    return KINDS


def simulate(kind: str, **parameters) -> Sample:
    """Render the sample of ``kind`` with the given parameters (others at their defaults)."""
    kinds = load_kinds()
    if kind not in kinds:
        raise ValueError(f"unknown simulate kind {kind!r}; known: {', '.join(sorted(kinds))}")
    params_type, function = kinds[kind]
    return function(params_type(**parameters))
