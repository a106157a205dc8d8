"""The main job's code path (`make demo QUICK=1`), at an even smaller scale: every phase runs, and the table, the
closed-loop numbers, the submission and the report with every figure come out."""

import dataclasses
import json

import numpy as np
import pytest

from dreamnav_jax import demo, demo_rows
from dreamnav_jax.pairuav import dataset, geometry, metrics, predictions, submit
from dreamnav_jax.refine.posterior import LIKELIHOOD_WEIGHTS

from oracles import assert_drawn_figure


def tiny_config() -> demo.DemoConfig:
    quick = demo.DemoConfig.quick_config()
    steps = lambda n: (f"steps={n}", f"eval_every={n}", f"checkpoint_every={n}", "warmup_steps=1", "log_every=1")  # noqa: E731
    return dataclasses.replace(
        quick, rows=(demo_rows.ROWS[0], demo_rows.ROWS[2]),  # one RGB row and Stage I: each row is one more compilation
        train_buildings=2, val_buildings=1, test_buildings=1, size_px=64, scene_extent_m=128,
        # the test split in 92 batches; its 64 px views hold 8 to 65 SIFT keypoints (64 drops at most a view's
        # weakest), and matching 512 padded slots cost 12x matching 64 (0.42 against 0.035 s a batch of 32)
        coarse_overrides=(*steps(3), "batch_size=32", "val_pairs=32", "coarse.image_px=64", "features.max_keypoints=64"),
        vae_overrides=(*quick.vae_overrides, *steps(3), "batch_size=4"),  # later assignments win
        pretrain_overrides=steps(3), finetune_overrides=steps(2), geometry_overrides=steps(2),
        verifier_overrides=(*quick.verifier_overrides, *steps(2), "train_pairs=8", "val_pairs=4"),
        # eval-world compiles DDIM once per world model: the test gives it the geometry-aware one, on one split
        fidelity_models=("geometry",), fidelity_splits=("test_labelled",), fidelity_pairs=2, fidelity_loss_pairs=4,
        # every refine row and the default's choices (QUICK runs one row of each kind and chooses no setting)
        refine_rows=None, choose_settings=demo.DemoConfig().choose_settings,
        # 8 held-out pairs to choose on, not 48: each choice scores them with every row (refine took 3.5 min at 48)
        refine_overrides=("pairs=4", "val_pairs=8", "ddim_steps=2", "denoise_draws=2", "bootstrap=50", "pictures=1",
                          "batch_pairs=4", "lattice_k=4"),
        # the servo's batch is refine's, so that its Stage II policies reuse refine's compiled functions
        servo_overrides=("episodes=2", "max_steps=2", "ddim_steps=2", "denoise_draws=2", "batch=4", "trajectories=2"))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    config = tiny_config()
    return out, config, demo.run_demo(out, config, progress=False)


def test_every_phase_runs_and_is_timed(finished):
    _, _, result = finished
    assert set(result["phase_seconds"]) == set(demo.PHASES)
    assert all(s >= 0 for s in result["phase_seconds"].values()) and result["quick"]
    # each phase's compiling is part of its time in each process, and training compiles its step (from the cache
    # or not); refine and servo run a job in a second process beside the first, whose compiling is added
    compiling = result["phase_compiling"]
    assert set(compiling) == set(demo.PHASES)
    processes = {"refine": 2, "servo": 2}
    assert all(0 <= c["seconds"] <= processes.get(name, 1) * result["phase_seconds"][name]
               and 0 <= c["cache_hits"] <= c["compiles"] for name, c in compiling.items())
    assert compiling["Stage I training"]["compiles"] > 0 and compiling["Stage I training"]["seconds"] > 0


