"""Stage I's training run: its config, its data, and its step plugged into the shared loop (`training.fit`).

    dreamnav train-coarse --config experiments/synth_demo.py [--workdir runs/synth_demo]

Kill it and start it again: it restores the last checkpoint and continues with the same batches
(the loader is random-access by step, and the augmentation of step k is a function of (seed, k)).
It writes into the workdir: `config.json`, `checkpoints/`, `log.jsonl` and `curves.png`.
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
from dreamnav_jax.coarse.model import CoarseConfig, build_model, make_functions
from dreamnav_jax.data import loader
from dreamnav_jax.data.features import FeatureConfig, load_features
from dreamnav_jax.data.images import image_cache
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.fileio import read_json, write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, image_files, metrics, splits


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str
    data_root: str
    coarse: CoarseConfig = CoarseConfig()
    features: FeatureConfig = FeatureConfig()
    train_split: str = "train"
    val_buildings: int = 2
    batch_size: int = 32
    steps: int = 300
    learning_rate: float = 1e-3
    warmup_steps: int = 30
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    seed: int = 0
    log_every: int = 10
    eval_every: int = 100
    checkpoint_every: int = 100
    val_pairs: int = 1024  # a fixed random subset of the validation pairs, for speed
    parallel: sharding.ParallelConfig = sharding.ParallelConfig()  # devices and hosts (batch_size is global)
    compute_dtype: str = "float32"  # "bfloat16": the network's arithmetic (GPUs); weights, optimizer and loss float32
    # a local big_vision / AugReg ViT .npz to start from (ViT backbone only; `models.vit.load_big_vision_npz`
    # widens its RGB patch embedding to the dual-cue channels). Read when a run starts, not on resume.
    init_from: str | None = None

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        optim.check_compute_dtype(self.compute_dtype, type(self).__name__)


@dataclasses.dataclass
class Data:
    """What a run reads: the split's index, its train/val parts, images at model size, features."""

    index: dataset.PairIndex
    train: dataset.PairIndex
    val: dataset.PairIndex
    images: np.ndarray | None  # None when a caller needs features only
    features: object
    feature_size_px: object


def load_data(config: TrainConfig, *, progress: bool = True, split: str | None = None, images: bool = True,
              features: bool | None = None, feature_size_px: tuple[int, int] | None = None,
              rebuild: bool = False) -> Data:
    """The data of a run; `split` picks another split than the training one (all of it, no held-out part).

    `features` defaults to what the config's inputs need; `feature_size_px` (width, height) is the size SIFT sees
    the images at (a trained run's: `feature_size_of_run`; None, their own); `images=False` skips the image cache;
    `rebuild` builds the index, image and feature caches again.
    """
    index = dataset.load_index(config.data_root, split or config.train_split, progress=progress, rebuild=rebuild)
    if split is None:
        train, val = splits.split_by_building(index, val_buildings=config.val_buildings)
    else:
        train, val = index, index
    images = image_cache(index, config.coarse.image_px, progress=progress, rebuild=rebuild) if images else None
    need_features = config.coarse.inputs == "dual_cue" if features is None else features
    features, feature_size = None, None
    if need_features:
        features = load_features(index, config.features, size_px=feature_size_px, progress=progress,
                                 rebuild=rebuild)
        sizes = np.unique(features.image_size_px, axis=0)
        if len(sizes) != 1:
            raise UserError(f"{index.pair_dir}: images of several sizes {sizes.tolist()[:3]}; features need one size")
        feature_size = jnp.asarray(sizes[0], jnp.float32)
    return Data(index, train, val, images, features, feature_size)


def init_state(config: TrainConfig, *, pretrained: bool = False):
    """(graphdef, params, optimizer, opt_state) of a fresh model; `pretrained` loads `config.init_from`."""
    model = build_model(config.coarse, config.seed)
    if pretrained and config.init_from:
        if config.coarse.backbone != "vit":
            raise UserError(f"init_from={config.init_from!r} holds ViT weights, but the backbone is {config.coarse.backbone!r}")
        from dreamnav_jax.models.vit import load_big_vision_npz

        report = load_big_vision_npz(model, config.init_from)
        print(f"initialised from {config.init_from}: {report['loaded']} arrays"
              + (f", widened {report['widened']}" if report["widened"] else "")
              + (f", resized {report['resized']}" if report["resized"] else ""))
    graphdef, params = nnx.split(model)
    optimizer = optim.make_optimizer(params, learning_rate=config.learning_rate, warmup_steps=config.warmup_steps,
                                        steps=config.steps, weight_decay=config.weight_decay,
                                        grad_clip=config.grad_clip)
    return graphdef, params, optimizer, optimizer.init(params)


# the top-level programs of `_forward_rows` without data parallelism, by key, as `DataParallel.forward` keeps its own
_FORWARDS: dict = {}
_MAX_FORWARDS = 16


