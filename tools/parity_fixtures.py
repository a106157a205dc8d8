"""Writes the weight-import parity fixtures (`tests/fixtures/parity/`) from the PyTorch reference: diffusers'
`AutoencoderKL`, `UNet2DConditionModel`, `ControlNetModel` and `DDIMScheduler`. Not run by `make test`; the
tests only compare against what it wrote. Needs torch, diffusers and safetensors, which the project does not
depend on:

    python3 -m venv /tmp/ref && /tmp/ref/bin/pip install torch==2.13.0 diffusers safetensors
    /tmp/ref/bin/python tools/parity_fixtures.py            # writes tests/fixtures/parity/

What it writes:
- `tiny_{vae,unet,controlnet}.safetensors`: tiny random reference models (SD-1.5's topology at diffusers-test
  widths), every parameter drawn at random (diffusers' zero convs too, so the ControlNet residuals are not
  trivially zero), stored in float16 (the outputs are computed from those same float16 values in float32);
- `tiny_outputs.npz`: their outputs on fixed inputs (the VAE's moments and decode; the ControlNet's 12 + 1
  residuals; the UNet with and without them; four DDIM steps of the reference scheduler with η = 0, two with
  η = 1 on recorded noise; SD-1.5's 50 DDIM timesteps and ᾱ);
- `tiny_configs.json`: the reference configs, and for each model its keys in the original single-file (LDM)
  layout, verified here by diffusers' own single-file converter, which must map them back onto the reference
  model's keys;
- `sd15_manifest.json.gz`: every parameter name and shape of SD-1.5's UNet, VAE and ControlNet (the published
  configs, built on the `meta` device: no weights), with the same LDM names, verified the same way.
"""

from __future__ import annotations

import gzip
import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import torch
from diffusers import AutoencoderKL, ControlNetModel, DDIMScheduler, UNet2DConditionModel
from diffusers.loaders import single_file_utils as sfu
from safetensors.torch import save_file

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "fixtures" / "parity"
# the project's LDM names, loaded from their file alone (pure Python: this venv has no JAX); verify_ldm checks them
_spec = importlib.util.spec_from_file_location("ldm_names", ROOT / "dreamnav_jax" / "models" / "ldm_names.py")
ldm_names = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ldm_names)

TINY_UNET = dict(sample_size=8, in_channels=4, out_channels=4, layers_per_block=2,
                 block_out_channels=(8, 16, 16, 32),
                 down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
                 up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
                 cross_attention_dim=32, attention_head_dim=2, norm_num_groups=8)
TINY_CONTROLNET = dict(in_channels=4, layers_per_block=2, block_out_channels=(8, 16, 16, 32),
                       down_block_types=TINY_UNET["down_block_types"], cross_attention_dim=32,
                       attention_head_dim=2, norm_num_groups=8, conditioning_embedding_out_channels=(8, 8, 16, 16))
TINY_VAE = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=1,
                block_out_channels=(16, 32), down_block_types=("DownEncoderBlock2D",) * 2,
                up_block_types=("UpDecoderBlock2D",) * 2, norm_num_groups=8, sample_size=16)
# SD-1.5's published configs (runwayml/stable-diffusion-v1-5 unet/vae config.json; lllyasviel's ControlNets)
SD15_UNET = dict(sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
                 block_out_channels=(320, 640, 1280, 1280),
                 down_block_types=("CrossAttnDownBlock2D",) * 3 + ("DownBlock2D",),
                 up_block_types=("UpBlock2D",) + ("CrossAttnUpBlock2D",) * 3,
                 cross_attention_dim=768, attention_head_dim=8, norm_num_groups=32)
SD15_CONTROLNET = dict(in_channels=4, layers_per_block=2, block_out_channels=(320, 640, 1280, 1280),
                       down_block_types=SD15_UNET["down_block_types"], cross_attention_dim=768,
                       attention_head_dim=8, norm_num_groups=32,
                       conditioning_embedding_out_channels=(16, 32, 96, 256))
SD15_VAE = dict(in_channels=3, out_channels=3, latent_channels=4, layers_per_block=2,
                block_out_channels=(128, 256, 512, 512), down_block_types=("DownEncoderBlock2D",) * 4,
                up_block_types=("UpDecoderBlock2D",) * 4, norm_num_groups=32, sample_size=512)
SD15_SCHEDULER = dict(num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                      clip_sample=False, set_alpha_to_one=False, steps_offset=1, prediction_type="epsilon",
                      timestep_spacing="leading")


