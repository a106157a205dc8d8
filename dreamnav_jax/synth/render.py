"""A pure-JAX height-field ray caster: `render(scene, position, world_from_camera) -> image`.

Every pixel's ray is traversed cell by cell through the scene's grid (a 2-D DDA, exact for a height
field of flat-topped cells), starting where it comes down through the tallest top in the scene. The
first cell whose top the ray passes below is the hit: on its roof if the ray came in from above, on its
wall if it came in through a side. Shading: Lambert from the scene's sun with the precomputed shadow
map, sky ambient, window rows on façades, sub-cell texture noise, and haze with distance.

Jit-compiled and `vmap`-able over poses; the camera model is `geometry`'s (pinhole, OpenCV axes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax import compiles
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.synth.scene import Scene

AMBIENT = 0.42
SUN = 0.78
FLOOR_M = 3.5  # storey height of the window rows
WINDOW_BAY_M = 3.0
HAZE_M = 2200.0  # distance at which haze has covered 1 − 1/e of a surface's colour
MAX_STEPS = 768  # steps a ray may take below the tallest top (enough for 15° grazing rays, cell by cell)
TILE_CELLS = 8  # side of the tiles that empty-space skipping jumps over


def camera_rays(world_from_camera, size_px: int, hfov_deg: float = geometry.HFOV_DEG):
    """Unit ray directions (size_px, size_px, 3) in world coordinates through each pixel's centre."""
    K = geometry.camera_intrinsics(size_px, size_px, hfov_deg)
    centres = jnp.arange(size_px, dtype=jnp.float32) + 0.5
    u, v = jnp.meshgrid(centres, centres, indexing="xy")  # u along columns (x right), v along rows (y down)
    d_cam = jnp.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], jnp.ones_like(u)], axis=-1)
    d_world = jnp.einsum("ij,hwj->hwi", world_from_camera, d_cam)
    return d_world / jnp.linalg.norm(d_world, axis=-1, keepdims=True)


def _hash01(ix, iy, salt: int):
    """A deterministic pseudo-random number in [0, 1) per integer lattice point."""
    # via int32: a negative float cast straight to uint32 saturates to 0, flattening half the world
    as_bits = lambda v: v.astype(jnp.int32).astype(jnp.uint32)  # noqa: E731
    h = as_bits(ix) * jnp.uint32(73856093) ^ as_bits(iy) * jnp.uint32(19349663) ^ jnp.uint32(salt)
    h = (h ^ (h >> 13)) * jnp.uint32(1274126177)
    h = h ^ (h >> 16)
    return (h & jnp.uint32(0xFFFF)).astype(jnp.float32) / 65536.0


