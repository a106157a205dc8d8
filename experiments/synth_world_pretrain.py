"""Stage II's world model, phase (i): UNet + ControlNet + pose encoder trained whole on the demo's synthetic
pairs, standing in for the pretrained generative prior (`make train-world`). 16×16×4 latents of 64 px views.

Trained from scratch, it uses v-prediction on a zero-terminal-SNR schedule (trailing DDIM), not SD-1.5's
ε-prediction, and no min-SNR weighting: in x₀ terms v's loss weighs the high-noise steps, where the layout and
the conditions are decided, by about 1 where ε's (and min-SNR's, on either target) weigh them by SNR ≈ 0.
Measured on the demo data (1,500 steps, 32 test pairs, the conditioning gains in ε space): another pair's hint
and pose raise the loss ×1.023 and ×1.015, against ×1.006 and ×1.003 with min-SNR-5 and ×1.004 and ×1.003
for ε; PSNR at the true action 15.0 dB against 14.9 and 14.4. `pairuav_world_sd15.py` keeps SD-1.5's
ε-prediction, which its pretrained weights were trained for."""

from pathlib import Path

from dreamnav_jax.config import load_experiment
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.lora import LoRAConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.unet import UNetConfig
from dreamnav_jax.refine.diffusion import DiffusionConfig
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
            diffusion=DiffusionConfig(prediction_type="v_prediction", zero_terminal_snr=True,
                                      timestep_spacing="trailing"),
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