def ldm_state(model, kind: str, config: dict) -> dict:
    """The reference model's parameters under their LDM names and shapes (VAE attention: 1×1 convs)."""
    out = {}
    for key, value in model.state_dict().items():
        if kind == "vae":
            name = ldm_names.vae_key_to_ldm(key, len(config["block_out_channels"]))
            if ".mid.attn_1." in name and name.endswith("weight") and value.ndim == 2:
                value = value[:, :, None, None]
        else:
            attention = tuple(t.startswith("CrossAttn") for t in config["down_block_types"])
            name = ldm_names.unet_key_to_ldm(key, config["layers_per_block"], attention)
        out[name] = value
    return out


PREFIX = ldm_names.LDM_PREFIXES
assert PREFIX["unet"] == sfu.LDM_UNET_KEY and PREFIX["controlnet"] == sfu.LDM_CONTROLNET_KEY


def verify_ldm(model, kind: str, config: dict, ldm: dict) -> None:
    """diffusers' own single-file converter must map the LDM names back onto the model's keys and values."""
    prefixed = {PREFIX[kind] + k: v for k, v in ldm.items()}
    if kind == "unet":
        back = sfu.convert_ldm_unet_checkpoint(prefixed, dict(model.config))
    elif kind == "controlnet":
        back = sfu.convert_controlnet_checkpoint(prefixed, dict(model.config))
    else:
        back = sfu.convert_ldm_vae_checkpoint(prefixed, dict(model.config))
    theirs = model.state_dict()
    if set(back) != set(theirs):
        raise SystemExit(f"{kind}: LDM names do not round-trip: missing {sorted(set(theirs) - set(back))[:5]}, "
                         f"extra {sorted(set(back) - set(theirs))[:5]}")
    for key, value in theirs.items():
        if tuple(back[key].shape) != tuple(value.shape):
            raise SystemExit(f"{kind}: {key} comes back as {tuple(back[key].shape)}, not {tuple(value.shape)}")
        if value.device.type != "meta" and not torch.equal(back[key].reshape(value.shape), value):
            raise SystemExit(f"{kind}: {key} comes back with other values")


