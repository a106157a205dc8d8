"""Stage II on the real PairUAV data without Stable Diffusion's weights, phase (i): the world model at SD-1.5's sizes
(256 px views, 32×32×4 latents of `pairuav_vae_scratch.py`'s VAE) trained whole from scratch, with the paper's
settings (AdamW 5e-4, 8k warm-up, batch 128); `pairuav_world_scratch_finetune.py` is phase (ii). With SD-1.5's
weights on disk, `pairuav_world_sd15.py` is the paper's recipe instead. Not yet run by us. As written (float32,
no rematerialisation, batch 128 in one step) it does not fit one GPU's memory: it waits for the scale-out issue's
mixed precision, cuDNN attention, remat and gradient accumulation."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.unet import UNetConfig
from dreamnav_jax.refine.model import WorldConfig
from dreamnav_jax.refine.train import WorldTrainConfig


def get_config(data_root: str = "/data/pairUAV") -> WorldTrainConfig:
    vae = load_experiment(Path(__file__).with_name("pairuav_vae_scratch.py"), data_root=data_root)
    return WorldTrainConfig(
        name="pairuav_world_scratch",
        data_root=data_root,
        vae=vae,
        vae_workdir=f"runs/{vae.name}",
        world=WorldConfig(unet=UNetConfig(), controlnet=ControlNetConfig(), pose=PoseEncoderConfig(),
                          lora=LoRAConfig(rank=8, alpha=8.0), phase="pretrain"),
        val_buildings=70,
        batch_size=128,
        steps=100_000,
        learning_rate=5e-4,
        warmup_steps=8_000,
        eval_every=2_000,
        checkpoint_every=2_000,
        val_pairs=4_096,
    )
