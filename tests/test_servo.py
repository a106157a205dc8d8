"""Closed-loop servoing: the loop's bookkeeping with scripted policies on real renders of a tiny synthetic split,
what the policies are shown, noise, clipping and bad input. (The trained policies run in the demo's test.)"""

import dataclasses
import shutil

import numpy as np
import pytest

from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import dataset, geometry, image_files
from dreamnav_jax.servo import ServoConfig, as_captured, run_episodes, servo
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

SIZE_PX = 32


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """A labelled test split of one building with its scene file, and the servo's inputs for 3 episodes."""
    root = tmp_path_factory.mktemp("servo")
    world.synth_split(root, buildings=1, split="test", size_px=SIZE_PX, masked=True, seed=1,
                      config=SceneConfig(extent_m=128), progress=False)
    index = dataset.load_index(root, "test_labelled", progress=False)
    rows = np.flatnonzero((index.frame_a == 3) & np.isin(index.frame_b, [5, 20, 40]))
    scene, record = world.load_scene(root / "test_labelled_tour" / index.buildings[0] / world.SCENE_FILE)
    start = np.stack(geometry.orbit_state(index.frame_a[rows]), axis=1).astype(np.float64)
    target = np.stack(geometry.orbit_state(index.frame_b[rows]), axis=1).astype(np.float64)
    return {"root": root, "index": index, "rows": rows, "scenes": {0: world.to_device(scene)},
            "supersample": {0: int(record["supersample"])}, "start": start, "target": target,
            "building": np.zeros(len(rows), int)}


def config(root, **changes) -> ServoConfig:
    base = ServoConfig(name="servo", data_root=str(root), coarse=TrainConfig(name="c", data_root=str(root)),
                       coarse_workdir="unused", policies=("stage1",), max_steps=3, batch=2)
    return dataclasses.replace(base, **changes)


class Scripted:
    """A policy that knows the world: it tracks the state by replaying its own (noise-free) actions and returns
    `fraction` of the remaining action; it records the views it was shown."""

    def __init__(self, start, target, fraction):
        self.state, self.target, self.fraction, self.views = start.copy(), target, fraction, []

    def __call__(self, policy, views, episodes, key):
        self.views.append(views)
        remaining = self.target[episodes] - self.state[episodes]
        remaining[:, 0] = geometry.wrap180(remaining[:, 0])
        action = self.fraction * remaining
        self.state[episodes] += action
        return action.astype(np.float32)


def _run(split, policy, **changes):
    return run_episodes(config(split["root"], **changes), "stage1", policy, split["scenes"], split["building"],
                        split["start"], SIZE_PX, split["supersample"], progress=False)


def test_the_policy_sees_the_datas_own_images_at_the_start(split):
    policy = Scripted(split["start"], split["target"], 1.0)
    _run(split, policy, max_steps=1)
    index = split["index"]
    stored = np.stack([image_files.load_image(index.image_path(int(i))) for i in index.image_a[split["rows"]]])
    diff = np.abs(policy.views[0].astype(int) - stored.astype(int))
    assert diff.mean() < 0.5 and diff.max() <= 16  # the same render and JPEG encoding, up to the batch's float noise
    # and the JPEG round trip is what closes the gap: the raw render differs more
    raw = np.asarray(np.round(np.clip(np.asarray(world.render_orbit(
        split["scenes"][0], split["start"][:, 0], split["start"][:, 1], size_px=SIZE_PX)), 0, 1) * 255), np.uint8)
    assert np.abs(raw.astype(int) - stored.astype(int)).mean() > diff.mean()
    np.testing.assert_array_equal(as_captured(stored[:1]).shape, stored[:1].shape)


def test_an_exact_policy_arrives_in_one_step_and_stops_on_the_next(split):
    run = _run(split, Scripted(split["start"], split["target"], 1.0))
    np.testing.assert_allclose(geometry.wrap180(run["states"][1, :, 0] - split["target"][:, 0]), 0, atol=1e-4)
    np.testing.assert_allclose(run["states"][1, :, 1], split["target"][:, 1], atol=1e-4)
    assert run["steps"].tolist() == [2, 2, 2] and run["stopped"].all()  # the zero action ends each episode
    np.testing.assert_array_equal(run["states"][2], run["states"][3])  # nothing moves after the stop


def test_a_halving_policy_closes_the_gap_geometrically_until_the_step_limit(split):
    run = _run(split, Scripted(split["start"], split["target"], 0.5), max_steps=3, stop_heading_deg=1e-6,
               stop_range_m=1e-6)
    gap = split["target"] - split["start"]
    gap[:, 0] = geometry.wrap180(gap[:, 0])
    for k in range(4):
        np.testing.assert_allclose(run["states"][k], split["start"] + (1 - 0.5 ** k) * gap, atol=1e-4)
    assert run["steps"].tolist() == [3, 3, 3] and not run["stopped"].any()


