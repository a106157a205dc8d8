"""The posterior over candidate labels: Stage I's prior (its lattice head, or a Gaussian around its regression),
the selection (the least `likelihood_weight · score − log prior`, `posterior_objective`), the weight
and every other choice made on held-out training buildings, and the figures a selection is judged by."""

from __future__ import annotations

import numpy as np

from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry, metrics


def candidate_errors(candidates: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The polar error (N, K) metres of each candidate (N, K, 2) against its pair's truth (N, 2)."""
    errors = metrics.polar_error_m(candidates.reshape(-1, 2), np.repeat(gt, candidates.shape[1], axis=0))
    return errors.reshape(candidates.shape[:2])


def selection_figures(errors: np.ndarray, picked_m: np.ndarray) -> dict:
    """How a selection did, from its candidates' errors (N, K) and the picked action's error (N,): the selector's
    accuracy (it picked the candidate nearest the truth) and how often the truth was among the candidates."""
    return {"selector_accuracy": float(np.mean(np.isclose(picked_m, errors.min(axis=1), atol=1e-3))),
            "truth_in_candidates": float(np.mean(errors.min(axis=1) < 1e-3))}


PRIORS = ("auto", "gaussian", "lattice")


# the likelihood weights the posterior rows choose among on held-out pairs (the prior alone is the scorer "prior")
LIKELIHOOD_WEIGHTS = tuple(float(w) for w in np.logspace(-2, 5, 36))


def posterior_objective(scores, log_prior=None, likelihood_weight=1.0):
    """What the choice minimises: likelihood_weight · score − log prior, i.e. minus the log posterior with the
    score read as a negative log-likelihood at temperature 1 / likelihood_weight. scores (..., K); log_prior (..., K)
    or None (the likelihood alone); likelihood_weight a scalar (0: the prior alone). A score of +inf (a candidate
    pruned) is never chosen, whatever its prior. numpy in, numpy out; JAX in (`refine`, traced), JAX out."""
    if log_prior is None:
        return scores
    xp = geometry.array_module(scores, log_prior)
    return xp.where(xp.isinf(scores), xp.inf, likelihood_weight * scores - log_prior)


def select(scores: np.ndarray, log_prior: np.ndarray | None = None, likelihood_weight: float = 1.0) -> np.ndarray:
    """The chosen candidate's index (N,) of scores (N, K): the least score, or with a log prior (N, K) the least
    `posterior_objective` (as `refine` computes it in JAX). A pair whose every candidate scores +inf (all
    pruned: a broken scorer) is an error, not a silent index 0; NaN scores (a NaN Stage I action's candidates) pick
    as numpy's argmin does, and the pair's action stays NaN (`Pipeline`)."""
    objective = posterior_objective(np.asarray(scores), log_prior, likelihood_weight)
    hopeless = np.all(objective == np.inf, axis=1)
    if hopeless.any():
        raise ValueError(f"refine: every candidate scores +inf for pairs {np.flatnonzero(hopeless)[:8].tolist()}")
    return np.argmin(objective, axis=1)


def choose_likelihood_weight(scores: np.ndarray, log_prior: np.ndarray, candidates: np.ndarray, gt: np.ndarray,
                             weights=LIKELIHOOD_WEIGHTS) -> tuple[float, dict]:
    """The weight w of the posterior `w · score − log prior` (`posterior_objective`) that does best on
    labelled pairs (held-out training buildings, never the test pairs): the most successes (SR polar), then the least
    mean polar error. scores, log_prior (N, K), candidates (N, K, 2), gt (N, 2). Returns (w, {"sr_polar",
    "mean_polar_error_m", "selector_accuracy"} of the pairs at w)."""
    return choose_weight(lambda w: posterior_objective(np.asarray(scores), log_prior, w), candidates, gt, weights)


# the second scorer's weights a sum of two scorers chooses among (`refine.pipeline.standardized` terms; 0: the first
# alone, 100: nearly the second alone)
COMBINE_WEIGHTS = (0.0, *(float(w) for w in np.logspace(-2, 2, 17)))


def choose_combine_weight(first: np.ndarray, second: np.ndarray, candidates: np.ndarray, gt: np.ndarray,
                          weights=COMBINE_WEIGHTS) -> tuple[float, dict]:
    """The weight λ of a sum of two scorers, `standardized(first) + λ · standardized(second)` (scores (N, K) each,
    lower is better), that does best on labelled pairs of held-out training buildings, picked by the sum alone (a
    posterior's weight is chosen after it, on the sum). Returns (λ, its figures there, as `choose_weight`)."""
    from dreamnav_jax.refine.pipeline import standardized

    first, second = standardized(first), standardized(second)
    return choose_weight(lambda w: first + w * second, candidates, gt, weights)


def choose_weight(objective, candidates: np.ndarray, gt: np.ndarray, weights) -> tuple[float, dict]:
    """The w of `weights` whose `objective(w)` (N, K) (the least is picked) does best on labelled pairs: the most
    successes (SR polar), then the least mean polar error; of a run of equally good weights, the middle one in
    `weights`' order, not an end. candidates (N, K, 2), gt (N, 2). Returns (w, {"sr_polar", "mean_polar_error_m",
    "selector_accuracy"} of the pairs at w)."""
    errors = candidate_errors(candidates, gt)
    results = []
    for w in weights:
        picked = errors[np.arange(len(gt)), select(objective(w))]
        stats = {"sr_polar": float(np.mean(picked < metrics.SUCCESS_RADIUS_M)),
                 "mean_polar_error_m": float(np.mean(picked)),
                 "selector_accuracy": selection_figures(errors, picked)["selector_accuracy"]}
        results.append(((stats["sr_polar"], -round(stats["mean_polar_error_m"], 6)), float(w), stats))
    best_key = max(key for key, _, _ in results)
    tied = [(w, stats) for key, w, stats in results if key == best_key]
    # a few held-out pairs leave a range of weights equally good: its middle, not an end of it
    return tied[len(tied) // 2]


def resolve_prior(kind: str, has_head: bool, owner: str) -> str:
    """"lattice" or "gaussian" for a config's `prior` ("auto": the lattice head where the Stage I run has one)."""
    if kind not in PRIORS:
        raise UserError(f"{owner}.prior={kind!r} is not one of {PRIORS}")
    resolved = kind if kind != "auto" else ("lattice" if has_head else "gaussian")
    if resolved == "lattice" and not has_head:
        raise UserError(f"{owner}.prior='lattice', but the Stage I run has no lattice head (CoarseConfig.lattice_weight "
                        "= 0): use prior='gaussian' or 'auto'")
    return resolved


def gaussian_log_prior(coarse: np.ndarray, sigmas: tuple[float, float]) -> np.ndarray:
    """A Gaussian around Stage I's regression (N, 2) with its validation MAEs as sigmas: (N, 211) log-probabilities."""
    return np.asarray(geometry.lattice_log_prior(coarse[:, 0], coarse[:, 1], heading_sigma_deg=sigmas[0],
                                                 range_sigma_m=sigmas[1]), np.float32)


def best_on_heldout(figures: dict) -> str:
    """The key of `figures` ({option: {"sr_polar", "mean_polar_error_m", ...}}, held-out figures) with the most
    successes, then the least mean polar error: how every choice on held-out buildings is made."""
    return max(figures, key=lambda k: (figures[k]["sr_polar"], -figures[k]["mean_polar_error_m"]))


def stage_one_log_prior(kind: str, fns, params, source, rows, batch_size: int, coarse: np.ndarray,
                        sigmas: tuple[float, float]) -> np.ndarray:
    """Stage I's log-probabilities (N, 211) over `geometry.legal_step_differences` of a split's rows: its lattice
    head's ("lattice"), or a Gaussian around its regression with the validation MAEs as sigmas ("gaussian",
    `gaussian_log_prior`)."""
    from dreamnav_jax.coarse.train import lattice_log_probs

    if kind == "lattice":
        return lattice_log_probs(fns, params, source, rows, batch_size).astype(np.float32)
    return gaussian_log_prior(coarse, sigmas)


def heldout_choices(methods: list, parsed: dict, extra: dict, heldout: dict) -> dict:
    """The choices made on the held-out buildings' pairs, each with the figures it was chosen by: every posterior
    row's weight and every sum of two scorers' second weight (`extra`: each row's record), predict's default method
    (`heldout`: each method's figures there) and K of each top<K> and mix<K> group. `parsed`: each method's
    `pipeline.Method`."""
    from dreamnav_jax.refine.fidelity import HELDOUT

    choices = {}
    for m in methods:
        row = extra[f"Stage I + {m}"]
        if parsed[m].combined:
            choices[f"combine_weight {m}"] = {"value": row["combine_weight"], "chosen_on": HELDOUT,
                                              "figures": row["combine_figures"]}
        if parsed[m].posterior:
            choices[f"likelihood_weight {m}"] = {"value": row["likelihood_weight"], "chosen_on": HELDOUT,
                                                 "figures": {k.removeprefix("val_"): v for k, v in row.items()
                                                             if k.startswith("val_")}}
    if heldout:
        choices["predict_method"] = {"value": best_on_heldout(heldout), "chosen_on": HELDOUT, "figures": heldout}
        groups: dict[str, dict] = {}  # the top<K> (or mix<K>) rows of one scorer and selection, by K
        for m in heldout:
            if parsed[m].candidates in ("top", "mix"):
                group = f"{parsed[m].score}/{parsed[m].candidates}<K>" + (":posterior" if parsed[m].posterior else "")
                groups.setdefault(group, {})[m] = heldout[m]
        for group, figures in groups.items():
            if len(figures) > 1:
                choices[f"K {group}"] = {"value": parsed[best_on_heldout(figures)].k, "chosen_on": HELDOUT,
                                         "figures": figures}
    return choices
