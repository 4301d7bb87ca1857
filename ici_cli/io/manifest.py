"""``manifest.json``: what made an output folder, so that a run can be audited and skipped when unchanged.

Contents: tool version, command line, effective parameters with the source of each (command line,
environment, config file, default), input files with sha256, output files with sha256 and size,
per-stage timings (s), library versions and ``job_hash`` = sha256 over the parameters and the input
hashes. A re-run with the same ``job_hash`` whose outputs are all present is skipped.
"""

from __future__ import annotations

import hashlib
import json
import logging
import platform
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Iterator

from ici_cli import __version__
from ici_cli.io.atomic import atomic_write_text

MANIFEST_NAME = "manifest.json"
_LIBRARIES = ("numpy", "opencv-contrib-python-headless", "tifffile", "imagecodecs", "open3d-cpu", "open3d", "click",
              "tqdm")

log = logging.getLogger(__name__)


def sha256_file(path: Path | str, *, chunk: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while block := handle.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def library_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in _LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions


def _jsonable(value):
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def job_hash(command: str, parameters: dict, input_hashes: dict[str, str]) -> str:
    """Hash of what determines an output: tool major.minor, command, parameters, input contents."""
    major_minor = ".".join(__version__.split(".")[:2])
    document = json.dumps({"tool": major_minor, "command": command, "parameters": _jsonable(parameters),
                           "inputs": sorted(input_hashes.values())}, sort_keys=True)
    return hashlib.sha256(document.encode()).hexdigest()


@dataclass
class Manifest:
    """Collects what goes into ``manifest.json`` while a command runs."""

    command: str
    parameters: dict = field(default_factory=dict)
    parameter_sources: dict = field(default_factory=dict)
    inputs: dict[str, str] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    results: dict = field(default_factory=dict)

    def add_inputs(self, paths) -> None:
        from ici_cli.errors import InputError

        for path in paths:
            path = Path(path)
            try:
                self.inputs[str(path)] = sha256_file(path)
            except FileNotFoundError:
                raise InputError("no such file", path=path) from None
            except IsADirectoryError:
                raise InputError("is a folder, expected a file", path=path) from None
            except PermissionError:
                raise InputError("permission denied", path=path) from None

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time one stage of the command (wall clock, s); each stage is an INFO line (``ici -v``) as it ends."""
        start = time.perf_counter()
        log.debug("%s: %s …", self.command, name)
        try:
            yield
        finally:
            took = time.perf_counter() - start
            self.timings_s[name] = round(self.timings_s.get(name, 0.0) + took, 4)
            log.info("%s: %s took %.2f s", self.command, name, took)

    @property
    def job_hash(self) -> str:
        return job_hash(self.command, self.parameters, self.inputs)

    def document(self, output_root: Path, output_files: list[str]) -> dict:
        outputs = {}
        for relative in output_files:
            if relative == MANIFEST_NAME:
                continue
            path = output_root / relative
            outputs[relative] = {"sha256": sha256_file(path), "bytes": path.stat().st_size}
        return {
            "tool": "ici",
            "version": __version__,
            "command": self.command,
            "command_line": sys.argv,
            "parameters": _jsonable(self.parameters),
            "parameter_sources": self.parameter_sources,
            "inputs": [{"path": p, "sha256": h} for p, h in sorted(self.inputs.items())],
            "outputs": outputs,
            "timings_s": self.timings_s,
            "results": _jsonable(self.results),
            "job_hash": self.job_hash,
            "libraries": library_versions(),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }

    def write(self, staging_root: Path, output_files: list[str]) -> Path:
        text = json.dumps(self.document(staging_root, output_files), indent=2) + "\n"
        return atomic_write_text(staging_root / MANIFEST_NAME, text, overwrite=True)


def read_manifest(folder: Path | str) -> dict | None:
    """The manifest of an output folder, or None where there is none or it is unreadable."""
    path = Path(folder) / MANIFEST_NAME
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def is_up_to_date(folder: Path | str, expected_hash: str) -> bool:
    """True when ``folder`` holds a manifest with this job hash and every output it lists is intact."""
    manifest = read_manifest(folder)
    if not manifest or manifest.get("job_hash") != expected_hash:
        return False
    folder = Path(folder)
    for relative, entry in manifest.get("outputs", {}).items():
        path = folder / relative
        if not path.is_file() or path.stat().st_size != entry.get("bytes"):
            return False
    return True
