"""The paper's RGB pose-consistency loss L_rgb, with its gradient kept.

A frozen RGB pose predictor F_rgb (a trained Stage I run on the RGB pair, e.g. the demo's ResNet baseline
`synth_rgb_resnet_trig.py`) reads the source and the image Î decoded from the world model's predicted
clean latent x̂₀, and its predicted action is held to the conditioning pose p:
L = L_diff + λ_rgb · L_rgb, L_rgb = F_rgb's own training loss (eq. 6: the log-range term + λ · the angle
term) at the label p. The official code decodes x̂₀ under no-grad, so its L_rgb trains nothing; here the
VAE decoder and F_rgb are frozen (their weights are arguments, not trained) but differentiated through, so
the gradient reaches the pose encoder, the ControlNet and the LoRA adapters.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import nnx

from dreamnav_jax.coarse.losses import coarse_loss
from dreamnav_jax.coarse.model import model_inputs
from dreamnav_jax.data.images import from_signed_unit
from dreamnav_jax.errors import UserError, check_fields


@dataclasses.dataclass(frozen=True)
class RGBLossConfig:
    predictor: Any  # the RGB predictor's experiment (coarse.train.TrainConfig with inputs="rgb_pair")
    predictor_workdir: str
    weight: float = 0.1  # λ_rgb
    max_timestep: int = 1000  # only samples with t below it count (x̂₀ at the highest noise is a blur)

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if getattr(getattr(self.predictor, "coarse", None), "inputs", None) != "rgb_pair":
            raise UserError("RGBLossConfig.predictor must be a Stage I experiment on the RGB pair "
                            "(coarse.inputs='rgb_pair', e.g. experiments/synth_rgb_resnet_trig.py)")
        if not self.weight >= 0 or not 0 < self.max_timestep <= 1000:
            raise UserError(f"RGBLossConfig: weight={self.weight} must be >= 0 and max_timestep={self.max_timestep} "
                            "in 1..1000")


class Frozen(NamedTuple):
    """The frozen networks L_rgb differentiates through: weights (arguments of the jitted step) and their
    static graph definitions."""

    vae: Any
    predictor: Any
    vae_graphdef: Any
    predictor_graphdef: Any


def load_frozen(config: RGBLossConfig, vae_graphdef, vae_params) -> Frozen:
    """The predictor's newest checkpoint (its run checked against `config.predictor`), with the VAE's weights."""
    from dreamnav_jax.checkpoints import checkpoint_manager, restore_latest
    from dreamnav_jax.coarse.train import EVALUABLE_FIELDS, init_state
    from dreamnav_jax.training import check_same_run

    workdir = Path(config.predictor_workdir)
    manager = checkpoint_manager(workdir)
    check_same_run(config.predictor, workdir, manager.latest_step(), EVALUABLE_FIELDS, purpose="evaluate")
    graphdef, params, _, _ = init_state(config.predictor)
    restored = restore_latest(manager, {"params": params})
    if restored is None:
        raise UserError(f"RGBLossConfig.predictor_workdir={str(workdir)!r} has no checkpoint: train the RGB predictor "
                        f"first (dreamnav train-coarse --config <its experiment> --workdir {workdir})")
    return Frozen(vae_params, restored[0]["params"], vae_graphdef, graphdef)


def rgb_pose_loss(config: RGBLossConfig, frozen: Frozen, x0_scaled, scaling_factor: float, src_rgb, heading_deg,
                  range_m, timesteps, weight=None):
    """L_rgb of a batch: x0_scaled (B, h, w, C) the predicted clean latents (scaled as the diffusion model's),
    src_rgb (B, H, W, 3) uint8 sources, the conditioning pose (B,) each, timesteps (B,). Weighted mean over
    the samples with t < max_timestep (and weight > 0)."""
    decoded = nnx.merge(frozen.vae_graphdef, frozen.vae).decode(x0_scaled / scaling_factor)
    predictor_config = config.predictor.coarse
    px = predictor_config.image_px
    size = (decoded.shape[0], px, px, 3)
    pair = {"src_rgb": jax.image.resize(jnp.asarray(src_rgb, jnp.float32), size, "linear"),
            "tgt_rgb": jax.image.resize(from_signed_unit(jnp.clip(decoded, -1.0, 1.0)), size, "linear")}
    outputs = nnx.merge(frozen.predictor_graphdef, frozen.predictor)(model_inputs(predictor_config, pair))
    live = (timesteps < config.max_timestep).astype(jnp.float32)
    if weight is not None:
        live = live * weight
    loss, _ = coarse_loss(outputs, heading_deg, range_m, live, angle_loss=predictor_config.angle_loss,
                          rot_weight=predictor_config.rot_weight, scale_m=predictor_config.range_scale_m)
    return loss
