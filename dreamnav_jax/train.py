"""The training loop of Stage I: optax, orbax checkpoints with resume, grain batches, validation, logs.

    dreamnav train-coarse --config experiments/synth_demo.py [--workdir runs/synth_demo]

Kill it and start it again: it restores the last checkpoint and continues with the same batches
(the loader is random-access by step). It writes into the workdir: `checkpoints/`, `log.jsonl` (one
JSON record per logged step and per validation), `curves.png`, and `config.txt`.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from dreamnav_jax import coarse, metrics
from dreamnav_jax.data import loader, pairuav
from dreamnav_jax.errors import UserError
from dreamnav_jax.features import FeatureConfig, load_features
from dreamnav_jax.fileio import atomic_path, write_text_atomic


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    name: str
    data_root: str
    coarse: coarse.CoarseConfig = coarse.CoarseConfig()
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
    # a local big_vision / AugReg ViT .npz to start from (ViT backbone only; `models.vit.load_big_vision_npz`
    # widens its RGB patch embedding to the dual-cue channels). Read when a run starts, not on resume.
    init_from: str | None = None


@dataclasses.dataclass
class Data:
    """What a run reads: the split's index, its train/val parts, images at model size, features."""

    index: pairuav.PairIndex
    train: pairuav.PairIndex
    val: pairuav.PairIndex
    images: np.ndarray | None  # None when a caller needs features only
    features: object
    feature_size_px: object


def load_data(config: TrainConfig, *, progress: bool = True, split: str | None = None, images: bool = True,
              features: bool | None = None) -> Data:
    """The data of a run; `split` picks another split than the training one (all of it, no held-out part).

    `features` defaults to what the config's inputs need; `images=False` skips the image cache.
    """
    index = pairuav.load_index(config.data_root, split or config.train_split, progress=progress)
    if split is None:
        train, val = pairuav.split_by_building(index, val_buildings=config.val_buildings)
    else:
        train, val = index, index
    images = loader.image_cache(index, config.coarse.image_px, progress=progress) if images else None
    need_features = config.coarse.inputs == "dual_cue" if features is None else features
    features, feature_size = None, None
    if need_features:
        features = load_features(index, config.features, progress=progress)
        sizes = np.unique(features.image_size_px, axis=0)
        if len(sizes) != 1:
            raise UserError(f"{index.pair_dir}: images of several sizes {sizes.tolist()[:3]}; features need one size")
        feature_size = jnp.asarray(sizes[0], jnp.float32)
    return Data(index, train, val, images, features, feature_size)


def make_optimizer(config: TrainConfig, params) -> optax.GradientTransformation:
    schedule = optax.warmup_cosine_decay_schedule(0.0, config.learning_rate, config.warmup_steps,
                                                  max(config.steps, config.warmup_steps + 1),
                                                  end_value=0.01 * config.learning_rate)
    decay_mask = jax.tree.map(lambda p: p.ndim > 1, params)  # kernels only, not biases, norms, embeddings' bias
    return optax.chain(optax.clip_by_global_norm(config.grad_clip),
                       optax.adamw(schedule, weight_decay=config.weight_decay, mask=decay_mask))


def _checkpoint_manager(workdir: Path):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=2, create=True)
    return ocp.CheckpointManager((workdir / "checkpoints").absolute(), options=options)


def init_state(config: TrainConfig, *, pretrained: bool = False):
    """(graphdef, params, optimizer, opt_state) of a fresh model; `pretrained` loads `config.init_from`."""
    model = coarse.build_model(config.coarse, config.seed)
    if pretrained and config.init_from:
        if config.coarse.backbone != "vit":
            raise UserError(f"init_from={config.init_from!r} holds ViT weights, but the backbone is {config.coarse.backbone!r}")
        from dreamnav_jax.models.vit import load_big_vision_npz

        report = load_big_vision_npz(model, config.init_from)
        print(f"initialised from {config.init_from}: {report['loaded']} arrays"
              + (f", widened {report['widened']}" if report["widened"] else "")
              + (f", resized {report['resized']}" if report["resized"] else ""))
    graphdef, params = nnx.split(model)
    optimizer = make_optimizer(config, params)
    return graphdef, params, optimizer, optimizer.init(params)


