"""The input pipeline of both stages: pairs → batches of images, features and labels.

A batch is a gather from the memory-mapped image cache (`data.images.image_cache`) and the feature
arrays: no JPEG decoding on the hot path. Batches come from a grain `MapDataset` (shuffled, repeated,
random-access by step, so a resumed run reads exactly the batches it would have) with thread prefetch.
Everything heavier (matching, splatting) happens inside the jitted step.
"""

from __future__ import annotations

import grain
import numpy as np

from dreamnav_jax.batches import padded_chunks
from dreamnav_jax.data.features import Features
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav.dataset import PairIndex


class PairSource:
    """Random access to pair i of an index as a dict of arrays (a grain data source).

    Keys: src_rgb, tgt_rgb (S, S, 3) uint8; with features also kp_src, desc_src, valid_src, kp_tgt,
    desc_tgt, valid_tgt; with latents (one row per image, e.g. a VAE's posterior moments) src_latent, tgt_latent;
    and heading_deg, range_m (NaN when unlabelled), source_frame, row (the index row).
    """

    def __init__(self, index: PairIndex, images: np.ndarray, features: Features | None = None,
                 latents: np.ndarray | None = None):
        self.index, self.images, self.features, self.latents = index, images, features, latents

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict:
        a, b = int(self.index.image_a[i]), int(self.index.image_b[i])
        item = {"src_rgb": np.asarray(self.images[a]), "tgt_rgb": np.asarray(self.images[b]),
                "heading_deg": self.index.heading_deg[i], "range_m": self.index.range_m[i],
                "source_frame": self.index.frame_a[i].astype(np.int32), "row": np.int64(i)}
        if self.features is not None:
            f = self.features
            item.update(kp_src=f.keypoints_px[a], desc_src=f.descriptors[a], valid_src=f.valid[a],
                        kp_tgt=f.keypoints_px[b], desc_tgt=f.descriptors[b], valid_tgt=f.valid[b])
        if self.latents is not None:
            item["src_latent"], item["tgt_latent"] = np.asarray(self.latents[a]), np.asarray(self.latents[b])
        return item


class ImageSource:
    """Random access to single images (rows of an image cache) as {"image": (S, S, 3) uint8, "row": int}:
    what an autoencoder trains on."""

    def __init__(self, images: np.ndarray, rows: np.ndarray):
        self.images, self.rows = images, np.asarray(rows)

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> dict:
        return {"image": np.asarray(self.images[int(self.rows[i])]), "row": np.int64(self.rows[i])}


def train_batches(source, batch_size: int, *, seed: int, start_step: int = 0, prefetch: int = 4,
                  part: tuple[int, int] = (0, 1)):
    """An endless iterator of shuffled batches, epoch after epoch, starting at batch `start_step`.

    Batch k is a pure function of (seed, k), so a run resumed at step k continues with the very batches
    the interrupted run would have read. `part` = (p, n): process p of n loads only its n-th of each batch (rows
    p·b .. (p+1)·b − 1, b = batch_size / n), so n processes together read exactly the one-process batches.
    """
    if len(source) < batch_size:
        raise UserError(f"the training split holds {len(source)} example(s), which cannot fill one batch of "
                        f"{batch_size}: set batch_size to at most {max(len(source), 1)} (--set batch_size=...), or "
                        "train on more data")
    process, processes = part
    if batch_size % processes:
        raise UserError(f"batch_size={batch_size} does not split over {processes} processes")
    dataset = grain.MapDataset.source(source).shuffle(seed=seed).repeat().batch(batch_size // processes,
                                                                                drop_remainder=True)
    options = grain.ReadOptions(num_threads=2, prefetch_buffer_size=prefetch)
    return iter(dataset[start_step * processes + process::processes].to_iter_dataset(options))


def eval_batches(source, batch_size: int, rows: np.ndarray | None = None):
    """Batches over `rows` (default all pairs) in order; the last batch is padded by repeating its last
    pair, with `weight` 0 on the padding so metrics can drop it."""
    rows = np.arange(len(source)) if rows is None else np.asarray(rows)
    for chunk, padded in padded_chunks(len(rows), batch_size):
        items = [source[int(i)] for i in rows[padded]]
        batch = {k: np.stack([it[k] for it in items]) for k in items[0]}
        batch["weight"] = (np.arange(batch_size) < len(chunk)).astype(np.float32)
        yield batch
