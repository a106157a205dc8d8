"""Stage I end to end on a tiny synthetic split: the loss falls, a resumed run equals an uninterrupted one,
evaluation writes predictions, metrics and a submission."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from dreamnav_jax.checkpoints import checkpoint_manager, restore_latest
from dreamnav_jax.coarse.cues import CueConfig
from dreamnav_jax.coarse.evaluate import evaluate, evaluate_snapped, snap_predictions
from dreamnav_jax.coarse.model import CoarseConfig
from dreamnav_jax.coarse.train import TrainConfig, init_state, load_data, train
from dreamnav_jax.data.features import FeatureConfig
from dreamnav_jax.errors import UserError
from dreamnav_jax.models.resnet import ResNetConfig
from dreamnav_jax.models.vit import ViTConfig
from dreamnav_jax.pairuav import dataset, geometry, predictions
from dreamnav_jax.run_log import last_validation
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

from oracles import assert_drawn_figure, export_big_vision_npz


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_synth")
    world.synth_split(root, buildings=3, split="train", size_px=64, config=SceneConfig(extent_m=128), progress=False)
    world.synth_split(root, buildings=1, split="test", size_px=64, masked=True, seed=1,
                      config=SceneConfig(extent_m=128), progress=False)
    return root


def tiny_config(root, **changes) -> TrainConfig:
    config = TrainConfig(
        name="tiny", data_root=str(root),
        coarse=CoarseConfig(image_px=32, vit=ViTConfig(variant="nano", patch_px=8), cues=CueConfig(sigma_px=3.0)),
        features=FeatureConfig(max_keypoints=64), val_buildings=1, batch_size=8, steps=6, learning_rate=3e-3,
        warmup_steps=2, log_every=1, eval_every=3, checkpoint_every=3, val_pairs=32)
    return dataclasses.replace(config, **changes)


def params_of(config, workdir):
    graphdef, params, optimizer, opt_state = init_state(config)
    state, step = restore_latest(checkpoint_manager(workdir), {"params": params, "opt_state": opt_state})
    return state["params"], state["opt_state"], step


def test_resumed_run_equals_uninterrupted_run(tiny_root, tmp_path):
    config = tiny_config(tiny_root)  # with augmentation, whose draws must resume too
    config = dataclasses.replace(config, coarse=dataclasses.replace(config.coarse, colour_jitter=0.3, channel_shuffle=True))
    train(config, tmp_path / "straight", progress=False)
    train(dataclasses.replace(config, steps=3), tmp_path / "interrupted", progress=False)  # "killed" at step 3
    with open(tmp_path / "interrupted" / "log.jsonl", "a") as log:  # ...after logging a step it never saved
        log.write(json.dumps({"kind": "train", "step": 4, "loss": 9.0}) + "\n")
    train(config, tmp_path / "interrupted", progress=False)
    a, _, step_a = params_of(config, tmp_path / "straight")
    b, _, step_b = params_of(config, tmp_path / "interrupted")
    assert step_a == step_b == 6
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    log = [json.loads(line) for line in (tmp_path / "interrupted" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if r["kind"] == "train"] == [1, 2, 3, 4, 5, 6]
    assert_drawn_figure(tmp_path / "straight" / "curves.png")
    train_records = [r for r in log if r["kind"] == "train"]
    assert all(0 <= r["data_wait_fraction"] <= 1 for r in train_records)


def test_a_run_resumes_only_its_own_config(tiny_root, tmp_path):
    config = tiny_config(tiny_root, steps=3)
    train(config, tmp_path, progress=False)
    train(dataclasses.replace(config, steps=4, eval_every=2), tmp_path, progress=False)  # extending a run is fine
    with pytest.raises(UserError, match=r"another config.*learning_rate: 0\.003 → 0\.01"):
        train(dataclasses.replace(config, steps=5, learning_rate=1e-2), tmp_path, progress=False)
    assert json.loads((tmp_path / "config.json").read_text())["learning_rate"] == 0.003  # the run's record is kept
    (tmp_path / "config.json").unlink()  # checkpoints nobody can say the recipe of are not resumed
    with pytest.raises(UserError, match="no config.json"):
        train(dataclasses.replace(config, steps=5), tmp_path, progress=False)


def test_a_long_run_compiles_its_step_at_xlas_default_level_and_a_short_one_at_level_0(tiny_root, tmp_path,
                                                                                       step_options_asked):
    """A run of `compiles.LONG_RUN_STEPS` steps or more computes more than it compiles: its step takes
    `compiles.COMPUTE_BOUND` whatever the process's level (the suite's level 0); one shorter than
    `compiles.SHORT_RUN_STEPS` compiles more than it computes: `compiles.FAST_COMPILES` whatever the process's (a
    user's command's, XLA's default); a run between the two the process's (the VAE's and the world model's trainers:
    test_world_training; the options reaching XLA: test_parallel)."""
    from dreamnav_jax import compiles

    assert compiles.FAST_COMPILES["xla_backend_optimization_level"] == 0 < compiles.SHORT_RUN_STEPS < compiles.LONG_RUN_STEPS
    for steps, options in ((compiles.SHORT_RUN_STEPS - 1, compiles.FAST_COMPILES), (compiles.SHORT_RUN_STEPS, None),
                           (compiles.LONG_RUN_STEPS - 1, None), (compiles.LONG_RUN_STEPS, compiles.COMPUTE_BOUND)):
        config = tiny_config(tiny_root, steps=steps, eval_every=steps, checkpoint_every=steps)
        assert step_options_asked(lambda: train(config, tmp_path / str(steps), progress=False)) == options


def test_train_step_overfits_one_batch(tiny_root):
    import jax.numpy as jnp

    from dreamnav_jax.coarse import model as coarse
    from dreamnav_jax.coarse.train import load_data
    from dreamnav_jax.data import loader

    config = tiny_config(tiny_root, steps=60, warmup_steps=1)
    data = load_data(config, progress=False)
    graphdef, params, optimizer, opt_state = init_state(config)
    fns = coarse.make_functions(config.coarse, graphdef, optimizer, data.feature_size_px)
    batch = next(loader.train_batches(loader.PairSource(data.train, data.images, data.features), 8, seed=0))
    batch = {k: jnp.asarray(v) for k, v in batch.items() if k != "row"}
    losses = []
    for step in range(60):
        params, opt_state, m = fns.train_step(params, opt_state, batch, jax.random.key(step))
        losses.append(float(m["loss"]))
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.3 * losses[0]


def test_evaluation_writes_everything(tiny_root, tmp_path):
    config = tiny_config(tiny_root, steps=3)
    train(config, tmp_path, progress=False)
    metrics = evaluate(config, tmp_path, "test", progress=False)  # masked, scored with its key
    assert metrics["n"] == 2916 and (tmp_path / "submission-test.zip").is_file()
    assert json.loads((tmp_path / "metrics-test.json").read_text())["mae_heading_deg"] == metrics["mae_heading_deg"]
    assert (tmp_path / "predictions-test.npz").is_file()
    val = evaluate(config, tmp_path, "val", progress=False)
    assert val["n"] == 2916  # the held-out building
    assert evaluate(dataclasses.replace(config, batch_size=16), tmp_path, "val", progress=False)["n"] == 2916
    with pytest.raises(UserError, match=r"evaluating them under this one.*coarse.cues.tau: 0.2 → 0.3"):
        evaluate(dataclasses.replace(config, coarse=dataclasses.replace(config.coarse, cues=CueConfig(
            sigma_px=3.0, tau=0.3))), tmp_path, "val", progress=False)
    snapped = evaluate_snapped(config, tmp_path, "test", progress=False)
    assert snapped["n"] == 2916 and (tmp_path / "submission-test-snapped.zip").is_file()
    with np.load(tmp_path / "predictions-test-snapped.npz") as z, np.load(tmp_path / "predictions-test.npz") as raw:
        np.testing.assert_array_equal(z["keys"], raw["keys"])
        d_step = -2 * z["range_m"]  # every snapped prediction is a legal label
        assert np.isin(d_step, geometry.legal_step_differences()).all()
        np.testing.assert_allclose(z["heading_deg"], geometry.wrap180(4.0 * d_step))
        # ...and the one the run's validation MAEs pick
        validation = last_validation(tmp_path)
        want = geometry.snap_to_lattice(raw["heading_deg"], raw["range_m"], heading_sigma_deg=validation["mae_heading_deg"],
                                        range_sigma_m=validation["mae_range_m"])
        np.testing.assert_array_equal(z["heading_deg"], want[0])
        np.testing.assert_array_equal(z["range_m"], want[1])
        chunked = snap_predictions(np.stack([raw["heading_deg"], raw["range_m"]], 1), validation, chunk_rows=1000)
        np.testing.assert_array_equal(chunked, np.stack([z["heading_deg"], z["range_m"]], 1))
    with pytest.raises(UserError, match="finite and positive"):
        snap_predictions(np.zeros((3, 2)), {"step": 3, "mae_heading_deg": float("nan"), "mae_range_m": 1.0})
    (tmp_path / "log.jsonl").unlink()
    with pytest.raises(UserError, match="log.jsonl does not exist"):
        evaluate_snapped(config, tmp_path, "test", progress=False)


def test_rgb_resnet_ablation_runs(tiny_root, tmp_path):
    config = tiny_config(tiny_root, steps=2, eval_every=2, checkpoint_every=2, coarse=CoarseConfig(
        inputs="rgb_pair", backbone="resnet", angle_loss="plain", image_px=32,
        resnet=ResNetConfig(widths=(8, 16), blocks=(1, 1), groups=4)))
    result = train(config, tmp_path, progress=False)
    assert result["n"] == 32 and np.isfinite(result["mae_heading_deg"])


@pytest.mark.parametrize("angle_loss", ["trig", "plain"])
def test_predict_decodes_the_head_into_a_signed_action(angle_loss):
    """The head's outputs, set by hand, come back from `predict` as the signed heading and range they encode."""
    import jax.numpy as jnp
    from flax import nnx

    from dreamnav_jax.coarse import losses
    from dreamnav_jax.coarse import model as coarse

    config = CoarseConfig(inputs="rgb_pair", backbone="resnet", angle_loss=angle_loss, image_px=16,
                          resnet=ResNetConfig(widths=(4,), blocks=(1,), groups=2))
    graphdef, params = nnx.split(coarse.build_model(config))
    heading_deg, range_m = -60.0, -22.5
    angle = ([np.sin(np.deg2rad(heading_deg)), np.cos(np.deg2rad(heading_deg))] if angle_loss == "trig"
             else [heading_deg / 180.0, 0.0])
    params["head"]["bias"].set_value(jnp.asarray([float(losses.log_range(range_m)), *angle], jnp.float32))
    fns = coarse.make_functions(config, graphdef, optax_sgd())
    images = jnp.zeros((2, 16, 16, 3), jnp.uint8)
    heading, range_out = fns.predict(params, {"src_rgb": images, "tgt_rgb": images})
    np.testing.assert_allclose(np.asarray(heading), heading_deg, atol=1e-3)
    np.testing.assert_allclose(np.asarray(range_out), range_m, atol=1e-3)