def _forward_rows(fn, params, source: loader.PairSource, rows, batch_size: int, dp: sharding.DataParallel | None,
                  key, compiler_options: dict | None = None):
    """fn(params, batch) → (B, ...), or a tuple of such arrays, over `rows` of a source, in batches, padding dropped:
    (N, ...) (a tuple of them). fn runs inside one top-level jit, compiled with XLA's `compiler_options`
    (`CoarseFunctions.evaluation_options`); `key` names it in the cache of compiled forwards (one that stays the
    same from call to call)."""
    out = []
    if dp is None:
        forward = _FORWARDS.get(key)
        if forward is None:
            while len(_FORWARDS) >= _MAX_FORWARDS:  # a long session builds many models: let the oldest go
                _FORWARDS.pop(next(iter(_FORWARDS)))
            forward = _FORWARDS[key] = jax.jit(fn, compiler_options=compiler_options)
    else:
        forward = dp.forward(lambda p, batch, _: fn(p, batch), key=key, compiler_options=compiler_options)
    for batch in loader.eval_batches(source, batch_size, rows):
        keep = batch.pop("weight") > 0
        batch.pop("row", None)
        if dp is None:
            value = forward(params, {k: jnp.asarray(v) for k, v in batch.items()})
        else:
            value = forward(params, dp.place_full_batch(batch), None)
        out.append(tuple(np.asarray(v)[keep] for v in value) if isinstance(value, tuple) else np.asarray(value)[keep])
    if not out:
        return None
    return tuple(map(np.concatenate, zip(*out))) if isinstance(out[0], tuple) else np.concatenate(out)


def predict_rows(fns, params, source: loader.PairSource, rows, batch_size: int, dp: sharding.DataParallel | None = None):
    """Predictions (N, 2) of (heading_deg, range_m) for `rows` of a source, padding dropped. With `dp` (whose state
    holds `params`) each batch is split over its devices and the predictions gathered on every process."""
    out = _forward_rows(lambda p, batch: jnp.stack(fns.predict(p, batch), axis=1), params, source, rows, batch_size,
                        dp, ("predict", fns.predict), fns.evaluation_options)
    return np.zeros((0, 2)) if out is None else out


def lattice_log_probs(fns, params, source: loader.PairSource, rows, batch_size: int,
                 dp: sharding.DataParallel | None = None) -> np.ndarray:
    """The lattice head's log-probabilities (N, 211) over `geometry.legal_step_differences` for `rows` of a
    source (a run with `CoarseConfig.lattice_weight > 0`)."""
    if fns.lattice_logprobs is None:
        raise UserError("this Stage I run has no lattice head (CoarseConfig.lattice_weight = 0)")
    out = _forward_rows(fns.lattice_logprobs, params, source, rows, batch_size, dp, ("lattice", fns.lattice_logprobs),
                        fns.evaluation_options)
    return np.zeros((0, 211), np.float32) if out is None else out


