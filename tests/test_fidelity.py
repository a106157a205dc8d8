"""Image fidelity measures: PSNR on the [−1, 1] range, SSIM, and the blurred-copy floor."""

import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.pairuav import splits
from dreamnav_jax.refine import image_similarity


def test_psnr_mse_and_ssim_values():
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(-1, 1, (2, 24, 24, 3)), jnp.float32)
    assert float(image_similarity.mse(a, a + 0.1)[0]) == pytest.approx(0.01, rel=1e-4)
    assert float(image_similarity.psnr_db(a, a + 0.1)[0]) == pytest.approx(10 * np.log10(4 / 0.01), rel=1e-4)
    np.testing.assert_allclose(np.asarray(image_similarity.ssim(a, a)), 1.0, atol=1e-5)
    noisy = a + jnp.asarray(rng.normal(0, 0.3, a.shape), jnp.float32)
    assert float(image_similarity.ssim(a, noisy)[0]) < 0.9
    assert float(image_similarity.ssim(a, -a)[0]) < 0.0  # structure inverted


def test_blurred_copy_keeps_block_means():
    rng = np.random.default_rng(1)
    a = jnp.asarray(rng.uniform(-1, 1, (1, 16, 16, 3)), jnp.float32)
    blurred = image_similarity.blurred_copy(a, 4)
    assert blurred.shape == a.shape
    flat = jnp.full_like(a, 0.25)
    np.testing.assert_allclose(np.asarray(image_similarity.blurred_copy(flat, 4)), 0.25, atol=1e-6)
    assert float(image_similarity.psnr_db(blurred, a)[0]) < 40.0


def test_the_fidelity_sample_has_no_self_pair_and_visible_wrong_actions(full_root):
    from dreamnav_jax.pairuav import dataset, geometry
    from dreamnav_jax.refine.fidelity import WRONG_ACTIONS, wrong_actions

    index = dataset.load_index(full_root, "train", progress=False)
    rows = splits.sample_moving_pairs(index, 400, seed=0)
    assert len(rows) == 400 and len(np.unique(rows)) == 400
    assert np.all(index.frame_a[rows] != index.frame_b[rows]) and np.all(index.image_a[rows] != index.image_b[rows])
    assert np.array_equal(rows, splits.sample_moving_pairs(index, 400, seed=0))  # seeded
    for frame_a, frame_b in ((1, 54), (54, 1), (20, 30), (2, 2)):
        label = np.array(geometry.pair_label(frame_a, frame_b), np.float32)
        distance = float(geometry.orbit_state(frame_a)[1])
        wrong = wrong_actions(label, distance)
        assert wrong.shape == (2 * len(WRONG_ACTIONS), 2)
        offsets = np.abs(np.stack([geometry.wrap180(wrong[:, 0] - label[0]), wrong[:, 1] - label[1]], -1))
        assert np.all((offsets[:, 0] >= 10) | (offsets[:, 1] >= 45))  # none a model could not see
        assert np.all(np.abs(wrong[:, 1]) <= geometry.MAX_ABS_RANGE_M)
        assert np.all((distance + wrong[:, 1] >= 124 - 1e-3) & (distance + wrong[:, 1] <= 256 + 1e-3))
