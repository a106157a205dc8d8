"""Procedural campus blocks around one target building, as height-field maps.

A scene is a square grid of 1 m cells centred on the target building (the orbit's aim point, the
world origin). Each cell holds a height (ground 0, roofs, tree canopies, cars, rooftop clutter), the
colour of its top, the colour of its side walls and whether those walls have windows. The sun is fixed
per scene, so shadows are view-independent and precomputed as a shadow-height map: a point (x, y, z) is
in shadow when z is below the map at (x, y).

Generation is numpy, deterministic from `(seed, style)`; `Scene` is a pytree of arrays for the renderer.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np


class Scene(NamedTuple):
    """A renderable scene (a pytree). G = cells per side; cell (i, j) spans x in origin + [i, i+1)·cell."""

    height_m: np.ndarray  # (G, G) float32, top of each cell
    top_rgb: np.ndarray  # (G, G, 3) float32 in [0, 1]: roof, canopy or ground colour
    wall_rgb: np.ndarray  # (G, G, 3) float32 in [0, 1]: colour of the cell's vertical faces
    window: np.ndarray  # (G, G) float32 in {0, 1}: façades with window rows
    shadow_m: np.ndarray  # (G, G) float32: points below this height are in the sun's shadow
    sun_dir: np.ndarray  # (3,) float32, unit vector towards the sun
    origin_m: np.ndarray  # (2,) float32, world (x, y) of the grid's corner
    cell_m: np.ndarray  # () float32
    far_rgb: np.ndarray  # (3,) float32, ground colour beyond the grid
    haze_rgb: np.ndarray  # (3,) float32, colour of distant air


@dataclasses.dataclass(frozen=True)
class Style:
    """What makes one "campus" look unlike another: palettes, layout and height distribution."""

    name: str
    lawn_rgb: tuple = (0.33, 0.45, 0.22)
    road_rgb: tuple = (0.30, 0.30, 0.31)
    sidewalk_rgb: tuple = (0.62, 0.60, 0.56)
    path_rgb: tuple = (0.70, 0.64, 0.52)
    roof_palette: tuple = ((0.55, 0.27, 0.20), (0.45, 0.22, 0.18), (0.60, 0.58, 0.55))
    wall_palette: tuple = ((0.62, 0.35, 0.27), (0.75, 0.70, 0.62))
    tree_rgb: tuple = (0.17, 0.30, 0.12)
    block_m: tuple = (90, 150)  # side of a block between roads
    road_m: tuple = (8, 14)
    height_m: tuple = (10.0, 0.6, 4.0, 45.0)  # lognormal median, sigma, clip min, clip max
    buildings_per_block: tuple = (1, 3)
    footprint_weights: tuple = (0.35, 0.25, 0.2, 0.2)  # rect, L-shape, courtyard, tower on podium
    tree_density: float = 0.004  # trees per m² of open lawn
    parking_share: float = 0.15  # blocks that are parking lots
    park_share: float = 0.15  # blocks that are parks
    sun_elevation_deg: tuple = (35.0, 65.0)
    haze_rgb: tuple = (0.72, 0.76, 0.82)


STYLES = {
    s.name: s
    for s in (
        Style("redbrick"),
        Style("modern", lawn_rgb=(0.36, 0.47, 0.27), roof_palette=((0.72, 0.72, 0.72), (0.55, 0.57, 0.60), (0.35, 0.36, 0.38)),
              wall_palette=((0.78, 0.80, 0.82), (0.45, 0.52, 0.58)), height_m=(18.0, 0.6, 6.0, 60.0),
              buildings_per_block=(1, 2), footprint_weights=(0.3, 0.15, 0.15, 0.4), tree_density=0.002),
        Style("garden", lawn_rgb=(0.28, 0.42, 0.18), roof_palette=((0.40, 0.30, 0.25), (0.62, 0.55, 0.45), (0.30, 0.32, 0.30)),
              wall_palette=((0.80, 0.76, 0.66), (0.60, 0.50, 0.40)), height_m=(7.0, 0.5, 3.5, 25.0),
              tree_density=0.009, park_share=0.3, parking_share=0.1, footprint_weights=(0.45, 0.3, 0.15, 0.1)),
        Style("desert", lawn_rgb=(0.70, 0.60, 0.45), road_rgb=(0.38, 0.36, 0.34), sidewalk_rgb=(0.78, 0.72, 0.62),
              path_rgb=(0.82, 0.74, 0.60), roof_palette=((0.85, 0.82, 0.75), (0.76, 0.66, 0.52), (0.60, 0.55, 0.50)),
              wall_palette=((0.85, 0.78, 0.64), (0.72, 0.60, 0.46)), tree_rgb=(0.25, 0.32, 0.15),
              height_m=(9.0, 0.5, 4.0, 35.0), tree_density=0.0015, parking_share=0.25, haze_rgb=(0.80, 0.78, 0.74)),
    )
}
# Train and test come from different campuses, as the benchmark's test scenes are unseen.
SPLIT_STYLES = {"train": ("redbrick", "modern"), "test": ("garden", "desert")}


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    extent_m: int = 768  # side of the square grid; beyond it the ground is flat and empty
    cell_m: float = 1.0
    target_clearance_m: float = 12.0  # open ground around the target building
    # how far the scene stands off the ground plane, so how wrong a plane's warp of it is (parallax)
    height_scale: float = 1.0  # every building's height, the target's included, times this
    tower_share: float = 0.0  # the share of the other blocks' buildings that rise as towers (3-6x the style's median)
    tree_height_m: tuple = (6.0, 14.0)  # the canopies' heights are drawn uniformly in this range

    def __post_init__(self):
        from dreamnav_jax.errors import UserError

        lo, hi = (tuple(self.tree_height_m) + (None, None))[:2]
        checks = (("height_scale", 0.0 < self.height_scale <= 10.0, "in (0, 10]"),
                  ("tower_share", 0.0 <= self.tower_share <= 1.0, "in [0, 1]"),
                  ("tree_height_m", len(tuple(self.tree_height_m)) == 2 and lo is not None and 0.5 <= lo <= hi <= 60.0,
                   "a range (lo, hi) with 0.5 <= lo <= hi <= 60 m"))
        for name, ok, want in checks:
            if not ok:
                raise UserError(f"SceneConfig.{name} = {getattr(self, name)!r} is not {want}")
        object.__setattr__(self, "tree_height_m", (float(lo), float(hi)))

    def options(self) -> dict:
        """What `scene.json` records of the world's shape (beside extent_m and cell_m)."""
        return {"height_scale": float(self.height_scale), "tower_share": float(self.tower_share),
                "tree_height_m": list(self.tree_height_m)}


