"""Pretrained-weight import against the PyTorch reference (`models.convert`, `tools/parity_fixtures.py`).

The fixtures are tiny random diffusers models (SD-1.5's topology at widths (8, 16, 16, 32)), their outputs on
fixed inputs, and SD-1.5's full parameter manifest; they were written by `tools/parity_fixtures.py` with torch
and diffusers, which this project does not need. Every comparison is float32 at ≤ 1e-4.
"""

import gzip
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from safetensors.numpy import save_file

from dreamnav_jax.errors import UserError
from dreamnav_jax.models import convert
from dreamnav_jax.models.controlnet import ControlNet, ControlNetConfig
from dreamnav_jax.models.unet import UNet, UNetConfig
from dreamnav_jax.models.vae import VAE, VAEConfig
from dreamnav_jax.refine import diffusion

FIXTURES = Path(__file__).parent / "fixtures" / "parity"
TOLERANCE = 1e-4
RECORD = json.loads((FIXTURES / "tiny_configs.json").read_text())["models"]


def unet_config(reference: dict) -> UNetConfig:
    """diffusers' UNet2DConditionModel / ControlNetModel config → ours."""
    return UNetConfig(block_out_channels=tuple(reference["block_out_channels"]),
                      attention=tuple(t.startswith("CrossAttn") for t in reference["down_block_types"]),
                      layers_per_block=reference["layers_per_block"], num_heads=reference["attention_head_dim"],
                      cross_attention_dim=reference["cross_attention_dim"],
                      norm_num_groups=reference["norm_num_groups"])


def vae_config(reference: dict) -> VAEConfig:
    return VAEConfig(block_out_channels=tuple(reference["block_out_channels"]),
                     layers_per_block=reference["layers_per_block"], norm_num_groups=reference["norm_num_groups"],
                     latent_channels=reference["latent_channels"])


def controlnet_config(reference: dict) -> ControlNetConfig:
    return ControlNetConfig(hint_block_channels=tuple(reference["conditioning_embedding_out_channels"]))


def params_of(module) -> dict:
    return {"/".join(map(str, k)): np.asarray(v.get_value()) for k, v in nnx.to_flat_state(nnx.state(module, nnx.Param))}


@pytest.fixture(scope="module")
def outputs():
    return dict(np.load(FIXTURES / "tiny_outputs.npz"))


def abstract(build):
    """A module with no values yet (`convert.abstract_module` of `build(rngs)`): the reference files fill every
    parameter."""
    return convert.abstract_module(build)


def initialised(shapes, seed: int = 0):
    """An abstract module (`abstract`) given random values drawn by numpy (JAX's eager initialisation compiles each
    shape anew: 18 s for the tiny UNet); `shapes` stays abstract."""
    graphdef, state = nnx.split(shapes)
    rng = np.random.default_rng(seed)
    return nnx.merge(graphdef, jax.tree.map(lambda s: jnp.asarray(0.1 * rng.standard_normal(s.shape), s.dtype), state))


def compiled(module, method: str = "__call__", **static):
    """module.method as a jitted function of its inputs (the parameters passed in, not baked in)."""
    graphdef, params = nnx.split(module)
    run = jax.jit(lambda p, *args: getattr(nnx.merge(graphdef, p), method)(*args, **static))
    return lambda *args: run(params, *args)


@pytest.fixture(scope="module")
def models():
    """Our tiny VAE, UNet and ControlNet with the reference weights (diffusers layout), and their reports."""
    uc = unet_config(RECORD["unet"]["config"])
    vae = abstract(lambda rngs: VAE(vae_config(RECORD["vae"]["config"]), rngs))
    unet = abstract(lambda rngs: UNet(uc, rngs))
    controlnet = abstract(lambda rngs: ControlNet(uc, controlnet_config(RECORD["controlnet"]["config"]), rngs))
    reports = {kind: convert.load_weights(model, FIXTURES / f"tiny_{kind}.safetensors", kind=kind)
               for kind, model in (("vae", vae), ("unet", unet), ("controlnet", controlnet))}
    return {"vae": vae, "unet": unet, "controlnet": controlnet, "reports": reports}


