"""The protocol's warp: exact on a flat scene, better than copying on the synthetic world's renders, jit- and
vmap-able, the field-of-view fit, the consistent source frames, and bad input."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry, warp
from dreamnav_jax.refine import image_similarity

from numerics import EPS32, WARP_COORD_EPS, warp_atol
from oracles import plane_warp_source_px

PX = 48
HFOV = geometry.HFOV_DEG  # the renderer's, which these flat views are drawn with


def flat_view(azimuth_deg, distance_m, size_px=PX, hfov_deg=60.0):
    """A ray-cast view of the ground plane alone, painted with smooth waves: the scene the plane homography is exact
    for. (H, H, 3) float32 in [−1, 1]."""
    position, rotation = geometry.camera_pose(np.float64(azimuth_deg), np.float64(distance_m))
    K = geometry.camera_intrinsics(size_px, size_px, hfov_deg)
    centres = np.arange(size_px) + 0.5
    u, v = np.meshgrid(centres, centres, indexing="xy")
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ rotation.T
    ground = position + (-position[2] / rays[..., 2])[..., None] * rays
    x, y = ground[..., 0], ground[..., 1]
    return np.stack([np.sin(x / 47.0) * np.cos(y / 53.0), np.sin((x + y) / 61.0), np.cos(x / 71.0 - y / 43.0)],
                    -1).astype(np.float32)


@pytest.mark.parametrize("heading_deg", [40.0, -120.0, 180.0])
def test_a_pure_turn_of_a_flat_scene_is_exact(heading_deg):
    source, target = flat_view(0.0, 200.0), flat_view(heading_deg, 200.0)
    warped, valid = (np.asarray(x) for x in warp.warp_image(source, heading_deg, 0.0, 200.0, hfov_deg=HFOV))
    inside = valid > 0
    assert inside.mean() > 0.5
    error = np.abs(warped - target)[inside]
    assert error.mean() < 0.01 and np.percentile(error, 99) < 0.06  # resampling error only
    assert np.abs(source - target)[inside].mean() > 0.3  # and the views do differ
    # a wrong field of view breaks it
    wrong, _ = warp.warp_image(source, heading_deg, 0.0, 200.0, hfov_deg=45.0)
    assert np.abs(np.asarray(wrong) - target)[inside].mean() > 5 * error.mean()


def test_range_and_turn_together_on_a_flat_scene():
    source, target = flat_view(0.0, 230.0), flat_view(60.0, 190.0)
    warped, valid = (np.asarray(x) for x in warp.warp_image(source, 60.0, -40.0, 230.0, hfov_deg=HFOV))
    assert np.abs(warped - target)[valid > 0].mean() < 0.015
    # the homography maps the source's image of a ground point onto the target's
    H = np.asarray(warp.action_homography(60.0, -40.0, 230.0, PX, HFOV))
    point = np.array([[12.0, -7.0, 0.0]])
    pixel_a, _ = geometry.project(point, *geometry.camera_pose(0.0, 230.0), geometry.camera_intrinsics(PX, PX, HFOV))
    pixel_b, _ = geometry.project(point, *geometry.camera_pose(60.0, 190.0), geometry.camera_intrinsics(PX, PX, HFOV))
    np.testing.assert_allclose(geometry.apply_homography(H, pixel_a), pixel_b, atol=1e-3)


@pytest.fixture(scope="module")
def rendered():
    """The synthetic world's renders of one building: frame 20 and the views after three actions from it."""
    from dreamnav_jax.synth import render, world
    from dreamnav_jax.synth.scene import SceneConfig, generate_scene

    scene = world.to_device(generate_scene(3, "redbrick", SceneConfig(extent_m=256)))
    actions = np.array([[0.0, 0.0], [20.0, -2.5], [-60.0, -7.5], [100.0, 10.0]], np.float32)
    azimuth, distance = geometry.apply_action(geometry.orbit_state(20), actions[:, 0], actions[:, 1])
    views = render.render_orbit(scene, azimuth, distance, size_px=2 * PX, supersample=1)
    views = jax.image.resize(views, (len(actions), PX, PX, 3), "linear")
    return np.asarray(views) * 2 - 1, actions, float(geometry.orbit_state(20)[1])


def test_the_warp_beats_copying_on_rendered_views(rendered):
    views, actions, distance = rendered
    source = views[0]
    for target, (h, r) in zip(views[1:], actions[1:]):
        warped, _ = warp.warp_image(source, h, r, distance, hfov_deg=HFOV, fill=source.mean(axis=(0, 1)))
        ours = float(image_similarity.psnr_db(warped[None], target[None])[0])
        copy = float(image_similarity.psnr_db(source[None], target[None])[0])
        assert ours > copy + 1.0, (h, r, ours, copy)
    # and as a scorer it ranks the true action first among look-alikes, not knowing the source's frame
    candidates = jnp.asarray([[-60.0, -7.5], [-40.0, -7.5], [-80.0, -7.5], [-60.0, 37.5], [0.0, 0.0]])
    scores, frames = warp.warp_scores(source, views[2], candidates, hfov_deg=HFOV)
    assert int(jnp.argmin(scores)) == 0
    assert 1 <= int(frames[0]) <= 54


