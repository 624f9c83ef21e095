"""The diffusion maths against float64 NumPy references: schedule, q_sample, DDIM, guidance, export."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from wh0_jax import diffusion
from wh0_jax.policy_config import DiffusionConfig

CFG = DiffusionConfig()


def _ref_squaredcos(T: int, max_beta: float = 0.999):
    """guided-diffusion's squaredcos_cap_v2 written out in float64: (betas, alphas_cumprod)."""
    t = np.arange(T + 1, dtype=np.float64) / T
    abar = np.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    b = np.minimum(1.0 - abar[1:] / abar[:-1], max_beta)
    return b, np.cumprod(1.0 - b)


@pytest.mark.parametrize("T", [100, 1000, 7])
def test_schedule_matches_float64_reference(T):
    cfg = dataclasses.replace(CFG, num_steps=T, sample_steps=min(10, T))
    ref_b, ref_acp = _ref_squaredcos(T)
    b, acp = diffusion.betas(cfg), diffusion.alphas_cumprod(cfg)
    assert b.shape == acp.shape == (T,) and b.dtype == acp.dtype == np.float64
    np.testing.assert_allclose(b, ref_b, atol=1e-6, rtol=0)
    np.testing.assert_allclose(acp, ref_acp, atol=1e-6, rtol=0)
    assert b[-1] == pytest.approx(0.999)  # cos^2 reaches 0 at t = 1: the cap is what keeps the last step finite
    assert np.all(np.diff(acp) < 0) and 0 < acp[-1] < acp[0] < 1


def test_unknown_schedule_is_an_error():
    with pytest.raises(ValueError, match="cosine_typo"):
        diffusion.betas(dataclasses.replace(CFG, schedule="cosine_typo"))


def test_ddim_timesteps_respaced_from_100():
    np.testing.assert_array_equal(diffusion.ddim_timesteps(CFG), [90, 80, 70, 60, 50, 40, 30, 20, 10, 0])
    ts = diffusion.ddim_timesteps(dataclasses.replace(CFG, sample_steps=4))
    np.testing.assert_array_equal(ts, [75, 50, 25, 0])
    with pytest.raises(ValueError, match="sample_steps"):
        diffusion.ddim_timesteps(dataclasses.replace(CFG, sample_steps=0))


def test_q_sample_matches_reference():
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(5, 16, 8))
    noise = rng.normal(size=x0.shape)
    t = np.array([0, 1, 50, 98, 99])
    acp = diffusion.alphas_cumprod(CFG)
    ref = np.sqrt(acp[t])[:, None, None] * x0 + np.sqrt(1 - acp[t])[:, None, None] * noise
    out = diffusion.q_sample(jnp.asarray(x0, jnp.float32), jnp.asarray(t), jnp.asarray(noise, jnp.float32),
                             jnp.asarray(acp, jnp.float32))
    assert out.shape == x0.shape and out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)


@pytest.mark.parametrize("eta", [0.0, 1.0])
def test_ddim_step_matches_reference(eta):
    rng = np.random.default_rng(1)
    x, eps, z = (rng.normal(size=(3, 4)) for _ in range(3))
    a_t, a_p = 0.3, 0.7
    x0 = (x - np.sqrt(1 - a_t) * eps) / np.sqrt(a_t)
    sigma = eta * np.sqrt((1 - a_p) / (1 - a_t) * (1 - a_t / a_p))
    ref = np.sqrt(a_p) * x0 + np.sqrt(1 - a_p - sigma ** 2) * eps + sigma * z
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    out, x0_hat = diffusion.ddim_step(f(x), f(eps), f(a_t), f(a_p), eta=eta, noise=f(z) if eta else None)
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(x0_hat), x0, atol=1e-5)


def _oracle(x0):
    """The exact epsilon for a known x0: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)."""
    acp = jnp.asarray(diffusion.alphas_cumprod(CFG), jnp.float32)

    def eps_fn(x, t):
        a = acp[t][:, None, None]
        return (x - jnp.sqrt(a) * x0) / jnp.sqrt(1.0 - a)
    return eps_fn


def test_ddim_with_perfect_oracle_recovers_x0():
    k0, k1 = jax.random.split(jax.random.key(0))
    x0 = jax.random.normal(k0, (4, 16, 192))
    x_T = jax.random.normal(k1, x0.shape)
    out = jax.jit(lambda x: diffusion.ddim_sample(_oracle(x0), x, CFG))(x_T)
    rel = float(jnp.linalg.norm(out - x0) / jnp.linalg.norm(x0))
    assert out.shape == x0.shape and out.dtype == jnp.float32
    assert rel < 1e-4, rel


