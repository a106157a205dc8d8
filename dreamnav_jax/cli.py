"""The `dreamnav` command (also `python -m dreamnav_jax`). Heavy imports happen inside each command."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from dreamnav_jax import commands, compiles
from dreamnav_jax.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dreamnav",
        description="DreamNav in JAX: tools for the PairUAV benchmark (data checks, indexing, scoring, submission).",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, func, help_text, description):
        p = sub.add_parser(name, help=help_text, description=description)
        p.add_argument("--quiet", action="store_true", help="no progress bars")
        p.set_defaults(func=func)
        return p

    _data_commands(add)
    _experiment_commands(add)
    _use_commands(add)
    return parser


def _data_commands(add) -> None:
    """The data set's commands: check-data, index, submit, score, fit-fov, synth."""
    p = add("check-data", commands.cmd_check_data, "check a PairUAV data root and report every problem",
            "Counts buildings, images and pairs of every split (S/ beside S_tour/) of ROOT, and reports missing "
            "or unreadable images, JSON that does not parse, image paths outside the data root, labels out of "
            "range, and labels that disagree with the protocol's closed form. Exits 1 if it found errors.")
    p.add_argument("root", type=Path, help="data root holding e.g. train/ and train_tour/")
    p.add_argument("--split", action="append", help="check only this split (repeatable); default: all found")
    p.add_argument("--no-images", action="store_true", help="skip decoding the images (faster)")

    p = add("index", commands.cmd_index, "build (or reuse) the cached pair index of a split",
            "Parses every pair file of a split once into a compact array index cached in ROOT/.dreamnav/ "
            "(or the user cache if ROOT is read-only); later runs reuse it until a folder of the split changes.")
    p.add_argument("root", type=Path)
    p.add_argument("--split", default="train")
    p.add_argument("--rebuild", action="store_true", help="ignore the cache and parse everything again")

    p = add("submit", commands.cmd_submit, "write or validate a benchmark submission zip",
            "Writes result.txt (one 'heading range' line per test pair, in the sorted test-JSON order) into a "
            "zip from a predictions .npz, or with --check validates an existing zip: only result.txt at its root, "
            "the line count, every line two finite numbers.")
    p.add_argument("--pred", type=Path, help="predictions .npz (keys, heading_deg, range_m)")
    p.add_argument("--data", type=Path, help="data root holding the test split")
    p.add_argument("--split", default="test")
    p.add_argument("--out", type=Path, help="submission zip to write")
    p.add_argument("--check", type=Path, metavar="ZIP", help="validate this submission instead of writing one")
    p.add_argument("--expected-lines", type=int, help="line count for --check (default: the split's pairs "
                   "with --data, else the official 2,773,116)")
    p.add_argument("--extra-rows", choices=("error", "warn"), default="error",
                   help="predictions for pairs outside the split: an error (default), or a warning that counts them")

    p = add("score", commands.cmd_score, "score predictions or a submission against a labelled split",
            "Prints MAE_R, MAE_H, AVG, SR (polar and 3-D) and the challenge score of predictions against the "
            "split's labels, or against ROOT/<split>_key.npz for a synthetic masked test split.")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--pred", type=Path, help="predictions .npz")
    p.add_argument("--submission", type=Path, help="submission zip")
    p.add_argument("--extra-rows", choices=("error", "warn"), default="error",
                   help="predictions for pairs outside the split: an error (default), or a warning that counts them")

    p = add("fit-fov", commands.cmd_fit_fov, "estimate the cameras' field of view from labelled pairs (the warp's one parameter)",
            "The real renders' field of view is not published. Matches the SIFT features of seeded training pairs "
            "(the feature cache Stage I uses) and keeps the field of view whose epipolar lines, drawn from each "
            "pair's label and source frame, pass nearest the matches (coarse/fov.py): buildings and trees obey them "
            "as the ground does. Also checks the protocol's pitch. Give the result to a geometry-aware world model "
            "as world.warp_hfov_deg; --out records it (e.g. in the run folder).")
    p.add_argument("--data", type=Path, required=True, help="data root")
    p.add_argument("--split", default="train", help="a labelled split (default train)")
    p.add_argument("--pairs", type=int, default=1024, help="seeded pairs of two different frames (default 1024)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="JSON file to write the fit into")

    p = add("synth", commands.cmd_synth, "render a synthetic PairUAV split (or a montage of one building)",
            "Generates procedural campus scenes, renders the 54 orbit frames of each with the JAX ray caster and "
            "writes them in the PairUAV layout with all 2,916 labelled pairs per building and a scene.json "
            "(seed, style) per building. A re-run skips finished buildings. --masked also writes the benchmark's "
            "name-masked test layout (labelled copy in SPLIT_labelled/, answers in SPLIT_key.npz). "
            "--montage FILE.png instead draws frames 1, 10, 20, 30, 40, 54 and a map of one building's scene.")
    p.add_argument("--out", type=Path, help="data root to write into")
    p.add_argument("--buildings", type=int, default=20)
    p.add_argument("--split", default="train", help="split folder name (default train); 'test*' splits draw "
                   "from the unseen test styles under --style mix")
    p.add_argument("--style", default="mix", help="mix (the split's own campuses), or one of: redbrick, modern, "
                   "garden, desert")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=256, help="image side in pixels (256 for CPU work, 512 like the real data)")
    p.add_argument("--supersample", type=int, default=1, help="k x k rays per pixel (anti-aliasing, k^2 the cost)")
    p.add_argument("--masked", action="store_true", help="also write the name-masked test layout")
    p.add_argument("--montage", type=Path, metavar="FILE.png", help="write a montage of building --seed instead")
    p.add_argument("--world-preset", default="protocol", help="protocol (low buildings, the protocol's camera, exact "
                   "poses; the default) or harder (towers and tall trees, another camera, auto exposure, pose noise, "
                   "WebP 75 test images): synth.capture.WORLD_PRESETS")
    p.add_argument("--world", action="append", metavar="FIELD=VALUE", help="a world option over the preset, e.g. "
                   "height_scale=2.5, tower_share=0.1, tree_height_m=4,20, hfov_deg=52, pitch_deg=40, "
                   "distance_model=altitude, exposure_sigma=0.1, white_balance_sigma=0.03, pose_heading_sigma_deg=1, "
                   "pose_range_sigma_m=2, test_quality=75 (repeatable; recorded in every scene.json)")


