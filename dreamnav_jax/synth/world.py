"""`dreamnav synth`: synthetic buildings rendered along the capture protocol, written as PairUAV data.

Each building is a procedural scene (`scene.generate_scene`) seen from the 54 orbit frames. The split
is written in the labelled layout, one building at a time (each one atomically, so a re-run skips the
finished ones), with `scene.json` beside its images so that any view can be rendered again. With
`masked=True` the labelled split goes to `<split>_labelled/` and the benchmark's name-masked layout is
made from it in `<split>/` (with the answer key `<split>_key.npz`).
"""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dreamnav_jax.batches import padded_chunks
from dreamnav_jax.errors import UserError
from dreamnav_jax.fileio import (
    check_plain_name,
    lock_folder,
    read_json,
    remove_orphaned_partials,
    writable_folder,
    write_text_atomic,
)
from dreamnav_jax.pairuav import dataset, geometry, image_files
from dreamnav_jax.synth import layout
from dreamnav_jax.synth.capture import Capture, frame_gains, frame_states
from dreamnav_jax.synth.render import render_orbit, to_uint8
from dreamnav_jax.synth.scene import SPLIT_STYLES, STYLES, Scene, SceneConfig, generate_scene

GENERATOR_VERSION = 1
SCENE_FILE = "scene.json"
FRAMES_PER_CALL = 18  # poses rendered in one vmapped call: big enough to fill the cores, small in memory


def building_id(seed: int, b: int) -> str:
    return f"{seed}-{b + 1:04d}"


def scene_seed(seed: int, b: int) -> int:
    """The scene seed of building b of a split made with `seed`: distinct for every (seed, b)."""
    return int(np.random.SeedSequence([seed, b]).generate_state(1)[0])


def styles_for(split: str, style: str) -> tuple[str, ...]:
    """The styles buildings are drawn from: one named style, or 'mix' (the split's own set of campuses)."""
    if style == "mix":
        return SPLIT_STYLES["test" if split.startswith("test") else "train"]
    if style not in STYLES:
        raise UserError(f"--style {style!r} is not one of: mix, {', '.join(STYLES)}")
    return (style,)


def to_device(scene: Scene) -> Scene:
    return jax.tree.map(jnp.asarray, scene)


def render_frames(scene: Scene, frames, size_px: int, supersample: int = 1, capture: Capture = Capture(),
                  scene_seed: int = 0) -> dict[int, np.ndarray]:
    """{frame: RGB uint8 (size_px, size_px, 3)} for orbit frames of a scene, as `capture` takes them: its camera, each
    frame's pose noise and gains (`synth.capture`, drawn from `scene_seed` and the frame)."""
    frames = [int(f) for f in frames]
    scene = to_device(scene)
    out = {}
    for part, padded in padded_chunks(len(frames), FRAMES_PER_CALL):
        chunk, chunk_padded = [frames[i] for i in part], [frames[i] for i in padded]
        azimuth, distance = frame_states(capture, scene_seed, chunk_padded)
        images = render_orbit(scene, azimuth, distance, size_px=size_px, supersample=supersample, capture=capture)
        gains = frame_gains(capture, scene_seed, chunk_padded)
        if not np.all(gains == 1.0):
            images = np.asarray(images) * gains[:, None, None, :].astype(np.float32)
        out.update(zip(chunk, to_uint8(images)[: len(chunk)]))
    return out


def scene_record(seed: int, style: str, config: SceneConfig, size_px: int, supersample: int,
                 capture: Capture = Capture()) -> dict:
    return {"generator_version": GENERATOR_VERSION, "seed": seed, "style": style, "size_px": size_px,
            "supersample": supersample, "extent_m": config.extent_m, "cell_m": config.cell_m,
            "scene_options": config.options(), "capture": capture.as_record()}


def load_capture(path: str | Path, record: dict) -> Capture:
    """How a written building's frames were captured (`scene.json`'s "capture"; the protocol's when absent)."""
    return Capture.from_record(record.get("capture"), str(path))


