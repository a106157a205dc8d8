"""Stage II's inference: `refine(params, src, tgt, coarse)`, a pure JAX function
(`from dreamnav_jax.refine import refine, load_world_params`).

From Stage I's coarse action it builds candidate actions (the paper's 3×3 grid of offsets, or any set
given), scores each against the target with the world model, and returns the best. All candidates of a
pair are evaluated with `jax.vmap` over their poses inside one compiled function, and they share their
random draws (one initial noise per pair for "imagine"; one set of (t, ε) draws for "denoise"), so that
the choice reflects the pose, not the noise. (The official code draws separate noise per candidate.)

Scorers (lower is better):
  "imagine" — the paper's: DDIM-sample each candidate's latent, decode, pixel MSE to the target in [−1, 1];
  "denoise" — not in the paper: the world model's denoising error on the target's own latent under the
      candidate's condition, averaged over a few (t, ε) draws: the diffusion model used as a likelihood
      ("Your Diffusion Model is Secretly a Zero-Shot Classifier", Li et al. 2023). No sampling loop.
  "warp" — not in the paper, no learning: the source warped to each candidate by the protocol's ground-plane
      homography (`pairuav.warp`), pixel MSE to the target, the best over the source frames consistent with the
      candidate (a masked split hides the source's frame); `params` may be None. `refine_over_lattice` scores
      all 211 legal labels this way. "warp-gain" fits a per-channel affine (exposure, white balance) over the
      covered pixels first; "warp-robust" then truncates each pixel's absolute error, so that the pixels of
      high parallax (towers, trees) cost the same under every candidate (`WARP_SCORES`);
  "verify" — not in the paper: a small CNN trained on training buildings to tell the truth from other labels in
      the source warped to each candidate (the gain scorer's best frame and correction) beside the target
      (`refine.verifier`); `params` is its `VerifierParams`, not a world model's;
  "oracle" — a perfect world model: pixel MSE of the candidates' true views (`views=`), which only the
      synthetic world can render (`refine.fidelity.true_views`); the upper bound at a candidate set.

`params` is a `WorldParams`: one pytree of the world model's and the VAE's weights, whose static fields
(graph definitions, scaling factor, diffusion config) travel in its tree structure, so `refine` composes
with `jax.jit` and `jax.vmap` like any function of arrays.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from dreamnav_jax.data.images import to_signed_unit, to_unit_interval
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import geometry, warp
from dreamnav_jax.refine import diffusion
from dreamnav_jax.refine.candidates import grid_candidates, grid_offsets
from dreamnav_jax.refine.model import warped_condition
from dreamnav_jax.refine.posterior import posterior_objective
from dreamnav_jax.refine.verifier import VerifierParams, verifier_scores

# the warp scorers and the error each takes (`pairuav.warp.WARP_ERRORS`): the protocol's plain MSE, the MSE after a
# per-channel affine (a flight's auto exposure), the truncated absolute error after it (parallax too)
WARP_SCORES = {"warp": "mse", "warp-gain": "gain", "warp-robust": "robust"}
SCORES = ("imagine", "denoise", *WARP_SCORES, "verify", "oracle")


@struct.dataclass
class WorldParams:
    """The weights `refine` needs, as one pytree: `world` (the world model's nnx.State: UNet, ControlNet,
    pose encoder, LoRA) and `vae` (the autoencoder's); the rest is static."""

    world: Any
    vae: Any
    world_graphdef: Any = struct.field(pytree_node=False)
    vae_graphdef: Any = struct.field(pytree_node=False)
    scaling_factor: float = struct.field(pytree_node=False)
    diffusion: diffusion.DiffusionConfig = struct.field(pytree_node=False)
    image_px: int = struct.field(pytree_node=False)


def load_world_params(config, workdir: str | Path) -> WorldParams:
    """The `WorldParams` of a trained world-model run (`refine.train.WorldTrainConfig` and its workdir)."""
    from dreamnav_jax.coarse.fov import with_fitted_camera
    from dreamnav_jax.refine import train as world_train

    config = with_fitted_camera(config)  # the warp inside a geometry-aware model needs the cameras' field of view
    graphdef, params = world_train.load_trained(config, workdir)
    vae = world_train.load_vae(config)
    return WorldParams(params, vae.params, graphdef, vae.graphdef, float(vae.scaling_factor), config.world.diffusion,
                       int(config.image_px))


class RefineResult(NamedTuple):
    """Per pair: the refined action (2,) (heading_deg, range_m), the chosen candidate's index, the candidates
    (K, 2), their scores (K,) (lower is better) and, when asked for, their images (K, H, W, 3) in [−1, 1]
    (None otherwise). Batched calls add a leading (B,)."""

    action: jax.Array
    index: jax.Array
    candidates: jax.Array
    scores: jax.Array
    images: jax.Array | None


def guided_output(model, x, timesteps, heading_deg, range_m, hint, guidance_scale: float):
    """The world model's output under classifier-free guidance: uncond + scale · (cond − uncond), uncond with every
    condition dropped (`WorldModel`'s keep = 0); scale 1 is the conditional output alone (one call, not two).
    x (B, h, w, C), timesteps, heading_deg, range_m (B,), hint (B, H, W, 3) in [0, 1] → (B, h, w, C).
    `guidance_scale` is a Python float (the world config's, static in the compiled function), never traced."""
    return guided_predictor(model, heading_deg, range_m, hint, guidance_scale)(x, timesteps)


def guided_predictor(model, heading_deg, range_m, hint, guidance_scale: float):
    """`guided_output` as a function of (x (B, h, w, C), timesteps (B,)) alone, the B conditions (heading_deg,
    range_m (B,), hint (B, H, W, 3) in [0, 1]) computed once (`WorldModel.condition`): DDIM reads them at every
    step."""
    guidance_scale = float(guidance_scale)
    if guidance_scale == 1.0:
        conditioning = model.condition(heading_deg, range_m, hint)
        return lambda x, timesteps: model.predict(x, timesteps, conditioning)
    batch = heading_deg.shape[0]
    keep = jnp.concatenate([jnp.ones((batch,), jnp.float32), jnp.zeros((batch,), jnp.float32)])
    conditioning = model.condition(*(jnp.concatenate([v, v]) for v in (heading_deg, range_m, hint)), keep)

    def predict(x, timesteps):
        both = model.predict(jnp.concatenate([x, x]), jnp.concatenate([timesteps, timesteps]), conditioning)
        cond, uncond = both[:batch], both[batch:]
        return uncond + guidance_scale * (cond - uncond)

    return predict


def imagine_views(params: WorldParams, hint, heading_deg, range_m, x_T, key, *, steps: int, eta: float = 0.0,
                  composite: bool | None = None, guidance_scale: float | None = None):
    """The imagined views of N conditions: hint (N, H, W, 3) uint8 source images, heading_deg, range_m (N,),
    x_T (N, h, w, C) initial noise → (N, H, W, 3) in [−1, 1] (clipped, as diffusers clamps its decoder).
    DDIM in latent space, then the VAE's decoder; with `composite` (default: the world config's), the source's warp
    where it is valid and the decoded view elsewhere; `guidance_scale` (default: the world config's) is
    classifier-free guidance (`guided_output`)."""
    model = nnx.merge(params.world_graphdef, params.world)
    composite = model.config.composite if composite is None else composite
    guidance_scale = model.config.guidance_scale if guidance_scale is None else guidance_scale
    unit_hint = to_unit_interval(hint)
    guided = guided_predictor(model, heading_deg, range_m, unit_hint, guidance_scale)  # the conditions, once

    def predict(x, t):
        return guided(x, jnp.full((x.shape[0],), t, jnp.int32))

    z0 = diffusion.ddim_sample(predict, diffusion.make_schedule(params.diffusion), x_T, key,
                               num_inference_steps=steps, eta=eta, spacing=params.diffusion.timestep_spacing,
                               prediction_type=params.diffusion.prediction_type)
    decoded = jnp.clip(nnx.merge(params.vae_graphdef, params.vae).decode(z0 / params.scaling_factor), -1.0, 1.0)
    if composite:
        if model.config.warp_hfov_deg is None:
            raise UserError("imagine_views: the composite warps the source, and the world model's config has no "
                            "field of view (WorldConfig.warp_hfov_deg; coarse.fov.with_fitted_camera fills it)")
        warped, valid = warped_condition(unit_hint, heading_deg, range_m, model.config.warp_hfov_deg)
        decoded = valid * (2.0 * warped - 1.0) + (1.0 - valid) * decoded
    return decoded


def latent_shape(params: WorldParams) -> tuple[int, int, int]:
    """(h, w, C) of the world model's latents."""
    vae_config = nnx.merge(params.vae_graphdef, params.vae).config
    side = params.image_px // vae_config.downsample_factor
    return side, side, vae_config.latent_channels


def denoise_timesteps(draws: int, num_train_steps: int, t_range=(0.0, 1.0)):
    """`draws` stratified timesteps over a fraction of the schedule (the middle of each stratum): (draws,) int32."""
    lo, hi = t_range
    centres = lo + (hi - lo) * (np.arange(draws) + 0.5) / draws
    return jnp.asarray(np.minimum((centres * num_train_steps).astype(np.int32), num_train_steps - 1))


def _check_inputs(params: WorldParams | None, src, tgt, candidates, views, score: str):
    if score not in SCORES:
        raise UserError(f"score={score!r} is not one of {SCORES}")
    if params is None and score not in WARP_SCORES:
        raise UserError(f"refine: score={score!r} needs the world model's params (load_world_params); only the "
                        f"warp scorers {tuple(WARP_SCORES)} work without them")
    if (score == "verify") != isinstance(params, VerifierParams) and params is not None:
        raise UserError(f"refine: score={score!r} takes {'a verifier' if score == 'verify' else 'a world model'}'s "
                        f"params, not {type(params).__name__} (refine.verifier.load_verifier, load_world_params)")
    side = src.shape[-2] if params is None else params.image_px
    want = (side, side, 3)
    for name, image in (("src", src), ("tgt", tgt)):
        if tuple(image.shape[-3:]) != want:
            raise UserError(f"refine: {name} has shape {tuple(image.shape)}; the world model takes images of "
                            f"{want} (resize them as the image cache does: data.images.image_cache)")
        if image.dtype != jnp.uint8:
            raise UserError(f"refine: {name} is {image.dtype}; give uint8 pixels in [0, 255], as the image cache holds")
    if candidates.ndim < 2 or candidates.shape[-1] != 2:
        raise UserError(f"refine: candidates (or coarse + offsets) have shape {tuple(candidates.shape)}, "
                        "not (K, 2) (heading_deg, range_m)")
    if score == "oracle":
        if views is None:
            raise UserError("score='oracle' needs the candidates' true views (views=), which only the synthetic "
                            "world can render (refine.fidelity.true_views); a real PairUAV split has no scene")
        if tuple(views.shape[-4:]) != (candidates.shape[-2],) + want:
            raise UserError(f"refine: views have shape {tuple(views.shape)}, not (K, {want}) for K = "
                            f"{candidates.shape[-2]} candidates")


def _refine_pair(params: WorldParams | None, src, tgt, candidates, key, views, log_prior, likelihood_weight, *, score,
                 steps, eta, draws, t_range, return_images, hfov_deg, space="eps", bidirectional=False, prune_keep=0,
                 prune_draws=0):
    """One pair: src, tgt (H, W, 3) uint8, candidates (K, 2), views (K, H, W, 3) uint8 or None, log_prior (K,) or
    None."""
    target = to_signed_unit(tgt)
    images = None
    if score == "imagine":
        x_T = jax.random.normal(jax.random.fold_in(key, 0), latent_shape(params), jnp.float32)
        ddim_key = jax.random.fold_in(key, 1)  # η's noise: shared by the candidates too

        def one(action):
            view = imagine_views(params, src[None], action[None, 0], action[None, 1], x_T[None], ddim_key,
                                 steps=steps, eta=eta)
            return view[0]

        images = jax.vmap(one)(candidates)
        scores = jnp.mean((images - target) ** 2, axis=(1, 2, 3))
    elif score == "denoise":
        scores = _denoise_scores(params, src, tgt, candidates, key, log_prior, likelihood_weight, draws=draws,
                                 t_range=t_range, space=space, bidirectional=bidirectional, prune_keep=prune_keep,
                                 prune_draws=prune_draws)
    elif score == "verify":
        scores = verifier_scores(params, to_signed_unit(src), target, candidates, hfov_deg=hfov_deg)
    elif score in WARP_SCORES:
        scores = warp.warp_scores(to_signed_unit(src), target, candidates, hfov_deg=hfov_deg,
                                  error=WARP_SCORES[score])[0]
        if return_images:
            images = jax.vmap(lambda c: warp.warp_to_action(to_signed_unit(src), c[0], c[1], hfov_deg=hfov_deg)[0])(
                candidates)
    else:
        images = to_signed_unit(views)
        scores = jnp.mean((images - target) ** 2, axis=(1, 2, 3))
    best = jnp.argmin(posterior_objective(scores, log_prior, likelihood_weight))
    action = candidates[best]
    return RefineResult(action, best, candidates, scores, images if return_images else None)


def inverse_action(action):
    """The action that takes the target back to the source: (..., 2) → (..., 2), (−heading, −range). Exact on the
    protocol's orbit (`geometry.wrap180` is odd, so the label of (b, a) is minus the label of (a, b))."""
    return -jnp.asarray(action)


DENOISE_SPACES = ("eps", "x0", "v")


def _denoise_errors(params: WorldParams, model, schedule, hint, z0, z_t, noise, t, action, space: str):
    """The per-draw denoising error (n,) of the latent z0 (h, w, C) under one action (2,) given the hint (H, W, 3)
    uint8: z_t, noise (n, h, w, C) and t (n,) the shared draws; the error in ε, x₀ or v space."""
    n = t.shape[0]
    # the condition is the same at every draw: computed once (the hint block and the warp), read at the n timesteps
    conditioning = model.condition(action[None, 0], action[None, 1], to_unit_interval(hint)[None])
    output = model.predict(z_t, t, conditioning.repeated(n))
    x0_hat, eps_hat = diffusion.clean_and_noise(params.diffusion.prediction_type, schedule, z_t, output, t)
    if space == "eps":
        error = (eps_hat - noise) ** 2
    elif space == "x0":
        error = (x0_hat - z0) ** 2
    else:  # v = √ᾱ·ε − √(1 − ᾱ)·x₀, the same for the prediction and the truth
        alpha_bar = schedule.alphas_cumprod[t][:, None, None, None]
        error = (jnp.sqrt(alpha_bar) * (eps_hat - noise) - jnp.sqrt(1.0 - alpha_bar) * (x0_hat - z0)) ** 2
    return jnp.mean(error, axis=(1, 2, 3))


def _denoise_scores(params: WorldParams, src, tgt, candidates, key, log_prior, likelihood_weight, *, draws: int,
                    t_range, space: str, bidirectional: bool, prune_keep: int, prune_draws: int):
    """The "denoise" scores (K,) of one pair: the mean denoising error of the target's latent under each candidate
    given the source (and, `bidirectional`, plus the source's under the inverse action given the target, with the
    same draws, so that swapping the pair and inverting the action gives the same score). All candidates share the
    (t, ε) draws: `draws` + `prune_draws` stratified timesteps over `t_range`. With `prune_keep` > 0 the candidates
    are scored in two rounds: all of them with `draws` of the draws (the strata nearest `draws` even centres,
    spread over the band),
    then the `prune_keep` of least posterior objective with the other `prune_draws` too; their score is the mean
    over all the draws (what scoring every candidate with all of them gives), the others' +inf."""
    vae = nnx.merge(params.vae_graphdef, params.vae)
    model = nnx.merge(params.world_graphdef, params.world)
    schedule = diffusion.make_schedule(params.diffusion)
    total = draws + (prune_draws if prune_keep else 0)
    t = denoise_timesteps(total, schedule.alphas_cumprod.shape[0], t_range)
    directions = [(src, to_signed_unit(tgt), 1.0)] + ([(tgt, to_signed_unit(src), -1.0)] if bidirectional else [])
    latents = [params.scaling_factor * vae.encode(image[None])[0][0] for _, image, _ in directions]  # posterior means
    noise = jax.random.normal(key, (total,) + latents[0].shape, jnp.float32)  # one set for both directions
    noisy = [diffusion.add_noise(schedule, jnp.broadcast_to(z0, noise.shape), noise, t) for z0 in latents]

    def errors(action, draw):  # (len(draw),) summed over the directions
        return sum(_denoise_errors(params, model, schedule, hint, z0, z_t[draw], noise[draw], t[draw], sign * action,
                                   space) for (hint, _, sign), z0, z_t in zip(directions, latents, noisy))

    if not prune_keep:
        return jax.vmap(lambda a: jnp.mean(errors(a, np.arange(total))))(candidates)
    first = np.unique(((np.arange(draws) + 0.5) * total / draws).astype(int))
    rest = np.setdiff1d(np.arange(total), first)
    round_one = jax.vmap(lambda a: errors(a, first))(candidates)  # (K, draws)
    keep = min(int(prune_keep), candidates.shape[0])
    objective = posterior_objective(jnp.mean(round_one, axis=1), log_prior, likelihood_weight)
    kept = jax.lax.top_k(-objective, keep)[1]
    round_two = jax.vmap(lambda a: errors(a, rest))(candidates[kept])  # (keep, prune_draws)
    mean = (jnp.sum(round_one[kept], axis=1) + jnp.sum(round_two, axis=1)) / total
    return jnp.full((candidates.shape[0],), jnp.inf, jnp.float32).at[kept].set(mean)


def refine(params: WorldParams | None, src, tgt, coarse=None, *, key=None, offsets=None, candidates=None,
           score: str = "imagine", steps: int = 20, eta: float = 0.0, draws: int = 8, t_range=(0.0, 1.0), views=None,
           return_images: bool = False, hfov_deg: float | None = None, log_prior=None,
           likelihood_weight=1.0, space: str = "eps", bidirectional: bool = False, prune_keep: int = 0,
           prune_draws: int = 0) -> RefineResult:
    """Stage II: the candidate action whose imagined (or denoised, or true) view best matches the target.

    src, tgt: (H, W, 3) or (B, H, W, 3) uint8 images at the world model's size. coarse: (2,) or (B, 2)
    Stage I's (heading_deg, range_m). Candidates: `coarse` + `offsets` (K, 2) (default: the paper's 3×3
    grid, ±10° × ±1.5 m), or `candidates` (K, 2) / (B, K, 2) given directly (e.g. `lattice_candidates`).
    key: a PRNG key, split over the pairs of a batch (so a batch of B equals B calls with
    `jax.random.split(key, B)`); the K candidates of a pair share their draws. Default `jax.random.key(0)`: the
    design card's four-argument call `refine(params, src, tgt, coarse)` is deterministic. steps, eta: DDIM's
    ("imagine"); draws, t_range: the (t, ε) draws of "denoise" and the fraction of the schedule they cover;
    views: (K, H, W, 3) / (B, K, H, W, 3) uint8 true views ("oracle"); hfov_deg: the cameras' field of view, fitted
    on training pairs (`coarse.fov.fitted_camera`), which the warp scorers need (params may be None there, and the
    images any square size); the world model's own warp reads its config's.
    Posterior selection (past the paper): `log_prior` (K,) / (B, K), the log-probability of each candidate under
    Stage I (`geometry.lattice_log_prior`, or the lattice head's), makes the choice the least
    `likelihood_weight · score − log_prior` (`posterior_objective`); without it, the least score.
    "denoise" only: `space` ("eps", "x0", "v") is where the denoising error is measured (in ε space the high-noise
    draws, where the conditions decide, weigh little); `bidirectional` adds the source's error under the inverse
    action given the target; `prune_keep` > 0 scores in two rounds, the best `prune_keep` of the first getting
    `prune_draws` more draws (`_denoise_scores`).
    Pure: jit it (with the keyword arguments but `log_prior` and `likelihood_weight` static) or call it inside
    jitted code. One compiled function serves any batch of the same K. A NaN coarse action gives a NaN action.
    """
    src, tgt = jnp.asarray(src), jnp.asarray(tgt)
    single = src.ndim == 3
    key = jax.random.key(0) if key is None else key
    if candidates is None:
        if coarse is None:
            raise UserError("refine: give coarse (with offsets, default the 3x3 grid) or candidates")
        coarse = jnp.asarray(coarse, jnp.float32)
        offsets = grid_offsets() if offsets is None else offsets
        offsets = jnp.asarray(offsets, jnp.float32)
        if offsets.ndim != 2 or offsets.shape[1] != 2:
            raise UserError(f"refine: offsets have shape {tuple(offsets.shape)}, not (K, 2) (heading_deg, range_m)")
        if coarse.shape[-1:] != (2,) or coarse.ndim != (1 if single else 2):
            raise UserError(f"refine: coarse has shape {tuple(coarse.shape)}, not {'(2,)' if single else '(B, 2)'}")
        candidates = grid_candidates(coarse, offsets)
        valid = jnp.all(jnp.isfinite(coarse), axis=-1)
    else:
        if not isinstance(candidates, jax.core.Tracer):  # values known here (not under jit): check them
            values = np.asarray(candidates, np.float32)
            finite = values[np.isfinite(values).all(axis=-1)]
            if finite.size and (np.abs(finite[:, 0]).max() > geometry.MAX_ABS_HEADING_DEG
                                or np.abs(finite[:, 1]).max() > geometry.MAX_ABS_RANGE_M):
                raise UserError(f"refine: candidates outside the protocol's actions (|heading| <= "
                                f"{geometry.MAX_ABS_HEADING_DEG:.0f} deg, |range| <= {geometry.MAX_ABS_RANGE_M:.0f} m): "
                                f"heading up to {np.abs(finite[:, 0]).max():.1f}, range up to "
                                f"{np.abs(finite[:, 1]).max():.1f}")
        candidates = jnp.asarray(candidates, jnp.float32)
        valid = jnp.all(jnp.isfinite(candidates), axis=(-2, -1))
    _check_inputs(params, src, tgt, candidates, views, score)
    if space not in DENOISE_SPACES:
        raise UserError(f"refine: space={space!r} is not one of {DENOISE_SPACES}")
    if prune_keep < 0 or (prune_keep and prune_draws < 1):
        raise UserError(f"refine: prune_keep={prune_keep} must be >= 0, and pruning needs prune_draws >= 1 "
                        f"(got {prune_draws})")
    if log_prior is not None:
        log_prior = jnp.asarray(log_prior, jnp.float32)
        allowed = {tuple(candidates.shape[-2:-1])} | ({tuple(src.shape[:1] + candidates.shape[-2:-1])} if not single
                                                      else set())
        if tuple(log_prior.shape) not in allowed:
            raise UserError(f"refine: log_prior has shape {tuple(log_prior.shape)}, not one of {sorted(allowed)} "
                            "(one log-probability per candidate)")
    if score in WARP_SCORES or score == "verify":
        if hfov_deg is None:
            raise UserError(f"refine: score={score!r} needs hfov_deg, the cameras' field of view (fit it on the "
                            "training split: dreamnav fit-fov)")
        if not isinstance(hfov_deg, jax.core.Tracer):
            warp.check_hfov(hfov_deg)
    run = lambda s, t, c, k, v, p: _refine_pair(  # noqa: E731
        params, s, t, c, k, v, p, likelihood_weight, score=score, steps=steps, eta=eta, draws=draws, t_range=t_range,
        return_images=return_images, hfov_deg=hfov_deg, space=space, bidirectional=bidirectional,
        prune_keep=prune_keep, prune_draws=prune_draws)
    if single:
        result = run(src, tgt, candidates, key, views, log_prior)
    else:
        if candidates.ndim == 2:
            candidates = jnp.broadcast_to(candidates, (src.shape[0],) + candidates.shape)
        if log_prior is not None and log_prior.ndim == 1:
            log_prior = jnp.broadcast_to(log_prior, candidates.shape[:-1])
        keys = jax.random.split(key, src.shape[0])
        result = jax.vmap(run, in_axes=(0, 0, 0, 0, None if views is None else 0, None if log_prior is None else 0))(
            src, tgt, candidates, keys, views, log_prior)
    action = jnp.where(valid[..., None], result.action, jnp.nan)
    return result._replace(action=action)


def refine_over_lattice(src, tgt, *, hfov_deg: float, score: str = "warp", params=None) -> RefineResult:
    """A warp scorer (`WARP_SCORES`) over all 211 legal labels (`pairuav.warp.lattice_warp_scores`, from the 2,916
    frame pairs), or the verifier ("verify", `params` its `VerifierParams`) on them:
    src, tgt (H, H, 3) or (B, H, H, 3) uint8 → RefineResult with candidates (…, 211, 2). No prior: the warp's rows
    are the direct alignment every learned row must beat. Pure (jit it with hfov_deg static or traced)."""
    if score not in (*WARP_SCORES, "verify"):
        raise UserError(f"refine_over_lattice: score={score!r} is not one of {(*WARP_SCORES, 'verify')}")
    if (score == "verify") != isinstance(params, VerifierParams):
        raise UserError("refine_over_lattice: score='verify' takes the verifier's params (and only it takes params)")
    src, tgt = jnp.asarray(src), jnp.asarray(tgt)
    labels = jnp.asarray(warp.lattice_labels())

    def one(s, t):
        if score == "verify":
            scores = verifier_scores(params, to_signed_unit(s), to_signed_unit(t), hfov_deg=hfov_deg)
        else:
            scores = warp.lattice_warp_scores(to_signed_unit(s), to_signed_unit(t), hfov_deg=hfov_deg,
                                              error=WARP_SCORES[score])
        best = jnp.argmin(scores)
        return RefineResult(labels[best], best, labels, scores, None)

    return one(src, tgt) if src.ndim == 3 else jax.vmap(one)(src, tgt)
