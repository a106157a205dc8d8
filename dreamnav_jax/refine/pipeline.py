"""One refine pipeline: Stage I's prediction and distribution → candidates → scorer → selection.

refine-eval (batches of a split's pairs), servo (every step of every episode) and predict (a user's pairs) all
refine through `Pipeline`, built from a `Plan`: a method string such as "denoise/top54:posterior" parsed once
(`parse_method`), the scorer's settings as refine-eval records them (`ScorerSettings`, the same field names in
`RefineEvalConfig` and `ServoConfig`), the field of view the warp assumes, the lattice sets' K and sigmas, and the
posterior's weight. Each caller prepares `Pairs` (the images at the world model's size, Stage I's prediction, its
distribution over the 211 labels, the geometric estimate and one PRNG key per pair) its own way; from there the
candidates, their scores and the pick are computed here, the same for the same pair, method and key whatever the
caller or its batch (each pair's draws come from its own key, `pair_keys`).

Methods are "<scorer>/<candidates>[:posterior]":
  scorers: "imagine", "denoise", the warp's "warp", "warp-gain" and "warp-robust", the learned verifier "verify",
      "oracle" (`refine.inference`), and "prior" (the candidate the prior likes best, no world model);
  candidates: "grid" (the paper's 3×3 offsets), "lattice" (the K most likely labels around Stage I's regression),
      "hybrid" (the lattice's best K − 1 and the geometric estimate where it verified a homography), "all" (every
      one of the 211 labels: the warp scorers and the verifier), "top<K>" (Stage I's distribution's K most probable
      labels), "prior<K>" (those, the geometric estimate snapped to the lattice and the warp's best label over all
      211) and "mix<K>" (the distribution's ceil(K/2) most probable labels, then the gain warp's best of the rest);
  ":posterior": the least `likelihood_weight · score − log prior` (`refine.posterior.posterior_objective`), the
      weight chosen on held-out training buildings (`choose_likelihood_weight`). With pruning, the prior and the
      weight go into the first round too, so the prior can keep a candidate the likelihood alone would prune.
A scorer may be a sum of two, "<first>+<warp scorer>" (e.g. "denoise+warp-gain/mix54"): each pair's two score vectors
standardised over its candidates (`standardized`), the second scaled by `combine_weight` (chosen on held-out
buildings, `refine.posterior.choose_combine_weight`), added: it helps only where the two are wrong on different
pairs (on the harder world's mix 54 rows they are not: the README). With pruning, the first scorer prunes alone (its
own two rounds, without the prior) and rescores its candidates; a pruned candidate's sum is +inf.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.batches import padded_chunks
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry, warp
from dreamnav_jax.refine.candidates import (
    CANDIDATE_SETS,
    candidate_set,
    mixed_candidates,
    prior_candidates,
    top_candidates,
)
from dreamnav_jax.refine.inference import DENOISE_SPACES, SCORES, WARP_SCORES, refine, refine_over_lattice
from dreamnav_jax.refine.posterior import select

EVERY_LABEL_SCORES = (*WARP_SCORES, "verify")  # the scorers that take the "all" set (211 labels at once)
# the warp scorer whose best labels fill the mix<K> sets: the best warp scorer over all 211 labels on the harder
# world's held-out training buildings (warp-gain/all 85.4 % SR polar there; warp/all, warp-robust/all below it)
MIX_SCORE = "warp-gain"
LABEL_SETS = ("top", "prior", "mix")  # the candidate sets whose candidates are labels of the lattice
COMBINED_FIRST = ("imagine", "denoise", "verify")  # the first scorer of a sum of two; the second is a warp scorer
# the denoising scorer scores a label set's labels in chunks of this many labels of one pair (`Pairs.denoise_scores`):
# one compiled shape for the top27, top54 and mix54 rows, which share a pair's draws and so its labels' scores
DENOISE_CHUNK = 27


class Method(NamedTuple):
    """A parsed method: the scorer ("denoise", or a sum of two, "denoise+warp-gain"), the candidate set ("grid",
    "lattice", "hybrid", "all", "prior", "top", "mix"), the K of a prior<K> / top<K> / mix<K> set (else 0) and whether
    the posterior selects."""

    score: str
    candidates: str
    k: int
    posterior: bool

    @property
    def parts(self) -> tuple[str, ...]:
        """The scorers summed: ("denoise", "warp-gain") of "denoise+warp-gain", (score,) of one scorer."""
        return tuple(self.score.split("+"))

    @property
    def combined(self) -> bool:
        return len(self.parts) > 1

    def part(self, i: int) -> Method:
        """The i-th scorer of a sum alone, over the same candidates, picked by its score alone."""
        return self._replace(score=self.parts[i], posterior=False)

    @property
    def needs_prior(self) -> bool:
        """Whether Stage I's distribution over the labels is needed (the top/prior/mix sets, the posterior)."""
        return self.candidates in ("prior", "top", "mix")

    @property
    def needs_sigmas(self) -> bool:
        """Whether Stage I's validation MAEs are needed (the lattice around its regression, the snap)."""
        return self.candidates in ("lattice", "hybrid", "prior")

    @property
    def needs_geometric(self) -> bool:
        return self.candidates in ("hybrid", "prior")

    @property
    def learned(self) -> bool:
        """Whether trained weights score (a world model or the verifier; not the warp, not the prior alone): a sum's
        first scorer's (its second is a warp scorer)."""
        return self.parts[0] not in (*WARP_SCORES, "prior")

    @property
    def needs_world(self) -> bool:
        """Whether the world model's params score (the verifier has its own, `refine.verifier.load_verifier`)."""
        return self.learned and self.parts[0] != "verify"

    @property
    def needs_verifier(self) -> bool:
        return self.parts[0] == "verify"


