"""`make demo`: the whole of DreamNav, both stages, end to end, on a small synthetic data set it makes itself.

data (synthetic train campuses, and a masked test split of unseen campuses) → check-data → Stage I: features and
the trained ablation rows → their evaluation on the whole test split, with the geometric and training-free baselines
and the rows snapped to the protocol's label lattice (`+ snap`, not in the paper) → Stage II: the VAE, the world
model's two phases → refine on a seeded subset of the test pairs (the paper's imagine × 3×3 grid, and the scorers and
candidate sets past the paper) → closed-loop servoing in the synthetic world → a submission from Stage I and the
report (`<out>/report.md` and its figures). Each step reuses what an earlier run finished (data, caches,
checkpoints); evaluation, servoing and the report run again. `DemoConfig.quick_config()` is the same pipeline at toy scale,
`DemoConfig.full_config()` (`make demo FULL=1`) the larger run of 93cec52 (more steps, pairs and episodes).

Jobs that need nothing of each other run side by side in two processes (`Beside`): Stage II's models beside Stage
I's training and evaluation, the posterior's refine-eval beside the other two, its servo run beside the other. Each
computes what it would alone; `DemoConfig.side_by_side=False` (`dreamnav demo --one-process`) runs one after another.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import multiprocessing
import os
import shutil
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from dreamnav_jax import compiles
from dreamnav_jax.demo_rows import (
    LATTICE_ARGMAX_ROW,
    LATTICE_ROW,
    LATTICE_STAGE_I,
    QUICK_REFINE_ROWS,
    REFINE_ROWS,
    ROWS,
    STAGE_I,
    baselines,
    servo_choice_config,
    subset_table,
)
from dreamnav_jax.fileio import write_text_atomic
from dreamnav_jax.pairuav import check, dataset, metrics, submit
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
# the denoising scorer's settings refine_posterior chooses on held-out buildings (RefineEvalConfig.choose_settings):
# where the error is measured (ε, the paper's; x0, where the high-noise draws weigh as much as the low), the band
# of the schedule the draws cover, and whether the source's error under the inverse action is added (a second
# reading of the world model at twice the cost: where it errs on one direction of a pair it need not on the other)
CHOOSE_SETTINGS = (("denoise_space", ("eps", "x0")), ("denoise_t_range", ((0.0, 1.0), (0.1, 0.7))),
                   ("bidirectional", (False, True)))
WORLD_MODELS = ("pretrain", "finetune", "geometry")  # the world models the demo trains (DemoConfig.fidelity_models)
PHASES = ("data", "check-data", "Stage I training", "Stage I evaluation", "VAE", "world model",
          "geometry-aware world model", "verifier", "fidelity", "refine", "servo", "submission and report")
STAGE_ONE_LANE = PHASES[2:4]
BESIDE_STAGE_ONE = PHASES[4:9]  # run in the second process beside Stage I's two phases (`DemoConfig.side_by_side`)
# seconds each phase is expected to take on 2 CPU cores, printed at its start: the default demo's (DemoConfig()) are
# the fresh-clone demo of 01aa918 (41.8 min with the install, nothing else on the cores but a 40 s test in its first
# phase, phases 5 to 9 in the second process beside 3 and 4; an hour when 200 steps of a Stage I row took 51.3 s: this
# machine's speed moves by up to 2x within a day). `make demo FULL=1`'s: the fresh-clone demo of 93cec52 (65.8 min,
# in an hour when they took 54.8 s)
EXPECTED_S = {"data": 195, "check-data": 20, "Stage I training": 955, "Stage I evaluation": 205, "VAE": 165,
              "world model": 305, "geometry-aware world model": 195, "verifier": 385, "fidelity": 260,
              "refine": 705, "servo": 220, "submission and report": 5}
EXPECTED_FULL_S = {"data": 165, "check-data": 20, "Stage I training": 1500, "Stage I evaluation": 195, "VAE": 235,
                   "world model": 430, "geometry-aware world model": 355, "verifier": 480, "fidelity": 315,
                   "refine": 1515, "servo": 400, "submission and report": 5}


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    train_buildings: int = 8
    val_buildings: int = 2  # held out of the training buildings
    test_buildings: int = 2
    size_px: int = 256  # rendered size; the models see 128 px (Stage I) and 64 px (Stage II), SIFT matches at 256
    scene_extent_m: int = SceneConfig.extent_m
    # the synthetic world (`synth.capture.WORLD_PRESETS`: "protocol" or "harder") and FIELD=VALUE options over it;
    # train and test share its camera, as real renders do, and no run is told it (the camera is fitted)
    world: str = "harder"
    world_options: tuple = ()
    seed: int = 0
    test_seed: int = 1
    rows: tuple = ROWS
    # dotted-path overrides ("steps=40") of the experiment files. The defaults are sized for the whole demo in 45
    # minutes on 2 CPU cores: fewer steps than the files (which `make train-coarse` / `train-world` run, continuing
    # these runs); `full_config()` (`make demo FULL=1`) is the larger run the docs' figures before stop 53 came from
    coarse_overrides: tuple = ("steps=500", "warmup_steps=50")  # every Stage I row, the same budget for each
    vae_overrides: tuple = ("steps=200",)
    world_overrides: tuple = ()  # both phases of the world model
    pretrain_overrides: tuple = ("steps=500",)
    finetune_overrides: tuple = ("steps=150", "warmup_steps=15")
    geometry_overrides: tuple = ("steps=500",)  # the geometry-aware build
    verifier_overrides: tuple = ("train_pairs=400", "steps=900")  # the learned verifier (synth_verifier.py)
    # the world models given eval-world's fidelity test: the paper's build as it is used (after its finetune) and the
    # geometry-aware one (the pretraining phase too, "pretrain", outside the demo's 45 minutes)
    fidelity_models: tuple = ("finetune", "geometry")
    fidelity_splits: tuple = ("test_labelled", "train_heldout")  # its splits (refine.fidelity.HELDOUT: the latter)
    fidelity_pairs: int = 12  # eval-world's pairs per split (no self-pair), for each world model
    fidelity_ddim_steps: int = 20
    fidelity_loss_pairs: int = 96  # pairs of the conditioning gains
    # the oracle's true views rendered at 128 px (the data's 256 px took 4.6 s a pair, 582 s of refine); the
    # posterior's choices on 32 held-out pairs
    refine_overrides: tuple = ("oracle_px=128", "val_pairs=32")
    # the denoising scorer's settings refine_posterior chooses on held-out buildings (`CHOOSE_SETTINGS`, less its
    # second direction: that doubles every denoising row's cost, and 93cec52's run chose it by one pair in 48)
    choose_settings: tuple = CHOOSE_SETTINGS[:2]
    # the refine rows run, by their names in `demo_rows.REFINE_ROWS` (None: every one). Each scorer, candidate count
    # and world model is one more compiled program, so QUICK runs one row of each kind
    refine_rows: tuple | None = None
    servo_overrides: tuple = ("episodes=16",)
    expected_s: tuple = tuple(EXPECTED_S.items())  # (phase, seconds) printed at each phase's start
    quick: bool = False  # a toy run: the report says its numbers mean nothing
    # independent jobs in a second process beside the first (`Beside`): Stage II's models beside Stage I, the
    # posterior's refine-eval and servo beside the others'. Each job computes what it computes alone; False: one
    # process, one job after another (`dreamnav demo --one-process`)
    side_by_side: bool = True

    def __post_init__(self):
        from dreamnav_jax.errors import UserError

        unknown = sorted(set(self.refine_rows or ()) - {name for _, name, _ in REFINE_ROWS})
        if unknown:
            raise UserError(f"DemoConfig.refine_rows: {unknown} are not rows of demo_rows.REFINE_ROWS")

    @classmethod
    def full_config(cls, **changes) -> DemoConfig:
        """`make demo FULL=1`: the demo of 93cec52 (65.8 min on 2 cores), whose tables the docs quote: more steps,
        every setting chosen, the oracle at the data's size, more pairs held out and more episodes."""
        config = cls(
            coarse_overrides=("steps=800", "warmup_steps=80"), vae_overrides=("steps=300",),
            pretrain_overrides=("steps=800",), finetune_overrides=("steps=250", "warmup_steps=25"),
            geometry_overrides=("steps=800",), verifier_overrides=("train_pairs=400", "steps=1500"),
            fidelity_pairs=16, refine_overrides=(), choose_settings=CHOOSE_SETTINGS, servo_overrides=("episodes=24",),
            expected_s=tuple(EXPECTED_FULL_S.items()))
        return dataclasses.replace(config, **changes)

    @classmethod
    def quick_config(cls, **changes) -> DemoConfig:
        """`make demo QUICK=1`: the same pipeline at toy scale (minutes), tiny models, a few steps each."""
        steps = lambda n: (f"steps={n}", f"eval_every={n}", f"checkpoint_every={n}", "warmup_steps=2")  # noqa: E731
        config = cls(
            train_buildings=3, val_buildings=1, test_buildings=1, size_px=128, quick=True,
            rows=ROWS[1:3],  # one RGB row and Stage I: each row is one more model to compile
            coarse_overrides=(*steps(40), "batch_size=8", "val_pairs=64"),
            vae_overrides=(*steps(40), "batch_size=8", "image_px=32", "vae.block_out_channels=(8, 16, 16)",
                           "vae.norm_num_groups=4", "val_images=16"),
            world_overrides=("batch_size=4", "val_pairs=16", "world.unet.block_out_channels=(8, 16)",
                             "world.unet.num_heads=2", "world.unet.cross_attention_dim=8", "world.unet.norm_num_groups=4",
                             "world.controlnet.hint_block_channels=(4, 8, 8)", "world.pose.hidden=16",
                             "world.pose.num_tokens=2", "world.lora.rank=2", "world.lora.alpha=2.0"),
            pretrain_overrides=steps(30), finetune_overrides=steps(10), geometry_overrides=steps(30),
            verifier_overrides=(*steps(20), "train_pairs=16", "val_pairs=8", "batch_size=4", "channels=(8, 8, 8)"),
            # the fidelity test on the model the posterior refines with (the paper's build is one more to compile)
            fidelity_models=("geometry",), fidelity_pairs=4, fidelity_ddim_steps=4, fidelity_loss_pairs=16,
            # 8 held-out pairs to choose on (each choice scores them with every row), nothing chosen but K, the
            # weights and predict's method, and one row of each kind (QUICK_REFINE_ROWS)
            refine_overrides=("pairs=8", "val_pairs=8", "ddim_steps=4", "denoise_draws=2", "bootstrap=200",
                              "pictures=2"),
            choose_settings=(), refine_rows=QUICK_REFINE_ROWS,
            servo_overrides=("episodes=4", "max_steps=2", "ddim_steps=4", "denoise_draws=2", "batch=8",
                             "trajectories=2"),
            # between two fresh clones of 8f3b759 (4 min 47 s and 5 min 46 s with the install)
            expected_s=(("data", 25), ("check-data", 7), ("Stage I training", 65), ("Stage I evaluation", 65),
                        ("VAE", 30), ("world model", 60), ("geometry-aware world model", 25), ("verifier", 10),
                        ("fidelity", 35), ("refine", 60), ("servo", 27), ("submission and report", 1)))
        return dataclasses.replace(config, **changes)


