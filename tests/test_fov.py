"""The camera fit (`coarse.fov`): the epipolar fit recovers a known camera from matches at any height above the
ground, checks the pitch, and says what it needs when the pairs cannot constrain it."""

import numpy as np
import pytest

from dreamnav_jax.coarse import fov
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry

SIZE = 256


def projected_matches(frame_pairs, *, hfov_deg, pitch_deg=geometry.PITCH_DEG, distance_model="slant", seed=0,
                      noise_px=0.3, outliers=0.2):
    """Matches (one (M, 2) pair of arrays per frame pair) of random world points up to 80 m above the ground (towers,
    whose parallax a plane's warp cannot explain) seen by the orbit cameras of `frame_pairs` (P, 2) with this camera,
    with pixel noise and a share of wrong matches; and the pairs' labels and source distances."""
    rng = np.random.default_rng(seed)
    K = geometry.camera_intrinsics(SIZE, SIZE, hfov_deg)
    heading, range_m = geometry.pair_label(frame_pairs[:, 0], frame_pairs[:, 1])
    az_a, dist_a = geometry.orbit_state(frame_pairs[:, 0])
    points_a, points_b = [], []
    for h, d, r in zip(heading, dist_a, range_m):
        world = np.c_[rng.uniform(-60, 60, (400, 2)), rng.uniform(0, 80, 400) * (rng.uniform(size=400) < 0.5)]
        cams = [geometry.camera_pose(a, dist, pitch_deg=pitch_deg, distance_model=distance_model)
                for a, dist in ((0.0, d), (h, d + r))]
        (pa, za), (pb, zb) = (geometry.project(world, c, R, K) for c, R in cams)
        seen = (za > 0) & (zb > 0) & np.all((pa > 0) & (pa < SIZE) & (pb > 0) & (pb < SIZE), axis=1)
        pa, pb = pa[seen][:60], pb[seen][:60]
        wrong = rng.uniform(size=len(pb)) < outliers
        pb = np.where(wrong[:, None], rng.uniform(0, SIZE, pb.shape), pb + rng.normal(0, noise_px, pb.shape))
        points_a.append(pa + rng.normal(0, noise_px, pa.shape))
        points_b.append(pb)
    return points_a, points_b, heading, range_m, dist_a


def frame_pairs(n, seed=1):
    pairs = np.random.default_rng(seed).integers(1, geometry.NUM_FRAMES + 1, (n, 2))
    return pairs[pairs[:, 0] != pairs[:, 1]]


@pytest.mark.parametrize("distance_model", ["slant", "altitude"])
def test_the_fit_recovers_a_known_camera_whatever_stands_above_the_ground(distance_model):
    matches = projected_matches(frame_pairs(48), hfov_deg=54.0, distance_model=distance_model)
    fit = fov.fit_camera(*matches, width_px=SIZE, height_px=SIZE)
    assert abs(fit["hfov_deg"] - 54.0) < 0.3, fit["hfov_deg"]
    assert abs(fit["pitch_fit_deg"] - geometry.PITCH_DEG) < 1.0, fit["pitch_fit_deg"]
    assert 0.7 < fit["inlier_share"] < 0.9  # the wrong matches (20 %) are outside
    assert fit["pairs"] == len(matches[0]) and fit["matches"] == sum(map(len, matches[0]))


def test_the_pitch_check_sees_a_camera_of_another_pitch():
    fit = fov.fit_camera(*projected_matches(frame_pairs(48), hfov_deg=54.0, pitch_deg=40.0),
                         width_px=SIZE, height_px=SIZE)
    assert abs(fit["pitch_fit_deg"] - 40.0) < 1.5, fit["pitch_fit_deg"]


def test_a_fit_on_pairs_that_cannot_constrain_the_camera_says_what_it_needs():
    pairs = frame_pairs(12)
    points_a, points_b, heading, range_m, dist = projected_matches(pairs, hfov_deg=54.0)
    with pytest.raises(UserError, match="every pair is a self-pair"):
        fov.fit_camera(points_a[:2], points_b[:2], [0.0, 0.0], [0.0, 0.0], dist[:2], width_px=SIZE, height_px=SIZE)
    # pairs that only change their range move along the optical axis: no information about the field of view
    with pytest.raises(UserError, match=r"2 pair\(s\) that turn .* needs at least 3"):
        fov.fit_camera(points_a[:4], points_b[:4], [10.0, -20.0, 0.0, 0.0], [-2.5, 5.0, 10.0, -5.0], dist[:4],
                       width_px=SIZE, height_px=SIZE)
    few = [p[:2] for p in points_a], [p[:2] for p in points_b]
    with pytest.raises(UserError, match=r"24 SIFT match\(es\) over 12 pairs; the field of view needs at least 32"):
        fov.fit_camera(*few, heading, range_m, dist, width_px=SIZE, height_px=SIZE)
    with pytest.raises(UserError, match="the same pairs"):
        fov.fit_camera(points_a, points_b[:3], heading, range_m, dist, width_px=SIZE, height_px=SIZE)


def test_essential_matrices_hold_for_points_off_the_ground():
    rng = np.random.default_rng(3)
    world = np.c_[rng.uniform(-40, 40, (20, 2)), rng.uniform(0, 60, 20)]
    E = fov.essential_matrices(np.array([72.0]), np.array([-12.5]), np.array([230.0]))[0]
    rays = []
    for az, d in ((0.0, 230.0), (72.0, 217.5)):
        position, rotation = geometry.camera_pose(az, d)
        camera = (world - position) @ rotation
        rays.append(camera / camera[:, 2:])
    residual = np.einsum("ni,ij,nj->n", rays[1], E, rays[0])
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