def parse_method(method: str) -> Method:
    """The `Method` of "<scorer>/<candidates>[:posterior]" (the module's list), or a UserError naming it."""
    body, _, selection = method.partition(":")
    score, _, kind = body.partition("/")
    if "+" in score:  # a sum of two scorers: each must take the candidates alone
        first, _, second = score.partition("+")
        if first not in COMBINED_FIRST or second not in WARP_SCORES:
            raise UserError(f"method {method!r}: a sum of scorers is <{' | '.join(COMBINED_FIRST)}>+<"
                            f"{' | '.join(WARP_SCORES)}> (a learned scorer and a warp scorer), not {score!r}")
        try:
            parts = [parse_method(f"{part}/{kind}" + (f":{selection}" if selection else "")) for part in (first, second)]
        except UserError as e:
            raise UserError(f"method {method!r}: each scorer of a sum must take its candidates and selection: {e}") from None
        return Method(score, parts[0].candidates, parts[0].k, parts[0].posterior)
    k = 0
    for prefix in ("prior", "top", "mix"):
        if kind.startswith(prefix) and kind[len(prefix):].isdigit():
            kind, k = prefix, int(kind[len(prefix):])
    from_prior = kind in ("prior", "top", "mix")
    ok = (score in SCORES + ("prior",) and (kind in CANDIDATE_SETS[:4] or (from_prior and 2 <= k <= 209))
          and selection in ("", "posterior") and (score != "prior" or (from_prior and not selection))
          and (from_prior or not selection) and (kind != "all" or score in EVERY_LABEL_SCORES)
          and not (score == "oracle" and selection))  # the held-out buildings have no scenes to render
    if not ok:
        raise UserError(f"method {method!r} is not <scorer>/<candidates>[:posterior] with a scorer "
                        f"in {SCORES + ('prior',)} and candidates in {CANDIDATE_SETS} (K in 2..209). All 211 labels "
                        "are scored by the warp scorers and the verifier only (warp/all, warp-gain/all, warp-robust/all, "
                        "verify/all); the scorer "
                        "'prior' and the ':posterior' selection "
                        "take a prior<K> set (Stage I's K most probable labels, the geometric and the warp estimates), "
                        "a top<K> set (the K most probable labels alone) or a mix<K> set (the ceil(K/2) most "
                        "probable, then the gain warp's best of the rest)")
    return Method(score, kind, k, selection == "posterior")


