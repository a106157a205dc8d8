"""Closed-loop visual servoing in the synthetic world: what the paper calls servoing but scores in one step.

    dreamnav servo --config experiments/synth_servo.py [--episodes 24] [--noise-heading-deg 1]

An episode starts at a source frame's orbit pose with a target image (another frame of the same building).
Each step shows the policy the current view and the target, executes its predicted action (heading added
to the azimuth, range to the distance; optionally with Gaussian actuator noise), and renders the new view
with the synthetic world (`synth.render`, `vmap` over the episodes of a building). An action below the stop
thresholds is the episode's last; so is the step limit. An episode succeeds when its final 3-D camera
position is within `success_radius_m` of the target's. The first step alone is the one-step number the
benchmark scores, on the same episodes.

Policies (`ServoConfig.policies`):
  "geometric"          — the training-free baseline (`coarse.homography`), on the same SIFT matches;
  "stage1"             — the Stage I run;
  "stage1+<scorer>/grid" — Stage I refined by the world model over the paper's 3×3 grid, scorer "imagine"
                         (the paper's) or "denoise" (`refine.inference`);
  "stage1+<scorer>/<top<K> | mix<K>>[:posterior]" — past the paper: the K labels Stage I's distribution over the
                         lattice likes best (its lattice head, or a Gaussian around its regression; mix<K>: half of
                         them, then the gain warp's best of the rest), chosen by the scorer alone or
                         by the posterior with `likelihood_weight` (refine-eval's choice on held-out buildings).
                         Its candidates are legal labels; after an off-lattice step the truth is not, so the loop's
                         later steps get the label nearest to it at best. mix<K> fills half its set from the gain
                         warp of the current view (`refine.candidates.mixed_candidates`), which takes the view to
                         be at a protocol frame: so it is while every step is a legal label and the actuator exact,
                         and only approximately after an off-lattice or noisy step.
The "warp" scorer and refine-eval's other lattice sets assume a pair of protocol frames (the source's frame is one of
54), which a closed loop leaves after its first step, so they are not offered here.

The current views are rendered without the data's JPEG encoding and encoded the way the labelled split's images
were (JPEG 95), so the policies see what they saw in training. Distances are clipped to
[`min_distance_m`, `max_distance_m`], where the orbit model's camera stays above the scene.
Writes `<workdir>/servo-<split>.json`, `.txt` (the table) and `.png` (trajectories on the scenes' maps).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import numpy as np

from dreamnav_jax import config as config_lib
from dreamnav_jax.batches import padded_chunks
from dreamnav_jax.coarse.train import TrainConfig
from dreamnav_jax.data.images import resize_images
from dreamnav_jax.errors import UserError, check_fields
from dreamnav_jax.fileio import map_threads, write_text_atomic
from dreamnav_jax.pairuav import dataset, geometry, image_files, splits
from dreamnav_jax.refine.train import WorldTrainConfig
from dreamnav_jax.servo_report import format_servo, plot_trajectories

REFINED_PREFIX = "stage1+"
REFINE_SCORERS = ("imagine", "denoise")
CAPTURE_QUALITY = 95  # the labelled layout's JPEG quality (`layout.write_building`)


@dataclasses.dataclass(frozen=True)
class ServoConfig:
    name: str
    data_root: str
    coarse: TrainConfig  # Stage I's experiment
    coarse_workdir: str
    world: WorldTrainConfig | None = None  # the world model's experiment, for the "stage1+..." policies
    world_workdir: str | None = None
    split: str = "test_labelled"  # labelled, with the synthetic world's scene files
    policies: tuple = ("geometric", "stage1", "stage1+imagine/grid")
    episodes: int = 24
    max_steps: int = 5
    stop_heading_deg: float = 4.0  # one orbit step's heading
    stop_range_m: float = 2.0
    noise_heading_deg: float = 0.0  # actuator noise (standard deviations), per executed action
    noise_range_m: float = 0.0
    success_radius_m: float = 10.0  # the benchmark's SR 3-D radius
    min_distance_m: float = 60.0
    max_distance_m: float = 400.0
    # the scorer's settings, under refine-eval's names (`refine.pipeline.ScorerSettings`): a ":posterior" policy's
    # weight scales scores computed as refine-eval computed those it was chosen on only when these are refine-eval's
    ddim_steps: int = 20
    eta: float = 0.0
    denoise_draws: int = 8
    denoise_t_range: tuple = (0.0, 1.0)
    denoise_space: str = "eps"
    bidirectional: bool = False
    prune_keep: int = 0
    prune_draws: int = 0
    batch: int = 8  # episodes per compiled policy call (padded)
    likelihood_weight: float | None = None  # the ":posterior" policies' weight (refine-eval's `likelihood_weight`)
    combine_weight: float | None = None  # a sum of two scorers' second weight (refine-eval's `combine_weight`)
    prior: str = "auto"  # the top<K> / mix<K> policies' distribution over the labels, as refine-eval's `prior`
    seed: int = 0
    trajectories: int = 4  # episodes drawn on the map

    def __post_init__(self):
        check_fields(self, type(self).__name__)
        for policy in self.policies:
            if policy in ("geometric", "stage1"):
                continue
            if parse_policy(policy).posterior and not (self.likelihood_weight is not None and self.likelihood_weight > 0):
                raise UserError(f"ServoConfig.policies: {policy!r} needs likelihood_weight > 0 (the posterior's "
                                "weight refine-eval chose on held-out buildings), not "
                                f"{self.likelihood_weight}")
            if parse_policy(policy).combined and self.combine_weight is None:
                raise UserError(f"ServoConfig.policies: {policy!r} sums two scorers and needs combine_weight (the "
                                "second's weight refine-eval chose on held-out buildings)")
            if self.world is None or self.world_workdir is None:
                raise UserError(f"ServoConfig.policies: {policy!r} needs world and world_workdir")
        from dreamnav_jax.refine.pipeline import ScorerSettings
        from dreamnav_jax.refine.posterior import PRIORS

        ScorerSettings.of(self).check("ServoConfig")
        if self.prior not in PRIORS:
            raise UserError(f"ServoConfig.prior={self.prior!r} is not one of {PRIORS}")
        if self.episodes < 1 or self.max_steps < 1 or self.batch < 1:
            raise UserError(f"ServoConfig: episodes={self.episodes}, max_steps={self.max_steps} and batch="
                            f"{self.batch} must be at least 1")
        if not 0 < self.min_distance_m < self.max_distance_m:
            raise UserError(f"ServoConfig: need 0 < min_distance_m ({self.min_distance_m}) < max_distance_m "
                            f"({self.max_distance_m})")


def parse_policy(policy: str) -> tuple[str, str, int, bool]:
    """The `refine.pipeline.Method` of a "stage1+<scorer>/<grid | top<K> | mix<K>>[:posterior]" policy."""
    from dreamnav_jax.refine.pipeline import parse_method

    try:
        if not policy.startswith(REFINED_PREFIX):
            raise UserError(policy)
        method = parse_method(policy.removeprefix(REFINED_PREFIX))
        if method.parts[0] not in REFINE_SCORERS or method.candidates not in ("grid", "top", "mix"):
            raise UserError(policy)
    except UserError:
        raise UserError(f"ServoConfig.policies: {policy!r} is not 'geometric', 'stage1', 'stage1+<scorer>/grid' or "
                        f"'stage1+<scorer>/<top<K> | mix<K>>[:posterior]' with a scorer in {REFINE_SCORERS} (or one "
                        "of them plus a warp scorer, e.g. denoise+warp-gain)") from None
    return method


def as_captured(images: np.ndarray, quality: int = CAPTURE_QUALITY) -> np.ndarray:
    """RGB uint8 images (N, H, W, 3) through the JPEG encoding the data's images went through."""
    import cv2

    def one(image):
        ok, buffer = cv2.imencode(".jpeg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
        return cv2.imdecode(buffer, cv2.IMREAD_COLOR)[..., ::-1]

    return np.stack([one(image) for image in images])


def extract(images: np.ndarray, feature_config) -> dict:
    """Padded features of images (N, S, S, 3) as loader-batch arrays: keypoints (N, K, 2), descriptors, valid."""
    from dreamnav_jax.data.features import extract_padded

    results = list(map_threads(lambda image: extract_padded(image, feature_config), list(images),
                               desc="features", progress=False))
    return {"kp": np.stack([r[0] for r in results]), "desc": np.stack([r[1] for r in results]),
            "valid": np.stack([r[3] for r in results])}


class Policies:
    """The policies of a config, as functions (current views (E, S, S, 3) uint8 at the data's size, episode
    indices (E,)) → actions (E, 2) (heading_deg, range_m); targets and their features are prepared once."""

    def __init__(self, config: ServoConfig, targets: np.ndarray, render_px: int):
        import jax.numpy as jnp

        from dreamnav_jax.coarse import homography
        from dreamnav_jax.coarse.fov import camera_hfov, fitted_camera, with_fitted_camera
        from dreamnav_jax.coarse.train import load_trained

        if config.world is not None:  # the camera the world model was trained with, else the fitted one
            config = dataclasses.replace(config, world=with_fitted_camera(config.world))
        self.hfov_deg = (camera_hfov(config.world) if config.world is not None
                         else float(fitted_camera(config.data_root, progress=False)["hfov_deg"]))
        self.config = config
        self.coarse_config = dataclasses.replace(config.coarse, data_root=config.data_root)
        self.feature_size = jnp.asarray([render_px, render_px], jnp.float32)
        self.coarse_fns, self.coarse_params = load_trained(self.coarse_config, config.coarse_workdir, self.feature_size)
        self.targets = targets
        self.target_features = extract(targets, self.coarse_config.features)
        self.targets_coarse = resize_images(targets, self.coarse_config.coarse.image_px)
        self.baseline = homography.GeometricBaseline(render_px, render_px, self.hfov_deg)
        self.world_params = None
        if any(p.startswith(REFINED_PREFIX) for p in config.policies):
            from dreamnav_jax.refine.inference import load_world_params

            world = dataclasses.replace(config.world, data_root=config.data_root,
                                        vae=dataclasses.replace(config.world.vae, data_root=config.data_root))
            self.world_params = load_world_params(world, config.world_workdir)
            self.targets_world = resize_images(targets, self.world_params.image_px)

    def __call__(self, policy: str, views: np.ndarray, episodes: np.ndarray, key) -> np.ndarray:
        features = extract(views, self.coarse_config.features)
        t = self.target_features
        if policy == "geometric":
            from dreamnav_jax.coarse import homography

            pred, _ = homography.predict_features(
                self.baseline, self.coarse_config.coarse.cues, features["kp"], features["desc"], features["valid"],
                t["kp"][episodes], t["desc"][episodes], t["valid"][episodes])
            return pred.astype(np.float32)
        coarse = self._stage1(views, features, episodes)
        if policy == "stage1":
            return coarse
        return self._refined(policy, views, features, episodes, coarse, key)

    def _coarse_batches(self, views, features, episodes):
        """Stage I's batches of the current views (E, S, S, 3) against their episodes' targets: [(chunk, batch)],
        each batch padded to `config.batch` (`batches.padded_chunks`) and its arrays JAX's."""
        import jax.numpy as jnp

        t, current = self.target_features, resize_images(views, self.coarse_config.coarse.image_px)
        out = []
        for chunk, padded in padded_chunks(len(views), self.config.batch):
            e = episodes[padded]
            batch = {"src_rgb": current[padded], "tgt_rgb": self.targets_coarse[e],
                     "kp_src": features["kp"][padded], "desc_src": features["desc"][padded],
                     "valid_src": features["valid"][padded], "kp_tgt": t["kp"][e], "desc_tgt": t["desc"][e],
                     "valid_tgt": t["valid"][e]}
            out.append((chunk, {k: jnp.asarray(v) for k, v in batch.items()}))
        return out

    def _stage1(self, views, features, episodes) -> np.ndarray:
        out = np.zeros((len(views), 2), np.float32)
        for chunk, batch in self._coarse_batches(views, features, episodes):
            heading, range_m = self.coarse_fns.predict(self.coarse_params, batch)
            out[chunk] = np.stack([np.asarray(heading), np.asarray(range_m)], axis=1)[: len(chunk)]
        return out

    def _refined(self, policy, views, features, episodes, coarse, key) -> np.ndarray:
        from dreamnav_jax.refine.pipeline import pair_keys

        return self.refined(policy, views, episodes, pair_keys(key, episodes), features=features, coarse=coarse).action

    def refined(self, policy: str, views: np.ndarray, episodes: np.ndarray, keys, *, features=None, coarse=None):
        """A "stage1+..." policy's `refine.pipeline.Refined` for the current views (E, S, S, 3) uint8 of `episodes`
        (E,), with one PRNG key per episode (E,) (the loop's: `pair_keys(fold_in(key(seed), step), episodes)`)."""
        from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, ScorerSettings

        method = parse_policy(policy)
        features = extract(views, self.coarse_config.features) if features is None else features
        coarse = self._stage1(views, features, episodes) if coarse is None else coarse
        plan = Plan.build(policy.removeprefix(REFINED_PREFIX), ScorerSettings.of(self.config),
                          hfov_deg=self.hfov_deg,
                          likelihood_weight=self.config.likelihood_weight if method.posterior else None,
                          combine_weight=self.config.combine_weight)
        log_prior = self._log_prior(views, features, episodes, coarse) if method.needs_prior else None
        current = resize_images(views, self.world_params.image_px)
        images = np.concatenate([current, self.targets_world])
        pairs = Pairs(images, np.arange(len(views)), len(views) + np.asarray(episodes), coarse, keys, log_prior)
        return Pipeline(plan, self.world_params, batch_pairs=self.config.batch)(pairs)

    @functools.cached_property
    def _sigmas(self) -> tuple[float, float]:
        """Stage I's validation MAEs (heading_deg, range_m), read once: the Gaussian prior's sigmas."""
        from dreamnav_jax.run_log import last_validation

        validation = last_validation(self.config.coarse_workdir)
        return float(validation["mae_heading_deg"]), float(validation["mae_range_m"])

    def _log_prior(self, views, features, episodes, coarse) -> np.ndarray:
        """Stage I's distribution over the 211 labels (E, 211) for the current views: its lattice head, or the
        Gaussian around its regression (`refine.posterior.gaussian_log_prior`, as refine-eval's prior)."""
        from dreamnav_jax.refine.posterior import gaussian_log_prior, resolve_prior

        kind = resolve_prior(self.config.prior, self.coarse_fns.lattice_logprobs is not None, "ServoConfig")
        if kind == "gaussian":
            return gaussian_log_prior(coarse, self._sigmas)
        log_prior = np.zeros((len(views), 211), np.float32)
        for chunk, batch in self._coarse_batches(views, features, episodes):
            log_prior[chunk] = np.asarray(self.coarse_fns.lattice_logprobs(self.coarse_params, batch))[: len(chunk)]
        return log_prior


def run_episodes(config: ServoConfig, policy: str, policies: Policies, scenes: dict, building: np.ndarray,
                 start_state: np.ndarray, render_px: int, supersample: dict, *, captures: dict | None = None,
                 progress: bool = True) -> dict:
    """One policy's closed loop over every episode; returns states (steps + 1, E, 2) (azimuth_deg, distance_m;
    rows past an episode's end repeat its final state), steps (E,), stopped (E,) bool and seconds."""
    import jax
    from tqdm.auto import tqdm

    from dreamnav_jax.synth.render import render_orbit, to_uint8

    n = len(start_state)
    state = start_state.astype(np.float64).copy()
    states, steps = [state.copy()], np.zeros(n, np.int32)
    active, stopped = np.ones(n, bool), np.zeros(n, bool)
    rng = np.random.default_rng(config.seed + 7)
    key = jax.random.key(config.seed)
    started = time.perf_counter()
    for step in tqdm(range(config.max_steps), desc=f"servo {policy}", disable=not progress, leave=False):
        live = np.flatnonzero(active)
        if not len(live):
            states.append(state.copy())
            continue
        views = np.zeros((len(live), render_px, render_px, 3), np.uint8)
        for b in np.unique(building[live]):  # one scene per call, its episodes vmapped in fixed-size chunks
            members = np.flatnonzero(building[live] == b)
            for chunk, padded in padded_chunks(len(members), config.batch):
                s = state[live[members[padded]]]
                images = to_uint8(render_orbit(scenes[b], s[:, 0], s[:, 1], size_px=render_px,
                                               supersample=supersample[b],
                                               capture=None if captures is None else captures[b]))
                views[members[chunk]] = images[: len(chunk)]
        action = policies(policy, as_captured(views), live, jax.random.fold_in(key, step)).astype(np.float64)
        broken = ~np.all(np.isfinite(action), axis=1)
        if broken.any():  # not read as "stop": a NaN model would score as a policy that stops at once
            e = int(live[np.flatnonzero(broken)[0]])
            raise UserError(f"servo: policy {policy!r} gave a non-finite action {action[np.flatnonzero(broken)[0]].tolist()}"
                            f" at step {step + 1} of episode {e} (and {int(broken.sum()) - 1} other episode(s)); its "
                            "model's outputs are not finite (a damaged or diverged checkpoint?)")
        small = (np.abs(action[:, 0]) < config.stop_heading_deg) & (np.abs(action[:, 1]) < config.stop_range_m)
        executed = action + rng.normal(size=action.shape) * [config.noise_heading_deg, config.noise_range_m]
        state[live, 0] += executed[:, 0]
        state[live, 1] = np.clip(state[live, 1] + executed[:, 1], config.min_distance_m, config.max_distance_m)
        steps[live] += 1
        stopped[live[small]] = True
        active[live[small]] = False
        states.append(state.copy())
    return {"states": np.stack(states), "steps": steps, "stopped": stopped, "seconds": time.perf_counter() - started}


def servo(config: ServoConfig, workdir: str | Path, *, progress: bool = True) -> dict:
    """Every policy's closed loop on the same seeded episodes; the table (see the module)."""
    from dreamnav_jax.synth import world

    workdir = Path(workdir)
    index = dataset.load_index(config.data_root, config.split, progress=progress)
    if not index.labelled:
        raise UserError(f"{index.pair_dir}: servo needs a labelled split (the episodes' start and target frames)")
    rows = splits.sample_moving_pairs(index, config.episodes, config.seed)
    tour = Path(config.data_root) / f"{config.split}{dataset.TOUR_SUFFIX}"
    building = index.building[rows]
    scenes, supersample, captures = {}, {}, {}
    for b in np.unique(building):
        path = tour / index.buildings[b] / world.SCENE_FILE
        if not path.is_file():
            raise UserError(f"{path} does not exist: servo renders new views with the synthetic world, so it needs "
                            "a synthetic split with its scene files (a real PairUAV split has none)")
        scene, record = world.load_scene(path)
        scenes[b], supersample[b] = world.to_device(scene), int(record.get("supersample", 1))
        captures[b] = world.load_capture(path, record)
    if len({(c.pitch_deg, c.distance_model) for c in captures.values()}) > 1:
        raise UserError(f"{tour}: the buildings' cameras differ (pitch or distance model); servo measures its errors "
                        "in one camera's 3-D positions")
    camera = next(iter(captures.values())).camera()  # the world's true camera: where the drone really is
    targets = np.stack([image_files.load_image(index.image_path(int(i))) for i in index.image_b[rows]])
    render_px = int(targets.shape[1])
    frame_a, frame_b = index.frame_a[rows], index.frame_b[rows]
    start = np.stack(geometry.orbit_state(frame_a), axis=1).astype(np.float64)
    target_state = np.stack(geometry.orbit_state(frame_b), axis=1).astype(np.float64)
    target_position = geometry.camera_position(target_state[:, 0], target_state[:, 1], **camera)

    from dreamnav_jax.coarse.fov import check_camera, with_fitted_camera

    if config.world is not None:
        config = dataclasses.replace(config, world=with_fitted_camera(config.world))
        if config.world.world.warp_hfov_deg is not None:
            check_camera(config.data_root, config.world.world.warp_hfov_deg, f"the world model of {config.world_workdir}")
    policies = Policies(config, targets, render_px)
    table, runs = {}, {}
    for policy in config.policies:
        run = run_episodes(config, policy, policies, scenes, building, start, render_px, supersample,
                           captures=captures, progress=progress)
        error = np.linalg.norm(geometry.camera_position(run["states"][..., 0], run["states"][..., 1], **camera)
                               - target_position[None], axis=-1)  # (steps + 1, E)
        final, first = error[-1], error[1]
        runs[policy] = {"states": run["states"].tolist(), "error_m": error.tolist(), "steps": run["steps"].tolist()}
        table[policy] = {
            "one_step_success": float(np.mean(first < config.success_radius_m)),
            "one_step_error_m": float(np.mean(first)),
            "closed_loop_success": float(np.mean(final < config.success_radius_m)),
            "final_error_m": float(np.mean(final)),
            "median_final_error_m": float(np.median(final)),
            "mean_steps": float(np.mean(run["steps"])),
            "stopped": float(np.mean(run["stopped"])),
            "seconds_per_episode_step": run["seconds"] / max(1, int(run["steps"].sum())),
        }
    result = {"split": config.split, "episodes": len(rows), "rows": rows.tolist(), "max_steps": config.max_steps,
              "stop": [config.stop_heading_deg, config.stop_range_m],
              "noise": [config.noise_heading_deg, config.noise_range_m], "success_radius_m": config.success_radius_m,
              "start_error_m": float(np.mean(np.linalg.norm(geometry.camera_position(start[:, 0], start[:, 1], **camera)
                                                            - target_position, axis=-1))),
              "buildings": [index.buildings[b] for b in building], "frame_a": frame_a.tolist(),
              "frame_b": frame_b.tolist(), "table": table, "runs": runs}
    text = format_servo(result)
    workdir.mkdir(parents=True, exist_ok=True)
    config_lib.write_record(workdir, config)  # so that `servo --workdir` alone can run it again
    write_text_atomic(workdir / f"servo-{config.split}.json", json.dumps(result) + "\n")
    write_text_atomic(workdir / f"servo-{config.split}.txt", text + "\n")
    print(text)
    if config.trajectories:
        plot_trajectories(result, scenes, index, workdir / f"servo-{config.split}.png",
                          count=config.trajectories)
    print(f"wrote {workdir}/servo-{config.split}.json, .txt and .png")
    return result