def max_error(ours, theirs) -> float:
    assert np.shape(ours) == np.shape(theirs)
    return float(np.max(np.abs(np.asarray(ours, np.float64) - theirs)))


def test_every_tensor_of_the_reference_files_is_loaded(models):
    for kind, report in models["reports"].items():
        assert report["layout"] == "diffusers" and report["prefix"] == ""
        assert report["loaded"] == len(convert.read_safetensors(FIXTURES / f"tiny_{kind}.safetensors"))
        assert not report["kept"] and not report["missing"] and not report["unexpected"]
    # the tiny UNet has SD-1.5's topology: as many tensors as SD-1.5's UNet
    assert models["reports"]["unet"]["loaded"] == 686 and models["reports"]["controlnet"]["loaded"] == 340


def test_vae_matches_autoencoder_kl(models, outputs):
    mean, logvar = compiled(models["vae"], "encode")(jnp.asarray(outputs["vae_images"]))
    assert max_error(mean, outputs["vae_mean"]) <= TOLERANCE
    assert max_error(logvar, outputs["vae_logvar"]) <= TOLERANCE
    decoded = compiled(models["vae"], "decode")(jnp.asarray(outputs["vae_z"]))
    assert max_error(decoded, outputs["vae_decoded"]) <= TOLERANCE


def test_controlnet_residuals_and_unet_match_diffusers(models, outputs):
    latents, t, context, hint = (jnp.asarray(outputs[k]) for k in ("latents", "timesteps", "context", "hint"))
    down, mid = compiled(models["controlnet"], conditioning_scale=0.7)(latents, t, context, hint)
    assert len(down) == 12  # SD-1.5's 12 + 1 residuals
    for k, residual in enumerate(down):
        assert max_error(residual, outputs[f"controlnet_down_{k}"]) <= TOLERANCE, k
    assert max_error(mid, outputs["controlnet_mid"]) <= TOLERANCE
    assert np.abs(outputs["controlnet_mid"]).max() > 0.1  # the fixture's zero convs are not zero
    unet = compiled(models["unet"])
    assert max_error(unet(latents, t, context), outputs["unet_plain"]) <= TOLERANCE
    controlled = unet(latents, t, context, down, mid)
    assert max_error(controlled, outputs["unet_controlled"]) <= TOLERANCE
    assert max_error(outputs["unet_controlled"], outputs["unet_plain"]) > 0.1  # the residuals matter


def test_ddim_matches_the_reference_scheduler(models, outputs):
    schedule = diffusion.make_schedule(diffusion.DiffusionConfig())
    assert max_error(schedule.alphas_cumprod, outputs["sd15_alphas_cumprod"]) <= 1e-6
    np.testing.assert_array_equal(diffusion.ddim_timesteps(50), outputs["sd15_timesteps_50"])
    context, hint = jnp.asarray(outputs["context"]), jnp.asarray(outputs["hint"])

    (unet_graph, unet_params), (control_graph, control_params) = nnx.split(models["unet"]), nnx.split(models["controlnet"])

    @jax.jit
    def step(x, t, t_prev, eta, noise):
        ts = jnp.full((x.shape[0],), t)
        down, mid = nnx.merge(control_graph, control_params)(x, ts, context, hint)
        eps = nnx.merge(unet_graph, unet_params)(x, ts, context, down, mid)
        return diffusion.ddim_step(schedule, x, eps, t, t_prev, eta, noise)[0]

    for eta, tag in ((0.0, "ddim_eta0"), (1.0, "ddim_eta1")):
        timesteps = outputs[f"{tag}_timesteps"]
        np.testing.assert_array_equal(diffusion.ddim_timesteps(len(timesteps)), timesteps)
        x, ratio = jnp.asarray(outputs["ddim_x_T"]), 1000 // len(timesteps)
        for i, t in enumerate(timesteps):
            x = step(x, int(t), int(t) - ratio, eta, jnp.asarray(outputs[f"{tag}_noise"][i]))
            assert max_error(x, outputs[f"{tag}_x_{i}"]) <= TOLERANCE, (tag, i)