@dataclasses.dataclass(frozen=True)
class ScorerSettings:
    """The scorer's settings (`refine`'s keyword arguments), under the names `RefineEvalConfig` and `ServoConfig`
    both carry, so that a weight refine-eval chose scales the scores servo and predict compute."""

    ddim_steps: int = 20  # "imagine": DDIM's steps and η
    eta: float = 0.0
    denoise_draws: int = 8  # "denoise": (t, ε) draws, the band of the schedule they cover, where the error is measured
    denoise_t_range: tuple = (0.0, 1.0)
    denoise_space: str = "eps"
    bidirectional: bool = False  # both directions (the source's error under the inverse action too)
    prune_keep: int = 0  # two rounds: the best prune_keep of the first get prune_draws more draws
    prune_draws: int = 0

    def __post_init__(self):
        object.__setattr__(self, "denoise_t_range", tuple(float(t) for t in self.denoise_t_range))

    @classmethod
    def of(cls, config) -> ScorerSettings:
        """The settings of a config holding these fields (a `RefineEvalConfig`, a `ServoConfig`)."""
        return cls(**{f.name: getattr(config, f.name) for f in dataclasses.fields(cls)})

    def check(self, owner: str) -> None:
        """A UserError naming `owner`'s field that is out of range."""
        lo, hi = self.denoise_t_range
        if self.denoise_space not in DENOISE_SPACES:
            raise UserError(f"{owner}.denoise_space={self.denoise_space!r} is not one of {DENOISE_SPACES}")
        if self.prune_keep < 0 or (self.prune_keep and self.prune_draws < 1):
            raise UserError(f"{owner}: prune_keep={self.prune_keep} must be >= 0, and pruning needs prune_draws >= 1 "
                            f"(got {self.prune_draws})")
        if self.denoise_draws < 1 or self.ddim_steps < 1 or not 0.0 <= lo < hi <= 1.0:
            raise UserError(f"{owner}: denoise_draws={self.denoise_draws} and ddim_steps={self.ddim_steps} must be "
                            f">= 1, and denoise_t_range={self.denoise_t_range} a band 0 <= lo < hi <= 1")

    def chosen(self, choices: dict) -> ScorerSettings:
        """These settings with the ones a refine run chose on held-out pairs (its `choices`, {field: {"value": ...}})
        in place: what servo and predict score with after that run."""
        names = {f.name for f in dataclasses.fields(self)}
        picked = {k: v["value"] for k, v in choices.items() if k in names and isinstance(v, dict) and "value" in v}
        return dataclasses.replace(self, **picked)

    def unpruned(self) -> ScorerSettings:
        """Every candidate scored with all the draws pruning gives the candidates it keeps (the same scores, no +inf):
        what the posterior's weight is chosen on."""
        if not self.prune_keep:
            return self
        return dataclasses.replace(self, denoise_draws=self.denoise_draws + self.prune_draws, prune_keep=0,
                                   prune_draws=0)