def _noise(rng: np.random.Generator, shape: tuple[int, int], scales=(64, 16, 4), amplitude=(1.0, 0.5, 0.25)) -> np.ndarray:
    """Smooth value noise in about [-1, 1]: random grids at several cell sizes, bilinearly upsampled."""
    import cv2

    out = np.zeros(shape, np.float32)
    for scale, amp in zip(scales, amplitude):
        coarse = rng.uniform(-1, 1, (max(2, shape[0] // scale + 2), max(2, shape[1] // scale + 2))).astype(np.float32)
        out += amp * cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
    return out / sum(amplitude)


def _jitter(rng, rgb, amount=0.06) -> np.ndarray:
    return np.clip(np.asarray(rgb, np.float32) * (1 + rng.uniform(-amount, amount, 3)), 0, 1)


class _Canvas:
    """The maps being painted, in cell units; x is the first index."""

    def __init__(self, n: int, style: Style, rng: np.random.Generator):
        self.n = n
        self.height = np.zeros((n, n), np.float32)
        lawn_variation = _noise(rng, (n, n))[..., None]
        self.top = np.clip(np.asarray(style.lawn_rgb, np.float32) * (1 + 0.18 * lawn_variation), 0, 1)
        self.wall = np.zeros((n, n, 3), np.float32)
        self.window = np.zeros((n, n), np.float32)
        self.occupied = np.zeros((n, n), bool)  # buildings, roads, parking: no trees there

    def box(self, x0, y0, x1, y1) -> tuple[slice, slice]:
        x0, y0 = max(int(x0), 0), max(int(y0), 0)
        return slice(x0, max(x0, min(int(x1), self.n))), slice(y0, max(y0, min(int(y1), self.n)))

    def paint(self, region, rgb, rng=None, texture=0.0):
        rgb = np.asarray(rgb, np.float32)
        shape = self.top[region].shape[:2]
        if rng is not None and texture and shape[0] and shape[1]:
            rgb = rgb * (1 + texture * rng.uniform(-1, 1, shape + (1,)).astype(np.float32))
        self.top[region] = np.clip(rgb, 0, 1)


def _footprint(rng, kind: int, w: int, d: int) -> np.ndarray:
    """A (w, d) bool mask, plus a second mask of raised cells for a tower on a podium (kind 3)."""
    mask = np.ones((w, d), bool)
    if kind == 1:  # L-shape: cut one corner
        cx, cy = rng.integers(w // 3, 2 * w // 3 + 1), rng.integers(d // 3, 2 * d // 3 + 1)
        corner = rng.integers(4)
        xs = slice(cx, w) if corner in (0, 1) else slice(0, cx)
        ys = slice(cy, d) if corner in (0, 2) else slice(0, cy)
        mask[xs, ys] = False
    elif kind == 2 and min(w, d) >= 18:  # courtyard
        bx, by = max(5, w // 4), max(5, d // 4)
        mask[bx:w - bx, by:d - by] = False
    return mask


def _building(canvas: _Canvas, rng, style: Style, x0: int, y0: int, w: int, d: int, height: float | None = None,
              config: SceneConfig = SceneConfig()):
    """Paints one building whose footprint fits the cell box (x0, y0, w, d); a given `height` is the target's."""
    kind = int(rng.choice(4, p=np.asarray(style.footprint_weights) / sum(style.footprint_weights)))
    median, sigma, lo, hi = style.height_m
    h = float(np.clip(median * np.exp(sigma * rng.normal()), lo, hi)) if height is None else height
    if height is None and config.tower_share and canvas.tower_rng.random() < config.tower_share:
        h = median * canvas.tower_rng.uniform(3.0, 6.0)  # its own draws: the campus's layout stays the same
    h *= config.height_scale
    mask = _footprint(rng, kind, w, d)
    roof = _jitter(rng, style.roof_palette[rng.integers(len(style.roof_palette))])
    wall = _jitter(rng, style.wall_palette[rng.integers(len(style.wall_palette))])
    region = canvas.box(x0, y0, x0 + w, y0 + d)
    mask = mask[: region[0].stop - region[0].start, : region[1].stop - region[1].start]
    heights = np.where(mask, h, canvas.height[region])
    if kind == 3 and min(w, d) >= 12:  # a tower on a podium: low base, tall narrow block
        heights = np.where(mask, min(h, (4.0 + 4.0 * rng.random()) * config.height_scale), heights)
        tw, td = max(6, int(w * rng.uniform(0.35, 0.6))), max(6, int(d * rng.uniform(0.35, 0.6)))
        tx, ty = rng.integers(0, w - tw + 1), rng.integers(0, d - td + 1)
        tower = np.zeros_like(mask)
        tower[tx:tx + tw, ty:ty + td] = True
        heights = np.where(tower & mask, max(h, 1.8 * h), heights)
    # a parapet: the roof's rim 0.8 m higher, a shade darker
    inner = np.zeros_like(mask)
    inner[1:-1, 1:-1] = mask[1:-1, 1:-1] & mask[:-2, 1:-1] & mask[2:, 1:-1] & mask[1:-1, :-2] & mask[1:-1, 2:]
    rim = mask & ~inner
    top = np.where(mask[..., None], roof * (1 + 0.05 * rng.uniform(-1, 1, mask.shape + (1,))), canvas.top[region])
    top = np.where(rim[..., None], roof * 0.85, top)
    heights = np.where(rim, heights + 0.8, heights)
    # rooftop clutter: plant rooms and air-conditioning boxes
    for _ in range(rng.integers(0, 5)):
        cw, cd = rng.integers(2, 6, 2)
        if w - cw - 2 > 2 and d - cd - 2 > 2:
            cx, cy = rng.integers(2, w - cw - 2), rng.integers(2, d - cd - 2)
            sub = (slice(cx, cx + cw), slice(cy, cy + cd))
            if inner[sub].all():
                heights[sub] += rng.uniform(1.0, 3.0)
                top[sub] = _jitter(rng, (0.55, 0.55, 0.55), 0.15)
    canvas.height[region] = heights
    canvas.top[region] = top
    canvas.wall[region] = np.where(mask[..., None], wall, canvas.wall[region])
    canvas.window[region] = np.where(mask, 1.0, canvas.window[region])
    canvas.occupied[region] |= mask


def _parking(canvas: _Canvas, rng, style: Style, x0, y0, x1, y1):
    region = canvas.box(x0, y0, x1, y1)
    canvas.paint(region, np.asarray(style.road_rgb) * 0.9, rng, texture=0.05)
    canvas.occupied[region] = True
    for x in range(int(x0) + 2, int(x1) - 6, 12):  # rows of stalls, 3 m wide, 5 m deep, aisles between
        for y in range(int(y0) + 2, int(y1) - 3, 3):
            canvas.top[canvas.box(x, y, x + 5, y + 1)[0], canvas.box(x, y, x + 5, y + 1)[1]] = 0.85
            if rng.random() < 0.55:  # a car in the stall
                car = canvas.box(x + 0, y + 1, x + 4, y + 3)
                canvas.height[car] = 1.5
                colour = _jitter(rng, rng.choice([(0.8, 0.8, 0.8), (0.1, 0.1, 0.12), (0.6, 0.1, 0.1), (0.2, 0.3, 0.6),
                                                  (0.5, 0.5, 0.52)]), 0.1)
                canvas.top[car] = colour
                canvas.wall[car] = colour * 0.8


def _trees(canvas: _Canvas, rng, style: Style, density: float, region_mask: np.ndarray,
           height_m: tuple = (6.0, 14.0)):
    free = np.argwhere(region_mask & ~canvas.occupied)
    if len(free) == 0:
        return
    count = rng.poisson(density * len(free))
    for cx, cy in free[rng.choice(len(free), size=min(count, len(free)), replace=False)]:
        r = rng.uniform(2.0, 5.0)
        h = rng.uniform(*height_m)
        ri = int(np.ceil(r))
        xs, ys = np.arange(cx - ri, cx + ri + 1), np.arange(cy - ri, cy + ri + 1)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        d = np.sqrt((gx - cx) ** 2 + (gy - cy) ** 2) / r
        inside = (d < 1) & (gx >= 0) & (gy >= 0) & (gx < canvas.n) & (gy < canvas.n)
        gx, gy, d = gx[inside], gy[inside], d[inside]
        crown = h - 0.45 * h * (1 - np.sqrt(1 - d ** 2))  # a dome: highest at the trunk
        keep = ~canvas.occupied[gx, gy] & (crown > canvas.height[gx, gy])
        gx, gy, crown, d = gx[keep], gy[keep], crown[keep], d[keep]
        green = _jitter(rng, style.tree_rgb, 0.2)
        canvas.height[gx, gy] = crown
        canvas.top[gx, gy] = np.clip(green * (1.15 - 0.35 * d[:, None]) * (1 + 0.12 * rng.uniform(-1, 1, (len(d), 1))), 0, 1)
        canvas.wall[gx, gy] = green * 0.7
        canvas.window[gx, gy] = 0.0


def _paths(canvas: _Canvas, rng, style: Style, x0, y0, x1, y1, count: int):
    import cv2

    layer = np.zeros((canvas.n, canvas.n), np.uint8)
    for _ in range(count):
        a = (int(rng.uniform(y0, y1)), int(x0)) if rng.random() < 0.5 else (int(y0), int(rng.uniform(x0, x1)))
        b = (int(rng.uniform(y0, y1)), int(x1)) if rng.random() < 0.5 else (int(y1), int(rng.uniform(x0, x1)))
        cv2.line(layer, a, b, 1, thickness=int(rng.integers(2, 4)))  # cv2 points are (column=y, row=x)
    on = (layer > 0) & ~canvas.occupied
    canvas.top[on] = _jitter(rng, style.path_rgb, 0.05)


def shadow_height(height_m: np.ndarray, sun_dir: np.ndarray, cell_m: float) -> np.ndarray:
    """(G, G) height below which a point is shadowed: max over k of h(p + k·s) − k·|s|·tan(elevation).

    Marches from every cell towards the sun in one-cell steps (nearest cell), up to where a ray has
    climbed above the tallest thing in the scene.
    """
    n = height_m.shape[0]
    horizontal = np.asarray(sun_dir[:2], np.float64)
    horizontal_norm = np.linalg.norm(horizontal)
    tan_elevation = sun_dir[2] / max(horizontal_norm, 1e-9)
    step = horizontal / max(horizontal_norm, 1e-9)  # one cell per step, towards the sun
    max_k = int(np.ceil(float(height_m.max()) / (tan_elevation * cell_m))) + 1
    ix, iy = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    out = np.zeros_like(height_m)
    for k in range(1, max_k + 1):
        jx = np.rint(ix + k * step[0]).astype(np.int64)
        jy = np.rint(iy + k * step[1]).astype(np.int64)
        inside = (jx >= 0) & (jy >= 0) & (jx < n) & (jy < n)
        blocker = np.where(inside, height_m[np.clip(jx, 0, n - 1), np.clip(jy, 0, n - 1)], 0.0)
        np.maximum(out, blocker - k * cell_m * tan_elevation, out=out)
    return out


def generate_scene(seed: int, style: str | Style = "redbrick", config: SceneConfig = SceneConfig()) -> Scene:
    """A campus block around one target building, centred on the origin. Deterministic in its arguments."""
    style = STYLES[style] if isinstance(style, str) else style
    rng = np.random.default_rng(seed)
    n = int(round(config.extent_m / config.cell_m))
    canvas = _Canvas(n, style, rng)
    canvas.tower_rng = np.random.default_rng([seed, 3])
    to_cell = lambda metres: metres / config.cell_m  # noqa: E731
    centre = n / 2

    # Road grid: the target's block is centred on the origin, the others tile outwards.
    block = rng.uniform(*style.block_m)
    road = rng.uniform(*style.road_m)
    pitch = to_cell(block + road)
    first = centre - pitch / 2 - to_cell(road) / 2 - pitch * np.ceil(centre / pitch)
    lines = np.arange(first, n + pitch, pitch)
    half_road, walk = to_cell(road) / 2, to_cell(2.5)
    for c in lines:
        for region in (canvas.box(c - half_road, 0, c + half_road, n), canvas.box(0, c - half_road, n, c + half_road)):
            canvas.paint(region, style.road_rgb, rng, texture=0.04)
            canvas.occupied[region] = True
    for c in lines:  # sidewalks and dashed centre lines over the asphalt
        for lo, hi in ((c - half_road - walk, c - half_road), (c + half_road, c + half_road + walk)):
            for region in (canvas.box(lo, 0, hi, n), canvas.box(0, lo, n, hi)):
                canvas.paint(region, style.sidewalk_rgb, rng, texture=0.03)
                canvas.occupied[region] = True
        ci = int(c)
        if 0 <= ci < n:
            dash = (np.arange(n) // 3) % 2 == 0  # 3 m dashes, 3 m gaps
            canvas.top[ci, dash] = 0.9
            canvas.top[dash, ci] = 0.9

    margin = to_cell(road) / 2 + walk + to_cell(3)
    for bx0, bx1 in zip(lines[:-1], lines[1:]):
        for by0, by1 in zip(lines[:-1], lines[1:]):
            x0, x1, y0, y1 = bx0 + margin, bx1 - margin, by0 + margin, by1 - margin
            if x1 <= 0 or y1 <= 0 or x0 >= n or y0 >= n or x1 - x0 < 10 or y1 - y0 < 10:
                continue
            is_target_block = x0 <= centre < x1 and y0 <= centre < y1
            block_mask = np.zeros((n, n), bool)
            block_mask[canvas.box(x0, y0, x1, y1)] = True
            use = rng.random()
            if is_target_block:
                _target_block(canvas, rng, style, config, x0, y0, x1, y1)
            elif use < style.parking_share:
                _parking(canvas, rng, style, x0, y0, x1, y1)
            elif use < style.parking_share + style.park_share:
                _paths(canvas, rng, style, x0, y0, x1, y1, count=int(rng.integers(2, 5)))
            else:
                _block_of_buildings(canvas, rng, style, x0, y0, x1, y1, config)
                _paths(canvas, rng, style, x0, y0, x1, y1, count=int(rng.integers(0, 2)))
            density = style.tree_density * (3.0 if not is_target_block and use >= style.parking_share
                                            and use < style.parking_share + style.park_share else 1.0)
            _trees(canvas, rng, style, density, block_mask, config.tree_height_m)

    elevation = np.deg2rad(rng.uniform(*style.sun_elevation_deg))
    azimuth = rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)],
                       np.float32)
    return Scene(
        height_m=canvas.height, top_rgb=canvas.top.astype(np.float32), wall_rgb=canvas.wall.astype(np.float32),
        window=canvas.window, shadow_m=shadow_height(canvas.height, sun_dir, config.cell_m).astype(np.float32),
        sun_dir=sun_dir, origin_m=np.full(2, -config.extent_m / 2, np.float32), cell_m=np.float32(config.cell_m),
        far_rgb=np.clip(np.asarray(style.lawn_rgb, np.float32) * 0.95, 0, 1), haze_rgb=np.asarray(style.haze_rgb, np.float32),
    )


def _block_of_buildings(canvas, rng, style, x0, y0, x1, y1, config: SceneConfig = SceneConfig()):
    """Up to a few buildings in a block, placed by rejection so they do not overlap."""
    placed = []
    for _ in range(int(rng.integers(style.buildings_per_block[0], style.buildings_per_block[1] + 1)) * 4):
        if len(placed) >= style.buildings_per_block[1]:
            break
        w, d = int(rng.uniform(12, 0.7 * (x1 - x0))), int(rng.uniform(12, 0.7 * (y1 - y0)))
        if w >= x1 - x0 or d >= y1 - y0:
            continue
        bx, by = rng.uniform(x0, x1 - w), rng.uniform(y0, y1 - d)
        if any(bx < px + pw + 6 and px < bx + w + 6 and by < py + pd + 6 and py < by + d + 6 for px, py, pw, pd in placed):
            continue
        placed.append((bx, by, w, d))
        _building(canvas, rng, style, int(bx), int(by), w, d, config=config)


def _target_block(canvas, rng, style, config, x0, y0, x1, y1):
    """The target: one building centred on the origin, open ground around it, a plaza in front."""
    centre = canvas.n / 2
    clear = config.target_clearance_m / config.cell_m
    half_w = min(rng.uniform(14, 32), (x1 - x0) / 2 - clear)
    half_d = min(rng.uniform(14, 32), (y1 - y0) / 2 - clear)
    plaza = canvas.box(centre - half_w - clear, centre - half_d - clear, centre + half_w + clear, centre + half_d + clear)
    canvas.paint(plaza, style.sidewalk_rgb, rng, texture=0.05)
    canvas.occupied[plaza] = True
    median, sigma, lo, hi = style.height_m
    height = float(np.clip(1.3 * median * np.exp(0.4 * sigma * rng.normal()), lo + 4, hi))
    _building(canvas, rng, style, int(round(centre - half_w)), int(round(centre - half_d)),
              int(round(2 * half_w)), int(round(2 * half_d)), height=height, config=config)
