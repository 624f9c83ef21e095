"""The DiT blocks' QK-norm + causal attention as one fused kernel on CUDA, for inference; XLA's path elsewhere.

`attention(qkv, w_q, w_k, xla=...)` is a primitive with one lowering per platform:
- CUDA: one Pallas (Triton) kernel, one program per (row, head): the QK-norm of q and k over head_dim, the causal
  softmax in float32 and the product with v, where XLA's path is about five kernels of a few microseconds each
  (the DiT's 10 steps x 12 blocks at batch 1 are launch-bound: bench/RESULTS.md);
- every other platform: the caller's XLA path `xla(qkv, w_q, w_k, eps, qk_norm)`, the function the kernel computes
  (the DiT passes `dit.attention_reference`: its QK norm, then its "reduce" attention).
So a multi-platform `jax.export` holds both, and each platform runs its own. The kernel takes plain arrays; the
model that calls it owns the reference.

Triton kernels take static shapes and power-of-two blocks: a program's block spans the tokens rounded up to a power
of two. With a static row count its loads and stores past the last token are masked (no padded copy of qkv, no
slice of the output); a symbolic row count (an export's 2 x batch) is padded to `max_rows`, the tokens with it, so
such an export's batch is bounded (`export.symbolic_shape(..., constraints=...)`). Padded rows are skipped. Forward only: training uses "einsum" or "reduce".
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jaxtyping import Array, Float

try:  # jax's extension API for a primitive of our own
    from jax.extend.core import Primitive
except ImportError:  # older jax
    from jax.core import Primitive
from jax.interpreters import mlir

try:
    from jax.core import ShapedArray
except ImportError:  # where jax.core no longer names it
    from jax._src.core import ShapedArray

EPS = 1e-6
QK_NORMS = ("vitra", "rms")  # `DiTConfig.qk_norm`


def qk_normalize(x, eps: float, kind: str):
    """x [..., h] normalised over its last axis in float32, before the weight (`DiTConfig.qk_norm`):
    "vitra" x * rsqrt(var + eps), var the unbiased variance over h (timm 0.9.10's `RmsNorm`, VITRA's QK-norm);
    "rms" x * rsqrt(mean(x^2) + eps)."""
    x = x.astype(jnp.float32)
    if kind == "vitra":
        if x.shape[-1] < 2:
            raise ValueError(f"DiT qk_norm 'vitra': the unbiased variance needs head_dim >= 2, got {x.shape[-1]}")
        c = x - jnp.mean(x, axis=-1, keepdims=True)
        var = jnp.sum(c * c, axis=-1, keepdims=True) * (1.0 / (x.shape[-1] - 1))
    elif kind == "rms":
        var = jnp.mean(x * x, axis=-1, keepdims=True)
    else:
        raise ValueError(f"DiT qk_norm {kind!r}: expected one of {QK_NORMS}")
    return x * jax.lax.rsqrt(var + eps)


def padded_tokens(n: int) -> int:
    """The token count a kernel takes for n tokens: a power of two, at least 16 (Triton's dot)."""
    return max(16, 1 << (int(n) - 1).bit_length())


def attend(q, k, v, w_q, w_k, keep, eps: float, qk_norm: str):
    """Inside a kernel: q, k, v [S, h] (qkv's dtype) -> the attention output [S, h] in v's dtype, as the DiT's XLA
    path computes it: the QK-norm (`qk_normalize` of kind qk_norm) of q and k over h in float32, weighted by w_q / w_k
    and back to the input dtype; the logits q.k / sqrt(h) in float32 where keep [S, S] holds, the softmax in
    float32, the probabilities in v's dtype times v."""
    f32, dt = jnp.float32, v.dtype

    def norm(x, w):  # dit.qk_norm
        return (qk_normalize(x, eps, qk_norm) * w.astype(f32)[None, :]).astype(dt)

    q, k = norm(q, w_q), norm(k, w_k)
    logits = jax.lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=f32)
    logits = jnp.where(keep, logits * (v.shape[-1] ** -0.5), jnp.finfo(f32).min)
    e = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    p = (e / jnp.sum(e, axis=-1, keepdims=True)).astype(dt)
    return jnp.dot(p, v, preferred_element_type=f32).astype(dt)


def _kernel(n_ref, qkv_ref, wq_ref, wk_ref, o_ref, *, s: int, eps: float, qk_norm: str, masked: bool):
    """Program (row r, head i): q, k, v [S, h] of the row's block -> o [S, h] (rows past n_ref[0] skipped).

    The block spans S = `padded_tokens(s)` tokens. masked: the arrays hold s tokens, and the loads past token s
    (zeros) and the stores are masked; else they hold S (padded)."""
    r = pl.program_id(0)

    @pl.when(r < n_ref[0])
    def _():
        from jax.experimental.pallas import triton as pltriton

        tokens, h = qkv_ref.shape[1], qkv_ref.shape[-1]
        live = jax.lax.broadcasted_iota(jnp.int32, (1, tokens, 1, 1, h), 1) < s

        def load(j):  # slices of length one, not integer indices: masked loads take those on every backend
            if not masked:
                return qkv_ref[0, :, j, 0, :]
            return pltriton.load(qkv_ref.at[:, :, j:j + 1, :, :], mask=live, other=0).reshape(tokens, h)

        rows = jax.lax.broadcasted_iota(jnp.int32, (tokens, tokens), 0)
        cols = jax.lax.broadcasted_iota(jnp.int32, (tokens, tokens), 1)
        o = attend(load(0), load(1), load(2), wq_ref[...], wk_ref[...], (cols <= rows) & (cols < s), eps, qk_norm)
        if masked:
            pltriton.store(o_ref, o.astype(o_ref.dtype).reshape(1, tokens, 1, h), mask=live.reshape(1, tokens, 1, h))
        else:
            o_ref[0, :, 0, :] = o.astype(o_ref.dtype)