def optax_sgd():
    import optax

    return optax.sgd(0.1)


def test_a_backbone_config_may_not_contradict_the_stage():
    from dreamnav_jax.coarse import model as coarse

    with pytest.raises(UserError, match="CoarseConfig.vit sets image_px=224"):
        coarse.build_model(CoarseConfig(image_px=128, vit=ViTConfig(variant="nano", patch_px=16, image_px=224)))


def test_colour_jitter_draws_once_per_pair_and_leaves_the_field_alone():
    from dreamnav_jax.coarse import model as coarse

    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (4, 8, 8, 3)).astype(np.uint8)
    pair = np.stack([image, image], axis=1)  # source == target
    kwargs = dict(strength=0.4, grey_prob=0.5, channel_shuffle=True)
    out = np.asarray(coarse.jitter_colours(jax.random.key(1), pair, **kwargs))
    assert out.shape == pair.shape and out.min() >= 0 and out.max() <= 255
    np.testing.assert_array_equal(out[:, 0], out[:, 1])  # one draw for both images of a pair
    assert not np.allclose(out, pair)  # it does change colours
    np.testing.assert_array_equal(out, np.asarray(coarse.jitter_colours(jax.random.key(1), pair, **kwargs)))
    identity = coarse.jitter_colours(jax.random.key(1), pair, strength=0.0, grey_prob=0.0, channel_shuffle=False)
    np.testing.assert_allclose(np.asarray(identity), pair, atol=1e-4)
    shuffled = np.asarray(coarse.jitter_colours(jax.random.key(2), pair, strength=0.0, grey_prob=0.0, channel_shuffle=True))
    np.testing.assert_allclose(np.sort(shuffled, axis=-1), np.sort(pair, axis=-1), atol=1e-4)  # a permutation
    # augmentation touches the images only: the dual-cue field channels are computed from features
    config = CoarseConfig(colour_jitter=0.4, grey_prob=0.5, channel_shuffle=True)
    batch = {"src_rgb": image, "tgt_rgb": image, "kp_src": np.zeros((4, 3, 2))}
    augmented = coarse.augment(config, jax.random.key(3), batch)
    assert augmented["kp_src"] is batch["kp_src"] and augmented["src_rgb"].shape == image.shape
    assert coarse.augment(CoarseConfig(), jax.random.key(3), batch) is batch


