"""The world model's autoencoder on the demo's synthetic data: 64 px images to 16×16×4 latents (factor 4),
sized for a CPU run of minutes (`make train-vae`; README for timings)."""

from dreamnav_jax.models.vae import VAEConfig
from dreamnav_jax.refine.autoencoder import VAETrainConfig


def get_config(data_root: str = "runs/demo/data") -> VAETrainConfig:
    return VAETrainConfig(
        name="synth_vae",
        data_root=data_root,
        vae=VAEConfig(block_out_channels=(16, 32, 64), layers_per_block=1, norm_num_groups=8, latent_channels=4),
        image_px=64,
        val_buildings=2,
        batch_size=16,
        steps=600,
        learning_rate=2e-3,
        warmup_steps=30,
        eval_every=200,
        checkpoint_every=200,
    )
