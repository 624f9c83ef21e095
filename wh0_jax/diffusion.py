"""Gaussian diffusion for the action decoder: the squared-cosine schedule, `q_sample`, DDIM and CFG.

Usable on its own: nothing here knows about the policy. The schedule follows guided-diffusion's
"squaredcos_cap_v2" (`betas_for_alpha_bar` with max beta 0.999); the model predicts epsilon; DDIM runs on
timesteps respaced from the training steps (100 -> 90, 80, ..., 0 for 10 steps), as guided-diffusion's
"ddim10" spacing. DDIM with eta 0 is deterministic, so the fixed-small variance of the DDPM posterior never
enters sampling.

The sampler is one `jax.lax.fori_loop` over the respaced steps (`ddim_loop` by step index, `ddim_sample` by
timestep): it compiles once and exports with a symbolic batch dimension (no Python control flow on traced
values, no concrete batch size).
"""
from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from wh0_jax.policy_config import DiffusionConfig

EpsFn = Callable[[Array, Array], Array]  # (x_t [n ...], t [n] int32) -> eps [n ...]


# --------------------------------------------------------------------------------------------------------------
# Schedule
# --------------------------------------------------------------------------------------------------------------

def betas_for_alpha_bar(num_steps: int, alpha_bar: Callable[[float], float], max_beta: float) -> np.ndarray:
    """Betas discretising a continuous alpha_bar(t), t in [0, 1], each capped at max_beta -> [T] float64."""
    return np.array([min(1.0 - alpha_bar((i + 1) / num_steps) / alpha_bar(i / num_steps), max_beta)
                     for i in range(num_steps)], np.float64)


def betas(cfg: DiffusionConfig) -> np.ndarray:
    """The training betas of the configured schedule -> [num_steps] float64."""
    if cfg.schedule == "squaredcos_cap_v2":
        return betas_for_alpha_bar(cfg.num_steps, lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2,
                                   cfg.max_beta)
    if cfg.schedule == "linear":  # DDPM's, scaled to the step count as guided-diffusion does
        scale = 1000.0 / cfg.num_steps
        return np.linspace(scale * 1e-4, scale * 0.02, cfg.num_steps, dtype=np.float64)
    raise ValueError(f"unknown diffusion schedule {cfg.schedule!r}; expected 'squaredcos_cap_v2' or 'linear'")


def alphas_cumprod(cfg: DiffusionConfig) -> np.ndarray:
    """prod_{s <= t} (1 - beta_s) -> [num_steps] float64."""
    return np.cumprod(1.0 - betas(cfg))


def ddim_timesteps(cfg: DiffusionConfig) -> np.ndarray:
    """The respaced sampling timesteps, descending (100 steps, 10 samples -> 90, 80, ..., 0) -> [S] int32."""
    if not 1 <= cfg.sample_steps <= cfg.num_steps:
        raise ValueError(f"sample_steps={cfg.sample_steps} must lie in [1, num_steps={cfg.num_steps}]")
    stride = cfg.num_steps // cfg.sample_steps  # guided-diffusion "ddimN" spacing: range(0, T, T // N)
    return np.arange(0, cfg.num_steps, stride, dtype=np.int32)[: cfg.sample_steps][::-1].copy()


def _take(table: Float[Array, "T"], t: Int[Array, "n"], like: Array) -> Array:
    """table[t] broadcast against `like` ([n, ...])."""
    v = jnp.take(table, t.astype(jnp.int32), axis=0)
    return v.reshape(v.shape + (1,) * (like.ndim - 1)).astype(like.dtype)


