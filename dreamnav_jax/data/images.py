"""Images at model size: the memory-mapped cache every stage reads, and the pixel ranges the networks use.

Images are decoded once per split and size into a memory-mapped uint8 array (`image_cache`) cached
next to the index; Stage II asks the same function for its own resolution. Networks see pixels in
[−1, 1] (`to_signed_unit`), the range Stable Diffusion's VAE uses too.
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np

from dreamnav_jax.fileio import cached_rows, map_threads
from dreamnav_jax.pairuav.dataset import PairIndex, index_cache_path
from dreamnav_jax.pairuav.image_files import load_image


def to_signed_unit(pixels):
    """uint8 or float pixels in [0, 255] → float32 in [−1, 1], same shape."""
    return jnp.asarray(pixels, jnp.float32) / 127.5 - 1.0


def to_unit_interval(pixels):
    """uint8 or float pixels in [0, 255] → float32 in [0, 1]: the range diffusers' ControlNets take their
    control image in."""
    return jnp.asarray(pixels, jnp.float32) / 255.0


def from_signed_unit(values):
    """float in [−1, 1] → float32 pixels in [0, 255] (clipped), same shape: the inverse of `to_signed_unit`."""
    return jnp.clip((jnp.asarray(values, jnp.float32) + 1.0) * 127.5, 0.0, 255.0)


def image_cache_path(index: PairIndex, size_px: int) -> Path:
    return index_cache_path(index.root, index.split).with_name(f"images-{index.split}-{size_px}px.npy")


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, C) uint8 → (height, width, C): area averaging when shrinking, bilinear when growing (the caches' rule,
    also what `dreamnav predict` applies to a user's image); the image itself if it has that size."""
    import cv2

    if image.shape[:2] == (height, width):
        return image
    interpolation = cv2.INTER_AREA if image.shape[0] > height else cv2.INTER_LINEAR
    return cv2.resize(image, (width, height), interpolation=interpolation)


def resize_images(images: np.ndarray, size_px: int) -> np.ndarray:
    """`resize_image` of a batch: (N, S, S, C) uint8 → (N, size_px, size_px, C); the batch itself at that size."""
    if images.shape[1:3] == (size_px, size_px):
        return images
    return np.stack([resize_image(image, size_px, size_px) for image in images])


def image_cache(index: PairIndex, size_px: int, *, progress: bool = True, rebuild: bool = False) -> np.ndarray:
    """Every image of `index.images`, resized to (size_px, size_px): a read-only memmap (I, S, S, 3) uint8.

    Built once (decode and resize in threads, resumable after a kill: `fileio.cached_rows`) and rebuilt when the
    image list, or any image file's size or modification time, changes, when the cache file is damaged (cut short,
    not an array, another shape), or on `rebuild`.
    """
    def load(i):
        return resize_image(load_image(index.image_path(int(i))), size_px, size_px)

    def fill(rows):
        return np.stack(list(map_threads(load, rows, desc="", progress=False)))

    return cached_rows(image_cache_path(index, size_px), (len(index.images), size_px, size_px, 3), np.uint8, fill,
                       key=f"{index.images_digest}:{index.image_files_digest()}", desc=f"images {index.split} {size_px}px",
                       progress=progress, rebuild=rebuild)
