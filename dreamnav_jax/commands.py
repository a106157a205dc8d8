"""What each `dreamnav` command does (`cli` parses the arguments and calls one of these). Heavy imports happen inside
each command, so that `dreamnav --help` stays light."""

from __future__ import annotations

import sys
from pathlib import Path

from dreamnav_jax.errors import UserError


def cmd_check_data(args) -> int:
    from dreamnav_jax.pairuav.check import check_data, format_report

    reports = check_data(args.root, args.split or None, images=not args.no_images, progress=not args.quiet)
    print(format_report(reports))
    n_errors = sum(len(r.errors) for r in reports)
    if n_errors:
        print(f"\n{n_errors} error(s) in {args.root}", file=sys.stderr)
        return 1
    return 0


def cmd_index(args) -> int:
    from dreamnav_jax.pairuav.dataset import index_cache_path, load_index

    index = load_index(args.root, args.split, rebuild=args.rebuild, progress=not args.quiet)
    print(f"{args.split}: {len(index)} pairs, {len(index.buildings)} buildings, {len(index.images)} images, "
          f"{'labelled' if index.labelled else 'unlabelled'}; cached in {index_cache_path(args.root, args.split)}")
    return 0


def expected_lines(args) -> int | None:
    from dreamnav_jax.pairuav.submit import OFFICIAL_TEST_PAIRS

    if args.expected_lines is not None:
        return args.expected_lines
    if args.data is not None:
        from dreamnav_jax.pairuav.dataset import load_index

        return len(load_index(args.data, args.split, progress=not args.quiet))
    return OFFICIAL_TEST_PAIRS


def cmd_submit(args) -> int:
    from dreamnav_jax.pairuav import submit

    if args.check is not None:
        expected = expected_lines(args)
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


def cmd_score(args) -> int:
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


def cmd_synth(args) -> int:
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


def config_class(command: str):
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


def experiment_of(args):
    from dreamnav_jax.config import load_experiment

    if getattr(args, "distributed", False):  # before anything touches a device
        from dreamnav_jax import sharding

        sharding.initialize()
    wanted = config_class(args.command)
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


def cmd_features(args) -> int:
    import time

    from dreamnav_jax.coarse.train import load_data
    from dreamnav_jax.pairuav.dataset import index_cache_path

    config, _ = experiment_of(args)
    started = time.perf_counter()
    data = load_data(config, progress=not args.quiet, split=args.split, features=True, rebuild=args.rebuild)
    f = data.features
    print(f"{data.index.pair_dir}: {len(data.index.images)} images cached at {config.coarse.image_px} px, "
          f"{int(f.valid.sum())} keypoints ({f.valid.sum(axis=1).mean():.0f} per image, at most "
          f"{config.features.max_keypoints}; extractor {config.features.extractor}) in {time.perf_counter() - started:.0f} s; "
          f"train-coarse and eval-coarse read them from the caches in {index_cache_path(data.index.root, data.index.split).parent}")
    return 0


def cmd_train_coarse(args) -> int:
    from dreamnav_jax.coarse.train import train
    from dreamnav_jax.pairuav import metrics

    config, workdir = experiment_of(args)
    result = train(config, workdir, progress=not args.quiet)
    print(metrics.metrics_table({f"{config.name} (validation subset)": result}))
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints in {workdir}/checkpoints")
    return 0


def cmd_eval_coarse(args) -> int:
    from dreamnav_jax import sharding
    from dreamnav_jax.coarse.evaluate import evaluate, evaluate_snapped

    config, workdir = experiment_of(args)
    evaluate(config, workdir, args.split, progress=not args.quiet)
    if args.snap and sharding.is_main_process():  # from the predictions process 0 wrote
        evaluate_snapped(config, workdir, args.split, progress=not args.quiet)
    return 0


def cmd_eval_geometric(args) -> int:
    from dreamnav_jax.coarse.evaluate import evaluate_geometric

    config, _ = experiment_of(args)
    evaluate_geometric(config, args.workdir or Path("runs") / "geometric", args.split, hfov_deg=args.hfov_deg,
                       progress=not args.quiet)
    return 0


def cmd_train_vae(args) -> int:
    from dreamnav_jax.refine.autoencoder import train

    config, workdir = experiment_of(args)
    result = train(config, workdir, progress=not args.quiet)
    print(f"{config.name}: validation PSNR {result['psnr_db']:.2f} dB, SSIM {result['ssim']:.3f} (blurred copy "
          f"{result['blur_psnr_db']:.2f} dB, {result['blur_ssim']:.3f}); latent scale {result['scaling_factor']:.4f}")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png, {workdir}/latent_scale.json and checkpoints")
    return 0


