"""The learned verifier (`refine.verifier`, past the paper) on the demo's synthetic data: a 4-layer CNN over 64 px
inputs (the world models' size), trained on 600 pairs of the training buildings, each against 15 other labels
(`dreamnav train-verifier`; the demo trains fewer steps, `DemoConfig.verifier_overrides`). The field of view is
fitted on the data root's training split (hfov_deg None), as every warp's is."""

from dreamnav_jax.refine.verifier import VerifierConfig


def get_config(data_root: str = "runs/demo/data") -> VerifierConfig:
    return VerifierConfig(
        name="synth_verifier",
        data_root=data_root,
        image_px=64,
        channels=(32, 64, 64, 64),
        val_buildings=2,
        train_pairs=600,
        val_pairs=48,
        negatives=15,
        near_negatives=8,
        batch_size=8,
        steps=2000,
        learning_rate=1e-3,
        warmup_steps=100,
    )
