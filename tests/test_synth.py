"""The synthetic world: geometry of the renderer, determinism, scene content, and the written split."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.pairuav import dataset, geometry
from dreamnav_jax.pairuav.check import check_data
from dreamnav_jax.synth import world
from dreamnav_jax.synth.render import render_orbit, to_uint8
from dreamnav_jax.synth.scene import STYLES, Scene, SceneConfig, generate_scene

SIZE = 96  # px: enough resolution to measure positions to a fraction of a pixel
SMALL = SceneConfig(extent_m=128)


def flat_scene(marker_centre_m=(0.0, 0.0), marker_half_m=4.0, extent_m=96) -> Scene:
    """Dark flat ground, no shadows, one bright square marker lying on it."""
    n = extent_m
    centres = np.arange(n) - n / 2 + 0.5
    x, y = np.meshgrid(centres, centres, indexing="ij")
    marker = (np.abs(x - marker_centre_m[0]) < marker_half_m) & (np.abs(y - marker_centre_m[1]) < marker_half_m)
    top = np.where(marker[..., None], 1.0, 0.05).astype(np.float32) * np.ones(3, np.float32)
    zeros = np.zeros((n, n), np.float32)
    return Scene(height_m=zeros, top_rgb=top, wall_rgb=np.zeros((n, n, 3), np.float32), window=zeros,
                 shadow_m=zeros - 1, sun_dir=np.array([0, 0, 1], np.float32), origin_m=np.full(2, -n / 2, np.float32),
                 cell_m=np.float32(1.0), far_rgb=np.full(3, 0.05, np.float32), haze_rgb=np.full(3, 0.05, np.float32))


def bright_pixels(images):
    """Per image: (centroid (x, y) in pixel coordinates, area in pixels) of the marker's pixels."""
    out = []
    for image in np.asarray(images):
        weight = np.clip((image.mean(-1) - 0.2) / 0.5, 0, 1)  # partial pixels count in part
        rows, cols = np.indices(weight.shape)
        area = weight.sum()
        out.append((np.array([(weight * (cols + 0.5)).sum(), (weight * (rows + 0.5)).sum()]) / area, area))
    return out


def render_frames_of(scene, frames, size_px=SIZE):
    azimuth, distance = geometry.orbit_state(np.asarray(frames))
    return render_orbit(jax.tree.map(jnp.asarray, scene), azimuth, distance, size_px=size_px, supersample=2)


@pytest.fixture(scope="module")
def all_frames_of_origin_marker():
    return render_frames_of(flat_scene(), np.arange(1, 55))


def test_target_centre_projects_to_image_centre(all_frames_of_origin_marker):
    for frame, (centroid, area) in zip(range(1, 55), bright_pixels(all_frames_of_origin_marker)):
        assert area > 1
        np.testing.assert_allclose(centroid, [SIZE / 2, SIZE / 2], atol=0.3, err_msg=f"frame {frame}")


def test_ground_point_moves_as_the_camera_predicts():
    point = np.array([30.0, -20.0, 0.0])
    frames = np.array([1, 7, 19, 33, 54])
    images = render_frames_of(flat_scene(marker_centre_m=point[:2]), frames)
    K = geometry.camera_intrinsics(SIZE, SIZE)
    for frame, (centroid, _) in zip(frames, bright_pixels(images)):
        position, rotation = geometry.camera_pose(*geometry.orbit_state(frame))
        expected, _ = geometry.project(point, position, rotation, K)
        np.testing.assert_allclose(centroid, expected, atol=0.4, err_msg=f"frame {frame}")


def test_same_azimuth_closer_camera_zooms_in():
    # frames 2 and 20 are 90 steps apart: 360 deg, the same azimuth, 254 m and 209 m away
    assert float(geometry.pair_label(2, 20)[0]) == 0.0
    scene = flat_scene(marker_half_m=12.0)
    (c_far, area_far), (c_near, area_near) = bright_pixels(render_frames_of(scene, [2, 20]))
    distance_far, distance_near = float(geometry.orbit_state(2)[1]), float(geometry.orbit_state(20)[1])
    np.testing.assert_allclose(c_far, c_near, atol=0.3)  # same direction: the marker stays put
    assert area_near / area_far == pytest.approx((distance_far / distance_near) ** 2, rel=0.03)


def test_same_seed_same_images_different_seed_different_scene():
    a, b = generate_scene(5, "redbrick", SMALL), generate_scene(5, "redbrick", SMALL)
    for field_a, field_b in zip(a, b):
        np.testing.assert_array_equal(field_a, field_b)
    other = generate_scene(6, "redbrick", SMALL)
    assert not np.array_equal(a.height_m, other.height_m)
    images_a = world.render_frames(a, [1, 30], 32)
    images_b = world.render_frames(b, [1, 30], 32)
    images_other = world.render_frames(other, [1, 30], 32)
    assert all(np.array_equal(images_a[f], images_b[f]) for f in (1, 30))
    assert not np.array_equal(images_a[1], images_other[1])


