import subprocess
import sys

import pytest

from dreamnav_jax.cli import build_parser, main

COMMANDS = ["check-data", "index", "submit", "score", "synth", "demo"]


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for command in COMMANDS:
        assert command in out


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_explains_itself(command, capsys):
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    description = build_parser()._subparsers._group_actions[0].choices[command].description
    assert description and description.split()[0] in capsys.readouterr().out


def test_python_dash_m():
    result = subprocess.run([sys.executable, "-m", "dreamnav_jax", "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "check-data" in result.stdout


def test_index_command(full_root, capsys):
    assert main(["index", str(full_root), "--split", "train", "--quiet"]) == 0
    assert "8748 pairs" in capsys.readouterr().out


def test_demo_runs_and_reuses_its_data(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "no problems found" in out and "no motion" in out and (tmp_path / "submission.zip").is_file()
    stamp = (tmp_path / "data/train/0001").stat().st_mtime_ns
    assert main(["demo", "--out", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "data/train/0001").stat().st_mtime_ns == stamp
