"""Keypoints and descriptors, once per image, as fixed-size padded arrays cached next to the data.

54 images per building means 54 extractions instead of 2,916 pair matchings: matching happens later,
in JAX (`coarse/cues.py`), on these arrays. The default extractor is OpenCV SIFT (the paper uses SuperGlue,
whose weights cannot be shipped). An extractor is any function

    extract(image_rgb uint8 (H, W, 3), max_keypoints) -> (keypoints_px (N, 2), descriptors (N, D), scores (N,))

registered in `EXTRACTORS`, so a learned detector/descriptor can slot in without touching the rest.
Keypoints are in this project's pixel convention: (x, y) with (0, 0) the top-left corner of the image,
so the centre of pixel (row i, column j) is (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from dreamnav_jax.data.images import resize_image
from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import cached_rows, map_threads
from dreamnav_jax.pairuav.dataset import PairIndex, index_cache_path
from dreamnav_jax.pairuav.image_files import load_image

FEATURES_VERSION = 2  # 2: one memory-mapped structured .npy (was an .npz read whole)


class Features(NamedTuple):
    """Padded features of I images, K slots each; padding rows are zero with `valid` False."""

    keypoints_px: np.ndarray  # (I, K, 2) float32, (x, y)
    descriptors: np.ndarray  # (I, K, D), uint8 for SIFT
    scores: np.ndarray  # (I, K) float32, detector response, sorted descending
    valid: np.ndarray  # (I, K) bool
    image_size_px: np.ndarray  # (I, 2) int32, (width, height) of the image they came from


@dataclasses.dataclass(frozen=True)
class FeatureConfig:
    extractor: str = "sift"
    max_keypoints: int = 512
    sift_contrast_threshold: float = 0.02  # below OpenCV's 0.04: synthetic façades are low-contrast

    @property
    def tag(self) -> str:
        text = f"v{FEATURES_VERSION}-{self.extractor}-k{self.max_keypoints}-c{self.sift_contrast_threshold}"
        return hashlib.sha1(text.encode()).hexdigest()[:10]


def extract_sift(image_rgb: np.ndarray, max_keypoints: int, contrast_threshold: float = 0.02):
    """OpenCV SIFT on the grey image: the `max_keypoints` strongest keypoints."""
    import cv2

    grey = cv2.cvtColor(image_rgb, cv2.COLOR_RGB2GRAY)
    sift = cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(grey, None)
    if not keypoints:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.uint8), np.zeros((0,), np.float32)
    points = np.array([k.pt for k in keypoints], np.float32) + 0.5  # OpenCV puts pixel centres on integers
    scores = np.array([k.response for k in keypoints], np.float32)
    # OpenCV's SIFT descriptors are integers in [0, 255] stored as float32
    return points, np.clip(np.rint(descriptors), 0, 255).astype(np.uint8), scores


EXTRACTORS: dict[str, Callable] = {"sift": extract_sift}


def extract_padded(image_rgb: np.ndarray, config: FeatureConfig):
    """One image's features in K padded slots: (keypoints (K, 2), descriptors (K, D), scores (K,), valid (K,))."""
    if config.extractor not in EXTRACTORS:
        raise ValueError(f"unknown feature extractor {config.extractor!r}; known: {', '.join(EXTRACTORS)}")
    kwargs = {"contrast_threshold": config.sift_contrast_threshold} if config.extractor == "sift" else {}
    points, descriptors, scores = EXTRACTORS[config.extractor](image_rgb, config.max_keypoints, **kwargs)
    order = np.argsort(-scores, kind="stable")[: config.max_keypoints]
    k, n = config.max_keypoints, len(order)
    out_points = np.zeros((k, 2), np.float32)
    out_desc = np.zeros((k, descriptors.shape[1]), descriptors.dtype)
    out_scores = np.zeros((k,), np.float32)
    out_points[:n], out_desc[:n], out_scores[:n] = points[order], descriptors[order], scores[order]
    return out_points, out_desc, out_scores, np.arange(k) < n


def features_cache_path(index: PairIndex, config: FeatureConfig, size_px: tuple[int, int] | None = None) -> Path:
    """The cache of `index`'s features; `size_px` (width, height): of its images resized to that size first."""
    at = "" if size_px is None else f"-{size_px[0]}x{size_px[1]}"
    return index_cache_path(index.root, index.split).with_name(f"features-{index.split}-{config.tag}{at}.npy")


def _record_dtype(probe: tuple) -> np.dtype:
    """One image's features as a structured record, from one extraction (its K and descriptor width and type)."""
    points, descriptors, scores, valid, _ = probe
    return np.dtype([("keypoints_px", np.float32, points.shape), ("descriptors", descriptors.dtype, descriptors.shape),
                     ("scores", np.float32, scores.shape), ("valid", np.bool_, valid.shape),
                     ("image_size_px", np.int32, (2,))])


def _stored_dtype(path: Path, config: FeatureConfig) -> np.dtype | None:
    """The record type of an existing cache of `config`'s features, or None (no cache, or not one of records)."""
    try:
        dtype = np.load(path, mmap_mode="r").dtype
    except (OSError, ValueError, EOFError):
        return None
    fields = dtype.fields or {}
    if set(fields) != set(Features._fields) or fields["keypoints_px"][0].shape != (config.max_keypoints, 2):
        return None
    return dtype


def load_features(index: PairIndex, config: FeatureConfig = FeatureConfig(), *, size_px: tuple[int, int] | None = None,
                  progress: bool = True, rebuild: bool = False) -> Features:
    """Features of every image of `index.images` (row i = image i), from the cache when it is current.

    `size_px` (width, height): each image is first resized to it (`images.resize_image`, as `dreamnav predict`
    resizes a user's image), so that a split stored at another size than a Stage I run's training images is matched
    at the size the run learnt from. None, or the images' own size: as they are.

    The cache is one memory-mapped array of records (`fileio.cached_rows`: built in threads, resumable after a kill),
    so the real data's ~6 GB of descriptors are never read whole. It records the image list, with each file's size
    and modification time, that it was made for; another list (images added or renamed), an image edited in place or
    another config makes it stale, and a damaged cache (empty, cut short, garbage) is said so; either is rebuilt, as
    on `rebuild`.
    """
    if len(index.images) == 0:
        raise DataError("no images to extract features from")

    if size_px is not None:
        size_px = (int(size_px[0]), int(size_px[1]))
        first = load_image(index.image_path(0))
        if (first.shape[1], first.shape[0]) == size_px:
            size_px = None  # the images' own size: the plain cache

    def one(i):
        image = load_image(index.image_path(int(i)))
        if size_px is not None:
            image = resize_image(image, *size_px)
        return (*extract_padded(image, config), (image.shape[1], image.shape[0]))

    path = features_cache_path(index, config, size_px)
    dtype = _stored_dtype(path, config) or _record_dtype(one(0))  # a cache hit extracts nothing

    def fill(rows):
        out = np.zeros(len(rows), dtype)
        for j, fields in enumerate(map_threads(one, rows, desc="", progress=False)):
            out[j] = fields
        return out

    records = cached_rows(path, (len(index.images),), dtype, fill,
                          key=f"{index.images_digest}:{index.image_files_digest()}", desc=f"features {index.split}",
                          progress=progress, rebuild=rebuild)
    return Features(*(records[field] for field in Features._fields))
