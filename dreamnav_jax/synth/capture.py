"""How the synthetic world's frames are captured: the camera, the light of each frame, the pose noise of a flight and
the compression of the masked test split.

The defaults are the protocol's stand-in (`pairuav.geometry`: 60° field of view, pitch 45°, the slant distance; every
frame exactly on the orbit, one exposure for a flight). Real renders give none of that for free: their field of view
is not published, a flight's auto exposure and white balance drift frame to frame, and a planned path is flown
within a metre or two and a degree or two. `Capture` makes each of these an option of a data set, recorded in every
building's `scene.json`; the pipeline is never told them (the camera is fitted from training pairs), and the labels
stay the protocol's nominal ones, as on the real data.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.pairuav.warp import MAX_HFOV_DEG, MIN_HFOV_DEG

DISTANCE_MODELS = ("slant", "altitude")


@dataclasses.dataclass(frozen=True)
class Capture:
    hfov_deg: float = geometry.HFOV_DEG  # the renderer's horizontal field of view
    pitch_deg: float = geometry.PITCH_DEG  # below the horizon
    distance_model: str = geometry.DISTANCE_MODEL  # what the orbit's distance measures: "slant" or "altitude"
    exposure_sigma: float = 0.0  # per-frame log-gain of the whole image (auto exposure), standard deviation
    white_balance_sigma: float = 0.0  # per-frame, per-channel log-gain (auto white balance), standard deviation
    pose_heading_sigma_deg: float = 0.0  # per-frame azimuth off the nominal orbit, standard deviation
    pose_range_sigma_m: float = 0.0  # per-frame distance off the nominal orbit, standard deviation
    test_quality: int = 90  # the masked test split's WebP quality (the benchmark ships WebP test images)

    def __post_init__(self):
        checks = (("hfov_deg", MIN_HFOV_DEG < self.hfov_deg < MAX_HFOV_DEG, f"in ({MIN_HFOV_DEG:.0f}, "
                   f"{MAX_HFOV_DEG:.0f}) degrees"),
                  ("pitch_deg", 15.0 <= self.pitch_deg <= 80.0, "in [15, 80] degrees below the horizon"),
                  ("distance_model", self.distance_model in DISTANCE_MODELS, f"one of {DISTANCE_MODELS}"),
                  ("exposure_sigma", 0.0 <= self.exposure_sigma <= 1.0, "in [0, 1]"),
                  ("white_balance_sigma", 0.0 <= self.white_balance_sigma <= 0.5, "in [0, 0.5]"),
                  ("pose_heading_sigma_deg", 0.0 <= self.pose_heading_sigma_deg <= 10.0, "in [0, 10] degrees"),
                  ("pose_range_sigma_m", 0.0 <= self.pose_range_sigma_m <= 20.0, "in [0, 20] m"),
                  ("test_quality", isinstance(self.test_quality, int) and 1 <= self.test_quality <= 100,
                   "an integer in [1, 100]"))
        for name, ok, want in checks:
            value = getattr(self, name)
            if isinstance(value, bool) or not ok:
                raise UserError(f"Capture.{name} = {value!r} is not {want}")

    def as_record(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_record(cls, record: dict | None, where: str) -> Capture:
        """The capture of a `scene.json`'s "capture" object (absent: the protocol's defaults, as every data set written
        before it was recorded); a UserError naming `where` and the field that is wrong."""
        if record is None:
            return cls()
        if not isinstance(record, dict):
            raise UserError(f"{where}: capture is not an object")
        unknown = sorted(set(record) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise UserError(f"{where}: capture has unknown fields {unknown}")
        try:
            return cls(**record)
        except (TypeError, UserError) as e:
            raise UserError(f"{where}: {e}") from None

    def camera(self) -> dict:
        """The keyword arguments of `geometry.camera_pose` for this camera."""
        return {"pitch_deg": float(self.pitch_deg), "distance_model": self.distance_model}


def frame_states(capture: Capture, scene_seed: int, frames) -> tuple[np.ndarray, np.ndarray]:
    """The orbit states (azimuth_deg, distance_m) (F,) the frames (F,) were captured at: the nominal orbit plus the
    capture's pose noise, the same for a frame whatever else is rendered (drawn from (scene_seed, frame))."""
    frames = np.asarray(frames, np.int64)
    azimuth, distance = (np.asarray(v, np.float64) for v in geometry.orbit_state(frames))
    if capture.pose_heading_sigma_deg or capture.pose_range_sigma_m:
        noise = np.stack([np.random.default_rng([scene_seed, 1, int(f)]).normal(size=2) for f in frames])
        azimuth = azimuth + capture.pose_heading_sigma_deg * noise[:, 0]
        distance = distance + capture.pose_range_sigma_m * noise[:, 1]
    return azimuth, distance


