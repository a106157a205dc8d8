"""PairUAV metrics: MAE_H, MAE_R, AVG, success rates and the challenge's relative errors.

Pure and vectorised: numpy inputs give numpy results, JAX inputs (or a trace under `jax.jit`) give JAX
results. Predictions and truths are arrays (N, 2) of `(heading_deg, range_m)`.
"""

from __future__ import annotations

import numpy as np

from dreamnav_jax.pairuav import geometry
from dreamnav_jax.pairuav.geometry import array_module

SUCCESS_RADIUS_M = 10.0
# The challenge's scoring code is not public, and self-pairs (label 0) would divide by zero. These
# floors are our choice: 1 deg is below the smallest non-zero heading (4 deg), 1 m only touches the
# |range| = 0.5 m pairs; every function takes them as arguments.
ANGLE_FLOOR_DEG = 1.0
DISTANCE_FLOOR_M = 1.0


def heading_error_deg(pred_heading_deg, gt_heading_deg):
    """|wrap180(pred − gt)|, in [0, 180] degrees."""
    xp = array_module(pred_heading_deg, gt_heading_deg)
    return xp.abs(geometry.wrap180(xp.asarray(pred_heading_deg) - gt_heading_deg))


def polar_endpoint(heading_deg, range_m):
    """The end point (..., 2) `(r·cos h, r·sin h)` that the benchmark's baseline code scores."""
    xp = array_module(heading_deg, range_m)
    h = xp.deg2rad(xp.asarray(heading_deg))
    return xp.stack([range_m * xp.cos(h), range_m * xp.sin(h)], axis=-1)


def polar_error_m(pred, gt):
    """Distance (N,) between predicted and true polar end points, metres."""
    xp = array_module(pred, gt)
    pred, gt = xp.asarray(pred), xp.asarray(gt)
    delta = polar_endpoint(pred[..., 0], pred[..., 1]) - polar_endpoint(gt[..., 0], gt[..., 1])
    return xp.linalg.norm(delta, axis=-1)


def terminal_error_3d_m(pred, gt, source_frame):
    """3-D distance (N,) between where the predicted action and the true action take the camera.

    Both actions start from the source frame's orbit state (`geometry.orbit_state`), so this is the
    paper's terminal position error under the orbit model. Source frames must lie in 1..54.
    """
    xp = array_module(pred, gt, source_frame)
    pred, gt = xp.asarray(pred), xp.asarray(gt)
    state = geometry.orbit_state(source_frame)
    end_pred = geometry.camera_position(*geometry.apply_action(state, pred[..., 0], pred[..., 1]))
    end_true = geometry.camera_position(*geometry.apply_action(state, gt[..., 0], gt[..., 1]))
    return xp.linalg.norm(end_pred - end_true, axis=-1)


def relative_errors(pred, gt, *, angle_floor_deg=ANGLE_FLOOR_DEG, distance_floor_m=DISTANCE_FLOOR_M):
    """The challenge's per-sample relative errors (a public reconstruction, not official code).

    angle_rel = |wrap180(Δh)| / max(gt_h mod 360, angle_floor_deg);
    distance_rel = |Δr| / max(|gt_r|, distance_floor_m).
    Returns: (angle_rel (N,), distance_rel (N,)).
    """
    xp = array_module(pred, gt)
    pred, gt = xp.asarray(pred), xp.asarray(gt)
    angle_den = xp.maximum(xp.mod(gt[..., 0], 360.0), angle_floor_deg)
    distance_den = xp.maximum(xp.abs(gt[..., 1]), distance_floor_m)
    angle_rel = heading_error_deg(pred[..., 0], gt[..., 0]) / angle_den
    distance_rel = xp.abs(pred[..., 1] - gt[..., 1]) / distance_den
    return angle_rel, distance_rel


def summarize(pred, gt, source_frame=None, *, success_radius_m=SUCCESS_RADIUS_M,
              angle_floor_deg=ANGLE_FLOOR_DEG, distance_floor_m=DISTANCE_FLOOR_M) -> dict:
    """All PairUAV metrics of predictions (N, 2) against truths (N, 2), as `(heading_deg, range_m)`.

    source_frame: optional (N,) ints, the source frame of each pair (0 where unknown); with it the
    paper's 3-D success rate and terminal error are computed over the pairs whose frame is known.
    Returns a dict of scalars: n, mae_heading_deg, mae_range_m, avg (their mean), sr_polar and sr_3d
    (fractions in [0, 1]; sr_3d NaN without known source frames), terminal_error_3d_m (mean),
    angle_rel, distance_rel and challenge_score (= mean of (angle_rel + distance_rel) / 2, lower is better).
    """
    xp = array_module(pred, gt, source_frame)
    pred, gt = xp.asarray(pred), xp.asarray(gt)
    if pred.shape != gt.shape or pred.ndim != 2 or pred.shape[-1] != 2:
        raise ValueError(f"pred and gt must both be (N, 2) (heading_deg, range_m); got {pred.shape} and {gt.shape}")
    mae_h = xp.mean(heading_error_deg(pred[:, 0], gt[:, 0]))
    mae_r = xp.mean(xp.abs(pred[:, 1] - gt[:, 1]))
    angle_rel, distance_rel = relative_errors(pred, gt, angle_floor_deg=angle_floor_deg,
                                              distance_floor_m=distance_floor_m)
    out = {
        "n": pred.shape[0],
        "mae_heading_deg": mae_h,
        "mae_range_m": mae_r,
        "avg": (mae_h + mae_r) / 2,
        "sr_polar": xp.mean(polar_error_m(pred, gt) < success_radius_m),
        "sr_3d": xp.nan,
        "terminal_error_3d_m": xp.nan,
        "angle_rel": xp.mean(angle_rel),
        "distance_rel": xp.mean(distance_rel),
        "challenge_score": xp.mean((angle_rel + distance_rel) / 2),
    }
    if source_frame is not None:
        source_frame = xp.asarray(source_frame)
        known = (source_frame >= 1) & (source_frame <= geometry.NUM_FRAMES)
        error = terminal_error_3d_m(pred, gt, xp.where(known, source_frame, 1))
        count = xp.sum(known)
        mean_over_known = lambda x: xp.where(count > 0, xp.sum(xp.where(known, x, 0.0)) / xp.maximum(count, 1), xp.nan)  # noqa: E731
        out["sr_3d"] = mean_over_known(error < success_radius_m)
        out["terminal_error_3d_m"] = mean_over_known(error)
    if xp is np:
        out = {k: (int(v) if k == "n" else float(v)) for k, v in out.items()}
    return out


