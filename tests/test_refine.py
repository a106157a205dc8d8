"""Stage II's `refine`: one compiled function over the candidates, batched pairs equal to a loop, shared
draws, the oracle scorer on the synthetic world's true renders, lattice candidates, bad input. A tiny
untrained world model and VAE: these tests check the function's behaviour, not its accuracy."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dreamnav_jax.errors import UserError
from dreamnav_jax.models import unet as unet_lib
from dreamnav_jax.models.controlnet import ControlNetConfig
from dreamnav_jax.models.pose_encoder import PoseEncoderConfig
from dreamnav_jax.models.vae import VAE, VAEConfig
from dreamnav_jax.pairuav import geometry
from dreamnav_jax.refine import inference as refine_lib
from dreamnav_jax.refine.candidates import grid_offsets, lattice_candidates
from dreamnav_jax.refine.diffusion import DiffusionConfig
from dreamnav_jax.refine.inference import WorldParams, refine
from dreamnav_jax.refine.model import WorldConfig, WorldModel
from dreamnav_jax.synth import render, world
from dreamnav_jax.synth.scene import SceneConfig, generate_scene

from numerics import EPS32, assert_same_pick
from oracles import jitted_refine

PX = 16  # images; the VAE's factor 2 gives 8x8 latents

TINY = WorldConfig(
    unet=unet_lib.UNetConfig(block_out_channels=(8, 16), attention=(False, True), layers_per_block=1, num_heads=2,
                             cross_attention_dim=8, norm_num_groups=4),
    controlnet=ControlNetConfig(hint_block_channels=(4, 8), zero_init=False),  # live: the hint matters at init
    pose=PoseEncoderConfig(hidden=16, num_tokens=2),
    diffusion=DiffusionConfig(prediction_type="v_prediction", zero_terminal_snr=True, timestep_spacing="trailing"),
    warp_hfov_deg=60.0)  # the composite warps the source: a field of view given, as a fitted one would be


@pytest.fixture(scope="module")
def params():
    world_graphdef, world = nnx.split(WorldModel(TINY, nnx.Rngs(0)))
    vae_graphdef, vae = nnx.split(VAE(VAEConfig(block_out_channels=(8, 8), layers_per_block=1, norm_num_groups=4),
                                      nnx.Rngs(1)))
    return WorldParams(world, vae, world_graphdef, vae_graphdef, 0.5, TINY.diffusion, PX)


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(0)
    src = jnp.asarray(rng.integers(0, 256, (3, PX, PX, 3)), jnp.uint8)
    tgt = jnp.asarray(rng.integers(0, 256, (3, PX, PX, 3)), jnp.uint8)
    coarse = jnp.asarray([[30.0, -20.0], [-170.0, 5.0], [175.0, 131.0]], jnp.float32)
    return src, tgt, coarse


# compiled once per scorer for the module: the keyword arguments are static
imagine_jit = jax.jit(lambda p, s, t, c, k: refine(p, s, t, c, key=k, steps=2, return_images=True))
denoise_jit = jax.jit(lambda p, s, t, c, k: refine(p, s, t, c, key=k, score="denoise", draws=3))


@pytest.mark.parametrize("scorer", [imagine_jit, denoise_jit], ids=["imagine", "denoise"])
def test_a_batch_equals_a_loop_over_pairs(params, pairs, scorer):
    src, tgt, coarse = pairs
    key = jax.random.key(3)
    batched = scorer(params, src, tgt, coarse, key)
    keys = jax.random.split(key, 3)
    for i in range(3):
        one = scorer(params, src[i], tgt[i], coarse[i], keys[i])
        # one pair against a batch of three: XLA vectorises the batch, so the UNet's sums round in another order;
        # at most 2.4 % of this tolerance was used under the three numerics of `make test-numerics` and here
        np.testing.assert_allclose(np.asarray(one.scores), np.asarray(batched.scores[i]), rtol=1e-5, atol=1e-6)
        assert_same_pick(one.scores, batched.scores[i], one.index, batched.index[i], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(one.action), np.asarray(batched.action[i]))
    # jit(vmap(refine)) from other JAX code: the same numbers again
    vmapped = jax.jit(jax.vmap(lambda s, t, c, k: scorer(params, s, t, c, k).scores))(src, tgt, coarse, keys)
    np.testing.assert_allclose(np.asarray(vmapped), np.asarray(batched.scores), rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(batched.scores)))
    assert len(np.unique(np.asarray(batched.scores[0]))) > 1  # the pose changes the score


def test_candidates_and_their_choice(params, pairs):
    src, tgt, coarse = pairs
    result = imagine_jit(params, src, tgt, coarse, jax.random.key(0))
    assert result.candidates.shape == (3, 9, 2) and result.images.shape == (3, 9, PX, PX, 3)
    want = np.asarray(coarse)[:, None, :] + grid_offsets()
    np.testing.assert_allclose(np.asarray(result.candidates)[0], want[0])
    assert np.asarray(result.candidates)[1, 0, 0] == -180.0  # −170 − 10, wrapped: ±180 is one heading
    assert np.asarray(result.candidates)[2, 6, 0] == pytest.approx(-175.0)  # 175 + 10 wraps
    assert np.asarray(result.candidates)[2, 2, 1] == pytest.approx(geometry.MAX_ABS_RANGE_M)  # 131 + 1.5 clipped
    best = np.argmin(np.asarray(result.scores), axis=1)
    np.testing.assert_array_equal(np.asarray(result.index), best)
    np.testing.assert_array_equal(np.asarray(result.action), np.asarray(result.candidates)[np.arange(3), best])
    target = np.asarray(tgt, np.float32)[:, None] / 127.5 - 1
    np.testing.assert_allclose(np.asarray(result.scores), np.mean((np.asarray(result.images) - target) ** 2,
                                                                    axis=(2, 3, 4)), rtol=1e-5)


def test_the_candidates_share_their_noise(params, pairs):
    src, tgt, coarse = pairs
    same = jnp.broadcast_to(coarse[0], (9, 2))  # nine copies of one action
    result = jax.jit(lambda p, c, k: refine(p, src[0], tgt[0], candidates=c, key=k, steps=2,
                                            return_images=True))(params, same, jax.random.key(1))
    images = np.asarray(result.images)
    np.testing.assert_allclose(images, np.broadcast_to(images[0], images.shape), atol=1e-6)
    other = refine(params, src[0], tgt[0], candidates=same, key=jax.random.key(2), steps=2, return_images=True)
    assert np.abs(np.asarray(other.images) - images).max() > 1e-3  # the key does draw the noise


def test_the_oracle_moves_a_perturbed_action_to_the_truth(params):
    scene = world.to_device(generate_scene(5, "redbrick", SceneConfig(extent_m=128)))
    source = geometry.orbit_state(10)
    truth = np.array([-24.0, 6.0], np.float32)  # a legal label: 6 steps later
    coarse = truth + np.array([10.0, 1.5], np.float32)

    def view(actions):
        azimuth, distance = geometry.apply_action(source, actions[:, 0], actions[:, 1])
        return jnp.asarray(render.to_uint8(render.render_orbit(scene, azimuth, distance, size_px=PX)))

    src, tgt = view(np.zeros((1, 2), np.float32))[0], view(truth[None])[0]
    candidates = refine_lib.grid_candidates(coarse, grid_offsets())
    result = refine(params, src, tgt, coarse, key=jax.random.key(0), score="oracle", views=view(np.asarray(candidates)))
    assert int(result.index) == 0  # the (−10°, −1.5 m) candidate
    np.testing.assert_allclose(np.asarray(result.action), truth, atol=1e-4)
    with pytest.raises(UserError, match="only the synthetic world"):
        refine(params, src, tgt, coarse, key=jax.random.key(0), score="oracle")


def test_lattice_candidates_are_legal_labels():
    legal = {(float(h), float(r)) for h, r in zip(*geometry.pair_label(*geometry.ordered_frame_pairs()))}
    rng = np.random.default_rng(0)
    coarse = np.stack([rng.uniform(-180, 180, 50), rng.uniform(-132, 132, 50)], axis=-1).astype(np.float32)
    for fn in (np.asarray, jnp.asarray):
        got = np.asarray(lattice_candidates(fn(coarse), 9, heading_sigma_deg=20.0, range_sigma_m=10.0))
        assert got.shape == (50, 9, 2)
        assert all((float(h), float(r)) in legal for h, r in got.reshape(-1, 2))
        assert all(len({tuple(c) for c in row}) == 9 for row in got)  # nine different labels
        snapped = geometry.snap_to_lattice(coarse[:, 0], coarse[:, 1], heading_sigma_deg=20.0, range_sigma_m=10.0)
        np.testing.assert_array_equal(got[:, 0], np.stack(snapped, axis=-1))  # the most likely first: the snap
        nan = np.asarray(lattice_candidates(fn(np.array([[np.nan, 3.0]], np.float32)), 9, heading_sigma_deg=20.0,
                                            range_sigma_m=10.0))
        assert np.isnan(nan).all()  # a NaN prediction has no likely labels (and refine then returns NaN)


def test_the_package_exports_refine():
    import dreamnav_jax.refine as package

    assert package.refine is refine and package.WorldParams is WorldParams


def test_bad_input_is_refused(params, pairs):
    src, tgt, coarse = pairs
    key = jax.random.key(0)
    with pytest.raises(UserError, match=r"src has shape \(3, 8, 8, 3\)"):
        refine(params, src[:, :8, :8], tgt, coarse, key=key)
    with pytest.raises(UserError, match="uint8"):
        refine(params, src.astype(jnp.float32), tgt, coarse, key=key)
    with pytest.raises(UserError, match="offsets have shape"):
        refine(params, src, tgt, coarse, key=key, offsets=np.zeros((9, 3)))
    with pytest.raises(UserError, match="outside the protocol's actions"):
        refine(params, src, tgt, candidates=np.array([[0.0, 140.0]]), key=key)
    with pytest.raises(UserError, match="score="):
        refine(params, src, tgt, coarse, key=key, score="clip")
    nan = denoise_jit(params, src, tgt, coarse.at[1, 0].set(jnp.nan), key)
    assert np.isnan(np.asarray(nan.action[1])).all() and np.isfinite(np.asarray(nan.action)[[0, 2]]).all()


def test_warp_and_inpaint_keeps_the_warp_where_it_is_valid(params, pairs):
    """The composite is the protocol's warp where it is valid and the decoded view elsewhere.

    Both sides come out of one compiled program, so the warp inside the composite and the warp it is compared with
    are the same float32 computation: inside, valid·(2w − 1) + (1 − valid)·decoded with valid = 1 differs from
    2w − 1 by the rounding of 2w − 1 at most (exact for w ≥ 1/4, half an ulp of 1 below), 2 EPS32 with a second
    order of operations; outside it is the decoded view exactly. (Compared with an eager warp instead, the bound is
    the warp's own float32 error, numerics.warp_atol: 2.4e-4 here, ~2e-5 seen; an atol of 1e-5 failed on an
    AVX-512 Xeon, issue 30.) That warped_condition is the protocol's warp, batched: test_warp's jit-and-vmap test."""
    from dreamnav_jax.data.images import to_unit_interval
    from dreamnav_jax.refine.inference import imagine_views
    from dreamnav_jax.refine.model import warped_condition

    src, _, coarse = pairs
    x_T = jax.random.normal(jax.random.key(0), (3, PX // 2, PX // 2, 4))

    @jax.jit
    def views(p):
        decoded, composed = (imagine_views(p, src, coarse[:, 0], coarse[:, 1], x_T, jax.random.key(1), steps=2,
                                           composite=c) for c in (False, True))
        return decoded, composed, *warped_condition(to_unit_interval(src), coarse[:, 0], coarse[:, 1],
                                                    TINY.warp_hfov_deg)

    decoded, composed, warped, valid = (np.asarray(x) for x in views(params))
    for i in range(3):
        inside = valid[i, ..., 0] > 0
        assert 0 < inside.mean() < 1
        np.testing.assert_allclose(composed[i][inside], 2 * warped[i][inside] - 1, rtol=0, atol=2 * EPS32)
        np.testing.assert_array_equal(composed[i][~inside], decoded[i][~inside])
        assert np.abs(decoded[i][inside] - composed[i][inside]).max() > 0.1  # the decoded view is not the warp


def test_the_design_cards_four_argument_call(params, pairs):
    """refine(params, src, tgt, coarse), jitted and not: a fixed default key, so the same answer every time."""
    src, tgt, coarse = pairs
    eager = refine(params, src[0], tgt[0], coarse[0])
    jitted = jax.jit(lambda p, s, t, c: refine(p, s, t, c))(params, src[0], tgt[0], coarse[0])
    explicit = jax.jit(lambda p, s, t, c: refine(p, s, t, c, key=jax.random.key(0)))(params, src[0], tgt[0], coarse[0])
    np.testing.assert_allclose(np.asarray(eager.scores), np.asarray(jitted.scores), rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(jitted.scores), np.asarray(explicit.scores))  # one program, one key
    assert_same_pick(eager.scores, jitted.scores, eager.index, jitted.index, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(eager.action), np.asarray(jitted.action))


# the posterior and the discriminating denoiser (issue 23)
posterior_jit = jax.jit(lambda p, s, t, c, k, prior, w: refine(p, s, t, candidates=c, key=k, score="denoise", draws=2,
                                                                 log_prior=prior, likelihood_weight=w))


def test_the_posterior_follows_the_prior_or_the_likelihood_when_the_other_is_flat(params, pairs):
    src, tgt, _ = pairs
    candidates = jnp.asarray(geometry_labels()[[3, 40, 77, 120, 160]])
    key = jax.random.key(5)
    scores = np.asarray(posterior_jit(params, src[0], tgt[0], candidates, key, jnp.zeros(5), 1.0).scores)
    likelihood_choice = int(np.argmin(scores))
    prior = jnp.log(jnp.asarray([0.05, 0.1, 0.05, 0.7, 0.1]))
    flat_likelihood = posterior_jit(params, src[0], tgt[0], candidates, key, prior, 0.0)  # weight 0: the prior alone
    assert int(flat_likelihood.index) == 3
    flat_prior = posterior_jit(params, src[0], tgt[0], candidates, key, jnp.full(5, -np.log(5.0)), 1.0)
    assert int(flat_prior.index) == likelihood_choice
    # a prior that is sure enough wins against the likelihood; a weak one does not
    sure = jnp.full(5, -1e4).at[(likelihood_choice + 1) % 5].set(0.0)
    assert int(posterior_jit(params, src[0], tgt[0], candidates, key, sure, 1.0).index) == (likelihood_choice + 1) % 5
    from dreamnav_jax.refine.posterior import posterior_objective

    objective = np.asarray(posterior_objective(jnp.asarray([1.0, jnp.inf, 3.0]), jnp.asarray([0.0, 50.0, 0.0]), 1.0))
    assert objective[1] == np.inf and objective[0] == 1.0  # a pruned candidate stays out, whatever its prior


def geometry_labels():
    from dreamnav_jax.pairuav import warp

    return warp.lattice_labels()


@pytest.mark.parametrize("space", ["eps", "x0", "v"])
def test_the_bidirectional_score_is_symmetric_under_swapping_the_pair(params, pairs, space):
    src, tgt, _ = pairs
    candidates = jnp.asarray(geometry_labels()[[10, 55, 105, 150]])
    run = jax.jit(lambda s, t, c: refine(params, s, t, candidates=c, key=jax.random.key(2), score="denoise", draws=3,
                                         space=space, bidirectional=True).scores)
    forward = np.asarray(run(src[0], tgt[0], candidates))
    backward = np.asarray(run(tgt[0], src[0], -candidates))
    np.testing.assert_allclose(forward, backward, rtol=1e-5)
    one_way = lambda s, t, c: np.asarray(jitted_refine()(params, s, t, candidates=c, key=jax.random.key(2),  # noqa: E731
                                                         score="denoise", draws=3, space=space).scores)
    # the two directions' errors under the same draws: the target's given the source, the source's given the target
    np.testing.assert_allclose(forward, one_way(src[0], tgt[0], candidates) + one_way(tgt[0], src[0], -candidates),
                               rtol=1e-5)
    assert len(np.unique(forward)) == 4


def test_pruning_in_rounds_keeps_the_choice_of_scoring_everything(params, pairs):
    src, tgt, _ = pairs
    candidates = jnp.asarray(geometry_labels()[np.arange(0, 211, 21)])  # 11 candidates
    key = jax.random.key(9)
    scored = jitted_refine()
    every = scored(params, src[1], tgt[1], candidates=candidates, key=key, score="denoise", draws=6, space="x0")
    pruned = scored(params, src[1], tgt[1], candidates=candidates, key=key, score="denoise", draws=3, space="x0",
                    prune_keep=4, prune_draws=3)
    every_scores, pruned_scores = np.asarray(every.scores), np.asarray(pruned.scores)
    kept = np.isfinite(pruned_scores)
    assert kept.sum() == 4
    np.testing.assert_allclose(pruned_scores[kept], every_scores[kept], rtol=1e-5)  # all six draws, as unpruned
    # a prior flat over the likelihood's four worst candidates and far below it elsewhere: pruning by the posterior
    # keeps those four (pruning by the likelihood would keep none of them), and among them the likelihood chooses
    worst = np.argsort(every_scores)[-4:]
    prior = jnp.full(11, -1e3, jnp.float32).at[worst].set(0.0)
    with_prior = dict(log_prior=prior, likelihood_weight=1.0)
    every = scored(params, src[1], tgt[1], candidates=candidates, key=key, score="denoise", draws=6, space="x0",
                   **with_prior)
    pruned = scored(params, src[1], tgt[1], candidates=candidates, key=key, score="denoise", draws=3, space="x0",
                    prune_keep=4, prune_draws=3, **with_prior)
    np.testing.assert_array_equal(np.flatnonzero(np.isfinite(np.asarray(pruned.scores))), np.sort(worst))
    assert int(pruned.index) == int(every.index) == int(worst[np.argmin(every_scores[worst])])
    with pytest.raises(UserError, match="prune_draws"):
        refine(params, src[1], tgt[1], candidates=candidates, score="denoise", prune_keep=2)
    with pytest.raises(UserError, match="space='z'"):
        refine(params, src[1], tgt[1], candidates=candidates, score="denoise", space="z")


def test_the_pipelines_posterior_prunes_by_the_posterior_and_a_pairs_draws_are_its_own(params, pairs):
    """`refine.pipeline`: with a prior, pruning's first round ranks by the posterior, so the prior keeps a candidate
    the likelihood alone prunes; and each pair's draws come from its own key, whatever its batch."""
    from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, ScorerSettings, pair_keys

    src, tgt, coarse = pairs
    images = np.concatenate([np.asarray(src[:2]), np.asarray(tgt[:2])])
    labels = np.array([5, 60, 150])  # three legal labels: the top-3 set of every prior below

    def pairs_with(prior_of_labels):
        log_prior = np.full((2, 211), -1000.0, np.float32)
        log_prior[:, labels] = prior_of_labels
        return Pairs(images, np.array([0, 1]), np.array([2, 3]), np.asarray(coarse[:2]), pair_keys(4, [10, 11]),
                     log_prior)

    scorer = ScorerSettings(denoise_draws=2, denoise_space="x0", prune_keep=1, prune_draws=1)
    plan = Plan.build("denoise/top3", scorer.unpruned(), hfov_deg=60.0)
    every = Pipeline(plan, params, batch_pairs=2)(pairs_with([-1.0, -2.0, -3.0]))
    alone = Pipeline(plan, params, batch_pairs=1)(pairs_with([-1.0, -2.0, -3.0]))
    np.testing.assert_allclose(alone.scores, every.scores, rtol=1e-5)  # batches of 1 or 2: the same draws
    worst = np.argmax(every.scores, axis=1)  # per pair, the likelihood's worst candidate...
    favourite = labels[worst]
    prior = np.full((2, 3), -100.0, np.float32)
    prior[np.arange(2), worst] = 0.0  # ...is the prior's favourite by far
    pruned_pairs = pairs_with(prior)
    posterior = Pipeline(Plan.build("denoise/top3:posterior", scorer, hfov_deg=60.0, likelihood_weight=1.0),
                         params, batch_pairs=2)(pruned_pairs)
    likelihood = Pipeline(Plan.build("denoise/top3", scorer, hfov_deg=60.0), params, batch_pairs=2)(pruned_pairs)
    geometry_lattice = geometry_labels()
    for i in range(2):
        kept = np.isfinite(posterior.scores[i])
        assert kept.sum() == 1 and np.allclose(posterior.candidates[i][kept][0], geometry_lattice[favourite[i]])
        np.testing.assert_allclose(posterior.action[i], geometry_lattice[favourite[i]])
        # pruned on the likelihood alone, the prior's favourite is gone
        assert not np.isfinite(likelihood.scores[i][posterior.candidates[i].tolist().index(
            geometry_lattice[favourite[i]].tolist())])