def test_init_from_big_vision_weights(tiny_root, tmp_path):
    from flax import nnx

    from dreamnav_jax.errors import UserError
    from dreamnav_jax.models import vit

    config = tiny_config(tiny_root)
    rgb = vit.ViT(dataclasses.replace(config.coarse.vit, image_px=32, in_channels=3, outputs=7), nnx.Rngs(5))
    export_big_vision_npz(rgb, tmp_path / "augreg.npz")
    config = dataclasses.replace(config, init_from=str(tmp_path / "augreg.npz"))
    _, params, _, _ = init_state(config, pretrained=True)
    _, fresh, _, _ = init_state(config)
    with np.load(tmp_path / "augreg.npz") as z:
        block = z["Transformer/encoderblock_0/MlpBlock_0/Dense_0/kernel"]
        embedding = z["embedding/kernel"]
    value = lambda tree: np.asarray(getattr(tree, "get_value", lambda: tree)())  # noqa: E731  Param or array
    np.testing.assert_array_equal(value(params["Transformer"]["blocks"][0]["MlpBlock_0"]["Dense_0"]["kernel"]), block)
    kernel = value(params["embedding"]["kernel"])
    np.testing.assert_array_equal(kernel[:, :, :3], embedding)  # RGB copied
    assert np.all(kernel[:, :, 3:] == 0)  # displacement channels start at zero
    assert not np.array_equal(value(fresh["Transformer"]["blocks"][0]["MlpBlock_0"]["Dense_0"]["kernel"]), block)
    with pytest.raises(UserError, match="backbone"):
        init_state(dataclasses.replace(config, coarse=dataclasses.replace(config.coarse, backbone="resnet")), pretrained=True)


