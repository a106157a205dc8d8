"""Matching, splatting (eq. 1) and dual-cue fusion (eq. 2), and the features they start from."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.coarse import cues
from dreamnav_jax.data import features
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import dataset
from dreamnav_jax.pairuav.geometry import apply_homography
from dreamnav_jax.synth import layout

from numerics import EPS32
from oracles import splat_displacements_reference


def test_splat_matches_direct_evaluation_of_eq1():
    rng = np.random.default_rng(0)
    points = rng.uniform([0, 0], [32, 24], (40, 2)).astype(np.float32)
    disp = rng.normal(0, 5, (40, 2)).astype(np.float32)
    weights = rng.uniform(0, 1, 40).astype(np.float32)
    weights[::4] = 0.0  # dropped matches
    got = jax.jit(cues.splat_displacements, static_argnames=("height", "width", "sigma_px"))(
        points, disp, weights, height=24, width=32, sigma_px=3.0)
    want = splat_displacements_reference(points, disp, weights, 24, 32, sigma_px=3.0)
    assert got.shape == (24, 32, 2)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-4, rtol=1e-4)


def test_pure_translation_gives_a_constant_field():
    ys, xs = np.mgrid[2:24:3, 2:32:3]
    points = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float32) + 0.3
    disp = np.tile(np.array([[4.0, -2.5]], np.float32), (len(points), 1))
    field = np.asarray(cues.splat_displacements(points, disp, np.ones(len(points), np.float32), 24, 32, sigma_px=3.0))
    # constant up to eq. 1's ε, which shrinks the field by ε/(Σκ + ε) where the kernels' sum Σκ is smallest (the
    # corners; from the float64 reference): that, plus float32 rounding of the two sums over K points (γ_K each)
    shrink = 1.0 - splat_displacements_reference(points, np.ones_like(disp), np.ones(len(points)), 24, 32,
                                                 sigma_px=3.0)
    rtol = shrink.max() + 2 * len(points) * EPS32
    np.testing.assert_allclose(field, np.broadcast_to([4.0, -2.5], field.shape), rtol=rtol)
    # a field far from any match shrinks to zero, as eq. 1 intends
    lonely = np.asarray(cues.splat_displacements(points[:1], disp[:1], np.ones(1, np.float32), 24, 32, sigma_px=1.0))
    assert np.abs(lonely[-1, -1]).max() < 1e-3 and np.abs(lonely[2, 2] - [4.0, -2.5]).max() < 1e-2


def test_zero_weights_give_zero_field():
    field = cues.splat_displacements(jnp.ones((5, 2)), jnp.ones((5, 2)), jnp.zeros(5), 8, 8, sigma_px=2.0)
    assert float(jnp.abs(field).max()) == 0.0


def test_mutual_nn_with_ratio_test():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (12, 128)).astype(np.uint8)
    perm = rng.permutation(12)
    b = np.clip(a[perm].astype(int) + rng.integers(-3, 4, (12, 128)), 0, 255).astype(np.uint8)
    b[11] = b[10]  # make b's last two slots identical: whatever matches them is ambiguous
    valid_a, valid_b = np.ones(12, bool), np.ones(12, bool)
    valid_a[0] = False  # a padding slot never matches
    index, confidence, matched = cues.match_mutual_nn(a, valid_a, b, valid_b, ratio=0.9)
    index, confidence, matched = map(np.asarray, (index, confidence, matched))
    inverse = np.argsort(perm)
    ambiguous = set(perm[[10, 11]].tolist())
    for i in range(12):
        if i == 0 or i in ambiguous:
            assert not matched[i]
        else:
            assert matched[i] and index[i] == inverse[i] and 0.1 < confidence[i] <= 1.0
    assert np.all(confidence[~matched] == 0)


def test_a_match_without_runner_up_is_no_match():
    """With one valid keypoint in b, the ratio test has no second distance: no match, confidence 0."""
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, (3, 128)).astype(np.uint8)
    b = np.zeros((4, 128), np.uint8)
    b[0] = a[0]  # a perfect match, but the only valid slot of b
    index, confidence, matched = cues.match_mutual_nn(a, np.ones(3, bool), b, np.array([True, False, False, False]))
    assert not np.asarray(matched).any()
    np.testing.assert_array_equal(np.asarray(confidence), 0.0)


def test_a_tie_is_no_match():
    """b holding a's descriptor twice: best and runner-up are both exact, the ratio 0/0; not a confident match."""
    rng = np.random.default_rng(3)
    a = rng.integers(0, 256, (3, 128)).astype(np.uint8)
    b = np.stack([a[0], a[0], rng.integers(0, 256, 128).astype(np.uint8)])
    _, confidence, matched = cues.match_mutual_nn(a, np.ones(3, bool), b, np.ones(3, bool))
    assert not bool(matched[0]) and float(confidence[0]) == 0.0