def expected_total_s(config: DemoConfig) -> float:
    """The whole demo's expected seconds (install excluded): its phases', the two side-by-side lanes' the longer."""
    expected = dict(config.expected_s)
    stage_one = sum(expected.get(p, 0) for p in STAGE_ONE_LANE)
    stage_two = sum(expected.get(p, 0) for p in BESIDE_STAGE_ONE)
    rest = sum(expected.get(p, 0) for p in PHASES if p not in STAGE_ONE_LANE + BESIDE_STAGE_ONE)
    return rest + (max(stage_one, stage_two) if config.side_by_side else stage_one + stage_two)


def world_options(config: DemoConfig) -> tuple[SceneConfig, object]:
    """(SceneConfig, synth.capture.Capture) of the demo's world."""
    from dreamnav_jax.synth.capture import parse_world_options

    scene_config, capture = parse_world_options(config.world_options, config.world)
    return dataclasses.replace(scene_config, extent_m=config.scene_extent_m), capture


def make_demo_data(data_root: Path, config: DemoConfig, progress: bool = True) -> None:
    """Renders the demo data set into `data_root`, skipping what a previous run finished."""
    scene_config, capture = world_options(config)
    world.synth_split(data_root, buildings=config.train_buildings, split="train", seed=config.seed,
                      size_px=config.size_px, config=scene_config, capture=capture, progress=progress)
    if not (data_root / "test").is_dir():  # the masked split is written whole, from test_labelled/
        world.synth_split(data_root, buildings=config.test_buildings, split="test", seed=config.test_seed,
                          size_px=config.size_px, masked=True, config=scene_config, capture=capture,
                          progress=progress)


