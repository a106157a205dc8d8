"""Stage I: the coarse pose estimator as pure functions of (params, batch).

`CoarseConfig` picks the input (the dual-cue tensor, or the RGB pair of the paper's baseline), the
backbone (ViT or ResNet) and the angle loss (trig, eq. 5, or plain), so that every ablation row is a
config. `make_functions` returns the jitted `predict` and `train_step` over the params pytree, from a
model split once into graphdef and params (the Flax NNX functional style).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import optax
from flax import nnx

from dreamnav_jax import compiles, optim
from dreamnav_jax.coarse import cues, losses
from dreamnav_jax.config import derive
from dreamnav_jax.data.images import to_signed_unit
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.models.resnet import ResNet, ResNetConfig
from dreamnav_jax.models.vit import ViT, ViTConfig


@dataclasses.dataclass(frozen=True)
class CoarseConfig:
    inputs: str = "dual_cue"  # "dual_cue": source RGB + D-hat (5 ch); "rgb_pair": source ‖ target (6 ch)
    backbone: str = "vit"  # "vit" | "resnet"
    angle_loss: str = "trig"  # "trig" (eq. 5, heading from atan2) | "plain" (heading/180 regressed directly)
    image_px: int = 128  # model input side; images are resized to it by the loader
    # the backbones' input size, channels and outputs follow from the fields above (`build_model`)
    vit: ViTConfig = ViTConfig(variant="mu", patch_px=16)
    resnet: ResNetConfig = ResNetConfig()
    cues: cues.CueConfig = cues.CueConfig()
    # Colour augmentation of the images during training (the same draw for both images of a pair; the
    # displacement field is untouched). Unseen test campuses differ from the training ones in colour
    # and texture, and without it a model leans on the source image's appearance.
    colour_jitter: float = 0.0  # brightness ±strength·128, contrast and saturation ×(1 ± strength); 0 = off
    grey_prob: float = 0.0  # chance of a grey image
    channel_shuffle: bool = False  # a random permutation of R, G, B
    rot_weight: float = 1.0  # λ of eq. 6
    range_scale_m: float = losses.RANGE_SCALE_M  # γ of eq. 4
    # Past the paper: a second head, 211 logits over the label lattice (every label is one step difference D of
    # `geometry.legal_step_differences`), trained by cross-entropy with this weight beside eq. 6 (0: no head, the
    # paper's model). Headings have look-alikes a turn apart where a regressor averages two modes; the head's
    # softmax is a distribution over the legal labels: Stage II's prior and its candidates (`lattice_logprobs`).
    lattice_weight: float = 0.0
    # the weight of eq. 6; 0 with a lattice head: the head trained alone (the regression's outputs, which `predict`
    # still returns, are then untrained: use the head's argmax, eval-coarse's "-lattice" row)
    regression_weight: float = 1.0

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        for field, allowed in (("inputs", ("dual_cue", "rgb_pair")), ("backbone", ("vit", "resnet")),
                               ("angle_loss", ("trig", "plain"))):
            if getattr(self, field) not in allowed:
                raise UserError(f"CoarseConfig.{field}={getattr(self, field)!r} is not one of {allowed}")
        if self.lattice_weight < 0 or self.regression_weight < 0 or self.lattice_weight == self.regression_weight == 0:
            raise UserError(f"CoarseConfig: lattice_weight={self.lattice_weight} and regression_weight="
                            f"{self.regression_weight} must be >= 0 and not both 0")

    @property
    def in_channels(self) -> int:
        return 5 if self.inputs == "dual_cue" else 6

    @property
    def outputs(self) -> int:
        """The head's width: the regression's 3, then the lattice's 211 logits when it has one."""
        return OUTPUTS + (LATTICE_LABELS if self.lattice_weight > 0 else 0)


OUTPUTS = 3  # (d̂, ŝ, ĉ), or (d̂, heading/180, unused) for the plain angle loss
LATTICE_LABELS = 211  # len(geometry.legal_step_differences())