def _experiment_commands(add) -> None:
    """The commands of an experiment file (train, evaluate, refine-eval, servo), with their shared arguments."""
    for name, func, help_text, description in (
        ("train-coarse", commands.cmd_train_coarse, "train Stage I (dual-cue ViT) or an ablation, resuming if interrupted",
         "Trains the coarse pose estimator of an experiment config (experiments/*.py, a get_config() each) "
         "with AdamW and a warm-up + cosine schedule; checkpoints with orbax and resumes from the newest one; "
         "validates on held-out buildings; writes log.jsonl and curves.png into the workdir."),
        ("eval-coarse", commands.cmd_eval_coarse, "evaluate a trained Stage I run on a split",
         "Predicts every pair of a split with the newest checkpoint, prints the metrics table, writes the "
         "predictions, and for an unlabelled split the submission zip; with --snap, again snapped to the "
         "protocol's label lattice."),
        ("eval-geometric", commands.cmd_eval_geometric, "evaluate the training-free geometric baseline on a split",
         "Fits the ground-plane homography between the two views with OpenCV (RANSAC, on the config's cached "
         "SIFT matches) and predicts the label of the orbit frame pair whose model homography is nearest. "
         "Writes into runs/geometric unless --workdir is given."),
        ("features", commands.cmd_features, "extract and cache a split's SIFT features and model-size images (Stage I's inputs)",
         "Builds the caches train-coarse and eval-coarse read, in <data root>/.dreamnav (or, for a data root this user cannot "
         "write, in $XDG_CACHE_HOME/dreamnav/<hash of the root>, ~/.cache by default): the split's images at the config's "
         "model size, and its keypoints and descriptors. Optional (training builds them when missing); run it once per "
         "split to see the extraction's time and keypoint counts before training."),
        ("train-vae", commands.cmd_train_vae, "train Stage II's autoencoder (the world model's VAE) on a split's images",
         "Trains the KL autoencoder of an experiment config (e.g. experiments/synth_vae.py) on the images of the "
         "training buildings (L1 + L2 + a small KL term), validates PSNR/SSIM on held-out buildings against a "
         "blurred copy, and writes the latent scaling factor; resumes from the newest checkpoint."),
        ("train-verifier", commands.cmd_train_verifier, "train the learned verifier (a scorer past the paper: verify/...)",
         "Trains the small CNN of an experiment config (e.g. experiments/synth_verifier.py) that scores how well the "
         "source, warped to a candidate label by the ground plane with the gain correction, explains the target: a "
         "softmax over the truth and sampled labels of the training buildings' pairs, validated on held-out buildings. "
         "The field of view is fitted on the training split unless the config sets it; resumes from its checkpoint."),
        ("train-world", commands.cmd_train_world, "train Stage II's world model (one phase: pretrain or finetune)",
         "Trains the pose-conditioned diffusion world model (UNet + ControlNet + pose encoder, LoRA in the "
         "finetune phase) of an experiment config on the split's labelled pairs: the target's VAE latent is "
         "denoised, the source image is the ControlNet hint, the label the pose. Needs the config's trained VAE."),
        ("eval-world", commands.cmd_eval_world, "measure the world model's imagination against the synthetic world's truth",
         "Imagines the view after the true action and after the 3x3 grid of candidate actions for seeded pairs "
         "of a labelled synthetic split, and reports PSNR/SSIM against the target and the true renders, the "
         "copy-the-source floor, the VAE ceiling and the pose sensitivity; writes world-<split>.json and .png."),
        ("refine-eval", commands.cmd_refine_eval, "Stage I + Stage II (refine) on a seeded subset of a split, beside Stage I",
         "Predicts a seeded subset of a labelled split with the config's Stage I run, refines the predictions with "
         "each of the config's methods (scorer imagine / denoise / oracle x candidates grid / lattice / hybrid), "
         "and prints and writes the metrics table with the selector's accuracy and paired bootstrap intervals of "
         "each change against Stage I (refine-<split>.json and .txt, and each row's predictions)."),
        ("servo", commands.cmd_servo, "closed-loop servoing in the synthetic world: act, render the new view, repeat",
         "From seeded source poses of a labelled synthetic split, shows each policy (geometric, Stage I, Stage I + "
         "the world model) the current view and the target image, executes its action, renders the new view, and "
         "repeats until the action is below the stop thresholds or the step limit; reports one-step and closed-loop "
         "success within 10 m in 3-D, the final error and the steps (servo-<split>.json, .txt, .png).")):
        p = add(name, func, help_text, description)
        evaluates = name in commands.EVALUATING
        p.add_argument("--config", type=Path, required=not evaluates,
                       help="experiment file, e.g. experiments/synth_demo.py"
                       + ("; default: the config recorded in --workdir (its config.json), as the run was made"
                          if evaluates else ""))
        p.add_argument("--workdir", type=Path, help="run folder (default runs/<config name>)")
        p.add_argument("--data", type=Path, help="data root (default: the config's)")
        p.add_argument("--steps", type=int, help="training steps (default: the config's)")
        p.add_argument("--set", action="append", metavar="FIELD=VALUE",
                       help="override a config field by its dotted path, e.g. --set coarse.cues.tau=0.3 "
                       "(repeatable; applied after --data and --steps)")
        if name in ("train-coarse", "train-vae", "train-world", "eval-coarse"):
            p.add_argument("--distributed", action="store_true",
                           help="one process of a multi-host run: start JAX's distributed runtime from the environment "
                           "(SLURM's, or DREAMNAV_COORDINATOR, DREAMNAV_NUM_PROCESSES, DREAMNAV_PROCESS_ID); run the "
                           "same command on every host (README: Training on several GPUs or hosts)")
        if name == "eval-world":
            p.add_argument("--split", action="append", help="a labelled split with scene files, or train_heldout (the "
                           "training split's held-out buildings); repeatable (default: test_labelled and train_heldout)")
            p.add_argument("--pairs", type=int, default=32, help="seeded pairs to imagine (default 32)")
            p.add_argument("--ddim-steps", type=int, default=20, help="DDIM steps per view (default 20)")
            p.add_argument("--seed", type=int, default=0)
        elif name == "refine-eval":
            p.add_argument("--split", help="a labelled split (default: the config's, test_labelled)")
            p.add_argument("--pairs", type=int, help="seeded pairs (default: the config's; 0 = all)")
        elif name == "servo":
            p.add_argument("--split", help="a labelled synthetic split (default: the config's, test_labelled)")
            p.add_argument("--episodes", type=int, help="seeded episodes (default: the config's)")
            p.add_argument("--max-steps", type=int, help="step limit per episode (default: the config's)")
            p.add_argument("--noise-heading-deg", type=float, help="actuator noise on each executed heading (std)")
            p.add_argument("--noise-range-m", type=float, help="actuator noise on each executed range (std)")
        elif name == "features":
            p.add_argument("--split", help="a split folder (default: the config's training split)")
            p.add_argument("--rebuild", action="store_true", help="build the index, image and feature caches again "
                           "even when they look current")
        elif name == "train-world":
            p.add_argument("--rebuild", action="store_true", help="build the index, image and latent caches again "
                           "even when they look current")
        elif name in ("eval-coarse", "eval-geometric"):
            p.add_argument("--split", default="val", help="val (held-out training buildings), or a split folder "
                           "such as test_labelled or test")
        if name == "eval-geometric":
            p.add_argument("--hfov-deg", type=float, default=60.0, help="the cameras' field of view the model "
                           "homographies assume (default 60, the protocol's stand-in; fit yours: dreamnav fit-fov)")
        if name == "eval-coarse":
            p.add_argument("--snap", action="store_true",
                           help="also report the predictions snapped to the protocol's label lattice, heading and "
                           "range weighted by the run's last validation MAEs (files with a -snapped suffix)")