def restore_latest(manager, params, opt_state):
    """(params, opt_state, step) from the newest checkpoint, or None if there is none."""
    import orbax.checkpoint as ocp

    step = manager.latest_step()
    if step is None:
        return None
    target = {"params": params, "opt_state": opt_state}
    restored = manager.restore(step, args=ocp.args.StandardRestore(jax.tree.map(ocp.utils.to_shape_dtype_struct, target)))
    return restored["params"], restored["opt_state"], step


def predict_rows(fns, params, source: loader.PairSource, rows, batch_size: int):
    """Predictions (N, 2) of (heading_deg, range_m) for `rows` of a source, padding dropped."""
    out = []
    for batch in loader.eval_batches(source, batch_size, rows):
        keep = batch.pop("weight") > 0
        heading, range_m = fns.predict(params, {k: jnp.asarray(v) for k, v in batch.items()})
        out.append(np.stack([np.asarray(heading), np.asarray(range_m)], 1)[keep])
    return np.concatenate(out) if out else np.zeros((0, 2))


def validate(fns, params, data: Data, rows, batch_size: int) -> dict:
    source = loader.PairSource(data.val, data.images, data.features)
    pred = predict_rows(fns, params, source, rows, batch_size)
    gt = np.stack([data.val.heading_deg[rows], data.val.range_m[rows]], 1)
    return metrics.summarize(pred, gt, data.val.frame_a[rows])