def pallas_attention(qkv: Float[Array, "n s 3 H h"], w_q: Float[Array, "h"], w_k: Float[Array, "h"],
                     eps: float = EPS, max_rows: int | None = None, interpret: bool = False,
                     num_warps: int = 4, qk_norm: str = "vitra") -> Float[Array, "n s d"]:
    """The kernel on qkv -> [n, s, H * h] (interpret: Pallas' interpreter, any platform).

    A symbolic n is padded to max_rows (required then); the kernel skips the rows past n.
    """
    from jax.experimental.pallas import triton as pltriton

    n, s, three, heads, h = qkv.shape
    if three != 3:
        raise ValueError(f"dit_attention: qkv must be [n, s, 3, heads, head_dim], got {qkv.shape}")
    if h & (h - 1):
        raise ValueError(f"dit_attention: head_dim {h} must be a power of two for the kernel")
    if qk_norm not in QK_NORMS:
        raise ValueError(f"dit_attention: qk_norm {qk_norm!r}, expected one of {QK_NORMS}")
    rows = n if isinstance(n, int) else max_rows
    if rows is None:
        raise ValueError("dit_attention: the row count is symbolic (an export); the kernel needs max_rows, the "
                         "most rows (2 x batch) the export serves")
    sp = padded_tokens(s)
    # A static row count (a fixed-batch function): the blocks' loads and stores masked past the last token, so no
    # padded copy of qkv and no slice of the output. A symbolic one: the rows padded anyway, the tokens with them.
    masked = rows == n
    x = qkv if masked else jax.lax.pad(qkv, jnp.zeros((), qkv.dtype),
                                       ((0, rows - n, 0), (0, sp - s, 0)) + ((0, 0, 0),) * 3)
    count = jnp.asarray(n, jnp.int32).reshape(1)
    out = pl.pallas_call(
        functools.partial(_kernel, s=s, eps=eps, qk_norm=qk_norm, masked=masked),
        out_shape=jax.ShapeDtypeStruct((rows, s if masked else sp, heads, h), qkv.dtype),
        grid=(rows, heads),
        in_specs=[pl.BlockSpec((1,), lambda r, i: (0,)),
                  pl.BlockSpec((1, sp, 3, 1, h), lambda r, i: (r, 0, 0, i, 0)),
                  pl.BlockSpec((h,), lambda r, i: (0,)), pl.BlockSpec((h,), lambda r, i: (0,))],
        out_specs=pl.BlockSpec((1, sp, 1, h), lambda r, i: (r, 0, i, 0)),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=1),
        interpret=interpret, name="dit_attention")(count, x, w_q, w_k)
    if not masked:
        out = jax.lax.slice_in_dim(jax.lax.slice_in_dim(out, 0, n, axis=0), 0, s, axis=1)
    return out.reshape(n, s, heads * h)


# ---- the primitive: the kernel on CUDA, the caller's XLA path on every other platform ---------------------------

attention_p = Primitive("dit_attention")


def _abstract(qkv, w_q, w_k, *, eps, max_rows, qk_norm, xla):
    n, s, _, heads, h = qkv.shape
    return ShapedArray((n, s, heads * h), qkv.dtype)


# No differentiation rule: jax.grad through it raises "Differentiation rule for 'dit_attention' not implemented"
# (training uses "einsum" or "reduce", the same function).
attention_p.def_impl(lambda qkv, w_q, w_k, *, eps, max_rows, qk_norm, xla: xla(qkv, w_q, w_k, eps, qk_norm))
attention_p.def_abstract_eval(_abstract)
mlir.register_lowering(attention_p, mlir.lower_fun(
    lambda qkv, w_q, w_k, *, eps, max_rows, qk_norm, xla: xla(qkv, w_q, w_k, eps, qk_norm), multiple_results=False))
mlir.register_lowering(attention_p, mlir.lower_fun(
    lambda qkv, w_q, w_k, *, eps, max_rows, qk_norm, xla: pallas_attention(qkv, w_q, w_k, eps, max_rows,
                                                                            qk_norm=qk_norm),
    multiple_results=False), platform="cuda")


def attention(qkv: Float[Array, "n s 3 H h"], w_q: Float[Array, "h"], w_k: Float[Array, "h"], eps: float = EPS,
              max_rows: int | None = None, qk_norm: str = "vitra", *, xla) -> Float[Array, "n s d"]:
    """QK-norm (`DiTConfig.qk_norm`) + causal attention of qkv ([n, s, 3, heads, head_dim], the timm layout) ->
    [n, s, heads * head_dim]: the fused kernel on CUDA (a symbolic n padded to max_rows), `xla(qkv, w_q, w_k, eps,
    qk_norm)` elsewhere."""
    if qk_norm not in QK_NORMS:
        raise ValueError(f"dit_attention: qk_norm {qk_norm!r}, expected one of {QK_NORMS}")
    return attention_p.bind(qkv, w_q, w_k, eps=float(eps), max_rows=None if max_rows is None else int(max_rows),
                            qk_norm=str(qk_norm), xla=xla)
