"""Stage II end to end on a tiny synthetic split: the VAE learns to reconstruct, the world model's
two phases train (the fine-tune leaves the frozen parameters bit-identical), a resumed run equals an
uninterrupted one, eval-world writes its report and pictures."""

import dataclasses
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from dreamnav_jax.checkpoints import checkpoint_manager, restore_latest
from dreamnav_jax.data.images import image_cache
from dreamnav_jax.errors import UserError
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.unet import UNetConfig
from dreamnav_jax.models.vae import VAEConfig
from dreamnav_jax.optim import param_path, trainable_mask
from dreamnav_jax.pairuav import dataset, geometry, image_files, splits
from dreamnav_jax.refine import autoencoder
from dreamnav_jax.refine import train as world_train
from dreamnav_jax.refine.diffusion import DiffusionConfig
from dreamnav_jax.refine.fidelity import WRONG_ACTIONS, evaluate_world
from dreamnav_jax.refine.model import TRAINABLE, WorldConfig
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

from numerics import EPS32
from oracles import assert_drawn_figure


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_world")
    world.synth_split(root, buildings=3, split="train", size_px=32, config=SceneConfig(extent_m=128), progress=False)
    world.synth_split(root, buildings=1, split="test", size_px=32, masked=True, seed=1,
                      config=SceneConfig(extent_m=128), progress=False)
    return root


def vae_config(root, **changes):
    config = autoencoder.VAETrainConfig(
        name="tiny_vae", data_root=str(root), vae=VAEConfig(block_out_channels=(16, 32, 32), layers_per_block=1,
                                                            norm_num_groups=8),
        image_px=32, val_buildings=1, batch_size=8, steps=400, learning_rate=2e-3, warmup_steps=10, log_every=50,
        eval_every=200, checkpoint_every=200, val_images=16)
    return dataclasses.replace(config, **changes)


