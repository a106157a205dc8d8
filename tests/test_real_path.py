"""The real-data path, dry-run: the README's commands for a user with the PairUAV download, run through the CLI on a
miniature copy of the real layout (made by the synthetic generator, then stripped of everything the real download
lacks: scene files, the labelled copy of the test split, its answer key), with the `pairuav_*` configs shrunk by
`--set` overrides only. It ends with the submissions the benchmark takes, validated."""

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from dreamnav_jax import cli
from dreamnav_jax.pairuav import dataset, image_files, predictions, submit
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"
TEST_PAIRS = 12  # the masked test split, cut down so that refine can take every pair

SCHEDULE = ["val_buildings=1", "steps=2", "warmup_steps=1", "eval_every=2", "checkpoint_every=2", "log_every=1"]
COARSE = [*SCHEDULE, "batch_size=4", "val_pairs=8", "coarse.image_px=32", "coarse.vit.variant='mu'",
          "features.max_keypoints=64"]
# (each assignment is checked as it is made: the group count before the widths it must divide)
VAE = [*SCHEDULE, "batch_size=4", "val_images=8", "image_px=32", "vae.norm_num_groups=4",
       "vae.block_out_channels=(8, 16, 16)", "vae.layers_per_block=1"]
WORLD = [*SCHEDULE, "batch_size=2", "val_pairs=4", "world.unet.norm_num_groups=4",
         "world.unet.block_out_channels=(8, 16)", "world.unet.attention=(False, True)",
         "world.unet.layers_per_block=1", "world.unet.num_heads=2", "world.unet.cross_attention_dim=8",
         "world.controlnet.hint_block_channels=(4, 8, 8)", "world.pose.hidden=16", "world.pose.num_tokens=2",
         "world.lora.rank=2", "world.lora.alpha=2.0"]


@pytest.fixture(scope="module")
def real_layout(tmp_path_factory):
    """Two training buildings (64 px) and a name-masked test split of 96-px .webp images, as the download holds them."""
    root = tmp_path_factory.mktemp("pairuav") / "pairUAV"
    config = SceneConfig(extent_m=128)
    world.synth_split(root, buildings=2, split="train", size_px=64, config=config, progress=False)
    # the test split at another size than the training split, as the real download's 512-px test renders beside
    # 256-px training ones: every command must run SIFT at the training size (`feature_size_of_run`)
    world.synth_split(root, buildings=1, split="test", size_px=96, masked=True, seed=1, config=config, progress=False)
    shutil.rmtree(root / "test_labelled")
    shutil.rmtree(root / "test_labelled_tour")
    (root / "test_key.npz").unlink()
    for scene_file in (root / "train_tour").glob(f"*/{world.SCENE_FILE}"):
        scene_file.unlink()
    pair_files = sorted((root / "test").glob("*/*.json"), key=lambda p: int(p.stem))
    for extra in pair_files[TEST_PAIRS:]:
        extra.unlink()
    return root


def _cli(*argv) -> None:
    assert cli.main([str(a) for a in argv] + ["--quiet"]) == 0, argv


def _sets(*groups, prefix=""):
    return [arg for group in groups for assignment in group for arg in ("--set", prefix + assignment)]


