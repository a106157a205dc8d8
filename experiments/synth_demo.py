"""Stage I on the demo's synthetic data, sized for a CPU run of about 12 minutes (`make train-coarse`)."""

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
                            vit=ViTConfig(variant="mu", patch_px=16),
                            # SuperGlue's confidences reject outliers, SIFT's ratio test does not: verify, and keep
                            # the raw matches of the pairs no homography explains (validation SR polar 19.1 %
                            # against 17.0 % unverified, MAE_H 28.1 against 30.3 deg)
                            cues=CueConfig(sigma_px=6.0, verify="homography", verify_fallback="keep"),
                            # without it the model reads range off the source's look, which unseen campuses change
                            colour_jitter=0.3, grey_prob=0.2, channel_shuffle=True),
        features=FeatureConfig(max_keypoints=512),
        val_buildings=2,
        batch_size=32,
        # every validation curve was still falling at 800 steps
        steps=1600,
        learning_rate=1e-3,
        warmup_steps=160,
        eval_every=200,
        checkpoint_every=200,
        val_pairs=1024,
    )
