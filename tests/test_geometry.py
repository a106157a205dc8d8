import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.pairuav import geometry as g


def test_frame_step_hand_values():
    assert g.frame_step(1) == 0  # frame 1 is only 4 steps before frame 2
    assert g.frame_step(2) == 4
    assert g.frame_step(3) == 9
    assert g.frame_step(54) == 264
    steps = g.frame_step(np.arange(1, 55))
    assert np.all(np.diff(steps)[1:] == 5)


def test_frame_step_of_small_integer_types_does_not_wrap():
    # a PairIndex stores frames as int8; 4 + 5·52 = 264 does not fit in it
    frames = np.arange(1, 55)
    expected = g.frame_step(frames)
    for dtype in (np.int8, np.uint8, np.int16):
        np.testing.assert_array_equal(g.frame_step(frames.astype(dtype)), expected)
        np.testing.assert_array_equal(np.asarray(jax.jit(g.frame_step)(jnp.asarray(frames, dtype))), expected)


@pytest.mark.parametrize("bad", [0, 55, -1, 1.5])
def test_frame_step_rejects_bad_frames(bad):
    with pytest.raises(ValueError, match="frame"):
        g.frame_step(bad)


def test_orbit_state():
    assert g.orbit_state(1) == (0.0, 256.0)
    assert g.orbit_state(2) == (16.0, 254.0)
    assert g.orbit_state(54) == (1056.0, 124.0)


@pytest.mark.parametrize("a,b,heading,range_m", [
    (1, 1, 0.0, 0.0),
    (1, 2, 16.0, -2.0),       # frame 1: a gap of 4 steps
    (2, 1, -16.0, 2.0),
    (2, 3, 20.0, -2.5),
    (2, 11, 180.0, -22.5),    # D = 45: exactly +180
    (11, 2, -180.0, 22.5),    # and -180 the other way
    (2, 29, 180.0, -67.5),    # D = 135: 540 deg wraps to +180
    (1, 38, 16.0, -92.0),     # D = 184: 736 deg wraps to 16
    (1, 54, -24.0, -132.0),   # the largest range
    (54, 1, 24.0, 132.0),
])
def test_pair_label_hand_worked(a, b, heading, range_m):
    h, r = g.pair_label(a, b)
    assert (float(h), float(r)) == (heading, range_m)


def test_pair_label_over_all_pairs():
    fa, fb = g.ordered_frame_pairs()
    assert len(fa) == 2916
    h, r = g.pair_label(fa, fb)
    d = g.frame_step(fb) - g.frame_step(fa)
    assert len(np.unique(d)) == 211
    assert np.all(np.abs(h) <= 180) and np.all(np.abs(r) <= 132)
    assert {-180.0, 180.0} <= set(h.tolist())
    assert np.all(h % 4 == 0) and np.all((2 * r) % 1 == 0)
    # swapping a pair negates both
    h_swap, r_swap = g.pair_label(fb, fa)
    np.testing.assert_array_equal(h_swap, -h)
    np.testing.assert_array_equal(r_swap, -r)


def test_wrap180():
    x = np.array([0, 190, -190, 180, -180, 540, -540, 360, 720, 179.5, -179.5, 1056])
    expected = np.array([0, -170, 170, 180, -180, 180, -180, 0, 0, 179.5, -179.5, -24])
    np.testing.assert_array_equal(g.wrap180(x), expected)
    np.testing.assert_array_equal(jax.jit(g.wrap180)(jnp.asarray(x, jnp.float32)), expected)
    y = np.linspace(-2000, 2000, 4001)
    np.testing.assert_array_equal(g.wrap180(-y), -g.wrap180(y))
    assert np.all(np.abs(g.wrap180(y)) <= 180)
    np.testing.assert_allclose(np.cos(np.deg2rad(g.wrap180(y))), np.cos(np.deg2rad(y)), atol=1e-9)


