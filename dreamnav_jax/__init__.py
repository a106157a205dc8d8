"""dreamnav-jax: DreamNav (coarse-to-fine visual servoing for last-meter UAV navigation) in JAX.

The folders follow the data flow; nothing imports from a folder further down this list:

  errors, fileio  user errors; atomic writes and checked reads
  pairuav/        the benchmark: geometry (the capture protocol), dataset (the on-disk format, index,
                  splits), check (check-data), metrics, predictions, submit
  synth/          the synthetic PairUAV world: scene, render (a JAX ray caster), world (writes the format)
  data/           images (the memmapped cache, pixel ranges), features (SIFT once per image), loader
  models/         Flax NNX networks: vit, resnet
  config, training  experiment files (load, dotted overrides, JSON records); the generic training
                  machinery (parameter rules, checkpoints, resume, log.jsonl, curves)
  coarse/         Stage I: cues, losses, model, train, evaluate, homography (the geometric baseline)
  predictor       the trained method on a user's own image pair (`dreamnav predict`, `dreamnav_jax.predict`)
  demo, cli       the main job and the `dreamnav` command

What users call is importable from here: `from dreamnav_jax import geometry, metrics, predict` (`predict` is the
function `dreamnav_jax.predictor.predict`). These are
imported on first use, so that `dreamnav --help` stays fast.
"""

import importlib

__version__ = "0.1.0"

_PUBLIC = {
    "geometry": "dreamnav_jax.pairuav.geometry",
    "dataset": "dreamnav_jax.pairuav.dataset",
    "metrics": "dreamnav_jax.pairuav.metrics",
    "predictions": "dreamnav_jax.pairuav.predictions",
    "submit": "dreamnav_jax.pairuav.submit",
}


def __getattr__(name: str):
    if name == "predict":  # the function: dreamnav_jax.predict(src, tgt, coarse_run=...)
        return importlib.import_module("dreamnav_jax.predictor").predict
    if name in _PUBLIC:
        return importlib.import_module(_PUBLIC[name])
    raise AttributeError(f"module 'dreamnav_jax' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_PUBLIC) + ["predict"])
