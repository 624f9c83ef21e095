"""The RMSNorm's fused backward kernel (Pallas, run in its interpreter here) against the norm's exact gradient."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hf_tiny import TINY
from jaxpr_walk import all_eqns

from wh0_jax import paligemma
from wh0_jax.kernels import rms_norm


@pytest.fixture
def interpret(monkeypatch):
    monkeypatch.setattr(rms_norm, "INTERPRET_OFF_GPU", True)


def _reference(x, w, cts, outputs, passthrough, eps=1e-6):
    """The gradients in float64 from the formula, the outputs' gradients summed in float64."""
    x = np.asarray(x, np.float64)
    w = np.asarray(w, np.float64)
    dy = sum(np.asarray(c, np.float64) for c in cts[:outputs])
    inv = 1.0 / np.sqrt(np.mean(x * x, axis=-1, keepdims=True) + eps)
    n, g = x * inv, dy * (1.0 + w)
    dx = inv * (g - n * np.mean(g * n, axis=-1, keepdims=True))
    if passthrough:
        dx = dx + np.asarray(cts[outputs], np.float64)
    return dx, np.sum(dy * n, axis=tuple(range(x.ndim - 1)))


def _loss(impl, cts, outputs, passthrough, blocks=None):
    def f(x, w):
        r = rms_norm.rms_norm(x, w, 1e-6, outputs=outputs, passthrough=passthrough, impl=impl, blocks=blocks)
        r = r if isinstance(r, tuple) else (r,)
        assert len(r) == outputs + passthrough
        return sum(jnp.sum(a.astype(jnp.float32) * c.astype(jnp.float32)) for a, c in zip(r, cts))
    return f


@pytest.mark.parametrize("shape,outputs,passthrough,blocks", [
    ((2, 5, 48), 1, False, rms_norm.Blocks(8, 2, 4)),        # d not a power of two (3 column tiles of 16), ragged
    ((2, 8, 64), 3, True, rms_norm.Blocks(8, 2, 4)),         # q, k, v and the residual stream
    ((3, 7, 512), 2, True, rms_norm.Blocks(16, 4, 8)),       # two 256-wide tiles, rows past the end masked
    ((4, 4, 96), 2, False, rms_norm.Blocks(4, 4, 4)),        # one step a program, no ragged end
])
def test_kernel_gradients_match_the_exact_ones(interpret, shape, outputs, passthrough, blocks):
    """dx and dscale from the kernel equal the float64 formula up to dx's bf16 rounding; the forward is the
    "xla" function's to the bit."""
    ks = jax.random.split(jax.random.key(0), 3)
    x = (jax.random.normal(ks[0], shape) * 2 + 0.5).astype(jnp.bfloat16)
    w = jax.random.normal(ks[1], shape[-1:]) * 0.3
    cts = jax.random.normal(ks[2], (outputs + passthrough,) + shape).astype(jnp.bfloat16)
    got = rms_norm.rms_norm(x, w, 1e-6, outputs=outputs, passthrough=passthrough, impl="pallas", blocks=blocks)
    want = rms_norm.rms_norm(x, w, 1e-6, outputs=outputs, passthrough=passthrough, impl="xla")
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
    jaxpr = jax.make_jaxpr(jax.grad(_loss("pallas", cts, outputs, passthrough, blocks), (0, 1)))(x, w).jaxpr
    assert sum(e.primitive.name == "pallas_call" for e in all_eqns(jaxpr)) == 1
    dx, dw = jax.grad(_loss("pallas", cts, outputs, passthrough, blocks), (0, 1))(x, w)
    assert dx.dtype == jnp.bfloat16 and dw.dtype == jnp.float32
    rdx, rdw = _reference(x, w, cts, outputs, passthrough)
    scale = np.abs(rdx).max()
    np.testing.assert_allclose(np.asarray(dx, np.float64), rdx, atol=scale / 128)  # one bf16 rounding of dx
    np.testing.assert_allclose(np.asarray(dw, np.float64), rdw, rtol=1e-4, atol=1e-4 * np.abs(rdw).max())
    # and "xla" (JAX's derivative, the outputs' gradients summed in bf16) is within the same rounding of both
    xdx, xdw = jax.grad(_loss("xla", cts, outputs, passthrough), (0, 1))(x, w)
    np.testing.assert_allclose(np.asarray(xdx, np.float64), rdx, atol=scale / 64)
    np.testing.assert_allclose(np.asarray(xdw, np.float64), rdw, rtol=2e-2, atol=1e-2 * np.abs(rdw).max())


