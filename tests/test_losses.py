import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.coarse import losses

from numerics import EPS32


def test_log_range_values_and_exact_inverse():
    d = jnp.array([-132.0, -22.5, -0.5, 0.0, 0.5, 10.0, 132.0])
    t = losses.log_range(d, 10.0)
    np.testing.assert_allclose(t[5], np.log(2.0), rtol=1e-6)  # |d| = γ gives log 2
    np.testing.assert_allclose(losses.log_range(-d, 10.0), -t, atol=1e-7)  # odd
    assert t[3] == 0.0
    np.testing.assert_allclose(losses.inverse_log_range(t, 10.0), d, rtol=1e-5, atol=1e-5)
    assert np.all(np.diff(np.asarray(t)) > 0)  # monotone


def test_range_loss_value_and_gradient():
    pred, d = jnp.array(0.3), jnp.array(10.0)
    expected = (0.3 - np.log(2.0)) ** 2
    np.testing.assert_allclose(losses.range_loss(pred, d), expected, rtol=1e-6)
    grad = jax.grad(losses.range_loss)(pred, d)
    np.testing.assert_allclose(grad, 2 * (0.3 - np.log(2.0)), rtol=1e-5)


def test_trig_loss_is_continuous_across_180():
    # a prediction of +179 against a label of -179 is 2 degrees off, not 358
    s, c = np.sin(np.deg2rad(179.0)), np.cos(np.deg2rad(179.0))
    near = losses.trig_loss(s, c, -179.0)
    far = losses.trig_loss(np.sin(np.deg2rad(1.0)), np.cos(np.deg2rad(1.0)), -179.0)
    assert float(near) == pytest.approx(2 - 2 * np.cos(np.deg2rad(2.0)), rel=1e-4)
    assert float(near) < 0.002 < 3.9 < float(far)
    # the same label written as +180 or -180 gives the same loss and gradient
    g_plus = jax.grad(losses.trig_loss, argnums=(0, 1))(0.1, -0.9, 180.0)
    g_minus = jax.grad(losses.trig_loss, argnums=(0, 1))(0.1, -0.9, -180.0)
    # the gradient is 2(ŝ − sin θ), 2(ĉ − cos θ): float32 θ = ±π is off π by up to an ulp of π on each side, and
    # sin's range reduction near π adds up to 2 EPS32·π, so the sine parts may differ by 2·2·(ulp(π) + 2 EPS32·π)
    # = 3.9e-6 (cos is even: equal); 3.5e-7 seen
    pi_ulp = float(np.spacing(np.float32(np.pi)))
    np.testing.assert_allclose(g_plus, g_minus, rtol=0, atol=4 * (pi_ulp + 2 * EPS32 * np.pi))
    # as a function of the predicted angle, loss is smooth through the wrap: equal slopes either side
    loss_at = lambda a: losses.trig_loss(jnp.sin(jnp.deg2rad(a)), jnp.cos(jnp.deg2rad(a)), 180.0)  # noqa: E731
    assert float(loss_at(179.9)) == pytest.approx(float(loss_at(-179.9)), rel=1e-3)
    assert float(jax.grad(loss_at)(179.9)) == pytest.approx(-float(jax.grad(loss_at)(-179.9)), rel=1e-3)
    # while the plain loss jumps
    assert float(losses.plain_angle_loss(179.0, -179.0)) > 3.9


def test_heading_from_trig_keeps_the_sign():
    angles = jnp.array([-179.0, -90.0, -30.0, 0.0, 45.0, 135.0])
    back = losses.heading_from_trig(jnp.sin(jnp.deg2rad(angles)), jnp.cos(jnp.deg2rad(angles)))
    np.testing.assert_allclose(back, angles, atol=1e-4)


