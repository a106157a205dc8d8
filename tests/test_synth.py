"""The synthetic world: geometry of the renderer, determinism, scene content, and the written split."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.pairuav import dataset, geometry, image_files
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
    K = geometry.camera_intrinsics(SIZE, SIZE, geometry.HFOV_DEG)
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
    written = image_files.load_image(tmp_path / "train_tour" / bid / "image-07.jpeg")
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


HARDER = dict(height_scale=2.5, tower_share=0.3, tree_height_m=(5.0, 25.0))


def test_the_harder_worlds_options_reach_scene_json_round_trip_and_check_data_says_them(tmp_path):
    from dreamnav_jax.errors import UserError
    from dreamnav_jax.synth.capture import Capture

    config = SceneConfig(extent_m=128, **HARDER)
    capture = Capture(hfov_deg=50.0, distance_model="altitude", exposure_sigma=0.2, white_balance_sigma=0.05,
                      pose_heading_sigma_deg=1.0, pose_range_sigma_m=2.0, test_quality=60)
    world.synth_split(tmp_path, buildings=1, split="test", size_px=32, masked=True, config=config, capture=capture,
                      progress=False)
    path = tmp_path / "test_labelled_tour" / world.building_id(0, 0) / world.SCENE_FILE
    scene, record = world.load_scene(path)
    assert record["scene_options"] == {"height_scale": 2.5, "tower_share": 0.3, "tree_height_m": [5.0, 25.0]}
    assert world.load_capture(path, record) == capture
    # the scene read back is the one rendered: the frames render again from it (JPEG loss only)
    again = world.render_frames(scene, [7], 32, capture=capture, scene_seed=record["seed"])[7]
    written = image_files.load_image(path.parent / "image-07.jpeg")
    assert np.abs(again.astype(int) - written.astype(int)).mean() < 4
    text = "\n".join(line for r in check_data(tmp_path, progress=False) for line in [str(r.worlds)])
    assert '"hfov_deg": 50.0' in text and '"height_scale": 2.5' in text and '"distance_model": "altitude"' in text
    # resuming with another world is refused, naming both
    with pytest.raises(UserError, match="rendered with scene_options .* not"):
        world.synth_split(tmp_path, buildings=2, split="test_labelled", size_px=32, config=SceneConfig(extent_m=128),
                          capture=capture, progress=False)
    # a damaged record names the file and the field
    record["capture"]["hfov_deg"] = 150
    path.write_text(json.dumps(record))
    with pytest.raises(UserError, match=r"scene\.json: Capture\.hfov_deg = 150 is not in \(10, 120\)"):
        world.load_scene(path)


@pytest.mark.parametrize("style", ["redbrick", "modern"])
def test_the_height_scale_raises_the_buildings_and_nothing_else(style):
    protocol = generate_scene(11, style)
    taller = generate_scene(11, style, SceneConfig(height_scale=2.5))
    building = protocol.window > 0  # façade cells: the buildings' (trees and cars have none)
    assert building.sum() > 1000
    assert np.all(taller.height_m[building] > protocol.height_m[building] + 1.0)
    np.testing.assert_array_equal(taller.height_m[~building], protocol.height_m[~building])  # the same campus
    towers = generate_scene(11, style, SceneConfig(tower_share=1.0))  # every block's building a tower
    assert np.percentile(towers.height_m[building], 99) > 2 * np.percentile(protocol.height_m[building], 99)


def test_a_capture_moves_and_relights_each_frame_the_same_way_every_time():
    from dreamnav_jax.synth.capture import Capture, frame_gains, frame_states

    frames = np.arange(1, 55)
    nominal = geometry.orbit_state(frames)
    assert all(np.array_equal(a, b) for a, b in zip(frame_states(Capture(), 3, frames), nominal))
    assert np.all(frame_gains(Capture(), 3, frames) == 1.0)
    noisy = Capture(pose_heading_sigma_deg=1.5, pose_range_sigma_m=2.0, exposure_sigma=0.2, white_balance_sigma=0.05)
    azimuth, distance = frame_states(noisy, 3, frames)
    # per frame, about the nominal orbit with the asked spread, drawn from (scene, frame) alone
    assert 0.8 < np.std(azimuth - nominal[0]) / 1.5 < 1.25 and 0.8 < np.std(distance - nominal[1]) / 2.0 < 1.25
    np.testing.assert_array_equal(frame_states(noisy, 3, frames[::-1])[0], azimuth[::-1])
    assert not np.allclose(frame_states(noisy, 4, frames)[0], azimuth)
    gains = frame_gains(noisy, 3, frames)
    assert 0.12 < np.std(np.log(gains).mean(axis=1)) < 0.3  # the exposure, about exp(0.2 · N(0, 1))
    assert np.std(np.log(gains) - np.log(gains).mean(axis=1, keepdims=True)) > 0.02  # and the white balance
    # a frame is rendered where the capture put it, then scaled by its gains
    scene = generate_scene(3, "garden", SMALL)
    image = world.render_frames(scene, [9], 32, capture=noisy, scene_seed=3)[9]
    direct = render_orbit(world.to_device(scene), azimuth[8:9], distance[8:9], size_px=32, capture=noisy)
    differ = np.abs(image.astype(int) - to_uint8(np.asarray(direct) * gains[8])[0].astype(int)) > 1
    assert differ.mean() < 0.01  # another batch shape: a ray grazing a cell's edge may hit its neighbour


def test_the_capture_camera_is_the_one_the_warp_needs():
    """A flat world seen by a 50° camera: the protocol's warp maps one frame onto another best with 50°."""
    from dreamnav_jax.pairuav import warp
    from dreamnav_jax.synth.capture import Capture

    scene = flat_scene(marker_centre_m=(30.0, -20.0), marker_half_m=6.0, extent_m=160)
    capture = Capture(hfov_deg=50.0)
    a, b = world.render_frames(scene, [20, 24], 64, capture=capture).values()
    heading, range_m = geometry.pair_label(20, 24)
    distance = geometry.orbit_state(20)[1]
    errors = {}
    for hfov in (40.0, 45.0, 50.0, 55.0, 60.0):
        warped, valid = warp.warp_image(jnp.asarray(a, jnp.float32) / 255, heading, range_m, distance, hfov_deg=hfov)
        errors[hfov] = float(np.sum(np.asarray(valid)[..., None] * (np.asarray(warped) - b / 255) ** 2)
                             / max(float(np.sum(valid)), 1))
    assert min(errors, key=errors.get) == 50.0, errors


