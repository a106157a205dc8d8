"""A data set's image files: read as RGB (with the checks a shipped data set needs: a file cut short, a header that
claims more pixels than may be decoded) and written in the format their suffix names."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dreamnav_jax.errors import DataError

MAX_IMAGE_PIXELS = 100_000_000  # 10000 x 10000: far past any camera frame of the benchmark, far below a decoder's limit


def image_oversized(path: str | os.PathLike) -> str | None:
    """Why an image's header claims too many pixels to decode (a decompression bomb: a small file whose header says
    60000 x 60000), or None. Reads the header only."""
    from PIL import Image

    try:
        with Image.open(path) as image:
            width, height = image.size
    except Image.DecompressionBombError as e:
        return f"its header claims more pixels than Pillow decodes ({e})"
    except (OSError, SyntaxError, ValueError):  # not an image Pillow knows: the decoder says what it can
        return None
    if width * height > MAX_IMAGE_PIXELS:
        return f"its header claims {width} x {height} pixels, more than the {MAX_IMAGE_PIXELS:,} allowed"
    return None


def image_truncation(path: str | os.PathLike) -> str | None:
    """Why an image file is cut short, or None. Decoders fill a cut JPEG's missing rows with grey and only warn, so
    the end of the file is checked: JPEG's end-of-image marker (FF D9), PNG's IEND chunk, WebP's RIFF length. A JPEG
    or PNG whose end lacks the marker (trailing bytes after it are allowed by some writers) is decoded in full by
    Pillow, which reports a cut file; other formats: None."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(12)
        f.seek(max(0, size - 64))
        tail = f.read().rstrip(b"\x00\r\n ")
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        declared = int.from_bytes(head[4:8], "little") + 8
        return None if size >= declared else f"the WebP header declares {declared} bytes, the file has {size}"
    if head[:3] == b"\xff\xd8\xff":
        if tail.endswith(b"\xff\xd9"):
            return None
        kind = "JPEG end-of-image marker"
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        if tail.endswith(b"IEND\xaeB`\x82"):
            return None
        kind = "PNG IEND chunk"
    else:
        return None
    from PIL import Image  # only for files without the marker: rare

    try:
        with Image.open(path) as image:
            image.load()
    except (OSError, SyntaxError, Image.DecompressionBombError) as e:
        return f"no {kind} at its end; {e}"
    return None


def load_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3). Raises DataError naming the file if it cannot be decoded or is cut
    short (`image_truncation`)."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DataError(f"image {path} is a folder, not an image file" if path.is_dir() else f"image {path} does not exist")
    oversized = image_oversized(path)
    if oversized:
        raise DataError(f"image {path} cannot be used: {oversized}")
    truncated = image_truncation(path)
    if truncated:
        raise DataError(f"image {path} is cut short ({truncated}): copy or download it again")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"image {path} cannot be decoded (corrupt or not an image)")
    return bgr[..., ::-1].copy()


def write_image(path: str | os.PathLike, rgb: np.ndarray, *, quality: int = 95) -> None:
    """Writes RGB uint8 (H, W, 3) in the format the suffix names (.jpeg, .jpg, .png, .webp)."""
    import cv2

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image for {path} must be uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    suffix = Path(path).suffix.lower()
    params = {".jpeg": [cv2.IMWRITE_JPEG_QUALITY, quality], ".jpg": [cv2.IMWRITE_JPEG_QUALITY, quality],
              ".webp": [cv2.IMWRITE_WEBP_QUALITY, quality]}.get(suffix, [])
    ok, buf = cv2.imencode(suffix, rgb[..., ::-1], params)
    if not ok:
        raise ValueError(f"cannot encode an image as {suffix!r} for {path}")
    Path(path).write_bytes(buf.tobytes())
