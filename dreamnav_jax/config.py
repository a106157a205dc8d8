"""Experiment configs as code: load an experiment file, override fields by dotted path, record and compare.

An experiment file is a Python module with `get_config()` returning a frozen dataclass (Stage I's
`coarse.train.TrainConfig`, and later Stage II's), nested dataclasses inside. A run folder keeps
`config.json` (`write_record`), and resuming compares the new config with it field by field
(`differences`), so a run never continues under another recipe.

    config = load_experiment("experiments/synth_demo.py", overrides=["coarse.cues.tau=0.3", "steps=50"])
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import importlib.util
import inspect
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.fileio import check_plain_name, read_json, write_text_atomic

RECORD_NAME = "config.json"


def load_experiment(path: str | os.PathLike, *, overrides: Sequence[str] = (), **fields):
    """The config of an experiment file (a module with `get_config()`).

    `fields` replace top-level fields (a value of None keeps the file's); `overrides` are then applied
    as "dotted.path=value" assignments (`apply_overrides`).
    """
    path = Path(path)
    if not path.is_file():
        raise UserError(f"experiment config {path} does not exist")
    spec = importlib.util.spec_from_file_location(f"experiment_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SystemExit as e:  # exiting 0 would look like success having done nothing
        raise UserError(f"experiment config {path} called sys.exit({e.code!r}) while loading; a config file "
                        "defines get_config() and does nothing else") from None
    except Exception as e:  # a user's config file: say which file broke, and how
        raise UserError(f"experiment config {path} failed to load: {type(e).__name__}: {e}") from None
    if not hasattr(module, "get_config"):
        raise UserError(f"experiment config {path} defines no get_config()")
    # a file whose get_config takes the data root derives paths from it (e.g. the workdirs of the runs it reads)
    data_root = fields.get("data_root")
    takes_root = data_root is not None and "data_root" in inspect.signature(module.get_config).parameters
    try:
        config = module.get_config(data_root=data_root) if takes_root else module.get_config()
    except UserError as e:  # a config class's own check: say which file made it
        raise UserError(f"experiment config {path}: {e}") from None
    except SystemExit as e:
        raise UserError(f"experiment config {path}: get_config() called sys.exit({e.code!r})") from None
    except Exception as e:  # e.g. a field name that does not exist (TypeError)
        raise UserError(f"experiment config {path}: get_config() failed: {type(e).__name__}: {e}") from None
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        what = f"the class {config.__name__}" if isinstance(config, type) else f"a {type(config).__name__}"
        raise UserError(f"experiment config {path}: get_config() returned {what}, not a config (an instance of a "
                        "config dataclass, e.g. TrainConfig(name=..., data_root=...))")
    unknown = {k for k, v in fields.items() if v is not None} - {f.name for f in dataclasses.fields(config)}
    if unknown:
        raise UserError(f"unknown config field(s) {sorted(unknown)} for {path}")
    config = dataclasses.replace(config, **{k: v for k, v in fields.items() if v is not None})
    config = apply_overrides(config, overrides, source=str(path))
    check_fields(config, f"experiment config {path}")
    if isinstance(getattr(config, "name", None), str):  # runs and outputs are named by it
        check_plain_name(config.name, f"experiment config {path}: name")
    return config



def apply_overrides(config, assignments: Iterable[str], *, source: str = "the config"):
    """The config with the "dotted.path=value" assignments applied (a later one to the same field wins).

    The value is read as a Python literal (`0.3`, `True`, `(8, 16)`, `None`, `'text'`) or, failing
    that, as a bare string, and must fit the field's current value: an int field takes an int, a float
    field an int or a float, a tuple field a list or tuple, a string field any text. Each nested
    dataclass is rebuilt once with all of its assignments (`dataclasses.replace`), so its own checks
    (`__post_init__`) run on the whole change: fields that must agree (a UNet's widths and its attention
    flags) can be changed together.
    """
    tree: dict = {}
    for assignment in assignments:
        if "=" not in assignment:
            raise UserError(f"override {assignment!r} is not of the form dotted.field=value")
        dotted, text = (s.strip() for s in assignment.split("=", 1))
        names = dotted.split(".")
        node = tree
        for name in names[:-1]:
            if not isinstance(node.get(name), dict):
                node[name] = {}
            node = node[name]
        node.pop(names[-1], None)  # re-inserted: a later assignment wins, in its own place
        node[names[-1]] = (text, dotted)
    return _apply(config, tree, source, "")


def _apply(node, tree: dict, source: str, path: str):
    if not dataclasses.is_dataclass(node):
        raise UserError(f"override {path}.{next(iter(tree))}: {path} is a {type(node).__name__}, not a config section")
    known = {f.name: f for f in dataclasses.fields(node)}
    changes = {}
    for name, sub in tree.items():
        dotted = sub[1] if isinstance(sub, tuple) else f"{path}.{name}".lstrip(".")
        if name not in known:
            raise UserError(f"override {dotted}: {type(node).__name__} of {source} has no field {name!r} "
                            f"(it has {', '.join(sorted(known))})")
        current = getattr(node, name)
        if isinstance(sub, dict):
            changes[name] = _apply(current, sub, source, f"{path}.{name}".lstrip("."))
        else:
            changes[name] = _parse(sub[0], current, str(known[name].type), dotted)
    try:
        return dataclasses.replace(node, **changes)
    except UserError as e:
        raise UserError(f"overrides of {path or type(node).__name__} ({source}): {e}") from None


def _parse(text: str, current: Any, annotation: str, dotted: str):
    if dataclasses.is_dataclass(current):
        raise UserError(f"override {dotted}: a config section; set one of its fields ({dotted}.FIELD=value)")
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text  # a bare word: a string
    if value is None:
        if current is None or "None" in annotation:
            return None
        raise UserError(f"override {dotted}: None is not allowed here (the field holds {current!r})")
    if isinstance(current, bool):
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if isinstance(value, bool):
            return value
    elif isinstance(current, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(current, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(current, str):
        return text if not isinstance(value, str) else value
    elif isinstance(current, tuple):
        kinds = {type(v) for v in current}
        if isinstance(value, (list, tuple)) and (len(kinds) != 1 or all(_fits(v, next(iter(kinds))) for v in value)):
            return tuple(value)
    elif current is None:  # an unset field: its annotation says what it takes ("int | None", "str | None")
        wanted = [kind for name, kind in (("int", int), ("float", float), ("str", str), ("tuple", tuple))
                  if re.search(rf"\b{name}\b", annotation)]
        if not wanted or any(_fits(value, kind) for kind in wanted):
            return tuple(value) if isinstance(value, list) else (float(value) if wanted == [float] else value)
        if str in wanted:
            return text
        raise UserError(f"override {dotted}={text}: the field takes {annotation}")
    raise UserError(f"override {dotted}={text}: needs a {type(current).__name__} like the current {current!r}")


def derive(section, where: str, **values):
    """`section` (a dataclass) with its unset (None) fields set to `values`, which another config owns.

    A field already set to a different value is a UserError naming `where`: one source of truth.
    """
    clash = {k: getattr(section, k) for k, v in values.items() if getattr(section, k) not in (None, v)}
    if clash:
        raise UserError(f"{where} sets {', '.join(f'{k}={v!r}' for k, v in clash.items())}, but the stage derives "
                        f"{', '.join(f'{k}={values[k]!r}' for k in clash)}; leave them unset (None)")
    return dataclasses.replace(section, **values)


def _fits(value, kind: type) -> bool:
    """Whether an override's value fits a field of type `kind` (an int fits a float field, a bool no number)."""
    if isinstance(value, bool):
        return kind is bool
    if kind is float:
        return isinstance(value, (int, float))
    if kind is tuple:
        return isinstance(value, (list, tuple))
    return isinstance(value, kind)


def to_record(config) -> dict:
    """The config as JSON-ready nested dicts (tuples become lists), with each section's class name."""

    def convert(value):
        if dataclasses.is_dataclass(value):
            return {"__class__": type(value).__name__,
                    **{f.name: convert(getattr(value, f.name)) for f in dataclasses.fields(value)}}
        if isinstance(value, (list, tuple)):
            return [convert(v) for v in value]
        if isinstance(value, os.PathLike):
            return os.fspath(value)
        return value

    try:
        return json.loads(json.dumps(convert(config)))
    except TypeError as e:  # a value JSON cannot hold (a user's experiment file may put anything in)
        raise UserError(f"config {type(config).__name__} cannot be recorded as JSON: {e}") from None


def write_record(workdir: str | os.PathLike, config) -> Path:
    """Writes `<workdir>/config.json`, atomically; returns its path. A record of another config class there (the
    folder of another command's run) is refused, not overwritten: its run checks and resumes by it."""
    path = Path(workdir) / RECORD_NAME
    if path.is_file():
        existing = read_json(path, what=f"the config record of the run in {path.parent}")
        existing = existing.get("__class__") if isinstance(existing, dict) else None
        if existing is not None and existing != type(config).__name__:
            raise UserError(f"{path} records a {existing} (another command's run); give this {type(config).__name__} "
                            "its own --workdir")
    write_text_atomic(path, json.dumps(to_record(config), indent=2) + "\n")
    return path


def read_record(workdir: str | os.PathLike) -> dict | None:
    """The config record of a run folder, or None if it has none."""
    path = Path(workdir) / RECORD_NAME
    if not path.is_file():
        return None
    record = read_json(path, what=f"the config record of the run in {path.parent}")
    if not isinstance(record, dict):
        raise UserError(f"{path} holds a {type(record).__name__}, not the object of a config record (the run in "
                        f"{path.parent}); remove it only if that folder holds no run you want")
    return record


def from_record(record: dict, cls: type, *, where: str = "the record"):
    """The config of class `cls` a `to_record` record describes: nested sections built as their classes (an optional
    section, `X | None`, by the class name the record gives it), lists made tuples again, fields the record lacks
    (recorded before they existed) at their defaults. A record of another class, or fields the class lacks, is a
    UserError naming `where`."""
    import typing

    def build(value, kind, dotted):
        if not isinstance(value, dict):
            raise UserError(f"{where}: {dotted or 'the record'} is not a section (an object)")
        if value.get("__class__", kind.__name__) != kind.__name__:
            raise UserError(f"{where}: {dotted or 'the record'} is a {value['__class__']}, not a {kind.__name__}")
        hints = typing.get_type_hints(kind)
        names = {f.name for f in dataclasses.fields(kind)}
        unknown = sorted(set(value) - names - {"__class__"})
        if unknown:
            raise UserError(f"{where}: {kind.__name__} has no field(s) {unknown} (a record of another version?)")
        try:
            built = kind(**{name: convert(v, hints[name], f"{dotted}.{name}" if dotted else name)
                            for name, v in value.items() if name != "__class__"})
        except TypeError as e:  # a required field missing from the record
            raise UserError(f"{where}: {dotted or 'the record'} ({kind.__name__}) cannot be built: {e}") from None
        defaulted.extend(f"{dotted + '.' if dotted else ''}{f.name}={getattr(built, f.name)!r}"
                         for f in dataclasses.fields(kind) if f.init and f.name not in value)
        return built

    def convert(value, annotation, dotted):
        classes = [a for a in (typing.get_args(annotation) or (annotation,)) if dataclasses.is_dataclass(a)]
        if isinstance(value, dict) and classes:
            named = [c for c in classes if c.__name__ == value.get("__class__", classes[0].__name__)]
            return build(value, (named or classes)[0], dotted)
        if isinstance(value, dict) and value.get("__class__") in config_classes():  # a field typed Any
            return build(value, config_classes()[value["__class__"]], dotted)
        return tuples(value)

    def tuples(value):
        return tuple(tuples(v) for v in value) if isinstance(value, list) else value

    defaulted: list[str] = []
    config = build(record, cls, "")
    said = (where, tuple(defaulted))
    if defaulted and said not in _SAID_DEFAULTS:  # a result may change with them: said, once per record and process
        _SAID_DEFAULTS.add(said)
        shown = ", ".join(defaulted[:6]) + (f" and {len(defaulted) - 6} more" if len(defaulted) > 6 else "")
        print(f"note: {where} lacks {len(defaulted)} field(s) (written before they existed, or edited): the "
              f"defaults {shown} are used", file=sys.stderr)
    return config


_SAID_DEFAULTS: set = set()


# the modules whose dataclasses are configs: what a section of a field typed Any (e.g. RGBLossConfig.predictor) can be;
# imported by name when a record needs them, so that this module stays below the layers whose configs it rebuilds
CONFIG_MODULES = ("dreamnav_jax.coarse.train", "dreamnav_jax.coarse.model", "dreamnav_jax.refine.train",
                  "dreamnav_jax.refine.autoencoder", "dreamnav_jax.refine.refine_eval", "dreamnav_jax.refine.rgb_loss",
                  "dreamnav_jax.servo")


@functools.lru_cache(maxsize=1)
def config_classes() -> dict:
    """{class name: class} of the dataclasses in `CONFIG_MODULES` and the modules they import them from."""
    out = {}
    for name in CONFIG_MODULES:
        for value in vars(importlib.import_module(name)).values():
            if isinstance(value, type) and dataclasses.is_dataclass(value):
                out.setdefault(value.__name__, value)
    return out


def load_recorded(workdir: Path, wanted, *, data_root: str | None = None, overrides=()):
    """The config a run folder recorded (`config.json`), as a `wanted` instance; `data_root` (another data set to
    evaluate on) replaces the top level's only: the runs a config names (a refine config's world model and Stage I)
    stay where they were trained. `overrides`: "dotted.path=value" assignments applied after."""
    workdir = Path(workdir)
    record = read_record(workdir)
    if record is None:
        raise UserError(f"{workdir} holds no config.json: give --config (the experiment file the run was made with), "
                        "or a --workdir of a finished run")
    if record.get("__class__") != wanted.__name__:
        raise UserError(f"{workdir}/config.json records a {record.get('__class__')}; this command needs a "
                        f"{wanted.__name__} (a run of another command?)")
    config = from_record(record, wanted, where=f"{workdir}/config.json")
    if data_root is not None:
        config = dataclasses.replace(config, data_root=data_root)
    return apply_overrides(config, overrides, source=f"{workdir}/config.json")


def defaults_record(config) -> dict:
    """Like `to_record`, but each field holds its class default (nested sections: their own defaults);
    fields without a default are left out."""
    out = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = defaults_record(value)
        elif f.default is not dataclasses.MISSING:
            out[f.name] = to_record_value(f.default)
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = to_record_value(f.default_factory())
    return out


def to_record_value(value):
    return json.loads(json.dumps(list(value) if isinstance(value, tuple) else value, default=str))


def _without_class(value):
    """A record value without the class names `to_record` writes into nested sections (`defaults_record` has none)."""
    if isinstance(value, dict):
        return {k: _without_class(v) for k, v in value.items() if k != "__class__"}
    return value


def differences(old: dict, new: dict, *, ignore: Iterable[str] = (), defaults: dict | None = None,
                prefix: str = "") -> list[str]:
    """The dotted fields whose values differ between two records, as "field: old → new" lines.

    A field absent from `old` (recorded before the field existed) counts as equal when `new` holds its
    default (`defaults`, a `defaults_record`): adding a field that keeps the old behaviour keeps old runs.
    """
    ignore, defaults = set(ignore), defaults or {}
    out = []
    for key in sorted(set(old) | set(new)):
        dotted = f"{prefix}{key}"
        if dotted in ignore:
            continue
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            sub = defaults.get(key) if isinstance(defaults.get(key), dict) else {}
            out += differences(a, b, ignore=ignore, defaults=sub, prefix=f"{dotted}.")
        elif a == "<absent>" and key in defaults and _without_class(b) == defaults[key]:
            continue  # a field (or a nested section, all at its defaults) added since the run was recorded
        elif a != b:
            out.append(f"{dotted}: {a!r} → {b!r}")
    return out
