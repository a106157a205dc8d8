import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.models import resnet, vit
from dreamnav_jax.models.convert import abstract_module

from oracles import export_big_vision_npz

TINY = vit.ViTConfig(variant="mu", image_px=32, patch_px=8, in_channels=5, outputs=3)


def test_vit_shapes_and_zero_head():
    model = vit.ViT(TINY, nnx.Rngs(0))
    out = model(jnp.ones((2, 32, 32, 5)))
    assert out.shape == (2, 3)
    np.testing.assert_array_equal(np.asarray(out), 0.0)  # zero-initialised head
    for variant in ("Ti", "S"):
        width = vit.VARIANTS[variant][0]
        m = abstract_module(lambda rngs: vit.ViT(vit.ViTConfig(variant=variant, image_px=224, in_channels=5, outputs=3), rngs))
        assert m.pos_embedding.shape == (1, 196, width)


def test_vit_is_a_pure_function_of_its_params():
    model = vit.ViT(TINY, nnx.Rngs(0))
    graphdef, params = nnx.split(model, nnx.Param)
    # move the zero head by random amounts: a uniform shift (+0.01 everywhere) makes the head's output the same for
    # every input (LayerNorm's features sum to zero), and the two samples below then differed only by rounding
    leaves, treedef = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(2), len(leaves))
    params = jax.tree.unflatten(treedef, [p + 0.01 * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys)])
    apply = jax.jit(lambda p, x: nnx.merge(graphdef, p)(x))
    x = jax.random.normal(jax.random.key(1), (2, 32, 32, 5))
    a, b = apply(params, x), apply(params, x)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.abs(np.asarray(a[0]) - np.asarray(a[1])).max() > 1e-3  # another input, another output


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


AUGREG = Path(__file__).parent / "fixtures" / "parity" / "augreg_vit_manifest.json"


def test_published_augreg_layouts_map_onto_our_vit_s_and_b():
    """Every array of the published AugReg ViT-S/16 and ViT-B/16 npz files (names and shapes from the code that wrote
    them, `tools/augreg_manifest.py`) is a parameter of ours at 224 px, and every parameter of ours but the head
    comes from one: the patch embedding widened 3 → 5 channels, the class token's position row folded away."""
    manifest = json.loads(AUGREG.read_text())
    for name, variant in (("S/16", "S"), ("B/16", "B")):
        width = vit.VARIANTS[variant][0]
        config = vit.ViTConfig(variant=variant, image_px=224, patch_px=16, in_channels=5, outputs=3)
        flat = nnx.to_flat_state(nnx.state(abstract_module(lambda rngs: vit.ViT(config, rngs)), nnx.Param))
        ours = {vit.big_vision_name(k): tuple(v.get_value().shape) for k, v in flat}
        theirs = {vit.from_vit_jax_name(k): tuple(shape) for k, shape in manifest[name].items()}
        assert len(theirs) == len(manifest[name]) == len(ours) == 200
        assert set(theirs) == set(ours)
        assert theirs.pop("pos_embedding") == (1, 197, width) and ours.pop("pos_embedding") == (1, 196, width)
        assert theirs.pop("embedding/kernel") == (16, 16, 3, width) and ours.pop("embedding/kernel") == (16, 16, 5, width)
        assert theirs.pop("head/kernel") == (width, 21843) and ours.pop("head/kernel") == (width, 3)
        assert theirs.pop("head/bias") == (21843,) and ours.pop("head/bias") == (3,)
        assert theirs == ours


def test_an_augreg_layout_file_computes_what_the_big_vision_one_does(tmp_path):
    """The same weights in vision_transformer's layout (pre-linen names; the position embedding added after the class
    token, so with a row for it) and in big_vision's load into the same function."""
    config = vit.ViTConfig(variant="mu", image_px=32, patch_px=8, in_channels=3, outputs=10)
    source = vit.ViT(config, nnx.Rngs(3))
    source.cls.set_value(jax.random.normal(jax.random.key(1), source.cls.shape))
    export_big_vision_npz(source, tmp_path / "bv.npz")
    with np.load(tmp_path / "bv.npz") as z:
        arrays = dict(z)
    rename = {"MultiHeadDotProductAttention_0": "MultiHeadDotProductAttention_1", "LayerNorm_1": "LayerNorm_2",
              "MlpBlock_0": "MlpBlock_3"}
    old = {}
    for key, value in arrays.items():
        parts = key.split("/")
        if len(parts) > 2 and parts[1].startswith("encoderblock_"):
            parts[2] = rename.get(parts[2], parts[2])
        old["/".join(parts)] = value
    cls_row = np.asarray(jax.random.normal(jax.random.key(2), (1, 1, 96)))
    old[vit.VIT_JAX_POS] = np.concatenate([cls_row, old.pop("pos_embedding")], axis=1)
    old["cls"] = arrays["cls"] - cls_row  # vit_jax adds the row to the class token: the same sum
    old["pre_logits/kernel"] = np.zeros((1,))  # an identity in these checkpoints; not ours
    np.savez(tmp_path / "vit_jax.npz", **old)
    images = jax.random.normal(jax.random.key(0), (2, 32, 32, 5))
    outputs = []
    for name in ("bv.npz", "vit_jax.npz"):
        model = vit.ViT(TINY, nnx.Rngs(4))
        report = vit.load_big_vision_npz(model, tmp_path / name, load_head=False)
        assert report["layout"] == ("vit_jax" if name == "vit_jax.npz" else "big_vision")
        outputs.append(np.asarray(model.Transformer(jnp.concatenate(
            [jnp.broadcast_to(model.cls[...], (2, 1, 96)), model.embedding(images).reshape(2, 16, 96)
             + model.pos_embedding[...]], 1))))
    np.testing.assert_allclose(outputs[1], outputs[0], atol=1e-5)


def test_tanh_gelu_is_a_config_choice():
    exact = vit.MlpBlock(8, 16, nnx.Rngs(0))
    tanh = vit.MlpBlock(8, 16, nnx.Rngs(0), approximate_gelu=True)
    x = jax.random.normal(jax.random.key(0), (4, 8))
    difference = float(jnp.max(jnp.abs(exact(x) - tanh(x))))
    assert 0 < difference < 1e-2
    assert vit.ViT(dataclasses.replace(TINY, approximate_gelu=True), nnx.Rngs(0)).Transformer.blocks[0].MlpBlock_0.approximate_gelu
