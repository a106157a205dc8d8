import subprocess
import sys

import pytest

from dreamnav_jax.cli import build_parser, main

COMMANDS = ["check-data", "index", "submit", "score", "synth", "train-coarse", "eval-coarse", "eval-geometric", "demo",
            "train-vae", "train-verifier", "train-world", "eval-world", "refine-eval", "fit-fov", "predict"]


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


def test_demo_command_is_wired(monkeypatch):
    import os

    import dreamnav_jax.demo
    monkeypatch.delenv("XLA_FLAGS", raising=False)  # restored after the test (conftest sets level 0 for the suite)
    seen = {}
    monkeypatch.setattr(dreamnav_jax.demo, "run_demo",
                        lambda out, config, progress=True: seen.update(out=out, quick=config.quick))
    assert main(["demo", "--out", "somewhere", "--quiet"]) == 0
    assert str(seen["out"]) == "somewhere" and not seen["quick"]
    assert "XLA_FLAGS" not in os.environ  # the demo compiles at XLA's default level, whose numbers are quoted
    assert main(["demo", "--quick", "--quiet"]) == 0
    assert str(seen["out"]) == "runs/demo-quick" and seen["quick"]  # its own folder: its toy runs stay apart
    # QUICK too: at LLVM's level 0 it compiled 3.2 min less but computed 15.6 min more (benchmarks/demo_phases.py)
    assert "XLA_FLAGS" not in os.environ
    monkeypatch.setattr(dreamnav_jax.demo, "run_demo",
                        lambda out, config, progress=True: seen.update(world=config.world, options=config.world_options))
    assert main(["demo", "--out", "somewhere", "--quiet"]) == 0 and seen["world"] == "harder"  # the default
    assert main(["demo", "--out", "elsewhere", "--world-preset", "protocol", "--world", "height_scale=2",
                 "--quiet"]) == 0
    assert seen["world"] == "protocol" and seen["options"] == ("height_scale=2",)
    seen.clear()
    assert main(["demo", "--out", "elsewhere", "--world", "height_scale=-1", "--quiet"]) == 2 and not seen