def test_the_camera_is_fitted_and_recorded_beside_the_renderers(finished):
    out, config, _ = finished
    recorded = json.loads((out / "metrics.json").read_text())
    fit, world = recorded["camera_fit"], recorded["scene_options"]
    assert {"hfov_deg", "distance_model", "true_hfov_deg", "true_distance_model", "pitch_fit_deg"} <= set(fit)
    # the harder world's 54 deg camera, never told to the fit, from 64 px views of two small buildings: about 2,000
    # SIFT matches of little precision, so the fit is coarse here (50.8 deg measured; within 0.1 deg at the demo's
    # 256 px, and within 1.1 deg at 96 px on two larger buildings: test_synth; the fit's arithmetic: test_fov)
    assert fit["true_hfov_deg"] == 54.0 and abs(fit["hfov_deg"] - 54.0) < 5.0, fit["hfov_deg"]
    assert fit["matches"] >= 32 and "not identifiable" in fit["distance_model"] and world["world"] == config.world


def test_the_table_holds_every_row_in_the_papers_order(finished):
    out, config, result = finished
    names = list(result["subset"])
    assert names[:len(config.rows) + 1] == [name for name, _ in config.rows] + [demo_rows.STAGE_II_ROW]
    expected = {"no motion (0, 0)", "(d) geometric, no training", "(c) + snap", demo_rows.LATTICE_ROW,
                demo_rows.LATTICE_ARGMAX_ROW, *(n for _, n, _ in demo_rows.REFINE_ROWS)}
    assert expected <= set(names)
    assert all(row["n"] == 4 for row in result["subset"].values())
    assert all(0 <= row["sr_polar"] <= 1 for row in result["subset"].values())
    assert {"(a) RGB ResNet, plain angle + snap", "(d) geometric, no training", demo_rows.LATTICE_ROW,
            demo_rows.LATTICE_ARGMAX_ROW} <= set(result["test"])
    # the argmax row is what its stored predictions score against the answer key
    argmax = result["test"][demo_rows.LATTICE_ARGMAX_ROW]
    test = dataset.load_index(out / "data", "test", progress=False)
    gt, source_frame = dataset.load_labels(test)
    (stored,) = out.glob("*/predictions-test-lattice.npz")
    heading_deg, range_m = predictions.align(predictions.load_predictions(stored), test)
    rescored = metrics.summarize(np.stack([heading_deg, range_m], 1), gt, source_frame)
    assert argmax["sr_polar"] == pytest.approx(rescored["sr_polar"]) and argmax["n"] == len(test)
    hits = geometry.label_index(heading_deg, range_m) == geometry.label_index(gt[:, 0], gt[:, 1])
    assert argmax["lattice_top1"] == pytest.approx(float(np.mean(hits)))
    # the posterior row ran at the weight chosen on held-out pairs, and says the figures it was chosen by
    posterior = result["refine_posterior"]["table"]["Stage I + denoise/top54:posterior"]
    choice = result["refine_posterior"]["choices"]["likelihood_weight denoise/top54:posterior"]
    assert posterior["candidates"] == 54 and posterior["likelihood_weight"] == choice["value"] in LIKELIHOOD_WEIGHTS
    assert choice["figures"]["sr_polar"] == posterior["val_sr_polar"]
    saved = json.loads((out / "metrics.json").read_text())
    assert list(saved["subset"]) == names


