"""The world model's autoencoder: trained here on the synthetic images (no pretrained VAE can be had), then
frozen. Its latents are cached per image for the diffusion model.

    dreamnav train-vae --config experiments/synth_vae.py

Loss: L1 + L2 reconstruction plus a small KL term (Stable Diffusion's weight of 1e-6 on per-image sums).
Validation reports PSNR and SSIM of the reconstruction of held-out images against a blurred copy (the
images averaged over the latent grid's cells). At the end, the latent scaling factor (1 / the standard
deviation of the training latents, as SD chose its 0.18215) is written to `<workdir>/latent_scale.json`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from dreamnav_jax import checkpoints, compiles, optim, run_log, sharding, training
from dreamnav_jax.data import loader
from dreamnav_jax.data.images import image_cache, to_signed_unit
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.fileio import cached_rows, read_json, write_text_atomic
from dreamnav_jax.models import convert
from dreamnav_jax.models.vae import VAE, VAEConfig, kl_divergence, sample_posterior
from dreamnav_jax.pairuav import dataset, splits
from dreamnav_jax.refine import image_similarity

SCALE_RECORD = "latent_scale.json"


@dataclasses.dataclass(frozen=True)
class VAETrainConfig:
    name: str
    data_root: str
    vae: VAEConfig = VAEConfig()
    image_px: int = 64
    train_split: str = "train"
    val_buildings: int = 2  # held out, as Stage I's (the same buildings)
    batch_size: int = 16
    steps: int = 1000
    learning_rate: float = 1e-3
    warmup_steps: int = 50
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    kl_weight: float = 1e-6  # on per-image sums, as Stable Diffusion's
    seed: int = 0
    log_every: int = 10
    eval_every: int = 250
    checkpoint_every: int = 250
    val_images: int = 64
    parallel: sharding.ParallelConfig = sharding.ParallelConfig()  # devices and hosts (batch_size is global)
    # a pretrained autoencoder to start from: SD-1.5's `vae/diffusion_pytorch_model.safetensors` or its single
    # file (`models.convert`); with steps=0 the run imports it as it is: validates once, checkpoints step 0
    init_from: str | None = None

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.steps < 0 or (self.steps == 0 and not self.init_from):
            raise UserError(f"VAETrainConfig.steps={self.steps}: train at least one step, or set init_from to "
                            "pretrained weights to import as they are (steps=0)")
        if self.image_px % self.vae.downsample_factor:
            raise UserError(f"VAETrainConfig.image_px={self.image_px} is not a multiple of the VAE's downsampling "
                            f"factor {self.vae.downsample_factor}")


RESUMABLE_FIELDS = ("steps", "data_root", "log_every", "eval_every", "checkpoint_every", "val_images", "init_from",
                    "parallel")
CURVES = {"train_keys": {"loss": "loss", "loss_l1": "L1", "loss_kl": "KL (weighted)"},
          "val_keys": {"psnr_db": "validation PSNR (dB)", "ssim": "validation SSIM"}}


def image_rows(index: dataset.PairIndex) -> np.ndarray:
    """The image rows (of `index.images`) that the pairs of `index` use, sorted."""
    return np.unique(np.concatenate([index.image_a, index.image_b]))


def vae_loss(model: VAE, images, key, kl_weight: float):
    """(loss, parts) of a batch of images (B, H, W, 3) in [−1, 1]."""
    mean, logvar = model.encode(images)
    recon = model.decode(sample_posterior(key, mean, logvar))
    l1 = jnp.mean(jnp.abs(recon - images))
    l2 = jnp.mean((recon - images) ** 2)
    kl = kl_weight * jnp.mean(kl_divergence(mean, logvar)) / images[0].size  # per element, like the others
    return l1 + l2 + kl, {"loss_l1": l1, "loss_l2": l2, "loss_kl": kl}


def make_functions(graphdef, optimizer, kl_weight: float):
    @jax.jit
    def train_step(params, opt_state, images_uint8, key):
        images = to_signed_unit(images_uint8)
        (loss, parts), grads = jax.value_and_grad(
            lambda p: vae_loss(nnx.merge(graphdef, p), images, key, kl_weight), has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads),
                                                                **parts}

    return train_step


@nnx.jit
def _decode_mean(model: VAE, images):
    return jnp.clip(model.decode(model.encode(images)[0]), -1.0, 1.0)


@nnx.jit
def _moments(model: VAE, images):
    return jnp.concatenate(model.encode(images), axis=-1)


def reconstruct(graphdef, params, images):
    """The posterior mean's decoding of images (B, H, W, 3) in [−1, 1], clipped: the VAE's best copy of them."""
    return _decode_mean(nnx.merge(graphdef, params), images)


def validate(graphdef, params, images_uint8, factor: int, batch_size: int) -> dict:
    """PSNR / SSIM of the reconstruction of the given images, and of their blurred copies (the floor)."""
    scores = {"psnr_db": [], "ssim": [], "blur_psnr_db": [], "blur_ssim": []}
    for start in range(0, len(images_uint8), batch_size):
        images = to_signed_unit(images_uint8[start:start + batch_size])
        recon = reconstruct(graphdef, params, images)
        blurred = image_similarity.blurred_copy(images, factor)
        scores["psnr_db"].append(image_similarity.psnr_db(recon, images))
        scores["ssim"].append(image_similarity.ssim(recon, images))
        scores["blur_psnr_db"].append(image_similarity.psnr_db(blurred, images))
        scores["blur_ssim"].append(image_similarity.ssim(blurred, images))
    return {k: float(np.mean(np.concatenate([np.asarray(v) for v in vs]))) for k, vs in scores.items()}


def init_state(config: VAETrainConfig, *, pretrained: bool = False):
    """(graphdef, params, optimizer, opt_state) of a fresh VAE; `pretrained` loads `config.init_from`."""
    model = VAE(config.vae, nnx.Rngs(config.seed))
    if pretrained and config.init_from:
        report = convert.load_weights(model, config.init_from, kind="vae")
        print(f"the VAE starts from {config.init_from}: {convert.describe(report)}")
    graphdef, params = nnx.split(model)
    optimizer = optim.make_optimizer(params, learning_rate=config.learning_rate, warmup_steps=config.warmup_steps,
                                        steps=config.steps, weight_decay=config.weight_decay,
                                        grad_clip=config.grad_clip)
    return graphdef, params, optimizer, optimizer.init(params)


def latent_scale(graphdef, params, images_uint8, *, seed: int = 0, batch_size: int = 32) -> float:
    """1 / the standard deviation of posterior samples of the images' latents."""
    model = nnx.merge(graphdef, params)
    samples = []
    for i, start in enumerate(range(0, len(images_uint8), batch_size)):
        mean, logvar = jnp.split(_moments(model, to_signed_unit(images_uint8[start:start + batch_size])), 2, axis=-1)
        samples.append(np.asarray(sample_posterior(jax.random.key(seed + i), mean, logvar)))
    return float(1.0 / np.std(np.concatenate(samples)))