def predict_and_lattice_rows(fns, params, source: loader.PairSource, rows, batch_size: int,
                             dp: sharding.DataParallel | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`predict_rows` and `lattice_log_probs` of a run with the lattice head in one pass over the cues: (predictions
    (N, 2), log-probabilities (N, 211))."""
    if fns.predict_and_lattice is None:
        raise UserError("this Stage I run has no lattice head (CoarseConfig.lattice_weight = 0)")
    out = _forward_rows(fns.predict_and_lattice, params, source, rows, batch_size, dp,
                        ("predict_and_lattice", fns.predict_and_lattice), fns.evaluation_options)
    return (np.zeros((0, 2), np.float32), np.zeros((0, 211), np.float32)) if out is None else out


def validate(fns, params, data: Data, rows, batch_size: int, dp: sharding.DataParallel | None = None) -> dict:
    source = loader.PairSource(data.val, data.images, data.features)
    gt = np.stack([data.val.heading_deg[rows], data.val.range_m[rows]], 1)
    if fns.lattice_logprobs is None:
        return metrics.summarize(predict_rows(fns, params, source, rows, batch_size, dp), gt, data.val.frame_a[rows])
    pred, log_probs = predict_and_lattice_rows(fns, params, source, rows, batch_size, dp)
    return {**metrics.summarize(pred, gt, data.val.frame_a[rows]), **metrics.lattice_summary(log_probs, gt)}


# what a resumed run may change: how long it trains, where the data lives, how often it logs and saves
RESUMABLE_FIELDS = ("steps", "data_root", "log_every", "eval_every", "checkpoint_every", "val_pairs", "parallel",
                    "compute_dtype")
# what evaluation may change besides: how many pairs a forward pass takes
EVALUABLE_FIELDS = RESUMABLE_FIELDS + ("batch_size",)
# a run's record of the size (width, height) of the images its features were taken from, which the keypoints'
# coordinates are in: what `dreamnav predict` resizes a user's image to before SIFT
INPUTS_NAME = "inputs.json"
CURVES = {"train_keys": {"loss": "loss", "loss_range": "range (eq. 4)", "loss_rot": "rotation",
                        "loss_lattice": "lattice cross-entropy"},
          "val_keys": {"mae_heading_deg": "validation MAE_H (deg)", "mae_range_m": "validation MAE_R (m)"}}


def train(config: TrainConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """Trains (or resumes) Stage I; returns the last validation metrics."""
    dp = sharding.DataParallel(config.parallel, config.batch_size)  # a batch that cannot split: refused first
    run = training.open_run(config, workdir, RESUMABLE_FIELDS)
    data = load_data(config, progress=progress)
    if config.coarse.lattice_weight > 0 and sharding.is_main_process():  # the lattice loss weighs off-lattice labels 0
        geometry.lattice_classes(data.train.heading_deg, data.train.range_m,
                                 what=f"Stage I's lattice head, on the {len(data.train)} training pairs of {config.data_root}")
    if data.feature_size_px is not None and sharding.is_main_process():
        write_text_atomic(Path(workdir) / INPUTS_NAME, json.dumps(
            {"feature_size_px": [int(v) for v in np.asarray(data.feature_size_px)]}) + "\n")
    graphdef, params, optimizer, opt_state = init_state(config, pretrained=run.latest_step is None)
    fns = make_functions(config.coarse, graphdef, optimizer, data.feature_size_px, config.compute_dtype)
    state = dp.place_state({"params": params, "opt_state": opt_state})
    state, start = training.resume(run, state)
    rng = np.random.default_rng(config.seed)
    val_rows = np.sort(rng.choice(len(data.val), size=min(config.val_pairs, len(data.val)), replace=False))
    source = loader.PairSource(data.train, data.images, data.features)
    batches = (dp.place_batch({k: v for k, v in batch.items() if k != "row"})
               for batch in loader.train_batches(source, config.batch_size, seed=config.seed, start_step=start,
                                                 part=dp.part))
    augment_key = jax.random.key(config.seed)  # step k's augmentation is a function of (seed, k), as its batch is

    def one_step(state, batch, step):
        params, opt_state, m = fns.train_step(state["params"], state["opt_state"], batch,
                                              jax.random.fold_in(augment_key, step))
        return {"params": params, "opt_state": opt_state}, m

    compiled = dp.step(one_step, compiles.train_step_options(config.steps))

    def step_fn(state, batch, step):
        return compiled(state, batch, np.int32(step))

    def validate_fn(state):
        return validate(fns, state["params"], data, val_rows, config.batch_size, dp)

    return training.train_run(run, config, state, start, step_fn, batches, validate_fn, CURVES, progress=progress)[1]


def feature_size_of_run(config: TrainConfig, workdir: Path) -> tuple[int, int] | None:
    """(width, height) a Stage I run's features were taken at, which every command that runs SIFT for it resizes an
    image to first (eval-coarse, refine-eval and predict alike): its `inputs.json`, or (a dual-cue run made before
    that record) the first image of its training split. None for a run whose model takes no features (RGB): SIFT,
    for the geometric estimate alone, then sees each image at its own size.

    A test split stored at 512 px beside 256-px training images is thereby matched at 256 px, as the model learnt."""
    if config.coarse.inputs != "dual_cue":
        return None
    record = Path(workdir) / INPUTS_NAME
    if record.is_file():
        size = read_json(record, what="the record of the run's input sizes")
        size = size.get("feature_size_px") if isinstance(size, dict) else None
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise UserError(f"{record}: feature_size_px is {size!r}, not [width, height] in whole pixels above 0 (the "
                            "size Stage I's features were taken at; `train-coarse` writes it)")
        return int(size[0]), int(size[1])
    try:
        index = dataset.load_index(config.data_root, config.train_split, progress=False)
        image = image_files.load_image(index.image_path(0))
    except UserError as e:
        raise UserError(f"{workdir} has no {INPUTS_NAME} (a run made before it was recorded), and its training data "
                        f"cannot say the size its features were taken at: {e}") from None
    return int(image.shape[1]), int(image.shape[0])


def load_trained(config: TrainConfig, workdir: str | Path, feature_size_px=None):
    """(functions, params) of the newest checkpoint in a workdir, for evaluation."""
    workdir = Path(workdir)
    manager = checkpoints.checkpoint_manager(workdir)
    training.check_same_run(config, workdir, manager.latest_step(), EVALUABLE_FIELDS, purpose="evaluate")
    graphdef, params, optimizer, opt_state = init_state(config)
    restored = checkpoints.restore_latest(manager, {"params": params})
    if restored is None:
        raise UserError(f"no checkpoint in {workdir / 'checkpoints'}; train first (dreamnav train-coarse)")
    return make_functions(config.coarse, graphdef, optimizer, feature_size_px), restored[0]["params"]