@pytest.mark.parametrize("style", sorted(STYLES))
def test_scene_content(style):
    scene = generate_scene(11, style, SceneConfig(extent_m=384))
    n = scene.height_m.shape[0]
    buildings = scene.window > 0
    heights = scene.height_m[buildings]
    assert buildings.mean() > 0.02
    assert heights.min() < 10 and heights.max() > 15  # a few metres to tens of metres
    centre = scene.height_m[n // 2 - 20:n // 2 + 20, n // 2 - 20:n // 2 + 20]
    assert (scene.window[n // 2 - 20:n // 2 + 20, n // 2 - 20:n // 2 + 20] > 0).any() and centre.max() > 3
    trees = (scene.height_m > 0) & ~buildings & (scene.height_m > 5)
    assert trees.any()
    assert np.all(scene.shadow_m >= 0) and (scene.height_m < scene.shadow_m - 0.05).any()  # cast shadows
    assert 0 <= scene.top_rgb.min() and scene.top_rgb.max() <= 1


def test_styles_differ():
    lawns = {name: generate_scene(2, name, SMALL).top_rgb[0, 0] for name in ("redbrick", "desert")}
    assert not np.allclose(lawns["redbrick"], lawns["desert"], atol=0.05)


def test_synth_split_writes_checkable_resumable_data(tmp_path):
    counts = world.synth_split(tmp_path, buildings=2, split="train", size_px=32, config=SMALL, progress=False)
    assert counts == {"written": 2, "skipped": 0}
    reports = check_data(tmp_path, progress=False)
    assert [(r.split, r.buildings, r.images, r.pairs, r.errors) for r in reports] == [("train", 2, 108, 5832, [])]
    assert reports[0].image_sizes == {(32, 32): 108}
    bid = world.building_id(0, 0)
    record = json.loads((tmp_path / "train_tour" / bid / "scene.json").read_text())
    assert record["style"] in ("redbrick", "modern") and record["size_px"] == 32
    # resumable: a second run renders nothing and touches nothing
    stamp = (tmp_path / "train" / bid).stat().st_mtime_ns
    assert world.synth_split(tmp_path, buildings=3, split="train", size_px=32, config=SMALL, progress=False) == \
        {"written": 1, "skipped": 2}
    assert (tmp_path / "train" / bid).stat().st_mtime_ns == stamp
    from dreamnav_jax.errors import UserError

    with pytest.raises(UserError, match="rendered at 32 px, not 48"):  # no silent mix of sizes
        world.synth_split(tmp_path, buildings=3, split="train", size_px=48, config=SMALL, progress=False)
    # any view can be rendered again from scene.json
    scene, record = world.load_scene(tmp_path / "train_tour" / bid / "scene.json")
    again = world.render_frames(scene, [7], 32)[7]
    written = dataset.load_image(tmp_path / "train_tour" / bid / "image-07.jpeg")
    assert np.abs(again.astype(int) - written.astype(int)).mean() < 4  # JPEG loss only


def test_synth_masked_test_split(tmp_path):
    world.synth_split(tmp_path, buildings=1, split="test", size_px=32, masked=True, config=SMALL, progress=False)
    assert sorted(r.split for r in check_data(tmp_path, progress=False) if not r.errors) == ["test", "test_labelled"]
    index = dataset.load_index(tmp_path, "test", progress=False)
    gt, frames = dataset.load_labels(index)
    assert len(index) == 2916 and not index.labelled
    labelled = dataset.load_index(tmp_path, "test_labelled", progress=False)
    assert json.loads((tmp_path / "test_labelled_tour" / world.building_id(0, 0) / "scene.json").read_text())["style"] \
        in ("garden", "desert")  # unseen campuses
    np.testing.assert_array_equal(np.sort(gt[:, 0]), np.sort(labelled.heading_deg))


def test_bad_synth_arguments(tmp_path):
    from dreamnav_jax.errors import UserError

    with pytest.raises(UserError, match="--style"):
        world.synth_split(tmp_path, buildings=1, style="baroque")
    with pytest.raises(UserError, match="--buildings"):
        world.synth_split(tmp_path, buildings=0)


def test_to_uint8_rounds():
    assert to_uint8(jnp.array([0.0, 0.5, 1.0, 1.5])).tolist() == [0, 128, 255, 255]


def test_empty_space_skipping_changes_nothing():
    scene = jax.tree.map(jnp.asarray, generate_scene(4, "modern", SMALL))
    position, rotation = geometry.camera_pose(*geometry.orbit_state(30))
    from dreamnav_jax.synth.render import render

    every_cell = render(scene, position, rotation, size_px=32, tile_cells=1)
    skipping = render(scene, position, rotation, size_px=32, tile_cells=8)
    np.testing.assert_array_equal(np.asarray(skipping), np.asarray(every_cell))
    assert float(jnp.std(skipping)) > 0.02  # a real picture, not a blank


def test_off_orbit_pose_sees_what_it_looks_at():
    from dreamnav_jax.synth.render import render

    aim = np.array([10.0, -5.0, 0.0])
    position = np.array([-40.0, 60.0, 80.0])
    rotation = geometry.look_at(position, aim)
    image = render(jax.tree.map(jnp.asarray, flat_scene(marker_centre_m=aim[:2])), jnp.asarray(position),
                   jnp.asarray(rotation, jnp.float32), size_px=SIZE, supersample=2)
    (centroid, area), = bright_pixels(image[None])
    assert area > 4
    np.testing.assert_allclose(centroid, [SIZE / 2, SIZE / 2], atol=0.3)


def test_texture_hash_varies_on_negative_coordinates():
    from dreamnav_jax.synth.render import _hash01

    values = _hash01(jnp.arange(-20.0, 0.0), jnp.full(20, -7.0), 1)
    assert len(np.unique(np.asarray(values))) > 15  # grain everywhere, not only where x, y > 0