def _use_commands(add) -> None:
    """What a user runs with the trained method: predict, and the main job, demo."""
    p = add("predict", commands.cmd_predict, "the trained method on your own image pair: the action from SRC's view to TGT's",
            "Prints the action (heading_deg, range_m) that takes the drone from the view SRC to the view TGT: Stage I "
            "of --run, snapped to the label lattice with --snap, refined by Stage II with --refine (a refine-eval "
            "run folder; its best method, or --method). Any image OpenCV reads (JPEG, PNG, WebP; any size; grey or "
            "with alpha) is resized as the runs' caches resize; SIFT runs on the fly, nothing is written but --out.")
    p.add_argument("src", type=Path, nargs="?", help="the current view (an image file)")
    p.add_argument("tgt", type=Path, nargs="?", help="the target view")
    p.add_argument("--run", type=Path, help="a Stage I run folder, e.g. runs/demo/synth_demo (default with --refine: "
                   "the Stage I the refine run used)")
    p.add_argument("--refine", type=Path, help="a refine-eval run folder, e.g. runs/demo/synth_refine_geometry")
    p.add_argument("--method", help="Stage II's scorer/candidates, e.g. warp/all or denoise/hybrid (default: the "
                   "refine run's best)")
    p.add_argument("--snap", action="store_true", help="snap Stage I's action to the nearest likely label")
    p.add_argument("--json", action="store_true", help="one JSON object per pair (actions, candidates, scores, "
                   "image sizes, runs)")
    p.add_argument("--pairs", type=Path, help="a text file of SRC TGT lines (paths relative to it): one row each")
    p.add_argument("--out", type=Path, help="with --pairs: write the rows to this .npz (heading_deg, range_m, line)")

    p = add("demo", commands.cmd_demo, "run the main job end to end on a small example it makes itself",
            "Renders a small synthetic data set in the PairUAV layout (reused on later runs), checks it, trains "
            "Stage I and the ablation rows and evaluates them with the baselines on the unseen masked test split, "
            "trains the VAE and the world model (both phases), refines Stage I on a seeded test subset, servos in "
            "closed loop, writes a submission from Stage I and the report (report.md and its figures).")
    p.add_argument("--out", type=Path, help="output folder (default runs/demo, runs/demo-quick with --quick, "
                   "runs/demo-full with --full)")
    p.add_argument("--quick", action="store_true", help="the same pipeline at toy scale, in minutes (its numbers "
                   "mean nothing)")
    p.add_argument("--full", action="store_true", help="the larger run the docs' figures before stop 53 came from "
                   "(more steps, pairs and episodes; about 66 min on 2 CPU cores against the default's 45)")
    p.add_argument("--data-only", action="store_true", help="only render the demo data set (for make train-coarse)")
    p.add_argument("--one-process", action="store_true", help="run every job in this process, one after another "
                   "(by default Stage II's models train beside Stage I, and the posterior's refine-eval and servo run "
                   "beside the others, in a second process: the same numbers, sooner on 2 or more cores)")
    p.add_argument("--world-preset", help="the synthetic world: harder (the default: towers and tall trees, another "
                   "camera, auto exposure, pose noise, WebP 75 test images) or protocol (the world the plane's warp "
                   "solves); give it another --out (e.g. runs/demo-protocol): a data set keeps the world it was rendered with")
    p.add_argument("--world", action="append", metavar="FIELD=VALUE", help="a world option over the preset (as "
                   "dreamnav synth --world; repeatable)")




def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    compiles.enable_cache()
    try:
        return args.func(args)
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # what no check foresaw: no space, no permission, a name too long, ... in one line
        where = f"{e.filename}: " if e.filename else ""
        print(f"error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return INTERRUPTED


INTERRUPTED = 130  # 128 + SIGINT, as a shell reports a command stopped by Ctrl-C


def entry() -> None:
    """The `dreamnav` command: `main`'s exit status. After a Ctrl-C (whose checkpoint `training.fit` has finished
    writing), the process ends at once with 130: XLA's compile threads can crash the interpreter's teardown (SIGSEGV,
    measured on a Stage I run interrupted while compiling), which would report a crash instead."""
    status = main()
    if status == INTERRUPTED:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(INTERRUPTED)
    sys.exit(status)


if __name__ == "__main__":
    entry()
