"""The DiT's fused QK-norm + attention kernel (`dit_attention`): the kernel (Pallas' interpreter) computes XLA's
path, padded symbolic rows included; the primitive lowers to the Triton kernel for CUDA and to XLA's path for the
CPU in one multi-platform export; it has no gradient."""
from __future__ import annotations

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


@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 1e-2)])
def test_kernel_computes_the_xla_path(dtype, tol):
    qkv, wq, wk = _inputs(dtype=dtype)
    want = np.asarray(attention_reference(qkv, wq, wk), np.float32)
    got = np.asarray(jax.jit(lambda *a: da.pallas_attention(*a, interpret=True))(qkv, wq, wk), np.float32)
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


def test_primitive_lowers_per_platform():
    """One export for cpu and cuda: the Triton kernel in the CUDA branch, XLA's path run on the CPU."""
    (b,) = export.symbolic_shape("b", constraints=("b <= 4",))
    f = jax.jit(lambda x, w1, w2: da.attention(x, w1, w2, max_rows=8, xla=attention_reference))
    spec = (jax.ShapeDtypeStruct((2 * b, 18, 3, 12, 64), jnp.bfloat16), jax.ShapeDtypeStruct((64,), jnp.float32),
            jax.ShapeDtypeStruct((64,), jnp.float32))
    exp = export.export(f, platforms=["cpu", "cuda"], disabled_checks=CHECKS)(*spec)
    assert exp.platforms == ("cpu", "cuda") and "__gpu$xla.gpu.triton" in exp.mlir_module()
    cpu_only = export.export(f, platforms=["cpu"])(*spec)
    assert "triton" not in cpu_only.mlir_module()
    qkv, wq, wk = _inputs(n=4, heads=12, h=64, dtype=jnp.bfloat16)
    want = np.asarray(jax.jit(attention_reference)(qkv, wq, wk), np.float32)
    np.testing.assert_array_equal(np.asarray(exp.call(qkv, wq, wk), np.float32), want)
    with pytest.raises(NotImplementedError, match="dit_attention"):
        jax.grad(lambda x: da.attention(x, wq, wk, xla=attention_reference).astype(jnp.float32).sum())(qkv)
