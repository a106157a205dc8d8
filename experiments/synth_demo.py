"""Stage I on the demo's synthetic data, sized for a CPU run of a few minutes (`make train-coarse`)."""

from dreamnav_jax.coarse import CoarseConfig
from dreamnav_jax.cues import CueConfig
from dreamnav_jax.features import FeatureConfig
from dreamnav_jax.models.vit import ViTConfig
from dreamnav_jax.train import TrainConfig


def get_config(data_root: str = "runs/demo/data") -> TrainConfig:
    return TrainConfig(
        name="synth_demo",
        data_root=data_root,
        coarse=CoarseConfig(inputs="dual_cue", backbone="vit", angle_loss="trig", image_px=128,
                            vit=ViTConfig(variant="mu", patch_px=16), cues=CueConfig(sigma_px=6.0),
                            # without it the model reads range off the source's look, which unseen campuses change
                            colour_jitter=0.3, grey_prob=0.2, channel_shuffle=True),
        features=FeatureConfig(max_keypoints=512),
        val_buildings=2,
        batch_size=32,
        steps=800,
        learning_rate=1e-3,
        warmup_steps=80,
        eval_every=200,
        checkpoint_every=200,
        val_pairs=1024,
    )