def test_every_choice_is_recorded_with_the_held_out_figures_it_was_chosen_by(finished):
    from dreamnav_jax.refine.fidelity import HELDOUT
    from dreamnav_jax.servo import parse_policy

    out, config, result = finished
    choices = json.loads((out / "metrics.json").read_text())["choices"]
    chosen = [field for field, _ in config.choose_settings]
    assert chosen == ["denoise_space", "denoise_t_range"]  # the default's (FULL=1 chooses the direction too)
    expected = {*(f"refine_posterior {field}" for field in chosen), "refine_posterior predict_method",
                "refine_posterior K denoise/top<K>", "refine_posterior K warp/top<K>",
                "refine_posterior likelihood_weight denoise/top54:posterior", "refine predict_method", "servo_policy",
                "refine_posterior combine_weight denoise+warp-gain/mix54",
                "refine_posterior combine_weight denoise+warp-gain/mix54:posterior"}
    assert expected <= set(choices)
    for name, choice in choices.items():
        assert choice["chosen_on"] == HELDOUT and choice["figures"], name
    assert choices["refine_posterior denoise_space"]["value"] in ("eps", "x0")
    assert set(choices["refine_posterior denoise_space"]["figures"]) == {'"eps"', '"x0"'}
    assert set(choices["refine_posterior denoise_t_range"]["figures"]) == {"[0.0, 1.0]", "[0.1, 0.7]"}
    assert choices["refine_posterior K warp/top<K>"]["value"] in (27, 54)
    # each choice is the best of its figures: the most held-out successes
    for name in ("refine_posterior predict_method", "servo_policy"):
        figures = choices[name]["figures"]
        best = max(v["sr_polar"] for v in figures.values())
        value = choices[name]["value"].removeprefix("stage1+")
        assert figures[value]["sr_polar"] == best
    parse_policy(choices["servo_policy"]["value"])  # one the loop runs
    # and servo ran with it, at the settings refine-eval chose
    servo = result["servo_posterior"]
    assert choices["servo_policy"]["value"] in servo["table"]
    recorded = json.loads((out / "synth_servo_posterior" / "config.json").read_text())
    for field in chosen:
        assert recorded[field] == choices[f"refine_posterior {field}"]["value"], field
    assert recorded["bidirectional"] is False  # not chosen: the scorer's default


def test_the_fidelity_test_is_recorded(finished):
    out, _, result = finished
    saved = json.loads((out / "metrics.json").read_text())
    figures = saved["world"]["synth_world_warp"]["splits"]["test_labelled"]
    assert figures["pairs"] == 2 and figures["self_pairs"] == 0
    for reference in ("model", "copy", "warp", "vae"):
        assert np.isfinite(figures["psnr_db"][reference]["mean"]) and np.isfinite(figures["ssim"][reference]["mean"])
    assert 0 <= figures["pose_sensitivity"]["model"]["mean"] <= 1
    assert "## The world models' fidelity" in (out / "report.md").read_text()


def test_servo_and_the_submission(finished):
    out, _, result = finished
    table = result["servo"]["table"]
    assert list(table) == ["geometric", "stage1", "stage1+imagine/grid", "stage1+denoise/grid"]
    posterior = result["servo_posterior"]["table"]
    assert list(posterior) == ["stage1", result["choices"]["servo_policy"]["value"]]
    # each row is its episodes' record: success is the last step's error within the radius, the steps are counted
    servo_files = sorted(out.glob("*/servo-test_labelled.json"))
    assert len(servo_files) == 2  # the paper's policies and the posterior's
    for result_file in servo_files:
        servoed = json.loads(result_file.read_text())
        for policy, row in servoed["table"].items():
            error_m, steps = np.asarray(servoed["runs"][policy]["error_m"]), servoed["runs"][policy]["steps"]
            assert error_m.shape == (servoed["max_steps"] + 1, servoed["episodes"])
            assert row["closed_loop_success"] == pytest.approx(np.mean(error_m[-1] < servoed["success_radius_m"]))
            assert row["final_error_m"] == pytest.approx(np.mean(error_m[-1]))
            assert row["one_step_error_m"] == pytest.approx(np.mean(error_m[1]))
            assert row["mean_steps"] == pytest.approx(np.mean(steps))
            assert np.mean(error_m[0]) == pytest.approx(servoed["start_error_m"])  # every policy starts where the rest do
    n = result["test"]["no motion (0, 0)"]["n"]
    heading, range_m, _ = submit.read_submission(out / "submission.zip", expected_lines=n)
    assert np.all(np.isfinite(heading)) and np.all(np.abs(range_m) <= 132)