def _traverse(scene: Scene, origin, direction, max_steps: int, tile_cells: int):
    """First hit of each ray (R,) on the height field.

    A 2-D DDA over the grid's cells, with empty-space skipping: where the ray leaves its tile of
    `tile_cells` × `tile_cells` cells above the tile's tallest top, it jumps to the next tile in one
    step. The result is the same as stepping every cell (`tile_cells=1`), in several times fewer steps.

    Returns: t (R,) distance along the ray, kind (R,) int32 (0 top, 1 wall facing ∓x, 2 wall facing ∓y,
    3 no hit within max_steps), cell (R, 2) the hit cell, front (R, 2) the open cell the ray came from.
    """
    n = scene.height_m.shape[0]
    cell = scene.cell_m
    n_tiles = -(-n // tile_cells)
    padded = jnp.pad(scene.height_m, ((0, n_tiles * tile_cells - n),) * 2)
    tile_max = padded.reshape(n_tiles, tile_cells, n_tiles, tile_cells).max(axis=(1, 3))
    dx, dy, dz = direction[:, 0], direction[:, 1], direction[:, 2]
    sx, sy = jnp.where(dx >= 0, 1, -1), jnp.where(dy >= 0, 1, -1)
    dz_down = jnp.minimum(dz, -1e-9)

    def boundary_t(i, step, o, d, grid_origin):
        """t where the ray crosses the far boundary (in its direction) of cell (or tile-edge) index i."""
        boundary = (i + (step > 0)) * cell + grid_origin
        return jnp.where(jnp.abs(d) < 1e-12, 1e30, (boundary - o) / jnp.where(jnp.abs(d) < 1e-12, 1.0, d))

    def lookup(table, i, j, size):
        inside = (i >= 0) & (j >= 0) & (i < size) & (j < size)
        return jnp.where(inside, table[jnp.clip(i, 0, size - 1), jnp.clip(j, 0, size - 1)], 0.0)

    top = jnp.max(scene.height_m) + 1e-3
    t_start = jnp.where(origin[2] > top, (top - origin[2]) / dz_down, 0.0)
    ix = jnp.floor((origin[0] + t_start * dx - scene.origin_m[0]) / cell).astype(jnp.int32)
    iy = jnp.floor((origin[1] + t_start * dy - scene.origin_m[1]) / cell).astype(jnp.int32)
    state = dict(
        ix=ix, iy=iy, t_enter=t_start,
        t_max_x=boundary_t(ix, sx, origin[0], dx, scene.origin_m[0]),
        t_max_y=boundary_t(iy, sy, origin[1], dy, scene.origin_m[1]),
        axis=jnp.full(ix.shape, -1, jnp.int32),  # the axis of the last step: how the ray entered its cell
        done=dz >= 0,  # rays that never come down see the sky
        t_hit=jnp.zeros_like(dx), kind=jnp.full(ix.shape, 3, jnp.int32),
        hit_ix=ix, hit_iy=iy, front_ix=ix, front_iy=iy, step=jnp.int32(0),
    )
    def body(s):
        # the tile of the current cell, and where the ray leaves it
        tx, ty = jnp.floor_divide(s["ix"], tile_cells), jnp.floor_divide(s["iy"], tile_cells)
        tile_exit_x = boundary_t(tx * tile_cells + jnp.where(sx > 0, tile_cells - 1, 0), sx, origin[0], dx, scene.origin_m[0])
        tile_exit_y = boundary_t(ty * tile_cells + jnp.where(sy > 0, tile_cells - 1, 0), sy, origin[1], dy, scene.origin_m[1])
        tile_exit_t = jnp.minimum(tile_exit_x, tile_exit_y)
        skip = (origin[2] + tile_exit_t * dz > lookup(tile_max, tx, ty, n_tiles)) & ~s["done"]
        # the jump: into the first cell of the neighbouring tile, through the face it crosses
        leave_x = tile_exit_x < tile_exit_y
        jump_ix = jnp.where(leave_x, jnp.where(sx > 0, (tx + 1) * tile_cells, tx * tile_cells - 1),
                            jnp.clip(jnp.floor((origin[0] + tile_exit_t * dx - scene.origin_m[0]) / cell).astype(jnp.int32),
                                     tx * tile_cells, tx * tile_cells + tile_cells - 1))
        jump_iy = jnp.where(~leave_x, jnp.where(sy > 0, (ty + 1) * tile_cells, ty * tile_cells - 1),
                            jnp.clip(jnp.floor((origin[1] + tile_exit_t * dy - scene.origin_m[1]) / cell).astype(jnp.int32),
                                     ty * tile_cells, ty * tile_cells + tile_cells - 1))

        # the fine step: test the current cell, then move to the next one
        h = lookup(scene.height_m, s["ix"], s["iy"], n)
        t_exit = jnp.minimum(s["t_max_x"], s["t_max_y"])
        z_enter = origin[2] + s["t_enter"] * dz
        hit = (origin[2] + t_exit * dz <= h) & ~s["done"] & ~skip
        through_wall = (z_enter < h) & (s["axis"] >= 0)
        t_here = jnp.where(through_wall, s["t_enter"], (h - origin[2]) / dz_down)
        front_ix = jnp.where(s["axis"] == 0, s["ix"] - sx, s["ix"])
        front_iy = jnp.where(s["axis"] == 1, s["iy"] - sy, s["iy"])
        step_x = s["t_max_x"] < s["t_max_y"]
        fine_ix = s["ix"] + jnp.where(step_x, sx, 0)
        fine_iy = s["iy"] + jnp.where(step_x, 0, sy)

        new_ix, new_iy = jnp.where(skip, jump_ix, fine_ix), jnp.where(skip, jump_iy, fine_iy)
        moved = ~s["done"] & ~hit
        keep = lambda new, old: jnp.where(moved, new, old)  # noqa: E731  finished rays stay put
        return dict(
            ix=keep(new_ix, s["ix"]), iy=keep(new_iy, s["iy"]),
            t_enter=keep(jnp.where(skip, tile_exit_t, t_exit), s["t_enter"]),
            t_max_x=keep(jnp.where(skip | step_x, boundary_t(new_ix, sx, origin[0], dx, scene.origin_m[0]), s["t_max_x"]),
                         s["t_max_x"]),
            t_max_y=keep(jnp.where(skip | ~step_x, boundary_t(new_iy, sy, origin[1], dy, scene.origin_m[1]), s["t_max_y"]),
                         s["t_max_y"]),
            axis=keep(jnp.where(skip, jnp.where(leave_x, 0, 1), jnp.where(step_x, 0, 1)), s["axis"]),
            done=s["done"] | hit,
            t_hit=jnp.where(hit, t_here, s["t_hit"]),
            kind=jnp.where(hit, jnp.where(through_wall, s["axis"] + 1, 0), s["kind"]),
            hit_ix=jnp.where(hit, s["ix"], s["hit_ix"]), hit_iy=jnp.where(hit, s["iy"], s["hit_iy"]),
            front_ix=jnp.where(hit, front_ix, s["front_ix"]), front_iy=jnp.where(hit, front_iy, s["front_iy"]),
            step=s["step"] + 1,
        )

    s = jax.lax.while_loop(lambda s: (s["step"] < max_steps) & ~jnp.all(s["done"]), body, state)
    return s["t_hit"], s["kind"], jnp.stack([s["hit_ix"], s["hit_iy"]], -1), jnp.stack([s["front_ix"], s["front_iy"]], -1)


def _shade(scene: Scene, origin, direction, t, kind, cell_idx, front_idx):
    n = scene.height_m.shape[0]
    sky = direction[:, 2] >= 0
    missed = (kind == 3) & ~sky
    # rays that ran out of steps, and the sky, are closed off on the ground plane / the horizon colour
    t = jnp.where(missed, -origin[2] / jnp.minimum(direction[:, 2], -1e-9), t)
    point = origin + t[:, None] * direction
    ground_cell = jnp.floor((point[:, :2] - scene.origin_m) / scene.cell_m).astype(jnp.int32)
    cell_idx = jnp.where(missed[:, None], ground_cell, cell_idx)
    front_idx = jnp.where(missed[:, None], ground_cell, front_idx)
    kind = jnp.where(missed, 0, kind)

    inside = jnp.all((cell_idx >= 0) & (cell_idx < n), axis=-1)
    ci, cj = jnp.clip(cell_idx[:, 0], 0, n - 1), jnp.clip(cell_idx[:, 1], 0, n - 1)
    fi, fj = jnp.clip(front_idx[:, 0], 0, n - 1), jnp.clip(front_idx[:, 1], 0, n - 1)
    is_wall = kind > 0

    # albedo: the cell's top or its walls; beyond the grid, fields of slightly varying ground
    fields = 0.85 + 0.3 * _hash01(jnp.floor(point[:, 0] / 40.0), jnp.floor(point[:, 1] / 40.0), 7)
    far = scene.far_rgb[None, :] * fields[:, None]
    albedo = jnp.where(is_wall[:, None], scene.wall_rgb[ci, cj], scene.top_rgb[ci, cj])
    albedo = jnp.where(inside[:, None], albedo, far)
    grain = 0.94 + 0.12 * _hash01(jnp.floor(point[:, 0] * 3), jnp.floor(point[:, 1] * 3 + point[:, 2] * 3), 1)
    albedo = albedo * grain[:, None]

    # window rows on façades: u runs along the wall, v up it
    u = jnp.where(kind == 1, point[:, 1], point[:, 0])
    v = point[:, 2]
    frac_u, frac_v = jnp.mod(u / WINDOW_BAY_M, 1.0), jnp.mod(v / FLOOR_M, 1.0)
    wall_top = scene.height_m[ci, cj]
    glazed = (is_wall & (scene.window[ci, cj] > 0) & (frac_u > 0.22) & (frac_u < 0.78) & (frac_v > 0.3)
              & (frac_v < 0.78) & (v > 1.5) & (v < wall_top - 1.2))
    glass = jnp.array([0.16, 0.2, 0.26]) + 0.1 * _hash01(jnp.floor(u / WINDOW_BAY_M), jnp.floor(v / FLOOR_M), 3)[:, None]
    albedo = jnp.where(glazed[:, None], glass, albedo)

    normal = jnp.where((kind == 1)[:, None], jnp.stack([-jnp.sign(direction[:, 0]), 0 * t, 0 * t], -1),
                       jnp.where((kind == 2)[:, None], jnp.stack([0 * t, -jnp.sign(direction[:, 1]), 0 * t], -1),
                                 jnp.array([0.0, 0.0, 1.0])))
    lambert = jnp.maximum(normal @ scene.sun_dir, 0.0)
    shadow_cell_height = jnp.where(is_wall, scene.shadow_m[fi, fj], scene.shadow_m[ci, cj])
    lit = jnp.where(inside, point[:, 2] >= shadow_cell_height - 0.05, True)
    colour = albedo * (AMBIENT + SUN * lambert * lit)[:, None]

    haze = 1.0 - jnp.exp(-t / HAZE_M)
    colour = colour * (1 - haze[:, None]) + scene.haze_rgb[None, :] * haze[:, None]
    sky_colour = scene.haze_rgb[None, :] * (0.9 + 0.1 * direction[:, 2:3])
    return jnp.clip(jnp.where(sky[:, None], sky_colour, colour), 0.0, 1.0)


@functools.partial(jax.jit, static_argnames=("size_px", "hfov_deg", "supersample", "max_steps", "tile_cells"))
def render(scene: Scene, position, world_from_camera, *, size_px: int = 256, hfov_deg: float = geometry.HFOV_DEG,
           supersample: int = 1, max_steps: int = MAX_STEPS, tile_cells: int = TILE_CELLS):
    """The image (size_px, size_px, 3) float32 in [0, 1] seen by a camera at `position` (3,) metres with
    rotation `world_from_camera` (3, 3) (columns: camera x right, y down, z forward in world axes).

    `supersample` k renders k×k rays per pixel and averages them (anti-aliasing at k² the cost).
    Pure and jit-compiled; `jax.vmap(render, in_axes=(None, 0, 0))` renders a batch of poses.
    """
    side = size_px * supersample
    direction = camera_rays(world_from_camera, side, hfov_deg).reshape(-1, 3)
    position = jnp.asarray(position, jnp.float32)
    hits = _traverse(scene, position, direction, max_steps, tile_cells)
    image = _shade(scene, position, direction, *hits).reshape(side, side, 3)
    if supersample > 1:
        image = image.reshape(size_px, supersample, size_px, supersample, 3).mean(axis=(1, 3))
    return image


def render_orbit(scene: Scene, azimuth_deg, distance_m, *, size_px: int = 256, supersample: int = 1, capture=None):
    """Images (B, size_px, size_px, 3) of orbit states (B,), aimed at the target, seen by the camera of `capture`
    (`synth.capture.Capture`: field of view, pitch, distance model; default the protocol's). One top-level program per
    camera and size, compiled at `compiles.COMPUTE_BOUND` (jit `render` in your own programs)."""
    from dreamnav_jax.synth.capture import Capture

    capture = Capture() if capture is None else capture
    # the poses outside the compiled program, as they always were: inside it, XLA's fusion moves their last digits
    # and so a few rays' hits (0.4 % of the pixels' bytes)
    position, rotation = geometry.camera_pose(jnp.asarray(azimuth_deg, jnp.float32),
                                              jnp.asarray(distance_m, jnp.float32), **capture.camera())
    return _render_poses(scene, position, rotation, size_px=size_px, supersample=supersample,
                         hfov_deg=float(capture.hfov_deg))


# a ray caster computes far more than it compiles: XLA's default level even in a process that compiles at level 0
@functools.partial(jax.jit, static_argnames=("size_px", "supersample", "hfov_deg"),
                   compiler_options=compiles.COMPUTE_BOUND)
def _render_poses(scene: Scene, position, rotation, *, size_px: int, supersample: int, hfov_deg: float):
    return jax.vmap(functools.partial(render, size_px=size_px, supersample=supersample, hfov_deg=hfov_deg),
                    in_axes=(None, 0, 0))(scene, position, rotation)


def to_uint8(image) -> np.ndarray:
    """float [0, 1] image(s) to uint8, rounding to nearest."""
    return np.asarray(jnp.round(jnp.clip(image, 0, 1) * 255)).astype(np.uint8)