def experiments(config: DemoConfig, data_root: Path, hfov_deg: float | None = None) -> dict:
    """Every experiment of the demo, loaded from its file with the demo's data root and overrides:
    {"rows": {file: TrainConfig}, "lattice", "vae", "pretrain", "finetune", "geometry", "refine", "refine_geometry",
    "refine_posterior", "servo", "servo_posterior"} ("refine": with the paper's world model; "refine_geometry": with the
    geometry-aware one; "refine_posterior": the lattice Stage I's prior with the geometry-aware one). The world model's and the
    evaluations' nested configs are replaced by the demo's own, so one override reaches every place it matters."""
    from dreamnav_jax.config import apply_overrides, load_experiment
    from dreamnav_jax.refine.pipeline import ScorerSettings

    root = str(data_root)
    # the fitted camera, in every world model's config (None: each fits it from the data root when it runs)
    camera = () if hfov_deg is None else (f"world.warp_hfov_deg={float(hfov_deg)!r}",)
    rows = {f: load_experiment(EXPERIMENTS / f, data_root=root, val_buildings=config.val_buildings,
                               overrides=config.coarse_overrides) for _, f in config.rows}
    vae = load_experiment(EXPERIMENTS / "synth_vae.py", data_root=root, val_buildings=config.val_buildings,
                          overrides=config.vae_overrides)

    def world_phase(filename, overrides):
        loaded = load_experiment(EXPERIMENTS / filename, data_root=root, val_buildings=config.val_buildings,
                                 overrides=camera + config.world_overrides + overrides)
        return dataclasses.replace(loaded, vae=vae, vae_workdir=str(data_root.parent / vae.name))

    pretrain = world_phase("synth_world_pretrain.py", config.pretrain_overrides)
    finetune = dataclasses.replace(world_phase("synth_world_finetune.py", config.finetune_overrides),
                                   init_from=str(data_root.parent / pretrain.name))
    geometry = world_phase("synth_world_warp.py", config.geometry_overrides)
    verifier = load_experiment(EXPERIMENTS / "synth_verifier.py", data_root=root, val_buildings=config.val_buildings,
                               overrides=((f"hfov_deg={float(hfov_deg)!r}",) if hfov_deg is not None else ())
                               + config.verifier_overrides)
    verifier = dataclasses.replace(verifier, image_px=geometry.image_px)  # it scores the world models' pairs
    stage_i = rows[STAGE_I]
    selected = [(method, world_model) for method, name, world_model in REFINE_ROWS
                if config.refine_rows is None or name in config.refine_rows]

    def methods(world_model: str) -> tuple:  # the selected rows' methods with that world model, in their order
        return tuple(m for m, w in selected if w == world_model)

    lattice = load_experiment(EXPERIMENTS / LATTICE_STAGE_I, data_root=root, val_buildings=config.val_buildings,
                              overrides=config.coarse_overrides)
    refine = load_experiment(EXPERIMENTS / "synth_refine.py", data_root=root)
    refine = dataclasses.replace(refine, world=finetune, coarse=stage_i,
                                 methods=methods("paper"))
    refine = apply_overrides(refine, config.refine_overrides, source="DemoConfig.refine_overrides")
    refine_geometry = dataclasses.replace(refine, name=f"{refine.name}_geometry", world=geometry,
                                          world_workdir=str(data_root.parent / geometry.name),
                                          methods=methods("geometry"))
    refine_posterior = dataclasses.replace(refine, name=f"{refine.name}_posterior", world=geometry,
                                           world_workdir=str(data_root.parent / geometry.name), coarse=lattice,
                                           coarse_workdir=str(data_root.parent / lattice.name), pictures=0,
                                           # the denoising error's space, band and directions, chosen on held-out
                                           # buildings
                                           choose_settings=config.choose_settings, verifier=verifier,
                                           verifier_workdir=str(data_root.parent / verifier.name),
                                           methods=methods("posterior"))
    servo = load_experiment(EXPERIMENTS / "synth_servo.py", data_root=root)
    servo = dataclasses.replace(servo, world=finetune, coarse=stage_i,
                                policies=("geometric", "stage1", "stage1+imagine/grid", "stage1+denoise/grid"))
    servo = apply_overrides(servo, config.servo_overrides, source="DemoConfig.servo_overrides")
    # the refine policy chosen on held-out buildings in the loop, with the lattice Stage I and the geometry-aware
    # world model (its method, settings and weight filled in by the demo once refine_posterior has run: `servo_choice`)
    servo_posterior = dataclasses.replace(servo, name=f"{servo.name}_posterior", coarse=lattice,
                                          coarse_workdir=str(data_root.parent / lattice.name), world=geometry,
                                          world_workdir=str(data_root.parent / geometry.name), policies=("stage1",),
                                          # refine-eval's scorer, whose scores the weight was chosen on
                                          **dataclasses.asdict(ScorerSettings.of(refine_posterior)))
    return {"rows": rows, "lattice": lattice, "vae": vae, "pretrain": pretrain, "finetune": finetune,
            "geometry": geometry, "verifier": verifier, "refine": refine, "refine_geometry": refine_geometry,
            "refine_posterior": refine_posterior, "servo": servo, "servo_posterior": servo_posterior}