@pytest.mark.parametrize("score", ["warp", "warp-gain"])
def test_a_rows_labels_are_scored_once_off_the_211_and_as_refine_scores_them(pairs, score, monkeypatch):
    """`refine.pipeline`: the top<K>, prior<K> and mix<K> rows of a warp scorer read their candidates' scores off the
    scorer's 211 (`Pairs.label_scores`), computed once for every such row and the "all" row (and the tables the sets
    are drawn with, once each), the same as `refine` scoring those candidates one by one, and the same pick; each
    row's seconds are the tables it read."""
    from dreamnav_jax.pairuav import warp
    from dreamnav_jax.refine.pipeline import MIX_SCORE, Pairs, Pipeline, Plan, ScorerSettings, pair_keys

    computed = []  # the scorer of every table computed; None for candidates scored one by one
    original = Pipeline._score

    def counting(self, pairs_, candidates, log_prior, images):
        computed.append(self.plan.method.score if candidates is None else None)
        return original(self, pairs_, candidates, log_prior, images)

    monkeypatch.setattr(Pipeline, "_score", counting)
    src, tgt, coarse = pairs
    images = np.concatenate([np.asarray(src), np.asarray(tgt)])
    log_prior = np.asarray(jax.nn.log_softmax(jax.random.normal(jax.random.key(3), (3, 211)) * 3.0), np.float32)
    shared = Pairs(images, np.arange(3), np.arange(3, 6), np.asarray(coarse), pair_keys(0, range(3)), log_prior,
                   geometric=np.zeros((3, 2), np.float32), fitted=np.zeros(3, bool))
    settings = ScorerSettings()
    every = Pipeline(Plan.build(f"{score}/all", settings, hfov_deg=60.0), batch_pairs=2)(shared)
    seconds = {key[0]: value[1] for key, value in shared.label_scores.items()}
    for method in (f"{score}/top7", f"{score}/prior5", f"{score}/mix6"):
        out = Pipeline(Plan.build(method, settings, hfov_deg=60.0, sigmas=(20.0, 10.0)), batch_pairs=2)(shared)
        seconds = {key[0]: value[1] for key, value in shared.label_scores.items()}
        drawn_with = {"prior5": "warp", "mix6": MIX_SCORE}.get(method.split("/")[1])
        assert out.seconds_per_pair == pytest.approx(seconds[score] + (seconds[drawn_with] if drawn_with not in
                                                                       (None, score) else 0.0))
        for i in range(3):
            direct = refine(None, src[i], tgt[i], candidates=jnp.asarray(out.candidates[i]), score=score,
                            hfov_deg=60.0)
            np.testing.assert_allclose(out.scores[i], np.asarray(direct.scores), rtol=1e-5, atol=1e-7)
            assert_same_pick(direct.scores, out.scores[i], direct.index, out.index[i], rtol=1e-5, atol=1e-7)
        if method == "warp/prior5":  # the prior<K> set's warp estimate is the warp/all row's pick
            np.testing.assert_array_equal(out.candidates[:, -1], warp.lattice_labels()[every.index])
    # one table per scorer: the row's own, and those of the warp (prior5) and the gain warp (mix6) once each
    assert sorted(computed) == sorted({score, "warp", MIX_SCORE})