def cmd_train_verifier(args) -> int:
    from dreamnav_jax.refine.verifier import train

    config, workdir = experiment_of(args)
    result = train(config, workdir, progress=not args.quiet)
    print(f"{config.name}: validation cross-entropy {result['val_loss']:.3f}; the truth first among its "
          f"{config.negatives + 1} candidates on {100 * result['val_top1']:.1f} % of the held-out pairs")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints")
    return 0


def cmd_train_world(args) -> int:
    from dreamnav_jax.refine.train import train

    config, workdir = experiment_of(args)
    result = train(config, workdir, progress=not args.quiet, rebuild=args.rebuild)
    print(f"{config.name} ({config.world.phase}): validation L_diff {result['val_loss']:.4f}")
    print(f"wrote {workdir}/log.jsonl, {workdir}/curves.png and checkpoints in {workdir}/checkpoints")
    return 0


def cmd_fit_fov(args) -> int:
    import json

    from dreamnav_jax.coarse.fov import CAMERA_FIT_SUFFIX, SAMPSON_PX, fitted_camera
    from dreamnav_jax.fileio import write_text_atomic

    fit = fitted_camera(args.data, args.split, pairs=args.pairs, seed=args.seed, progress=not args.quiet)
    print(f"field of view {fit['hfov_deg']:.2f} deg (the epipolar fit of {fit['matches']} SIFT matches of {fit['pairs']} "
          f"pairs of {args.split}, {fit['inlier_share']:.0%} within {SAMPSON_PX:g} px of their lines); pitch "
          f"{fit['pitch_deg']:.0f} deg ({fit['pitch']}); distance model: {fit['distance_model']}. Recorded in "
          f"{args.data / (args.split + CAMERA_FIT_SUFFIX)}: refine-eval and servo on this data root refuse a world "
          f"model of another camera; set --set world.warp_hfov_deg={fit['hfov_deg']:.2f}")
    if args.out:
        write_text_atomic(args.out, json.dumps(fit, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


def cmd_eval_world(args) -> int:
    from dreamnav_jax.refine.fidelity import evaluate_world

    config, workdir = experiment_of(args)
    from dreamnav_jax.refine.fidelity import HELDOUT

    splits = tuple(args.split or ("test_labelled", HELDOUT))
    evaluate_world(config, workdir, splits, pairs=args.pairs, ddim_steps=args.ddim_steps, seed=args.seed,
                   progress=not args.quiet)
    print(f"wrote {workdir}/world-eval.json and " + ", ".join(f"{workdir}/world-{s}.png" for s in splits))
    return 0


def cmd_refine_eval(args) -> int:
    import dataclasses

    from dreamnav_jax.refine.refine_eval import refine_eval

    config, workdir = experiment_of(args)
    changes = {k: v for k, v in (("split", args.split), ("pairs", args.pairs)) if v is not None}
    refine_eval(dataclasses.replace(config, **changes), workdir, progress=not args.quiet)
    return 0


def cmd_servo(args) -> int:
    import dataclasses

    from dreamnav_jax.servo import servo

    config, workdir = experiment_of(args)
    changes = {k: v for k, v in (("split", args.split), ("episodes", args.episodes), ("max_steps", args.max_steps),
                                 ("noise_heading_deg", args.noise_heading_deg), ("noise_range_m", args.noise_range_m))
               if v is not None}
    servo(dataclasses.replace(config, **changes), workdir, progress=not args.quiet)
    return 0


def cmd_predict(args) -> int:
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


def cmd_demo(args) -> int:
    import dataclasses

    from dreamnav_jax.demo import DemoConfig, make_demo_data, run_demo

    if args.quick and args.full:
        raise UserError("dreamnav demo: --quick and --full are two different runs; give one of them")
    config = DemoConfig.quick_config() if args.quick else DemoConfig.full_config() if args.full else DemoConfig()
    if args.world_preset is not None or args.world:
        from dreamnav_jax.synth.capture import parse_world_options

        world = args.world_preset or config.world
        parse_world_options(tuple(args.world or ()), world)  # a bad option: one line naming it, before any work
        config = dataclasses.replace(config, world=world, world_options=tuple(args.world or ()))
    if args.one_process:
        config = dataclasses.replace(config, side_by_side=False)
    out = args.out or Path("runs/demo-quick" if args.quick else "runs/demo-full" if args.full else "runs/demo")
    if args.data_only:
        make_demo_data(out / "data", config, progress=not args.quiet)
        print(f"demo data set in {out / 'data'}")
        return 0
    run_demo(out, config, progress=not args.quiet)
    return 0