def test_public_functions_check_their_shapes():
    with pytest.raises(AssertionError):
        cues.splat_displacements(jnp.ones((5, 2)), jnp.ones((4, 2)), jnp.ones(5), 8, 8, sigma_px=2.0)
    with pytest.raises(AssertionError):
        cues.match_mutual_nn(jnp.ones((5, 128)), jnp.ones(4, bool), jnp.ones((5, 128)), jnp.ones(5, bool))
    with pytest.raises(AssertionError):
        cues.dual_cue(jnp.ones((8, 8, 4)), jnp.ones((5, 2)), jnp.ones((5, 2)), jnp.ones(5))


def test_homography_from_four_points():
    rng = np.random.default_rng(1)
    H = np.array([[1.1, 0.2, 5.0], [-0.1, 0.9, -3.0], [1e-3, 2e-3, 1.0]])
    src = rng.uniform(0, 64, (4, 2))
    got = np.asarray(cues.homography_from_4(jnp.asarray(src, jnp.float32), jnp.asarray(apply_homography(H, src), jnp.float32)))
    probe = rng.uniform(0, 64, (20, 2))
    np.testing.assert_allclose(apply_homography(got, probe), apply_homography(H, probe), atol=2e-3)
    collinear = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.0, 5.0]], np.float32)
    degenerate = np.asarray(cues.homography_from_4(collinear, collinear + 1))
    assert not np.all(np.isfinite(degenerate)) or abs(np.linalg.det(degenerate)) < 1e-6


def test_verify_homography_keeps_the_inliers_of_one_homography():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, -0.3, 20.0], [0.3, 0.9, -10.0], [5e-4, -3e-4, 1.0]])  # rotation, zoom and perspective
    src = rng.uniform(0, 128, (96, 2))
    tgt = apply_homography(H, src)
    outlier = rng.random(96) < 0.6
    tgt[outlier] = rng.uniform(0, 128, (outlier.sum(), 2))
    weights = rng.uniform(0.3, 1.0, 96).astype(np.float32)
    weights[-6:] = 0.0  # unmatched slots stay unmatched
    verify = jax.jit(cues.verify_homography, static_argnames=("threshold_px", "min_inliers", "fallback"))
    kept = np.asarray(verify(src.astype(np.float32), tgt.astype(np.float32), weights, threshold_px=2.0, min_inliers=8))
    good = ~outlier & (weights > 0)
    assert np.mean(kept[good] > 0) > 0.9
    assert np.all(kept[~good] == 0)
    np.testing.assert_array_equal(kept[kept > 0], weights[kept > 0])  # kept matches keep their confidence
    # too few consistent matches: nothing is kept
    few = np.asarray(verify(src.astype(np.float32), tgt.astype(np.float32), weights, threshold_px=2.0, min_inliers=60))
    assert np.all(few == 0)
    # ... unless the unverified pair keeps its matches as they are
    kept_all = verify(src.astype(np.float32), tgt.astype(np.float32), weights, threshold_px=2.0, min_inliers=60,
                      fallback="keep")
    np.testing.assert_array_equal(np.asarray(kept_all), weights)
    verified = verify(src.astype(np.float32), tgt.astype(np.float32), weights, threshold_px=2.0, min_inliers=8,
                      fallback="keep")
    np.testing.assert_array_equal(np.asarray(verified), kept)


def test_dual_cue_of_a_shifted_image(rendered_image):
    """A rendered view and the same view shifted by (5, 3) px: D-hat is (5/W, 3/H) where matched."""
    dx, dy, size = 5, 3, 96
    src = rendered_image[10:10 + size, 10:10 + size]
    tgt = rendered_image[10 - dy:10 - dy + size, 10 - dx:10 - dx + size]  # content moves by (+dx, +dy)
    config = features.FeatureConfig(max_keypoints=256)
    f_src, f_tgt = features.extract_padded(src, config), features.extract_padded(tgt, config)
    assert f_src[3].sum() > 40
    x = cues.pair_dual_cue(src, f_src[0], f_src[1], f_src[3], f_tgt[0], f_tgt[1], f_tgt[3],
                           config=cues.CueConfig(sigma_px=4.0))
    assert x.shape == (size, size, 5)
    np.testing.assert_allclose(np.asarray(x[..., :3]), src / 127.5 - 1, atol=1e-6)
    index, confidence, matched = cues.match_mutual_nn(f_src[1], f_src[3], f_tgt[1], f_tgt[3])
    shift = np.asarray(f_tgt[0])[np.asarray(index)] - np.asarray(f_src[0])
    good = np.asarray(matched) & (np.asarray(confidence) > 0.2)
    assert good.sum() > 20
    assert np.median(np.abs(shift[good] - [dx, dy]), axis=0).max() < 0.5  # SIFT sub-pixel positions
    # near the matched source keypoints the field equals the shift, normalised by the image size
    rows = np.clip(np.asarray(f_src[0])[good][:, 1].astype(int), 0, size - 1)
    cols = np.clip(np.asarray(f_src[0])[good][:, 0].astype(int), 0, size - 1)
    field = np.asarray(x[rows, cols, 3:])
    np.testing.assert_allclose(np.median(field, axis=0), [dx / size, dy / size], atol=0.2 / size)