def q_sample(x0: Float[Array, "n ..."], t: Int[Array, "n"], noise: Float[Array, "n ..."],
             acp: Float[Array, "T"]) -> Float[Array, "n ..."]:
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, with acp = alphas_cumprod."""
    acp = jnp.asarray(acp, jnp.float32)
    return _take(jnp.sqrt(acp), t, x0) * x0 + _take(jnp.sqrt(1.0 - acp), t, x0) * noise


# --------------------------------------------------------------------------------------------------------------
# DDIM
# --------------------------------------------------------------------------------------------------------------

def ddim_step(x_t: Float[Array, "n ..."], eps: Float[Array, "n ..."], abar_t: Float[Array, ""],
              abar_prev: Float[Array, ""], eta: float = 0.0,
              noise: Float[Array, "n ..."] | None = None) -> tuple[Float[Array, "n ..."], Float[Array, "n ..."]]:
    """One DDIM update from abar_t to abar_prev (1.0 past the last step) -> (x_prev, predicted x0).

    eta 0 is deterministic; eta > 0 needs `noise` (eta 1 is DDPM's posterior variance). No clipping.
    """
    x0 = (x_t - jnp.sqrt(1.0 - abar_t) * eps) / jnp.sqrt(abar_t)
    sigma = eta * jnp.sqrt((1.0 - abar_prev) / (1.0 - abar_t)) * jnp.sqrt(1.0 - abar_t / abar_prev)
    x_prev = jnp.sqrt(abar_prev) * x0 + jnp.sqrt(jnp.maximum(1.0 - abar_prev - sigma ** 2, 0.0)) * eps
    if noise is not None:
        x_prev = x_prev + sigma * noise
    elif eta != 0.0:
        raise ValueError(f"ddim_step with eta={eta} needs noise")
    return x_prev, x0


def ddim_loop(step_eps_fn: Callable[[Array, Array], Array], x_T: Float[Array, "n ..."], cfg: DiffusionConfig,
              mask: Float[Array, "n ..."] | None = None) -> Float[Array, "n ..."]:
    """DDIM (eta 0) from x_T over `ddim_timesteps(cfg)`, given eps by step index; `mask` re-applied every step.

    step_eps_fn(x_t, i) gets i, the int32 scalar index 0 .. S-1 into `ddim_timesteps(cfg)`, and returns eps like
    x_t: what a model that prepared per-step inputs for the known timesteps indexes them by.
    """
    if cfg.eta != 0.0:
        raise ValueError(f"ddim_sample is deterministic (eta 0); got eta={cfg.eta}")
    acp = alphas_cumprod(cfg)
    ts = ddim_timesteps(cfg)
    abar = jnp.asarray(acp[ts], jnp.float32)
    abar_prev = jnp.asarray(np.append(acp[ts[1:]], 1.0), jnp.float32)  # the step after t = 0 lands on x0
    m = jnp.ones((), x_T.dtype) if mask is None else mask.astype(x_T.dtype)

    def body(i, x):
        eps = step_eps_fn(x, i).astype(x.dtype)
        x, _ = ddim_step(x, eps, abar[i], abar_prev[i])
        return x * m

    return jax.lax.fori_loop(0, len(ts), body, x_T * m, unroll=bool(cfg.sample_unroll))


def ddim_sample(eps_fn: EpsFn, x_T: Float[Array, "n ..."], cfg: DiffusionConfig,
                mask: Float[Array, "n ..."] | None = None) -> Float[Array, "n ..."]:
    """DDIM (eta 0) from x_T over `ddim_timesteps(cfg)`; `mask` (if given) is re-applied after every step.

    eps_fn(x_t, t) gets t as [n] int32 training timesteps (90, 80, ..., 0) and returns eps like x_t.
    """
    ts_j = jnp.asarray(ddim_timesteps(cfg))
    return ddim_loop(lambda x, i: eps_fn(x, jnp.broadcast_to(ts_j[i], x.shape[:1])), x_T, cfg, mask)


# --------------------------------------------------------------------------------------------------------------
# Classifier-free guidance
# --------------------------------------------------------------------------------------------------------------

def guide(e: Float[Array, "2n ..."], scale: float | Float[Array, ""]) -> Float[Array, "n ..."]:
    """CFG from one doubled batch of eps, cond rows then uncond rows -> eps_u + s (eps_c - eps_u).

    Written as eps_c + (s - 1)(eps_c - eps_u), the same value, so s = 1 gives exactly the conditional eps.
    """
    e = e.reshape((2, -1) + e.shape[1:])
    e_c, e_u = e[0], e[1]
    return e_c + (jnp.asarray(scale, e.dtype) - 1.0) * (e_c - e_u)


def guided_eps(eps_fn2: Callable[[Array, Array, Array], Array], x_t: Float[Array, "n ..."], t: Int[Array, "n"],
               scale: float | Float[Array, ""]) -> Float[Array, "n ..."]:
    """CFG: cond and uncond in one doubled batch with the same x_t -> eps_u + s (eps_c - eps_u) (`guide`).

    eps_fn2(x [2n ...], t [2n], uncond [2n] bool) runs the model; rows n: are the unconditional half.
    """
    n = x_t.shape[0]
    x2 = jnp.concatenate([x_t, x_t], axis=0)
    t2 = jnp.concatenate([t, t], axis=0)
    uncond = jnp.concatenate([jnp.zeros((n,), bool), jnp.ones((n,), bool)], axis=0)
    return guide(eps_fn2(x2, t2, uncond), scale)
