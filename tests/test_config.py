"""Experiment configs: loading, dotted overrides, the JSON record and its comparison, derived fields."""

import dataclasses

import pytest

from dreamnav_jax import config as config_lib
from dreamnav_jax.cli import build_parser
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.errors import UserError
from dreamnav_jax.models.vit import ViTConfig


def demo():
    return config_lib.load_experiment("experiments/synth_demo.py")


def test_experiment_files_load(tmp_path):
    config = config_lib.load_experiment("experiments/synth_demo.py", steps=5)
    assert isinstance(config, TrainConfig) and config.steps == 5 and config.coarse.inputs == "dual_cue"
    (tmp_path / "broken.py").write_text("def get_config(:\n")
    with pytest.raises(UserError, match="broken.py failed to load"):
        config_lib.load_experiment(tmp_path / "broken.py")
    with pytest.raises(UserError, match="unknown config field"):
        config_lib.load_experiment("experiments/synth_demo.py", bogus=1)


def test_dotted_overrides_reach_nested_fields_with_their_types():
    config = config_lib.apply_overrides(demo(), [
        "coarse.cues.tau=0.3", "steps=50", "coarse.channel_shuffle=false", "coarse.resnet.widths=(4, 8)",
        "init_from=/weights/vit.npz", "coarse.cues.verify=none", "learning_rate=1", "init_from=None"])
    assert config.coarse.cues.tau == 0.3 and config.steps == 50 and config.coarse.channel_shuffle is False
    assert config.coarse.resnet.widths == (4, 8) and config.coarse.cues.verify == "none"
    assert config.learning_rate == 1.0 and isinstance(config.learning_rate, float) and config.init_from is None
    assert demo().coarse.cues.tau == 0.2  # the file's config is untouched


@pytest.mark.parametrize("assignment, message", [
    ("coarse.cues.tua=0.3", r"CueConfig .* has no field 'tua' \(it has .*tau"),
    ("steps=many", "needs a int"),
    ("steps=2.5", "needs a int"),
    ("coarse.cues=3", "a config section"),
    ("coarse.cues.tau.x=1", "not a config section"),
    ("coarse.inputs=depth", r"CoarseConfig.inputs='depth' is not one of"),  # the section's own check runs
    ("steps", "not of the form"),
    ("steps=None", "None is not allowed"),
    ("init_from=5", None),  # an unset "str | None" field takes text: "5" is a file name here, fine
    ("coarse.vit.image_px=abc", r"takes int \| None"),
    ("coarse.resnet.widths=('a', 'b')", "needs a tuple"),
])
def test_bad_overrides_say_what_is_wrong(assignment, message):
    if message is None:
        assert config_lib.apply_overrides(demo(), [assignment]).init_from == "5"
        return
    with pytest.raises(UserError, match=message):
        config_lib.apply_overrides(demo(), [assignment])


def test_unset_fields_take_their_annotated_type():
    config = config_lib.apply_overrides(demo(), ["coarse.vit.image_px=64"])
    assert config.coarse.vit.image_px == 64


def test_records_hold_paths_and_refuse_what_json_cannot():
    from pathlib import Path

    record = config_lib.to_record(dataclasses.replace(demo(), data_root=Path("/data/pairUAV")))
    assert record["data_root"] == "/data/pairUAV"
    with pytest.raises(UserError, match="data_root=<object .* is not allowed: it must be a string"):
        dataclasses.replace(demo(), data_root=object())  # refused when built
    unrecordable = demo()
    object.__setattr__(unrecordable, "data_root", object())  # past the check, as a hand-made record would be
    with pytest.raises(UserError, match="cannot be recorded as JSON"):
        config_lib.to_record(unrecordable)


def test_every_config_command_takes_set():
    from dreamnav_jax.commands import experiment_of

    for command in ("train-coarse", "eval-coarse", "eval-geometric"):
        args = build_parser().parse_args([command, "--config", "experiments/synth_demo.py", "--set",
                                          "coarse.cues.tau=0.35", "--set", "batch_size=4", "--steps", "7"])
        config, _ = experiment_of(args)
        assert (config.coarse.cues.tau, config.batch_size, config.steps) == (0.35, 4, 7)