def test_actuator_noise_moves_the_drone_off_the_commanded_path(split):
    quiet = _run(split, Scripted(split["start"], split["target"], 0.5), max_steps=1)
    noisy = _run(split, Scripted(split["start"], split["target"], 0.5), max_steps=1, noise_heading_deg=2.0,
                 noise_range_m=1.0)
    offset = noisy["states"][1] - quiet["states"][1]
    assert np.all(offset != 0) and np.all(np.abs(offset) < [10.0, 5.0])


def test_distances_are_clipped_to_where_the_camera_stays_above_the_scene(split):
    class Away:
        def __call__(self, policy, views, episodes, key):
            return np.tile(np.float32([0.0, 500.0]), (len(episodes), 1))

    run = _run(split, Away(), max_steps=2)
    assert np.all(run["states"][1:, :, 1] == config(split["root"]).max_distance_m)


def test_a_non_finite_action_is_an_error_naming_the_episode_not_a_stop(split):
    class Broken(Scripted):  # a diverged model: exact, but NaN for the second episode on the second step
        def __call__(self, policy, views, episodes, key):
            action = super().__call__(policy, views, episodes, key)
            if len(self.views) == 2:
                action[list(episodes).index(1), 1] = np.nan
            return action

    with pytest.raises(UserError, match=r"policy 'stage1' gave a non-finite action .* at step 2 of episode 1 "):
        _run(split, Broken(split["start"], split["target"], 0.5), max_steps=3, stop_heading_deg=1e-6,
             stop_range_m=1e-6)


def test_bad_configs_and_splits_without_scenes_are_refused(split, tmp_path):
    with pytest.raises(UserError, match="not 'geometric'"):
        config(split["root"], policies=("stage2",))
    with pytest.raises(UserError, match="needs world"):
        config(split["root"], policies=("stage1+imagine/grid",))
    with pytest.raises(UserError, match="lattice|not 'geometric'"):
        config(split["root"], policies=("stage1+denoise/lattice",))
    with pytest.raises(UserError, match="not 'geometric'"):
        config(split["root"], policies=("stage1+warp/top9",))  # the warp needs a protocol frame as the source
    with pytest.raises(UserError, match="not 'geometric'"):
        config(split["root"], policies=("stage1+warp-gain/mix9",))
    for policy in ("stage1+denoise/top9:posterior", "stage1+denoise/mix9:posterior"):  # mix<K>: parsed as top<K> is
        with pytest.raises(UserError, match="needs likelihood_weight > 0"):
            config(split["root"], policies=(policy,))
    with pytest.raises(UserError, match="needs world"):
        config(split["root"], policies=("stage1+denoise/top9:posterior",), likelihood_weight=10.0)
    root = tmp_path / "data"
    shutil.copytree(split["root"], root)
    scene_file = next((root / "test_labelled_tour").glob(f"*/{world.SCENE_FILE}"))
    scene_file.unlink()
    with pytest.raises(UserError, match=str(scene_file.name)):
        servo(config(root), tmp_path / "out", progress=False)
    with pytest.raises(UserError, match="labelled split"):
        servo(config(root, split="test"), tmp_path / "out", progress=False)


def test_the_chosen_policy_is_run_at_the_scorer_settings_refine_eval_chose(tmp_path):
    """`demo_rows.servo_choice_config`: the loop runs the held-out pairs' best method with every scorer setting and
    weight refine-eval chose (read back from its JSON record), not the config's own."""
    import json

    from dreamnav_jax.demo_rows import servo_choice_config
    from dreamnav_jax.refine.autoencoder import VAETrainConfig
    from dreamnav_jax.refine.train import WorldTrainConfig

    held_out = lambda sr, err: {"sr_polar": sr, "mean_polar_error_m": err, "pairs": 48}  # noqa: E731
    choices = json.loads(json.dumps({  # as refine-<split>.json holds them
        "denoise_space": {"value": "x0"}, "denoise_t_range": {"value": (0.1, 0.7)}, "bidirectional": {"value": True},
        "likelihood_weight denoise/mix54:posterior": {"value": 158.0},
        "predict_method": {"value": "denoise/mix54:posterior",
                           "figures": {"denoise/mix54": held_out(0.9, 4.0), "warp/all": held_out(0.5, 30.0),
                                       "denoise/mix54:posterior": held_out(0.95, 2.0)}}}))
    world = WorldTrainConfig(name="w", data_root="d", vae=VAETrainConfig(name="v", data_root="d"), vae_workdir="v")
    base = config(tmp_path, world=world, world_workdir="unused", denoise_space="eps", denoise_t_range=(0.0, 1.0),
                  bidirectional=False)
    chosen, record = servo_choice_config(base, choices)
    assert record["value"] == "stage1+denoise/mix54:posterior" and "stage1+denoise/mix54:posterior" in chosen.policies
    assert (chosen.denoise_space, chosen.denoise_t_range, chosen.bidirectional) == ("x0", (0.1, 0.7), True)
    assert chosen.likelihood_weight == 158.0
