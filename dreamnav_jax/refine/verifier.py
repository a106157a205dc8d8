"""A learned verifier (past the paper): a small CNN that reads the source warped to a candidate beside the target and
says how well the candidate explains the target, as a logit. A discriminative likelihood, cheap at CPU scale: the
scorer "verify" (`refine`, the pipeline's methods "verify/all", "verify/top54", "verify/top54:posterior").

What it sees, per candidate (`candidate_inputs`): the source warped by the protocol's ground-plane homography
(`pairuav.warp`) from the candidate's best source frame under the gain scorer, with the per-channel affine that best
fits the target over the covered pixels applied (the "warp-gain" scorer's correction), the target, their difference
and the warp's coverage: (S, S, 10). The plane's warp cannot explain a tower's parallax or what the source never saw;
the verifier can learn where those residuals lie and what they look like, from training buildings whose labels are
known.

Training (`train`, `dreamnav train-verifier`): for each of `train_pairs` seeded moving pairs of the training
buildings, the truth and `negatives` other labels (the `near_negatives` labels nearest the truth's step difference,
the rest drawn at random); the cross-entropy of a softmax over those candidates' logits, the truth the class. The
inputs are computed once per run (the warps dominate). Validation: the same loss and the truth's top-1 rate among its
candidates, on `val_pairs` pairs of the held-out buildings.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct

from dreamnav_jax import checkpoints, optim, training
from dreamnav_jax.batches import padded_chunks
from dreamnav_jax.data.images import image_cache, to_signed_unit
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.pairuav import dataset, geometry, splits, warp

INPUT_CHANNELS = 10  # the corrected warp (3), the target (3), their difference (3), the warp's coverage (1)


@dataclasses.dataclass(frozen=True)
class VerifierConfig:
    name: str
    data_root: str
    image_px: int = 64
    channels: tuple = (32, 64, 64, 64)  # one 3×3 stride-2 convolution each, then a mean over the grid and a linear
    hfov_deg: float | None = None  # None: fitted on the data root's training split (`coarse.fov`), recorded with the run
    train_split: str = "train"
    val_buildings: int = 2
    train_pairs: int = 600
    val_pairs: int = 48
    negatives: int = 15
    near_negatives: int = 8
    batch_size: int = 8  # pairs per step, each with its 1 + negatives candidates
    steps: int = 2000
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    flip: bool = True  # mirror a pair's inputs left to right (all its candidates together), half the time
    seed: int = 0
    log_every: int = 50
    eval_every: int = 500
    checkpoint_every: int = 500

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        if self.hfov_deg is not None:
            warp.check_hfov(self.hfov_deg, f"{type(self).__name__}.hfov_deg")
        if not 0 <= self.near_negatives <= self.negatives or self.negatives < 1 or self.negatives > 210:
            raise UserError(f"{type(self).__name__}: negatives={self.negatives} must lie in 1..210 and near_negatives="
                            f"{self.near_negatives} in 0..negatives")
        if not self.channels or any(int(c) < 1 for c in self.channels) or self.image_px < 2 ** len(self.channels):
            raise UserError(f"{type(self).__name__}: channels={self.channels} must be positive, one stride-2 layer "
                            f"each, and image_px={self.image_px} at least 2**{len(self.channels)}")
        if min(self.train_pairs, self.val_pairs, self.batch_size, self.steps) < 1 or self.batch_size > self.train_pairs:
            raise UserError(f"{type(self).__name__}: train_pairs={self.train_pairs}, val_pairs={self.val_pairs}, "
                            f"steps={self.steps} and batch_size={self.batch_size} must be >= 1, the batch no larger "
                            "than train_pairs")


RESUMABLE_FIELDS = ("steps", "data_root", "log_every", "eval_every", "checkpoint_every")
CURVES = {"train_keys": {"loss": "cross-entropy over the truth and its negatives"},
          "val_keys": {"val_loss": "validation cross-entropy", "val_top1": "truth ranked first"}}


class Verifier(nnx.Module):
    """(…, S, S, INPUT_CHANNELS) float → (…) logits: how well each candidate's corrected warp explains the target."""

    def __init__(self, channels: tuple, *, rngs: nnx.Rngs):
        widths = (INPUT_CHANNELS,) + tuple(int(c) for c in channels)
        self.convs = nnx.List([nnx.Conv(a, b, (3, 3), strides=2, rngs=rngs) for a, b in zip(widths, widths[1:])])
        self.out = nnx.Linear(widths[-1], 1, rngs=rngs)

    def __call__(self, x):
        lead = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:]).astype(jnp.float32)
        for conv in self.convs:
            x = nnx.gelu(conv(x))
        return self.out(jnp.mean(x, axis=(1, 2)))[:, 0].reshape(lead)