class Phases:
    """Prints each phase's number, name and expected time at its start, and records the time it took and the part
    of it JAX spent compiling (tracing, lowering, XLA or the persistent cache: `compiles.totals`)."""

    def __init__(self, expected_s: dict):
        self.expected_s, self.seconds, self.compiling, self._current, self._started = expected_s, {}, {}, None, 0.0
        self._compiled, self._added = compiles.totals(), {}  # the current phase's compiling in a second process

    def start(self, name: str, detail: str = "") -> None:
        self.stop()
        expected = self.expected_s.get(name)
        eta = f" (expected ~{_duration(expected)} on 2 CPU cores)" if expected else ""
        print(f"\n[{PHASES.index(name) + 1}/{len(PHASES)}] {name}{eta}{': ' + detail if detail else ''}", flush=True)
        self._current, self._started, self._compiled = name, time.perf_counter(), compiles.totals()

    def stop(self) -> None:
        if self._current is not None:
            self.seconds[self._current] = time.perf_counter() - self._started
            now = compiles.totals()
            spent = {key: now[key] - self._compiled[key] + self._added.get(key, 0) for key in now}
            self.compiling[self._current] = spent
            print(f"  ({self._current}: {_duration(self.seconds[self._current])}, of it compiling "
                  f"{_duration(spent['seconds'])}: {spent['compiles']} programs, {spent['cache_hits']} from the "
                  "cache)", flush=True)
            self._current, self._added = None, {}

    def add(self, name: str, seconds: float | None = None, compiling: dict | None = None) -> None:
        """Records what a second process (`Beside`) spent on phase `name`: its seconds, where the phase ran there
        alone, and its compiling, added to this process's (at the phase's end, where it is the current one)."""
        if seconds is not None:
            self.seconds[name] = seconds
        if compiling is not None and name == self._current:
            self._added = {key: self._added.get(key, 0) + compiling[key] for key in compiling}
        elif compiling is not None:
            mine = self.compiling.get(name, {key: 0 for key in compiling})
            self.compiling[name] = {key: mine[key] + compiling[key] for key in compiling}