def test_the_report_links_every_figure_and_says_it_is_a_toy(finished):
    out, _, _ = finished
    report = (out / "report.md").read_text()
    assert "QUICK run" in report and "## Closed-loop servoing" in report and demo_rows.STAGE_II_ROW in report
    assert "The posterior rows' own refine-eval" in report and "the refine policy chosen on held-out" in report
    assert "## Choices made on held-out training buildings" in report
    for figure in ("curves", "errors", "imagination", "overhead", "servo", "world", "reliability"):
        assert f"(fig-{figure}.png)" in report
        assert (out / f"fig-{figure}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_job_beside_returns_its_value_shows_its_output_and_raises_its_errors(tmp_path, capsys):
    """`demo.Beside`: the value comes back from the second process, its prints are shown here once it is done, a
    UserError keeps its message and kind, anything else names the log and carries the second process's traceback."""
    import functools

    from dreamnav_jax.errors import UserError
    from dreamnav_jax.fileio import read_json

    jobs = {"value": demo.Beside(divmod, (7, 2), tmp_path / "value.log", "a division"),
            "printed": demo.Beside(print, ("printed in the second process",), tmp_path / "printed.log", "a print"),
            "user": demo.Beside(functools.partial(read_json, what="a record"), (tmp_path / "missing.json",),
                                tmp_path / "user.log", "a read"),
            "crash": demo.Beside(int, ("not a number",), tmp_path / "crash.log", "a parse")}
    value, spent = jobs["value"].result()
    assert value == (3, 1) and set(spent) == {"seconds", "compiles", "cache_hits"}
    capsys.readouterr()
    assert jobs["printed"].result()[0] is None
    assert capsys.readouterr().out == "printed in the second process\n"
    assert (tmp_path / "printed.log").read_text() == "printed in the second process\n"
    with pytest.raises(UserError, match="missing.json: a record cannot be read"):
        jobs["user"].result()
    with pytest.raises(RuntimeError, match="a parse, in a second process") as crash:
        jobs["crash"].result()
    assert "crash.log" in str(crash.value) and "ValueError: invalid literal" in str(crash.value)
    for job in jobs.values():
        job.stop()  # each has ended: stop only joins


def test_a_run_that_logged_its_loss_once_draws_a_point_in_the_curves_figure(tmp_path):
    """QUICK's 10-step finetune and 20-step verifier log their training loss once: one point, which a line alone
    leaves invisible (its panel was empty)."""
    from dreamnav_jax.report import plot_training_curves
    from dreamnav_jax.run_log import append_log

    for name, steps in (("once", (10,)), ("often", (10, 20, 30))):
        (tmp_path / name).mkdir()
        for step in steps:
            append_log(tmp_path / name / "log.jsonl", {"kind": "train", "step": step, "loss": 1.0 / step})
    plot_training_curves([("once", tmp_path / "once", "loss", "val_loss")], tmp_path / "once.png")
    plot_training_curves([("often", tmp_path / "often", "loss", "val_loss")], tmp_path / "often.png")
    for name in ("once", "often"):  # the upper panel (the training loss; no validation was logged)
        pixels = assert_drawn_figure(tmp_path / f"{name}.png", min_coloured_px=20)
        upper = pixels[: pixels.shape[0] // 2]
        chroma = upper.max(axis=2).astype(int) - upper.min(axis=2)
        assert np.sum(chroma > 40) >= 20, name


def test_the_expected_total_overlaps_the_two_lanes_and_the_report_prints_it(finished):
    """The two lanes beside each other count once, the longer of them; one process after another, both."""
    out, config, _ = finished
    expected = {name: 10 * (i + 1) for i, name in enumerate(demo.PHASES)}  # 10, 20, ... 120 s
    lanes = dataclasses.replace(config, expected_s=tuple(expected.items()))
    rest = 10 + 20 + 100 + 110 + 120  # data, check-data, refine, servo, submission and report
    assert demo.expected_total_s(lanes) == rest + max(30 + 40, 50 + 60 + 70 + 80 + 90)
    assert demo.expected_total_s(dataclasses.replace(lanes, side_by_side=False)) == rest + sum(range(30, 100, 10))
    assert json.loads((out / "metrics.json").read_text())["expected_seconds"] == demo.expected_total_s(config)
    total = next(line for line in (out / "report.md").read_text().splitlines() if line.startswith("| **total**"))
    assert total.rstrip(" |").endswith(f"{demo.expected_total_s(config):.0f}")


def test_quick_runs_one_refine_row_of_each_kind_and_a_name_not_a_row_is_refused(tmp_path):
    """`refine_rows` picks the rows of `REFINE_ROWS` each refine-eval runs, by name; None (the default demo's) runs
    every one."""
    from dreamnav_jax.errors import UserError

    def methods(config):
        exps = demo.experiments(config, tmp_path / "data")
        return {k: exps[k].methods for k in ("refine", "refine_geometry", "refine_posterior")}

    quick = methods(demo.DemoConfig.quick_config())
    assert quick == {"refine": ("imagine/grid", "denoise/hybrid"),
                     "refine_geometry": ("denoise/hybrid", "warp-gain/all", "oracle/grid"),
                     "refine_posterior": ("denoise/mix54:posterior", "verify/mix54:posterior",
                                          "denoise+warp-gain/mix54:posterior")}
    every = methods(demo.DemoConfig())
    assert sum(map(len, every.values())) == len(demo_rows.REFINE_ROWS)
    assert every["refine_posterior"][-1] == "denoise+warp-gain/mix54:posterior"
    with pytest.raises(UserError, match=r"refine_rows: \['no such row'\]"):
        demo.DemoConfig(refine_rows=(demo_rows.STAGE_II_ROW, "no such row"))


def test_a_second_process_compiling_joins_the_phase_that_runs_when_it_ends():
    """`Phases.add` during a phase (refine's and servo's second process): its compiling is counted with this
    process's when the phase ends, not overwritten by it."""
    phases = demo.Phases({})
    phases.start("refine")
    phases.add("refine", compiling={"seconds": 2.5, "compiles": 7, "cache_hits": 1})
    phases.add("refine", compiling={"seconds": 1.0, "compiles": 3, "cache_hits": 0})
    phases.start("servo")
    assert phases.compiling["refine"]["compiles"] >= 10 and phases.compiling["refine"]["seconds"] >= 3.5
    assert phases.compiling["refine"]["cache_hits"] >= 1
    phases.stop()
    phases.add("servo", compiling={"seconds": 1.0, "compiles": 2, "cache_hits": 0})  # a phase that has ended
    assert phases.compiling["servo"]["compiles"] >= 2


def test_a_second_run_reuses_the_data_and_the_finished_runs(finished):
    from dreamnav_jax.coarse.train import train

    out, config, _ = finished
    data = out / "data"
    stamps = {p: p.stat().st_mtime_ns for p in data.glob("*/*") if p.is_dir()}
    demo.make_demo_data(data, config, progress=False)
    assert {p: p.stat().st_mtime_ns for p in data.glob("*/*") if p.is_dir()} == stamps
    stage_i = demo.experiments(config, data)["rows"][demo_rows.STAGE_I]
    log = out / stage_i.name / "log.jsonl"
    before = log.read_text().count('"kind": "train"')
    train(stage_i, out / stage_i.name, progress=False)  # finished: restored, nothing trained again
    assert log.read_text().count('"kind": "train"') == before


def test_the_topk_rows_tool_runs_on_the_demos_posterior_run(finished, tmp_path):
    """`tools/topk_rows.py` on the demo's refine run with the lattice Stage I: its top-K rows' truth-in-set is what the
    head's own rank summary says (two computations), and its posterior weights are ones the rows choose among."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    import topk_rows

    out, config, _ = finished
    run = out / demo.experiments(config, out / "data")["refine_posterior"].name
    topk_rows.main(["--run", str(run), "--out", str(tmp_path), "--pairs", "6", "--batch", "4"])
    result = json.loads((tmp_path / "topk-rows-test_labelled.json").read_text())
    assert result["pairs"] + result["self_pairs"] == 6 and result["self_pairs"] == 0
    for k in topk_rows.KS:
        row = result["table"][f"warp x top {k}"]
        assert row["truth_in_candidates"] == pytest.approx(result["prior_summary"][f"lattice_top{k}"])
        assert result["table"][f"warp x top {k}: posterior"]["likelihood_weight"] in LIKELIHOOD_WEIGHTS
    assert {"Stage I", "Stage I + snap", "lattice head (argmax)", "warp over all 211 labels"} <= set(result["table"])
