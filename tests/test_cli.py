"""The command line through click's CliRunner: exit codes, messages, config precedence, manifests."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from ici_cli.cli.main import COMMANDS, cli

SMALL = ["--width", "128", "--height", "96", "--focal-px", "120", "--boards", "0", "--samples", "1"]


def run(*args, env=None):
    return CliRunner().invoke(cli, list(args), env=env)


def test_help_lists_every_subcommand_without_importing_numpy():
    code = ("import sys; from click.testing import CliRunner; from ici_cli.cli.main import cli; "
            "r = CliRunner().invoke(cli, ['--help']); assert r.exit_code == 0, r.output; "
            "print(r.output); assert 'numpy' not in sys.modules and 'cv2' not in sys.modules")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    for name in COMMANDS:
        assert name in result.stdout


def test_version():
    from ici_cli import __version__

    result = run("--version")
    assert result.exit_code == 0 and __version__ in result.output


def test_simulate_writes_manifest_and_skips_unchanged_rerun(tmp_path):
    out = tmp_path / "orth"
    first = run("--json", "simulate", "orthogonal", str(out), *SMALL)
    assert first.exit_code == 0, first.output
    summary = json.loads(first.output)
    assert summary["ok"] and summary["status"] == "done"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["command"] == "simulate orthogonal"
    assert manifest["parameters"]["width"] == 128
    assert manifest["parameter_sources"]["width"] == "command line"
    assert manifest["parameter_sources"]["seed"] == "default"
    assert "calibration.json" in manifest["outputs"] and "render" in manifest["timings_s"]
    assert {"numpy", "python"} <= set(manifest["libraries"])
    second = run("--json", "simulate", "orthogonal", str(out), *SMALL)
    assert second.exit_code == 0 and json.loads(second.output)["status"] == "skipped"


def test_existing_output_is_refused_with_exit_code_2(tmp_path):
    out = tmp_path / "orth"
    assert run("simulate", "orthogonal", str(out), *SMALL).exit_code == 0
    result = run("simulate", "orthogonal", str(out), *SMALL, "--seed", "1")
    assert result.exit_code == 2
    assert "exists; pass --overwrite" in result.output and "Traceback" not in result.output
    assert run("simulate", "orthogonal", str(out), *SMALL, "--seed", "1", "--overwrite").exit_code == 0
    assert json.loads((out / "manifest.json").read_text())["parameters"]["seed"] == 1


def test_config_file_and_environment_precedence(tmp_path):
    config = tmp_path / "ici.toml"
    config.write_text("[simulate.orthogonal]\nseed = 5\nwidth = 112\nnoise = 0.5\n")
    out = tmp_path / "orth"
    env = {"ICI_SIMULATE_ORTHOGONAL_WIDTH": "120"}
    args = ["--config", str(config), "simulate", "orthogonal", str(out), "--height", "96", "--focal-px", "120",
            "--boards", "0", "--samples", "1", "--noise", "2.0"]
    result = run(*args, env=env)
    assert result.exit_code == 0, result.output
    manifest = json.loads((out / "manifest.json").read_text())
    # command line > environment > config file > default
    assert manifest["parameters"]["noise"] == 2.0 and manifest["parameter_sources"]["noise"] == "command line"
    assert manifest["parameters"]["width"] == 120 and manifest["parameter_sources"]["width"] == "environment"
    assert manifest["parameters"]["seed"] == 5 and manifest["parameter_sources"]["seed"] == "config file"
    assert manifest["parameter_sources"]["baseline_mm"] == "default"


def test_config_with_unknown_key_or_table_is_a_usage_error(tmp_path):
    config = tmp_path / "ici.toml"
    config.write_text("[simulate.orthogonal]\nsede = 5\n")
    result = run("--config", str(config), "simulate", "orthogonal", str(tmp_path / "o"), *SMALL)
    assert result.exit_code == 2 and "has no option sede" in result.output
    config.write_text("[simulte]\nseed = 5\n")
    result = run("--config", str(config), "simulate", "orthogonal", str(tmp_path / "o"))
    assert result.exit_code == 2 and "[simulte] is not a table" in result.output
    config.write_text("not = [toml")
    result = run("--config", str(config), "simulate", "orthogonal", str(tmp_path / "o"))
    assert result.exit_code == 2 and "not valid TOML" in result.output


def test_unknown_option_is_a_usage_error():
    result = run("simulate", "stereo", "x", "--baseline", "3")
    assert result.exit_code == 2 and "No such option" in result.output


def test_inspect_reports_and_detects_a_changed_output(tmp_path):
    out = tmp_path / "orth"
    assert run("simulate", "orthogonal", str(out), *SMALL).exit_code == 0
    result = run("--json", "inspect", str(out))
    assert result.exit_code == 0, result.output
    facts = json.loads(result.output)["folders"][0]
    assert facts["manifest"]["changed"] == []
    assert facts["checks"]["horizontal pair"]["median_abs_grey"] < 2.0
    (out / "right.png").write_bytes((out / "bottom.png").read_bytes())
    result = run("inspect", str(out))
    assert result.exit_code == 2
    assert "right.png: differs from its manifest" in result.output


def test_inspect_says_missing_and_takes_a_single_file(tmp_path):
    out = tmp_path / "orth"
    assert run("simulate", "orthogonal", str(out), *SMALL).exit_code == 0
    result = run("inspect", str(out / "right.png"))  # one file: read, and checked against its folder's manifest
    assert result.exit_code == 0, result.output
    (out / "right.png").write_bytes((out / "bottom.png").read_bytes())
    result = run("inspect", str(out / "right.png"))
    assert result.exit_code == 2 and "right.png: differs from its manifest" in result.output
    (out / "bottom.png").unlink()
    result = run("inspect", str(out))
    assert result.exit_code == 2
    assert "bottom.png: missing" in result.output and "bottom.png: differs" not in result.output


def test_inspect_names_an_unreadable_file(tmp_path):
    out = tmp_path / "orth"
    assert run("simulate", "orthogonal", str(out), *SMALL).exit_code == 0
    (out / "reference.png").write_text("not an image")
    result = run("inspect", str(out))
    assert result.exit_code == 2
    assert "reference.png: not a readable image" in result.output


def test_json_error_output(tmp_path):
    bad = tmp_path / "calibration.json"
    bad.write_text('{"format": "ici-calibration", "version": 1, "cameras": {"a": {"K": 1}}}')
    result = run("--json", "inspect", str(tmp_path))
    assert result.exit_code == 2
    document = json.loads(result.stdout.strip().splitlines()[-1])
    assert document["ok"] is False and "cameras.a.K" in document["error"]


@pytest.mark.parametrize("shell", ["bash", "zsh", "fish"])
def test_completion_script(shell):
    result = run("completion", shell)
    assert result.exit_code == 0 and "_ICI_COMPLETE" in result.output


def test_config_key_typo_in_a_top_level_command_is_refused(tmp_path):
    config = tmp_path / "ici.toml"
    config.write_text("[match]\nmax_disparty = 5\n")
    result = run("--config", str(config), "match", "a.png", "b.png", "-o", str(tmp_path / "o"))
    assert result.exit_code == 2 and "[match] has no option max_disparty" in result.output


def test_debug_shows_the_traceback_and_keeps_the_exit_code(tmp_path):
    """--debug adds the traceback; scripts that test the exit code see the same code as without it (2: input)."""
    import subprocess
    import sys

    missing = str(tmp_path / "missing.png")
    plain = subprocess.run([sys.executable, "-m", "ici_cli", "match", missing, missing, "-o", str(tmp_path / "m")],
                           capture_output=True, text=True)
    debug = subprocess.run([sys.executable, "-m", "ici_cli", "--debug", "match", missing, missing, "-o",
                            str(tmp_path / "m")], capture_output=True, text=True)
    assert plain.returncode == debug.returncode == 2
    assert "Traceback" in debug.stderr and "Traceback" not in plain.stderr
    assert "missing.png" in debug.stderr.splitlines()[-1]


def test_measure_and_vacancy_name_what_is_wrong(tmp_path):
    """A PNG given to measure is not a height map (no advice about a --scale it lacks); one image after --pair
    names the missing second image instead of taking -o for it."""
    repo = Path(__file__).resolve().parents[1]
    result = run("measure", str(repo / "sample_data" / "stereo" / "left.png"), "--roi", "a=0,0,10,10")
    assert result.exit_code == 2
    assert "not a height map" in result.output and "--scale" not in result.output
    result = run("vacancy", "--spaces", str(repo / "sample_data" / "parking" / "spaces.json"), "--pair",
                 str(repo / "sample_data" / "parking" / "left.png"), "-o", str(tmp_path / "out"))
    assert result.exit_code == 2
    assert "takes two images" in result.output and "No such command" not in result.output
    assert not (tmp_path / "out").exists()


def test_config_and_environment_errors_are_one_line_that_names_the_source(tmp_path, monkeypatch):
    repo = Path(__file__).resolve().parents[1]
    pair = [str(repo / "sample_data" / "stereo" / "left.png"), str(repo / "sample_data" / "stereo" / "right.png")]
    result = run("--json", "--config", str(tmp_path / "none.toml"), "match", *pair, "-o", str(tmp_path / "m"))
    assert result.exit_code == 2 and "Usage:" not in result.output
    assert json.loads(result.stdout)["error"].endswith("none.toml: no such file")
    bad = tmp_path / "bad.toml"
    bad.write_text('[match]\np1 = "x"\n')
    result = run("--config", str(bad), "match", *pair, "-o", str(tmp_path / "m"))
    assert result.exit_code == 2 and f"[match] in {bad}" in result.output
    monkeypatch.setenv("ICI_MATCH_P1", "abc")
    result = run("match", *pair, "-o", str(tmp_path / "m"))
    assert result.exit_code == 2 and "environment variable ICI_MATCH_P1" in result.output
    assert len(result.output.strip().splitlines()) == 1


def test_verbose_logs_each_stage_with_its_time(tmp_path):
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    rectified = repo / "sample_data" / "stereo" / "ground_truth" / "rectified"
    result = subprocess.run([sys.executable, "-m", "ici_cli", "-v", "match", str(rectified / "left.png"),
                             str(rectified / "right.png"), "--max-disparity", "79", "-o", str(tmp_path / "m")],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert all(f"match: {stage} took" in result.stderr for stage in ("read", "match", "write"))
    quiet = subprocess.run([sys.executable, "-m", "ici_cli", "match", str(rectified / "left.png"),
                            str(rectified / "right.png"), "--max-disparity", "79", "-o", str(tmp_path / "q")],
                           capture_output=True, text=True)
    assert "took" not in quiet.stderr  # INFO only with -v
    assert "parameters:" not in result.stderr  # the parameters are DEBUG: -vv
    debug = subprocess.run([sys.executable, "-m", "ici_cli", "-vv", "match", str(rectified / "left.png"),
                            str(rectified / "right.png"), "--max-disparity", "79", "-o", str(tmp_path / "d")],
                           capture_output=True, text=True)
    assert "match parameters:" in debug.stderr and "max_disparity=79" in debug.stderr


def test_every_command_explains_every_option_and_shows_an_example():
    """A new user's first hour: `ici CMD --help` names what each option does and shows one command line."""
    import click

    from ici_cli.cli.main import cli as root

    context = click.Context(root)
    found = []

    def walk(command, path):
        if isinstance(command, click.Group):
            for name in command.list_commands(context):
                walk(command.get_command(context, name), [*path, name])
            return
        found.append(" ".join(path))
        undocumented = [p.opts[0] for p in command.params if isinstance(p, click.Option) and not p.help]
        assert not undocumented, (path, undocumented)
        assert "Example" in (command.help or ""), path
        assert "``" not in (command.help or ""), path  # reST literals read badly on a terminal

    walk(root, ["ici"])
    assert len(found) >= 18