def randomise(model, generator: torch.Generator) -> None:
    """Every parameter drawn at random (weights ~ N(0, 1/fan_in), norms' scales 1 + N(0, 0.1²), biases
    N(0, 0.1²)), then rounded to float16, the precision the fixture stores."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.ndim >= 2:
                fan_in = int(np.prod(p.shape[1:]))
                value = torch.randn(p.shape, generator=generator) / fan_in ** 0.5
            elif "norm" in name and name.endswith("weight"):
                value = 1.0 + 0.1 * torch.randn(p.shape, generator=generator)
            else:
                value = 0.1 * torch.randn(p.shape, generator=generator)
            p.copy_(value.half().float())


def to_np(x) -> np.ndarray:
    return x.detach().cpu().numpy().astype(np.float32)


def nhwc(x) -> np.ndarray:
    return np.ascontiguousarray(to_np(x).transpose(0, 2, 3, 1))


def nchw(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def tiny_fixtures() -> None:
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    models = {"vae": AutoencoderKL(**TINY_VAE), "unet": UNet2DConditionModel(**TINY_UNET),
              "controlnet": ControlNetModel(**TINY_CONTROLNET)}
    configs = {"vae": TINY_VAE, "unet": TINY_UNET, "controlnet": TINY_CONTROLNET}
    record = {"torch": torch.__version__, "diffusers": sys.modules["diffusers"].__version__, "models": {}}
    for kind, model in models.items():
        randomise(model, generator)
        model.eval()
        save_file({k: v.half().contiguous() for k, v in model.state_dict().items()}, OUT / f"tiny_{kind}.safetensors")
        ldm = ldm_state(model, kind, configs[kind])
        verify_ldm(model, kind, configs[kind], ldm)
        ldm_names = dict(zip(model.state_dict(), ldm))  # ldm_state keeps the state dict's order
        record["models"][kind] = {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in configs[kind].items()},
                                  "ldm_prefix": PREFIX[kind], "ldm_names": ldm_names}

    rng = np.random.default_rng(0)
    out = {}
    images = rng.uniform(-1, 1, (2, 16, 16, 3)).astype(np.float32)
    z = rng.standard_normal((2, 4, 4, 4)).astype(np.float32)
    latents = rng.standard_normal((2, 8, 8, 4)).astype(np.float32)
    timesteps = np.array([981, 37], np.int64)
    context = rng.standard_normal((2, 4, 32)).astype(np.float32)
    hint = rng.uniform(0, 1, (2, 64, 64, 3)).astype(np.float32)
    out.update(vae_images=images, vae_z=z, latents=latents, timesteps=timesteps, context=context, hint=hint)
    with torch.no_grad():
        vae, unet, controlnet = models["vae"], models["unet"], models["controlnet"]
        posterior = vae.encode(nchw(images)).latent_dist
        out["vae_mean"], out["vae_logvar"] = nhwc(posterior.mean), nhwc(posterior.logvar)
        out["vae_decoded"] = nhwc(vae.decode(nchw(z)).sample)
        t = torch.from_numpy(timesteps)
        down, mid = controlnet(nchw(latents), t, torch.from_numpy(context), controlnet_cond=nchw(hint),
                               conditioning_scale=0.7, return_dict=False)
        for k, residual in enumerate(down):
            out[f"controlnet_down_{k}"] = nhwc(residual)
        out["controlnet_mid"] = nhwc(mid)
        out["unet_plain"] = nhwc(unet(nchw(latents), t, torch.from_numpy(context)).sample)
        out["unet_controlled"] = nhwc(unet(nchw(latents), t, torch.from_numpy(context), down_block_additional_residuals=down,
                                           mid_block_additional_residual=mid).sample)

        scheduler = DDIMScheduler(**SD15_SCHEDULER)
        scheduler.set_timesteps(50)
        out["sd15_timesteps_50"] = scheduler.timesteps.numpy().astype(np.int64)
        out["sd15_alphas_cumprod"] = scheduler.alphas_cumprod.numpy().astype(np.float32)
        z_T = rng.standard_normal((2, 8, 8, 4)).astype(np.float32)
        out["ddim_x_T"] = z_T
        for eta, steps in ((0.0, 4), (1.0, 2)):
            scheduler = DDIMScheduler(**SD15_SCHEDULER)
            scheduler.set_timesteps(steps)
            x = nchw(z_T)
            tag = f"ddim_eta{int(eta)}"
            out[f"{tag}_timesteps"] = scheduler.timesteps.numpy().astype(np.int64)
            noises = rng.standard_normal((steps, 2, 8, 8, 4)).astype(np.float32)
            out[f"{tag}_noise"] = noises
            for i, step_t in enumerate(scheduler.timesteps):
                tt = step_t.repeat(2)
                d, m = controlnet(x, tt, torch.from_numpy(context), controlnet_cond=nchw(hint), return_dict=False)
                eps = unet(x, tt, torch.from_numpy(context), down_block_additional_residuals=d,
                           mid_block_additional_residual=m).sample
                x = scheduler.step(eps, step_t, x, eta=eta, variance_noise=nchw(noises[i])).prev_sample
                out[f"{tag}_x_{i}"] = nhwc(x)
    np.savez_compressed(OUT / "tiny_outputs.npz", **out)
    (OUT / "tiny_configs.json").write_text(json.dumps(record, separators=(",", ":")) + "\n")


def sd15_manifest() -> None:
    manifest = {}
    for kind, cls, config in (("unet", UNet2DConditionModel, SD15_UNET), ("vae", AutoencoderKL, SD15_VAE),
                              ("controlnet", ControlNetModel, SD15_CONTROLNET)):
        with torch.device("meta"):
            model = cls(**config)
        ldm = ldm_state(model, kind, config)
        verify_ldm(model, kind, config, ldm)
        entries = [[key, PREFIX[kind] + name, list(value.shape)]  # ldm_state keeps the state dict's order
                   for (key, value), name in zip(model.state_dict().items(), ldm)]
        manifest[kind] = {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()},
                          "parameters": entries}
        print(f"SD-1.5 {kind}: {len(entries)} tensors, {sum(int(np.prod(e[2])) for e in entries):,} values")
    with open(OUT / "sd15_manifest.json.gz", "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) as f:
        f.write(json.dumps(manifest).encode())  # mtime=0: the same bytes at every run


if __name__ == "__main__":
    OUT.mkdir(parents=True, exist_ok=True)
    tiny_fixtures()
    sd15_manifest()
    total = sum(p.stat().st_size for p in OUT.iterdir())
    for p in sorted(OUT.iterdir()):
        print(f"{p.name}: {p.stat().st_size / 1024:.1f} KiB")
    print(f"total {total / 1024:.1f} KiB in {OUT}")