@pytest.fixture(scope="module")
def trained_vae(root, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("vae")
    result = autoencoder.train(vae_config(root), workdir, progress=False)
    return workdir, result


def world_config(root, vae_workdir, **changes):
    config = world_train.WorldTrainConfig(
        name="tiny_world", data_root=str(root), vae=vae_config(root), vae_workdir=str(vae_workdir),
        world=WorldConfig(unet=UNetConfig(block_out_channels=(8, 16), attention=(False, True), layers_per_block=1,
                                          num_heads=2, cross_attention_dim=8, norm_num_groups=4),
                          controlnet=ControlNetConfig(hint_block_channels=(4, 8, 8)),
                          pose=PoseEncoderConfig(hidden=16, num_tokens=2), lora=LoRAConfig(rank=2, alpha=2.0)),
        val_buildings=1, batch_size=4, steps=4, learning_rate=3e-3, warmup_steps=1, log_every=1, eval_every=2,
        checkpoint_every=2, val_pairs=8)
    return dataclasses.replace(config, **changes)


def test_the_vae_learns_to_reconstruct(root, trained_vae):
    """At this size and step count it does not yet beat the blurred copy in PSNR (the demo-scale run does; README),
    but it must have learnt: better than untrained and than a flat grey image, and structure (SSIM) beyond the blur."""
    workdir, result = trained_vae
    config = vae_config(root)
    graphdef, params, _, _ = autoencoder.init_state(config)
    index = dataset.load_index(root, "train", progress=False)
    _, val_index = splits.split_by_building(index, val_buildings=1)
    images = np.asarray(image_cache(index, 32, progress=False))[autoencoder.image_rows(val_index)[:16]]
    untrained = autoencoder.validate(graphdef, params, images, 4, 8)
    assert result["psnr_db"] > untrained["psnr_db"] + 1.0 and result["ssim"] > untrained["ssim"] + 0.1
    assert result["ssim"] > result["blur_ssim"]
    signed = images / 127.5 - 1.0
    grey_psnr = 10 * np.log10(4.0 / np.mean((signed - signed.mean()) ** 2))
    assert result["psnr_db"] > grey_psnr + 0.3
    scale = json.loads((workdir / "latent_scale.json").read_text())["scaling_factor"]
    assert np.isfinite(scale) and scale > 0
    assert_drawn_figure(workdir / "curves.png")


@pytest.fixture(scope="module")
def trained_world(root, trained_vae, tmp_path_factory):
    """A pretraining run of 4 steps: (config, workdir, its result)."""
    workdir = tmp_path_factory.mktemp("world") / "pretrain"
    config = world_config(root, trained_vae[0])
    return config, workdir, world_train.train(config, workdir, progress=False)


def test_world_model_phases_resume_and_freeze(root, trained_vae, trained_world, tmp_path, monkeypatch):
    vae_workdir, _ = trained_vae
    pretrain, pretrain_dir, result = trained_world
    assert np.isfinite(result["val_loss"])
    # resume is bit-for-bit: killed after the checkpoint of step 2, then run again, equals 4 steps straight
    real_batches = world_train.loader.train_batches

    def killed_after_two(*args, **kwargs):
        for step, batch in enumerate(real_batches(*args, **kwargs)):
            if step == 2:
                raise KeyboardInterrupt
            yield batch

    monkeypatch.setattr(world_train.loader, "train_batches", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        world_train.train(pretrain, tmp_path / "interrupted", progress=False)
    monkeypatch.setattr(world_train.loader, "train_batches", real_batches)
    assert checkpoint_manager(tmp_path / "interrupted").latest_step() == 2
    world_train.train(pretrain, tmp_path / "interrupted", progress=False)
    a, _ = world_train.load_trained(pretrain, pretrain_dir)
    b, _ = world_train.load_trained(pretrain, tmp_path / "interrupted")
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    finetune = world_config(root, vae_workdir, name="tiny_finetune", init_from=str(pretrain_dir),
                            world=dataclasses.replace(pretrain.world, phase="finetune"))
    world_train.train(finetune, tmp_path / "finetune", progress=False)
    _, before = world_train.pretrained_params(finetune)
    _, after = world_train.load_trained(finetune, tmp_path / "finetune")
    mask = trainable_mask(before, TRAINABLE["finetune"])
    flat = jax.tree_util.tree_flatten_with_path(before)[0]
    moved = set()
    for (path, x), y, label in zip(flat, jax.tree.leaves(after), jax.tree.leaves(mask)):
        if label == "frozen":
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=param_path(path))
        elif not np.array_equal(np.asarray(x), np.asarray(y)):
            moved.add(param_path(path))
    assert any("lora_up" in p for p in moved) and any(p.startswith("pose_encoder/") for p in moved)

    report = evaluate_world(finetune, tmp_path / "finetune", ("test_labelled", "train_heldout"), pairs=2,
                            ddim_steps=2, pictures=1, loss_pairs=8, progress=False)
    assert json.loads((tmp_path / "finetune" / "world-eval.json").read_text()) == report
    for split in ("test_labelled", "train_heldout"):
        figures = report["splits"][split]
        sensitivity = figures["pose_sensitivity"]["model"]
        assert 0.0 <= sensitivity["interval_95"][0] <= sensitivity["mean"] <= sensitivity["interval_95"][1] <= 1.0
        assert set(sensitivity["per_kind"]) == set(WRONG_ACTIONS)
        assert all(np.isfinite(figures["psnr_db"][r]["mean"]) for r in ("model", "copy", "warp", "vae"))
        assert figures["psnr_db"]["vae"]["mean"] > figures["psnr_db"]["copy"]["mean"] - 20  # sane numbers, in dB
        assert len(figures["gains"]["x0_by_band"]) == 4
        assert_drawn_figure(tmp_path / "finetune" / f"world-{split}.png")
    record = tmp_path / "finetune" / "vae.json"  # a world run trained on another VAE (step) is refused
    record.write_text(record.read_text().replace('"step": 400', '"step": 200'))
    with pytest.raises(UserError, match="was trained on the VAE"):
        world_train.load_trained(finetune, tmp_path / "finetune")
    with pytest.raises(UserError, match="set init_from"):
        world_config(root, vae_workdir, world=dataclasses.replace(pretrain.world, phase="finetune"))
    v_model = dataclasses.replace(finetune.world, diffusion=DiffusionConfig(prediction_type="v_prediction"))
    with pytest.raises(UserError, match="pretrained with another world model: diffusion.prediction_type"):
        world_train.pretrained_params(dataclasses.replace(finetune, world=v_model))


def test_a_world_config_must_fit_its_vae(root, trained_vae):
    with pytest.raises(UserError, match="hint block downsamples by 8"):
        world_config(root, trained_vae[0], world=WorldConfig(
            unet=UNetConfig(block_out_channels=(8, 16), attention=(False, True), layers_per_block=1, num_heads=2,
                            cross_attention_dim=8, norm_num_groups=4),
            controlnet=ControlNetConfig(hint_block_channels=(4, 8, 8, 8))))
    with pytest.raises(UserError, match="VAETrainConfig.image_px=30"):
        vae_config(root, image_px=30)


def test_a_vae_run_of_another_config_is_refused(root, trained_vae):
    with pytest.raises(UserError, match="vae.layers_per_block"):
        autoencoder.load_trained(vae_config(root, vae=VAEConfig(block_out_channels=(16, 32, 32), layers_per_block=2,
                                                                norm_num_groups=8)), trained_vae[0])


def test_the_latent_cache_is_rebuilt_when_damaged_on_request_and_after_an_image_edit(root, trained_vae, tmp_path,
                                                                                      capsys):
    import os
    import shutil

    copy = tmp_path / "data"  # a copy: the edit below must not change the module's data
    shutil.copytree(root / "train_tour", copy / "train_tour")
    shutil.copytree(root / "train", copy / "train")
    index = dataset.load_index(copy, "train", progress=False)
    vae = autoencoder.load_trained(vae_config(root), trained_vae[0])
    latents = np.array(autoencoder.latent_cache(vae, index, progress=False))
    assert latents.shape[0] == len(index.images) and np.isfinite(latents).all()
    path = next(p for p in trained_vae[0].glob("latents-train-*.npy") if np.array_equal(np.load(p), latents))
    for damage in (b"", b"garbage", path.read_bytes()[:300]):
        path.unlink()  # a new inode: rewriting in place would pull pages from under the open memory maps
        path.write_bytes(damage)
        np.testing.assert_allclose(autoencoder.latent_cache(vae, index, progress=False), latents, atol=1e-5)
        assert f"the cache {path}" in capsys.readouterr().out
    before = path.stat().st_mtime_ns
    np.testing.assert_allclose(autoencoder.latent_cache(vae, index, progress=False, rebuild=True), latents, atol=1e-5)
    assert path.stat().st_mtime_ns > before  # built again, not served
    image = index.image_path(0)
    image_files.write_image(image, np.full((32, 32, 3), 7, np.uint8))
    later = os.stat(image).st_mtime_ns + 10**9
    os.utime(image, ns=(later, later))
    edited = np.asarray(autoencoder.latent_cache(vae, index, progress=False))
    assert not np.allclose(edited[0], latents[0], atol=1e-3)
    np.testing.assert_allclose(edited[1:], latents[1:], atol=1e-5)


def test_long_vae_and_world_model_runs_compile_their_steps_at_xlas_default_level(root, trained_vae, tmp_path,
                                                                                 step_options_asked):
    """Both trainers ask for `compiles.train_step_options` (a step fewer, the process's: test_train), and the world
    model's short run for `compiles.FAST_COMPILES` (and `short_run_options`, its validation loss's, the same)."""
    from dreamnav_jax import compiles

    steps = {"steps": compiles.LONG_RUN_STEPS, "eval_every": compiles.LONG_RUN_STEPS,
             "checkpoint_every": compiles.LONG_RUN_STEPS}
    vae, world = vae_config(root, **steps), world_config(root, trained_vae[0], **steps)
    assert step_options_asked(lambda: autoencoder.train(vae, tmp_path / "vae", progress=False)) == compiles.COMPUTE_BOUND
    assert step_options_asked(lambda: world_train.train(world, tmp_path / "world", progress=False)) == (
        compiles.COMPUTE_BOUND)
    short = world_config(root, trained_vae[0], steps=2, eval_every=2, checkpoint_every=2)
    assert step_options_asked(lambda: world_train.train(short, tmp_path / "short", progress=False)) == (
        compiles.FAST_COMPILES)
    assert compiles.short_run_options(short.steps) == compiles.FAST_COMPILES
    assert compiles.short_run_options(compiles.SHORT_RUN_STEPS) is None


def test_checkpoints_restore_params_alone(root, trained_vae):
    manager = checkpoint_manager(trained_vae[0])
    graphdef, params, _, _ = autoencoder.init_state(vae_config(root))
    restored, step = restore_latest(manager, {"params": params})
    assert step == 400 and set(restored) == {"params"}


def test_refine_eval_on_the_same_pairs_as_stage_one(root, trained_world, tmp_path, monkeypatch):
    from dreamnav_jax.coarse.cues import CueConfig
    from dreamnav_jax.coarse.evaluate import evaluate
    from dreamnav_jax.coarse.model import CoarseConfig
    from dreamnav_jax.coarse.train import TrainConfig, train
    from dreamnav_jax.data.features import FeatureConfig
    from dreamnav_jax.models.vit import ViTConfig
    from dreamnav_jax.pairuav.predictions import load_predictions
    from dreamnav_jax.refine import refine_eval as refine_eval_module
    from dreamnav_jax.refine.pipeline import Pipeline
    from dreamnav_jax.refine.refine_eval import RefineEvalConfig, refine_eval

    monkeypatch.setattr(refine_eval_module, "_WARP_TABLES", {})  # none from another test of this process
    coarse = TrainConfig(name="tiny_coarse", data_root=str(root),
                         coarse=CoarseConfig(image_px=32, vit=ViTConfig(variant="nano", patch_px=8),
                                             cues=CueConfig(sigma_px=3.0)),
                         features=FeatureConfig(max_keypoints=64), val_buildings=1, batch_size=8, steps=2,
                         warmup_steps=1, log_every=1, eval_every=2, checkpoint_every=2, val_pairs=16)
    train(coarse, tmp_path / "coarse", progress=False)
    world_cfg, world_dir, _ = trained_world
    config = RefineEvalConfig(name="tiny_refine", data_root=str(root), world=world_cfg, world_workdir=str(world_dir),
                              coarse=coarse, coarse_workdir=str(tmp_path / "coarse"), pairs=5,
                              methods=("imagine/grid", "denoise/lattice", "oracle/lattice", "oracle/hybrid",
                                       "warp/all"),
                              ddim_steps=2, denoise_draws=2, lattice_k=60, batch_pairs=2, bootstrap=50,
                              val_pairs=4)  # 4, not 48: each method runs on them too; nothing here reads their figures
    # the runs' recorded configs are checked before anything is evaluated
    with pytest.raises(UserError, match=r"another config; evaluating them under this one would score another model.*"
                                        r"learning_rate: 0\.003 → 0\.001"):
        refine_eval(dataclasses.replace(config, world=dataclasses.replace(world_cfg, learning_rate=1e-3)),
                    tmp_path / "refine", progress=False)
    with pytest.raises(UserError, match=r"score another model.*coarse\.vit\.patch_px: 8 → 16"):
        refine_eval(dataclasses.replace(config, coarse=dataclasses.replace(
            coarse, coarse=dataclasses.replace(coarse.coarse, vit=ViTConfig(variant="nano", patch_px=16)))),
            tmp_path / "refine", progress=False)
    assert not (tmp_path / "refine").exists()
    result = refine_eval(config, tmp_path / "refine", progress=False)
    table = result["table"]
    assert list(table) == ["Stage I", "Stage I + snap", "geometric", "Stage I + imagine/grid", "Stage I + denoise/lattice",
                           "Stage I + oracle/lattice", "Stage I + oracle/hybrid", "Stage I + warp/all"]
    assert all(row["n"] == 5 for row in table.values())
    index = dataset.load_index(root, "test_labelled", progress=False)
    assert result["self_pairs"] == 0 and np.all(index.image_a[result["rows"]] != index.image_b[result["rows"]])
    # Stage I's row is eval-coarse's predictions on the same pairs
    evaluate(coarse, tmp_path / "coarse", "test_labelled", progress=False)
    full = load_predictions(tmp_path / "coarse" / "predictions-test_labelled.npz")
    mine = load_predictions(tmp_path / "refine" / "predictions-test_labelled-stage1.npz")
    assert len(mine) == 5
    at = {k: i for i, k in enumerate(full.keys)}
    np.testing.assert_allclose(mine.heading_deg, full.heading_deg[[at[k] for k in mine.keys]], atol=1e-3)
    lattice = table["Stage I + oracle/lattice"]
    # the true renders pick the truth whenever it is a candidate (60 lattice labels: it often is)
    assert lattice["truth_in_candidates"] > 0 and lattice["selector_accuracy"] >= lattice["truth_in_candidates"]
    low, high = lattice["vs_stage1_95"]["mae_heading_deg"]
    assert low < high
    assert "selector acc" in (tmp_path / "refine" / "refine-test_labelled.txt").read_text()
    # refined predictions are candidates: the lattice rows only predict legal labels
    legal = {(float(h), float(r)) for h, r in zip(*geometry.pair_label(*geometry.ordered_frame_pairs()))}
    refined = load_predictions(tmp_path / "refine" / "predictions-test_labelled-denoise-lattice.npz")
    assert all((float(h), float(r)) in legal for h, r in zip(refined.heading_deg, refined.range_m))
    # a second refine-eval on the same pairs reads the warp's 211 scores the first one computed (the demo runs three)
    warped = []
    original = Pipeline._score

    def counting(self, pairs, candidates, log_prior, images, rows=None):
        warped.append(candidates is None)
        return original(self, pairs, candidates, log_prior, images, rows=rows)

    monkeypatch.setattr(Pipeline, "_score", counting)
    assert len(refine_eval_module._WARP_TABLES) == 2  # the test pairs' and the held-out pairs' tables
    again = refine_eval(dataclasses.replace(config, methods=("warp/top5",)), tmp_path / "again", progress=False)
    assert not any(warped)
    every = result["refined"]["Stage I + warp/all"].scores
    top = again["refined"]["Stage I + warp/top5"]
    labels = geometry.label_index(top.candidates[..., 0], top.candidates[..., 1])
    np.testing.assert_array_equal(top.scores, np.take_along_axis(every, labels, axis=1))


PARITY = Path(__file__).parent / "fixtures" / "parity"


def test_stable_diffusion_weights_start_the_vae_and_the_world_model(root, tmp_path):
    """The paper's start: SD's VAE imported as it is (steps=0), the world model's UNet from SD's file, its ControlNet a
    copy of that UNet's encoder, LoRA at zero, the pose encoder fresh (here on the tiny reference models' files)."""
    from flax import nnx

    from dreamnav_jax.models import convert
    from dreamnav_jax.models.unet import UNet
    from dreamnav_jax.models.vae import VAE

    tiny_vae = VAEConfig(block_out_channels=(16, 32), layers_per_block=1, norm_num_groups=8, scaling_factor=0.18215)
    vae = vae_config(root, name="sd_vae", vae=tiny_vae, steps=0, eval_every=1, checkpoint_every=1,
                     init_from=str(PARITY / "tiny_vae.safetensors"))
    workdir = tmp_path / "sd_vae"
    result = autoencoder.train(vae, workdir, progress=False)
    assert result["scaling_factor"] == 0.18215 and np.isfinite(result["psnr_db"])
    trained = autoencoder.load_trained(vae, workdir)
    assert trained.step == 0
    reference = convert.abstract_module(lambda rngs: VAE(tiny_vae, rngs))
    convert.load_weights(reference, PARITY / "tiny_vae.safetensors", kind="vae")
    ours = dict(nnx.to_flat_state(trained.params))
    for key, variable in nnx.to_flat_state(nnx.state(reference, nnx.Param)):
        np.testing.assert_array_equal(ours[key].get_value(), variable.get_value())
    assert autoencoder.train(vae, workdir, progress=False)["scaling_factor"] == 0.18215  # again: nothing changes
    assert autoencoder.load_trained(vae, workdir).step == 0

    tiny_unet = UNetConfig(block_out_channels=(8, 16, 16, 32), attention=(True, True, True, False), layers_per_block=2,
                           num_heads=2, cross_attention_dim=32, norm_num_groups=8)
    config = world_config(root, workdir, vae=vae, pretrained=world_train.PretrainedWeights(
        unet=str(PARITY / "tiny_unet.safetensors")), world=WorldConfig(
        unet=tiny_unet, controlnet=ControlNetConfig(hint_block_channels=(4, 8)),
        pose=PoseEncoderConfig(hidden=16, num_tokens=2), lora=LoRAConfig(rank=2, alpha=2.0), phase="finetune"))
    _, params = world_train.pretrained_params(config)
    flat = {param_path(k): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(params)}
    unet = convert.abstract_module(lambda rngs: UNet(tiny_unet, rngs))
    convert.load_weights(unet, PARITY / "tiny_unet.safetensors", kind="unet")
    for key, variable in nnx.to_flat_state(nnx.state(unet, nnx.Param)):
        path = "/".join(map(str, key))
        np.testing.assert_array_equal(flat[f"unet/{path}"], variable.get_value(), err_msg=path)
        if path.startswith(("down_blocks", "mid_block", "conv_in", "time_embedding")):
            np.testing.assert_array_equal(flat[f"controlnet/{path}"], variable.get_value(), err_msg=path)
    lora_up = [k for k in flat if k.endswith("lora_up/kernel")]
    assert lora_up and all(not flat[k].any() for k in lora_up)
    assert not any(flat[k].any() for k in flat if k.startswith("controlnet/controlnet_down_blocks"))

    with pytest.raises(UserError, match="needs init_from .*scaling_factor=0.18215"):
        world_config(root, workdir, vae=dataclasses.replace(vae, init_from=None, steps=1), pretrained=config.pretrained,
                     world=config.world)
    with pytest.raises(UserError, match="not both"):
        dataclasses.replace(config, init_from=str(workdir))
    with pytest.raises(UserError, match="steps=0: train at least one step, or set init_from"):
        vae_config(root, steps=0)


def test_the_moving_average_is_what_a_run_samples_with(root, trained_vae, tmp_path):
    """ema_decay keeps an average beside the weights: load_trained returns it (what sampling and refine use), and it
    follows the warmed-up update rule; high-noise timestep sampling draws more of the noisiest steps."""
    from dreamnav_jax.refine import diffusion
    from dreamnav_jax.refine.model import diffusion_inputs

    config = world_config(root, trained_vae[0], name="tiny_ema", ema_decay=0.9, timestep_sampling="high_noise",
                          world=dataclasses.replace(world_config(root, trained_vae[0]).world, concat="warp"))
    assert config.world.warp_hfov_deg is None  # a warping model not told its camera: training fits it, and records it
    world_train.train(config, tmp_path / "ema", progress=False)
    from dreamnav_jax.coarse.fov import fitted_camera, with_fitted_camera
    from dreamnav_jax.config import load_recorded

    fitted = fitted_camera(root, progress=False)["hfov_deg"]
    assert load_recorded(tmp_path / "ema", world_train.WorldTrainConfig).world.warp_hfov_deg == pytest.approx(fitted)
    assert with_fitted_camera(config).world.warp_hfov_deg == pytest.approx(fitted)
    assert with_fitted_camera(world_config(root, trained_vae[0])) == world_config(root, trained_vae[0])  # no warp
    _, averaged = world_train.load_trained(config, tmp_path / "ema")
    manager = checkpoint_manager(tmp_path / "ema")
    raw = restore_latest(manager, {"params": averaged})[0]["params"]
    differs = [not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree.leaves(averaged),
                                                                                  jax.tree.leaves(raw))]
    assert any(differs)
    x = {"w": np.ones(3, np.float32)}
    step0 = world_train.ema_update({"w": np.zeros(3, np.float32)}, x, 0.999, 0)  # decay 1/10 at the first step
    # float32: 0.9 itself is off by half an ulp, and 1 − 1/10 and the blend round once each
    np.testing.assert_allclose(np.asarray(step0["w"]), 0.9, rtol=2 * EPS32)
    late = world_train.ema_update({"w": np.zeros(3, np.float32)}, x, 0.999, 10**6)
    np.testing.assert_allclose(np.asarray(late["w"]), 0.001, rtol=1e-3)
    schedule = diffusion.make_schedule(config.world.diffusion)
    batch = {"tgt_latent": np.zeros((4096, 1, 1, 8), np.float32)}
    uniform = np.asarray(diffusion_inputs(batch, jax.random.key(0), 1.0, schedule)[1])
    high = np.asarray(diffusion_inputs(batch, jax.random.key(0), 1.0, schedule, "high_noise")[1])
    assert 0.45 < np.mean(uniform >= 500) < 0.55 and 0.7 < np.mean(high >= 500) < 0.8  # 1 − 0.5² = 75 %
    with pytest.raises(UserError, match="ema_decay=1.5"):
        dataclasses.replace(config, ema_decay=1.5)
    # a run of one build resumed or evaluated with another build's config is refused, naming the field
    paper = dataclasses.replace(config, world=dataclasses.replace(config.world, concat="none"))
    with pytest.raises(UserError, match="world.concat"):
        world_train.train(paper, tmp_path / "ema", progress=False)
    with pytest.raises(UserError, match="world.concat"):
        world_train.load_trained(paper, tmp_path / "ema")


