import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax import losses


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
    np.testing.assert_allclose(g_plus, g_minus, atol=1e-6)
    # as a function of the predicted angle, loss is smooth through the wrap: equal slopes either side
    loss_at = lambda a: losses.trig_loss(jnp.sin(jnp.deg2rad(a)), jnp.cos(jnp.deg2rad(a)), 180.0)  # noqa: E731
    assert float(loss_at(179.9)) == pytest.approx(float(loss_at(-179.9)), rel=1e-3)
    assert float(jax.grad(loss_at)(179.9)) == pytest.approx(-float(jax.grad(loss_at)(-179.9)), rel=1e-3)
    # while the plain loss jumps
    assert float(losses.plain_angle_loss(179.0, -179.0)) > 3.9


def test_heading_from_trig():
    angles = jnp.array([-179.0, -90.0, 0.0, 45.0, 180.0])
    back = losses.heading_from_trig(jnp.sin(jnp.deg2rad(angles)), jnp.cos(jnp.deg2rad(angles)))
    np.testing.assert_allclose(np.abs(back), np.abs(angles), atol=1e-4)


def test_coarse_loss_combines_eq6():
    outputs = jnp.array([[0.0, 0.0, 1.0], [losses.log_range(-5.0), 1.0, 0.0]])
    loss, parts = losses.coarse_loss(outputs, jnp.array([0.0, 90.0]), jnp.array([0.0, -5.0]), rot_weight=2.0)
    assert float(loss) == pytest.approx(0.0, abs=1e-6)
    outputs = jnp.array([[0.5, 0.0, 1.0]])
    loss, parts = losses.coarse_loss(outputs, jnp.array([90.0]), jnp.array([0.0]), rot_weight=2.0)
    assert float(parts["range"]) == pytest.approx(0.25)
    assert float(parts["rot"]) == pytest.approx(2.0)  # (0-1)^2 + (1-0)^2
    assert float(loss) == pytest.approx(0.25 + 2 * 2.0)