def ldm_file(tmp_path, kinds, extra=None) -> Path:
    """The fixtures' tensors under their original single-file (LDM) names, as SD's own file holds them."""
    tensors = dict(extra or {})
    for kind in kinds:
        record = RECORD[kind]
        diffusers = convert.read_safetensors(FIXTURES / f"tiny_{kind}.safetensors")
        for key, name in record["ldm_names"].items():
            value = np.array(diffusers[key])
            if kind == "vae" and ".attn_1." in name and name.endswith("weight") and value.ndim == 2:
                value = value[:, :, None, None]  # LDM's VAE attention is 1×1 convs
            tensors[record["ldm_prefix"] + name] = value
    path = tmp_path / "single_file.safetensors"
    save_file(tensors, str(path))
    return path


def test_the_original_single_file_layout_loads_the_same_weights(models, tmp_path):
    # SD's own file: the UNet and the VAE together, with a text encoder and schedule buffers beside them
    extra = {"cond_stage_model.transformer.text_model.embeddings.position_ids": np.zeros((1, 77), np.int64),
             "alphas_cumprod": np.ones(1000, np.float32)}
    single = ldm_file(tmp_path, ("unet", "vae"), extra)
    uc = unet_config(RECORD["unet"]["config"])
    for kind, fresh in (("unet", abstract(lambda rngs: UNet(uc, rngs))),
                        ("vae", abstract(lambda rngs: VAE(vae_config(RECORD["vae"]["config"]), rngs)))):
        report = convert.load_weights(fresh, single, kind=kind)
        assert report["layout"] == "ldm" and report["prefix"] == convert.LDM_PREFIXES[kind]
        theirs, ours = params_of(models[kind]), params_of(fresh)
        assert ours.keys() == theirs.keys()
        for name in ours:
            np.testing.assert_array_equal(ours[name], theirs[name], err_msg=name)
    controlnet_file = ldm_file(tmp_path, ("controlnet",))
    fresh = abstract(lambda rngs: ControlNet(uc, controlnet_config(RECORD["controlnet"]["config"]), rngs))
    assert convert.load_weights(fresh, controlnet_file, kind="controlnet")["prefix"] == "control_model."
    theirs = params_of(models["controlnet"])
    assert all(np.array_equal(v, theirs[k]) for k, v in params_of(fresh).items())


def test_old_vae_attention_names_and_bfloat16_load(models, tmp_path, outputs):
    tensors = {k: np.array(v) for k, v in convert.read_safetensors(FIXTURES / "tiny_vae.safetensors").items()}
    old = {"to_q": "query", "to_k": "key", "to_v": "value", "to_out.0": "proj_attn"}
    renamed = {}
    for key, value in tensors.items():
        for new, before in old.items():
            key = key.replace(f"attentions.0.{new}.", f"attentions.0.{before}.")
        renamed[key] = value
    assert any(".query." in k for k in renamed)
    path = tmp_path / "old.safetensors"
    save_file(renamed, str(path))
    vae = abstract(lambda rngs: VAE(vae_config(RECORD["vae"]["config"]), rngs))
    convert.load_weights(vae, path, kind="vae")
    theirs = params_of(models["vae"])
    assert all(np.array_equal(v, theirs[k]) for k, v in params_of(vae).items())
    # bfloat16 files (safetensors' BF16) read into float32 parameters
    raw = convert.read_safetensors(FIXTURES / "tiny_vae.safetensors")
    key = "decoder.conv_out.weight"
    header = json.dumps({key: {"dtype": "BF16", "shape": list(raw[key].shape),
                               "data_offsets": [0, 2 * raw[key].size]}}).encode()
    bf16 = np.asarray(raw[key], np.float32).astype(jnp.bfloat16)
    path = tmp_path / "bf16.safetensors"
    path.write_bytes(len(header).to_bytes(8, "little") + header + bf16.tobytes())
    np.testing.assert_array_equal(convert.read_safetensors(path)[key].astype(np.float32), bf16.astype(np.float32))