def test_denoise_rows_over_labels_share_one_table_and_score_as_refine_does(params, pairs, monkeypatch):
    """`refine.pipeline`: the unpruned denoise rows over labels (top<K>, mix<K>, prior<K>) read their scores off one
    table per setting (`Pairs.denoise_scores`), scoring only the labels no earlier row scored, in chunks of one pair's
    labels; each score is `refine`'s of the row's candidates together with the pair's key, and so the pick; each row's
    seconds are its K labels' share of what the table cost."""
    from dreamnav_jax.refine import pipeline
    from dreamnav_jax.refine.pipeline import Pairs, Pipeline, Plan, ScorerSettings, pair_keys

    monkeypatch.setattr(pipeline, "DENOISE_CHUNK", 3)  # several chunks per pair, the last one padded
    scored = []  # (pair, candidates) of every item the scorer ran on
    original = Pipeline._score

    def counting(self, pairs_, candidates, log_prior, images, rows=None):
        if candidates is not None:  # not the warp tables the mix and prior sets are drawn with
            scored.extend(zip(np.arange(len(pairs_)) if rows is None else rows, np.asarray(candidates).tolist()))
        return original(self, pairs_, candidates, log_prior, images, rows=rows)

    monkeypatch.setattr(Pipeline, "_score", counting)
    src, tgt, coarse = pairs
    images = np.concatenate([np.asarray(src), np.asarray(tgt)])
    log_prior = np.asarray(jax.nn.log_softmax(jax.random.normal(jax.random.key(5), (3, 211)) * 3.0), np.float32)
    shared = Pairs(images, np.arange(3), np.arange(3, 6), np.asarray(coarse), pair_keys(2, range(3)), log_prior,
                   geometric=np.zeros((3, 2), np.float32), fitted=np.zeros(3, bool))
    settings = ScorerSettings(denoise_draws=2, denoise_space="x0")
    needed = [set() for _ in range(3)]
    rows = {}
    for method in ("denoise/top5", "denoise/top7", "denoise/mix6", "denoise/prior4", "denoise/top7:posterior"):
        plan = Plan.build(method, settings, hfov_deg=60.0, sigmas=(20.0, 10.0), likelihood_weight=1.0)
        before = len(scored)
        out = rows[method] = Pipeline(plan, params, batch_pairs=2)(shared)
        for i in range(3):
            labels = geometry_lattice_index(out.candidates[i])
            new = set(labels) - needed[i]
            needed[i] |= set(labels)
            # this row scored this pair's new labels only, in ceil(new / 3) chunks of 3
            items = [c for p, c in scored[before:] if p == i]
            assert len(items) == -(-len(new) // 3) and all(len(c) == 3 for c in items)
            assert {tuple(x) for c in items for x in c} == {tuple(x) for x in lattice_labels_of(sorted(new))}
        table = next(iter(shared.denoise_scores.values()))
        drawn_with = {"mix": pipeline.MIX_SCORE, "prior": "warp"}.get(plan.method.candidates)  # the set's table
        extra = shared.label_scores[(drawn_with, 60.0, None)][1] if drawn_with else 0.0
        assert out.seconds_per_pair == pytest.approx(out.candidates.shape[1] * table.seconds / table.labels_scored
                                                     + extra)
    # every row's scores are `refine`'s of all the pair's labels scored together (one shape: padded to the most)
    most = max(len(s) for s in needed)
    reference = jitted_refine()
    for i in range(3):
        union = sorted(needed[i]) + [sorted(needed[i])[-1]] * (most - len(needed[i]))
        direct = np.asarray(reference(params, src[i], tgt[i], candidates=jnp.asarray(lattice_labels_of(union)),
                                      key=shared.keys[i], score="denoise", draws=2, space="x0").scores)
        for method, out in rows.items():
            np.testing.assert_allclose(out.scores[i], direct[[union.index(j) for j in
                                                               geometry_lattice_index(out.candidates[i])]], rtol=1e-5)
    assert len(shared.denoise_scores) == 1  # one setting, one table
    assert table.scored.sum() == table.labels_scored == sum(len(s) for s in needed)
    # a pruned row scores its own candidates together (pruning ranks them against each other), off the table
    pruned = ScorerSettings(denoise_draws=1, denoise_space="x0", prune_keep=2, prune_draws=1)
    before = len(scored)
    out = Pipeline(Plan.build("denoise/top7", pruned, hfov_deg=60.0), params, batch_pairs=2)(shared)
    assert len(shared.denoise_scores) == 1 and [c for _, c in scored[before:]] == out.candidates.tolist()
    for i in range(3):
        direct = reference(params, src[i], tgt[i], candidates=jnp.asarray(out.candidates[i]), key=shared.keys[i],
                           score="denoise", draws=1, space="x0", prune_keep=2, prune_draws=1)
        np.testing.assert_allclose(out.scores[i], np.asarray(direct.scores), rtol=1e-5)
        assert np.isfinite(out.scores[i]).sum() == 2


def geometry_lattice_index(candidates):
    from dreamnav_jax.pairuav import geometry

    return [int(i) for i in geometry.label_index(candidates[:, 0], candidates[:, 1])]


def lattice_labels_of(indices):
    from dreamnav_jax.pairuav import warp

    return warp.lattice_labels()[np.asarray(indices, int)].tolist()


def test_a_sum_of_two_scorers_adds_their_standardised_scores_at_the_second_ones_weight(params, pairs):
    """`refine.pipeline`: "denoise+warp-gain/mix6" scores each candidate with both scorers (off the tables their own
    rows read), standardises each pair's two score vectors over its candidates and adds the second at its weight; the
    posterior picks by `w · sum − log prior`; its seconds count the gain warp's table once (the set is drawn with it);
    without its weight it is refused; `choose_combine_weight` picks, on labelled pairs, the weight under which the
    better scorer decides."""
    from dreamnav_jax.pairuav import metrics
    from dreamnav_jax.refine.pipeline import MIX_SCORE, Pairs, Pipeline, Plan, ScorerSettings, pair_keys, standardized
    from dreamnav_jax.refine.posterior import choose_combine_weight

    src, tgt, coarse = pairs
    images = np.concatenate([np.asarray(src), np.asarray(tgt)])
    log_prior = np.asarray(jax.nn.log_softmax(jax.random.normal(jax.random.key(7), (3, 211)) * 3.0), np.float32)
    shared = Pairs(images, np.arange(3), np.arange(3, 6), np.asarray(coarse), pair_keys(4, range(3)), log_prior)
    settings = ScorerSettings(denoise_draws=2, denoise_space="x0")

    def row(method, **weights):
        return Pipeline(Plan.build(method, settings, hfov_deg=60.0, **weights), params, batch_pairs=2)(shared)

    denoised, warped = row("denoise/mix6"), row("warp-gain/mix6")
    for weight in (0.0, 0.5, 3.0):
        out = row("denoise+warp-gain/mix6", combine_weight=weight)
        np.testing.assert_array_equal(out.candidates, denoised.candidates)
        expected = standardized(denoised.scores) + weight * standardized(warped.scores)
        np.testing.assert_allclose(out.scores, expected, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(out.index, np.argmin(expected, axis=1))
        if weight == 0.0:  # the first scorer alone decides
            np.testing.assert_array_equal(out.index, denoised.index)
        posterior = row("denoise+warp-gain/mix6:posterior", combine_weight=weight, likelihood_weight=2.0)
        np.testing.assert_array_equal(posterior.index, np.argmin(2.0 * expected - posterior.log_prior, axis=1))
    gain_table = shared.label_scores[(MIX_SCORE, 60.0, None)][1]
    assert out.seconds_per_pair == pytest.approx(denoised.seconds_per_pair + warped.seconds_per_pair - gain_table)
    # each pair's standardised scores: mean 0, deviation 1 over the finite ones; +inf (pruned) stays; a tie is 0
    z = standardized(np.array([[1.0, 2.0, 4.0, np.inf], [5.0, 5.0, 5.0, 5.0]]))
    np.testing.assert_allclose([z[0, :3].mean(), z[0, :3].std()], [0.0, 1.0], atol=1e-6)
    assert z[0, 3] == np.inf and not z[1].any()
    with pytest.raises(UserError, match="combine_weight"):
        Pipeline(Plan.build("denoise+warp-gain/mix6", settings, hfov_deg=60.0), params)
    for bad in ("warp-gain+denoise/top5", "denoise+verify/top5", "denoise+warp/all", "oracle+warp/grid"):
        with pytest.raises(UserError, match="sum"):
            Plan.build(bad, settings, hfov_deg=60.0)
    # the weight on labelled pairs: the truth is candidate 0; the first scorer finds it in half the pairs, the second
    # in all: a weight where the second decides wins; swapped, the first alone (weight 0) does as well as any
    rng = np.random.default_rng(0)
    candidates = np.stack([np.array([[0.0, 0.0], [90.0, 40.0], [-90.0, 40.0], [180.0, 40.0]])] * 8)
    gt = np.zeros((8, 2))
    right = np.tile([0.0, 1.0, 1.2, 1.1], (8, 1)) + rng.normal(0, 0.01, (8, 4))
    half = np.where(np.arange(8)[:, None] < 4, right, right[:, ::-1])
    weight, figures = choose_combine_weight(half, right, candidates, gt)
    assert figures["sr_polar"] == 1.0 and weight >= 1.0
    weight, figures = choose_combine_weight(right, half, candidates, gt, weights=(0.0, 100.0))
    assert (weight, figures["sr_polar"]) == (0.0, 1.0)
    assert metrics.SUCCESS_RADIUS_M < 40.0  # the wrong candidates are failures
