"""dreamnav-jax: DreamNav (coarse-to-fine visual servoing for last-meter UAV navigation) in JAX.

Modules:
  geometry      the PairUAV capture protocol: orbit steps, labels, camera poses, actions
  data.pairuav  the PairUAV on-disk format: reader, writer, cached pair index, splits
  metrics       MAE_H, MAE_R, AVG, SR (polar and 3-D), challenge relative errors
  predictions   the predictions file every evaluator writes and `submit` reads
  submit        result.txt / submission zip writing and validation
  cli           the `dreamnav` command
"""

__version__ = "0.1.0"