@dataclasses.dataclass(frozen=True)
class Plan:
    """Everything a method needs besides the pairs: the method, the scorer's settings, the field of view the warp
    assumes (the world model's `warp_hfov_deg`), the K of the "lattice" and "hybrid" sets, Stage I's validation MAEs
    (heading_deg, range_m) for the sets around its regression, and the posterior's weight."""

    method: Method
    scorer: ScorerSettings
    hfov_deg: float
    lattice_k: int = 9
    sigmas: tuple | None = None
    likelihood_weight: float | None = None
    combine_weight: float | None = None  # a sum of two scorers': the second's weight

    @classmethod
    def build(cls, method: str, scorer: ScorerSettings, *, hfov_deg: float, lattice_k: int = 9,
              sigmas: tuple | None = None, likelihood_weight: float | None = None,
              combine_weight: float | None = None) -> Plan:
        parsed = parse_method(method)
        if parsed.needs_sigmas and sigmas is None:
            raise UserError(f"method {method!r} needs Stage I's validation MAEs (the run's last validation)")
        return cls(parsed, scorer, float(hfov_deg), int(lattice_k),
                   None if sigmas is None else (float(sigmas[0]), float(sigmas[1])),
                   None if likelihood_weight is None else float(likelihood_weight),
                   None if combine_weight is None or not parsed.combined else float(combine_weight))

    def with_weight(self, likelihood_weight: float) -> Plan:
        return dataclasses.replace(self, likelihood_weight=float(likelihood_weight))

    def with_combine_weight(self, combine_weight: float) -> Plan:
        return dataclasses.replace(self, combine_weight=float(combine_weight))

    def part(self, i: int) -> Plan:
        """A sum's i-th scorer alone over the same candidates (no posterior, no weights): its scores are the sum's
        i-th term before standardising."""
        return dataclasses.replace(self, method=self.method.part(i), likelihood_weight=None, combine_weight=None)

    def likelihood_only(self) -> Plan:
        """The same candidates and scorer, picked by the score alone, with every candidate scored in full: the scores
        a posterior's weight is chosen on."""
        method = self.method._replace(posterior=False)
        return dataclasses.replace(self, method=method, scorer=self.scorer.unpruned(), likelihood_weight=None)

    @property
    def scores_key(self) -> tuple:
        """Plans of equal keys give equal scores on the same pairs (they differ in the pick alone)."""
        return (self.method._replace(posterior=False), self.scorer, self.hfov_deg, self.lattice_k, self.sigmas,
                self.likelihood_weight if self.prior_in_scores else None, self.combine_weight)

    @property
    def prior_in_scores(self) -> bool:
        """Whether the scores themselves depend on the prior (the posterior's pruning), not the pick alone."""
        return self.method.posterior and self.method.score == "denoise" and self.scorer.prune_keep > 0


def standardized(scores: np.ndarray) -> np.ndarray:
    """Each pair's scores (N, K) less their mean, over their standard deviation (over its finite scores; +inf, a
    pruned candidate, stays +inf): the terms of a sum of two scorers, whose scales differ by orders of magnitude and
    from pair to pair."""
    scores = np.asarray(scores, np.float32)
    finite = np.isfinite(scores)
    count = np.maximum(finite.sum(axis=1, keepdims=True), 1)
    mean = np.where(finite, scores, 0.0).sum(axis=1, keepdims=True) / count
    std = np.sqrt(np.where(finite, (scores - mean) ** 2, 0.0).sum(axis=1, keepdims=True) / count)
    return np.where(finite, (scores - mean) / np.maximum(std, 1e-12), scores).astype(np.float32)


def pair_keys(seed: int, ids) -> jax.Array:
    """One PRNG key per pair (N,): `fold_in(key(seed), id)`, so a pair's draws do not depend on its batch. refine-eval
    folds in the pair's row of its split, servo the step and then the episode, predict 0 by default."""
    base = jax.random.key(seed) if isinstance(seed, (int, np.integer)) else seed
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(np.asarray(ids, np.uint32)))


@dataclasses.dataclass
class Pairs:
    """What refine is given per pair: images (I, S, S, 3) uint8 at the world model's size and each pair's source and
    target among them, image_a, image_b (N,) (so a split's pairs share its images); Stage I's predictions coarse (N, 2)
    (heading_deg, range_m); keys (N,) (`pair_keys`); Stage I's log-probabilities (N, 211) over
    `geometry.legal_step_differences` (the top/prior/mix sets, the posterior); the geometric baseline's estimates (N, 2)
    and where it verified a homography (N,) (the hybrid/prior sets); for the oracle, `views(i, candidates (K, 2))`
    → pair i's true views (K, S, S, 3) uint8. `label_scores` holds an every-label scorer's scores of all 211 labels,
    filled on first use and read by every row whose candidates are labels (the top<K> and prior<K> sets, and the
    prior<K> sets' warp estimate, the mix<K> sets' gain warp): {(scorer, hfov_deg, params id): (scores (N, 211),
    seconds per pair)}. One `Pairs` is scored with one set of params (its verifier's id is part of the key).
    `denoise_scores` is the denoising scorer's: a label's score depends on the pair's draws and not on the other
    candidates, so every unpruned denoise row over labels reads its labels' scores off one table per setting and
    scores only the labels no earlier row did: {(ScorerSettings, hfov_deg, params id): `DenoiseTable`}."""

    images: np.ndarray
    image_a: np.ndarray
    image_b: np.ndarray
    coarse: np.ndarray
    keys: jax.Array
    log_prior: np.ndarray | None = None
    geometric: np.ndarray | None = None
    fitted: np.ndarray | None = None
    views: Callable | None = None
    label_scores: dict = dataclasses.field(default_factory=dict)
    denoise_scores: dict = dataclasses.field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.image_a)


