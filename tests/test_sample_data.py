"""sample_data/ is what the simulator makes: intact against its manifests and reproducible."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from ici_cli.cli.main import cli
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


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_sample_data_is_reproducible(tmp_path, kind):
    # the simulator is deterministic: regenerating with the recorded parameters gives the same files
    manifest = json.loads((SAMPLES / kind / "manifest.json").read_text())
    params = {k: v for k, v in manifest["parameters"].items() if k != "kind"}
    args = []
    for key, value in params.items():
        args += [f"--{key.replace('_', '-')}", ",".join(map(str, value)) if isinstance(value, list) else str(value)]
    result = CliRunner().invoke(cli, ["simulate", kind, str(tmp_path / kind), *args])
    assert result.exit_code == 0, result.output
    for relative, entry in manifest["outputs"].items():
        assert sha256_file(tmp_path / kind / relative) == entry["sha256"], relative
