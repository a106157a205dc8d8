"""The learned verifier (`refine.verifier`): it learns to tell the truth from other labels on training buildings, its
two input paths (candidates, all 211 labels) agree, `refine` and the pipeline score with it, and bad runs or params
are refused by name."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamnav_jax.data.images import image_cache, to_signed_unit
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import dataset, splits, warp
from dreamnav_jax.refine import verifier
from dreamnav_jax.refine.inference import refine, refine_over_lattice
from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, ScorerSettings, pair_keys
from dreamnav_jax.synth import world
from dreamnav_jax.synth.scene import SceneConfig

from oracles import jitted_refine

PX = 32


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("verifier_world")
    world.synth_split(root, buildings=3, split="train", size_px=PX, config=SceneConfig(extent_m=128), progress=False)
    return root


def config(root, **changes):
    # the test knows its world's camera (the protocol's 60 deg); a run on real data fits it (hfov_deg=None)
    base = verifier.VerifierConfig(name="tiny_verifier", data_root=str(root), image_px=PX, channels=(8, 16, 16),
                                   hfov_deg=60.0, val_buildings=1, train_pairs=64, val_pairs=16, negatives=7,
                                   near_negatives=3, batch_size=8, steps=150, learning_rate=3e-3, warmup_steps=10,
                                   log_every=50, eval_every=150, checkpoint_every=150)
    return dataclasses.replace(base, **changes)


@pytest.fixture(scope="module")
def trained(root, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("verifier_run")
    return workdir, verifier.train(config(root), workdir, progress=False)


def test_the_verifier_learns_to_rank_the_truth_first_on_held_out_buildings(trained):
    _, result = trained
    chance_loss = np.log(8)  # the truth among 8 candidates, untrained
    assert result["val_loss"] < chance_loss - 0.5, result
    assert result["val_top1"] >= 0.5, result  # chance: 1 in 8


def test_the_lattice_path_finds_the_best_source_frames_the_candidate_path_finds():
    rng = np.random.default_rng(0)
    source, target = (jnp.asarray(rng.uniform(-1, 1, (16, 16, 3)), jnp.float32) for _ in range(2))
    labels = jnp.asarray(warp.lattice_labels())
    scores, frame = warp.warp_scores(source, target, labels, hfov_deg=60.0, error="gain")
    lattice_scores, distance = warp.lattice_best_sources(source, target, hfov_deg=60.0, error="gain")
    np.testing.assert_allclose(np.asarray(lattice_scores), np.asarray(scores), rtol=1e-5)
    # the same frame wherever one frame is clearly the best of its label (ties may pick either)
    same = np.asarray(distance) == np.asarray(warp.frame_distance(frame))
    assert same.mean() > 0.9, same.mean()


def test_refine_and_the_pipeline_score_with_the_verifier_as_it_scores_itself(root, trained):
    workdir, _ = trained
    params, hfov = verifier.load_verifier(config(root), workdir)
    assert hfov == 60.0
    index = dataset.load_index(root, "train", progress=False)
    images = image_cache(index, PX, progress=False)
    rows = splits.sample_moving_pairs(index, 2, 0)
    src, tgt = jnp.asarray(images[index.image_a[rows]]), jnp.asarray(images[index.image_b[rows]])
    # jitted, as every caller runs them: eagerly, each of their operations compiles on its own
    every = jax.jit(refine_over_lattice, static_argnames=("hfov_deg", "score"))(src, tgt, hfov_deg=hfov, score="verify",
                                                                             params=params)
    direct = jax.jit(verifier.verifier_scores, static_argnames="hfov_deg")(params, to_signed_unit(src[0]),
                                                                           to_signed_unit(tgt[0]), hfov_deg=hfov)
    np.testing.assert_allclose(np.asarray(every.scores[0]), np.asarray(direct), rtol=1e-5, atol=1e-5)
    some = jnp.asarray(warp.lattice_labels()[::10])
    picked = jitted_refine()(params, src, tgt, candidates=some, score="verify", hfov_deg=hfov)
    np.testing.assert_allclose(np.asarray(picked.scores), np.asarray(every.scores)[:, ::10], rtol=1e-4, atol=1e-4)

    pairs = Pairs(images, index.image_a[rows], index.image_b[rows], np.zeros((2, 2), np.float32), pair_keys(0, rows))
    out = Pipeline(Plan.build("verify/all", ScorerSettings(), hfov_deg=hfov), params, batch_pairs=2)(pairs)
    np.testing.assert_array_equal(out.index, np.asarray(every.index))


def test_verifier_runs_and_params_are_refused_by_name(root, trained, tmp_path):
    workdir, _ = trained
    with pytest.raises(UserError, match="no trained verifier"):
        verifier.load_verifier(config(root), tmp_path)
    with pytest.raises(UserError, match="another config"):
        verifier.load_verifier(config(root, channels=(8, 8, 8)), workdir)
    with pytest.raises(UserError, match="near_negatives"):
        config(root, near_negatives=9)
    with pytest.raises(UserError, match="verifier's params"):
        Pipeline(Plan.build("verify/all", ScorerSettings(), hfov_deg=60.0), None)
    params, _ = verifier.load_verifier(config(root), workdir)
    src = jnp.zeros((PX, PX, 3), jnp.uint8)
    with pytest.raises(UserError, match="needs hfov_deg"):
        refine(params, src, src, candidates=jnp.zeros((2, 2)), score="verify")
    with pytest.raises(UserError, match="verifier"):
        refine_over_lattice(src, src, hfov_deg=60.0, score="verify")