def test_jit_and_vmap_equal_a_loop():
    rng = np.random.default_rng(0)
    images = rng.uniform(-1, 1, (3, 16, 16, 3)).astype(np.float32)
    heading, range_m = np.array([10.0, -90.0, 180.0], np.float32), np.array([0.0, -20.0, 35.0], np.float32)
    distance = np.array([200.0, 150.0, 180.0], np.float32)
    batched = jax.jit(jax.vmap(functools.partial(warp.warp_image, hfov_deg=HFOV)))(images, heading, range_m, distance)
    for i in range(3):
        one = warp.warp_image(images[i], heading[i], range_m[i], distance[i], hfov_deg=HFOV)
        # the validity mask may differ only where a sample lies within rounding of the source image's edge
        want_px, _ = plane_warp_source_px(heading[i], range_m[i], distance[i], 16, geometry.HFOV_DEG)
        near_edge = np.any((np.abs(want_px) < 1e-3) | (np.abs(want_px - 16) < 1e-3), axis=-1)
        same = np.asarray(batched[1][i]) == np.asarray(one[1])
        assert (same | near_edge).all()
        # two float32 paths of one warp: their coordinates' rounding times the noise image's steepest step
        # (numerics.warp_atol: 2.4e-4 here, for an observed ~2e-5)
        np.testing.assert_allclose(np.asarray(batched[0][i])[same], np.asarray(one[0])[same], rtol=0,
                                   atol=warp_atol(images[i]))
    # the field of view may be traced too (a learned one needs it)
    traced = jax.jit(lambda h: warp.warp_image(images[0], 30.0, 0.0, 200.0, hfov_deg=h)[0])(jnp.float32(55.0))
    np.testing.assert_allclose(np.asarray(traced), np.asarray(warp.warp_image(images[0], 30.0, 0.0, 200.0,
                                                                               hfov_deg=55.0)[0]),
                               rtol=0, atol=warp_atol(images[0]))


@pytest.mark.parametrize("size_px", [16, 64])
def test_the_warps_float32_coordinates_stay_within_the_error_the_tolerances_assume(size_px):
    """The warp's sample coordinates, eager and jit-vmapped, against a float64 ray cast through the ground plane
    (oracles.plane_warp_source_px): within WARP_COORD_EPS·EPS32·size_px, the bound numerics.warp_atol builds on,
    on whatever machine runs this. A warp of the wrong geometry misses by pixels, not by 1e-5."""
    rng = np.random.default_rng(7)
    n = 24
    heading = rng.uniform(-180, 180, n).astype(np.float32)
    range_m = rng.uniform(-60, 60, n).astype(np.float32)
    distance = (190.0 - range_m / 2).astype(np.float32)
    # a coordinate image: bilinear sampling of a linear ramp returns the sample position itself
    ramp = np.zeros((size_px, size_px, 3), np.float32)
    ramp[..., 0], ramp[..., 1] = np.arange(size_px)[None, :], np.arange(size_px)[:, None]
    batched = np.asarray(jax.jit(jax.vmap(lambda h, r, d: warp.warp_image(ramp, h, r, d, hfov_deg=HFOV)[0]))(heading, range_m,
                                                                                              distance))
    bound_px = WARP_COORD_EPS * EPS32 * size_px
    interior_pixels = 0
    for i in range(n):
        want_px, in_front = plane_warp_source_px(heading[i], range_m[i], distance[i], size_px, geometry.HFOV_DEG)
        # away from the edge, where the sampler clamps and the ramp stops being linear
        interior = in_front & np.all((want_px >= 0.5) & (want_px <= size_px - 0.5), axis=-1)
        interior_pixels += int(interior.sum())
        eager = np.asarray(warp.warp_image(ramp, heading[i], range_m[i], distance[i], hfov_deg=HFOV)[0])
        for name, got in (("eager", eager), ("jit-vmapped", batched[i])):
            error_px = np.abs(got[..., :2] - (want_px - 0.5))[interior]
            assert error_px.max(initial=0.0) <= bound_px, (
                f"{name} warp of action {i}: coordinates off by {error_px.max():.3g} px, over the "
                f"{bound_px:.3g} px tests/numerics.py assumes: raise WARP_COORD_EPS, and every tolerance built on it")
    assert interior_pixels > n * size_px ** 2 // 4  # the check saw most of the images


