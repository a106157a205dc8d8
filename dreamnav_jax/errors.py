"""Errors a user can cause. The CLI prints them as one clear message, without a traceback. `check_fields`: the\ntype and range check of a config dataclass, called by each config class and when an experiment file is loaded."""

import dataclasses
import os
from typing import Any


class UserError(Exception):
    """A mistake in a user's input (a file, an argument): the message names it and says what is wrong."""


class DataError(UserError):
    """A data root, image, JSON file or label that does not follow the PairUAV format."""


# numeric fields (by name, in any config) that must be at least 1, or at least 0: checked at load, before any work
AT_LEAST_ONE = ("batch_size", "log_every", "eval_every", "checkpoint_every", "max_keypoints", "image_px", "size_px",
                "supersample", "val_pairs", "val_images", "episodes", "max_steps", "ddim_steps", "patch_px",
                "num_train_steps", "layers_per_block", "num_heads", "norm_num_groups", "num_tokens", "rank",
                "batch_pairs", "denoise_draws", "lattice_k")
AT_LEAST_ZERO = ("steps", "warmup_steps", "weight_decay", "val_buildings", "pairs", "pictures", "bootstrap")
POSITIVE = ("learning_rate",)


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
            if field.name in AT_LEAST_ONE and value < 1:
                raise UserError(f"{source}: {name}={value!r} is not allowed: it must be at least 1")
            if field.name in AT_LEAST_ZERO and value < 0:
                raise UserError(f"{source}: {name}={value!r} is not allowed: it must be at least 0")
            if field.name in POSITIVE and not value > 0:
                raise UserError(f"{source}: {name}={value!r} is not allowed: it must be greater than 0")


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
