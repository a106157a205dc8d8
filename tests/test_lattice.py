"""Stage I as a distribution over the label lattice: the label index, the lattice head (its probabilities, its
training on a separable toy set), the Gaussian prior of a regression head, and the calibration summary."""

import numpy as np
import pytest

from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry, metrics, warp


def test_label_index_inverts_the_lattice_and_refuses_what_the_protocol_cannot_give():
    labels = warp.lattice_labels()
    np.testing.assert_array_equal(geometry.label_index(labels[:, 0], labels[:, 1]), np.arange(211))
    frame_a, frame_b = geometry.ordered_frame_pairs()
    heading, range_m = geometry.pair_label(frame_a, frame_b)
    index = geometry.label_index(heading, range_m)
    np.testing.assert_allclose(labels[index], np.stack([heading, range_m], 1), atol=1e-4)
    # a range of a legal D with the wrong heading, a range between two Ds, an illegal D, NaN
    bad = geometry.label_index(np.array([labels[5, 0] + 4.0, 0.0, 0.0, np.nan]), np.array([labels[5, 1], 0.25, -1.0, 0.0]))
    np.testing.assert_array_equal(bad, -1)


def test_a_classifiers_off_lattice_labels_are_counted_once_and_none_on_it_is_an_error(capsys):
    labels = warp.lattice_labels()
    heading = np.array([labels[3, 0], labels[3, 0] + 4.0, labels[100, 0], np.nan])
    range_m = np.array([labels[3, 1], labels[3, 1], labels[100, 1], 0.0])
    np.testing.assert_array_equal(geometry.lattice_classes(heading, range_m, what="the toy pairs"), [3, -1, 100, -1])
    assert capsys.readouterr().out.splitlines() == ["the toy pairs: 2 of 4 labels are off the protocol's lattice and "
                                                    "have no class (weight 0)"]
    geometry.lattice_classes(labels[:, 0], labels[:, 1], what="all of them on it")
    assert capsys.readouterr().out == ""  # nothing to say
    with pytest.raises(UserError, match="the toy pairs: none of its 2 labels"):
        geometry.lattice_classes(heading[[1, 3]], range_m[[1, 3]], what="the toy pairs")


def test_gaussian_prior_is_a_distribution_ranked_as_the_snap():
    prior = geometry.lattice_log_prior(np.array([37.0, -150.0]), np.array([-20.0, 60.0]), heading_sigma_deg=20.0,
                                       range_sigma_m=15.0)
    np.testing.assert_allclose(np.exp(prior).sum(axis=-1), 1.0, rtol=1e-5)
    heading, range_m = geometry.lattice_hypotheses(np.array([37.0, -150.0]), np.array([-20.0, 60.0]), 5,
                                                   heading_sigma_deg=20.0, range_sigma_m=15.0)
    labels = warp.lattice_labels()
    top = np.argsort(-prior, axis=-1, kind="stable")[:, :5]
    np.testing.assert_allclose(labels[top][..., 0], heading, atol=1e-4)
    np.testing.assert_allclose(labels[top][..., 1], range_m, atol=1e-4)


def test_lattice_summary_counts_ranks_and_calibration():
    labels = warp.lattice_labels()
    truth = np.array([3, 50, 100, 200])
    logits = np.full((4, 211), -5.0)
    logits[0, 3] = 5.0  # top-1
    logits[1, 0], logits[1, 50] = 5.0, 4.0  # second
    logits[2, :30] = 5.0  # rank 30: outside the top-27, inside the top-54
    logits[3, 200] = 5.0
    log_probs = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    out = metrics.lattice_summary(log_probs, labels[truth])
    assert out["lattice_top1"] == 0.5 and out["lattice_top9"] == 0.75 and out["lattice_top27"] == 0.75
    assert out["lattice_top54"] == 1.0 and out["lattice_n"] == 4
    np.testing.assert_allclose(out["lattice_nll"], -log_probs[np.arange(4), truth].mean())
    # a perfectly calibrated set: confidence 0.5 and half right
    assert metrics.expected_calibration_error(np.full(4, 0.5), np.array([1, 0, 1, 0], bool)) == pytest.approx(0.0)
    assert metrics.expected_calibration_error(np.full(4, 0.9), np.zeros(4, bool)) == pytest.approx(0.9)