def test_record_round_trip_and_differences(tmp_path):
    config = demo()
    config_lib.write_record(tmp_path, config)
    record = config_lib.read_record(tmp_path)
    assert record == config_lib.to_record(config) and record["coarse"]["vit"]["__class__"] == "ViTConfig"
    other = config_lib.apply_overrides(config, ["coarse.cues.tau=0.3", "steps=99", "coarse.resnet.widths=(4,)"])
    differ = config_lib.differences(record, config_lib.to_record(other), ignore=("steps",))
    assert differ == ["coarse.cues.tau: 0.2 → 0.3", "coarse.resnet.widths: [32, 64, 128, 256] → [4]"]
    assert config_lib.differences(record, config_lib.to_record(other)) == differ + ["steps: 1600 → 99"]
    assert config_lib.read_record(tmp_path / "none") is None


def test_derived_fields_have_one_source_of_truth():
    vit = config_lib.derive(ViTConfig(variant="mu"), "CoarseConfig.vit", image_px=128, in_channels=5, outputs=3)
    assert (vit.image_px, vit.in_channels, vit.outputs) == (128, 5, 3)
    same = config_lib.derive(dataclasses.replace(vit), "CoarseConfig.vit", image_px=128)  # agreeing is fine
    assert same.image_px == 128
    with pytest.raises(UserError, match=r"CoarseConfig.vit sets image_px=224, but the stage derives image_px=128"):
        config_lib.derive(ViTConfig(image_px=224), "CoarseConfig.vit", image_px=128, in_channels=5)


def test_a_field_added_later_with_its_default_keeps_old_records():
    config = demo()
    old = config_lib.to_record(config)
    del old["coarse"]["cues"]["verify_hypotheses"]  # a record written before the field existed
    defaults = config_lib.defaults_record(config)
    assert config_lib.differences(old, config_lib.to_record(config), defaults=defaults) == []
    changed = config_lib.apply_overrides(config, ["coarse.cues.verify_hypotheses=64"])
    assert config_lib.differences(old, config_lib.to_record(changed), defaults=defaults) == [
        "coarse.cues.verify_hypotheses: '<absent>' → 64"]


def test_a_command_refuses_another_stage_s_config():
    from dreamnav_jax.commands import experiment_of

    args = build_parser().parse_args(["train-vae", "--config", "experiments/synth_demo.py"])
    with pytest.raises(UserError, match="holds a TrainConfig; dreamnav train-vae needs a VAETrainConfig"):
        experiment_of(args)
    with pytest.raises(UserError, match="holds a WorldTrainConfig; dreamnav refine-eval needs a RefineEvalConfig"):
        experiment_of(build_parser().parse_args(["refine-eval", "--config", "experiments/synth_world_finetune.py"]))
    for command, path in (("train-vae", "experiments/synth_vae.py"), ("train-world", "experiments/synth_world_finetune.py"),
                          ("eval-world", "experiments/pairuav_world_sd15.py"), ("train-vae", "experiments/pairuav_vae_sd15.py"),
                          ("train-world", "experiments/pairuav_world_scratch.py"),
                          ("train-world", "experiments/pairuav_world_scratch_finetune.py"),
                          ("train-vae", "experiments/pairuav_vae_scratch.py"),
                          ("refine-eval", "experiments/pairuav_refine.py"),
                          ("refine-eval", "experiments/pairuav_refine_scratch.py"),
                          ("train-world", "experiments/synth_world_finetune_rgb.py"),
                          ("refine-eval", "experiments/synth_refine.py"), ("refine-eval", "experiments/synth_refine_rgb.py")):
        config, _ = experiment_of(build_parser().parse_args([command, "--config", path]))
        assert config.name == path.split("/")[-1][:-3]