def test_the_readme_real_data_commands_run_end_to_end(real_layout, tmp_path, capsys):
    root, runs = real_layout, tmp_path / "runs"
    assert not list(root.rglob(world.SCENE_FILE)) and not (root / "test_key.npz").exists()
    assert {p.suffix for p in (root / "test_tour").iterdir()} == {".webp"}
    _cli("check-data", root)
    coarse = ["--config", EXPERIMENTS / "pairuav_vit_s.py", "--data", root, *_sets(COARSE)]
    _cli("features", *coarse)
    _cli("features", *coarse, "--split", "test")
    _cli("fit-fov", "--data", root)  # the cameras' field of view, from the training pairs alone
    fit = json.loads((root / "train_camera_fit.json").read_text())["fit"]
    assert abs(fit["hfov_deg"] - 60.0) < 3.0 and fit["pairs"] == 1024  # the renderer's 60 deg, never told
    _cli("train-coarse", *coarse, "--workdir", runs / "pairuav_vit_s")
    _cli("eval-coarse", *coarse, "--workdir", runs / "pairuav_vit_s", "--split", "test")
    stage_i_zip = runs / "pairuav_vit_s" / "submission-test.zip"
    submit.read_submission(stage_i_zip, expected_lines=TEST_PAIRS)

    vae_workdir = runs / "pairuav_vae_scratch"
    _cli("train-vae", "--config", EXPERIMENTS / "pairuav_vae_scratch.py", "--data", root, "--workdir", vae_workdir,
         *_sets(VAE))
    world_args = ["--data", root, *_sets(WORLD), *_sets(VAE, prefix="vae."), "--set", f"vae_workdir={vae_workdir}"]
    _cli("train-world", "--config", EXPERIMENTS / "pairuav_world_scratch.py", *world_args,
         "--workdir", runs / "pairuav_world_scratch")
    finetune = [*world_args, "--set", f"init_from={runs / 'pairuav_world_scratch'}"]
    _cli("train-world", "--config", EXPERIMENTS / "pairuav_world_scratch_finetune.py", *finetune,
         "--workdir", runs / "pairuav_world_scratch_finetune")

    _cli("refine-eval", "--config", EXPERIMENTS / "pairuav_refine_scratch.py", "--data", root,
         "--workdir", runs / "pairuav_refine_scratch", *_sets(WORLD, prefix="world."), *_sets(VAE, prefix="world.vae."),
         "--set", f"world.vae_workdir={vae_workdir}", "--set", f"world.init_from={runs / 'pairuav_world_scratch'}",
         *_sets(COARSE, prefix="coarse."), "--set", f"coarse_workdir={runs / 'pairuav_vit_s'}",
         "--set", f"world_workdir={runs / 'pairuav_world_scratch_finetune'}", "--set", "batch_pairs=4",
         "--set", "ddim_steps=2", "--set", "denoise_draws=2", "--set", "lattice_k=4",
         "--set", "val_pairs=4")  # held-out pairs, where predict's default is chosen: 4, not 48
    refined = runs / "pairuav_refine_scratch"
    paper_zip = refined / "submission-test-imagine-grid.zip"
    heading, range_m, _ = submit.read_submission(paper_zip, expected_lines=TEST_PAIRS)
    assert np.all(np.abs(heading) <= 180) and np.all(np.abs(range_m) <= 132)
    # the paper's method moves Stage I's predictions by the grid's offsets only
    stage_h, stage_r, _ = submit.read_submission(refined / "submission-test-stage1.zip", expected_lines=TEST_PAIRS)
    offset_h = (heading - stage_h + 180) % 360 - 180
    assert np.all(np.isin(np.round(offset_h, 2), [-10.0, 0.0, 10.0]))
    assert np.all(np.isin(np.round(range_m - stage_r, 2), [-1.5, 0.0, 1.5]) | (np.abs(range_m) >= 131.0))
    assert not (refined / "submission-test-oracle-grid.zip").exists()  # no synthetic world behind real data

    # `dreamnav submit` turns any row's predictions into the zip, and checks one
    rebuilt = tmp_path / "from_predictions.zip"
    _cli("submit", "--pred", refined / "predictions-test-denoise-hybrid.npz", "--data", root, "--out", rebuilt)
    _cli("submit", "--check", rebuilt, "--expected-lines", TEST_PAIRS)
    with zipfile.ZipFile(rebuilt) as z, zipfile.ZipFile(refined / "submission-test-denoise-hybrid.zip") as y:
        assert [z.read(n) for n in z.namelist()] == [y.read(n) for n in y.namelist()]
    assert len(dataset.load_index(root, "test", progress=False)) == TEST_PAIRS

    # a finished run scored on another data root from its folder alone: no --config, no --set; a refine run's world
    # model and Stage I are found where they were trained
    other = tmp_path / "other_copy"
    shutil.copytree(root, other, ignore=shutil.ignore_patterns(".dreamnav"))
    _cli("eval-coarse", "--workdir", runs / "pairuav_vit_s", "--data", other, "--split", "test")
    _cli("refine-eval", "--workdir", refined, "--data", other)
    again, _, _ = submit.read_submission(paper_zip, expected_lines=TEST_PAIRS)
    np.testing.assert_allclose(again, heading, atol=1e-3)  # the same images: the same refined actions
    assert cli.main(["eval-coarse", "--workdir", str(tmp_path / "nothing_here"), "--quiet"]) == 2

    # dreamnav predict on a user's own files: the same action as eval-coarse (and refine-eval) for that pair
    test_index = dataset.load_index(root, "test", progress=False)
    src, tgt = (test_index.image_path(int(test_index.image_a[0])), test_index.image_path(int(test_index.image_b[0])))
    stage_i = predictions.load_predictions(runs / "pairuav_vit_s" / "predictions-test.npz")
    want_h, want_r = predictions.align(stage_i, test_index)
    got = _predict_json(capsys, src, tgt, "--run", runs / "pairuav_vit_s")
    assert got["stage_i"] == pytest.approx({"heading_deg": float(want_h[0]), "range_m": float(want_r[0])}, abs=1e-3)
    assert set(got) == {"action", "stage_i", "snapped", "refined", "method", "candidates", "scores", "images", "runs"}
    assert got["images"]["source"]["size_px"] == [96, 96] and got["runs"]["feature_size_px"] == [64, 64]
    # eval-coarse's features of the 96-px test images are those predict takes: SIFT on them resized to 64 px
    from dreamnav_jax.coarse.train import TrainConfig, feature_size_of_run
    from dreamnav_jax.config import load_recorded
    from dreamnav_jax.data.features import extract_padded, load_features
    from dreamnav_jax.data.images import resize_image

    run_config = load_recorded(runs / "pairuav_vit_s", TrainConfig)
    assert feature_size_of_run(run_config, runs / "pairuav_vit_s") == (64, 64)
    cached = load_features(test_index, run_config.features, size_px=(64, 64), progress=False)
    assert cached.image_size_px.tolist() == [[64, 64]] * len(test_index.images)
    want_kp = extract_padded(resize_image(image_files.load_image(src), 64, 64), run_config.features)[0]
    np.testing.assert_array_equal(cached.keypoints_px[int(test_index.image_a[0])], want_kp)
    warp_run = tmp_path / "refine_warp"  # the refine run again, with a deterministic scorer only
    warp_run.mkdir()
    shutil.copy(refined / "config.json", warp_run / "config.json")
    _cli("refine-eval", "--workdir", warp_run, "--set", "methods=('warp/lattice',)")
    want = predictions.align(predictions.load_predictions(warp_run / "predictions-test-warp-lattice.npz"), test_index)
    got = _predict_json(capsys, src, tgt, "--refine", warp_run)
    assert got["method"] == "warp/lattice" and len(got["candidates"]) == len(got["scores"]) == 4
    assert got["refined"] == pytest.approx({"heading_deg": float(want[0][0]), "range_m": float(want[1][0])}, abs=1e-3)
    assert got["action"] == got["refined"]
    # the prior's candidates (Stage I's Gaussian over the lattice, its best labels, the geometric and warp estimates)
    _cli("refine-eval", "--workdir", warp_run, "--set", "methods=('warp/prior5', 'prior/top4')")
    for method, slug, count in (("warp/prior5", "warp-prior5", 7), ("prior/top4", "prior-top4", 4)):
        want = predictions.align(predictions.load_predictions(warp_run / f"predictions-test-{slug}.npz"), test_index)
        got = _predict_json(capsys, src, tgt, "--refine", warp_run, "--method", method)
        assert got["method"] == method and len(got["candidates"]) == count
        assert got["refined"] == pytest.approx({"heading_deg": float(want[0][0]), "range_m": float(want[1][0])},
                                               abs=1e-3)
    # a JPEG, and a PNG of another size with an alpha channel: read, resized as the caches resize, near the same answer
    import cv2

    pixels = image_files.load_image(src)
    cv2.imwrite(str(tmp_path / "src.jpeg"), pixels[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
    big = cv2.resize(image_files.load_image(tgt), (128, 128), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(tmp_path / "tgt.png"), np.concatenate([big[..., ::-1], np.full((128, 128, 1), 255, np.uint8)], -1))
    other = _predict_json(capsys, tmp_path / "src.jpeg", tmp_path / "tgt.png", "--run", runs / "pairuav_vit_s")
    assert other["images"]["target"]["size_px"] == [128, 128]
    # the same answer as the pixels those files decode to, resized as the caches resize, given as 64-px PNGs
    from dreamnav_jax.data.images import resize_image

    cv2.imwrite(str(tmp_path / "src-decoded.png"), image_files.load_image(tmp_path / "src.jpeg")[..., ::-1])
    resized = resize_image(image_files.load_image(tmp_path / "tgt.png"), 64, 64)
    cv2.imwrite(str(tmp_path / "tgt-resized.png"), resized[..., ::-1])
    decoded = _predict_json(capsys, tmp_path / "src-decoded.png", tmp_path / "tgt-resized.png", "--run",
                            runs / "pairuav_vit_s")
    assert other["stage_i"] == pytest.approx(decoded["stage_i"], abs=1e-3)
    # --pairs: one row per line, and the .npz keyed by line number
    (tmp_path / "pairs.txt").write_text(f"# two pairs\n{src} {tgt}\nsrc.jpeg tgt.png\n")
    _cli("predict", "--pairs", tmp_path / "pairs.txt", "--run", runs / "pairuav_vit_s", "--out", tmp_path / "p.npz")
    with np.load(tmp_path / "p.npz") as z:
        assert z["line"].tolist() == [1, 2] and z["heading_deg"][0] == pytest.approx(got["stage_i"]["heading_deg"])
    # bad input: one line, exit 2
    shutil.copytree(runs / "pairuav_vit_s", tmp_path / "vit_copy")
    (tmp_path / "cut.jpeg").write_bytes((tmp_path / "src.jpeg").read_bytes()[:300])
    (tmp_path / "cut-pairs.txt").write_text(f"{src} {tgt}\n\ncut.jpeg tgt.png\n")  # the cut image's pair on line 3
    for argv, message in (([tmp_path / "cut.jpeg", tgt, "--run", runs / "pairuav_vit_s"], "cut.jpeg is cut short"),
                          (["--pairs", tmp_path / "cut-pairs.txt", "--run", runs / "pairuav_vit_s"],
                           "cut-pairs.txt, line 3: "),
                          ([src, tgt, "--run", tmp_path / "refine_warp"], "records a RefineEvalConfig"),
                          ([src, tgt, "--run", tmp_path / "other_copy"], "holds no config.json"),
                          ([src, tgt, "--run", tmp_path / "vit_copy", "--refine", warp_run], "refines Stage I of")):
        capsys.readouterr()
        assert cli.main([str(a) for a in ["predict", *argv, "--quiet"]]) == 2, argv
        assert message in capsys.readouterr().err


def _predict_json(capsys, *argv) -> dict:
    import json

    capsys.readouterr()
    assert cli.main(["predict", *map(str, argv), "--json", "--quiet"]) == 0, argv
    return json.loads(capsys.readouterr().out)
