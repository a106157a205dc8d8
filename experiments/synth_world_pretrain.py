"""Stage II's world model, phase (i): UNet + ControlNet + pose encoder trained whole on the demo's synthetic
pairs, standing in for the pretrained generative prior (`make train-world`). 16×16×4 latents of 64 px views."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.unet import UNetConfig
from dreamnav_jax.refine.model import WorldConfig
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "runs/demo/data") -> WorldTrainConfig:
    vae = load_experiment(Path(__file__).with_name("synth_vae.py"), data_root=data_root)
    return WorldTrainConfig(
        name="synth_world_pretrain",
        data_root=data_root,
        vae=vae,
        vae_workdir=str(Path(data_root).parent / vae.name),
        world=WorldConfig(
            unet=UNetConfig(in_channels=4, out_channels=4, block_out_channels=(32, 64), attention=(False, True),
                            layers_per_block=1, num_heads=4, cross_attention_dim=64, norm_num_groups=8),
            controlnet=ControlNetConfig(hint_block_channels=(16, 32, 64)),  # two stride-2 steps: the VAE's factor 4
            pose=PoseEncoderConfig(hidden=128, num_tokens=4),
            lora=LoRAConfig(rank=8, alpha=8.0),
            phase="pretrain"),
        val_buildings=2,
        batch_size=16,
        steps=1500,
        learning_rate=1e-3,
        warmup_steps=100,
        eval_every=250,
        checkpoint_every=250,
        val_pairs=256,
    )
