"""The candidate sets a refine method scores (`refine.pipeline`): the paper's 3×3 grid, the lattice around Stage I's
regression, the hybrid with the geometric estimate, every one of the 211 labels, and the sets drawn from Stage I's
distribution over the labels ("top<K>", "prior<K>"), and that distribution's best labels mixed with the gain
warp's ("mix<K>")."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dreamnav_jax.pairuav import geometry, warp

CANDIDATE_SETS = ("grid", "lattice", "hybrid", "all", "prior<K>", "top<K>", "mix<K>")
GRID_HEADING_DEG = (-10.0, 0.0, 10.0)  # the paper's offsets
GRID_RANGE_M = (-1.5, 0.0, 1.5)


def grid_offsets(heading_deg=GRID_HEADING_DEG, range_m=GRID_RANGE_M) -> np.ndarray:
    """(K, 2) (heading_deg, range_m) offsets, heading-major; for the paper's 3×3 grid row 4 is (0, 0)."""
    return np.array([(h, r) for h in heading_deg for r in range_m], np.float32)


def lattice_candidates(coarse, k: int, *, heading_sigma_deg: float, range_sigma_m: float):
    """The k most likely legal labels under a prediction: (..., 2) → (..., k, 2), most likely first.
    The snap's metric (`geometry.lattice_hypotheses`); every candidate is a label the protocol can give."""
    heading, range_m = geometry.lattice_hypotheses(coarse[..., 0], coarse[..., 1], k,
                                                   heading_sigma_deg=heading_sigma_deg, range_sigma_m=range_sigma_m)
    return jnp.stack([heading, range_m], axis=-1)


def grid_candidates(coarse, offsets):
    """coarse (..., 2) + offsets (K, 2) → (..., K, 2), the heading wrapped into [−180, 180] and the range
    clipped to the protocol's ±132 m."""
    raw = jnp.asarray(coarse, jnp.float32)[..., None, :] + jnp.asarray(offsets, jnp.float32)
    return jnp.stack([geometry.wrap180(raw[..., 0]),
                      jnp.clip(raw[..., 1], -geometry.MAX_ABS_RANGE_M, geometry.MAX_ABS_RANGE_M)], axis=-1)


def top_candidates(log_prior: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The top<K> set: per pair, the K labels of highest prior, best first (ties in label order): (candidates
    (N, K, 2), their log prior (N, K)) of log-probabilities (N, 211) over `geometry.legal_step_differences`."""
    order = np.argsort(-log_prior, axis=1, kind="stable")[:, :k]
    return warp.lattice_labels()[order], np.take_along_axis(log_prior, order, axis=1)


def mixed_candidates(log_prior: np.ndarray, warp_scores: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The mix<K> set: per pair, the ceil(K/2) labels of highest prior, then the labels the warp scores best (lowest)
    among the rest, K in all: (candidates (N, K, 2), their log prior (N, K)) of log-probabilities and warp scores
    (N, 211) over `geometry.legal_step_differences`. Where Stage I's distribution misses the truth, a warp that sees
    it can still put it in the set (and the reverse), and the scorer chooses among both."""
    half = -(-k // 2)
    first = np.argsort(-log_prior, axis=1, kind="stable")[:, :half]
    rest = np.array(warp_scores, np.float64)  # the prior's picks last, so the warp's order fills the rest
    np.put_along_axis(rest, first, np.inf, axis=1)
    chosen = np.concatenate([first, np.argsort(rest, axis=1, kind="stable")[:, : k - half]], axis=1)
    return warp.lattice_labels()[chosen], np.take_along_axis(log_prior, chosen, axis=1)


def prior_candidates(log_prior: np.ndarray, k: int, *, geometric: np.ndarray, fitted: np.ndarray,
                     warp_best: np.ndarray, sigmas: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The prior<K> set: per pair, the K labels of highest prior, then the geometric baseline's estimate snapped to the
    lattice where it verified a homography (else the prior's (K+1)-th), then the warp's best label over all 211:
    (candidates (N, K + 2, 2), their log prior (N, K + 2)). Every candidate is a legal label."""
    labels = warp.lattice_labels()
    order = np.argsort(-log_prior, axis=1, kind="stable")
    snapped = np.stack(geometry.snap_to_lattice(geometric[:, 0], geometric[:, 1], heading_sigma_deg=sigmas[0],
                                                range_sigma_m=sigmas[1]), axis=1)
    geometric_label = np.where(fitted, geometry.label_index(snapped[:, 0], snapped[:, 1]), -1)
    geometric_label = np.where(geometric_label >= 0, geometric_label, order[:, k])
    warp_label = np.asarray(geometry.label_index(warp_best[:, 0], warp_best[:, 1]))
    warp_label = np.where(warp_label >= 0, warp_label, order[:, min(k + 1, 210)])
    chosen = np.concatenate([order[:, :k], geometric_label[:, None], warp_label[:, None]], axis=1)
    return labels[chosen], np.take_along_axis(log_prior, chosen, axis=1)


def candidate_set(kind: str, coarse: np.ndarray, *, lattice_k: int, sigmas: tuple[float, float] | None,
                  geometric: np.ndarray | None = None, fitted: np.ndarray | None = None) -> np.ndarray:
    """Candidates (N, K, 2) of a set that needs no prior ("grid", "all", "lattice", "hybrid") for Stage I's
    predictions (N, 2). "hybrid": the lattice's best K − 1 and, where the geometric baseline verified a homography
    (`fitted`), its estimate (else the lattice's K-th)."""
    if kind == "grid":
        return np.asarray(grid_candidates(coarse, grid_offsets()))
    if kind == "all":
        return np.broadcast_to(warp.lattice_labels(), (len(coarse),) + warp.lattice_labels().shape)
    lattice = np.asarray(lattice_candidates(coarse, lattice_k, heading_sigma_deg=sigmas[0], range_sigma_m=sigmas[1]))
    if kind == "lattice":
        return lattice
    out = lattice.copy()
    out[fitted, -1] = np.asarray(grid_candidates(geometric[fitted], np.zeros((1, 2))))[:, 0]  # wrapped, clipped
    return out
