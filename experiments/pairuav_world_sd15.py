"""Stage II on the real PairUAV data as the paper trains it, for a GPU: Stable Diffusion 1.5's UNet (frozen), a
ControlNet started from its encoder, LoRA (rank 8) on the ControlNet's and the UNet's up blocks' linear layers;
the pose encoder, the hint block, the zero convs and the adapters train (`refine.model.TRAINABLE["finetune"]`).
256 px views, 32×32×4 latents of SD's own VAE (`pairuav_vae_sd15.py`), AdamW 5e-4, 8k warm-up, batch 128, as
the official code. The pose tokens are 768 wide, SD's cross-attention width, so every SD tensor fits.

The weights are not downloaded by anything here; the README's "Starting from Stable Diffusion 1.5" says which
files to put where (`pretrained.unet`, and `pretrained.controlnet` for a published ControlNet of SD-1.5's sizes).
Not yet run by us: as written (float32, batch 128 in one step) it does not fit one GPU's memory, which waits
for the scale-out issue's mixed precision, remat and gradient accumulation."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.unet import UNetConfig
from dreamnav_jax.refine.model import WorldConfig
from dreamnav_jax.refine.train import PretrainedWeights, WorldTrainConfig

WEIGHTS = "/weights/stable-diffusion-v1-5"


def get_config(data_root: str = "/data/pairUAV") -> WorldTrainConfig:
    vae = load_experiment(Path(__file__).with_name("pairuav_vae_sd15.py"), data_root=data_root)
    return WorldTrainConfig(
        name="pairuav_world_sd15",
        data_root=data_root,
        vae=vae,
        vae_workdir=f"runs/{vae.name}",
        world=WorldConfig(unet=UNetConfig(), controlnet=ControlNetConfig(), pose=PoseEncoderConfig(),
                          lora=LoRAConfig(rank=8, alpha=8.0), phase="finetune"),
        pretrained=PretrainedWeights(unet=f"{WEIGHTS}/unet/diffusion_pytorch_model.safetensors", controlnet=None),
        val_buildings=70,
        batch_size=128,
        steps=20_000,
        learning_rate=5e-4,
        warmup_steps=8_000,
        eval_every=2_000,
        checkpoint_every=2_000,
        val_pairs=4_096,
    )