def load_scene(path: str | Path) -> tuple[Scene, dict]:
    """The scene of a written building again, from its `scene.json`: `(scene, record)` (its capture:
    `load_capture(path, record)`, checked here too)."""
    path = Path(path)
    record = read_json(path, what="a scene file")
    if not isinstance(record, dict):
        raise UserError(f"{path} is not a scene file: it holds a {type(record).__name__}, not an object")
    options = record.get("scene_options", {})  # absent: a data set written before the options existed
    if not isinstance(options, dict) or set(options) - {"height_scale", "tower_share", "tree_height_m"}:
        raise UserError(f"{path}: scene_options {str(options)[:80]} is not an object of height_scale, tower_share and "
                        "tree_height_m")
    try:
        config = SceneConfig(extent_m=_scene_field(path, record, "extent_m", int, 16, MAX_SCENE_EXTENT_M),
                             cell_m=_scene_field(path, record, "cell_m", (int, float), 0.05, 64.0),
                             **{k: tuple(v) if k == "tree_height_m" else v for k, v in options.items()})
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: scene_options {str(options)[:80]} cannot be read ({e})") from None
    cells = round(config.extent_m / config.cell_m)
    if cells > MAX_SCENE_CELLS:  # the maps are cells x cells: bound the memory a file can ask for
        raise UserError(f"{path}: extent_m / cell_m = {cells} cells a side, more than {MAX_SCENE_CELLS}")
    seed = _scene_field(path, record, "seed", int, 0, 2 ** 63 - 1)
    style = record.get("style")
    if not isinstance(style, str) or style not in STYLES:
        raise UserError(f"{path}: style {str(style)[:40]!r} is not one of {sorted(STYLES)}")
    load_capture(path, record)
    return generate_scene(seed, style, config), record


MAX_SCENE_EXTENT_M = 8192
MAX_SCENE_CELLS = 4096


def _scene_field(path: Path, record: dict, name: str, kind, low, high):
    """record[name] if it is a number of `kind` (never a bool) in [low, high]; else a UserError naming it."""
    value = record.get(name)
    if isinstance(value, bool) or not isinstance(value, kind) or not low <= value <= high:
        raise UserError(f"{path}: {name} = {repr(value)[:40]} is not a number in [{low}, {high}]")
    return value


def synth_split(out: str | Path, *, buildings: int, split: str = "train", style: str = "mix", seed: int = 0,
                size_px: int = 256, supersample: int = 1, masked: bool = False, config: SceneConfig = SceneConfig(),
                capture: Capture = Capture(), progress: bool = True) -> dict:
    """Renders and writes a split; returns counts {'written', 'skipped'}. Re-runs skip finished buildings. `config`
    shapes the scenes, `capture` takes their frames (both recorded in every building's scene.json)."""
    from tqdm.auto import tqdm

    if buildings < 1:
        raise UserError(f"--buildings must be at least 1, not {buildings}")
    if size_px < 16:
        raise UserError(f"--size must be at least 16 px, not {size_px}")
    if supersample < 1:
        raise UserError(f"--supersample must be at least 1 (rays per pixel side), not {supersample}")
    check_plain_name(split, "--split")
    out = writable_folder(out, "the output folder")
    lock_folder(out, "the output folder")
    labelled_split = f"{split}_labelled" if masked else split
    for folder in (out, out / labelled_split, out / (labelled_split + dataset.TOUR_SUFFIX)):
        for orphan in remove_orphaned_partials(folder):
            print(f"removed {orphan}, left half-written by an interrupted run")
    if masked and (out / split).exists():
        raise UserError(f"{out / split} exists already; remove it (and {split}_tour/) to write a new masked split")
    palette = styles_for(split, style)
    rng = np.random.default_rng(seed)
    plan = [(b, building_id(seed, b), scene_seed(seed, b), str(palette[rng.integers(len(palette))]))
            for b in range(buildings)]
    todo = [p for p in plan if not layout.building_complete(out, labelled_split, p[1])]
    finished = [bid for _, bid, _, _ in plan if layout.building_complete(out, labelled_split, bid)]
    if finished:  # resuming: a split must not mix image sizes
        scene_file = out / (labelled_split + dataset.TOUR_SUFFIX) / finished[0] / SCENE_FILE
        written = read_json(scene_file, what="a scene file") if scene_file.is_file() else {}
        written = written if isinstance(written, dict) else {}
        written_px = written.get("size_px", size_px)
        if written_px != size_px:
            raise UserError(f"{out / labelled_split} was rendered at {written_px} px, not {size_px}; "
                            f"use --size {written_px}, or remove the split to render it again")
        for name, mine in (("scene_options", config.options()), ("capture", capture.as_record())):
            theirs = written.get(name, mine)
            if theirs != mine:  # resuming: a split must not mix worlds
                raise UserError(f"{out / labelled_split} was rendered with {name} {theirs}, not {mine}; use the same "
                                "options, or remove the split to render it again")

    def write(bid, frames, record):
        layout.write_building(out, labelled_split, bid, frames)
        write_text_atomic(out / (labelled_split + dataset.TOUR_SUFFIX) / bid / SCENE_FILE, json.dumps(record, indent=1))

    # Rendering keeps JAX busy on the main thread while a writer thread encodes and writes the last building.
    with ThreadPoolExecutor(max_workers=1) as writer:
        pending = None
        for b, bid, s_seed, s_style in tqdm(todo, desc=f"synth {labelled_split}", unit="building", disable=not progress):
            frames = render_frames(generate_scene(s_seed, s_style, config), range(1, geometry.NUM_FRAMES + 1),
                                   size_px, supersample, capture, s_seed)
            if pending is not None:
                pending.result()
            pending = writer.submit(write, bid, frames, scene_record(s_seed, s_style, config, size_px, supersample,
                                                                     capture))
        if pending is not None:
            pending.result()

    if masked:
        tour = out / (labelled_split + dataset.TOUR_SUFFIX)
        stream = ((bid, {f: image_files.load_image(tour / bid / f"image-{f:02d}.jpeg") for f in range(1, geometry.NUM_FRAMES + 1)})
                  for _, bid, _, _ in plan)
        layout.write_masked_test(out, stream, seed=seed, split=split, quality=capture.test_quality)
    return {"written": len(todo), "skipped": len(plan) - len(todo)}


