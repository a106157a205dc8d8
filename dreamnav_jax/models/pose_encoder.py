"""The pose encoder E_p: a candidate action (heading_deg, range_m) → cross-attention tokens for the UNet.

Features (the paper's PoseRep): the heading as (cos kθ, sin kθ) for k in `heading_frequencies` (periodic,
so ±180° are one pose); the range normalised by the protocol's largest |range| (132 m), d̂, followed by
(cos π k d̂, sin π k d̂) for k in `range_frequencies`. An MLP maps them to `num_tokens` tokens, a learned
position embedding tells the tokens apart, and a LayerNorm finishes them (as the official code's 4 tokens).
"""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
from flax import nnx

from dreamnav_jax.pairuav.geometry import MAX_ABS_RANGE_M


@dataclasses.dataclass(frozen=True)
class PoseEncoderConfig:
    heading_frequencies: tuple = (1, 2, 4, 8)
    range_frequencies: tuple = (1, 2, 4, 8)
    hidden: int = 256
    num_tokens: int = 4
    token_dim: int | None = None  # None: the UNet's cross_attention_dim (the world model sets it)

    @property
    def feature_dim(self) -> int:
        return 2 * len(self.heading_frequencies) + 1 + 2 * len(self.range_frequencies)


def pose_features(heading_deg, range_m, config: PoseEncoderConfig):
    """PoseRep(p): heading_deg (B,), range_m (B,) → (B, config.feature_dim)."""
    theta = jnp.deg2rad(jnp.asarray(heading_deg, jnp.float32))[:, None]
    d = (jnp.asarray(range_m, jnp.float32) / MAX_ABS_RANGE_M)[:, None]
    k_h = jnp.asarray(config.heading_frequencies, jnp.float32)[None]
    k_d = jnp.pi * jnp.asarray(config.range_frequencies, jnp.float32)[None]
    return jnp.concatenate([jnp.cos(k_h * theta), jnp.sin(k_h * theta), d, jnp.cos(k_d * d), jnp.sin(k_d * d)], -1)


class PoseEncoder(nnx.Module):
    """(heading_deg (B,), range_m (B,)) → tokens (B, num_tokens, token_dim)."""

    def __init__(self, config: PoseEncoderConfig, rngs: nnx.Rngs):
        if config.token_dim is None:
            raise ValueError("PoseEncoderConfig.token_dim is unset; the world model sets it from the UNet")
        self.config = config
        self.linear_1 = nnx.Linear(config.feature_dim, config.hidden, rngs=rngs)
        self.linear_2 = nnx.Linear(config.hidden, config.num_tokens * config.token_dim, rngs=rngs)
        self.token_embedding = nnx.Param(0.02 * jax.random.normal(rngs.params(), (config.num_tokens, config.token_dim)))
        self.norm = nnx.LayerNorm(config.token_dim, epsilon=1e-5, use_fast_variance=False, rngs=rngs)

    def __call__(self, heading_deg, range_m):
        chex.assert_rank([heading_deg, range_m], 1)
        chex.assert_equal_shape([heading_deg, range_m])
        features = pose_features(heading_deg, range_m, self.config).astype(self.token_embedding[...].dtype)
        x = self.linear_2(nnx.silu(self.linear_1(features)))
        tokens = x.reshape(x.shape[0], self.config.num_tokens, self.config.token_dim) + self.token_embedding[...]
        return self.norm(tokens)
