"""Stage II's training run: the world model on a split's labelled pairs, in two phases, on the shared loop.

    dreamnav train-world --config experiments/synth_world_pretrain.py
    dreamnav train-world --config experiments/synth_world_finetune.py

A training pair is (source image S, target image T, label p): T's latent (from the frozen VAE, cached per
image) is noised and denoised, S is the hint, p the pose. Phase "pretrain" trains the whole model;
phase "finetune" starts from a pretraining run (`init_from`, its workdir), adds LoRA and trains only the
paper's parameters (`refine.model.TRAINABLE`). Validation: the diffusion loss on held-out buildings' pairs
at fixed (t, ε) draws, so its curve is comparable across steps and runs.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from dreamnav_jax import checkpoints, compiles, optim, sharding, training
from dreamnav_jax import config as config_lib
from dreamnav_jax.data import loader
from dreamnav_jax.data.images import image_cache
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.fileio import read_json, write_text_atomic
from dreamnav_jax.models import convert
from dreamnav_jax.models.controlnet import ControlNet
from dreamnav_jax.models.lora import add_lora
from dreamnav_jax.pairuav import dataset, splits
from dreamnav_jax.refine import autoencoder
from dreamnav_jax.refine.model import (
    TIMESTEP_SAMPLING,
    TRAINABLE,
    RankingConfig,
    WorldConfig,
    WorldModel,
    make_functions,
)
from dreamnav_jax.refine.rgb_loss import RGBLossConfig, load_frozen


@dataclasses.dataclass(frozen=True)
class PretrainedWeights:
    """Stable Diffusion weights to start the world model from (`models.convert`: diffusers' `.safetensors` or the
    original single file). The pose encoder always starts fresh: SD has none."""

    unet: str  # SD-1.5's `unet/diffusion_pytorch_model.safetensors`, or `v1-5-pruned-emaonly.safetensors`
    # a ControlNet's weights (`ControlNetModel` or lllyasviel's single file); None: the ControlNet starts as a
    # copy of the UNet's encoder with zero convs, ControlNet's own initialisation (the paper's hint is RGB,
    # which no published ControlNet takes)
    controlnet: str | None = None
    # parameter paths (regexes) expected to differ from the files, kept at their initial values: e.g.
    # r".*attn2/to_[kv]/kernel" when the pose tokens are not 768 wide
    allow: tuple = ()


@dataclasses.dataclass(frozen=True)
class WorldTrainConfig:
    name: str
    data_root: str
    vae: autoencoder.VAETrainConfig  # the autoencoder's experiment (its images' size is the hint's)
    vae_workdir: str  # where that autoencoder was trained
    world: WorldConfig = WorldConfig()
    init_from: str | None = None  # finetune: the workdir of the pretraining run it starts from
    pretrained: PretrainedWeights | None = None  # or Stable Diffusion's weights (the paper's start)
    train_split: str = "train"
    val_buildings: int = 2
    batch_size: int = 16
    steps: int = 1000
    learning_rate: float = 5e-4
    warmup_steps: int = 50
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    min_snr_gamma: float | None = None  # min-SNR-γ loss weighting (Hang et al. 2023); None: the paper's plain loss
    timestep_sampling: str = "uniform"  # or "high_noise" (refine.model.diffusion_inputs): more draws where layout forms
    # an exponential moving average of the weights, used for sampling and evaluation (its decay warms up as
    # min(decay, (1 + step) / (10 + step))); None: the trained weights themselves
    ema_decay: float | None = None
    # the recipe's copy path and guidance (refine.model.make_functions): the fraction of training examples made
    # self-pairs (target = source, action (0°, 0 m)), and the fraction whose conditions are dropped (needed by
    # world.guidance_scale ≠ 1)
    self_pair_fraction: float = 0.0
    condition_dropout: float = 0.0
    rgb_loss: RGBLossConfig | None = None  # the paper's L_rgb (refine.rgb_loss); None: L_diff alone
    # past the paper: the ranking term (refine.model.ranking_loss), the true action against its look-alikes and
    # neighbours with the denoising error as the energy; a fine-tune phase of its own (weight 0: off)
    ranking: RankingConfig = RankingConfig()
    seed: int = 0
    log_every: int = 10
    eval_every: int = 250
    checkpoint_every: int = 250
    val_pairs: int = 256
    parallel: sharding.ParallelConfig = sharding.ParallelConfig()  # devices and hosts (batch_size is global)
    compute_dtype: str = "float32"  # "bfloat16": the ε-network's arithmetic (GPUs); the VAE stays float32

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        optim.check_compute_dtype(self.compute_dtype, type(self).__name__)
        if self.timestep_sampling not in TIMESTEP_SAMPLING:
            raise UserError(f"{type(self).__name__}.timestep_sampling={self.timestep_sampling!r} is not one of "
                            f"{TIMESTEP_SAMPLING}")
        for name in ("self_pair_fraction", "condition_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise UserError(f"{type(self).__name__}.{name}={getattr(self, name)!r} must lie in [0, 1)")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise UserError(f"{type(self).__name__}.ema_decay={self.ema_decay!r} must lie in (0, 1), or be None")
        hint, vae = self.world.controlnet.hint_downsample_factor, self.vae.vae.downsample_factor
        if hint != vae:
            raise UserError(f"the hint block downsamples by {hint} (controlnet.hint_block_channels), the VAE by {vae}: "
                            "the hint must land on the latent grid")
        if self.world.unet.in_channels != self.vae.vae.latent_channels:
            raise UserError(f"world.unet.in_channels={self.world.unet.in_channels} but the VAE has "
                            f"{self.vae.vae.latent_channels} latent channels")
        if self.world.phase == "finetune" and not (self.init_from or self.pretrained):
            raise UserError("a finetune run starts from a pretraining run or from SD's weights: set init_from to the "
                            "run's workdir, or pretrained.unet to the weights file")
        if self.init_from and self.pretrained:
            raise UserError("set init_from (a pretraining run) or pretrained (SD's weights), not both")
        if self.pretrained and not (self.vae.init_from and self.vae.vae.scaling_factor):
            raise UserError("pretrained SD weights denoise SD's own latents: the VAE config needs init_from (SD's VAE "
                            "weights) and vae.scaling_factor=0.18215 (experiments/pairuav_vae_sd15.py)")

    @property
    def image_px(self) -> int:
        return self.vae.image_px


# world.composite and world.guidance_scale are how the imagined view is made (refine.inference.imagine_views), not
# what is trained
RESUMABLE_FIELDS = ("steps", "data_root", "vae_workdir", "init_from", "pretrained", "vae.init_from", "vae.data_root",
                    "world.composite", "world.guidance_scale",
                    "log_every", "eval_every", "checkpoint_every", "val_pairs", "parallel", "vae.parallel", "compute_dtype")
EVALUABLE_FIELDS = RESUMABLE_FIELDS + ("batch_size",)
CURVES = {"train_keys": {"loss": "L (L_diff, + λ_rgb·L_rgb, + the ranking term when set)", "loss_rgb": "L_rgb",
                        "loss_rank": "ranking cross-entropy"},
          "val_keys": {"val_loss": "validation L_diff (fixed draws)"}}


def build(config: WorldTrainConfig, *, lora: bool | None = None):
    """(graphdef, params) of a fresh world model; LoRA by the phase unless `lora` says."""
    return nnx.split(WorldModel(config.world, nnx.Rngs(config.seed), lora=lora))


def make_optimizer(config: WorldTrainConfig, params):
    return optim.make_optimizer(params, learning_rate=config.learning_rate, warmup_steps=config.warmup_steps,
                                   steps=config.steps, weight_decay=config.weight_decay, grad_clip=config.grad_clip,
                                   trainable=TRAINABLE[config.world.phase])


_FUNCTIONS: dict = {}  # (config, graphdef, scaling factor) -> (optimizer, WorldFunctions): compiled once a process


def functions_for(config: WorldTrainConfig, graphdef, params, scaling_factor: float):
    """(optimizer, jitted functions) of a run, reused by later calls in the same process (a resumed or
    evaluated run does not compile again)."""
    key = (config, graphdef, float(scaling_factor))
    if key not in _FUNCTIONS:
        if len(_FUNCTIONS) >= 8:
            _FUNCTIONS.pop(next(iter(_FUNCTIONS)))
        optimizer = make_optimizer(config, params)
        _FUNCTIONS[key] = optimizer, make_functions(graphdef, optimizer, scaling_factor, config.world.diffusion,
                                                    min_snr_gamma=config.min_snr_gamma, rgb_loss=config.rgb_loss,
                                                    compute_dtype=config.compute_dtype,
                                                    trainable=TRAINABLE[config.world.phase],
                                                    timestep_sampling=config.timestep_sampling,
                                                    condition_dropout=config.condition_dropout,
                                                    self_pair_fraction=config.self_pair_fraction,
                                                    ranking=config.ranking if config.ranking.weight > 0 else None)
    return _FUNCTIONS[key]


def imported_params(config: WorldTrainConfig):
    """A run's starting point from SD's weights: the UNet (and ControlNet, or a copy of the UNet's encoder) loaded,
    the pose encoder fresh, LoRA adapters (at zero) added for a finetune."""
    weights = config.pretrained
    model = WorldModel(dataclasses.replace(config.world, phase="pretrain"), nnx.Rngs(config.seed))
    report = convert.load_weights(model.unet, weights.unet, kind="unet", allow=weights.allow)
    print(f"the UNet starts from {weights.unet}: {convert.describe(report)}")
    if weights.controlnet:
        report = convert.load_weights(model.controlnet, weights.controlnet, kind="controlnet", allow=weights.allow)
        print(f"the ControlNet starts from {weights.controlnet}: {convert.describe(report)}")
    else:
        model.controlnet = ControlNet.from_unet(model.unet, config.world.controlnet, nnx.Rngs(config.seed + 2))
        print("the ControlNet starts as a copy of the UNet's encoder, zero convs at zero")
    if config.world.phase == "finetune":
        model.lora_layers = tuple(add_lora(model, config.world.lora, nnx.Rngs(config.seed + 1)))
        print(f"LoRA on {len(model.lora_layers)} layers")
    return nnx.split(model)


def pretrained_params(config: WorldTrainConfig):
    """A finetune's starting point: the pretraining run's newest weights, with LoRA adapters (at zero) added."""
    if config.pretrained:
        return imported_params(config)
    source = Path(config.init_from)
    check_vae(source, load_vae(config))
    check_same_model(source, config)
    manager = checkpoints.checkpoint_manager(source)
    if manager.latest_step() is None:
        raise UserError(f"init_from={config.init_from!r}: no checkpoint there; run the pretraining phase first")
    model = WorldModel(dataclasses.replace(config.world, phase="pretrain"), nnx.Rngs(config.seed))
    base_graphdef, base = nnx.split(model)
    record = config_lib.read_record(source) or {}
    key = "ema" if record.get("ema_decay") is not None else "params"  # a pretraining run's average, if it kept one
    restored, step = checkpoints.restore_latest(manager, {key: base})
    nnx.update(model, restored[key])
    model.lora_layers = tuple(add_lora(model, config.world.lora, nnx.Rngs(config.seed + 1)))
    print(f"finetune starts from {source} (step {step}), LoRA on {len(model.lora_layers)} layers")
    return nnx.split(model)


def load_data(config: WorldTrainConfig, vae: autoencoder.TrainedVAE, *, progress: bool = True, split: str | None = None,
              rebuild: bool = False):
    """(train index, val index, images at the hint's size, latents of every image). `rebuild` builds the index,
    image and latent caches again even when they look current."""
    index = dataset.load_index(config.data_root, split or config.train_split, progress=progress, rebuild=rebuild)
    if split is None:
        train_index, val_index = splits.split_by_building(index, val_buildings=config.val_buildings)
    else:
        train_index = val_index = index
    images = image_cache(index, config.image_px, progress=progress, rebuild=rebuild)
    latents = autoencoder.latent_cache(vae, index, progress=progress, rebuild=rebuild)
    return train_index, val_index, images, latents


VAE_RECORD = "vae.json"


def load_vae(config: WorldTrainConfig) -> autoencoder.TrainedVAE:
    return autoencoder.load_trained(config.vae, config.vae_workdir)


def check_same_model(source: Path, config: WorldTrainConfig) -> None:
    """Refuses a finetune whose model (sizes, diffusion parameterisation) is not its pretraining run's."""
    record = config_lib.read_record(source)
    if record is None or "world" not in record:
        return  # restore_latest then reports the missing or mismatched weights
    ours = config_lib.to_record(config.world)
    defaults = config_lib.defaults_record(config.world)
    changed = config_lib.differences(record["world"], ours, ignore=("phase", "lora"),
                                     defaults=defaults)
    if changed:
        raise UserError(f"init_from={str(source)!r} was pretrained with another world model: " + "; ".join(changed)
                        + ". Finetune with the pretraining run's world config")


def check_vae(workdir: Path, vae: autoencoder.TrainedVAE, *, write: bool = False) -> None:
    """Refuses a world-model run whose latents came from another VAE (or another step or scale of it);
    `write` records this VAE in a run that has none yet."""
    path = Path(workdir) / VAE_RECORD
    if path.is_file():
        old = read_json(path, what="the record of the VAE this world model was trained on")
        old = old if isinstance(old, dict) else {}
        identity = ("step", "scaling_factor")  # not the path: a moved run folder is the same VAE
        if any(old.get(k) != vae.record()[k] for k in identity):
            raise UserError(f"{workdir} was trained on the VAE {old}, not on {vae.record()}: its latents would not "
                            "match. Use that VAE, or train the world model anew in another workdir")
    elif write and sharding.is_main_process():
        write_text_atomic(path, json.dumps(vae.record(), indent=2) + "\n")


def validation_loss(fns, params, source: loader.PairSource, rows, batch_size: int, seed: int,
                    dp: sharding.DataParallel, compiler_options: dict | None = None) -> float:
    """Mean L_diff over `rows`, each batch at draws fixed by (seed, batch number), split over `dp`'s devices (its
    state holds `params`), compiled with XLA's `compiler_options` (`compiles.short_run_options`)."""
    total, count = 0.0, 0
    loss_fn = dp.forward(_loss_with_seed(fns), key=("loss", fns.loss), compiler_options=compiler_options)
    for i, batch in enumerate(loader.eval_batches(source, batch_size, rows)):
        weight = batch["weight"]
        batch = {k: v for k, v in batch.items() if k != "row"}
        loss = float(loss_fn(params, dp.place_full_batch(batch), np.array([seed, i], np.uint32)))
        total, count = total + loss * float(weight.sum()), count + float(weight.sum())
    return total / max(count, 1.0)


def _loss_with_seed(fns):
    """fns.loss in the (params, batch, extra) form `DataParallel.forward` compiles: `extra` is (seed, batch number)
    as uint32, so that no host-made key crosses processes."""
    def loss(params, batch, seed_and_batch):
        return fns.loss(params, batch, jax.random.fold_in(jax.random.key(seed_and_batch[0]), seed_and_batch[1]))

    return loss


def train(config: WorldTrainConfig, workdir: str | Path, *, progress: bool = True, rebuild: bool = False) -> dict:
    """Trains (or resumes) one phase of the world model; returns the last validation record. `rebuild`: see
    `load_data`."""
    from dreamnav_jax.coarse.fov import with_fitted_camera

    dp = sharding.DataParallel(config.parallel, config.batch_size)  # a batch that cannot split: refused first
    config = with_fitted_camera(config, progress=progress)  # recorded with the run: the camera it was trained with
    run = training.open_run(config, workdir, RESUMABLE_FIELDS)
    vae = load_vae(config)
    check_vae(run.workdir, vae, write=True)
    train_index, val_index, images, latents = load_data(config, vae, progress=progress, rebuild=rebuild)
    if run.latest_step is None and (config.world.phase == "finetune" or config.pretrained):
        graphdef, params = pretrained_params(config)
    else:
        graphdef, params = build(config)
    optimizer, fns = functions_for(config, graphdef, params, vae.scaling_factor)
    fresh = {"params": params, "opt_state": optimizer.init(params)}
    if config.ema_decay is not None:
        fresh["ema"] = jax.tree.map(jnp.array, params)  # a copy, not shared buffers
    state = dp.place_state(fresh)
    state, start = training.resume(run, state)
    rng = np.random.default_rng(config.seed)
    val_rows = np.sort(rng.choice(len(val_index), size=min(config.val_pairs, len(val_index)), replace=False))
    source = loader.PairSource(train_index, images, latents=latents)
    val_source = loader.PairSource(val_index, images, latents=latents)
    keep = ("src_rgb", "tgt_latent", "heading_deg", "range_m") + (("src_latent",) if config.self_pair_fraction else ())
    batches = (dp.place_batch({k: batch[k] for k in keep})
               for batch in loader.train_batches(source, config.batch_size, seed=config.seed, start_step=start,
                                                 part=dp.part))
    key = jax.random.key(config.seed)
    frozen = None if config.rgb_loss is None else load_frozen(config.rgb_loss, vae.graphdef, vae.params)
    frozen = None if frozen is None else sharding.place(frozen, jax.tree.map(lambda _: dp.replicated, frozen))

    def one_step(state, batch, extra):
        step, frozen = extra
        params, opt_state, m = fns.train_step(state["params"], state["opt_state"], batch, jax.random.fold_in(key, step),
                                              frozen)
        new = {"params": params, "opt_state": opt_state}
        if "ema" in state:
            new["ema"] = ema_update(state["ema"], params, config.ema_decay, step)
        return new, m

    compiled = dp.step(one_step, compiles.train_step_options(config.steps))

    def step_fn(state, batch, step):
        return compiled(state, batch, (np.int32(step), frozen))

    def validate_fn(state):
        return {"val_loss": validation_loss(fns, state.get("ema", state["params"]), val_source, val_rows,
                                            config.batch_size, config.seed + 1, dp,
                                            compiles.short_run_options(config.steps))}

    return training.train_run(run, config, state, start, step_fn, batches, validate_fn, CURVES, progress=progress)[1]


def ema_update(ema, params, decay: float, step):
    """The moving average after `step` (0-based): decay warmed up as min(decay, (1 + step) / (10 + step)), so the
    early, far-from-trained weights leave it quickly."""
    d = jnp.minimum(decay, (1.0 + step) / (10.0 + step))
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)


def load_trained(config: WorldTrainConfig, workdir: str | Path):
    """(graphdef, params) of the newest checkpoint of a world-model run (its moving average when the run keeps one:
    what sampling uses); refuses another config's run."""
    from dreamnav_jax.coarse.fov import with_fitted_camera

    config = with_fitted_camera(config)  # as training filled it in
    workdir = Path(workdir)
    manager = checkpoints.checkpoint_manager(workdir)
    training.check_same_run(config, workdir, manager.latest_step(), EVALUABLE_FIELDS, purpose="evaluate")
    check_vae(workdir, load_vae(config))
    graphdef, params = build(config)
    key = "params" if config.ema_decay is None else "ema"
    restored = checkpoints.restore_latest(manager, {key: params})
    if restored is None:
        raise UserError(f"no checkpoint in {workdir / 'checkpoints'}; train first (dreamnav train-world)")
    return graphdef, restored[0][key]
