"""The shared training machinery: parameter rules by path, the optimizer's decay mask, log.jsonl, resume checks."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamnav_jax import optim, run_log, training
from dreamnav_jax.coarse.model import CoarseConfig, build_model
from dreamnav_jax.errors import UserError
from dreamnav_jax.models.vit import ViTConfig


@pytest.fixture(scope="module")
def vit_params():
    config = CoarseConfig(image_px=16, vit=ViTConfig(variant="nano", patch_px=8))
    return nnx.split(build_model(config))[1]


def paths_where(tree, predicate=bool):
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return sorted(optim.param_path(path) for path, leaf in leaves if predicate(leaf))


def test_weight_decay_applies_to_kernels_only(vit_params):
    decayed = paths_where(optim.decay_mask(vit_params))
    block = [f"Transformer/blocks/{i}/{name}/kernel" for i in range(2) for name in (
        "MlpBlock_0/Dense_0", "MlpBlock_0/Dense_1", "MultiHeadDotProductAttention_0/key",
        "MultiHeadDotProductAttention_0/out", "MultiHeadDotProductAttention_0/query",
        "MultiHeadDotProductAttention_0/value")]
    assert decayed == sorted(block + ["embedding/kernel", "head/kernel"])
    # what a shape rule (ndim > 1) got wrong: attention biases (heads, head_dim), the class token, positions
    not_decayed = paths_where(optim.decay_mask(vit_params), lambda leaf: not leaf)
    assert "Transformer/blocks/0/MultiHeadDotProductAttention_0/query/bias" in not_decayed
    assert {"cls", "pos_embedding"} <= set(not_decayed)


def test_the_optimizer_decays_what_the_mask_says(vit_params):
    optimizer = optim.make_optimizer(vit_params, learning_rate=0.1, warmup_steps=1, steps=10, weight_decay=0.5,
                                        grad_clip=1.0)
    params = jax.tree.map(lambda p: p + 1.0, vit_params)  # every leaf non-zero, so decay would move it
    state = optimizer.init(params)
    zero = jax.tree.map(jnp.zeros_like, params)
    moved = params
    for _ in range(2):  # the warm-up starts at a learning rate of 0
        updates, state = optimizer.update(zero, state, moved)
        moved = jax.tree.map(lambda p, u: p + u, moved, updates)
    changed = jax.tree.map(lambda a, b: bool(np.any(np.asarray(a) != np.asarray(b))), params, moved)
    assert paths_where(changed) == paths_where(optim.decay_mask(vit_params))


def test_rules_that_train_nothing_are_refused(vit_params):
    with pytest.raises(UserError, match="nothing would train"):
        optim.make_optimizer(vit_params, learning_rate=0.1, warmup_steps=1, steps=10, weight_decay=0.0,
                                grad_clip=1.0, trainable=[r"unet/.*"])


def test_label_params_first_matching_rule_wins(vit_params):
    labels = optim.label_params(vit_params, [(r"head/.*", "head"), (r".*/kernel", "kernel")], "other")
    flat = dict(zip(paths_where(labels, lambda _: True), jax.tree.leaves(labels)))
    assert flat["head/kernel"] == flat["head/bias"] == "head"
    assert flat["embedding/kernel"] == "kernel" and flat["cls"] == "other"


def test_read_log_drops_a_torn_last_line_and_names_a_corrupt_one(tmp_path):
    log = tmp_path / "log.jsonl"
    good = [{"kind": "train", "step": 1, "loss": 1.0}, {"kind": "val", "step": 2, "mae_heading_deg": 3.0}]
    log.write_text("".join(json.dumps(r) + "\n" for r in good) + '{"kind": "train", "st')  # killed mid-write
    assert run_log.read_log(log) == good
    assert run_log.last_validation(tmp_path)["step"] == 2
    run_log.truncate_log(log, 1)  # resuming from step 1 also repairs the torn line
    assert run_log.read_log(log) == good[:1] and log.read_text().endswith("\n")
    log.write_text('{"kind": "train", "step": 1}\nnot json\n{"kind": "train", "step": 2}\n')
    with pytest.raises(UserError, match=r"log.jsonl, line 2: not JSON"):
        run_log.read_log(log)


def test_checkpoints_without_a_config_record_are_not_resumed(tmp_path):
    training.check_same_run(CoarseConfig(), tmp_path, None, ())  # nothing to resume: fine
    with pytest.raises(UserError, match="no config.json"):
        training.check_same_run(CoarseConfig(), tmp_path, 3, ())


def test_frozen_parameters_get_no_gradient_and_cost_no_gradient_product():
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    params = {"a": {"kernel": jnp.asarray(rng.normal(size=(4, 8)), jnp.float32)},
              "b": {"kernel": jnp.asarray(rng.normal(size=(8, 2)), jnp.float32)}}
    x = jnp.asarray(rng.normal(size=(3, 4)), jnp.float32)

    def loss(p):
        return jnp.sum(jnp.tanh(x @ p["a"]["kernel"]) @ p["b"]["kernel"])

    def frozen_loss(p):
        return loss(optim.stop_frozen_gradients(p, (r"b/.*",)))

    full, partial = jax.grad(loss)(params), jax.grad(frozen_loss)(params)
    assert float(jnp.abs(partial["a"]["kernel"]).max()) == 0.0
    np.testing.assert_allclose(partial["b"]["kernel"], full["b"]["kernel"], rtol=1e-6)

    def products(fn):
        return str(jax.make_jaxpr(jax.grad(fn))(params)).count("dot_general")

    # 2 forward products; the full gradient adds dy·b^T, and a's x^T·dh, and b's h^T·dy; frozen a needs neither
    # of the first two (nothing before a trains)
    assert (products(loss), products(frozen_loss)) == (5, 3)
    assert optim.stop_frozen_gradients(params, None) is params
