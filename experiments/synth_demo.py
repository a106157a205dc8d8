"""Stage I on the demo's synthetic data, sized for a CPU run of minutes (`make train-coarse`; README for timings)."""

from dreamnav_jax.coarse.cues import CueConfig
from dreamnav_jax.coarse.model import CoarseConfig
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.data.features import FeatureConfig
from dreamnav_jax.models.vit import ViTConfig


def get_config(data_root: str = "runs/demo/data") -> TrainConfig:
    return TrainConfig(
        name="synth_demo",
        data_root=data_root,
        coarse=CoarseConfig(inputs="dual_cue", backbone="vit", angle_loss="trig", image_px=128,
                            vit=ViTConfig(variant="mu", patch_px=16),
                            # SuperGlue's confidences reject outliers, SIFT's ratio test does not: verify, and keep
                            # the raw matches of the pairs no homography explains (chosen on validation; README)
                            cues=CueConfig(sigma_px=6.0, verify="homography", verify_fallback="keep"),
                            # without it the model reads range off the source's look, which unseen campuses change
                            colour_jitter=0.3, grey_prob=0.2, channel_shuffle=True),
        features=FeatureConfig(max_keypoints=512),
        val_buildings=2,
        batch_size=32,
        steps=1600,
        learning_rate=1e-3,
        warmup_steps=160,
        eval_every=200,
        checkpoint_every=200,
        val_pairs=1024,
    )