def test_the_consistent_source_frames():
    valid, distances = warp.source_frames(jnp.asarray([-2.0, -2.5, 0.0, -4.0]))
    valid = np.asarray(valid)
    assert np.flatnonzero(valid[0]).tolist() == [0]  # D = 4: only frame 1 → 2
    assert np.flatnonzero(valid[1]).tolist() == list(range(1, 53))  # D = 5: frames 2..53
    assert valid[2].all()  # the self-pair: any frame
    assert valid[3].sum() == 52  # D = 8 is not a label: every frame whose moved step stays on the orbit
    assert float(distances[0]) == 256.0 and float(distances[-1]) == 124.0
    # the estimate lies in the middle of the distances that keep the target on the orbit
    assert float(warp.estimated_source_distance(0.0)) == 190.0
    assert float(warp.estimated_source_distance(-132.0)) == 256.0
    assert float(warp.estimated_source_distance(100.0)) == pytest.approx((124.0 + 156.0) / 2)


def test_the_lattice_scores_equal_the_candidates_scores():
    rng = np.random.default_rng(1)
    source, target = (rng.uniform(-1, 1, (8, 8, 3)).astype(np.float32) for _ in range(2))
    labels = warp.lattice_labels()
    assert labels.shape == (211, 2)
    every = np.asarray(warp.lattice_warp_scores(source, target, hfov_deg=HFOV))
    some = rng.choice(211, 12, replace=False)
    scores, _ = warp.warp_scores(source, target, jnp.asarray(labels[some]), hfov_deg=HFOV)
    np.testing.assert_allclose(np.asarray(scores), every[some], rtol=1e-5)
    # a chunk that does not divide the 2,916 frame pairs: the same scores (the last chunk is padded, then cut)
    np.testing.assert_allclose(np.asarray(warp.lattice_warp_scores(source, target, hfov_deg=HFOV, chunk=1000)), every,
                               rtol=1e-6)
    with pytest.raises(UserError, match="chunk=0"):
        warp.lattice_warp_scores(source, target, hfov_deg=HFOV, chunk=0)


def test_bad_input_is_named():
    image = np.zeros((8, 8, 3), np.float32)
    with pytest.raises(UserError, match="hfov_deg=150"):
        warp.check_hfov(150.0)
    with pytest.raises(UserError, match="hfov_deg=5"):
        warp.check_hfov(5.0)
    with pytest.raises(UserError, match="outside the protocol's actions"):
        warp.check_action(np.array([190.0]), np.array([0.0]))
    with pytest.raises(UserError, match="outside the protocol's actions"):
        warp.check_action(0.0, -140.0)
    with pytest.raises(UserError, match="not a square"):
        warp.warp_image(np.zeros((8, 6, 3)), 0.0, 0.0, 190.0, hfov_deg=HFOV)
    with pytest.raises(UserError, match="the target has shape"):
        warp.warp_scores(image, np.zeros((16, 16, 3), np.float32), jnp.zeros((1, 2)), hfov_deg=HFOV)


def test_refine_with_the_warp_scorer_needs_no_model():
    from dreamnav_jax.refine import refine, refine_over_lattice

    to_uint8 = lambda x: jnp.asarray(np.round((x + 1) * 127.5), jnp.uint8)  # noqa: E731
    frame_a, frame_b = 12, 19  # a legal label: 7 frames on
    truth = np.array(geometry.pair_label(frame_a, frame_b), np.float32)
    distance = float(geometry.orbit_state(frame_a)[1])
    src = to_uint8(flat_view(0.0, distance))
    tgt = to_uint8(flat_view(float(truth[0]), distance + float(truth[1])))
    candidates = jnp.asarray(truth + np.array([[0.0, 0.0], [10.0, 0.0], [-10.0, 0.0], [0.0, 20.0], [40.0, 0.0]]))
    candidates = candidates.at[:, 0].set(geometry.wrap180(candidates[:, 0]))
    result = jax.jit(lambda s, t, c: refine(None, s, t, candidates=c, key=jax.random.key(0), score="warp",
                                            hfov_deg=HFOV))(src, tgt, candidates)
    assert int(result.index) == 0
    batched = refine(None, jnp.stack([src, tgt]), jnp.stack([tgt, src]), candidates=candidates,
                     key=jax.random.key(0), score="warp", hfov_deg=HFOV)
    np.testing.assert_allclose(np.asarray(batched.scores[0]), np.asarray(result.scores), rtol=1e-5)
    every = jax.jit(functools.partial(refine_over_lattice, hfov_deg=HFOV))(src, tgt)
    assert every.scores.shape == (211,)
    np.testing.assert_allclose(np.asarray(every.action), truth)
    with pytest.raises(UserError, match="needs the world model's params"):
        refine(None, src, tgt, candidates=candidates, key=jax.random.key(0), score="denoise")
    with pytest.raises(UserError, match="needs hfov_deg"):
        refine(None, src, tgt, candidates=candidates, key=jax.random.key(0), score="warp")


