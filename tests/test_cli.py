import json
import subprocess
import sys

import pytest

from dreamnav_jax.cli import build_parser, main

COMMANDS = ["check-data", "index", "submit", "score", "synth", "train-coarse", "eval-coarse", "eval-geometric", "demo",
            "train-vae", "train-world", "eval-world", "refine-eval"]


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
    from dreamnav_jax.demo import DemoConfig, run_demo

    config = DemoConfig(train_buildings=3, val_buildings=1, test_buildings=1, size_px=32, train_steps=2,
                        rows=(("(c) Stage I", "synth_demo.py"),))
    result = run_demo(tmp_path, config, progress=False)
    out = capsys.readouterr().out
    assert "no problems found" in out and "(d) geometric" in out and (tmp_path / "submission.zip").is_file()
    assert set(result["test"]) == {"no motion (0, 0)", "random legal label", "(c) Stage I", "(d) geometric, no training",
                                   "(c) Stage I + snap"}
    assert json.loads((tmp_path / "metrics.json").read_text())["test"]["(c) Stage I"]["n"] == 2916
    stamp = (tmp_path / "data/train/0-0001").stat().st_mtime_ns
    run_demo(tmp_path, config, progress=False)  # everything reused: data, caches, the finished checkpoint
    assert (tmp_path / "data/train/0-0001").stat().st_mtime_ns == stamp
    assert "resumed from the checkpoint of step 2" in capsys.readouterr().out


def test_demo_command_is_wired(monkeypatch):
    import dreamnav_jax.demo

    seen = {}
    monkeypatch.setattr(dreamnav_jax.demo, "run_demo", lambda out, progress=True: seen.update(out=out))
    assert main(["demo", "--out", "somewhere", "--quiet"]) == 0
    assert str(seen["out"]) == "somewhere"
