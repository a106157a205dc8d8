import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.models import resnet, vit

from oracles import export_big_vision_npz

TINY = vit.ViTConfig(variant="mu", image_px=32, patch_px=8, in_channels=5, outputs=3)


def test_vit_shapes_and_zero_head():
    model = vit.ViT(TINY, nnx.Rngs(0))
    out = model(jnp.ones((2, 32, 32, 5)))
    assert out.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(out), 0.0)  # zero-initialised head
    for variant in ("Ti", "S"):
        width = vit.VARIANTS[variant][0]
        m = nnx.eval_shape(lambda: vit.ViT(vit.ViTConfig(variant=variant, image_px=224, in_channels=5, outputs=3), nnx.Rngs(0)))
        assert m.pos_embedding.shape == (1, 196, width)


def test_vit_is_a_pure_function_of_its_params():
    model = vit.ViT(TINY, nnx.Rngs(0))
    graphdef, params = nnx.split(model, nnx.Param)
    params = jax.tree.map(lambda p: p + 0.01, params)  # move the zero head
    apply = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
    x = jax.random.normal(jax.random.key(1), (2, 32, 32, 5))
    a, b = apply(params, x), apply(params, x)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.allclose(np.asarray(a[0]), np.asarray(a[1]))


def test_big_vision_npz_round_trip_widens_rgb_to_five_channels(tmp_path):
    rgb_config = vit.ViTConfig(variant="mu", image_px=32, patch_px=8, in_channels=3, outputs=10)
    pretrained = vit.ViT(rgb_config, nnx.Rngs(3))
    path = tmp_path / "augreg_mu.npz"
    export_big_vision_npz(pretrained, path)
    with np.load(path) as z:
        assert "Transformer/encoderblock_0/MultiHeadDotProductAttention_0/query/kernel" in z.files
        assert z["embedding/kernel"].shape == (8, 8, 3, 96)

    model = vit.ViT(TINY, nnx.Rngs(4))
    report = vit.load_big_vision_npz(model, path)
    assert report["widened"] == ["embedding/kernel"] and report["kept"] == ["head/bias", "head/kernel"]
    kernel = np.asarray(model.embedding.kernel[...])
    np.testing.assert_array_equal(kernel[:, :, :3], np.asarray(pretrained.embedding.kernel[...]))
    np.testing.assert_array_equal(kernel[:, :, 3:], 0.0)
    # with zero displacement channels, the widened encoder computes what the RGB one did
    rgb = jax.random.normal(jax.random.key(0), (1, 32, 32, 3))
    five = jnp.concatenate([rgb, jnp.zeros((1, 32, 32, 2))], -1)
    features = lambda m, x: m.Transformer(jnp.concatenate(  # noqa: E731
        [jnp.broadcast_to(m.cls[...], (1, 1, 96)), m.embedding(x).reshape(1, 16, 96) + m.pos_embedding[...]], 1))
    np.testing.assert_allclose(np.asarray(features(model, five)), np.asarray(features(pretrained, rgb)), atol=1e-5)


def test_pos_embedding_resized_for_another_grid(tmp_path):
    path = tmp_path / "w.npz"
    export_big_vision_npz(vit.ViT(vit.ViTConfig(variant="mu", image_px=32, patch_px=8, in_channels=3, outputs=3), nnx.Rngs(0)), path)
    model = vit.ViT(vit.ViTConfig(variant="mu", image_px=64, patch_px=8, in_channels=5, outputs=3), nnx.Rngs(0))
    report = vit.load_big_vision_npz(model, path)
    assert report["resized"] == ["pos_embedding"] and model.pos_embedding.shape == (1, 64, 96)


def test_bad_weights_are_named(tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        vit.load_big_vision_npz(vit.ViT(TINY, nnx.Rngs(0)), tmp_path / "none.npz")
    np.savez(tmp_path / "other.npz", something=np.zeros(3))
    with pytest.raises(UserError, match="no array"):
        vit.load_big_vision_npz(vit.ViT(TINY, nnx.Rngs(0)), tmp_path / "other.npz")


def test_resnet_shapes():
    model = resnet.ResNet(resnet.ResNetConfig(widths=(8, 16), blocks=(1, 1), groups=4, in_channels=6, outputs=3), nnx.Rngs(0))
    out = model(jnp.ones((2, 32, 32, 6)))
    assert out.shape == (2, 3)


def test_a_model_refuses_unset_sizes():
    with pytest.raises(UserError, match="image_px"):
        vit.ViT(vit.ViTConfig(variant="nano"), nnx.Rngs(0))
    with pytest.raises(UserError, match="in_channels"):
        resnet.ResNet(resnet.ResNetConfig(widths=(8,), blocks=(1,), groups=4), nnx.Rngs(0))
