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
import zipfile
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from dreamnav_jax.errors import DataError
from dreamnav_jax.fileio import map_threads, save_npz_atomic
from dreamnav_jax.pairuav.dataset import PairIndex, index_cache_path, load_image

FEATURES_VERSION = 1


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


def extract_images(paths: list[Path], config: FeatureConfig, *, progress: bool = True, desc: str = "features") -> Features:
    """Features of every image, in parallel threads (OpenCV releases the GIL)."""
    def one(path):
        image = load_image(path)
        return (*extract_padded(image, config), (image.shape[1], image.shape[0]))

    results = list(map_threads(one, paths, desc=desc, progress=progress))
    if not results:
        raise DataError("no images to extract features from")
    fields = list(zip(*results))
    return Features(np.stack(fields[0]), np.stack(fields[1]), np.stack(fields[2]), np.stack(fields[3]),
                    np.array(fields[4], np.int32))


def features_cache_path(index: PairIndex, config: FeatureConfig) -> Path:
    return index_cache_path(index.root, index.split).with_name(f"features-{index.split}-{config.tag}.npz")


def load_features(index: PairIndex, config: FeatureConfig = FeatureConfig(), *, progress: bool = True,
                  rebuild: bool = False) -> Features:
    """Features of every image of `index.images` (row i = image i), from the cache when it is current.

    The cache records the image list, with each file's size and modification time, that it was made for; another
    list (images added or renamed), an image edited in place or another config makes it stale, and a damaged cache
    (empty, cut short, not an npz) is said so; either is rebuilt, as on `rebuild`.
    """
    path = features_cache_path(index, config)
    images_digest = f"{index.images_digest}:{index.image_files_digest()}"
    if path.exists() and not rebuild:
        try:
            with np.load(path, allow_pickle=False) as z:
                if str(z["images_digest"]) == images_digest:
                    return Features(*(z[f] for f in Features._fields))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
            print(f"the feature cache {path} cannot be read ({type(e).__name__}: {e}); building it again")
    features = extract_images([index.image_path(i) for i in range(len(index.images))], config, progress=progress,
                              desc=f"features {index.split}")
    save_npz_atomic(path, images_digest=np.str_(images_digest), **features._asdict())
    return features