class Beside:
    """`fn(*args)` in a second process beside this one, started now; `result()` waits for its return value.

    Most of the demo's jobs leave part of the second core idle (Python between XLA's programs, compiles, which use
    one core): two of Stage I's rows side by side took 105 s where one after the other took 137 (measured). The
    second process is a fresh interpreter (`spawn`) with this one's environment, so it uses the same compile cache
    and XLA flags, and each job computes what it computes alone: the same programs on a thread pool of the same
    size. Its output (prints, warnings; no progress bars) goes to `log`, and `result()` prints it here, so the
    demo's output keeps its order. `fn` and `args` must pickle; so must what `fn` returns.
    """

    def __init__(self, fn, args: tuple, log: Path, what: str):
        self.log, self.what = Path(log), what
        context = multiprocessing.get_context("spawn")
        self._receive, send = context.Pipe(duplex=False)
        self._process = context.Process(target=_second_process, args=(fn, args, str(self.log), send), name=what)
        self._process.start()
        send.close()  # this process keeps only the receiving end: a child that dies unheard gives EOFError

    def result(self):
        """`fn`'s return value and what the second process spent compiling (`compiles.totals`' keys), once its
        output is printed here. Raises what `fn` raised (a UserError as itself, anything else as RuntimeError with
        the second process's traceback), or RuntimeError where the process died without a word."""
        from dreamnav_jax.errors import UserError

        try:
            outcome, value, spent = self._receive.recv()
        except EOFError:
            outcome, value, spent = "died", None, None
        self._process.join()
        if self.log.exists():
            print(self.log.read_text(), end="", flush=True)
        if outcome == "ok":
            return value, spent
        if outcome == "user error":
            raise UserError(value)
        detail = value if outcome == "error" else f"its exit code {self._process.exitcode}"
        raise RuntimeError(f"{self.what}, in a second process beside the demo's, failed ({self.log} has its "
                           f"output): {detail}")

    def stop(self) -> None:
        """Ends the second process where it still runs (this one failed, or was interrupted)."""
        if self._process.is_alive():
            self._process.terminate()
        self._process.join()


def _second_process(fn, args: tuple, log: str, send) -> None:
    """`Beside`'s second process: the output to `log` (the file descriptors too, for XLA's and absl's lines),
    then `fn(*args)`; sends ("ok", its value, compiles spent) or (what went wrong, the message, None)."""
    from dreamnav_jax.errors import UserError

    with open(log, "w") as output:
        os.dup2(output.fileno(), 1)
        os.dup2(output.fileno(), 2)
    sys.stdout.reconfigure(line_buffering=True)
    compiles.enable_cache()  # the first process's choice, which its environment carries
    before = compiles.totals()
    try:
        value = fn(*args)
        after = compiles.totals()
        message = ("ok", value, {key: after[key] - before[key] for key in after})
    except UserError as e:
        message = ("user error", str(e), None)
    except BaseException:  # noqa: BLE001 - the first process reports it, with this traceback
        message = ("error", traceback.format_exc(), None)
    sys.stdout.flush()
    sys.stderr.flush()
    send.send(message)
    send.close()