def test_refine_eval_servo_and_predict_give_one_pair_the_same_candidates_scores_and_pick(root, trained_world, tmp_path):
    """One refine pipeline: the same pair, method and key through refine-eval, servo (the policy of a closed loop's
    step) and predict (the pair's two image files) give the same candidates, scores and pick, with every scorer option
    refine-eval takes (a noise band, both directions, pruning in two rounds, the posterior) and a sum of two scorers at
    the second's weight refine-eval chose. refine-eval scores a pair at a time, as servo's batch of 1 and predict do,
    so that the three run one compiled program per scorer (9 compiles at a batch of 4, 5 at 1; 118 s against 75 here):
    that a batch scores each pair as alone is test_refine's (`test_a_batch_equals_a_loop_over_pairs`, the pipeline's
    pruning at batches of 1 and 2)."""
    from dreamnav_jax.coarse.cues import CueConfig
    from dreamnav_jax.coarse.model import CoarseConfig
    from dreamnav_jax.coarse.train import TrainConfig, train
    from dreamnav_jax.data.features import FeatureConfig
    from dreamnav_jax.models.vit import ViTConfig
    from dreamnav_jax.predictor import Predictor
    from dreamnav_jax.refine.inference import load_world_params
    from dreamnav_jax.refine.pipeline import ScorerSettings, pair_keys
    from dreamnav_jax.refine.refine_eval import RefineEvalConfig, refine_eval
    from dreamnav_jax.servo import Policies, ServoConfig

    from numerics import assert_same_pick, network_atol

    coarse = TrainConfig(name="tiny_lattice", data_root=str(root),
                         coarse=CoarseConfig(image_px=32, vit=ViTConfig(variant="nano", patch_px=8),
                                             cues=CueConfig(sigma_px=3.0), lattice_weight=1.0),
                         features=FeatureConfig(max_keypoints=64), val_buildings=1, batch_size=8, steps=60,
                         learning_rate=3e-3, warmup_steps=1, log_every=60, eval_every=60, checkpoint_every=60,
                         val_pairs=16)  # trained enough that its prior is not flat: picks with a clear winner
    train(coarse, tmp_path / "coarse", progress=False)
    world_cfg, world_dir, _ = trained_world
    methods = ("denoise/top5:posterior", "imagine/grid", "denoise+warp-gain/top5:posterior")
    config = RefineEvalConfig(name="tiny_refine", data_root=str(root), world=world_cfg, world_workdir=str(world_dir),
                              coarse=coarse, coarse_workdir=str(tmp_path / "coarse"), pairs=6, methods=methods,
                              ddim_steps=2, denoise_draws=2, denoise_t_range=(0.1, 0.9), bidirectional=True,
                              prune_keep=2, prune_draws=1, val_pairs=4, batch_pairs=1, bootstrap=50, pictures=0,
                              seed=3)
    result = refine_eval(config, tmp_path / "refine", progress=False)
    index = dataset.load_index(root, "test_labelled", progress=False)
    world_params = load_world_params(dataclasses.replace(world_cfg, data_root=str(root)), world_dir)
    # every choice is made on the held-out buildings' pairs and recorded with the figures it was made by
    from dreamnav_jax.predictor import best_method
    from dreamnav_jax.refine.fidelity import HELDOUT

    choices = json.loads((tmp_path / "refine" / "refine-test_labelled.json").read_text())["choices"]
    chosen = choices["predict_method"]
    assert chosen["chosen_on"] == HELDOUT and set(chosen["figures"]) == set(methods)
    figures = chosen["figures"]
    assert chosen["value"] == max(methods, key=lambda m: (figures[m]["sr_polar"], -figures[m]["mean_polar_error_m"]))
    assert all(f["pairs"] == 4 for f in figures.values())
    assert best_method(config, tmp_path / "refine") == chosen["value"]
    weight_choice = choices["likelihood_weight denoise/top5:posterior"]
    assert weight_choice["chosen_on"] == HELDOUT and weight_choice["value"] == result["table"][
        "Stage I + denoise/top5:posterior"]["likelihood_weight"] and "sr_polar" in weight_choice["figures"]
    from dreamnav_jax.refine.posterior import COMBINE_WEIGHTS

    combine_choice = choices["combine_weight denoise+warp-gain/top5:posterior"]
    combined_row = result["table"]["Stage I + denoise+warp-gain/top5:posterior"]
    assert combine_choice["chosen_on"] == HELDOUT and combine_choice["value"] == combined_row["combine_weight"]
    assert combined_row["combine_weight"] in COMBINE_WEIGHTS and combine_choice["figures"]["pairs"] == 4

    def objective(name, i):  # what the pick minimises, and its float32 tolerance
        mine, row = result["refined"][name], result["table"][name]
        scores, weight = mine.scores[i], row.get("likelihood_weight")
        kept = np.isfinite(scores)
        atol = network_atol(scores[kept], world_params.world)
        if weight is None:
            return scores, atol
        return np.where(kept, weight * scores - mine.log_prior[i], np.inf), weight * atol

    def lead(name, i):  # how many tolerances the best candidate leads the runner-up by
        values, atol = objective(name, i)
        best, runner_up = np.sort(values)[:2]
        return (runner_up - best) / atol

    for method in methods:
        name = f"Stage I + {method}"
        # per method, the last pair whose pick rounding cannot swap (the last pair if none): one pair for all three
        # methods had too small a lead in one of them when the models trained to other last digits (LLVM's level 0)
        i = max(range(len(result["rows"])), key=lambda j: (lead(name, j) > 2, j))
        row = result["rows"][i]
        key = pair_keys(config.seed, [row])[0]
        src = image_files.load_image(index.image_path(int(index.image_a[row])))
        tgt = image_files.load_image(index.image_path(int(index.image_b[row])))
        mine, weight = result["refined"][name], result["table"][name].get("likelihood_weight")
        servo_config = ServoConfig(name="servo", data_root=str(root), coarse=coarse, coarse_workdir=str(tmp_path / "coarse"),
                                   world=world_cfg, world_workdir=str(world_dir), policies=(f"stage1+{method}",),
                                   likelihood_weight=weight, combine_weight=result["table"][name].get("combine_weight"),
                                   batch=1, **dataclasses.asdict(ScorerSettings.of(config)))
        policies = Policies(servo_config, tgt[None], src.shape[0])
        servoed = policies.refined(f"stage1+{method}", src[None], np.array([0]), key[None])
        predicted = Predictor(tmp_path / "coarse", tmp_path / "refine", method, False)(src, tgt, key=key)
        candidates, scores = mine.candidates[i], mine.scores[i]
        kept = np.isfinite(scores)
        values, atol = objective(name, i)
        for other_candidates, other_scores, action in ((servoed.candidates[0], servoed.scores[0], servoed.action[0]),
                                                       (predicted.candidates, predicted.scores, predicted.refined)):
            np.testing.assert_allclose(other_candidates, candidates, atol=1e-4)  # Stage I's rounding, on the grid
            np.testing.assert_array_equal(np.isfinite(other_scores), kept)  # pruned alike
            np.testing.assert_allclose(other_scores[kept], scores[kept], atol=network_atol(scores[kept],
                                                                                           world_params.world))
            other_values = other_scores if weight is None else np.where(
                kept, weight * other_scores - mine.log_prior[i], np.inf)
            other_pick = int(np.argmin(np.abs(other_candidates - action[None]).sum(axis=1)))
            assert_same_pick(values, other_values, int(mine.index[i]), other_pick, rtol=0.0, atol=atol)
        if weight is not None:  # two rounds: the posterior's best 2 of the first kept, the rest +inf
            assert kept.sum() == 2