def test_ddim_mask_reapplied_every_step():
    k0, k1 = jax.random.split(jax.random.key(1))
    x0 = jax.random.normal(k0, (2, 16, 192))
    mask = jnp.zeros((2, 16, 192)).at[0, :, 51:102].set(1.0).at[1, :, 0:51].set(1.0)
    seen = []

    def eps_fn(x, t):  # records what the model is shown at every step (inside the loop body)
        seen.append(None)
        jax.debug.callback(lambda v: seen.append(np.asarray(v)), x)
        return _oracle(x0 * mask)(x, t)

    out = diffusion.ddim_sample(eps_fn, jax.random.normal(k1, x0.shape), CFG, mask=mask)
    jax.effects_barrier()
    shown = [s for s in seen if s is not None]
    assert seen[0] is None and len(shown) == CFG.sample_steps  # traced once, run ten times
    for s in shown:
        assert np.all(s[np.asarray(mask) == 0] == 0.0)
    assert np.all(np.asarray(out)[np.asarray(mask) == 0] == 0.0)
    rel = float(jnp.linalg.norm(out - x0 * mask) / jnp.linalg.norm(x0 * mask))
    assert rel < 1e-4, rel


def _toy_model(x2, t2, uncond):
    """A cond/uncond model whose two halves differ: eps = 0.1 x + (uncond ? -1 : +1) * t / 100."""
    sign = jnp.where(uncond, -1.0, 1.0)[:, None, None]
    return 0.1 * x2 + sign * (t2.astype(jnp.float32) / 100.0)[:, None, None]


def test_guidance_one_doubled_batch_and_scales():
    x = jax.random.normal(jax.random.key(2), (3, 16, 4))
    t = jnp.array([90, 50, 0])
    calls = []

    def model(x2, t2, uncond):
        calls.append(x2.shape)
        return _toy_model(x2, t2, uncond)

    e_c = _toy_model(x, t, jnp.zeros(3, bool))
    e_u = _toy_model(x, t, jnp.ones(3, bool))
    for s in (0.0, 1.0, 5.0):
        calls.clear()
        e = diffusion.guided_eps(model, x, t, s)
        assert calls == [(6, 16, 4)]  # cond and uncond in one call
        np.testing.assert_allclose(np.asarray(e), np.asarray(e_u + s * (e_c - e_u)), atol=1e-6)
    # s = 1 is exactly the conditional prediction, not merely close to it.
    assert np.array_equal(np.asarray(diffusion.guided_eps(model, x, t, 1.0)), np.asarray(e_c))


def test_ddim_sample_exports_with_symbolic_batch():
    def sampler(x_T):
        return diffusion.ddim_sample(lambda x, t: diffusion.guided_eps(_toy_model, x, t, 5.0), x_T, CFG)

    (b,) = export.symbolic_shape("b")
    exp = export.export(jax.jit(sampler))(jax.ShapeDtypeStruct((b, 16, 192), jnp.float32))
    for n in (1, 3):
        x_T = jax.random.normal(jax.random.key(n), (n, 16, 192))
        np.testing.assert_allclose(np.asarray(exp.call(x_T)), np.asarray(jax.jit(sampler)(x_T)), rtol=1e-6)


def test_ddim_loop_by_step_index_is_ddim_sample():
    """ddim_loop hands the model the step index i; ddim_sample the timestep ddim_timesteps(cfg)[i]: same DDIM."""
    ts = diffusion.ddim_timesteps(CFG)
    x_T = jax.random.normal(jax.random.key(4), (2, 16, 4))
    by_t = diffusion.ddim_sample(lambda x, t: 0.1 * x + t[:, None, None] / 100.0, x_T, CFG)
    by_i = diffusion.ddim_loop(lambda x, i: 0.1 * x + jnp.asarray(ts)[i] / 100.0, x_T, CFG)
    np.testing.assert_array_equal(np.asarray(by_i), np.asarray(by_t))
    e = jax.random.normal(jax.random.key(5), (6, 16, 4))
    np.testing.assert_array_equal(np.asarray(diffusion.guide(e, 1.0)), np.asarray(e[:3]))
    np.testing.assert_allclose(np.asarray(diffusion.guide(e, 5.0)), np.asarray(e[3:] + 5.0 * (e[:3] - e[3:])),
                               rtol=1e-5, atol=1e-5)