def _stage_two_beside(config: DemoConfig, exps: dict, out: Path):
    """Stage II's models and their fidelity (`_stage_two_models`), in `Beside`'s process: (fidelity, the phases'
    seconds, their compiling)."""
    phases = Phases(dict(config.expected_s))
    fidelity = _stage_two_models(config, exps, out, phases, progress=False)
    phases.stop()
    return fidelity, phases.seconds, phases.compiling


def _with_one_beside(config: DemoConfig, phases: Phases, phase: str, first, second, log: Path, what: str,
                     progress: bool):
    """(first(), second(progress=...)): `second` (a picklable callable, e.g. a `functools.partial`) in a `Beside`
    process while `first` runs here, its compiling added to `phase`'s, when `config.side_by_side`; else after
    `first`, here."""
    if not config.side_by_side:
        return first(), second(progress=progress)
    job = Beside(functools.partial(second, progress=False), (), log, what)
    try:
        mine = first()
        theirs, spent = job.result()
    finally:
        job.stop()
    phases.add(phase, compiling=spent)
    return mine, theirs


def _duration(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


def _stage_one(config: DemoConfig, exps: dict, out: Path, camera_fit: dict, phases: Phases, progress: bool):
    """Stage I's rows and the lattice head trained, then every row and the baselines on the masked test split:
    (its index, labels (N, 2), source frames (N,), the table {row: metrics})."""
    from dreamnav_jax.coarse.evaluate import evaluate, evaluate_geometric, evaluate_snapped
    from dreamnav_jax.coarse.train import train as train_coarse

    data_root = out / "data"
    phases.start("Stage I training", f"features, then {len(config.rows)} rows and (c'), the lattice head; checkpoints "
                 f"in {out}/<experiment>")
    for name, filename in config.rows:
        experiment = exps["rows"][filename]
        t = time.perf_counter()
        train_coarse(experiment, out / experiment.name, progress=progress)
        print(f"  {name}: {experiment.name}, {experiment.steps} steps ({time.perf_counter() - t:.0f} s)")
    t = time.perf_counter()
    train_coarse(exps["lattice"], out / exps["lattice"].name, progress=progress)
    print(f"  {LATTICE_ROW}: {exps['lattice'].name}, {exps['lattice'].steps} steps ({time.perf_counter() - t:.0f} s)")

    phases.start("Stage I evaluation", "every row and the baselines on the masked test split (unseen campuses), "
                 "scored with its answer key")
    test = dataset.load_index(data_root, "test", progress=progress)
    gt, source_frame = dataset.load_labels(test)
    full = {name: metrics.summarize(pred, gt, source_frame) for name, pred in baselines(len(test), config.seed).items()}
    for name, filename in config.rows:
        experiment = exps["rows"][filename]
        full[name] = evaluate(experiment, out / experiment.name, "test", progress=progress)
    full["(d) geometric, no training"] = evaluate_geometric(exps["rows"][STAGE_I], out / "geometric", "test",
                                                            hfov_deg=camera_fit["hfov_deg"], progress=progress)
    for name, filename in config.rows:  # (d) is on the lattice already
        experiment = exps["rows"][filename]
        full[f"{name} + snap"] = evaluate_snapped(experiment, out / experiment.name, "test", progress=progress)
    full[LATTICE_ROW] = evaluate(exps["lattice"], out / exps["lattice"].name, "test", progress=progress)
    full[LATTICE_ARGMAX_ROW] = json.loads((out / exps["lattice"].name / "metrics-test-lattice.json").read_text())
    print(f"\nStage I's table (the whole test split, {len(test)} pairs):")
    print(metrics.metrics_table(full))

    return test, gt, source_frame, full


def _stage_two_models(config: DemoConfig, exps: dict, out: Path, phases: Phases, progress: bool) -> dict:
    """Stage II's models trained (the VAE, the paper's world model in its two phases, the geometry-aware one, the
    verifier) and each world model's fidelity measured: {world model run: eval-world's figures}."""
    from dreamnav_jax.refine import autoencoder, verifier
    from dreamnav_jax.refine import train as world_train
    from dreamnav_jax.refine.fidelity import evaluate_world

    phases.start("VAE", f"{exps['vae'].steps} steps, {exps['vae'].image_px} px")
    autoencoder.train(exps["vae"], out / exps["vae"].name, progress=progress)
    phases.start("world model", f"pretrain {exps['pretrain'].steps} steps, then the paper's finetune "
                 f"{exps['finetune'].steps} steps")
    for phase in ("pretrain", "finetune"):
        result = world_train.train(exps[phase], out / exps[phase].name, progress=progress)
        print(f"  {exps[phase].name}: validation L_diff {result['val_loss']:.4f}")
    phases.start("geometry-aware world model", f"{exps['geometry'].name}: the source warped to the candidate's pose "
                 f"beside the noisy latent and as the hint, {exps['geometry'].steps} steps")
    result = world_train.train(exps["geometry"], out / exps["geometry"].name, progress=progress)
    print(f"  {exps['geometry'].name}: validation L_diff {result['val_loss']:.4f}")
    verifier_config = exps["verifier"]
    phases.start("verifier", f"{verifier_config.name}: a CNN over the source warped to each label and the target, "
                 f"{verifier_config.train_pairs} training pairs against {verifier_config.negatives} other labels each, "
                 f"{verifier_config.steps} steps")
    result = verifier.train(verifier_config, out / verifier_config.name, progress=progress)
    print(f"  {verifier_config.name}: validation cross-entropy {result['val_loss']:.3f}, the truth first among its "
          f"{verifier_config.negatives + 1} candidates on {100 * result['val_top1']:.1f} % of the held-out pairs")

    phases.start("fidelity", f"eval-world on each world model: {config.fidelity_pairs} pairs (no self-pair) of the "
                 "unseen test campuses and of the training campuses' held-out buildings")
    fidelity = {}
    for phase in config.fidelity_models:
        experiment = exps[phase]
        print(f"  {experiment.name}:")
        fidelity[experiment.name] = evaluate_world(
            experiment, out / experiment.name, config.fidelity_splits, pairs=config.fidelity_pairs,
            ddim_steps=config.fidelity_ddim_steps, loss_pairs=config.fidelity_loss_pairs, pictures=2,
            progress=progress)

    return fidelity


def run_demo(out: Path, config: DemoConfig = DemoConfig(), progress: bool = True) -> dict:
    from dreamnav_jax.refine.refine_eval import refine_eval
    from dreamnav_jax.report import write_report
    from dreamnav_jax.servo import servo

    out = Path(out)
    started = time.perf_counter()
    data_root = out / "data"
    phases = Phases(dict(config.expected_s))
    if config.quick:
        print("QUICK demo: the same pipeline at toy scale; its numbers are not meant to mean anything")
    import jax

    if config.side_by_side and jax.default_backend() != "cpu":
        # a second process would claim most of the accelerator's memory again (XLA preallocates it)
        print(f"one process on {jax.default_backend()}: the jobs run one after another")
        config = dataclasses.replace(config, side_by_side=False)
    print(f"the whole demo: expected ~{_duration(expected_total_s(config))} on 2 CPU cores, install excluded "
          f"(each phase's below, as measured here; this machine's speed moves by up to 2x within a day)")
    phases.start("data", f"{config.train_buildings} train buildings (campus styles "
                 f"{', '.join(world.styles_for('train', 'mix'))}), {config.test_buildings} masked test building(s) "
                 f"(unseen styles {', '.join(world.styles_for('test', 'mix'))}), {config.size_px} px, in {data_root}; "
                 "reused if already there")
    make_demo_data(data_root, config, progress)

    phases.start("check-data", "and the camera fitted on the training split (no run is told the renderer's)")
    reports = check.check_data(data_root, progress=progress)
    print(check.format_report(reports))
    if any(r.errors for r in reports):
        raise RuntimeError("the demo data set failed its own check")
    from dreamnav_jax.coarse.fov import fitted_camera

    camera_fit = fitted_camera(data_root, progress=progress)
    scene_config, capture = world_options(config)
    camera_fit = {**camera_fit, "true_hfov_deg": capture.hfov_deg, "true_distance_model": capture.distance_model,
                  "true_pitch_deg": capture.pitch_deg}
    print(f"camera fitted on {camera_fit['pairs']} training pairs ({camera_fit['matches']} SIFT matches): field of view "
          f"{camera_fit['hfov_deg']:.2f} deg (the renderer's, never used: {capture.hfov_deg:.1f}); pitch: "
          f"{camera_fit['pitch']}; distance model: {camera_fit['distance_model']}")
    exps = experiments(config, data_root, camera_fit["hfov_deg"])

    if config.side_by_side:
        phases.stop()  # check-data's time printed first
        log = out / "stage-two.log"
        print(f"\nStage II's models (phases 5 to 9) train in a second process beside Stage I's; their output, "
              f"in {log}, is shown after Stage I's evaluation", flush=True)
        job = Beside(_stage_two_beside, (config, exps, out), log, "Stage II's models")
        try:
            test, gt, source_frame, full = _stage_one(config, exps, out, camera_fit, phases, progress)
            phases.stop()
            (fidelity, seconds, compiling), _ = job.result()
        finally:
            job.stop()
        for name in seconds:
            phases.add(name, seconds[name], compiling[name])
    else:
        test, gt, source_frame, full = _stage_one(config, exps, out, camera_fit, phases, progress)
        fidelity = _stage_two_models(config, exps, out, phases, progress)

    refine_config, refine_geometry, refine_posterior = (exps[k] for k in ("refine", "refine_geometry",
                                                                        "refine_posterior"))
    phases.start("refine", f"Stage I refined on {refine_config.pairs} seeded pairs of {refine_config.split}: "
                 f"{len(refine_config.methods)} methods with the paper's world model, "
                 f"{len(refine_geometry.methods)} with the geometry-aware one or none, "
                 f"{len(refine_posterior.methods)} with the lattice head's prior"
                 + (" (those in a second process beside the others)" if config.side_by_side else ""))

    def first_refines():
        return tuple(refine_eval(c, out / c.name, progress=progress) for c in (refine_config, refine_geometry))

    (refined, refined_geometry), refined_posterior = _with_one_beside(
        config, phases, "refine", first_refines,
        functools.partial(refine_eval, refine_posterior, out / refine_posterior.name),
        out / "refine-posterior.log", "the posterior's refine-eval", progress)
    subset, predictions = subset_table(config, exps, out, refined, refined_geometry, refined_posterior)
    print(f"\nthe demo's table ({refined['pairs']} seeded pairs of {refine_config.split}, the paper's ablation "
          "order, then the baselines and the rows past the paper):")
    print(metrics.metrics_table(subset))

    servo_config = exps["servo"]
    servo_posterior, servo_choice = servo_choice_config(exps["servo_posterior"], refined_posterior["choices"])
    exps["servo_posterior"] = servo_posterior
    phases.start("servo", f"{servo_config.episodes} episodes, at most {servo_config.max_steps} steps, "
                 f"{len(servo_config.policies)} policies, then {len(servo_posterior.policies)} with the lattice "
                 "head" + (" (in a second process beside the others)" if config.side_by_side else ""))
    servoed, servoed_posterior = _with_one_beside(
        config, phases, "servo", lambda: servo(servo_config, out / servo_config.name, progress=progress),
        functools.partial(servo, servo_posterior, out / servo_posterior.name),
        out / "servo-posterior.log", "the posterior's servo", progress)

    phases.start("submission and report")
    stage_i = exps["rows"][STAGE_I]
    zip_path = out / "submission.zip"
    shutil.copyfile(out / stage_i.name / "submission-test.zip", zip_path)
    sub_h, sub_r, _ = submit.read_submission(zip_path, expected_lines=len(test))
    scored = metrics.summarize(np.stack([sub_h, sub_r], axis=1), gt, source_frame)
    print(f"{zip_path}: valid, {len(sub_h)} lines; MAE_H {scored['mae_heading_deg']:.2f} deg, "
          f"MAE_R {scored['mae_range_m']:.2f} m")
    phases.stop()
    result = {"quick": config.quick, "test": full, "subset": subset, "subset_pairs": refined["pairs"],
              "subset_split": refine_config.split,
              "refine": {k: v for k, v in refined.items() if k != "predictions"},
              "refine_geometry": {k: v for k, v in refined_geometry.items() if k != "predictions"},
              "refine_posterior": {k: v for k, v in refined_posterior.items() if k != "predictions"},
              "world": fidelity, "servo": {k: v for k, v in servoed.items() if k != "runs"},
              "servo_posterior": {k: v for k, v in servoed_posterior.items() if k != "runs"},
              "scene_options": {"world": config.world, "options": list(config.world_options),
                                **scene_config.options(), "capture": capture.as_record()},
              "camera_fit": camera_fit,
              "choices": {**{f"{key} {name}": choice for key, run in (("refine", refined),
                                                                      ("refine_geometry", refined_geometry),
                                                                      ("refine_posterior", refined_posterior))
                             for name, choice in run.get("choices", {}).items()},
                          **({"servo_policy": servo_choice} if servo_choice else {})},
              "phase_seconds": phases.seconds, "phase_compiling": phases.compiling, "seconds": time.perf_counter() - started,
              "expected_seconds": expected_total_s(config),
              "data": [{"split": r.split, "buildings": r.buildings, "images": r.images, "pairs": r.pairs,
                        "image_sizes": sorted({f"{w}x{h}" for w, h in r.image_sizes})} for r in reports]}
    write_text_atomic(out / "metrics.json", json.dumps(result, indent=2, default=str))
    report_path = write_report(out, config, exps, result, predictions)
    print(f"\nwrote {report_path} (with its figures), {out / 'metrics.json'} and {zip_path}; runs in "
          f"{out}/<experiment>/ ({_duration(result['seconds'])})")
    return result


