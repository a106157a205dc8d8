"""Models, one module each (big_vision's flat layout): `vit` (Stage I), `resnet` (the RGB ablation).

Every model is a Flax NNX module. Training splits it once into (graphdef, params) and the hot path is a
plain `jax.jit` over the params pytree (`dreamnav_jax.coarse.model`, `dreamnav_jax.refine.model`).
"""
