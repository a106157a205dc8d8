"""Stage I losses (paper eqs. 4–6), pure functions of predictions and labels.

Predictions are the head's raw outputs `(d̂, ŝ, ĉ)`: the log-parameterised range and the sine and
cosine of the heading. Shapes: (B,) each; labels `heading_deg` (B,) and `range_m` (B,).
"""

from __future__ import annotations

import jax.numpy as jnp

RANGE_SCALE_M = 10.0  # γ of eq. 4: ranges well below γ are near-linear, far above it logarithmic


def log_range(range_m, scale_m: float = RANGE_SCALE_M):
    """sign(d)·log(1 + |d|/γ): the regression target of eq. 4."""
    return jnp.sign(range_m) * jnp.log1p(jnp.abs(range_m) / scale_m)


def inverse_log_range(log_range_value, scale_m: float = RANGE_SCALE_M):
    """The exact inverse of `log_range`: sign(t)·γ·(exp|t| − 1), metres."""
    return jnp.sign(log_range_value) * scale_m * jnp.expm1(jnp.abs(log_range_value))


def range_loss(pred_log_range, range_m, scale_m: float = RANGE_SCALE_M):
    """Eq. 4 per sample: (d̂ − sign(d)·log(1 + |d|/γ))²."""
    return (pred_log_range - log_range(range_m, scale_m)) ** 2


def trig_loss(pred_sin, pred_cos, heading_deg):
    """Eq. 5 per sample: (ŝ − sin Δθ)² + (ĉ − cos Δθ)². Continuous across ±180°."""
    theta = jnp.deg2rad(heading_deg)
    return (pred_sin - jnp.sin(theta)) ** 2 + (pred_cos - jnp.cos(theta)) ** 2


def plain_angle_loss(pred_heading_deg, heading_deg):
    """The ablation's naive angle loss: squared error in (degrees / 180), blind to wrap-around."""
    return ((pred_heading_deg - heading_deg) / 180.0) ** 2


def heading_from_trig(pred_sin, pred_cos):
    """The heading (degrees, in (−180, 180]) reconstructed from the sine and cosine with atan2."""
    return jnp.rad2deg(jnp.arctan2(pred_sin, pred_cos))


def coarse_loss(outputs, heading_deg, range_m, *, rot_weight: float = 1.0, scale_m: float = RANGE_SCALE_M):
    """Eq. 6: mean of L_dist + λ·L_rot over the batch. outputs: (B, 3) of (d̂, ŝ, ĉ).

    Returns (loss, {'range': mean L_dist, 'rot': mean L_rot}).
    """
    l_dist = range_loss(outputs[:, 0], range_m, scale_m)
    l_rot = trig_loss(outputs[:, 1], outputs[:, 2], heading_deg)
    return jnp.mean(l_dist + rot_weight * l_rot), {"range": jnp.mean(l_dist), "rot": jnp.mean(l_rot)}