def test_lattice_head_sums_to_one_and_learns_a_separable_toy_set():
    import jax
    import jax.numpy as jnp
    import optax
    from flax import nnx

    from dreamnav_jax.coarse import model as coarse
    from dreamnav_jax.models.resnet import ResNetConfig

    config = coarse.CoarseConfig(inputs="rgb_pair", backbone="resnet", image_px=8, lattice_weight=1.0,
                                 regression_weight=0.0, resnet=ResNetConfig(widths=(8,), blocks=(1,), groups=2))
    graphdef, params = nnx.split(coarse.build_model(config))
    optimizer = optax.adam(3e-2)
    fns = coarse.make_functions(config, graphdef, optimizer)
    labels = warp.lattice_labels()
    classes = np.array([7, 60, 133, 190])  # four labels, each with its own colour of target
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]], np.uint8)
    batch = {"src_rgb": jnp.zeros((4, 8, 8, 3), jnp.uint8),
             "tgt_rgb": jnp.asarray(np.broadcast_to(colours[:, None, None], (4, 8, 8, 3))),
             "heading_deg": jnp.asarray(labels[classes, 0]), "range_m": jnp.asarray(labels[classes, 1])}
    log_probs = np.asarray(fns.lattice_logprobs(params, batch))
    assert log_probs.shape == (4, 211)
    np.testing.assert_allclose(np.exp(log_probs).sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(log_probs, -np.log(211.0), atol=1e-5)  # a zero-initialised head: uniform
    opt_state = optimizer.init(params)
    for step in range(60):
        params, opt_state, m = fns.train_step(params, opt_state, batch, jax.random.key(step))
    log_probs = np.asarray(fns.lattice_logprobs(params, batch))
    np.testing.assert_allclose(np.exp(log_probs).sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(np.argmax(log_probs, axis=1), classes)
    assert float(m["lattice_top1"]) == 1.0 and float(m["loss_lattice"]) < 0.5
    assert "loss_range" in m  # the regression's terms are still reported, weighted 0


def test_lattice_head_weights_are_checked():
    from dreamnav_jax.coarse.model import CoarseConfig

    with pytest.raises(UserError, match="lattice_weight=0.0 and regression_weight=0.0"):
        CoarseConfig(lattice_weight=0.0, regression_weight=0.0)
    assert CoarseConfig().outputs == 3 and CoarseConfig(lattice_weight=0.5).outputs == 214


def test_refine_eval_methods_parse_and_bad_ones_are_refused():
    from dreamnav_jax.refine.pipeline import parse_method

    assert parse_method("denoise/prior27:posterior") == ("denoise", "prior", 27, True)
    assert parse_method("prior/top54") == ("prior", "top", 54, False)
    assert parse_method("imagine/grid") == ("imagine", "grid", 0, False)
    for bad in ("denoise/grid:posterior", "prior/lattice", "prior/prior9:posterior", "denoise/all", "warp/prior1",
                "warp/prior210", "denoise/prior27:map", "guess/prior9", "oracle/top9:posterior"):
        with pytest.raises(UserError, match=f"method '{bad}' is not <scorer>/<candidates>"):
            parse_method(bad)


def test_prior_candidates_are_the_priors_best_then_the_geometric_and_warp_estimates():
    from dreamnav_jax.refine.candidates import prior_candidates

    labels = warp.lattice_labels()
    rng = np.random.default_rng(0)
    logits = rng.normal(size=(3, 211))
    log_prior = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    geometric = np.array([labels[17] + [1.0, 0.4], labels[0], labels[0]], np.float32)  # near label 17; unfitted
    fitted = np.array([True, False, True])
    warp_best = labels[[100, 101, 102]]
    candidates, lp = prior_candidates(log_prior, 5, geometric=geometric, fitted=fitted, warp_best=warp_best,
                                      sigmas=(10.0, 10.0))
    assert candidates.shape == (3, 7, 2) and lp.shape == (3, 7)
    order = np.argsort(-log_prior, axis=1)
    np.testing.assert_allclose(candidates[:, :5], labels[order[:, :5]])
    np.testing.assert_allclose(candidates[0, 5], labels[17])  # snapped to its label
    np.testing.assert_allclose(candidates[1, 5], labels[order[1, 5]])  # no homography: the prior's sixth
    np.testing.assert_allclose(candidates[:, 6], warp_best)
    index = geometry.label_index(candidates[..., 0], candidates[..., 1])
    np.testing.assert_allclose(lp, np.take_along_axis(log_prior, index, axis=1), rtol=1e-6)


def test_the_likelihood_weight_is_chosen_where_it_helps():
    from dreamnav_jax.refine.posterior import choose_likelihood_weight

    labels = warp.lattice_labels()
    candidates = np.broadcast_to(labels[[0, 50, 150]], (4, 3, 2)).copy()
    gt = labels[[0, 50, 150, 150]]
    # the likelihood is right on every pair, the prior on the first only: a weight past log(0.8 / 0.1) wins
    scores = np.array([[0.0, 1, 1], [1, 0.0, 1], [1, 1, 0.0], [1, 1, 0.0]])
    log_prior = np.log(np.array([[0.8, 0.1, 0.1]] * 4))
    weight, stats = choose_likelihood_weight(scores, log_prior, candidates, gt)
    assert weight > np.log(8.0) and stats["sr_polar"] == 1.0 and stats["selector_accuracy"] == 1.0
    # a likelihood that is wrong everywhere: the smallest weight (the prior's choice) wins
    weight, stats = choose_likelihood_weight(scores[:, ::-1].copy(), np.log(np.array([[0.1, 0.1, 0.8]] * 4)),
                                             candidates, gt)
    assert weight < np.log(8.0) and stats["sr_polar"] == 0.5  # inside the range where the prior decides


def test_the_selection_picks_the_least_posterior_objective_and_refuses_a_pair_with_every_candidate_pruned():
    from dreamnav_jax.refine.posterior import select

    scores = np.array([[3.0, 1.0, 2.0], [1.0, np.inf, 2.0]])
    np.testing.assert_array_equal(select(scores), [1, 0])
    log_prior = np.log(np.array([[0.98, 0.01, 0.01], [0.01, 0.98, 0.01]]))
    np.testing.assert_array_equal(select(scores, log_prior, 1.0), [0, 0])  # a pruned candidate stays out
    np.testing.assert_array_equal(select(scores, log_prior, 100.0), [1, 0])
    with pytest.raises(ValueError, match=r"every candidate scores \+inf for pairs \[1\]"):
        select(np.array([[1.0, 2.0], [np.inf, np.inf]]))


def test_mixed_candidates_are_the_priors_best_half_then_the_warps_best_of_the_rest():
    from dreamnav_jax.refine.candidates import mixed_candidates

    labels = warp.lattice_labels()
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(2, 211))
    log_prior = logits - np.log(np.exp(logits).sum(1, keepdims=True))
    warp_scores = rng.uniform(size=(2, 211))
    order = np.argsort(-log_prior, axis=1)
    warp_scores[0, order[0, 1]] = -1.0  # the warp's best label is among the prior's best: not counted twice
    candidates, lp = mixed_candidates(log_prior, warp_scores, 7)
    assert candidates.shape == (2, 7, 2) and lp.shape == (2, 7)
    index = geometry.label_index(candidates[..., 0], candidates[..., 1])
    np.testing.assert_array_equal(index[:, :4], order[:, :4])
    for i in range(2):
        rest = [j for j in np.argsort(warp_scores[i]) if j not in order[i, :4]][:3]
        np.testing.assert_array_equal(index[i, 4:], rest)
        assert len(set(index[i].tolist())) == 7
    np.testing.assert_allclose(lp, np.take_along_axis(log_prior, index, axis=1), rtol=1e-6)
    np.testing.assert_allclose(candidates, labels[index])