def test_coarse_loss_combines_eq6():
    outputs = jnp.array([[0.0, 0.0, 1.0], [losses.log_range(-5.0), 1.0, 0.0]])
    loss, parts = losses.coarse_loss(outputs, jnp.array([0.0, 90.0]), jnp.array([0.0, -5.0]), rot_weight=2.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    outputs = jnp.array([[0.5, 0.0, 1.0]])
    loss, parts = losses.coarse_loss(outputs, jnp.array([90.0]), jnp.array([0.0]), rot_weight=2.0)
    assert float(parts["loss_range"]) == pytest.approx(0.25)
    assert float(parts["loss_rot"]) == pytest.approx(2.0)  # (0-1)^2 + (1-0)^2
    assert float(loss) == pytest.approx(0.25 + 2 * 2.0)
    # the plain ablation regresses heading/180 in the second output and ignores the third
    loss, parts = losses.coarse_loss(jnp.array([[0.0, 0.5, 7.0]]), jnp.array([-90.0]), jnp.array([0.0]),
                                     angle_loss="plain")
    assert float(parts["loss_rot"]) == pytest.approx(1.0)  # (90 - (-90)) / 180 = 1


@pytest.mark.parametrize("angle_loss", ["trig", "plain"])
def test_padding_rows_add_no_loss_and_no_gradient(angle_loss):
    rng = np.random.default_rng(0)
    outputs = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    heading = jnp.asarray(rng.uniform(-180, 180, 5), jnp.float32)
    range_m = jnp.asarray(rng.uniform(-100, 100, 5), jnp.float32)
    weight = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0])
    # padding labels may be anything, NaN included (an unlabelled split)
    heading_padded = heading.at[3:].set(jnp.nan)
    range_padded = range_m.at[3:].set(jnp.nan)
    fn = lambda o, h, r, w: losses.coarse_loss(o, h, r, w, angle_loss=angle_loss, rot_weight=1.5)[0]  # noqa: E731
    padded, grad = jax.value_and_grad(fn)(outputs, heading_padded, range_padded, weight)
    alone = fn(outputs[:3], heading[:3], range_m[:3], jnp.ones(3))
    assert float(padded) == pytest.approx(float(alone), rel=1e-6)
    assert np.isfinite(np.asarray(grad)).all()
    np.testing.assert_array_equal(np.asarray(grad[3:]), 0.0)
    np.testing.assert_allclose(np.asarray(grad[:3]), np.asarray(jax.grad(fn)(outputs[:3], heading[:3], range_m[:3],
                                                                             jnp.ones(3))), rtol=1e-5)
    assert float(fn(outputs, heading, range_m, jnp.zeros(5))) == 0.0  # an all-padding batch


def test_coarse_loss_checks_shapes():
    with pytest.raises(AssertionError):
        losses.coarse_loss(jnp.zeros((4, 2)), jnp.zeros(4), jnp.zeros(4))
    with pytest.raises(AssertionError):
        losses.coarse_loss(jnp.zeros((4, 3)), jnp.zeros(3), jnp.zeros(4))


def test_decoded_actions_are_bounded():
    # a plain-angle head can say 1.5 · 180 = 270 deg; a log-range head can say any range
    heading, range_m = losses.decode_outputs(jnp.array([[9.0, 1.5, 0.0], [-9.0, -1.0, 0.0], [0.0, 1.0, 0.0]]),
                                             angle_loss="plain")
    np.testing.assert_allclose(heading, [-90.0, -180.0, -180.0])  # wrapped into [-180, 180)
    np.testing.assert_allclose(range_m, [132.0, -132.0, 0.0])  # clipped to the protocol's 132 m
    heading, _ = losses.decode_outputs(jnp.array([[0.0, 0.0, -1.0]]), angle_loss="trig")  # atan2 says +180
    assert float(heading[0]) == -180.0
    tiny_below = losses.wrap_heading_deg(jnp.float32(-180.00002))  # float32 mod would give 360 - 180 = +180
    assert -180.0 <= float(tiny_below) < 180.0