def frame_gains(capture: Capture, scene_seed: int, frames) -> np.ndarray:
    """Each frame's per-channel gain (F, 3): exp of the exposure's log-gain plus the white balance's (one per channel,
    of mean zero), drawn from (scene_seed, frame); all ones without them."""
    gains = np.ones((len(frames), 3))
    if capture.exposure_sigma or capture.white_balance_sigma:
        for i, f in enumerate(np.asarray(frames, np.int64)):
            draw = np.random.default_rng([scene_seed, 2, int(f)]).normal(size=4)
            balance = capture.white_balance_sigma * (draw[1:] - draw[1:].mean())
            gains[i] = np.exp(capture.exposure_sigma * draw[0] + balance)
    return gains


def parse_world_options(settings, preset: str = "protocol"):
    """(SceneConfig, Capture) of a preset (`WORLD_PRESETS`) with FIELD=VALUE settings on top (a field of either, e.g.
    height_scale=2.5, hfov_deg=52, tree_height_m=4,20); a UserError names a setting that is not one."""
    import ast

    from dreamnav_jax.synth.scene import SceneConfig

    if preset not in WORLD_PRESETS:
        raise UserError(f"--world-preset {preset!r} is not one of {sorted(WORLD_PRESETS)}")
    scene, capture = WORLD_PRESETS[preset]
    scene_changes, capture_changes = {}, {}
    scene_fields = {f.name for f in dataclasses.fields(SceneConfig)} - {"extent_m", "cell_m", "target_clearance_m"}
    capture_fields = {f.name for f in dataclasses.fields(Capture)}
    for setting in settings or ():
        name, sep, text = setting.partition("=")
        if not sep or name not in scene_fields | capture_fields:
            raise UserError(f"--world {setting!r} is not FIELD=VALUE with a field among "
                            f"{sorted(scene_fields | capture_fields)}")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text  # a word: distance_model=altitude
        (scene_changes if name in scene_fields else capture_changes)[name] = value
    try:
        return dataclasses.replace(scene, **scene_changes), dataclasses.replace(capture, **capture_changes)
    except (TypeError, ValueError) as e:  # a value of the wrong kind: height_scale=tall
        raise UserError(f"--world {settings}: {e}") from None


def _presets() -> dict:
    from dreamnav_jax.synth.scene import SceneConfig

    return {
        # the protocol's stand-in: low buildings, the protocol's camera, one exposure a flight, exact poses
        "protocol": (SceneConfig(), Capture()),
        # what real renders carry: towers and tall canopies (parallax near the aim point), a camera that is not the
        # protocol's (its field of view, and the distance read as altitude), auto exposure and white balance frame to
        # frame, a flight's pose noise about the planned orbit, and a masked test split compressed harder. Measured at
        # the demo's scale (8 train, 2 test buildings, 300 test pairs): the warp over all 211 labels with the camera
        # fitted on the training split scores 68 % SR polar (the protocol world: 100 %); at heights x 2.5, 15 % towers,
        # pose noise 1 deg and 1.5 m and exposure 0.15 it still scored 83 %
        "harder": (SceneConfig(height_scale=3.0, tower_share=0.25, tree_height_m=(5.0, 25.0)),
                   Capture(hfov_deg=54.0, distance_model="altitude", exposure_sigma=0.2, white_balance_sigma=0.05,
                           pose_heading_sigma_deg=1.5, pose_range_sigma_m=2.0, test_quality=75)),
    }


WORLD_PRESETS = _presets()