def train(config: VAETrainConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """Trains (or resumes) the autoencoder; returns the last validation record."""
    dp = sharding.DataParallel(config.parallel, config.batch_size)  # a batch that cannot split: refused first
    run = training.open_run(config, workdir, RESUMABLE_FIELDS)
    index = dataset.load_index(config.data_root, config.train_split, progress=progress)
    train_index, val_index = splits.split_by_building(index, val_buildings=config.val_buildings)
    images = image_cache(index, config.image_px, progress=progress)
    train_rows, val_rows = image_rows(train_index), image_rows(val_index)
    rng = np.random.default_rng(config.seed)
    val_rows = np.sort(rng.choice(val_rows, size=min(config.val_images, len(val_rows)), replace=False))
    val_images = np.asarray(images[val_rows])

    graphdef, params, optimizer, opt_state = init_state(config, pretrained=run.latest_step is None)
    train_step = make_functions(graphdef, optimizer, config.kl_weight)
    state = dp.place_state({"params": params, "opt_state": opt_state})
    state, start = training.resume(run, state)
    batches = (dp.place_batch({"image": batch["image"]}) for batch in
               loader.train_batches(loader.ImageSource(images, train_rows), config.batch_size, seed=config.seed,
                                    start_step=start, part=dp.part))
    key = jax.random.key(config.seed)

    def one_step(state, batch, step):
        params, opt_state, m = train_step(state["params"], state["opt_state"], batch["image"],
                                          jax.random.fold_in(key, step))
        return {"params": params, "opt_state": opt_state}, m

    compiled = dp.step(one_step, compiles.train_step_options(config.steps))

    def step_fn(state, batch, step):
        return compiled(state, batch, np.int32(step))

    def validate_fn(state):
        return validate(graphdef, sharding.to_local(state["params"]), val_images, config.vae.downsample_factor,
                        config.batch_size)

    if config.steps == 0:  # imported as it is: one validation, checkpoint 0
        last_val = validate_fn(state)
        if run.latest_step is None:
            if sharding.is_main_process():
                run_log.append_log(run.log_path, {"kind": "val", "step": 0, **last_val})
            checkpoints.save_checkpoint(run.manager, 0, state)
            run.manager.wait_until_finished()
    else:
        state, last_val = training.train_run(run, config, state, start, step_fn, batches, validate_fn, CURVES,
                                             progress=progress)
    scale_rows = train_rows[np.linspace(0, len(train_rows) - 1, min(256, len(train_rows))).astype(int)]
    scale = config.vae.scaling_factor or latent_scale(graphdef, sharding.to_local(state["params"]),
                                                      np.asarray(images[scale_rows]), seed=config.seed)
    if sharding.is_main_process():
        write_text_atomic(run.workdir / SCALE_RECORD, json.dumps({"scaling_factor": scale,
                                                                  "step": run.manager.latest_step()}) + "\n")
    sharding.sync("train-vae: scale written")
    return {**last_val, "scaling_factor": scale}


@dataclasses.dataclass(frozen=True)
class TrainedVAE:
    graphdef: object
    params: object
    scaling_factor: float
    config: VAETrainConfig
    workdir: Path
    step: int

    def record(self) -> dict:
        """What a world-model run records of the VAE it was trained on."""
        return {"vae_workdir": str(Path(self.workdir).resolve()), "step": self.step,
                "scaling_factor": self.scaling_factor}


def load_trained(config: VAETrainConfig, workdir: str | Path) -> TrainedVAE:
    """The newest checkpoint of a VAE run and its latent scale; refuses another config's run."""
    workdir = Path(workdir)
    manager = checkpoints.checkpoint_manager(workdir)
    training.check_same_run(config, workdir, manager.latest_step(), RESUMABLE_FIELDS + ("batch_size",),
                            purpose="evaluate")
    graphdef, params, _, _ = init_state(config)
    restored = checkpoints.restore_latest(manager, {"params": params})
    scale_path = workdir / SCALE_RECORD
    if restored is None or not scale_path.is_file():
        raise UserError(f"no finished VAE in {workdir} (checkpoints and {SCALE_RECORD}); train it first "
                        "(dreamnav train-vae)")
    record = read_json(scale_path, what="the VAE's latent scale record")
    try:
        scale, scale_step = float(record["scaling_factor"]), int(record["step"])
    except (KeyError, TypeError, ValueError) as e:
        raise UserError(f"{scale_path} is damaged ({type(e).__name__}: {e}); delete it and rerun train-vae") from None
    if scale_step != restored[1]:
        raise UserError(f"{scale_path} was measured at step {scale_step}, the newest checkpoint is step {restored[1]} "
                        "(an extended run that did not finish): finish it with train-vae")
    return TrainedVAE(graphdef, restored[0]["params"], scale, config, workdir, restored[1])


def latent_cache(vae: TrainedVAE, index: dataset.PairIndex, *, progress: bool = True,
                 batch_size: int = 32, rebuild: bool = False) -> np.ndarray:
    """The posterior moments (mean ‖ logvar) of every image of `index.images`: (I, h, w, 2·latent_channels)
    float32, memory-mapped; cached in the VAE's run folder per split, image list and checkpoint (resumable after a
    kill: `fileio.cached_rows`). A damaged cache is said so and built again, as on `rebuild` (the image cache under
    it is the caller's to rebuild: `refine.train.load_data` does)."""
    # keyed on the image list with each file's size and time: an image edited in place gets new latents
    key = f"{index.images_digest}:{index.image_files_digest()}"
    short = hashlib.sha1(key.encode()).hexdigest()[:12]
    path = vae.workdir / f"latents-{index.split}-{short}-step{vae.step}.npy"
    side = vae.config.image_px // vae.config.vae.downsample_factor
    shape = (len(index.images), side, side, 2 * vae.config.vae.latent_channels)
    model = nnx.merge(vae.graphdef, vae.params)
    images = []  # the image cache, opened only when latents are built

    def fill(rows):
        if not images:
            images.append(image_cache(index, vae.config.image_px, progress=progress))  # load_data rebuilt it
        return np.concatenate([np.asarray(_moments(model, to_signed_unit(images[0][rows[start:start + batch_size]])))
                               for start in range(0, len(rows), batch_size)])

    return cached_rows(path, shape, np.float32, fill, key=f"{key}:step{vae.step}", desc=f"latents {index.split}",
                       progress=progress, rebuild=rebuild, chunk_rows=16 * batch_size)