def test_a_model_of_other_sizes_is_refused_unless_the_difference_is_named(tmp_path):
    reference = dict(RECORD["unet"]["config"], cross_attention_dim=16)  # pose tokens narrower than the file's 32
    shapes = abstract(lambda rngs: UNet(unet_config(reference), rngs))
    unet = initialised(shapes)
    before = params_of(unet)
    with pytest.raises(UserError, match=r"tiny_unet.safetensors: does not fit this unet .* mismatched .*attn2/to_k"):
        convert.load_weights(unet, FIXTURES / "tiny_unet.safetensors", kind="unet")
    assert all(np.array_equal(v, before[k]) for k, v in params_of(unet).items())  # all or nothing
    report = convert.load_weights(unet, FIXTURES / "tiny_unet.safetensors", kind="unet",
                                  allow=[r".*attn2/to_[kv]/kernel"])
    assert len(report["kept"]) == 2 * 16 and report["loaded"] == 686 - 32  # 6 + 1 + 9 transformers: keys, values
    after = params_of(unet)
    assert np.array_equal(after["mid_block/attentions_0/transformer_blocks_0/attn2/to_k/kernel"],
                          before["mid_block/attentions_0/transformer_blocks_0/attn2/to_k/kernel"])
    assert not np.array_equal(after["conv_in/kernel"], before["conv_in/kernel"])
    # a VAE file is not a UNet; a UNet with a level less misses and leaves tensors
    with pytest.raises(UserError, match="no unet in diffusers' or the original layout"):
        convert.load_weights(unet, FIXTURES / "tiny_vae.safetensors", kind="unet")
    shallow = dict(RECORD["unet"]["config"], block_out_channels=[8, 16, 32],
                   down_block_types=["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"])
    with pytest.raises(UserError, match=r"2 missing .* 192 unexpected .* 136 mismatched"):
        convert.load_weights(abstract(lambda rngs: UNet(unet_config(shallow), rngs)), FIXTURES / "tiny_unet.safetensors",
                             kind="unet")
    with pytest.raises(UserError, match="32 parameters to keep at their initial values have none, the module being abstract"):
        convert.load_weights(shapes, FIXTURES / "tiny_unet.safetensors", kind="unet", allow=[r".*attn2/to_[kv]/kernel"])


