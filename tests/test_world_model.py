"""Stage II's networks: UNet + ControlNet (zero-initialised residuals), pose tokens, LoRA, the fine-tune's
frozen parameters, and the VAE's shapes and statistics. Tiny sizes, one compile per function."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from dreamnav_jax import optim
from dreamnav_jax.models import unet as unet_lib
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoder, PoseEncoderConfig
from dreamnav_jax.models.vae import VAE, VAEConfig, kl_divergence
from dreamnav_jax.refine.model import TRAINABLE, WorldConfig, WorldModel

from numerics import EPS32, network_atol

TINY = WorldConfig(
    unet=unet_lib.UNetConfig(block_out_channels=(8, 16), attention=(False, True), layers_per_block=1, num_heads=2,
                             cross_attention_dim=8, norm_num_groups=4),
    controlnet=ControlNetConfig(hint_block_channels=(4, 8)),  # one stride-2 step: hint at 2x the latent size
    pose=PoseEncoderConfig(hidden=16, num_tokens=2), lora=LoRAConfig(rank=2, alpha=2.0))


def inputs(batch=2, side=8, seed=0):
    rng = np.random.default_rng(seed)
    return dict(latents=jnp.asarray(rng.normal(size=(batch, side, side, 4)), jnp.float32),
                timesteps=jnp.asarray(rng.integers(0, 1000, batch), jnp.int32),
                heading_deg=jnp.asarray(rng.uniform(-180, 180, batch), jnp.float32),
                range_m=jnp.asarray(rng.uniform(-132, 132, batch), jnp.float32),
                hint=jnp.asarray(rng.uniform(-1, 1, (batch, 2 * side, 2 * side, 3)), jnp.float32))


def apply(graphdef, params, x):
    return nnx.merge(graphdef, params)(**x)


apply_jit = jax.jit(apply, static_argnums=0)


def unet_alone(graphdef, params, x):
    model = nnx.merge(graphdef, params)
    return model.unet(x["latents"], x["timesteps"], model.pose_encoder(x["heading_deg"], x["range_m"]))


@pytest.fixture(scope="module")
def world():
    return nnx.split(WorldModel(TINY, nnx.Rngs(0)))


def test_skip_channels_follow_diffusers():
    sd = unet_lib.UNetConfig()
    assert unet_lib.skip_channels(sd) == [320, 320, 320, 320, 640, 640, 640, 1280, 1280, 1280, 1280, 1280]  # 12


def controlnet_residuals(graphdef, params, x):
    model = nnx.merge(graphdef, params)
    return model.controlnet(x["latents"], x["timesteps"], model.pose_encoder(x["heading_deg"], x["range_m"]), x["hint"])


def test_zero_initialised_controlnet_leaves_the_unet_unchanged(world):
    graphdef, params = world
    x = inputs()
    down_residuals, mid_residual = jax.jit(controlnet_residuals, static_argnums=0)(graphdef, params, x)
    assert all(np.all(np.asarray(r) == 0) for r in (*down_residuals, mid_residual))  # every residual exactly zero
    with_controlnet = apply_jit(graphdef, params, x)
    alone = jax.jit(unet_alone, static_argnums=0)(graphdef, params, x)
    assert with_controlnet.shape == x["latents"].shape
    # the same network on zero residuals: two programs, whose fusions may round apart (bit-equal at XLA's defaults,
    # 9e-7 apart with the suite's older emitters at level 0)
    np.testing.assert_allclose(np.asarray(with_controlnet), np.asarray(alone), rtol=0,
                               atol=network_atol(alone, params["unet"]))
    # the residuals are wired: once a zero conv moves, the output moves
    moved = jax.tree.map(lambda p: p, params)
    mid = moved["controlnet"]["controlnet_mid_block"]["kernel"]
    mid.set_value(mid.get_value() + 0.1)
    assert not np.allclose(np.asarray(apply_jit(graphdef, moved, x)), np.asarray(with_controlnet))


def test_controlnet_starts_as_a_copy_of_the_unet_encoder(world):
    _, params = world
    for name in ("conv_in", "time_embedding", "down_blocks_1", "mid_block"):
        for a, b in zip(jax.tree.leaves(params["unet"][name]), jax.tree.leaves(params["controlnet"][name])):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_hint_and_the_pose_change_the_prediction(world):
    graphdef, params = world
    params = jax.tree.map(lambda p: p + 0.05, params)  # zero convs open
    x = inputs()
    base = np.asarray(apply_jit(graphdef, params, x))
    for field, value in (("hint", -x["hint"]), ("heading_deg", x["heading_deg"] + 90.0)):
        assert not np.allclose(np.asarray(apply_jit(graphdef, params, {**x, field: value})), base, atol=1e-4)
    with pytest.raises(ValueError, match="hint .* does not fit latents"):
        nnx.merge(graphdef, params)(**{**x, "hint": x["hint"][:, :8, :8]})


def test_pose_tokens_are_periodic_in_heading():
    encoder = PoseEncoder(PoseEncoderConfig(hidden=16, num_tokens=3, token_dim=8), nnx.Rngs(1))
    heading, same_heading, range_m = jnp.array([180.0, 10.0]), jnp.array([-180.0, 370.0]), jnp.array([-20.0, 5.0])
    a, b = encoder(heading, range_m), encoder(same_heading, range_m)
    assert a.shape == (2, 3, 8)
    # One pose written two ways reaches the features through float32 radians: each side's θ (and kθ) is off by
    # at most 2 ulps of its largest |θ|, so the tokens may differ by their slope in θ times 4 ulps, plus the MLP
    # and LayerNorm's own rounding (16 EPS32 of the tokens' scale): 3.2e-5 and 1.7e-5 here, for 4.9e-6 and 1e-6 seen
    slope_per_rad = np.abs(np.asarray(jax.jacfwd(lambda h: encoder(h, range_m))(heading))).max(axis=(1, 2))
    slope_per_rad = np.diagonal(slope_per_rad) * 180 / np.pi  # each example's own heading
    largest_rad = np.deg2rad(np.maximum(np.abs(heading), np.abs(same_heading)))
    atol = slope_per_rad * 4 * np.spacing(largest_rad.astype(np.float32)) + 16 * EPS32 * np.abs(np.asarray(a)).max()
    assert np.all(np.abs(np.asarray(a) - np.asarray(b)).max(axis=(1, 2)) <= atol), atol
    c = encoder(jnp.array([170.0, 10.0]), jnp.array([-20.0, 6.5]))
    assert np.abs(np.asarray(a) - np.asarray(c)).max(axis=(1, 2)).min() > 1e-3  # another pose, other tokens


def test_lora_at_zero_is_the_base_model_and_adds_only_adapters(world):
    graphdef, params = world
    x = inputs()
    lora_graphdef, lora_params = nnx.split(WorldModel(TINY, nnx.Rngs(0), lora=True))
    model = nnx.merge(lora_graphdef, lora_params)
    assert model.lora_layers and all(p.startswith(("controlnet/", "unet/up_blocks_")) for p in model.lora_layers)
    assert "unet/up_blocks_0/attentions_0/transformer_blocks_0/attn2/to_k" in model.lora_layers
    base_paths = {optim.param_path(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]}
    lora_paths = {optim.param_path(p) for p, _ in jax.tree_util.tree_flatten_with_path(lora_params)[0]}
    assert base_paths < lora_paths  # every base parameter keeps its path (pretrained names still apply)
    assert all("/lora_" in p for p in lora_paths - base_paths)
    # the adapters add exactly 0 (B = 0); the two programs differ in what XLA fuses and in what order it sums
    base = np.asarray(apply_jit(graphdef, params, x))
    np.testing.assert_allclose(np.asarray(apply_jit(lora_graphdef, lora_params, x)), base, rtol=0,
                               atol=network_atol(base, params))
    # an adapter that moves changes the output
    up = lora_params["unet"]["up_blocks_0"]["attentions_0"]["transformer_blocks_0"]["attn2"]["to_v"]["lora_up"]["kernel"]
    up.set_value(up.get_value() + 0.5)
    assert not np.allclose(np.asarray(apply_jit(lora_graphdef, lora_params, x)),
                           np.asarray(apply_jit(graphdef, params, x)), atol=1e-4)


def test_finetune_updates_only_its_trainable_parameters():
    graphdef, params = nnx.split(WorldModel(TINY, nnx.Rngs(0), lora=True))
    mask = optim.trainable_mask(params, TRAINABLE["finetune"])
    trains = {optim.param_path(p) for p, label in jax.tree_util.tree_flatten_with_path(mask)[0] if label == "train"}
    assert any(p.startswith("pose_encoder/") for p in trains) and any("lora_up" in p for p in trains)
    assert "controlnet/controlnet_cond_embedding/conv_out/kernel" in trains
    assert "controlnet/controlnet_down_blocks_0/kernel" in trains
    assert not any(p.startswith("unet/") and "lora_" not in p for p in trains)  # the UNet itself is frozen
    optimizer = optim.make_optimizer(params, learning_rate=1e-2, warmup_steps=1, steps=5, weight_decay=0.1,
                                        grad_clip=1.0, trainable=TRAINABLE["finetune"])
    state = optimizer.init(params)
    x = inputs()

    @jax.jit
    def step(params, state):
        grads = jax.grad(lambda p: jnp.mean(apply(graphdef, p, x) ** 2))(params)
        updates, state = optimizer.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    new = params
    for _ in range(3):
        new, state = step(new, state)
    flat_old = jax.tree_util.tree_flatten_with_path(params)[0]
    flat_new = jax.tree.leaves(new)
    changed = {optim.param_path(p) for (p, a), b in zip(flat_old, flat_new) if not np.array_equal(a, b)}
    frozen = {optim.param_path(p) for p, _ in flat_old} - trains
    assert not changed & frozen  # frozen: bit-identical
    assert "pose_encoder/linear_2/kernel" in changed and "controlnet/controlnet_mid_block/kernel" in changed


def test_vae_shapes_and_kl():
    config = VAEConfig(block_out_channels=(8, 16), layers_per_block=1, norm_num_groups=4)
    vae = VAE(config, nnx.Rngs(0))
    images = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 16, 16, 3)), jnp.float32)
    mean, logvar = vae.encode(images)
    assert mean.shape == logvar.shape == (2, 8, 8, 4) and config.downsample_factor == 2
    assert vae.decode(mean).shape == images.shape
    np.testing.assert_allclose(np.asarray(kl_divergence(jnp.zeros((1, 2, 2, 4)), jnp.zeros((1, 2, 2, 4)))), 0.0)
    assert float(kl_divergence(jnp.ones((1, 2, 2, 4)), jnp.zeros((1, 2, 2, 4)))[0]) == pytest.approx(8.0)
    with pytest.raises(ValueError, match="not a multiple"):
        vae.encode(images[:, :15, :15])


def test_a_live_controlnet_starts_with_the_hint_in_play():
    import dataclasses

    live = dataclasses.replace(TINY, controlnet=dataclasses.replace(TINY.controlnet, zero_init=False))
    graphdef, params = nnx.split(WorldModel(live, nnx.Rngs(0)))
    assert float(jnp.abs(params["controlnet"]["controlnet_mid_block"]["kernel"].get_value()).max()) > 0
    assert float(jnp.abs(params["controlnet"]["controlnet_cond_embedding"]["conv_out"]["kernel"].get_value()).max()) > 0


def test_v_prediction_losses_and_noise():
    from dreamnav_jax.refine import diffusion
    from dreamnav_jax.refine.model import diffusion_inputs, make_functions

    config = diffusion.DiffusionConfig(prediction_type="v_prediction", zero_terminal_snr=True,
                                       timestep_spacing="trailing")
    graphdef, params = nnx.split(WorldModel(TINY, nnx.Rngs(0)))
    fns = make_functions(graphdef, optax.sgd(0.0), 0.5, config, min_snr_gamma=5.0)
    rng = np.random.default_rng(4)
    x = inputs(batch=3)
    batch = {"src_rgb": jnp.asarray(rng.integers(0, 256, (3, 16, 16, 3)), jnp.uint8),
             "tgt_latent": jnp.asarray(rng.normal(size=(3, 8, 8, 8)), jnp.float32),
             "heading_deg": x["heading_deg"], "range_m": x["range_m"]}
    key = jax.random.key(5)
    schedule = diffusion.make_schedule(config)
    z_t, t, noise, z0 = diffusion_inputs(batch, key, 0.5, schedule)
    hint = batch["src_rgb"].astype(jnp.float32) / 255.0
    output = fns.predict(params, z_t, t, batch["heading_deg"], batch["range_m"], hint)
    v = np.sqrt(np.asarray(schedule.alphas_cumprod)[np.asarray(t)])[:, None, None, None]
    target = v * np.asarray(noise) - np.sqrt(1 - v ** 2) * np.asarray(z0)
    per_sample = np.mean((np.asarray(output) - target) ** 2, axis=(1, 2, 3))
    np.testing.assert_allclose(float(fns.loss(params, batch, key)), per_sample.mean(), rtol=1e-5)  # unweighted
    weights = np.asarray(diffusion.loss_weights(schedule, t, "v_prediction", 5.0))
    _, _, metrics = fns.train_step(params, optax.sgd(0.0).init(params), batch, key)
    np.testing.assert_allclose(float(metrics["loss"]), np.mean(weights * per_sample), rtol=1e-5)
    # predict_noise gives ε̂ whatever the model's output: here ε̂ = √(1 − ᾱ) z_t + √ᾱ v̂
    eps = fns.predict_noise(params, z_t, t, batch["heading_deg"], batch["range_m"], hint)
    np.testing.assert_allclose(np.asarray(eps), np.sqrt(1 - v ** 2) * np.asarray(z_t) + v * np.asarray(output),
                               atol=1e-5)


def test_the_rgb_loss_carries_gradient_to_the_pose_encoder():
    from dreamnav_jax.coarse.model import CoarseConfig
    from dreamnav_jax.coarse.train import TrainConfig, init_state
    from dreamnav_jax.models.resnet import ResNetConfig
    from dreamnav_jax.refine import diffusion
    from dreamnav_jax.refine.model import make_functions
    from dreamnav_jax.refine.rgb_loss import Frozen, RGBLossConfig, rgb_pose_loss

    predictor = TrainConfig(name="rgb", data_root="unused", coarse=CoarseConfig(
        inputs="rgb_pair", backbone="resnet", image_px=32, resnet=ResNetConfig(widths=(4, 8), blocks=(1, 1), groups=2)))
    config = RGBLossConfig(predictor=predictor, predictor_workdir="unused", weight=1.0)
    predictor_graphdef, predictor_params, _, _ = init_state(predictor)
    # its head starts at zero (a constant prediction, no input gradient): stand in for a trained predictor
    leaves, tree = jax.tree.flatten(predictor_params)
    keys = jax.random.split(jax.random.key(2), len(leaves))
    predictor_params = jax.tree.unflatten(tree, [v + 0.1 * jax.random.normal(k, v.shape) for v, k in zip(leaves, keys)])
    vae_graphdef, vae_params = nnx.split(VAE(VAEConfig(block_out_channels=(8, 8), layers_per_block=1, norm_num_groups=4),
                                             nnx.Rngs(1)))
    frozen = Frozen(vae_params, predictor_params, vae_graphdef, predictor_graphdef)
    graphdef, params = nnx.split(WorldModel(TINY, nnx.Rngs(0), lora=True))
    x = {**inputs(batch=2), "timesteps": jnp.array([10, 200])}  # x̂₀ of ε-prediction at t ≈ 999 is 15× the noise
    src = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3)), jnp.uint8)
    schedule = diffusion.make_schedule(TINY.diffusion)

    def l_rgb(p):
        output = nnx.merge(graphdef, p)(**x)
        x0 = diffusion.clean_and_noise("epsilon", schedule, x["latents"], output, x["timesteps"])[0]
        return rgb_pose_loss(config, frozen, x0, 0.5, src, x["heading_deg"], x["range_m"], x["timesteps"])

    grads = jax.jit(jax.grad(l_rgb))(params)  # jitted: op by op, the decode's backward pass takes a minute
    pose = optax.tree.norm(grads["pose_encoder"])
    assert np.isfinite(float(jax.jit(l_rgb)(params))) and float(pose) > 0  # the decode is differentiated
    # through train_step: L = L_diff + λ·L_rgb, both reported
    fns = make_functions(graphdef, optax.sgd(0.0), 0.5, TINY.diffusion, rgb_loss=config)
    batch = {"src_rgb": src, "tgt_latent": jnp.concatenate([x["latents"], jnp.zeros_like(x["latents"])], -1),
             "heading_deg": x["heading_deg"], "range_m": x["range_m"]}
    _, _, metrics = fns.train_step(params, optax.sgd(0.0).init(params), batch, jax.random.key(0), frozen)
    assert float(metrics["loss"]) == pytest.approx(float(metrics["loss_diff"] + metrics["loss_rgb"]), rel=1e-5)
    with pytest.raises(ValueError, match="frozen networks"):
        fns.train_step(params, optax.sgd(0.0).init(params), batch, jax.random.key(0))
    with pytest.raises(Exception, match="RGB pair"):
        RGBLossConfig(predictor=TrainConfig(name="cue", data_root="unused"), predictor_workdir="unused")


def test_the_warp_condition_reaches_the_prediction():
    """The geometry-aware builds: the source warped to the pose, beside the latent and as the hint. Only the warp
    depends on its field of view, so a prediction that moves with it proves the warp is wired in."""
    import dataclasses

    x = inputs()
    x["hint"] = (x["hint"] + 1) / 2  # the hint is in [0, 1]
    x["range_m"] = jnp.asarray([-20.0, 35.0])
    live = dataclasses.replace(TINY.controlnet, zero_init=False)
    outputs = {}
    for name, changes in {"concat": {"concat": "warp"}, "hint": {"hint": "warp"}}.items():
        for hfov in (60.0, 45.0):
            config = dataclasses.replace(TINY, controlnet=live, warp_hfov_deg=hfov, **changes)
            model = WorldModel(config, nnx.Rngs(0))
            if name == "concat":
                # the latent's 4 channels, then 2 x 2 pixels x (RGB + mask) of the warp
                assert model.unet.conv_in.kernel.shape[2] == 4 + 16
                assert model.controlnet.conv_in.kernel.shape[2] == 4 + 16
            outputs[name, hfov] = np.asarray(jax.jit(lambda m, v: m(**v))(model, x))
            assert outputs[name, hfov].shape == x["latents"].shape and np.isfinite(outputs[name, hfov]).all()
    # the hint's path is scaled by the live zero convs' small initial kernels, hence the smaller bound
    assert np.abs(outputs["concat", 60.0] - outputs["concat", 45.0]).max() > 1e-3
    assert np.abs(outputs["hint", 60.0] - outputs["hint", 45.0]).max() > 1e-5
    with pytest.raises(Exception, match="concat='tiled'"):
        dataclasses.replace(TINY, concat="tiled")
    with pytest.raises(Exception, match="warp_hfov_deg is None"):  # a warping model must be told its camera
        WorldModel(dataclasses.replace(TINY, hint="warp"), nnx.Rngs(0))
    with pytest.raises(Exception, match="warp_hfov_deg=150"):
        dataclasses.replace(TINY, warp_hfov_deg=150.0)


def test_dropped_conditions_and_guidance():
    """keep = 0 drops the hint, the warp, its mask and the pose (the unconditional model of classifier-free
    guidance); guided_output mixes the two as uncond + s · (cond − uncond)."""
    import dataclasses

    from dreamnav_jax.refine.inference import guided_output

    config = dataclasses.replace(TINY, controlnet=dataclasses.replace(TINY.controlnet, zero_init=False),
                                 concat="warp", hint="warp", warp_hfov_deg=60.0)
    model = WorldModel(config, nnx.Rngs(0))
    x = inputs()
    x["hint"] = (x["hint"] + 1) / 2
    other = {**x, "hint": 1.0 - x["hint"], "heading_deg": x["heading_deg"] + 40.0, "range_m": -x["range_m"]}
    call = jax.jit(lambda m, v, keep: m(**v, keep=keep))
    keep = jnp.asarray([1.0, 0.0])
    a, b = np.asarray(call(model, x, keep)), np.asarray(call(model, other, keep))
    assert np.abs(a[0] - b[0]).max() > 1e-3  # the kept example follows its conditions
    np.testing.assert_allclose(a[1], b[1], atol=1e-6)  # the dropped one sees none of them
    cond = np.asarray(call(model, x, jnp.ones(2)))
    uncond = np.asarray(call(model, x, jnp.zeros(2)))
    guided = jax.jit(guided_output, static_argnums=6)
    np.testing.assert_allclose(np.asarray(guided(model, *x.values(), 1.0)), cond, atol=1e-5)
    np.testing.assert_allclose(np.asarray(guided(model, *x.values(), 0.0)), uncond, atol=1e-5)
    np.testing.assert_allclose(np.asarray(guided(model, *x.values(), 2.5)), uncond + 2.5 * (cond - uncond), atol=1e-4)
    with pytest.raises(Exception, match="guidance_scale=-1"):
        dataclasses.replace(TINY, guidance_scale=-1.0)


def test_one_condition_read_at_many_timesteps():
    """The scorers compute a candidate's condition once (`WorldModel.condition`: the pose tokens, the warp and its
    mask beside the latent, the hint block's features) and read it at each draw's timestep (`predict`): the output
    of the call with the condition repeated for every draw. A condition of the wrong pose or hint would differ."""
    import dataclasses

    config = dataclasses.replace(TINY, controlnet=dataclasses.replace(TINY.controlnet, zero_init=False),
                                 concat="warp", hint="warp", warp_hfov_deg=60.0)
    model = WorldModel(config, nnx.Rngs(0))
    x = inputs(batch=3)
    one = {k: x[k][:1] for k in ("heading_deg", "range_m")} | {"hint": (x["hint"][:1] + 1) / 2}
    repeated = {k: jnp.repeat(v, 3, axis=0) for k, v in one.items()}

    @jax.jit
    def both(m):
        condition = m.condition(one["heading_deg"], one["range_m"], one["hint"]).repeated(3)
        return m.predict(x["latents"], x["timesteps"], condition), m(x["latents"], x["timesteps"], **repeated)

    read, called = (np.asarray(v) for v in both(model))
    # the hint block on one example against on three: two programs of one network, rounding apart
    atol = network_atol(called, nnx.state(model, nnx.Param))
    np.testing.assert_allclose(read, called, rtol=0, atol=atol)
    assert np.abs(read[0] - read[1]).max() > 1e-3  # the draws differ in latent and timestep, not in condition
    other = jax.jit(lambda m: m(x["latents"], x["timesteps"], repeated["heading_deg"] + 40.0, repeated["range_m"],
                                repeated["hint"]))(model)
    assert np.abs(np.asarray(other) - called).max() > 10 * atol  # so another pose's condition would not pass


def test_self_pairs_train_on_the_source_at_the_null_action():
    """With every example made a self-pair, a training step is the step on the batch whose target is the source
    at (0°, 0 m): the same (t, ε) draws, the same loss."""
    from dreamnav_jax.refine.model import make_functions, with_self_pairs

    graphdef, params = nnx.split(WorldModel(TINY, nnx.Rngs(0)))
    rng = np.random.default_rng(7)
    x = inputs(batch=2)
    batch = {"src_rgb": jnp.asarray(rng.integers(0, 256, (2, 16, 16, 3)), jnp.uint8),
             "src_latent": jnp.asarray(rng.normal(size=(2, 8, 8, 8)), jnp.float32),
             "tgt_latent": jnp.asarray(rng.normal(size=(2, 8, 8, 8)), jnp.float32),
             "heading_deg": x["heading_deg"], "range_m": x["range_m"]}
    selfed = {**batch, "tgt_latent": batch["src_latent"], "heading_deg": jnp.zeros(2), "range_m": jnp.zeros(2)}
    key = jax.random.key(3)
    always = make_functions(graphdef, optax.sgd(0.0), 0.5, TINY.diffusion, self_pair_fraction=1.0)
    plain = make_functions(graphdef, optax.sgd(0.0), 0.5, TINY.diffusion)
    state = optax.sgd(0.0).init(params)
    loss_self = float(always.train_step(params, state, batch, key)[2]["loss"])
    assert loss_self == pytest.approx(float(plain.train_step(params, state, selfed, key)[2]["loss"]), rel=1e-5)
    assert loss_self != pytest.approx(float(plain.train_step(params, state, batch, key)[2]["loss"]), rel=1e-3)
    untouched = with_self_pairs(batch, jax.random.key(0), 0.0)
    np.testing.assert_array_equal(np.asarray(untouched["tgt_latent"]), np.asarray(batch["tgt_latent"]))


def test_the_ranking_term_rewards_the_true_action_first():
    from dreamnav_jax.refine import diffusion
    from dreamnav_jax.refine.model import RankingConfig, ranking_loss

    schedule = diffusion.make_schedule(diffusion.DiffusionConfig(prediction_type="epsilon"))
    rng = np.random.default_rng(0)
    noise = jnp.asarray(rng.normal(size=(3, 4, 4, 2)), jnp.float32)
    z0 = jnp.asarray(rng.normal(size=(3, 4, 4, 2)), jnp.float32)
    t = jnp.asarray([10, 500, 900])
    z_t = diffusion.add_noise(schedule, z0, noise, t)
    heading, range_m = jnp.asarray([8.0, -160.0, -24.0]), jnp.asarray([-1.0, 20.0, -132.0])  # the last at the range limit
    ranking = RankingConfig(weight=1.0, space="eps", temperature=0.05)
    seen = []

    def wrong_elsewhere(h, r):  # ε̂ exact at the truth only: every negative's energy is 1
        seen.append((np.asarray(h), np.asarray(r)))
        return noise + 1.0

    loss, accuracy = ranking_loss(wrong_elsewhere, noise, z_t, t, noise, z0, heading, range_m, jnp.ones(3), ranking,
                                  "epsilon", schedule)
    assert float(loss) < 1e-6 and float(accuracy) == 1.0
    h, r = seen[1]  # offset +90 steps: the look-alike a turn away, same heading, range 45 m lower
    np.testing.assert_allclose(h[:2], np.asarray(heading)[:2], atol=1e-4)
    np.testing.assert_allclose(r[:2], np.asarray(range_m)[:2] - 45.0)
    loss, accuracy = ranking_loss(lambda h, r: noise, noise + 1.0, z_t, t, noise, z0, heading, range_m, jnp.ones(3),
                                  ranking, "epsilon", schedule)  # the truth is the worst
    assert float(accuracy) == 0.0 and float(loss) > 15.0
    # negatives clipped onto the truth (the last example, D = 264: offsets +90 and +5) are left out: 2 there, not 4
    loss_one, _ = ranking_loss(lambda h, r: noise[2:], noise[2:] + 1.0, z_t[2:], t[2:], noise[2:], z0[2:], heading[2:],
                               range_m[2:], jnp.ones(1), ranking, "epsilon", schedule)
    np.testing.assert_allclose(float(loss_one), 1.0 / 0.05 + np.log(2.0), rtol=1e-4)
    from dreamnav_jax.errors import UserError

    with pytest.raises(UserError, match="offsets_steps"):
        RankingConfig(weight=1.0, offsets_steps=(0, 5))