def build_model(config: CoarseConfig, seed: int = 0) -> nnx.Module:
    """The backbone, its input size, channels and outputs derived from the stage's config (one source of
    truth: a backbone config that sets them otherwise is refused)."""
    rngs = nnx.Rngs(seed)
    if config.backbone == "vit":
        return ViT(derive(config.vit, "CoarseConfig.vit", in_channels=config.in_channels, image_px=config.image_px,
                          outputs=config.outputs), rngs)
    return ResNet(derive(config.resnet, "CoarseConfig.resnet", in_channels=config.in_channels, outputs=config.outputs),
                  rngs)


def jitter_colours(key, images, *, strength: float, grey_prob: float, channel_shuffle: bool):
    """Random colour changes per leading index: images (B, ..., H, W, 3) in [0, 255] → float32, same shape.

    Every image under one index b (e.g. the source and target of pair b) gets the same draw.
    """
    chex.assert_axis_dimension(images, -1, 3)
    images = jnp.asarray(images, jnp.float32)
    batch = images.shape[0]
    per_pair = (batch,) + (1,) * (images.ndim - 1)
    k_perm, k_b, k_c, k_s, k_g = jax.random.split(key, 5)
    if channel_shuffle:
        order = jax.vmap(lambda k: jax.random.permutation(k, 3))(jax.random.split(k_perm, batch))  # (B, 3)
        images = jnp.take_along_axis(images, order.reshape(per_pair[:-1] + (3,)), axis=-1)
    uniform = lambda k, lo, hi: jax.random.uniform(k, per_pair, minval=lo, maxval=hi)  # noqa: E731
    grey = jnp.mean(images, axis=-1, keepdims=True)
    images = grey + uniform(k_s, 1 - strength, 1 + strength) * (images - grey)  # saturation
    mean = jnp.mean(images, axis=tuple(range(1, images.ndim)), keepdims=True)
    images = mean + uniform(k_c, 1 - strength, 1 + strength) * (images - mean)  # contrast
    images = images + uniform(k_b, -strength, strength) * 128.0  # brightness
    to_grey = jax.random.uniform(k_g, per_pair) < grey_prob
    images = jnp.where(to_grey, jnp.mean(images, axis=-1, keepdims=True), images)
    return jnp.clip(images, 0.0, 255.0)


def augment(config: CoarseConfig, key, batch: dict) -> dict:
    """The batch with its images colour-jittered (`jitter_colours`), or unchanged when augmentation is off."""
    if config.colour_jitter == 0 and config.grey_prob == 0 and not config.channel_shuffle:
        return batch
    pair = jnp.stack([batch["src_rgb"], batch["tgt_rgb"]], axis=1)  # (B, 2, H, W, 3)
    pair = jitter_colours(key, pair, strength=config.colour_jitter, grey_prob=config.grey_prob,
                          channel_shuffle=config.channel_shuffle)
    return {**batch, "src_rgb": pair[:, 0], "tgt_rgb": pair[:, 1]}


def model_inputs(config: CoarseConfig, batch: dict, feature_size_px=None):
    """The network's input (B, H, W, C) from a loader batch (`data.loader.PairSource` keys)."""
    if config.inputs == "rgb_pair":
        return to_signed_unit(jnp.concatenate([batch["src_rgb"], batch["tgt_rgb"]], axis=-1))
    return cues.dual_cue_batch(batch["src_rgb"], batch["kp_src"], batch["desc_src"], batch["valid_src"],
                               batch["kp_tgt"], batch["desc_tgt"], batch["valid_tgt"], config=config.cues,
                               feature_size_px=feature_size_px)


def outputs_to_pose(config: CoarseConfig, outputs):
    """(heading_deg (B,), range_m (B,)) from the head's outputs (B, config.outputs), bounded
    (`losses.decode_outputs` of the regression's first 3)."""
    return losses.decode_outputs(outputs[:, :OUTPUTS], angle_loss=config.angle_loss, scale_m=config.range_scale_m)