@pytest.mark.parametrize("fault", ["pickle_suffix", "zip_bytes", "truncated", "garbage", "missing"])
def test_pickles_and_damaged_files_are_refused_in_words(tmp_path, fault):
    source = (FIXTURES / "tiny_vae.safetensors").read_bytes()
    path = tmp_path / ("weights.ckpt" if fault == "pickle_suffix" else "weights.safetensors")
    data = {"pickle_suffix": b"\x80\x02}q\x00.", "zip_bytes": b"PK\x03\x04" + bytes(100),
            "truncated": source[:len(source) * 6 // 10], "garbage": b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all!"}
    if fault != "missing":
        path.write_bytes(data[fault])
    expected = {"pickle_suffix": r"pickled PyTorch checkpoint; .*safetensors.*weights_only=True",
                "zip_bytes": "pickled PyTorch checkpoint", "truncated": "truncated or damaged",
                "garbage": "not a safetensors file", "missing": "no such weights file"}[fault]
    with pytest.raises(UserError, match=expected):
        convert.read_safetensors(path)


def test_sd15_manifest_maps_onto_our_models_at_sd15_sizes():
    """Every tensor of SD-1.5's UNet, VAE and ControlNet (names and shapes from the reference models at the
    published configs) is a parameter of ours of the same shape, in both layouts, and nothing of ours is left."""
    with gzip.open(FIXTURES / "sd15_manifest.json.gz", "rt") as f:
        manifest = json.load(f)
    builders = {"unet": lambda rngs: UNet(UNetConfig(), rngs), "vae": lambda rngs: VAE(VAEConfig(), rngs),
                "controlnet": lambda rngs: ControlNet(UNetConfig(), ControlNetConfig(), rngs)}
    configs = {"unet": UNetConfig(), "controlnet": UNetConfig(), "vae": VAEConfig()}
    for kind, build in builders.items():
        reference = unet_config(manifest[kind]["config"]) if kind != "vae" else vae_config(manifest[kind]["config"])
        assert reference == configs[kind]  # our defaults are SD-1.5's published configs
        flat = nnx.to_flat_state(nnx.state(abstract(build), nnx.Param))
        shapes = {"/".join(map(str, k)): tuple(v.get_value().shape) for k, v in flat}
        entries = manifest[kind]["parameters"]
        assert len(entries) == len(shapes) == {"unet": 686, "vae": 248, "controlnet": 340}[kind]
        paths = {}
        for layout, column in (("diffusers", 0), ("ldm", 1)):
            prefix = "" if layout == "diffusers" else convert.LDM_PREFIXES[kind]
            paths[layout] = {source: path for path, source in convert.plan(flat, kind, layout, prefix, configs[kind])}
            assert set(paths[layout]) == {e[column] for e in entries}, (kind, layout)
        for name, ldm_name, torch_shape in entries:
            path = paths["diffusers"][name]
            assert paths["ldm"][ldm_name] == path
            converted = convert.to_ours(np.broadcast_to(np.float32(0), torch_shape), shapes[path]).shape
            assert converted == shapes[path], (name, torch_shape, shapes[path])


def test_weights_with_non_finite_values_are_refused_by_name_and_nothing_is_loaded():
    tensors = convert.read_safetensors(FIXTURES / "tiny_vae.safetensors")
    name = sorted(tensors)[3]
    tensors[name] = np.where(np.arange(tensors[name].size).reshape(tensors[name].shape) == 0, np.nan,
                             tensors[name]).astype(tensors[name].dtype)
    vae = initialised(abstract(lambda rngs: VAE(vae_config(RECORD["vae"]["config"]), rngs)))
    before = params_of(vae)
    with pytest.raises(UserError, match=rf"tensor {name} holds 1 non-finite value\(s\)"):
        convert.load_weights(vae, tensors, kind="vae")
    assert all(np.array_equal(v, before[k]) for k, v in params_of(vae).items())


@pytest.mark.parametrize("entry", [
    {"dtype": "F32", "shape": [2], "data_offsets": [-8, 0]},
    {"dtype": "F32", "shape": [2], "data_offsets": ["0", "8"]},
    {"dtype": "F32", "shape": ["2"], "data_offsets": [0, 8]},
    {"dtype": "F32", "shape": [2 ** 40, 2 ** 40, 2 ** 40], "data_offsets": [0, 8]},
    {"dtype": "F32", "shape": [-2, -1], "data_offsets": [0, 8]},
], ids=["negative_offset", "textual_offsets", "textual_shape", "overflowing_shape", "negative_shape"])
def test_a_safetensors_header_of_bad_values_is_refused_in_words(tmp_path, entry):
    header = json.dumps({"w": entry}).encode()
    path = tmp_path / "weights.safetensors"
    path.write_bytes(len(header).to_bytes(8, "little") + header + bytes(8))
    with pytest.raises(UserError, match=r"weights.safetensors: tensor 'w' (has a shape|needs bytes)"):
        convert.read_safetensors(path)