@dataclasses.dataclass
class DenoiseTable:
    """The denoising scores (N, 211) of a set of pairs' labels under one setting, where `scored` (N, 211) is set;
    the seconds scoring them took and how many (pair, label) scores that was (each row reports K times the mean)."""

    scores: np.ndarray
    scored: np.ndarray
    seconds: float = 0.0
    labels_scored: int = 0


class Refined(NamedTuple):
    """Per pair: the candidates (N, K, 2), their log prior (N, K) (None without one), their scores (N, K) (lower is
    better; +inf pruned), the chosen index (N,) and action (N, 2) (NaN where Stage I's is), the seconds per pair
    (refine calls and renders, not the compilation; a row read off shared label scores reports what its scores
    cost: the every-label tables it read, or K times the denoise table's cost per label) and the first pairs'
    images [(K, S, S, 3) in [−1, 1]] when asked for."""

    candidates: np.ndarray
    log_prior: np.ndarray | None
    scores: np.ndarray
    index: np.ndarray
    action: np.ndarray
    seconds_per_pair: float
    images: list


@functools.lru_cache(maxsize=32)
def compiled_scorer(score: str, scorer: ScorerSettings, hfov_deg: float, every_label: bool, return_images: bool):
    """`refine` of one pair vmapped over a batch and jitted, for (params, src (B, S, S, 3), tgt, candidates
    (B, K, 2), keys (B,), views (B, K, S, S, 3) or None, log_prior (B, K) or None, likelihood_weight), one compiled
    function per setting and shape, shared by every caller (the demo compiles each scorer once). `every_label`
    (a warp scorer or the verifier): `refine_over_lattice`, the candidates ignored (they are the 211 labels)."""

    def one(params, src, tgt, candidates, key, views, log_prior, likelihood_weight):
        if every_label:
            return refine_over_lattice(src, tgt, hfov_deg=hfov_deg, score=score,
                                       params=params if score == "verify" else None)
        return refine(params, src, tgt, candidates=candidates, key=key, score=score, steps=scorer.ddim_steps,
                      eta=scorer.eta, draws=scorer.denoise_draws, t_range=scorer.denoise_t_range, views=views,
                      return_images=return_images, hfov_deg=hfov_deg, log_prior=log_prior,
                      likelihood_weight=likelihood_weight, space=scorer.denoise_space,
                      bidirectional=scorer.bidirectional, prune_keep=scorer.prune_keep, prune_draws=scorer.prune_draws)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0, 0, None)))


