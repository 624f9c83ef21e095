"""The DiT's fused QK-norm + attention kernel (`dit_attention`): the kernel (Pallas' interpreter) computes XLA's
path, padded symbolic rows included; the primitive lowers to the Triton kernel for CUDA and to XLA's path for the
CPU in one multi-platform export; it has no gradient."""
from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from wh0_jax.dit import attention_reference
from wh0_jax.kernels import dit_attention as da

CHECKS = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]


def _inputs(n=3, s=18, heads=4, h=32, dtype=jnp.float32, seed=0):
    rng = np.random.default_rng(seed)
    qkv = jnp.asarray(rng.normal(size=(n, s, 3, heads, h)) * 2, dtype)
    return qkv, jnp.asarray(rng.uniform(0.5, 1.5, h), jnp.float32), jnp.asarray(rng.uniform(0.5, 1.5, h), jnp.float32)


def _np_reference(qkv, wq, wk, qk_norm, eps=1e-6):
    """float64 NumPy: the QK-norm (timm 0.9.10's RmsNorm with the unbiased variance, or a true RMS) of q and k,
    then causal softmax attention -> [n, s, H * h]."""
    x = np.asarray(qkv, np.float64)
    q, k, v = x[:, :, 0], x[:, :, 1], x[:, :, 2]                     # [n s H h]

    def norm(a, w):
        var = a.var(-1, ddof=1, keepdims=True) if qk_norm == "vitra" else (a * a).mean(-1, keepdims=True)
        return a / np.sqrt(var + eps) * np.asarray(w, np.float64)

    q, k = norm(q, wq), norm(k, wk)
    logits = np.einsum("bqnh,bknh->bnqk", q, k) / np.sqrt(q.shape[-1])
    s = q.shape[1]
    logits = np.where(np.tril(np.ones((s, s), bool)), logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    return np.einsum("bnqk,bknh->bqnh", p, v).reshape(x.shape[0], s, -1)


@pytest.mark.parametrize("qk_norm", ["vitra", "rms"])
@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 1e-2)])
def test_kernel_computes_the_xla_path(dtype, tol, qk_norm):
    """For either QK-norm the kernel computes XLA's path, and XLA's path (float32) the float64 formula."""
    qkv, wq, wk = _inputs(dtype=dtype)
    want = np.asarray(attention_reference(qkv, wq, wk, kind=qk_norm), np.float32)
    if dtype == jnp.float32:
        exact = _np_reference(qkv, wq, wk, qk_norm)
        np.testing.assert_allclose(want, exact, rtol=1e-5, atol=1e-5 * np.abs(exact).max())
        other = _np_reference(qkv, wq, wk, "rms" if qk_norm == "vitra" else "vitra")
        assert np.abs(other - exact).max() > 1e-3 * np.abs(exact).max()  # the two norms are told apart
    got = np.asarray(jax.jit(lambda *a: da.pallas_attention(*a, interpret=True, qk_norm=qk_norm))(qkv, wq, wk),
                     np.float32)
    assert got.shape == (3, 18, 128)
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    # causal: the first token attends to itself alone, so its output is its own v
    np.testing.assert_allclose(got[:, 0], np.asarray(qkv[:, 0, 2], np.float32).reshape(3, -1), rtol=tol, atol=tol)


def test_symbolic_rows_are_padded_and_skipped():
    """A symbolic row count (an export's 2 x batch) runs as max_rows padded rows, the padding skipped and cut off;
    each call size gives what the kernel gives that many rows."""
    (b,) = export.symbolic_shape("b", constraints=("b <= 3",))
    qkv, wq, wk = _inputs(n=6)
    f = jax.jit(lambda x: da.pallas_attention(x, wq, wk, max_rows=6, interpret=True))
    exp = export.export(f, platforms=["cpu"])(jax.ShapeDtypeStruct((2 * b, 18, 3, 4, 32), jnp.float32))
    for n in (2, 4, 6):
        want = np.asarray(attention_reference(qkv[:n], wq, wk))
        np.testing.assert_allclose(np.asarray(exp.call(qkv[:n])), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    with pytest.raises(ValueError, match="max_rows"):
        export.export(jax.jit(lambda x: da.pallas_attention(x, wq, wk, interpret=True)), platforms=["cpu"])(
            jax.ShapeDtypeStruct((2 * b, 18, 3, 4, 32), jnp.float32))
    with pytest.raises(ValueError, match="power of two"):
        da.pallas_attention(jnp.zeros((1, 18, 3, 2, 24)), jnp.ones(24), jnp.ones(24), interpret=True)
    with pytest.raises(ValueError, match="qk_norm 'l2'"):
        da.attention(qkv, wq, wk, qk_norm="l2", xla=attention_reference)


@pytest.mark.parametrize("qk_norm", ["vitra", "rms"])
def test_primitive_lowers_per_platform(qk_norm):
    """One export for cpu and cuda: the Triton kernel in the CUDA branch, XLA's path (of the QK-norm asked for)
    run on the CPU."""
    (b,) = export.symbolic_shape("b", constraints=("b <= 4",))
    f = jax.jit(lambda x, w1, w2: da.attention(x, w1, w2, max_rows=8, qk_norm=qk_norm, xla=attention_reference))
    spec = (jax.ShapeDtypeStruct((2 * b, 18, 3, 12, 64), jnp.bfloat16), jax.ShapeDtypeStruct((64,), jnp.float32),
            jax.ShapeDtypeStruct((64,), jnp.float32))
    exp = export.export(f, platforms=["cpu", "cuda"], disabled_checks=CHECKS)(*spec)
    assert exp.platforms == ("cpu", "cuda") and "__gpu$xla.gpu.triton" in exp.mlir_module()
    cpu_only = export.export(f, platforms=["cpu"])(*spec)
    assert "triton" not in cpu_only.mlir_module()
    # A symbolic row count pads qkv (rows and tokens) for the kernel and slices its output; a static one neither:
    # the kernel masks its loads and stores past the 18th token.
    def ops(*sp):  # the StableHLO ops of the function lowered for CUDA at these shapes
        text = export.export(f, platforms=["cuda"], disabled_checks=CHECKS)(*sp).mlir_module()
        return set(re.findall(r"stablehlo\.(\w+)", text)) | ({"triton"} if "xla.gpu.triton" in text else set())

    sym, fixed = ops(*spec), ops(jax.ShapeDtypeStruct((4, 18, 3, 12, 64), jnp.bfloat16), *spec[1:])
    padding = lambda names: {op for op in names if "pad" in op or "slice" in op}  # noqa: E731 - (dynamic_)pad, slice
    assert "triton" in sym and any("pad" in op for op in sym) and any("slice" in op for op in sym), sym
    assert "triton" in fixed and not padding(fixed), fixed
    qkv, wq, wk = _inputs(n=4, heads=12, h=64, dtype=jnp.bfloat16)
    want = np.asarray(jax.jit(lambda *a: attention_reference(*a, kind=qk_norm))(qkv, wq, wk), np.float32)
    np.testing.assert_array_equal(np.asarray(exp.call(qkv, wq, wk), np.float32), want)
    with pytest.raises(NotImplementedError, match="dit_attention"):
        jax.grad(lambda x: da.attention(x, wq, wk, xla=attention_reference).astype(jnp.float32).sum())(qkv)
