"""Stage II's autoencoder on the real PairUAV data, on a GPU, at Stable Diffusion 1.5's sizes (256 px views to
32×32×4 latents), trained from scratch: for `pairuav_world_scratch.py`. Not yet run by us; with SD-1.5's weights on
disk, `pairuav_vae_sd15.py` imports SD's own VAE instead."""

from dreamnav_jax.models.vae import VAEConfig
from dreamnav_jax.refine.autoencoder import VAETrainConfig


def get_config(data_root: str = "/data/pairUAV") -> VAETrainConfig:
    return VAETrainConfig(name="pairuav_vae_scratch", data_root=data_root, vae=VAEConfig(), image_px=256,
                          val_buildings=70, batch_size=32, steps=20_000, learning_rate=1e-4, warmup_steps=500,
                          eval_every=2_000, checkpoint_every=2_000, val_images=512)