def test_pair_label_jit_and_vmap_match_numpy():
    fa, fb = g.ordered_frame_pairs()
    h, r = g.pair_label(fa, fb)
    hj, rj = jax.jit(g.pair_label)(jnp.asarray(fa), jnp.asarray(fb))
    np.testing.assert_array_equal(np.asarray(hj), h)
    np.testing.assert_array_equal(np.asarray(rj), r)
    hv, rv = jax.vmap(g.pair_label)(jnp.asarray(fa), jnp.asarray(fb))
    np.testing.assert_array_equal(np.asarray(hv), h)
    np.testing.assert_array_equal(np.asarray(rv), r)


def test_legal_step_differences():
    d_step = g.legal_step_differences()
    assert d_step.size == 211  # the protocol's count
    np.testing.assert_array_equal(d_step, -d_step[::-1])  # swapping a pair negates D
    assert d_step.max() == 264 and 1 not in d_step and 4 in d_step and 5 in d_step


def test_snap_to_lattice_recovers_labels_and_uses_both_cues():
    frame_a, frame_b = g.ordered_frame_pairs()
    heading, range_m = g.pair_label(frame_a, frame_b)
    rng = np.random.default_rng(0)
    noisy_h = heading + rng.uniform(-1.5, 1.5, heading.shape)
    noisy_r = range_m + rng.uniform(-0.2, 0.2, range_m.shape)
    snap = jax.jit(lambda h, r: g.snap_to_lattice(h, r, heading_sigma_deg=30.0, range_sigma_m=10.0))
    for got_h, got_r in (g.snap_to_lattice(noisy_h, noisy_r, heading_sigma_deg=30.0, range_sigma_m=10.0),
                         snap(jnp.asarray(noisy_h, jnp.float32), jnp.asarray(noisy_r, jnp.float32))):
        np.testing.assert_array_equal(np.asarray(got_r), range_m)
        np.testing.assert_array_equal(np.asarray(got_h), heading)
    # D = 20 is (80°, −10 m). A heading read right and a range 8 m off: the heading pulls the range back,
    # because D = 20 ± 90 (a turn away) would cost 45 m of range.
    h, r = g.snap_to_lattice(np.array([81.0]), np.array([-18.0]), heading_sigma_deg=20.0, range_sigma_m=20.0)
    assert (h[0], r[0]) == (80.0, -10.0)
    # the range decides which turn: (80°, −55 m) is D = 110, one turn on from D = 20
    h, r = g.snap_to_lattice(np.array([81.0]), np.array([-54.0]), heading_sigma_deg=20.0, range_sigma_m=20.0)
    assert (h[0], r[0]) == (80.0, -55.0)
    h, r = g.snap_to_lattice(np.array([np.nan, 10.0]), np.array([3.0, np.inf]), heading_sigma_deg=20.0, range_sigma_m=20.0)
    assert np.isnan(h).all() and np.isnan(r).all()  # not silently the first lattice point


