"""Stage I losses (paper eqs. 4–6), pure functions of predictions and labels.

Predictions are the head's raw outputs `(d̂, ŝ, ĉ)`: the log-parameterised range and the sine and
cosine of the heading. Shapes: (B,) each; labels `heading_deg` (B,) and `range_m` (B,).
"""

from __future__ import annotations

import chex
import jax.numpy as jnp

from dreamnav_jax.pairuav.geometry import MAX_ABS_RANGE_M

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


ANGLE_LOSSES = ("trig", "plain")


def coarse_loss(outputs, heading_deg, range_m, weight=None, *, angle_loss: str = "trig", rot_weight: float = 1.0,
                scale_m: float = RANGE_SCALE_M):
    """Eq. 6: the weighted mean over the batch of L_dist + λ·L_rot (or its plain-angle ablation).

    outputs (B, 3): (d̂, ŝ, ĉ) for angle_loss "trig"; (d̂, heading/180, unused) for "plain".
    heading_deg, range_m (B,) labels; weight (B,) per-row weights, 0 for padding rows (default all 1),
    which then contribute neither loss nor gradient.
    Returns (loss, {"loss_range": weighted mean L_dist, "loss_rot": weighted mean L_rot}).
    """
    chex.assert_rank(outputs, 2)
    chex.assert_axis_dimension(outputs, 1, 3)
    chex.assert_equal_shape([outputs[:, 0], heading_deg, range_m])
    if angle_loss not in ANGLE_LOSSES:
        raise ValueError(f"angle_loss={angle_loss!r} is not one of {ANGLE_LOSSES}")
    weight = jnp.ones_like(outputs[:, 0]) if weight is None else jnp.asarray(weight, outputs.dtype)
    chex.assert_equal_shape([outputs[:, 0], weight])
    # a padding row's label may be NaN (an unlabelled split): zero it, or 0 · NaN would reach the gradient
    live = weight > 0
    heading_deg, range_m = jnp.where(live, heading_deg, 0.0), jnp.where(live, range_m, 0.0)
    l_dist = range_loss(outputs[:, 0], range_m, scale_m)
    if angle_loss == "trig":
        l_rot = trig_loss(outputs[:, 1], outputs[:, 2], heading_deg)
    else:
        l_rot = plain_angle_loss(180.0 * outputs[:, 1], heading_deg)
    total = jnp.sum(weight)
    mean = lambda per_row: jnp.sum(weight * per_row) / jnp.where(total > 0, total, 1.0)  # noqa: E731
    return mean(l_dist + rot_weight * l_rot), {"loss_range": mean(l_dist), "loss_rot": mean(l_rot)}


def lattice_loss(logits, heading_deg, range_m, weight=None):
    """The lattice head's cross-entropy: logits (B, 211) over `geometry.legal_step_differences`, labels (B,) each,
    weight (B,) (0 for padding rows; a label the protocol cannot give also counts 0). Returns (weighted mean
    cross-entropy, weighted top-1 accuracy)."""
    import optax

    from dreamnav_jax.pairuav.geometry import label_index

    chex.assert_rank(logits, 2)
    index = label_index(heading_deg, range_m)
    weight = jnp.ones_like(logits[:, 0]) if weight is None else jnp.asarray(weight, logits.dtype)
    weight = jnp.where(index >= 0, weight, 0.0)
    index = jnp.maximum(index, 0)
    per_row = optax.softmax_cross_entropy_with_integer_labels(logits, index)
    total = jnp.sum(weight)
    mean = lambda v: jnp.sum(weight * v) / jnp.where(total > 0, total, 1.0)  # noqa: E731
    return mean(per_row), mean((jnp.argmax(logits, axis=-1) == index).astype(logits.dtype))


def wrap_heading_deg(heading_deg):
    """Degrees wrapped into [−180, 180)."""
    wrapped = jnp.mod(heading_deg + 180.0, 360.0) - 180.0
    return jnp.where(wrapped >= 180.0, wrapped - 360.0, wrapped)  # float32 mod of −ε is 360: keep it out


def decode_outputs(outputs, *, angle_loss: str = "trig", scale_m: float = RANGE_SCALE_M):
    """The action (heading_deg (B,), range_m (B,)) of the head's outputs (B, 3), the inverse of the targets
    `coarse_loss` trains; headings wrapped into [−180, 180), ranges clipped to the protocol's ±132 m."""
    chex.assert_rank(outputs, 2)
    chex.assert_axis_dimension(outputs, 1, 3)
    range_m = jnp.clip(inverse_log_range(outputs[:, 0], scale_m), -MAX_ABS_RANGE_M, MAX_ABS_RANGE_M)
    if angle_loss == "trig":
        heading_deg = heading_from_trig(outputs[:, 1], outputs[:, 2])
    elif angle_loss == "plain":
        heading_deg = 180.0 * outputs[:, 1]
    else:
        raise ValueError(f"angle_loss={angle_loss!r} is not one of {ANGLE_LOSSES}")
    return wrap_heading_deg(heading_deg), range_m