@struct.dataclass
class VerifierParams:
    """A trained verifier as `refine`'s params for score="verify": its weights (nnx.State) and, static, the graph
    definition and the image size it reads."""

    state: Any
    graphdef: Any = struct.field(pytree_node=False)
    image_px: int = struct.field(pytree_node=False)


def _inputs(source, target, heading_deg, range_m, source_distance_m, hfov_deg):
    corrected, valid = warp.gain_corrected_warp(source, target, heading_deg, range_m, source_distance_m,
                                                hfov_deg=hfov_deg)
    return jnp.concatenate([corrected, target, corrected - target, valid[..., None]], axis=-1)


def candidate_inputs(source, target, candidates, *, hfov_deg):
    """The verifier's inputs (K, S, S, INPUT_CHANNELS) for candidates (K, 2) (heading_deg, range_m), each warped from
    its best source frame under the gain scorer (`warp.warp_scores`), and those scores (K,). source, target
    (S, S, 3) float in [−1, 1]. Pure, jit- and vmap-able."""
    scores, frame = warp.warp_scores(source, target, candidates, hfov_deg=hfov_deg, error="gain")
    distance = warp.frame_distance(frame)
    inputs = jax.vmap(lambda c, d: _inputs(source, target, c[0], c[1], d, hfov_deg))(candidates, distance)
    return inputs, scores


def lattice_inputs(source, target, *, hfov_deg):
    """`candidate_inputs` of the 211 legal labels (`warp.lattice_labels`), the best source frames found from the
    2,916 frame pairs (`warp.lattice_best_sources`): (inputs (211, S, S, INPUT_CHANNELS), gain scores (211,))."""
    scores, distance = warp.lattice_best_sources(source, target, hfov_deg=hfov_deg, error="gain")
    labels = jnp.asarray(warp.lattice_labels())
    inputs = jax.vmap(lambda c, d: _inputs(source, target, c[0], c[1], d, hfov_deg))(labels, distance)
    return inputs, scores


def verifier_scores(params: VerifierParams, source, target, candidates=None, *, hfov_deg):
    """The verifier as a scorer (lower is better: minus its logits) of candidates (K, 2), or of the 211 legal labels
    when `candidates` is None. source, target (S, S, 3) float in [−1, 1] at `params.image_px`. Pure."""
    if candidates is None:
        inputs, _ = lattice_inputs(source, target, hfov_deg=hfov_deg)
    else:
        inputs, _ = candidate_inputs(source, target, candidates, hfov_deg=hfov_deg)
    return -nnx.merge(params.graphdef, params.state)(inputs)


def training_candidates(truth: np.ndarray, negatives: int, near: int, rng: np.random.Generator) -> np.ndarray:
    """Per pair, the truth's label index first, then `near` labels nearest it in step difference (those that exist)
    and random others, `negatives` in all: (N, 1 + negatives) indices into `warp.lattice_labels`."""
    count = len(geometry.legal_step_differences())
    out = np.empty((len(truth), 1 + negatives), np.int64)
    offsets = np.array(sorted(range(-count, count), key=lambda o: (abs(o), o))[1:])  # −1, +1, −2, +2, …
    for i, t in enumerate(truth):
        close = [int(t + o) for o in offsets if 0 <= t + o < count][:near]
        rest = rng.permutation(np.setdiff1d(np.arange(count), [t, *close]))[: negatives - len(close)]
        out[i] = np.concatenate([[t], close, rest])
    return out


@jax.jit
def _pair_inputs(sources, targets, candidates, hfov_deg):
    return jax.vmap(lambda s, t, c: candidate_inputs(to_signed_unit(s), to_signed_unit(t), c, hfov_deg=hfov_deg)[0])(
        sources, targets, candidates)


