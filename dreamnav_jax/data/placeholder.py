"""Stand-in frames for the demo until the synthetic renderer exists (see the synthetic-world issue).

Each building is a seeded random "ground texture" seen from straight above: the frame of an orbit
state is the texture rotated by the azimuth and zoomed by the distance. Not a perspective render and
not a campus; it only gives every frame of an orbit the right relative rotation and scale.
"""

from __future__ import annotations

import numpy as np

from dreamnav_jax import geometry


def placeholder_frames(seed: int, size_px: int = 64) -> dict[int, np.ndarray]:
    """The 54 frames {1..54: RGB uint8 (size_px, size_px, 3)} of one placeholder building."""
    import cv2

    rng = np.random.default_rng(seed)
    big = 3 * size_px
    texture = cv2.resize(rng.uniform(0, 255, (8, 8, 3)).astype(np.float32), (big, big), interpolation=cv2.INTER_CUBIC)
    texture += cv2.resize(rng.normal(0, 40, (32, 32, 3)).astype(np.float32), (big, big), interpolation=cv2.INTER_LINEAR)
    cv2.rectangle(texture, (big // 2 - size_px // 6,) * 2, (big // 2 + size_px // 6,) * 2, (235, 235, 235), -1)
    texture = np.clip(texture, 0, 255).astype(np.uint8)
    frames = {}
    for frame in range(1, geometry.NUM_FRAMES + 1):
        azimuth_deg, distance_m = geometry.orbit_state(frame)
        zoom = geometry.START_DISTANCE_M / float(distance_m)
        warp = cv2.getRotationMatrix2D((big / 2, big / 2), float(azimuth_deg), zoom)
        warp[:, 2] -= size_px  # crop the centre
        frames[frame] = cv2.warpAffine(texture, warp, (size_px, size_px), flags=cv2.INTER_LINEAR,
                                       borderMode=cv2.BORDER_REFLECT)
    return frames