def test_batched_dual_cue_and_feature_resolution():
    rng = np.random.default_rng(2)
    kp = rng.uniform(0, 64, (2, 30, 2)).astype(np.float32)
    desc = rng.integers(0, 256, (2, 30, 128)).astype(np.uint8)
    valid = np.ones((2, 30), bool)
    images = rng.integers(0, 256, (2, 32, 32, 3)).astype(np.uint8)
    # features taken on 64 px images, the model sees 32 px: identical descriptors match, shift halves
    x = cues.dual_cue_batch(images, kp, desc, valid, kp + np.array([8.0, 0.0], np.float32), desc, valid,
                            config=cues.CueConfig(sigma_px=3.0), feature_size_px=jnp.array([64.0, 64.0]))
    assert x.shape == (2, 32, 32, 5)
    dx_hat = np.asarray(x[..., 3])
    assert dx_hat.max() <= 4.0 / 32 + 1e-6  # eps only ever shrinks the field
    assert np.median(dx_hat) == pytest.approx(4.0 / 32, rel=1e-3)
    np.testing.assert_allclose(np.asarray(x[..., 4]), 0.0, atol=1e-6)


def test_verification_fallback_reaches_the_field():
    """A pair no homography explains: "keep" splats the raw matches (the unverified field), "drop" nothing."""
    rng = np.random.default_rng(3)
    kp_src = rng.uniform(0, 64, (30, 2)).astype(np.float32)
    kp_tgt = rng.uniform(0, 64, (30, 2)).astype(np.float32)  # random displacements: no common homography
    desc = rng.integers(0, 256, (30, 128)).astype(np.uint8)
    valid = np.ones(30, bool)
    image = rng.integers(0, 256, (32, 32, 3)).astype(np.uint8)
    args = (image, kp_src, desc, valid, kp_tgt, desc, valid)
    common = dict(sigma_px=3.0, verify_min_inliers=25)
    plain = cues.pair_dual_cue(*args, config=cues.CueConfig(sigma_px=3.0), feature_size_px=jnp.array([64.0, 64.0]))
    keep = cues.pair_dual_cue(*args, config=cues.CueConfig(verify="homography", verify_fallback="keep", **common),
                              feature_size_px=jnp.array([64.0, 64.0]))
    drop = cues.pair_dual_cue(*args, config=cues.CueConfig(verify="homography", **common),
                              feature_size_px=jnp.array([64.0, 64.0]))
    assert np.abs(np.asarray(plain[..., 3:])).max() > 0.01
    np.testing.assert_array_equal(np.asarray(keep), np.asarray(plain))
    np.testing.assert_array_equal(np.asarray(drop[..., 3:]), 0.0)
    with pytest.raises(UserError, match="verify_fallback"):
        cues.CueConfig(verify_fallback="Keep")
    with pytest.raises(ValueError, match="fallback"):
        cues.verify_homography(kp_src, kp_tgt, np.ones(30, np.float32), threshold_px=2.0, min_inliers=8, fallback="Keep")


@pytest.fixture(scope="module")
def rendered_image():
    from dreamnav_jax.synth import world
    from dreamnav_jax.synth.scene import SceneConfig, generate_scene

    return world.render_frames(generate_scene(0, "redbrick", SceneConfig(extent_m=256)), [40], 128)[40]


def test_feature_cache(tmp_path, rendered_image, monkeypatch):
    layout.write_building(tmp_path, "train", "0001", {1: rendered_image, 2: rendered_image[:, ::-1].copy()})
    index = dataset.load_index(tmp_path, "train", progress=False)
    config = features.FeatureConfig(max_keypoints=64)
    feats = features.load_features(index, config, progress=False)
    assert feats.keypoints_px.shape == (2, 64, 2) and feats.descriptors.shape == (2, 64, 128)
    assert feats.valid.sum(1).min() > 10 and feats.image_size_px.tolist() == [[128, 128], [128, 128]]
    assert np.all(np.diff(feats.scores[0][feats.valid[0]]) <= 0)
    assert np.all(feats.keypoints_px[~feats.valid] == 0)

    def no_extraction(*a, **k):
        raise AssertionError("features extracted again although nothing changed")

    monkeypatch.setattr(features, "extract_padded", no_extraction)
    again = features.load_features(index, config, progress=False)
    np.testing.assert_array_equal(again.descriptors, feats.descriptors)
    with pytest.raises(AssertionError, match="again"):  # another config is another cache
        features.load_features(index, features.FeatureConfig(max_keypoints=32), progress=False)