class CoarseFunctions(NamedTuple):
    predict: Callable  # (params, batch) -> (heading_deg (B,), range_m (B,))
    train_step: Callable  # (params, opt_state, batch, key) -> (params, opt_state, metrics)
    # (params, batch) -> log-probabilities (B, 211) over `geometry.legal_step_differences`; None without the head
    lattice_logprobs: Callable | None = None
    # (params, batch) -> (predictions (B, 2) of (heading_deg, range_m), log-probabilities (B, 211)): both heads from
    # one forward, where an evaluation wants both (a dual-cue pass is mostly its matching and splatting); None
    # without the head
    predict_and_lattice: Callable | None = None
    # the compiler options of an evaluation over many pairs (`train.predict_rows`), which jits these functions inside
    # its own top-level program (jax takes options only there): `compiles.COMPUTE_BOUND` for the dual-cue input
    evaluation_options: dict | None = None


def make_functions(config: CoarseConfig, graphdef, optimizer: optax.GradientTransformation,
                   feature_size_px=None, compute_dtype: str = "float32") -> CoarseFunctions:
    """The jitted pure functions of Stage I for a model split into `graphdef` and params. `compute_dtype`
    "bfloat16": the network runs in bfloat16 (its inputs and a cast of the float32 parameters); the cues, the
    outputs and the loss stay float32."""

    def forward(params, batch):
        inputs = model_inputs(config, batch, feature_size_px)
        chex.assert_shape(inputs, (None, config.image_px, config.image_px, config.in_channels))
        if compute_dtype != "float32":
            params, inputs = optim.cast_floating(params, compute_dtype), inputs.astype(compute_dtype)
        return nnx.merge(graphdef, params)(inputs).astype(jnp.float32)

    @jax.jit
    def predict(params, batch):
        return outputs_to_pose(config, forward(params, batch))

    @jax.jit
    def train_step(params, opt_state, batch, key):
        """One optimiser step; `key` draws the step's augmentation (fold the step number into a seed)."""
        weight = batch.get("weight", jnp.ones_like(batch["heading_deg"]))
        batch = augment(config, key, batch)

        def objective(p):
            outputs = forward(p, batch)
            loss, parts = losses.coarse_loss(outputs[:, :OUTPUTS], batch["heading_deg"], batch["range_m"], weight,
                                             angle_loss=config.angle_loss, rot_weight=config.rot_weight,
                                             scale_m=config.range_scale_m)
            if config.lattice_weight == 0:
                return config.regression_weight * loss, parts
            cross_entropy, top1 = losses.lattice_loss(outputs[:, OUTPUTS:], batch["heading_deg"], batch["range_m"],
                                                      weight)
            return (config.regression_weight * loss + config.lattice_weight * cross_entropy,
                    {**parts, "loss_lattice": cross_entropy, "lattice_top1": top1})

        (loss, parts), grads = jax.value_and_grad(objective, has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
        return params, opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads), **parts}

    @jax.jit
    def lattice_logprobs(params, batch):
        return jax.nn.log_softmax(forward(params, batch)[:, OUTPUTS:], axis=-1)

    @jax.jit
    def predict_and_lattice(params, batch):
        outputs = forward(params, batch)
        return (jnp.stack(outputs_to_pose(config, outputs), axis=1),
                jax.nn.log_softmax(outputs[:, OUTPUTS:], axis=-1))

    # a dual-cue forward is mostly matching, RANSAC and splatting, and an evaluation runs it over thousands of pairs
    options = None if config.inputs == "rgb_pair" else compiles.COMPUTE_BOUND
    if config.lattice_weight == 0:
        return CoarseFunctions(predict, train_step, evaluation_options=options)
    return CoarseFunctions(predict, train_step, lattice_logprobs, predict_and_lattice, options)