def _append_log(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def read_log(log_path: Path) -> list[dict]:
    """The records of a run's `log.jsonl`, in order; a line that is not JSON is a UserError naming it."""
    records = []
    for number, line in enumerate(log_path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            raise UserError(f"{log_path}, line {number}: not JSON") from None
    return records


def last_validation(workdir: str | Path) -> dict:
    """The newest validation record of a run's `log.jsonl` (step, MAE_H, MAE_R, ...)."""
    log_path = Path(workdir) / "log.jsonl"
    if not log_path.is_file():
        raise UserError(f"{log_path} does not exist: the run has no validation record (train it first)")
    records = [r for r in read_log(log_path) if r.get("kind") == "val"]
    if not records:
        raise UserError(f"{log_path} holds no validation record (a run validates every eval_every steps)")
    return max(records, key=lambda r: r["step"])


def plot_curves(log_path: Path, out_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = read_log(log_path)
    train = [r for r in records if r.get("kind") == "train"]
    val = [r for r in records if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    axes[0].plot([r["step"] for r in train], [r["loss"] for r in train], label="loss")
    axes[0].plot([r["step"] for r in train], [r["loss_range"] for r in train], label="range (eq. 4)", alpha=0.7)
    axes[0].plot([r["step"] for r in train], [r["loss_rot"] for r in train], label="rotation", alpha=0.7)
    axes[0].set_yscale("log")
    axes[0].set_title("training loss")
    axes[0].legend()
    for ax, key, title in ((axes[1], "mae_heading_deg", "validation MAE_H (deg)"),
                           (axes[2], "mae_range_m", "validation MAE_R (m)")):
        ax.plot([r["step"] for r in val], [r[key] for r in val], marker="o")
        ax.set_title(title)
    for ax in axes:
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_path(out_path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)


# what a resumed run may change: how long it trains, where the data lives, how often it logs and saves
RESUMABLE_FIELDS = ("steps", "data_root", "log_every", "eval_every", "checkpoint_every", "val_pairs")


def check_same_run(config: TrainConfig, workdir: Path, latest_step: int | None) -> None:
    """Refuses to resume checkpoints that another config made (`config.txt` holds the run's config)."""
    old_path = workdir / "config.txt"
    if latest_step is None or not old_path.is_file():
        return
    field = "|".join(RESUMABLE_FIELDS)
    normal = lambda text: re.sub(rf"\b({field})=('[^']*'|\d+)", r"\1=…", text.strip())  # noqa: E731
    old, new = normal(old_path.read_text()), normal(repr(config))
    if old != new:
        differ = [token for token in old.split(", ") if token not in new.split(", ")][:4]
        raise UserError(f"{workdir} holds checkpoints (step {latest_step}) of another config; resuming them under "
                        f"this one would mix two recipes. The run's config differs in: {'; '.join(differ)}. "
                        f"Train into another workdir, or delete {workdir}.")


def train(config: TrainConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """Trains (or resumes) Stage I; returns the last validation metrics."""
    from tqdm.auto import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    manager = _checkpoint_manager(workdir)
    latest_step = manager.latest_step()
    check_same_run(config, workdir, latest_step)
    write_text_atomic(workdir / "config.txt", repr(config) + "\n")
    data = load_data(config, progress=progress)
    graphdef, params, optimizer, opt_state = init_state(config, pretrained=latest_step is None)
    fns = coarse.make_functions(config.coarse, graphdef, optimizer, data.feature_size_px)
    start = 0
    restored = restore_latest(manager, params, opt_state)
    if restored is not None:
        params, opt_state, start = restored
        print(f"resumed from the checkpoint of step {start} in {workdir / 'checkpoints'}")
    log_path = workdir / "log.jsonl"
    if log_path.exists():  # a run killed after its last checkpoint logged steps it will now redo
        kept = [line for line in log_path.read_text().splitlines() if line.strip() and json.loads(line)["step"] <= start]
        write_text_atomic(log_path, "".join(line + "\n" for line in kept))
    rng = np.random.default_rng(config.seed)
    val_rows = np.sort(rng.choice(len(data.val), size=min(config.val_pairs, len(data.val)), replace=False))
    source = loader.PairSource(data.train, data.images, data.features)
    batches = loader.train_batches(source, config.batch_size, seed=config.seed, start_step=start)
    augment_key = jax.random.key(config.seed)  # step k's augmentation is a function of (seed, k), as its batch is

    last_val: dict = {}
    wait_s = step_s = 0.0
    window_steps, window_start = 0, time.perf_counter()
    bar = tqdm(range(start, config.steps), initial=start, total=config.steps, desc=config.name, disable=not progress)
    for step in bar:
        t0 = time.perf_counter()
        batch = next(batches)
        batch = {k: jnp.asarray(v) for k, v in batch.items() if k not in ("row",)}
        t1 = time.perf_counter()
        params, opt_state, m = fns.train_step(params, opt_state, batch, jax.random.fold_in(augment_key, step))
        jax.block_until_ready(m)  # so that step time and data wait are measured apart
        t2 = time.perf_counter()
        wait_s, step_s, window_steps = wait_s + (t1 - t0), step_s + (t2 - t1), window_steps + 1
        if (step + 1) % config.log_every == 0 or step + 1 == config.steps:
            m = {k: float(v) for k, v in m.items()}
            elapsed = time.perf_counter() - window_start
            _append_log(log_path, {"kind": "train", "step": step + 1, **m, "seconds": elapsed,
                                   "images_per_s": window_steps * config.batch_size / max(elapsed, 1e-9),
                                   "data_wait_fraction": wait_s / max(wait_s + step_s, 1e-9)})
            bar.set_postfix(loss=f"{m['loss']:.3f}")
            wait_s = step_s = 0.0
            window_steps, window_start = 0, time.perf_counter()
        if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
            last_val = validate(fns, params, data, val_rows, config.batch_size)
            _append_log(log_path, {"kind": "val", "step": step + 1, **last_val})
            window_steps, window_start = 0, time.perf_counter()
        if (step + 1) % config.checkpoint_every == 0 or step + 1 == config.steps:
            import orbax.checkpoint as ocp

            manager.save(step + 1, args=ocp.args.StandardSave({"params": params, "opt_state": opt_state}))
    manager.wait_until_finished()
    if not last_val:  # nothing left to train: report where the finished run stands
        last_val = validate(fns, params, data, val_rows, config.batch_size)
    if log_path.exists():
        plot_curves(log_path, workdir / "curves.png")
    return last_val


def load_trained(config: TrainConfig, workdir: str | Path, feature_size_px=None):
    """(functions, params) of the newest checkpoint in a workdir, for evaluation."""
    workdir = Path(workdir)
    graphdef, params, optimizer, opt_state = init_state(config)
    manager = _checkpoint_manager(workdir)
    restored = restore_latest(manager, params, opt_state)
    if restored is None:
        raise UserError(f"no checkpoint in {workdir / 'checkpoints'}; train first (dreamnav train-coarse)")
    return coarse.make_functions(config.coarse, graphdef, optimizer, feature_size_px), restored[0]