def test_a_lattice_head_run_validates_and_reports_its_head(tiny_root, tmp_path, monkeypatch):
    config = tiny_config(tiny_root, steps=3, eval_every=3, checkpoint_every=3)
    config = dataclasses.replace(config, coarse=dataclasses.replace(config.coarse, lattice_weight=1.0))
    train(config, tmp_path, progress=False)
    record = last_validation(tmp_path)
    assert {"lattice_top1", "lattice_top9", "lattice_top27", "lattice_top54", "lattice_nll", "lattice_ece"} <= set(record)
    logged = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert any("loss_lattice" in r for r in logged if r["kind"] == "train")
    evaluate(config, tmp_path, "val", progress=False)
    metrics_lattice = json.loads((tmp_path / "metrics-val-lattice.json").read_text())
    assert metrics_lattice["lattice_n"] == metrics_lattice["n"] > 0
    # both heads come from one pass: the regression's predictions are what its own forward predicts
    from dreamnav_jax.coarse.train import load_trained, predict_rows
    from dreamnav_jax.data.loader import PairSource

    data = load_data(config, progress=False)
    fns, params = load_trained(config, tmp_path, data.feature_size_px)
    alone = predict_rows(fns, params, PairSource(data.val, data.images, data.features), np.arange(len(data.val)),
                         config.batch_size)
    stored_pass = lambda: np.stack(predictions.align(  # noqa: E731
        predictions.load_predictions(tmp_path / "predictions-val.npz"), data.val), 1)
    np.testing.assert_allclose(stored_pass(), alone, atol=1e-3)  # degrees and metres: float32 rounding, no more
    from dreamnav_jax.coarse import evaluate as evaluate_module  # the real split's size: the head in chunks

    monkeypatch.setattr(evaluate_module, "LATTICE_CHUNK_ROWS", 7)
    evaluate(config, tmp_path, "val", progress=False)
    chunked = json.loads((tmp_path / "metrics-val-lattice.json").read_text())
    assert chunked == pytest.approx(metrics_lattice, rel=1e-6) and metrics_lattice["n"] > 7
    np.testing.assert_allclose(stored_pass(), alone, atol=1e-3)
    assert_drawn_figure(tmp_path / "reliability-val.png")
    stored = np.load(tmp_path / "predictions-val-lattice.npz")
    argmax = geometry.label_index(stored["heading_deg"], stored["range_m"])
    assert np.all(argmax >= 0)  # every argmax is a legal label
    # its top-1 rate is the argmax row's hits, counted here from the stored predictions and the labels
    val = load_data(config, progress=False, images=False, features=False).val
    gt, _ = dataset.load_labels(val)
    heading_deg, range_m = predictions.align(predictions.load_predictions(tmp_path / "predictions-val-lattice.npz"), val)
    hits = geometry.label_index(heading_deg, range_m) == geometry.label_index(gt[:, 0], gt[:, 1])
    assert metrics_lattice["lattice_top1"] == pytest.approx(float(np.mean(hits)))
