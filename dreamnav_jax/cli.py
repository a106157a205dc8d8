"""The `dreamnav` command (also `python -m dreamnav_jax`). Heavy imports happen inside each command."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path

from dreamnav_jax.errors import UserError


def _cmd_check_data(args) -> int:
    from dreamnav_jax.pairuav.check import check_data, format_report

    reports = check_data(args.root, args.split or None, images=not args.no_images, progress=not args.quiet)
    print(format_report(reports))
    n_errors = sum(len(r.errors) for r in reports)
    if n_errors:
        print(f"\n{n_errors} error(s) in {args.root}", file=sys.stderr)
        return 1
    return 0


def _cmd_index(args) -> int:
    from dreamnav_jax.pairuav.dataset import index_cache_path, load_index

    index = load_index(args.root, args.split, rebuild=args.rebuild, progress=not args.quiet)
    print(f"{args.split}: {len(index)} pairs, {len(index.buildings)} buildings, {len(index.images)} images, "
          f"{'labelled' if index.labelled else 'unlabelled'}; cached in {index_cache_path(args.root, args.split)}")
    return 0


def _expected_lines(args) -> int | None:
    from dreamnav_jax.pairuav.submit import OFFICIAL_TEST_PAIRS

    if args.expected_lines is not None:
        return args.expected_lines
    if args.data is not None:
        from dreamnav_jax.pairuav.dataset import load_index

        return len(load_index(args.data, args.split, progress=not args.quiet))
    return OFFICIAL_TEST_PAIRS


def _cmd_submit(args) -> int:
    from dreamnav_jax.pairuav import submit

    if args.check is not None:
        expected = _expected_lines(args)
        heading, _, warnings = submit.read_submission(args.check, expected_lines=expected)
        for w in warnings:
            print(f"warning: {w}")
        print(f"{args.check}: valid, {len(heading)} predictions")
        return 0
    if args.pred is None or args.data is None or args.out is None:
        raise UserError("dreamnav submit: give --pred, --data and --out to write a submission, or --check ZIP to validate one")
    from dreamnav_jax.fileio import output_file
    from dreamnav_jax.pairuav.dataset import load_index
    from dreamnav_jax.pairuav.predictions import align, load_predictions

    output_file(args.out, "submit --out", inputs=[args.pred])
    index = load_index(args.data, args.split, progress=not args.quiet)
    heading, range_m = align(load_predictions(args.pred), index, source=str(args.pred), extra_rows=args.extra_rows)
    out = submit.write_submission(args.out, heading, range_m)
    _, _, warnings = submit.read_submission(out, expected_lines=len(index))
    for w in warnings:
        print(f"warning: {w}")
    print(f"wrote {out}: {len(index)} lines in the sorted order of {Path(args.data) / args.split}")
    return 0


def _cmd_score(args) -> int:
    import numpy as np

    from dreamnav_jax.pairuav import metrics, submit
    from dreamnav_jax.pairuav.dataset import load_index, load_labels
    from dreamnav_jax.pairuav.predictions import align, load_predictions

    if (args.pred is None) == (args.submission is None):
        raise UserError("dreamnav score: give exactly one of --pred FILE.npz or --submission FILE.zip")
    index = load_index(args.data, args.split, progress=not args.quiet)
    gt, source_frame = load_labels(index)
    if args.pred is not None:
        heading, range_m = align(load_predictions(args.pred), index, source=str(args.pred), extra_rows=args.extra_rows)
        name = Path(args.pred).name
    else:
        heading, range_m, _ = submit.read_submission(args.submission, expected_lines=len(index))
        name = Path(args.submission).name
    summary = metrics.summarize(np.stack([heading, range_m], axis=1), gt, source_frame)
    print(metrics.metrics_table({name: summary}))
    return 0


def _cmd_synth(args) -> int:
    from dreamnav_jax.synth import world
    from dreamnav_jax.synth.capture import parse_world_options

    scene_config, capture = parse_world_options(args.world, args.world_preset)
    if args.montage is not None:
        style = args.style if args.style != "mix" else world.styles_for(args.split, "mix")[0]
        path = world.write_montage(args.montage, seed=args.seed, style=style, size_px=args.size,
                                   supersample=args.supersample, config=scene_config, capture=capture)
        print(f"wrote {path}")
        return 0
    if args.out is None:
        raise UserError("dreamnav synth: give --out DIR to write a data set, or --montage FILE.png")
    counts = world.synth_split(args.out, buildings=args.buildings, split=args.split, style=args.style, seed=args.seed,
                               size_px=args.size, supersample=args.supersample, masked=args.masked,
                               config=scene_config, capture=capture, progress=not args.quiet)
    print(f"{args.out}: {counts['written']} building(s) rendered, {counts['skipped']} already there")
    return 0


# the config class each command trains or evaluates (module, class name): imported only when checked
CONFIG_CLASSES = {"features": "coarse", "train-coarse": "coarse", "eval-coarse": "coarse", "eval-geometric": "coarse",
                  "train-vae": "vae", "train-verifier": "verifier", "train-world": "world", "eval-world": "world",
                  "refine-eval": "refine", "servo": "servo"}


# the commands that evaluate a finished run: with --workdir alone they read the config the run recorded
EVALUATING = ("eval-coarse", "eval-world", "refine-eval", "servo")


def _config_class(command: str):
    kind = CONFIG_CLASSES.get(command)
    if kind == "coarse":
        from dreamnav_jax.coarse.train import TrainConfig as wanted
    elif kind == "vae":
        from dreamnav_jax.refine.autoencoder import VAETrainConfig as wanted
    elif kind == "refine":
        from dreamnav_jax.refine.refine_eval import RefineEvalConfig as wanted
    elif kind == "servo":
        from dreamnav_jax.servo import ServoConfig as wanted
    elif kind == "world":
        from dreamnav_jax.refine.train import WorldTrainConfig as wanted
    elif kind == "verifier":
        from dreamnav_jax.refine.verifier import VerifierConfig as wanted
    else:
        return None
    return wanted


def _experiment(args):
    from dreamnav_jax.config import load_experiment

    if getattr(args, "distributed", False):  # before anything touches a device
        from dreamnav_jax import sharding

        sharding.initialize()
    wanted = _config_class(args.command)
    data_root = None if args.data is None else str(args.data)
    if args.config is None:  # an evaluating command on a finished run (EVALUATING)
        if args.workdir is None:
            raise UserError(f"dreamnav {args.command}: give --config, or --workdir of a finished run (its config.json)")
        from dreamnav_jax.config import load_recorded

        return load_recorded(args.workdir, wanted, data_root=data_root, overrides=args.set or ()), args.workdir
    config = load_experiment(args.config, data_root=data_root, steps=args.steps, overrides=args.set or ())
    if wanted is not None:
        if not isinstance(config, wanted):
            raise UserError(f"{args.config} holds a {type(config).__name__}; dreamnav {args.command} needs a "
                            f"{wanted.__name__} (see experiments/README.md for which file is which)")
    workdir = args.workdir or Path("runs") / config.name
    return config, workdir


def _cmd_features(args) -> int:
    import time

    from dreamnav_jax.coarse.train import load_data
    from dreamnav_jax.pairuav.dataset import index_cache_path

    config, _ = _experiment(args)
    started = time.perf_counter()
    data = load_data(config, progress=not args.quiet, split=args.split, features=True, rebuild=args.rebuild)
    f = data.features
    print(f"{data.index.pair_dir}: {len(data.index.images)} images cached at {config.coarse.image_px} px, "
          f"{int(f.valid.sum())} keypoints ({f.valid.sum(axis=1).mean():.0f} per image, at most "
          f"{config.features.max_keypoints}; extractor {config.features.extractor}) in {time.perf_counter() - started:.0f} s; "
          f"train-coarse and eval-coarse read them from the caches in {index_cache_path(data.index.root, data.index.split).parent}")
    return 0


def _cmd_train_coarse(args) -> int:
    from dreamnav_jax.coarse.train import train
    from dreamnav_jax.pairuav import metrics

    config, workdir = _experiment(args)
    result = train(config, workdir, progress=not args.quiet)
    print(metrics.metrics_table({f"{config.name} (validation subset)": result}))
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints in {workdir}/checkpoints")
    return 0


def _cmd_eval_coarse(args) -> int:
    from dreamnav_jax import sharding
    from dreamnav_jax.coarse.evaluate import evaluate, evaluate_snapped

    config, workdir = _experiment(args)
    evaluate(config, workdir, args.split, progress=not args.quiet)
    if args.snap and sharding.is_main_process():  # from the predictions process 0 wrote
        evaluate_snapped(config, workdir, args.split, progress=not args.quiet)
    return 0


def _cmd_eval_geometric(args) -> int:
    from dreamnav_jax.coarse.evaluate import evaluate_geometric

    config, _ = _experiment(args)
    evaluate_geometric(config, args.workdir or Path("runs") / "geometric", args.split, hfov_deg=args.hfov_deg,
                       progress=not args.quiet)
    return 0


def _cmd_train_vae(args) -> int:
    from dreamnav_jax.refine.autoencoder import train

    config, workdir = _experiment(args)
    result = train(config, workdir, progress=not args.quiet)
    print(f"{config.name}: validation PSNR {result['psnr_db']:.2f} dB, SSIM {result['ssim']:.3f} (blurred copy "
          f"{result['blur_psnr_db']:.2f} dB, {result['blur_ssim']:.3f}); latent scale {result['scaling_factor']:.4f}")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png, {workdir}/latent_scale.json and checkpoints")
    return 0


def _cmd_train_verifier(args) -> int:
    from dreamnav_jax.refine.verifier import train

    config, workdir = _experiment(args)
    result = train(config, workdir, progress=not args.quiet)
    print(f"{config.name}: validation cross-entropy {result['val_loss']:.3f}; the truth first among its "
          f"{config.negatives + 1} candidates on {100 * result['val_top1']:.1f} % of the held-out pairs")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints")
    return 0


def _cmd_train_world(args) -> int:
    from dreamnav_jax.refine.train import train

    config, workdir = _experiment(args)
    result = train(config, workdir, progress=not args.quiet, rebuild=args.rebuild)
    print(f"{config.name} ({config.world.phase}): validation L_diff {result['val_loss']:.4f}")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints in {workdir}/checkpoints")
    return 0


def _cmd_fit_fov(args) -> int:
    import json

    from dreamnav_jax.data.fov import CAMERA_FIT_SUFFIX, fitted_camera
    from dreamnav_jax.fileio import write_text_atomic

    fit = fitted_camera(args.data, args.split, pairs=args.pairs, size_px=args.size, seed=args.seed,
                        progress=not args.quiet)
    print(f"field of view {fit['hfov_deg']:.2f} deg (the warp's best fit on {fit['pairs']} pairs of {args.split} at "
          f"{fit['size_px']} px); pitch {fit['pitch_deg']:.0f} deg ({fit['pitch']}); distance model: "
          f"{fit['distance_model']}. Recorded in {args.data / (args.split + CAMERA_FIT_SUFFIX)}: refine-eval and servo "
          f"on this data root refuse a world model of another camera; set --set world.warp_hfov_deg={fit['hfov_deg']:.2f}")
    if args.out:
        write_text_atomic(args.out, json.dumps(fit, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


def _cmd_eval_world(args) -> int:
    from dreamnav_jax.refine.fidelity import evaluate_world

    config, workdir = _experiment(args)
    from dreamnav_jax.refine.fidelity import HELDOUT

    splits = tuple(args.split or ("test_labelled", HELDOUT))
    evaluate_world(config, workdir, splits, pairs=args.pairs, ddim_steps=args.ddim_steps, seed=args.seed,
                   progress=not args.quiet)
    print(f"wrote {workdir}/world-eval.json and " + ", ".join(f"{workdir}/world-{s}.png" for s in splits))
    return 0


def _cmd_refine_eval(args) -> int:
    import dataclasses

    from dreamnav_jax.refine.refine_eval import refine_eval

    config, workdir = _experiment(args)
    changes = {k: v for k, v in (("split", args.split), ("pairs", args.pairs)) if v is not None}
    refine_eval(dataclasses.replace(config, **changes), workdir, progress=not args.quiet)
    return 0


def _cmd_servo(args) -> int:
    import dataclasses

    from dreamnav_jax.servo import servo

    config, workdir = _experiment(args)
    changes = {k: v for k, v in (("split", args.split), ("episodes", args.episodes), ("max_steps", args.max_steps),
                                 ("noise_heading_deg", args.noise_heading_deg), ("noise_range_m", args.noise_range_m))
               if v is not None}
    servo(dataclasses.replace(config, **changes), workdir, progress=not args.quiet)
    return 0


def _cmd_predict(args) -> int:
    import json

    import numpy as np

    from dreamnav_jax.fileio import save_npz_atomic
    from dreamnav_jax.pairuav.image_files import load_image
    from dreamnav_jax.predictor import load_predictor, read_pairs_file, to_json

    if args.pairs is not None and args.src is not None:
        raise UserError("dreamnav predict: give SRC TGT (two image files), or --pairs FILE, not both")
    if args.pairs is None and (args.src is None or args.tgt is None):
        raise UserError("dreamnav predict: give two image files, SRC TGT (or --pairs FILE of SRC TGT lines)")
    if args.out is not None and args.pairs is None:
        raise UserError("dreamnav predict: --out writes the rows of --pairs; for one pair use --json")
    listed = read_pairs_file(args.pairs) if args.pairs else [(None, args.src, args.tgt)]
    pairs = [(src, tgt) for _, src, tgt in listed]

    def where(number: int) -> str:  # what an error about the number-th pair names: its line of the pairs file
        return f"pairs file {args.pairs}, line {listed[number - 1][0]}: " if args.pairs else ""

    for number, (src, tgt) in enumerate(pairs, 1):  # every file checked before any model loads
        for path in (src, tgt):
            if not Path(path).is_file():
                raise UserError(f"{where(number)}image {path} " + ("is a folder, not an image file"
                                                                   if Path(path).is_dir() else "does not exist"))
    if args.out is not None:  # before the work, not after it: never one of the images or the pairs file
        from dreamnav_jax.fileio import output_file

        output_file(args.out, "predict --out", inputs=[args.pairs, *(p for pair in pairs for p in pair)])
    predictor = load_predictor(args.run, args.refine, method=args.method, snap=args.snap)
    rows = []
    for number, (src, tgt) in enumerate(pairs, 1):
        try:
            src_image, tgt_image = load_image(src), load_image(tgt)
            result = predictor(src_image, tgt_image)
        except UserError as e:
            raise UserError(f"{where(number)}{e}") from None
        rows.append(result.action)
        if args.json:
            sizes = ((src_image.shape[1], src_image.shape[0]), (tgt_image.shape[1], tgt_image.shape[0]))
            record = to_json(result, src=src, tgt=tgt, sizes=sizes, predictor=predictor)
            print(json.dumps({"line": number, **record} if args.pairs else record))
        elif args.pairs:
            print(f"{number}\t{result.action[0]:.2f}\t{result.action[1]:.2f}\t{src}\t{tgt}")
        else:
            print(f"heading_deg {result.action[0]:.2f}  range_m {result.action[1]:.2f}")
            print(f"  Stage I ({predictor.coarse_run}): {result.stage_i[0]:.2f} deg, {result.stage_i[1]:.2f} m")
            if result.snapped is not None:
                print(f"  snapped to the label lattice: {result.snapped[0]:.2f} deg, {result.snapped[1]:.2f} m")
            if result.refined is not None:
                print(f"  Stage II ({result.method}, {predictor.refine_run}): {result.refined[0]:.2f} deg, "
                      f"{result.refined[1]:.2f} m; {len(result.scores)} candidates, lower scores better:")
                order = np.argsort(result.scores)[:9]
                for i in order:
                    print(f"    {result.candidates[i][0]:8.2f} deg {result.candidates[i][1]:8.2f} m  "
                          f"score {result.scores[i]:.5f}")
    if args.out is not None:
        actions = np.stack(rows)
        save_npz_atomic(args.out, heading_deg=actions[:, 0], range_m=actions[:, 1],
                        line=np.arange(1, len(rows) + 1, dtype=np.int64))
        print(f"wrote {args.out} ({len(rows)} rows: heading_deg, range_m, line = the pairs file's pair number)")
    return 0


def _cmd_demo(args) -> int:
    import dataclasses

    from dreamnav_jax.demo import DemoConfig, make_demo_data, run_demo

    config = DemoConfig.quick_config() if args.quick else DemoConfig()
    if args.world_preset is not None or args.world:
        from dreamnav_jax.synth.capture import parse_world_options

        world = args.world_preset or config.world
        parse_world_options(tuple(args.world or ()), world)  # a bad option: one line naming it, before any work
        config = dataclasses.replace(config, world=world, world_options=tuple(args.world or ()))
    out = args.out or Path("runs/demo-quick" if args.quick else "runs/demo")
    if args.data_only:
        make_demo_data(out / "data", config, progress=not args.quiet)
        print(f"demo data set in {out / 'data'}")
        return 0
    run_demo(out, config, progress=not args.quiet)
    return 0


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

    p = add("check-data", _cmd_check_data, "check a PairUAV data root and report every problem",
            "Counts buildings, images and pairs of every split (S/ beside S_tour/) of ROOT, and reports missing "
            "or unreadable images, JSON that does not parse, image paths outside the data root, labels out of "
            "range, and labels that disagree with the protocol's closed form. Exits 1 if it found errors.")
    p.add_argument("root", type=Path, help="data root holding e.g. train/ and train_tour/")
    p.add_argument("--split", action="append", help="check only this split (repeatable); default: all found")
    p.add_argument("--no-images", action="store_true", help="skip decoding the images (faster)")

    p = add("index", _cmd_index, "build (or reuse) the cached pair index of a split",
            "Parses every pair file of a split once into a compact array index cached in ROOT/.dreamnav/ "
            "(or the user cache if ROOT is read-only); later runs reuse it until a folder of the split changes.")
    p.add_argument("root", type=Path)
    p.add_argument("--split", default="train")
    p.add_argument("--rebuild", action="store_true", help="ignore the cache and parse everything again")

    p = add("submit", _cmd_submit, "write or validate a benchmark submission zip",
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

    p = add("score", _cmd_score, "score predictions or a submission against a labelled split",
            "Prints MAE_R, MAE_H, AVG, SR (polar and 3-D) and the challenge score of predictions against the "
            "split's labels, or against ROOT/<split>_key.npz for a synthetic masked test split.")
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--pred", type=Path, help="predictions .npz")
    p.add_argument("--submission", type=Path, help="submission zip")
    p.add_argument("--extra-rows", choices=("error", "warn"), default="error",
                   help="predictions for pairs outside the split: an error (default), or a warning that counts them")

    p = add("fit-fov", _cmd_fit_fov, "estimate the cameras' field of view from labelled pairs (the warp's one parameter)",
            "The real renders' field of view is not published. Warps seeded training pairs by the protocol's ground-"
            "plane homography (pairuav/warp.py) at each field of view from 20 to 100 degrees and keeps the one that "
            "aligns them best (a parabola through the best three). Give the result to a geometry-aware world model "
            "as world.warp_hfov_deg; --out records it (e.g. in the run folder).")
    p.add_argument("--data", type=Path, required=True, help="data root")
    p.add_argument("--split", default="train", help="a labelled split (default train)")
    p.add_argument("--pairs", type=int, default=256, help="seeded pairs of two different frames (default 256)")
    p.add_argument("--size", type=int, default=64, help="image side the pairs are resized to (default 64)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="JSON file to write the fit into")

    p = add("synth", _cmd_synth, "render a synthetic PairUAV split (or a montage of one building)",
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

    for name, func, help_text, description in (
        ("train-coarse", _cmd_train_coarse, "train Stage I (dual-cue ViT) or an ablation, resuming if interrupted",
         "Trains the coarse pose estimator of an experiment config (experiments/*.py, a get_config() each) "
         "with AdamW and a warm-up + cosine schedule; checkpoints with orbax and resumes from the newest one; "
         "validates on held-out buildings; writes log.jsonl and curves.png into the workdir."),
        ("eval-coarse", _cmd_eval_coarse, "evaluate a trained Stage I run on a split",
         "Predicts every pair of a split with the newest checkpoint, prints the metrics table, writes the "
         "predictions, and for an unlabelled split the submission zip; with --snap, again snapped to the "
         "protocol's label lattice."),
        ("eval-geometric", _cmd_eval_geometric, "evaluate the training-free geometric baseline on a split",
         "Fits the ground-plane homography between the two views with OpenCV (RANSAC, on the config's cached "
         "SIFT matches) and predicts the label of the orbit frame pair whose model homography is nearest. "
         "Writes into runs/geometric unless --workdir is given."),
        ("features", _cmd_features, "extract and cache a split's SIFT features and model-size images (Stage I's inputs)",
         "Builds the caches train-coarse and eval-coarse read, in <data root>/.dreamnav (or, for a data root this user cannot "
         "write, in $XDG_CACHE_HOME/dreamnav/<hash of the root>, ~/.cache by default): the split's images at the config's "
         "model size, and its keypoints and descriptors. Optional (training builds them when missing); run it once per "
         "split to see the extraction's time and keypoint counts before training."),
        ("train-vae", _cmd_train_vae, "train Stage II's autoencoder (the world model's VAE) on a split's images",
         "Trains the KL autoencoder of an experiment config (e.g. experiments/synth_vae.py) on the images of the "
         "training buildings (L1 + L2 + a small KL term), validates PSNR/SSIM on held-out buildings against a "
         "blurred copy, and writes the latent scaling factor; resumes from the newest checkpoint."),
        ("train-verifier", _cmd_train_verifier, "train the learned verifier (a scorer past the paper: verify/...)",
         "Trains the small CNN of an experiment config (e.g. experiments/synth_verifier.py) that scores how well the "
         "source, warped to a candidate label by the ground plane with the gain correction, explains the target: a "
         "softmax over the truth and sampled labels of the training buildings' pairs, validated on held-out buildings. "
         "The field of view is fitted on the training split unless the config sets it; resumes from its checkpoint."),
        ("train-world", _cmd_train_world, "train Stage II's world model (one phase: pretrain or finetune)",
         "Trains the pose-conditioned diffusion world model (UNet + ControlNet + pose encoder, LoRA in the "
         "finetune phase) of an experiment config on the split's labelled pairs: the target's VAE latent is "
         "denoised, the source image is the ControlNet hint, the label the pose. Needs the config's trained VAE."),
        ("eval-world", _cmd_eval_world, "measure the world model's imagination against the synthetic world's truth",
         "Imagines the view after the true action and after the 3x3 grid of candidate actions for seeded pairs "
         "of a labelled synthetic split, and reports PSNR/SSIM against the target and the true renders, the "
         "copy-the-source floor, the VAE ceiling and the pose sensitivity; writes world-<split>.json and .png."),
        ("refine-eval", _cmd_refine_eval, "Stage I + Stage II (refine) on a seeded subset of a split, beside Stage I",
         "Predicts a seeded subset of a labelled split with the config's Stage I run, refines the predictions with "
         "each of the config's methods (scorer imagine / denoise / oracle x candidates grid / lattice / hybrid), "
         "and prints and writes the metrics table with the selector's accuracy and paired bootstrap intervals of "
         "each change against Stage I (refine-<split>.json and .txt, and each row's predictions)."),
        ("servo", _cmd_servo, "closed-loop servoing in the synthetic world: act, render the new view, repeat",
         "From seeded source poses of a labelled synthetic split, shows each policy (geometric, Stage I, Stage I + "
         "the world model) the current view and the target image, executes its action, renders the new view, and "
         "repeats until the action is below the stop thresholds or the step limit; reports one-step and closed-loop "
         "success within 10 m in 3-D, the final error and the steps (servo-<split>.json, .txt, .png).")):
        p = add(name, func, help_text, description)
        evaluates = name in EVALUATING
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

    p = add("predict", _cmd_predict, "the trained method on your own image pair: the action from SRC's view to TGT's",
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

    p = add("demo", _cmd_demo, "run the main job end to end on a small example it makes itself",
            "Renders a small synthetic data set in the PairUAV layout (reused on later runs), checks it, trains "
            "Stage I and the ablation rows and evaluates them with the baselines on the unseen masked test split, "
            "trains the VAE and the world model (both phases), refines Stage I on a seeded test subset, servos in "
            "closed loop, writes a submission from Stage I and the report (report.md and its figures).")
    p.add_argument("--out", type=Path, help="output folder (default runs/demo, or runs/demo-quick with --quick)")
    p.add_argument("--quick", action="store_true", help="the same pipeline at toy scale, in minutes (its numbers "
                   "mean nothing)")
    p.add_argument("--data-only", action="store_true", help="only render the demo data set (for make train-coarse)")
    p.add_argument("--world-preset", help="the synthetic world: harder (the default: towers and tall trees, another "
                   "camera, auto exposure, pose noise, WebP 75 test images) or protocol (the world the plane's warp "
                   "solves); give it another --out (e.g. runs/demo-protocol): a data set keeps the world it was rendered with")
    p.add_argument("--world", action="append", metavar="FIELD=VALUE", help="a world option over the preset (as "
                   "dreamnav synth --world; repeatable)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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