def test_off_a_gpu_pallas_is_the_xla_function():
    """Without the interpreter flag, impl "pallas" off a GPU is the "xla" function: no kernel, same gradient."""
    x = jax.random.normal(jax.random.key(1), (2, 3, 32))
    w = jnp.linspace(-0.5, 0.5, 32)
    cts = jnp.ones((2, 2, 3, 32))
    f = lambda impl: jax.grad(_loss(impl, cts, 1, True), (0, 1))  # noqa: E731
    jaxpr = jax.make_jaxpr(f("pallas"))(x, w).jaxpr
    assert not any(e.primitive.name == "pallas_call" for e in all_eqns(jaxpr))
    for a, b in zip(f("pallas")(x, w), f("xla")(x, w)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bad_arguments_are_refused():
    x, w = jnp.zeros((2, 8)), jnp.zeros((8,))
    with pytest.raises(ValueError, match="power of two"):
        rms_norm.Blocks(rows=24)
    with pytest.raises(ValueError, match="multiple of sub"):
        rms_norm.Blocks(rows=4, sub=8)
    with pytest.raises(ValueError, match="impl='triton'"):
        rms_norm.rms_norm(x, w, 1e-6, impl="triton")
    with pytest.raises(ValueError, match="outputs=0"):
        rms_norm.rms_norm(x, w, 1e-6, outputs=0)
    with pytest.raises(ValueError, match=r"scale \(4,\)"):
        rms_norm.rms_norm(x, w[:4], 1e-6)
    with pytest.raises(ValueError, match="gradient 1 has shape"):
        rms_norm.backward(x, jnp.ones((2, 1)), w, (x, x[:1]), eps=1e-6, interpret=True)


@pytest.mark.parametrize("packed,impl,per_layer", [(False, "pallas", 4), (True, "pallas", 4),
                                                   (False, "pallas_pre", 2), (False, "pallas_mlp", 1)])
def test_decoder_gradient_is_the_same_under_the_kernel(interpret, packed, impl, per_layer):
    """The tiny decoder (bf16, scanned through layer_scan, the paper configs' remat policy): its loss and every
    parameter's gradient with the norm kernels are "xla"'s up to bf16 rounding; the backward runs one kernel for
    each norm that takes it (all four of a layer's and the final norm under "pallas", with no reduction over the
    width of its own left; the two before the sublayers under "pallas_pre"; the one before the MLP)."""
    cfg = dataclasses.replace(TINY, scan_layers=True, dtype="bfloat16", remat_policy="projections_and_flash",
                              packed_projections=packed)
    params = paligemma.init_params(cfg, jax.random.key(1))
    b, l = 2, 5
    pix = jax.random.uniform(jax.random.key(2), (b, cfg.image_size, cfg.image_size, 3), minval=-1, maxval=1)
    tok = jax.random.randint(jax.random.key(3), (b, l), 0, cfg.vocab_size)
    mask = jnp.ones((b, l), bool)

    def grads(c):
        def loss(llm):
            h = paligemma.PaliGemma(c).apply({"params": {**params, "llm": llm}}, pix, tok, mask, keep_last=2)
            return jnp.sum(jnp.sin(h.astype(jnp.float32)))
        return jax.jit(jax.value_and_grad(loss))(params["llm"]), jax.make_jaxpr(jax.grad(loss))(params["llm"])

    (v0, g0), _ = grads(cfg)
    (v1, g1), jaxpr = grads(dataclasses.replace(cfg, norm_impl=impl))
    assert abs(float(v1) - float(v0)) <= 1e-6 * abs(float(v0))  # the forward is the same
    for (path, a), c in zip(jax.tree_util.tree_leaves_with_path(g0), jax.tree.leaves(g1)):
        a, c = np.asarray(a, np.float32), np.asarray(c, np.float32)
        np.testing.assert_allclose(c, a, atol=0.05 * np.abs(a).max() + 1e-6, err_msg=str(path))
    flat = jax.tree.leaves(jax.tree.map(lambda a, c: float(jnp.vdot(a.ravel(), c.ravel()) /
                                                           (jnp.linalg.norm(a) * jnp.linalg.norm(c) + 1e-30)),
                                        g0, g1))
    assert min(flat) > 0.999, min(flat)
    eqns = list(all_eqns(jaxpr.jaxpr))
    # the scanned body's, the last layer's, the final norm's
    assert sum(e.primitive.name == "pallas_call" for e in eqns) == 2 * per_layer + (impl == "pallas")
    if impl != "pallas":
        return
    # no reduction over the width in the backward: the norms' reductions are the forward's alone
    fwd = jax.make_jaxpr(lambda llm: paligemma.PaliGemma(cfg).apply({"params": {**params, "llm": llm}}, pix, tok,
                                                                      mask, keep_last=2))
    assert _width_sums(eqns, cfg.width) == _width_sums(all_eqns(fwd(params["llm"]).jaxpr), cfg.width) > 0
    assert _width_sums(all_eqns(grads(cfg)[1].jaxpr), cfg.width) > _width_sums(eqns, cfg.width)


def _width_sums(eqns, width):
    return sum(e.primitive.name == "reduce_sum" and e.params["axes"] == (2,) and e.invars[0].aval.ndim == 3
               and e.invars[0].aval.shape[-1] == width for e in eqns)
