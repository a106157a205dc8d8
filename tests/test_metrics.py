import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.pairuav import metrics

# Four pairs worked by hand: (heading_deg, range_m)
PRED = np.array([[10.0, 5.0], [170.0, -3.0], [0.0, 0.0], [90.0, 20.0]])
GT = np.array([[-10.0, 0.0], [-170.0, -3.0], [0.0, 0.0], [0.0, 20.0]])


def test_hand_computed_values():
    m = metrics.summarize(PRED, GT)
    assert m["n"] == 4
    assert m["mae_heading_deg"] == pytest.approx((20 + 20 + 0 + 90) / 4)  # 170 vs -170 is 20 deg, not 340
    assert m["mae_range_m"] == pytest.approx(5 / 4)
    assert m["avg"] == pytest.approx((32.5 + 1.25) / 2)
    # polar end points: (5 cos 10, 5 sin 10) vs (0, 0) is 5 m; 170/-170 at r=-3 is 1.04 m; the last is 28.3 m
    assert m["sr_polar"] == pytest.approx(3 / 4)
    np.testing.assert_allclose(metrics.polar_error_m(PRED, GT), [5.0, 6 * np.sin(np.deg2rad(10)), 0.0, 20 * np.sqrt(2)])
    # relative errors with denominators max(gt_h mod 360, 1) and max(|gt_r|, 1)
    angle_rel = np.array([20 / 350, 20 / 190, 0 / 1, 90 / 1])
    distance_rel = np.array([5 / 1, 0 / 3, 0 / 1, 0 / 20])
    assert m["angle_rel"] == pytest.approx(angle_rel.mean())
    assert m["distance_rel"] == pytest.approx(distance_rel.mean())
    assert m["challenge_score"] == pytest.approx(((angle_rel + distance_rel) / 2).mean())
    assert np.isnan(m["sr_3d"]) and np.isnan(m["terminal_error_3d_m"])


def test_heading_error_range():
    assert metrics.heading_error_deg(180.0, -180.0) == 0.0
    assert metrics.heading_error_deg(179.0, -179.0) == pytest.approx(2.0)
    assert metrics.heading_error_deg(0.0, 180.0) == 180.0


def test_3d_success_from_the_orbit_model():
    # from frame 1 (azimuth 0, 256 m): a range error of exactly 10 m moves along the slant ray by 10 m
    pred = np.array([[0.0, -10.0], [0.0, -9.9], [90.0, 0.0], [16.0, -2.0]])
    gt = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [16.0, -2.0]])
    err = metrics.terminal_error_3d_m(pred, gt, np.ones(4, int))
    np.testing.assert_allclose(err, [10.0, 9.9, 256.0, 0.0], atol=1e-9)  # 90 deg on a 181 m circle: chord 256 m
    m = metrics.summarize(pred, gt, np.array([1, 1, 1, 1]))
    assert m["sr_3d"] == pytest.approx(2 / 4)  # strictly less than 10 m
    assert m["terminal_error_3d_m"] == pytest.approx((10 + 9.9 + 256) / 4)
    # unknown source frames (0) are left out
    m = metrics.summarize(pred, gt, np.array([1, 0, 0, 0]))
    assert m["sr_3d"] == 0.0 and m["terminal_error_3d_m"] == pytest.approx(10.0)


def test_3d_error_with_int8_source_frames_as_an_index_stores_them():
    frames = np.array([50, 54, 54, 53])
    np.testing.assert_allclose(metrics.terminal_error_3d_m(PRED, GT, frames.astype(np.int8)),
                               metrics.terminal_error_3d_m(PRED, GT, frames))


def test_jit_matches_numpy():
    frames = np.array([1, 5, 20, 54])
    expected = metrics.summarize(PRED, GT, frames)
    traced = jax.jit(metrics.summarize)(jnp.asarray(PRED), jnp.asarray(GT), jnp.asarray(frames))
    for key, value in expected.items():
        np.testing.assert_allclose(float(traced[key]), value, rtol=1e-5, err_msg=key)


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        metrics.summarize(PRED, GT[:3])


def test_metrics_table():
    text = metrics.metrics_table({"model": metrics.summarize(PRED, GT)})
    assert "MAE_H (deg)" in text and "32.50" in text and "75.00" in text and "-" in text
