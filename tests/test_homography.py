import numpy as np
import pytest

from dreamnav_jax.coarse import homography
from dreamnav_jax.pairuav import geometry


@pytest.fixture(scope="module")
def baseline():
    return homography.GeometricBaseline(128, 128, geometry.HFOV_DEG)


def views_of_ground_points(a, b, n=60, noise_px=0.3, outliers=0.2, seed=0):
    """Matched pixels of random ground points seen from frames a and b, with noise and wrong matches."""
    rng = np.random.default_rng(seed)
    K = geometry.camera_intrinsics(128, 128, geometry.HFOV_DEG)
    heading, _ = geometry.pair_label(a, b)
    points = np.concatenate([rng.uniform(-60, 60, (n, 2)), np.zeros((n, 1))], 1)
    # the scene's absolute azimuth does not matter: put frame a at an arbitrary one
    az0 = 123.0
    pa, _ = geometry.project(points, *geometry.camera_pose(az0, geometry.orbit_state(a)[1]), K)
    pb, _ = geometry.project(points, *geometry.camera_pose(az0 + heading, geometry.orbit_state(b)[1]), K)
    visible = np.all((pa > 0) & (pa < 128) & (pb > 0) & (pb < 128), axis=1)
    pa, pb = pa[visible] + rng.normal(0, noise_px, pa[visible].shape), pb[visible] + rng.normal(0, noise_px, pb[visible].shape)
    wrong = rng.random(len(pa)) < outliers
    pb[wrong] = rng.uniform(0, 128, (wrong.sum(), 2))
    return pa, pb


def test_model_homographies_are_exact():
    frame_a, frame_b, H = homography.orbit_homographies(128, 128, geometry.HFOV_DEG)
    assert H.shape == (2916, 3, 3)
    for i in (0, 100, 1500, 2915):
        pa, pb = views_of_ground_points(frame_a[i], frame_b[i], noise_px=0.0, outliers=0.0)
        np.testing.assert_allclose(geometry.apply_homography(H[i], pa), pb, atol=1e-6)


@pytest.mark.parametrize("a,b", [(1, 2), (10, 3), (20, 40), (54, 1), (30, 31)])
def test_recovers_the_label_from_noisy_matches(baseline, a, b):
    pa, pb = views_of_ground_points(a, b)
    if len(pa) < 20:
        pytest.skip("too few common ground points in view for this pair")
    (heading, range_m), ok = baseline.predict(pa, pb)
    assert ok
    assert (heading, range_m) == tuple(map(float, geometry.pair_label(a, b)))


def test_too_few_matches_falls_back_to_no_motion(baseline):
    (heading, range_m), ok = baseline.predict(np.zeros((3, 2)), np.zeros((3, 2)))
    assert not ok and heading == 0.0 and range_m == 0.0
