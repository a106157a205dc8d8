"""Stage I on the real PairUAV data, on a GPU: ViT-S/16 at 224 px on the dual-cue tensor.

    dreamnav train-coarse --config experiments/pairuav_vit_s.py --data /data/pairUAV

Holds out the last 70 training buildings (common practice). To start from AugReg ViT-S/16 weights, point
`init_from` at a local `.npz` (nothing is downloaded), e.g. the ImageNet-21k one published by
google-research/vision_transformer, `S_16-i21k-300ep-lr_0.001-aug_light1-wd_0.03-do_0.0-sd_0.0.npz` (or a big_vision
file): its RGB patch embedding is widened to the 5 dual-cue channels, the displacement channels starting at zero.
GELU is tanh-approximated, as in the code that trained those weights.
"""

from dreamnav_jax.coarse.cues import CueConfig
from dreamnav_jax.coarse.model import CoarseConfig
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.data.features import FeatureConfig
from dreamnav_jax.models.vit import ViTConfig


def get_config(data_root: str = "/data/pairUAV") -> TrainConfig:
    return TrainConfig(
        name="pairuav_vit_s",
        data_root=data_root,
        coarse=CoarseConfig(inputs="dual_cue", backbone="vit", angle_loss="trig", image_px=224,
                            vit=ViTConfig(variant="S", patch_px=16, approximate_gelu=True),
                            # as in synth_demo.py, where it helped on validation; not yet run on the real data
                            cues=CueConfig(sigma_px=8.0, verify="homography", verify_fallback="keep")),
        features=FeatureConfig(max_keypoints=1024),
        val_buildings=70,
        batch_size=128,
        steps=60_000,
        learning_rate=3e-4,
        warmup_steps=2_000,
        weight_decay=0.05,
        eval_every=2_000,
        checkpoint_every=2_000,
        val_pairs=16_384,
        init_from=None,  # e.g. "/weights/S_16-i21k-300ep-lr_0.001-aug_light1-wd_0.03-do_0.0-sd_0.0.npz"
    )