LATTICE_TOP_K = (1, 9, 27, 54)


def lattice_summary(log_probs, gt, *, top_k=LATTICE_TOP_K, bins: int = 15) -> dict:
    """How well a distribution over the 211 legal labels (log-probabilities (N, 211), in the order of
    `geometry.legal_step_differences`) predicts truths (N, 2): `lattice_top<k>` (the truth among the k most
    probable labels), `lattice_nll` (mean −log p(truth)) and `lattice_ece` (expected calibration error of the top-1
    probability over `bins` equal-width bins). Pairs whose truth is not a legal label are left out. A split too
    large to hold (N, 211) at once is summarised chunk by chunk: `lattice_pair_stats` per chunk, concatenated, then
    `summarize_lattice_stats`."""
    gt = np.asarray(gt, np.float64)
    return summarize_lattice_stats(lattice_pair_stats(log_probs, geometry.label_index(gt[:, 0], gt[:, 1])),
                                   top_k=top_k, bins=bins)


def lattice_pair_stats(log_probs, truth_index) -> dict[str, np.ndarray]:
    """Per pair whose truth is a legal label (`truth_index` (N,) ≥ 0; −1 left out): the truth's rank (0 = the most
    probable label), its log-probability, the top-1 probability and whether the top-1 is the truth."""
    log_probs, truth = np.asarray(log_probs, np.float64), np.asarray(truth_index)
    keep = truth >= 0
    log_probs, truth = log_probs[keep], truth[keep]
    truth_lp = log_probs[np.arange(len(truth)), truth]
    confidence, correct = reliability(log_probs, truth)
    return {"rank": np.sum(log_probs > truth_lp[:, None], axis=1), "truth_log_prob": truth_lp,
            "confidence": confidence, "correct": correct}


def summarize_lattice_stats(stats: dict[str, np.ndarray], *, top_k=LATTICE_TOP_K, bins: int = 15) -> dict:
    """`lattice_summary`'s figures from `lattice_pair_stats` (of one chunk, or of several concatenated)."""
    if not len(stats["rank"]):
        return {"lattice_n": 0}
    out = {"lattice_n": int(len(stats["rank"])), "lattice_nll": float(-np.mean(stats["truth_log_prob"]))}
    out.update({f"lattice_top{k}": float(np.mean(stats["rank"] < k)) for k in top_k})
    out["lattice_ece"] = expected_calibration_error(stats["confidence"], stats["correct"], bins)
    return out


def reliability(log_probs, truth_index):
    """(the top-1 probability (N,), whether it is the truth (N,) bool) of log-probabilities (N, L)."""
    log_probs = np.asarray(log_probs, np.float64)
    return np.exp(log_probs.max(axis=1)), np.argmax(log_probs, axis=1) == np.asarray(truth_index)


def expected_calibration_error(confidence, correct, bins: int = 15) -> float:
    """Σ_bins (share of pairs in the bin) · |accuracy − mean confidence|, bins of equal width over [0, 1]."""
    confidence, correct = np.asarray(confidence, np.float64), np.asarray(correct, np.float64)
    which = np.minimum((confidence * bins).astype(int), bins - 1)
    total = 0.0
    for b in range(bins):
        inside = which == b
        if inside.any():
            total += inside.mean() * abs(correct[inside].mean() - confidence[inside].mean())
    return float(total)


METRIC_COLUMNS = (  # (key, header, format): the table every report prints
    ("mae_range_m", "MAE_R (m)", "{:.2f}"),
    ("mae_heading_deg", "MAE_H (deg)", "{:.2f}"),
    ("avg", "AVG", "{:.2f}"),
    ("sr_polar", "SR polar (%)", "{:.2%}"),
    ("sr_3d", "SR 3-D (%)", "{:.2%}"),
    ("challenge_score", "challenge", "{:.3f}"),
)


def metrics_table(rows: dict[str, dict]) -> str:
    """A fixed-width text table, one row per named metrics dict (as `summarize` returns)."""
    header = ["", *(h for _, h, _ in METRIC_COLUMNS), "n"]
    body = []
    for name, m in rows.items():
        cells = []
        for key, _, fmt in METRIC_COLUMNS:
            value = m.get(key, float("nan"))
            cells.append("-" if value != value else fmt.format(value).replace("%", ""))
        body.append([name, *cells, str(m.get("n", ""))])
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]
    fmt_row = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    return "\n".join([fmt_row(header), fmt_row(["-" * w for w in widths]), *map(fmt_row, body)])