def test_fields_that_must_agree_change_together_and_the_last_assignment_wins():
    from pathlib import Path

    world = config_lib.load_experiment(Path(__file__).parent.parent / "experiments" / "pairuav_world_sd15.py")
    assert len(world.world.unet.block_out_channels) == 4
    # one at a time, either order would fail the UNet's check (one attention flag per level)
    changed = config_lib.apply_overrides(world, ["world.unet.block_out_channels=(64, 128)", "steps=5",
                                                 "world.unet.attention=(False, True)", "steps=7"])
    assert changed.world.unet.block_out_channels == (64, 128) and changed.world.unet.attention == (False, True)
    assert changed.steps == 7 and changed.world.unet.norm_num_groups == world.world.unet.norm_num_groups
    with pytest.raises(UserError, match="attention"):
        config_lib.apply_overrides(world, ["world.unet.block_out_channels=(64, 128)"])
    # the data root given to a file whose get_config takes it moves the paths it derives
    refine = config_lib.load_experiment(Path(__file__).parent.parent / "experiments" / "synth_refine.py",
                                        data_root="/elsewhere/data")
    assert refine.coarse_workdir == "/elsewhere/synth_demo" and refine.world.data_root == "/elsewhere/data"


def test_a_section_added_since_a_run_was_recorded_counts_as_its_defaults():
    from dreamnav_jax.sharding import ParallelConfig

    config = demo()
    old = config_lib.to_record(config)
    del old["parallel"], old["compute_dtype"]  # a run recorded before these fields existed
    new, defaults = config_lib.to_record(config), config_lib.defaults_record(config)
    assert config_lib.differences(old, new, defaults=defaults) == []
    changed = config_lib.to_record(dataclasses.replace(config, parallel=ParallelConfig(model_axis=2)))
    assert config_lib.differences(old, changed, defaults=defaults) == [
        "parallel: '<absent>' → {'__class__': 'ParallelConfig', 'data_axis': 0, 'model_axis': 2, "
        "'min_shard_size': 65536}"]


def test_a_recorded_config_is_built_again_as_its_classes():
    import dataclasses

    from dreamnav_jax import config as config_lib
    from dreamnav_jax.errors import UserError
    from dreamnav_jax.refine.autoencoder import VAETrainConfig
    from dreamnav_jax.refine.train import PretrainedWeights, WorldTrainConfig

    vae = VAETrainConfig(name="v", data_root="d", init_from="sd.safetensors")
    vae = dataclasses.replace(vae, vae=dataclasses.replace(vae.vae, scaling_factor=0.18215))
    config = WorldTrainConfig(name="w", data_root="d", vae=vae, vae_workdir="v",
                              pretrained=PretrainedWeights(unet="u.safetensors", allow=(r".*to_k",)),
                              timestep_sampling="high_noise")
    record = config_lib.to_record(config)
    rebuilt = config_lib.from_record(record, WorldTrainConfig)
    assert rebuilt == config and hash(rebuilt) == hash(config)  # tuples again: hashable, as compiled-function keys
    old = {k: v for k, v in record.items() if k != "timestep_sampling"}  # recorded before the field existed
    assert config_lib.from_record(old, WorldTrainConfig).timestep_sampling == "uniform"
    with pytest.raises(UserError, match="is a WorldTrainConfig, not a VAETrainConfig"):
        config_lib.from_record(record, VAETrainConfig)
    with pytest.raises(UserError, match=r"has no field\(s\) \['colour'\]"):
        config_lib.from_record({**record, "colour": 1}, WorldTrainConfig)


def test_every_experiment_file_round_trips_through_its_record(tmp_path):
    """config.json → the same config, sections typed Any included (RGBLossConfig.predictor); a record of another
    class is never overwritten."""
    from pathlib import Path

    from dreamnav_jax.errors import UserError

    files = sorted((Path(__file__).resolve().parent.parent / "experiments").glob("*.py"))
    assert any("rgb" in f.name and "world" in f.name for f in files)
    for path in files:
        config = config_lib.load_experiment(path)
        assert config_lib.from_record(config_lib.to_record(config), type(config)) == config, path.name
    broken = {k: v for k, v in config_lib.to_record(config).items() if k != "name"}
    with pytest.raises(UserError, match="cannot be built"):
        config_lib.from_record(broken, type(config))
    config_lib.write_record(tmp_path, config)
    with pytest.raises(UserError, match=f"records a {type(config).__name__} .*its own --workdir"):
        config_lib.write_record(tmp_path, TrainConfig(name="x", data_root="d"))