def test_the_gain_and_robust_warp_scorers_hold_where_the_light_and_parallax_change():
    """A flat scene's true label against wrong ones, the target's exposure changed (every channel × 0.55 in [0, 1]
    and a white-balance shift) and then a third of it overwritten by a bright block (what the plane cannot explain,
    as a tower's parallax). Under the exposure the plain MSE barely tells the truth from a wrong label and the gain
    scorer clearly does; under the block too, the plain MSE picks a wrong label and the robust scorer the truth."""
    from dreamnav_jax.refine import refine

    frame_a, frame_b = 12, 19
    truth = np.array(geometry.pair_label(frame_a, frame_b), np.float32)
    distance = float(geometry.orbit_state(frame_a)[1])
    src = flat_view(0.0, distance)
    tgt = flat_view(float(truth[0]), distance + float(truth[1]))
    unit = (tgt + 1) / 2 * 0.55 * np.array([1.0, 0.9, 1.1], np.float32)  # darker and tinted
    dark = unit * 2 - 1
    to_uint8 = lambda x: jnp.asarray(np.round((np.clip(x, -1, 1) + 1) * 127.5), jnp.uint8)  # noqa: E731
    candidates = np.array(truth + np.array([[0.0, 0.0], [20.0, 0.0], [-20.0, 0.0], [0.0, 30.0], [60.0, 0.0]]),
                          np.float32)
    candidates[:, 0] = geometry.wrap180(candidates[:, 0])

    def scores(score, target):
        return np.asarray(refine(None, to_uint8(src), to_uint8(target), candidates=jnp.asarray(candidates),
                                 score=score, hfov_deg=HFOV).scores)

    gain = scores("warp-gain", dark)
    plain = scores("warp", dark)
    margin = lambda s: np.sort(s)[1] / s[0]  # noqa: E731  (the runner-up's score over the truth's)
    assert np.argmin(gain) == 0 and gain[0] < 0.2 * plain[0]  # the exposure undone at the truth
    assert margin(gain) > 1.2 > 1.1 > margin(plain)  # the plain MSE barely tells the truth from a wrong label
    ratio = gain / scores("warp-gain", tgt)  # the ranking does not see the exposure: the scores only scale with
    assert np.ptp(ratio) < 0.05 * ratio.mean()  # the target's contrast
    blocked = dark.copy()
    blocked[: PX // 3 + 4] = 0.9  # a bright third of the view
    robust = scores("warp-robust", blocked)
    assert np.argmin(robust) == 0
    assert robust[0] < 0.75 * np.sort(robust)[1]  # by a margin (the block costs the truth as much as the others)
    assert np.argmin(scores("warp", blocked)) != 0  # the plain MSE is fooled


def test_reading_the_distance_as_the_altitude_leaves_the_plane_warp_unchanged():
    """Why the distance model cannot be fitted from the warp, and need not be: altitude scales every camera position
    about the aim point, which moves each plane point's image (the plane-to-image homography gains a scaling of the
    plane) but leaves every frame-to-frame homography, the warp, the same."""
    azimuth, distance = (np.asarray(v, np.float64) for v in geometry.orbit_state(np.arange(1, 55)))
    K = geometry.camera_intrinsics(64, 64, 50.0)

    def plane_to_image(model):
        position, rotation = geometry.camera_pose(azimuth, distance, distance_model=model)
        r = np.swapaxes(rotation, -1, -2)  # camera from world
        t = -np.einsum("nij,nj->ni", r, position)
        H = np.einsum("ij,njk->nik", K, np.stack([r[:, :, 0], r[:, :, 1], t], axis=-1))
        return H / H[:, 2:3, 2:3]

    def frame_to_frame(model):  # frame a's image to frame b's, for every ordered pair (a, b)
        H = plane_to_image(model)
        out = np.einsum("bij,ajk->abik", H, np.linalg.inv(H))
        return out / out[..., 2:3, 2:3]

    positions = [geometry.camera_position(azimuth, distance, distance_model=m) for m in ("slant", "altitude")]
    np.testing.assert_allclose(positions[1], positions[0] / np.sin(np.deg2rad(geometry.PITCH_DEG)), rtol=1e-12)
    assert not np.allclose(plane_to_image("altitude"), plane_to_image("slant"), atol=1e-3)  # each view differs...
    np.testing.assert_allclose(frame_to_frame("altitude"), frame_to_frame("slant"), rtol=1e-7, atol=1e-9)  # the warp not
