"""`predict`'s default method for a refine run: the one refine-eval chose on held-out training buildings, never the
test table's best, and what happens when that record is missing or damaged."""

import json

import pytest

from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.errors import UserError
from dreamnav_jax.predictor import best_method
from dreamnav_jax.refine.autoencoder import VAETrainConfig
from dreamnav_jax.refine.refine_eval import RefineEvalConfig
from dreamnav_jax.refine.train import WorldTrainConfig


def config(methods=("warp/all", "denoise/top54", "denoise/top54:posterior", "oracle/grid")):
    world = WorldTrainConfig(name="w", data_root="d", vae=VAETrainConfig(name="v", data_root="d"), vae_workdir="v")
    return RefineEvalConfig(name="r", data_root="d", world=world, world_workdir="w",
                            coarse=TrainConfig(name="c", data_root="d"), coarse_workdir="c", methods=methods)


def write_result(run, result):
    run.mkdir(exist_ok=True)
    (run / "refine-test_labelled.json").write_text(json.dumps(result))


def test_the_default_is_the_held_out_choice_not_the_test_tables_best(tmp_path):
    run = tmp_path / "refine"
    table = {"Stage I + warp/all": {"sr_polar": 0.9}, "Stage I + denoise/top54": {"sr_polar": 0.5}}  # the test pairs'
    write_result(run, {"table": table, "choices": {"predict_method": {"value": "denoise/top54", "chosen_on": "heldout"}}})
    assert best_method(config(), run) == "denoise/top54"


def test_a_choice_the_run_cannot_predict_with_falls_back_to_its_first_predictable_method(tmp_path, capsys):
    run = tmp_path / "refine"
    write_result(run, {"choices": {"predict_method": {"value": "oracle/grid"}}})  # the oracle needs the true views
    assert best_method(config(), run) == "warp/all"
    write_result(run, {"choices": {}})  # a run made before the choice was recorded
    assert best_method(config(("oracle/grid", "denoise/top54")), run) == "denoise/top54"
    with pytest.raises(UserError, match="has only oracle methods"):
        best_method(config(("oracle/grid",)), run)


def test_a_missing_record_is_said_and_a_damaged_one_is_an_error(tmp_path, capsys):
    run = tmp_path / "refine"
    run.mkdir()
    assert best_method(config(), run) == "warp/all"
    assert "refine-test_labelled.json does not exist" in capsys.readouterr().err
    (run / "refine-test_labelled.json").write_text('{"choices": ')
    with pytest.raises(UserError, match=r"refine-test_labelled.json: a refine run's result is not JSON \(line 1"):
        best_method(config(), run)