class Pipeline:
    """A `Plan` applied to `Pairs`: candidates, scores and the pick, in batches of `batch_pairs` (the last one padded,
    so one compiled shape serves every batch; a pair's result does not depend on its batch)."""

    def __init__(self, plan: Plan, world_params=None, *, batch_pairs: int = 8, progress: str | None = None):
        """`world_params`: what the plan's scorer reads, a `WorldParams` (the world model's), a `VerifierParams`
        ("verify") or None (the warp, the prior)."""
        if plan.method.learned and world_params is None:
            raise UserError(f"method {plan_text(plan)!r} needs the "
                            f"{'world model' if plan.method.needs_world else 'verifier'}'s params")
        if plan.method.combined and plan.combine_weight is None:
            raise UserError(f"method {plan_text(plan)!r} needs the second scorer's combine_weight (refine-eval's choice "
                            "on held-out buildings)")
        if plan.method.posterior and plan.likelihood_weight is None:
            raise UserError(f"method {plan_text(plan)!r} needs the posterior's likelihood_weight (refine-eval's choice "
                            "on held-out buildings)")
        self.plan, self.world_params, self.batch_pairs, self.progress = plan, world_params, int(batch_pairs), progress

    def candidates(self, pairs: Pairs) -> tuple[np.ndarray, np.ndarray | None]:
        """(candidates (N, K, 2), their log prior (N, K) or None)."""
        method, plan = self.plan.method, self.plan
        if method.needs_prior and pairs.log_prior is None:
            raise UserError(f"method {plan_text(plan)!r} needs Stage I's distribution over the labels (Pairs.log_prior)")
        if method.needs_geometric and pairs.geometric is None:
            raise UserError(f"method {plan_text(plan)!r} needs the geometric baseline's estimates (Pairs.geometric)")
        if method.candidates == "top":
            return top_candidates(pairs.log_prior, method.k)
        if method.candidates == "mix":
            return mixed_candidates(pairs.log_prior, self.label_scores(pairs, MIX_SCORE)[0], method.k)
        if method.candidates == "prior":
            warp_scores, _ = self.label_scores(pairs, "warp")
            warp_best = warp.lattice_labels()[select(warp_scores)]
            return prior_candidates(pairs.log_prior, method.k, geometric=pairs.geometric, fitted=pairs.fitted,
                                    warp_best=warp_best, sigmas=plan.sigmas)
        return candidate_set(method.candidates, pairs.coarse, lattice_k=plan.lattice_k, sigmas=plan.sigmas,
                             geometric=pairs.geometric, fitted=pairs.fitted), None

    def __call__(self, pairs: Pairs, *, images: int = 0, scored: Refined | None = None) -> Refined:
        """The plan's result on every pair; `images` > 0 keeps the first that many pairs' candidate views. `scored`: a
        result on the same pairs whose scores this plan's are (`scores_key` equal), picked again under this plan."""
        method, plan, n = self.plan.method, self.plan, len(pairs)
        if scored is not None:
            index = select(scored.scores, scored.log_prior if method.posterior else None,
                           plan.likelihood_weight or 1.0)
            return scored._replace(index=index, action=self._action(pairs, scored.candidates, index))
        candidates, log_prior = self.candidates(pairs)
        # the warp scores the prior<K> and mix<K> sets are drawn with are part of their cost, once
        drawn_with = {"prior": "warp", "mix": MIX_SCORE}.get(method.candidates)
        extra_seconds = self.label_scores(pairs, drawn_with)[1] if drawn_with else 0.0
        if method.combined:
            return self._combined(pairs, log_prior, extra_seconds)
        if method.score == "prior":
            index = np.argmax(log_prior, axis=1)
            return Refined(candidates, log_prior, -log_prior, index, self._action(pairs, candidates, index),
                           extra_seconds, [])
        if method.candidates == "all":
            scores, seconds = self.label_scores(pairs, method.score)
            candidates, shown = np.broadcast_to(warp.lattice_labels(), (n, 211, 2)), []
        elif method.score in EVERY_LABEL_SCORES and method.candidates in LABEL_SETS and not images:
            # the candidates are labels: their scores are read off the scorer's 211 (computed once for every such
            # row, at a quarter of the warps per label: `warp.lattice_warp_scores`). A warp scorer's equal scoring
            # them one by one to float32 rounding; the verifier's take each label's source frame from the 2,916
            # frame pairs (`verifier.lattice_inputs`), as its /all row does, which may differ where two frames tie
            every, seconds = self.label_scores(pairs, method.score)
            labels = np.asarray(geometry.label_index(candidates[..., 0], candidates[..., 1]))
            scores = np.take_along_axis(every, labels, axis=1)
            extra_seconds = 0.0 if method.score == drawn_with else extra_seconds
            shown = []
        elif method.score == "denoise" and method.candidates in LABEL_SETS and not images and not plan.scorer.prune_keep:
            # off the shared table; not when pruned: then a candidate's score depends on the others in its set
            # (and +inf marks those pruned)
            scores, seconds = self._denoise_label_scores(pairs, candidates)
            shown = []
        else:
            scores, seconds, shown = self._score(pairs, candidates, log_prior if plan.prior_in_scores else None,
                                                 images)
        index = select(scores, log_prior if method.posterior else None, plan.likelihood_weight or 1.0)
        return Refined(candidates, log_prior, scores, index, self._action(pairs, candidates, index),
                       seconds + extra_seconds, shown)

    def _combined(self, pairs: Pairs, log_prior, drawn_seconds: float) -> Refined:
        """A sum of two scorers: each scores the candidates alone (off the shared tables where it can), the sum is
        `standardized(first) + combine_weight · standardized(second)`. Its seconds are both scorers', the warp scores
        the set was drawn with counted once (each part's seconds hold them)."""
        plan = self.plan
        parts = [Pipeline(plan.part(i), self.world_params if i == 0 else None, batch_pairs=self.batch_pairs,
                          progress=self.progress)(pairs) for i in (0, 1)]
        candidates = parts[0].candidates  # the set's, or the 211 labels of an /all set
        if not np.array_equal(parts[1].candidates, candidates):
            raise RuntimeError(f"{plan_text(plan)}: the two scorers were given different candidates")
        scores = standardized(parts[0].scores) + plan.combine_weight * standardized(parts[1].scores)
        index = select(scores, log_prior if plan.method.posterior else None, plan.likelihood_weight or 1.0)
        seconds = parts[0].seconds_per_pair + parts[1].seconds_per_pair - drawn_seconds
        return Refined(candidates, log_prior, scores, index, self._action(pairs, candidates, index), seconds, [])

    def label_scores(self, pairs: Pairs, score: str) -> tuple[np.ndarray, float]:
        """An every-label scorer's scores (N, 211) of the 211 labels under this plan's field of view (and params, for
        the verifier), and what they cost per pair: computed on first use, then kept in `pairs.label_scores`."""
        key = (score, self.plan.hfov_deg, id(self.world_params) if score == "verify" else None)
        if key not in pairs.label_scores:
            plan = Plan.build(f"{score}/all", ScorerSettings(), hfov_deg=self.plan.hfov_deg)
            every = Pipeline(plan, self.world_params if score == "verify" else None, batch_pairs=self.batch_pairs,
                             progress=self.progress)
            scores, seconds, _ = every._score(pairs, None, None, 0)
            scores.setflags(write=False)  # shared by every row that reads it (an /all row returns it as is)
            pairs.label_scores[key] = (scores, seconds)
        return pairs.label_scores[key]

    def _denoise_label_scores(self, pairs: Pairs, candidates: np.ndarray) -> tuple[np.ndarray, float]:
        """The denoising scores (N, K) of candidates (N, K, 2) that are labels, and the seconds per pair that scoring
        K labels costs: read off `pairs.denoise_scores`, the labels no earlier row scored scored now, each pair's in
        chunks of `DENOISE_CHUNK` (the last one padded with its last label) with the pair's own key, so a score is
        the one the candidates scored together would get (to float32 rounding)."""
        labels = np.asarray(geometry.label_index(candidates[..., 0], candidates[..., 1]))
        if (labels < 0).any():
            raise ValueError(f"{plan_text(self.plan)}: a candidate is not a label of the lattice")
        n, k = labels.shape
        key = (self.plan.scorer, self.plan.hfov_deg, id(self.world_params))
        if key not in pairs.denoise_scores:
            pairs.denoise_scores[key] = DenoiseTable(np.zeros((n, 211), np.float32), np.zeros((n, 211), bool))
        table = pairs.denoise_scores[key]
        chunk = min(DENOISE_CHUNK, k)
        item_pairs, item_labels, new_labels = [], [], 0
        for i in range(n):
            todo = np.unique(labels[i][~table.scored[i, labels[i]]])
            new_labels += len(todo)
            for start in range(0, len(todo), chunk):
                part = todo[start:start + chunk]
                item_pairs.append(i)
                item_labels.append(np.concatenate([part, np.full(chunk - len(part), part[-1])]))
        if item_pairs:
            rows, chunks = np.asarray(item_pairs), np.stack(item_labels)
            scores, seconds, _ = self._score(pairs, warp.lattice_labels()[chunks], None, 0, rows=rows)
            table.scores[rows[:, None], chunks] = scores
            table.scored[rows[:, None], chunks] = True
            table.seconds += seconds * len(rows)
            table.labels_scored += new_labels
        return table.scores[np.arange(n)[:, None], labels], k * table.seconds / max(table.labels_scored, 1)

    def _action(self, pairs: Pairs, candidates: np.ndarray, index: np.ndarray) -> np.ndarray:
        chosen = candidates[np.arange(len(index)), index].astype(np.float32)
        if self.plan.method.candidates == "all":  # the warp alone: no Stage I in the choice
            return chosen
        return np.where(np.isfinite(pairs.coarse).all(axis=1, keepdims=True), chosen, np.nan).astype(np.float32)

    def _score(self, pairs: Pairs, candidates, log_prior, images: int, rows: np.ndarray | None = None):
        """(scores (M, K) or (M, 211) of `candidates` (M, K, 2) (None: the 211 labels), seconds per item, the first
        `images` items' views) of M items: item j is pair `rows[j]` (its images, key and the oracle's views; default
        every pair, in order) with candidates[j] and log_prior[j] (M, K)."""
        from tqdm.auto import tqdm

        method, plan, size = self.plan.method, self.plan, self.batch_pairs
        rows = np.arange(len(pairs)) if rows is None else np.asarray(rows)
        n = len(rows)
        every_label = method.candidates == "all"
        # the warp and the oracle take none of the scorer's settings: one compiled function for any of them
        scorer = plan.scorer if method.score in ("imagine", "denoise") else ScorerSettings()
        run = compiled_scorer(method.score, scorer, plan.hfov_deg, every_label, images > 0)
        scores = np.zeros((n, 211) if every_label else candidates.shape[:2], np.float32)
        weight = jnp.float32(plan.likelihood_weight if log_prior is not None else 1.0)
        seconds, shown = 0.0, []
        batches = padded_chunks(n, size)
        if self.progress is not None:  # a label of the pairs ("on test_labelled"), or no progress bar
            batches = tqdm(batches, total=-(-n // size), desc=f"refine {plan_text(plan)} {self.progress}", leave=False)
        for number, (batch, pad) in enumerate(batches):
            started = time.perf_counter()
            views = None
            if method.score == "oracle":
                views = jnp.asarray(np.stack([pairs.views(int(rows[j]), candidates[j]) for j in pad]))
            args = (self.world_params, jnp.asarray(pairs.images[pairs.image_a[rows[pad]]]),
                    jnp.asarray(pairs.images[pairs.image_b[rows[pad]]]),
                    None if every_label else jnp.asarray(candidates[pad], jnp.float32), pairs.keys[rows[pad]], views,
                    None if log_prior is None else jnp.asarray(log_prior[pad], jnp.float32), weight)
            # compiled ahead of time on the first batch, outside the timing: the batches are padded to one shape, so
            # one program serves them all, and no batch is computed twice to time it
            if number == 0:
                prepared = time.perf_counter() - started
                run = run.lower(*args).compile()
                started = time.perf_counter() - prepared
            result = run(*args)
            scores[batch] = np.asarray(result.scores)[: len(batch)]
            seconds += time.perf_counter() - started
            for j in range(min(len(batch), images - len(shown))):
                shown.append(np.asarray(result.images[j]))
        return scores, seconds / max(n, 1), shown


def plan_text(plan: Plan) -> str:
    """The method string of a plan ("denoise/top54:posterior")."""
    m = plan.method
    kind = f"{m.candidates}{m.k}" if m.k else m.candidates
    return f"{m.score}/{kind}" + (":posterior" if m.posterior else "")
