"""Parameter names of Stable Diffusion checkpoints: diffusers' layout → the original single-file (LDM,
CompVis / lllyasviel ControlNet) layout, computed from a model's sizes. Pure Python, no JAX, so that
`tools/parity_fixtures.py` checks these names against diffusers' own single-file converter (which must map
them back onto the reference models' keys) without importing the project.

LDM's UNet numbers its blocks flat: `input_blocks.i` (i = 0 is conv_in; level l's j-th ResNet is
1 + l·(layers + 1) + j, its downsampler the last of the level), `middle_block.{0,1,2}`,
`output_blocks.i` (i = l·(layers + 1) + j, up level l counted from the lowest resolution). The VAE's decoder
counts its levels the other way (`decoder.up.0` is the highest resolution) and its attention uses 1×1 convs.
"""

from __future__ import annotations

import re

# the single-file checkpoints' prefixes (SD's own file holds the UNet and VAE together)
LDM_PREFIXES = {"unet": "model.diffusion_model.", "controlnet": "control_model.", "vae": "first_stage_model."}


def _resnet_ldm(rest: str, vae: bool) -> str:
    """A ResNet block's parameter (after its block's name) in LDM's names."""
    if vae:
        return rest.replace("conv_shortcut", "nin_shortcut")
    table = {"norm1": "in_layers.0", "conv1": "in_layers.2", "time_emb_proj": "emb_layers.1",
             "norm2": "out_layers.0", "conv2": "out_layers.3", "conv_shortcut": "skip_connection"}
    head, _, tail = rest.partition(".")
    return f"{table[head]}.{tail}"


def unet_key_to_ldm(key: str, layers: int, attention: tuple) -> str:
    """A diffusers UNet / ControlNet key → its LDM name (without the model's prefix)."""
    fixed = {"time_embedding.linear_1": "time_embed.0", "time_embedding.linear_2": "time_embed.2",
             "conv_in": "input_blocks.0.0", "conv_norm_out": "out.0", "conv_out": "out.2",
             "controlnet_mid_block": "middle_block_out.0",
             "controlnet_cond_embedding.conv_in": "input_hint_block.0",
             "controlnet_cond_embedding.conv_out": "input_hint_block.14"}
    module, _, param = key.rpartition(".")
    if module in fixed:
        return f"{fixed[module]}.{param}"
    if m := re.fullmatch(r"controlnet_cond_embedding\.blocks\.(\d+)", module):
        return f"input_hint_block.{2 * int(m[1]) + 2}.{param}"
    if m := re.fullmatch(r"controlnet_down_blocks\.(\d+)", module):
        return f"zero_convs.{m[1]}.0.{param}"
    if m := re.fullmatch(r"down_blocks\.(\d+)\.(resnets|attentions)\.(\d+)\.(.+)", key):
        i = 1 + int(m[1]) * (layers + 1) + int(m[3])
        rest = _resnet_ldm(m[4], False) if m[2] == "resnets" else m[4]
        return f"input_blocks.{i}.{0 if m[2] == 'resnets' else 1}.{rest}"
    if m := re.fullmatch(r"down_blocks\.(\d+)\.downsamplers\.0\.conv\.(.+)", key):
        return f"input_blocks.{1 + int(m[1]) * (layers + 1) + layers}.0.op.{m[2]}"
    if m := re.fullmatch(r"mid_block\.resnets\.(\d)\.(.+)", key):
        return f"middle_block.{2 * int(m[1])}.{_resnet_ldm(m[2], False)}"
    if m := re.fullmatch(r"mid_block\.attentions\.0\.(.+)", key):
        return f"middle_block.1.{m[1]}"
    if m := re.fullmatch(r"up_blocks\.(\d+)\.(resnets|attentions)\.(\d+)\.(.+)", key):
        i = int(m[1]) * (layers + 1) + int(m[3])
        rest = _resnet_ldm(m[4], False) if m[2] == "resnets" else m[4]
        return f"output_blocks.{i}.{0 if m[2] == 'resnets' else 1}.{rest}"
    if m := re.fullmatch(r"up_blocks\.(\d+)\.upsamplers\.0\.conv\.(.+)", key):
        level = int(m[1])
        has_attention = attention[len(attention) - 1 - level]
        return f"output_blocks.{level * (layers + 1) + layers}.{2 if has_attention else 1}.conv.{m[2]}"
    raise KeyError(f"no LDM name for {key}")


def vae_key_to_ldm(key: str, levels: int) -> str:
    """A diffusers AutoencoderKL key → its LDM name (without `first_stage_model.`)."""
    if key.startswith(("quant_conv", "post_quant_conv")):
        return key
    part, _, key = key.partition(".")
    attn = {"group_norm": "norm", "to_q": "q", "to_k": "k", "to_v": "v", "to_out.0": "proj_out"}
    if m := re.fullmatch(r"(down|up)_blocks\.(\d+)\.resnets\.(\d+)\.(.+)", key):
        level = int(m[2]) if m[1] == "down" else levels - 1 - int(m[2])
        return f"{part}.{m[1]}.{level}.block.{m[3]}.{_resnet_ldm(m[4], True)}"
    if m := re.fullmatch(r"down_blocks\.(\d+)\.downsamplers\.0\.conv\.(.+)", key):
        return f"{part}.down.{m[1]}.downsample.conv.{m[2]}"
    if m := re.fullmatch(r"up_blocks\.(\d+)\.upsamplers\.0\.conv\.(.+)", key):
        return f"{part}.up.{levels - 1 - int(m[1])}.upsample.conv.{m[2]}"
    if m := re.fullmatch(r"mid_block\.resnets\.(\d)\.(.+)", key):
        return f"{part}.mid.block_{int(m[1]) + 1}.{_resnet_ldm(m[2], True)}"
    if m := re.fullmatch(r"mid_block\.attentions\.0\.(.+)\.(weight|bias)", key):
        return f"{part}.mid.attn_1.{attn[m[1]]}.{m[2]}"
    fixed = {"conv_norm_out": "norm_out"}
    module, _, param = key.rpartition(".")
    return f"{part}.{fixed.get(module, module)}.{param}"
