"""sample_data/ is what the simulator makes: intact against its manifests and reproducible."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
from ici_cli.io.images import read_image, read_tiff
from ici_cli.io.manifest import sha256_file

SAMPLES = Path(__file__).resolve().parents[1] / "sample_data"
KINDS = ("stereo", "orthogonal", "ici", "parking")


def test_sample_data_passes_inspect():
    result = CliRunner().invoke(cli, ["--json", "inspect", *(str(SAMPLES / k) for k in KINDS)])
    assert result.exit_code == 0, result.output
    folders = json.loads(result.output)["folders"]
    assert [f["manifest"]["changed"] for f in folders] == [[], [], [], []]


def test_sample_data_size_budget():
    total = sum(p.stat().st_size for p in SAMPLES.rglob("*") if p.is_file())
    assert total <= 25 * 1024 * 1024  # sample_data/ at most 25 MB


def _same_but_for_rounding(committed: Path, regenerated: Path) -> str | None:
    """Why two outputs differ by more than float rounding, or None. Bit-identical files are the same; otherwise
    images and maps are compared by value, JSON number by number. The simulator draws the same noise from the same
    seed on every machine, but NumPy and OpenCV pick SIMD kernels by CPU (AVX2 here, AVX-512 elsewhere) whose float
    results differ in the last bits: a grey level rounded at .5 moves by 1 DN, an occlusion test at equality flips
    a mask pixel. A change of substance (another seed, another scene, another lens) moves nearly every pixel."""
    if sha256_file(committed) == sha256_file(regenerated):
        return None
    if committed.suffix == ".json":
        return _json_difference(json.loads(committed.read_text()), json.loads(regenerated.read_text()), "")
    read = read_image if committed.suffix == ".png" else read_tiff
    a, b = (read(p) for p in (committed, regenerated))
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"{a.dtype} {a.shape} against {b.dtype} {b.shape}"
    integer = np.issubdtype(a.dtype, np.integer)
    a, b = a.astype(np.float64), b.astype(np.float64)
    if integer:  # grey levels and masks
        differ = np.mean(a != b)
        is_mask = np.isin(a, (0, 255)).all()
        if differ > (0.002 if is_mask else 0.0005) or (not is_mask and np.abs(a - b).max() > 1):
            return f"{100 * differ:.3f} % of pixels differ, by up to {np.abs(a - b).max():.0f} DN"
        return None
    both = np.isfinite(a) & np.isfinite(b)
    if not np.array_equal(np.isfinite(a), np.isfinite(b)):
        return "the invalid pixels differ"
    error = np.abs(a[both] - b[both]).max(initial=0.0)
    scale = np.abs(a[both]).max(initial=1.0)
    return None if error <= 1e-5 * scale else f"values differ by up to {error:.3g} (largest value {scale:.3g})"


def _json_difference(a, b, where: str) -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        if a.keys() != b.keys():
            return f"{where or 'top level'}: keys {sorted(a)} against {sorted(b)}"
        return next((d for k in a if (d := _json_difference(a[k], b[k], f"{where}.{k}"))), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} items against {len(b)}"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := _json_difference(x, y, f"{where}[{i}]"))), None)
    if isinstance(a, float) and isinstance(b, (int, float)) and not isinstance(b, bool):
        return None if abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1.0) else f"{where}: {a!r} against {b!r}"
    return None if a == b else f"{where}: {a!r} against {b!r}"


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_sample_data_is_reproducible(tmp_path, kind):
    # the simulator is deterministic: regenerating with the recorded parameters gives the same data, to within
    # the float rounding that differs between CPUs (see _same_but_for_rounding)
    manifest = json.loads((SAMPLES / kind / "manifest.json").read_text())
    params = {k: v for k, v in manifest["parameters"].items() if k != "kind"}
    args = []
    for key, value in params.items():
        args += [f"--{key.replace('_', '-')}", ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    result = CliRunner().invoke(cli, ["simulate", kind, str(tmp_path / kind), *args])
    assert result.exit_code == 0, result.output
    differences = {relative: why for relative in manifest["outputs"]
                   if (why := _same_but_for_rounding(SAMPLES / kind / relative, tmp_path / kind / relative))}
    assert not differences, differences


def test_rounding_comparison_still_sees_a_change_of_substance(tmp_path):
    # the tolerant comparison must not hide a real change: grey levels noisier by 1 DN almost everywhere (another
    # seed's noise), a map off by 0.1 % (another focal length), a JSON number off in the 7th digit all count
    from ici_cli.io.images import write_image, write_tiff

    rng = np.random.default_rng(1)
    grey = rng.integers(0, 255, (64, 80), dtype=np.uint8)
    write_image(tmp_path / "a.png", grey)
    rounded = grey.copy()
    rounded[3, 4] += 1  # one pixel rounded the other way
    write_image(tmp_path / "b.png", rounded)
    assert _same_but_for_rounding(tmp_path / "a.png", tmp_path / "b.png") is None
    write_image(tmp_path / "c.png", (grey.astype(np.int16) + rng.integers(-1, 2, grey.shape)).clip(0, 255)
                .astype(np.uint8))
    assert _same_but_for_rounding(tmp_path / "a.png", tmp_path / "c.png") is not None

    depth = rng.uniform(200, 300, (32, 40)).astype(np.float32)
    write_tiff(tmp_path / "a.tif", depth)
    write_tiff(tmp_path / "b.tif", np.nextafter(depth, np.float32(np.inf)))
    assert _same_but_for_rounding(tmp_path / "a.tif", tmp_path / "b.tif") is None
    write_tiff(tmp_path / "c.tif", depth * np.float32(1.001))
    assert _same_but_for_rounding(tmp_path / "a.tif", tmp_path / "c.tif") is not None

    (tmp_path / "a.json").write_text(json.dumps({"b0_mm": -114.50161560748211, "coins": [1.93, 1.67]}))
    (tmp_path / "b.json").write_text(json.dumps({"b0_mm": -114.50161560748212, "coins": [1.93, 1.67]}))
    (tmp_path / "c.json").write_text(json.dumps({"b0_mm": -114.5016161, "coins": [1.93, 1.67]}))
    assert _same_but_for_rounding(tmp_path / "a.json", tmp_path / "b.json") is None
    assert _same_but_for_rounding(tmp_path / "a.json", tmp_path / "c.json") is not None
