"""Errors a user can cause. The CLI prints them as one clear message, without a traceback. `check_fields`: the
type and range check of a config dataclass, called by each config class and when an experiment file is loaded."""

import dataclasses
import os
from typing import Any


class UserError(Exception):
    """A mistake in a user's input (a file, an argument): the message names it and says what is wrong."""


class DataError(UserError):
    """A data root, image, JSON file or label that does not follow the PairUAV format."""


# numeric fields (by name, in any config) and their ranges: checked when a config is built or loaded, before any
# work. A NaN fails every range. Fields not named here are type-checked only.
AT_LEAST_ONE = ("batch_size", "log_every", "eval_every", "checkpoint_every", "max_keypoints", "image_px", "size_px",
                "supersample", "val_pairs", "val_images", "episodes", "max_steps", "ddim_steps", "patch_px",
                "num_train_steps", "layers_per_block", "num_heads", "norm_num_groups", "num_tokens", "rank",
                "batch_pairs", "denoise_draws", "lattice_k", "in_channels", "out_channels", "latent_channels",
                "hint_channels", "hidden", "token_dim", "cross_attention_dim", "groups", "buildings",
                "train_buildings", "test_buildings", "trajectories", "verify_px", "verify_hypotheses", "batch",
                "max_timestep", "outputs", "model_axis")
AT_LEAST_ZERO = ("steps", "warmup_steps", "weight_decay", "val_buildings", "pairs", "pictures", "bootstrap", "seed",
                 "test_seed", "kl_weight", "rot_weight", "weight", "noise_heading_deg", "noise_range_m",
                 "verify_min_inliers", "tree_density", "colour_jitter", "stop_heading_deg", "stop_range_m",
                 "live_init_std", "sift_contrast_threshold", "labelled_pairs", "min_shard_size")
POSITIVE = ("learning_rate", "grad_clip", "min_snr_gamma", "alpha", "sigma_px", "eps", "norm_eps",
            "transformer_norm_eps", "displacement_scale", "scaling_factor", "range_scale_m", "success_radius_m",
            "extent_m", "scene_extent_m", "cell_m", "max_distance_m", "min_distance_m")
FRACTION = ("grey_prob", "parking_share", "park_share", "eta", "tau", "ratio")  # from 0 to 1
RANGES = ((AT_LEAST_ONE, lambda v: v >= 1, "at least 1"), (AT_LEAST_ZERO, lambda v: v >= 0, "at least 0"),
          (POSITIVE, lambda v: v > 0, "greater than 0"), (FRACTION, lambda v: 0 <= v <= 1, "from 0 to 1"))


def check_fields(config, source: str, prefix: str = "") -> None:
    """Checks every field of a (nested) config dataclass against its annotation (int, float, str, bool, tuple,
    `X | None`, a config class) and the ranges above; a UserError names the field, its value and what is allowed."""
    import typing

    try:
        hints = typing.get_type_hints(type(config))
    except Exception:  # an annotation that does not evaluate here: check the values' ranges only
        hints = {}
    for field in dataclasses.fields(config):
        value, name = getattr(config, field.name), prefix + field.name
        expected = hints.get(field.name)
        if expected is not None and not _fits(value, expected):
            raise UserError(f"{source}: {name}={value!r} (a {type(value).__name__}) is not allowed: it must be "
                            f"{_describe(expected)}")
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_fields(value, source, name + ".")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            for names, allowed, words in RANGES:
                if field.name in names and not allowed(value):
                    raise UserError(f"{source}: {name}={value!r} is not allowed: it must be {words}")


def _fits(value, expected) -> bool:
    import types
    import typing

    origin = typing.get_origin(expected)
    if origin in (typing.Union, types.UnionType):
        return any(_fits(value, arm) for arm in typing.get_args(expected))
    if expected is type(None):
        return value is None
    if expected is Any or origin is typing.Literal:
        return True
    if origin is not None:  # tuple[int, ...], dict[...]: the container only
        expected = origin
    if expected is bool:
        return isinstance(value, bool)
    if expected is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if expected is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if expected is str:
        return isinstance(value, (str, os.PathLike))
    if isinstance(expected, type):
        return isinstance(value, expected)
    return True


def _describe(expected) -> str:
    import types
    import typing

    if typing.get_origin(expected) in (typing.Union, types.UnionType):
        return " or ".join(_describe(arm) for arm in typing.get_args(expected))
    if expected is type(None):
        return "None"
    return {int: "an integer", float: "a number", str: "a string", bool: "True or False",
            tuple: "a tuple, e.g. (8, 16)"}.get(expected, getattr(expected, "__name__", str(expected)))