def test_camera_pose_follows_the_protocol():
    az, dist = g.orbit_state(np.arange(1, 55))
    pos, rot = g.camera_pose(az, dist)
    assert pos.shape == (54, 3) and rot.shape == (54, 3, 3)
    np.testing.assert_allclose(np.linalg.norm(pos, axis=-1), dist)  # slant distance to the aim point
    np.testing.assert_allclose(pos[:, 2], dist * np.sin(np.deg2rad(45)))
    forward, right = rot[..., 2], rot[..., 0]
    np.testing.assert_allclose(forward, -pos / dist[:, None], atol=1e-12)  # aimed at the target
    np.testing.assert_allclose(np.rad2deg(np.arcsin(-forward[:, 2])), 45.0)  # pitch 45 below the horizon
    np.testing.assert_allclose(right[:, 2], 0, atol=1e-12)  # no roll
    np.testing.assert_allclose(np.einsum("nji,njk->nik", rot, rot), np.broadcast_to(np.eye(3), (54, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0)
    # azimuth 0 puts the camera east of the target, 90 north of it
    np.testing.assert_allclose(g.camera_position(0.0, 100.0), [70.71067812, 0, 70.71067812])
    np.testing.assert_allclose(g.camera_position(90.0, 100.0), [0, 70.71067812, 70.71067812], atol=1e-9)


def test_target_projects_to_image_centre_and_down_is_down():
    K = g.camera_intrinsics(256, 256, g.HFOV_DEG)
    for frame in (1, 17, 54):
        pos, rot = g.camera_pose(*g.orbit_state(frame))
        pixel, depth = g.project(np.zeros(3), pos, rot, K)
        np.testing.assert_allclose(pixel, [128, 128], atol=1e-9)
        assert depth > 0
        # a point nearer the camera on the ground appears lower in the image (larger y)
        nearer = 0.3 * np.array([pos[0], pos[1], 0.0])
        pixel_near, _ = g.project(nearer, pos, rot, K)
        assert pixel_near[1] > 128


def test_apply_action_lands_on_the_target_frame():
    fa, fb = g.ordered_frame_pairs()
    h, r = g.pair_label(fa, fb)
    az, dist = g.apply_action(g.orbit_state(fa), h, r)
    az_b, dist_b = g.orbit_state(fb)
    np.testing.assert_allclose(dist, dist_b)
    np.testing.assert_allclose(g.camera_position(az, dist), g.camera_position(az_b, dist_b), atol=1e-9)


def test_camera_pose_under_jit_and_vmap():
    az, dist = np.array([0.0, 90.0, 1056.0]), np.array([256.0, 200.0, 124.0])
    pos, rot = g.camera_pose(az, dist)
    pos_j, rot_j = jax.jit(jax.vmap(g.camera_pose))(jnp.asarray(az), jnp.asarray(dist))
    np.testing.assert_allclose(np.asarray(pos_j), pos, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(np.asarray(rot_j), rot, atol=1e-5)


def test_altitude_distance_model_and_another_pitch():
    pos = g.camera_position(0.0, 150.0, distance_model="altitude")
    np.testing.assert_allclose(pos, [150.0, 0.0, 150.0])  # pitch 45: as far out as it is high
    np.testing.assert_allclose(g.camera_position(90.0, 100.0, pitch_deg=30.0), [0.0, 86.6025, 50.0], atol=1e-4)
    position, rotation = g.camera_pose(0.0, 100.0, pitch_deg=30.0)
    np.testing.assert_allclose(np.rad2deg(np.arcsin(-rotation[2, 2])), 30.0, atol=1e-6)  # looks 30° down
    with pytest.raises(ValueError, match="distance_model"):
        g.camera_position(0.0, 150.0, distance_model="bogus")


def test_apply_homography_numpy_and_jax_agree_and_stay_finite():
    H = np.array([[1.1, 0.2, 5.0], [-0.1, 0.9, -3.0], [1e-3, 2e-3, 1.0]])
    points = np.array([[0.0, 0.0], [10.0, 20.0], [-3.0, 7.5]])
    homogeneous = np.concatenate([points, np.ones((3, 1))], 1) @ H.T
    np.testing.assert_allclose(g.apply_homography(H, points), homogeneous[:, :2] / homogeneous[:, 2:], rtol=1e-12)
    batched = g.apply_homography(jnp.asarray(np.stack([H, np.eye(3)]), jnp.float32), jnp.asarray(points, jnp.float32))
    assert batched.shape == (2, 3, 2)
    np.testing.assert_allclose(np.asarray(batched[0]), g.apply_homography(H, points), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(batched[1]), points, rtol=1e-6)
    to_infinity = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # w = x: the point x = 0 goes to infinity
    assert np.isfinite(g.apply_homography(to_infinity, np.array([[0.0, 1.0]]))).all()