def test_world_options_out_of_range_are_one_line_naming_them(tmp_path, capsys):
    from dreamnav_jax import cli

    for setting, message in (("hfov_deg=130", "Capture.hfov_deg = 130 is not in (10, 120)"),
                             ("height_scale=-1", "SceneConfig.height_scale = -1 is not in (0, 10]"),
                             ("tree_height_m=30,10", "SceneConfig.tree_height_m"),
                             ("distance_model=sideways", "Capture.distance_model = 'sideways'"),
                             ("height_scale=tall", "--world"), ("colour=red", "--world 'colour=red' is not FIELD=VALUE")):
        assert cli.main(["synth", "--out", str(tmp_path / "x"), "--buildings", "1", "--world", setting, "--quiet"]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (setting, err)
    assert not (tmp_path / "x").exists()


def test_the_fit_recovers_a_cameras_field_of_view_from_a_harder_worlds_training_pairs(tmp_path):
    """The renderer's camera (50°, the distance read as the altitude), never told to the fit, recovered from labelled
    pairs of the harder world (towers, tall trees, auto exposure, pose noise); the warp with the fitted camera is the
    warp with the true one. The epipolar fit is not pulled low by the towers' parallax (the photometric fit it
    replaced was 2.1° low on this world at 64 px and on the demo's harder world at 54°).

    At this scale (2 buildings, 96 px, 512 pairs) the fit is coarser than at the demo's (within 0.1° at 256 px on 8):
    measured 51.05° at XLA's default compile level and 50.84° at LLVM's level 0, 49.83° without the pose noise, and
    49.0° with 1,024 pairs. At 64 px it scattered from 45.6° to 50.3° over seeds and pair counts, too coarse for a
    bound that tells the fit from the photometric one."""
    from dreamnav_jax.coarse.fov import check_camera, fitted_camera
    from dreamnav_jax.errors import UserError
    from dreamnav_jax.pairuav import warp
    from dreamnav_jax.synth.capture import WORLD_PRESETS

    scene_config, capture = WORLD_PRESETS["harder"]
    capture = dataclasses.replace(capture, hfov_deg=50.0)
    world.synth_split(tmp_path, buildings=2, split="train", size_px=96,
                      config=dataclasses.replace(scene_config, extent_m=256), capture=capture, progress=False)
    fit = fitted_camera(tmp_path, "train", pairs=512, progress=False)
    assert abs(fit["hfov_deg"] - 50.0) < 1.5, fit["hfov_deg"]
    assert fitted_camera(tmp_path, "train", pairs=512, progress=False) == fit  # kept beside the data
    # a run of another camera is named, with both values
    check_camera(tmp_path, fit["hfov_deg"] + 0.5, "the world model of runs/x")
    with pytest.raises(UserError, match=rf"runs/x assumes a 60.00 deg field of view, but the camera fitted on .* has "
                                        rf"{fit['hfov_deg']:.2f} deg"):
        check_camera(tmp_path, 60.0, "the world model of runs/x")
    assert fit["pairs"] == 512 and "not identifiable" in fit["distance_model"]
    index = dataset.load_index(tmp_path, "train", progress=False)
    row = int(np.flatnonzero((index.frame_a == 20) & (index.frame_b == 23))[0])
    source = image_files.load_image(index.image_path(int(index.image_a[row]))).astype(np.float32) / 255
    distance = geometry.orbit_state(20)[1]
    fitted, valid_fit = warp.warp_image(source, index.heading_deg[row], index.range_m[row], distance,
                                        hfov_deg=fit["hfov_deg"])
    true, valid_true = warp.warp_image(source, index.heading_deg[row], index.range_m[row], distance, hfov_deg=50.0)
    both = (np.asarray(valid_fit) * np.asarray(valid_true)) > 0
    assert both.mean() > 0.5 and np.abs(np.asarray(fitted) - np.asarray(true))[both].mean() < 0.02


def test_the_oracles_views_rendered_at_a_smaller_size_are_the_datas_view_resized(tmp_path):
    """refine-eval's `oracle_px`: the true views rendered at another size than the data's and resized to the world
    model's are the same scene at the same pose (the data's own image, resized), and unlike a turned pose's."""
    import cv2

    from dreamnav_jax.refine.fidelity import true_views

    world.synth_split(tmp_path, buildings=1, split="test_labelled", size_px=96, config=SMALL, progress=False)
    index = dataset.load_index(tmp_path, "test_labelled", progress=False)
    building, frame = index.buildings[0], 20
    pair = int(np.flatnonzero((index.building == 0) & (index.frame_a == frame))[0])
    data = cv2.resize(np.asarray(image_files.load_image(index.image_path(int(index.image_a[pair])))), (24, 24),
                      interpolation=cv2.INTER_AREA).astype(int)
    actions = np.array([[0.0, 0.0], [30.0, 0.0]], np.float32)
    at_data_size, smaller = (true_views(tmp_path, "test_labelled", building, frame, actions, size_px, 24).astype(int)
                             for size_px in (96, 48))
    assert at_data_size.shape == smaller.shape == (2, 24, 24, 3)
    assert np.abs(at_data_size[0] - data).mean() < 3  # JPEG's loss only
    assert np.abs(smaller[0] - data).mean() < 6  # fewer samples of each output pixel
    assert np.abs(smaller[1] - data).mean() > 3 * np.abs(smaller[0] - data).mean()