def draw_map(ax, scene: Scene) -> None:
    """The scene seen from above on a matplotlib axis, in world metres (x east to the right, y north up, the
    target building at the origin), with the sun's shadows darkened."""
    scene = jax.tree.map(np.asarray, scene)
    side_m = scene.height_m.shape[0] * float(scene.cell_m)
    x0, y0 = (float(v) for v in scene.origin_m)
    relief = np.clip(1.0 - 0.6 * (scene.height_m < scene.shadow_m - 0.05)[..., None], 0, 1)
    ax.imshow(np.transpose(scene.top_rgb * relief, (1, 0, 2)), origin="lower",
              extent=(x0, x0 + side_m, y0, y0 + side_m))


def write_montage(path: str | Path, *, seed: int, style: str, size_px: int = 256, supersample: int = 1,
                  frames=(1, 10, 20, 30, 40, 54), config: SceneConfig = SceneConfig(),
                  capture: Capture = Capture()) -> Path:
    """A PNG of one building: the listed orbit frames and a top-down map with the orbit drawn on it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dreamnav_jax.fileio import atomic_path

    if style not in STYLES:
        raise UserError(f"--style {style!r} is not one of: {', '.join(STYLES)}")
    scene = generate_scene(seed, style, config)
    images = render_frames(scene, frames, size_px, supersample, capture, seed)
    fig, axes = plt.subplots(2, 4, figsize=(16, 9))
    for ax, f in zip(axes.ravel()[:6], frames):
        azimuth, distance = geometry.orbit_state(f)
        ax.imshow(images[f])
        ax.set_title(f"frame {f}: azimuth {float(azimuth) % 360:.0f} deg, {float(distance):.1f} m")
        ax.axvline(size_px / 2, color="w", lw=0.5, alpha=0.5)
        ax.axhline(size_px / 2, color="w", lw=0.5, alpha=0.5)
    half = config.extent_m / 2
    for ax, zoom in zip(axes.ravel()[6:], (half, 200.0)):
        draw_map(ax, scene)
        steps = np.linspace(0, geometry.frame_step(geometry.NUM_FRAMES), 400)
        position = geometry.camera_position(*geometry.step_state(steps))
        ax.plot(position[:, 0], position[:, 1], color="yellow", lw=1)
        marks = geometry.camera_position(*geometry.orbit_state(np.array(frames)))
        ax.scatter(marks[:, 0], marks[:, 1], color="red", s=12, zorder=3)
        for f, (x, y, _) in zip(frames, marks):
            ax.annotate(str(f), (x, y), color="white", fontsize=8, xytext=(3, 3), textcoords="offset points")
        ax.set_xlim(-zoom, zoom)
        ax.set_ylim(-zoom, zoom)
        ax.set_title("scene from above, orbit in yellow" if zoom == half else "the orbit, closer")
    for ax in axes.ravel():
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"synthetic building: style {style}, seed {seed}")
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=80)
    plt.close(fig)
    return path