def pair_set_inputs(index, images, rows, candidates, hfov_deg: float, *, chunk: int = 8, progress: str | None = None):
    """The inputs (N, 1 + negatives, S, S, INPUT_CHANNELS) float16 of `rows` of an index with candidate label indices
    (N, 1 + negatives): what a run trains and validates on."""
    from tqdm.auto import tqdm

    labels = warp.lattice_labels()
    out = None
    for part, pad in tqdm(padded_chunks(len(rows), chunk), total=-(-len(rows) // chunk), desc=progress,
                          disable=progress is None, leave=False):
        batch = np.asarray(_pair_inputs(jnp.asarray(images[index.image_a[rows[pad]]]),
                                        jnp.asarray(images[index.image_b[rows[pad]]]),
                                        jnp.asarray(labels[candidates[pad]]), jnp.float32(hfov_deg)))
        if out is None:
            out = np.empty((len(rows),) + batch.shape[1:], np.float16)
        out[part] = batch[: len(part)]
    return out


def _cross_entropy(logits):
    """Mean over pairs of the softmax cross-entropy with the truth at index 0; logits (B, K)."""
    return jnp.mean(jax.nn.logsumexp(logits, axis=-1) - logits[:, 0])


def run_camera(config: VerifierConfig) -> VerifierConfig:
    """The config with its field of view: its own, or the one fitted on its data root's training split."""
    from dreamnav_jax.coarse.fov import fitted_camera

    if config.hfov_deg is not None:
        return config
    return dataclasses.replace(config, hfov_deg=float(fitted_camera(config.data_root, config.train_split)["hfov_deg"]))


def _pairs(config: VerifierConfig, index, count: int, seed: int):
    rows = splits.sample_moving_pairs(index, count, seed)
    truth = geometry.lattice_classes(index.heading_deg[rows], index.range_m[rows],
                                     what=f"the verifier's {len(rows)} sampled pairs of {index.split} in {index.root}")
    keep = truth >= 0  # left out: no class among the 211
    rows, truth = rows[keep], truth[keep]
    return rows, training_candidates(truth, config.negatives, config.near_negatives, np.random.default_rng(seed))


def train(config: VerifierConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """Trains (or resumes) the verifier; returns the last validation record."""
    config = run_camera(config)  # recorded with the run: the camera its inputs were warped with
    run = training.open_run(config, workdir, RESUMABLE_FIELDS)
    index = dataset.load_index(config.data_root, config.train_split, progress=progress)
    train_index, val_index = splits.split_by_building(index, val_buildings=config.val_buildings)
    images = image_cache(index, config.image_px, progress=progress)
    graphdef, params = nnx.split(Verifier(config.channels, rngs=nnx.Rngs(config.seed)))
    optimizer = optim.make_optimizer(params, learning_rate=config.learning_rate, warmup_steps=config.warmup_steps,
                                        steps=config.steps, weight_decay=config.weight_decay,
                                        grad_clip=config.grad_clip)
    state, start = training.resume(run, {"params": params, "opt_state": optimizer.init(params)})

    val_rows, val_candidates = _pairs(config, val_index, config.val_pairs, config.seed + 1)
    val_inputs = pair_set_inputs(val_index, images, val_rows, val_candidates, config.hfov_deg,
                                 progress="verifier inputs (validation)" if progress else None)
    if start < config.steps:
        train_rows, train_candidates = _pairs(config, train_index, config.train_pairs, config.seed)
        inputs = pair_set_inputs(train_index, images, train_rows, train_candidates, config.hfov_deg,
                                 progress="verifier inputs (training)" if progress else None)
    else:
        inputs = val_inputs[:1]  # finished: only validated again

    @jax.jit
    def train_step(params, opt_state, batch):
        loss, grads = jax.value_and_grad(lambda p: _cross_entropy(nnx.merge(graphdef, p)(batch)))(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, {"loss": loss, "grad_norm": optax.tree.norm(grads)}

    logits_of = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))

    def batches():
        step = start
        while True:  # each step's pairs from its own seed, so a resumed run draws what it would have
            rng = np.random.default_rng([config.seed, step])
            chosen = rng.choice(len(inputs), config.batch_size, replace=False)
            batch = inputs[chosen]
            if config.flip and rng.random() < 0.5:
                batch = batch[:, :, :, ::-1]
            step += 1
            yield jnp.asarray(batch)

    def step_fn(state, batch, step):
        params, opt_state, m = train_step(state["params"], state["opt_state"], batch)
        return {"params": params, "opt_state": opt_state}, m

    def validate_fn(state):
        logits = np.concatenate([np.asarray(logits_of(state["params"], jnp.asarray(val_inputs[i:i + 16])))
                                 for i in range(0, len(val_inputs), 16)])
        return {"val_loss": float(_cross_entropy(jnp.asarray(logits))),
                "val_top1": float(np.mean(np.argmax(logits, axis=1) == 0))}

    return training.train_run(run, config, state, start, step_fn, batches(), validate_fn, CURVES,
                              progress=progress)[1]


def load_verifier(config: VerifierConfig, workdir: str | Path) -> tuple[VerifierParams, float]:
    """(the newest checkpoint's `VerifierParams`, the field of view its run was trained with); refuses another
    config's run and a run with no checkpoint."""
    workdir = Path(workdir)
    config = run_camera(config)
    manager = checkpoints.checkpoint_manager(workdir)
    training.check_same_run(config, workdir, manager.latest_step(), RESUMABLE_FIELDS + ("batch_size",),
                            purpose="evaluate")
    graphdef, params = nnx.split(Verifier(config.channels, rngs=nnx.Rngs(config.seed)))
    restored = checkpoints.restore_latest(manager, {"params": params})
    if restored is None:
        raise UserError(f"no trained verifier in {workdir}: train it first (dreamnav train-verifier)")
    return VerifierParams(restored[0]["params"], graphdef, int(config.image_px)), float(config.hfov_deg)
