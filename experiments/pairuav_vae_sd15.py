"""Stage II's autoencoder on the real PairUAV data: Stable Diffusion 1.5's own VAE, imported as it is (`steps=0`:
`dreamnav train-vae` loads the file, validates it once on held-out images and writes checkpoint 0) at 256 px
(32×32×4 latents), latents scaled by SD's 0.18215. The weights file is not downloaded by anything here: put
`vae/diffusion_pytorch_model.safetensors` of the stable-diffusion-v1-5 repository (or the single file
`v1-5-pruned-emaonly.safetensors`, which holds the VAE too) at `init_from`, or pass `--set init_from=PATH`."""

from dreamnav_jax.models.vae import VAEConfig
from dreamnav_jax.refine.autoencoder import VAETrainConfig

WEIGHTS = "/weights/stable-diffusion-v1-5"


def get_config(data_root: str = "/data/pairUAV") -> VAETrainConfig:
    return VAETrainConfig(name="pairuav_vae_sd15", data_root=data_root, vae=VAEConfig(scaling_factor=0.18215),
                          image_px=256, val_buildings=70, batch_size=32, steps=0, eval_every=1, checkpoint_every=1,
                          val_images=512, init_from=f"{WEIGHTS}/vae/diffusion_pytorch_model.safetensors")
