"""Fused (flash) attention with Gemma2's logit soft-cap: forward and backward kernels in Pallas (Triton, GPU).

cuDNN's fused attention cannot apply the soft-cap `c * tanh(s / c)` that Gemma2 puts on every attention logit, and
the einsum path writes the [b, heads, t, s] logits and probabilities to memory and reads them back several times
in the backward pass. These kernels keep each tile of logits on chip: the forward pass streams over key blocks
with an online softmax and saves only the output and the row log-sum-exp; the backward pass recomputes the
probabilities tile by tile (one kernel for dk and dv, one for dq), the soft-cap's derivative included.

Masking: a key-validity vector `kv_valid` [b, s], i.e. full bidirectional attention over the valid tokens, the
prefix-LM mask of PaliGemma's prefix (every query row must see at least one valid key). Grouped kv heads (GQA).
Sequences are padded to the block sizes inside; padded query rows are computed and dropped.

`interpret=True` runs the same kernels through Pallas' interpreter on any backend (the CPU tests use it); the
kernels' Triton calls have no jax.export compatibility guarantee, so the exported policy uses the einsum path.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.sharding import PartitionSpec as P

# Off a GPU, `paligemma`'s attn_impl="pallas" takes the einsum path (the same function); True runs these kernels
# in Pallas' interpreter there instead (the tests do, to check the kernels without a GPU).
INTERPRET_OFF_GPU = False

_MASKED = -1e30  # logit of a masked key: finite, so a row's running max never makes inf - inf

# (mesh, batch axes) while `batch_sharded` is active: `attention` then runs per batch shard.
_BATCH_MESH: contextvars.ContextVar = contextvars.ContextVar("flash_attention_batch_mesh", default=None)


@contextlib.contextmanager
def batch_sharded(mesh, axes):
    """While tracing inside this context, `attention` runs its kernels on each device's shard of the batch
    (`jax.shard_map` over `axes` of `mesh` on the batch dimension). XLA does not partition a `pallas_call`: under a
    sharded jit it would gather the whole batch's q, k and v to every device and attend over all of it there."""
    token = _BATCH_MESH.set((mesh, tuple(axes)))
    try:
        yield
    finally:
        _BATCH_MESH.reset(token)


@dataclasses.dataclass(frozen=True)
class Blocks:
    """Tile sizes (powers of two) and launch parameters of the three kernels."""
    q: int = 64          # forward: query rows per program
    k: int = 64          # forward: keys per inner step
    q_bwd: int = 32      # backward: query rows per step (dk/dv kernel) and per program (dq kernel)
    k_bwd: int = 32      # backward: keys per program (dk/dv kernel) and per step (dq kernel)
    warps: int = 4
    stages: int = 2
    # Grouped kv heads (GQA): 0 every kernel per query head; 1 the dk/dv kernel per kv head, looping over its
    # group's query heads; 2 the group's query heads packed as rows of one kv head (q [b, t*g, kv, h], transposed
    # outside the kernels), so every kernel runs per kv head, each program on g times the query rows.
    gqa: int = 0
    # The two backward kernels' num_warps / num_stages (0: `warps` / `stages`): the forward and the backward
    # kernels hold different accumulators ([q, h] against dk and dv [k_bwd, h]), so each may want its own.
    warps_bwd: int = 0
    stages_bwd: int = 0

    def __post_init__(self):
        for f in dataclasses.fields(self)[:4]:
            n = getattr(self, f.name)
            if n < 16 or n & (n - 1):
                raise ValueError(f"flash attention block {f.name}={n}: must be a power of two >= 16")
        if self.gqa not in (0, 1, 2):
            raise ValueError(f"flash attention gqa={self.gqa}: must be 0, 1 or 2")
        for name in ("warps", "stages", "warps_bwd", "stages_bwd"):
            n = getattr(self, name)
            if n < (0 if name.endswith("_bwd") else 1) or (name.startswith("warps") and n & (n - 1)):
                raise ValueError(f"flash attention {name}={n}: warps a power of two, stages >= 1 "
                                 f"(0 in a *_bwd field: the forward's)")

    def backward(self) -> "Blocks":
        """The tiles with the backward kernels' warps and stages as `warps` / `stages`."""
        return dataclasses.replace(self, warps=self.warps_bwd or self.warps, stages=self.stages_bwd or self.stages,
                                   warps_bwd=0, stages_bwd=0)

    def spec(self) -> str:
        """"q,k,q_bwd,k_bwd,warps,stages[,gqa[,warps_bwd,stages_bwd]]": the tuple `attn_blocks` and
        bench/attention.py's --blocks take."""
        fields = dataclasses.astuple(self)
        n = 9 if self.warps_bwd or self.stages_bwd else 7 if self.gqa else 6
        return ",".join(str(x) for x in fields[:n])


def _round_up(n: int, m: int) -> int:
    return -(-n // m) * m


def _capped(s, softcap):
    """Soft-capped logits and the cap's derivative factor (1 - tanh^2), or (s, None) without a cap."""
    if softcap is None:
        return s, None
    t = jnp.tanh(s / softcap)
    return t * softcap, 1.0 - t * t


def _compiler_params(blocks: Blocks, interpret: bool):
    if interpret:
        return None
    from jax.experimental.pallas import triton as plgpu
    return plgpu.CompilerParams(num_warps=blocks.warps, num_stages=blocks.stages)


def _dot(a, b, trans_a=False, trans_b=False):
    """a @ b (optionally transposed operands) with float32 accumulation, inside a kernel."""
    if trans_a:
        a = a.T
    if trans_b:
        b = b.T
    return jnp.dot(a, b, preferred_element_type=jnp.float32)


# ---------------------------------------------------------------------------------------------------------------
# Kernels. Refs are one (batch, head) slice: q-like [rows, h], k-like [s_pad, h], vectors [s_pad] or [rows].
# ---------------------------------------------------------------------------------------------------------------

def _logits(q, k, valid, scale, softcap):
    """Scaled, soft-capped, masked logits [rows, keys] of one tile, and the soft-cap's derivative factor."""
    s, dcap = _capped(_dot(q, k, trans_b=True) * scale, softcap)
    return jnp.where(valid[None, :] != 0, s, _MASKED), dcap


def _forward_kernel(q_ref, k_ref, v_ref, valid_ref, o_ref, lse_ref, *, scale, softcap, block_k):
    q = q_ref[...]
    rows = q.shape[0]

    def step(j, carry):
        acc, m, l = carry
        ks = pl.ds(j * block_k, block_k)
        s, _ = _logits(q, k_ref[ks, :], valid_ref[ks], scale, softcap)
        m_new = jnp.maximum(m, s.max(axis=1))
        p = jnp.exp(s - m_new[:, None])
        corr = jnp.exp(m - m_new)
        acc = acc * corr[:, None] + _dot(p.astype(v_ref.dtype), v_ref[ks, :])
        return acc, m_new, l * corr + p.sum(axis=1)

    init = (jnp.zeros((rows, q.shape[1]), jnp.float32), jnp.full((rows,), _MASKED, jnp.float32),
            jnp.zeros((rows,), jnp.float32))
    acc, m, l = jax.lax.fori_loop(0, k_ref.shape[0] // block_k, step, init)
    o_ref[...] = (acc / l[:, None]).astype(o_ref.dtype)
    lse_ref[...] = m + jnp.log(l)


def _recompute(q, k, valid, lse, scale, softcap):
    """Probabilities [rows, keys] of one tile from the saved log-sum-exp, and the soft-cap factor."""
    s, dcap = _logits(q, k, valid, scale, softcap)
    return jnp.exp(s - lse[:, None]), dcap


def _logit_grad(p, dp, delta, dcap, scale):
    """d loss / d (q.k) of one tile: softmax backward, then the soft-cap's and the scale's derivatives."""
    ds = p * (dp - delta[:, None])
    if dcap is not None:
        ds = ds * dcap
    return ds * scale


def _dkv_accumulate(dk, dv, q, do, lse, delta, k, v, valid, scale, softcap):
    """dk, dv of a key tile plus one query tile's contribution (q, do [rows, h]; lse, delta [rows])."""
    p, dcap = _recompute(q, k, valid, lse, scale, softcap)
    dv = dv + _dot(p.astype(do.dtype), do, trans_a=True)
    ds = _logit_grad(p, _dot(do, v, trans_b=True), delta, dcap, scale)
    return dk + _dot(ds.astype(q.dtype), q, trans_a=True), dv


def _dkv_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *,
                scale, softcap, block_q):
    k, v = k_ref[...], v_ref[...]
    valid = valid_ref[...]

    def step(i, carry):
        qs = pl.ds(i * block_q, block_q)
        return _dkv_accumulate(*carry, q_ref[qs, :], do_ref[qs, :], lse_ref[qs], delta_ref[qs], k, v, valid,
                               scale, softcap)

    zeros = jnp.zeros(k.shape, jnp.float32)
    dk, dv = jax.lax.fori_loop(0, q_ref.shape[0] // block_q, step, (zeros, zeros))
    dk_ref[...] = dk.astype(dk_ref.dtype)
    dv_ref[...] = dv.astype(dv_ref.dtype)


def _dkv_group_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *,
                      scale, softcap, block_q, group):
    """dk, dv of one kv head's key tile, summed over its `group` query heads in the accumulators: q-like refs are
    [t, group, h], vectors [group, t]; the outputs are the kv head's, in k's dtype (no per-query-head buffer)."""
    k, v = k_ref[...], v_ref[...]
    valid = valid_ref[...]
    dk = dv = jnp.zeros(k.shape, jnp.float32)
    for gi in range(group):
        def step(i, carry, gi=gi):
            qs = pl.ds(i * block_q, block_q)
            return _dkv_accumulate(*carry, q_ref[qs, gi, :], do_ref[qs, gi, :], lse_ref[gi, qs], delta_ref[gi, qs],
                                   k, v, valid, scale, softcap)

        dk, dv = jax.lax.fori_loop(0, q_ref.shape[0] // block_q, step, (dk, dv))
    dk_ref[...] = dk.astype(dk_ref.dtype)
    dv_ref[...] = dv.astype(dv_ref.dtype)


def _dq_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dq_ref, *, scale, softcap, block_k):
    q, do = q_ref[...], do_ref[...]
    lse, delta = lse_ref[...], delta_ref[...]

    def step(j, dq):
        ks = pl.ds(j * block_k, block_k)
        k = k_ref[ks, :]
        p, dcap = _recompute(q, k, valid_ref[ks], lse, scale, softcap)
        dp = _dot(do, v_ref[ks, :], trans_b=True)
        ds = _logit_grad(p, dp, delta, dcap, scale)
        return dq + _dot(ds.astype(k.dtype), k)

    dq = jax.lax.fori_loop(0, k_ref.shape[0] // block_k, step, jnp.zeros(q.shape, jnp.float32))
    dq_ref[...] = dq.astype(dq_ref.dtype)


# ---------------------------------------------------------------------------------------------------------------
# pallas_call wrappers on the padded inputs: q [b, t, n, h], k/v [b, s, kv, h], valid [b, s] int32
# ---------------------------------------------------------------------------------------------------------------

def _specs(t, s, n, kv, h, rows):
    """BlockSpecs for a grid (row block, batch, head): q-like tiles, whole k/v of the head's kv head, vectors."""
    g = n // kv
    q_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ni: (bi, i, ni, 0))
    q_all = pl.BlockSpec((None, t, None, h), lambda i, bi, ni: (bi, 0, ni, 0))
    kv_all = pl.BlockSpec((None, s, None, h), lambda i, bi, ni: (bi, 0, ni // g, 0))
    kv_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ni: (bi, i, ni // g, 0))
    valid_all = pl.BlockSpec((None, s), lambda i, bi, ni: (bi, 0))
    valid_tile = pl.BlockSpec((None, rows), lambda i, bi, ni: (bi, i))
    vec_tile = pl.BlockSpec((None, None, rows), lambda i, bi, ni: (bi, ni, i))
    vec_all = pl.BlockSpec((None, None, t), lambda i, bi, ni: (bi, ni, 0))
    return dict(q_tile=q_tile, q_all=q_all, kv_all=kv_all, kv_tile=kv_tile, valid_all=valid_all,
                valid_tile=valid_tile, vec_tile=vec_tile, vec_all=vec_all)


def _forward(q, k, v, valid, scale, softcap, blocks: Blocks, interpret: bool):
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    sp = _specs(t, s, n, kv, h, blocks.q)
    kernel = functools.partial(_forward_kernel, scale=scale, softcap=softcap, block_k=blocks.k)
    return pl.pallas_call(
        kernel, grid=(t // blocks.q, b, n),
        in_specs=[sp["q_tile"], sp["kv_all"], sp["kv_all"], sp["valid_all"]],
        out_specs=[sp["q_tile"], sp["vec_tile"]],
        out_shape=[jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct((b, n, t), jnp.float32)],
        compiler_params=_compiler_params(blocks, interpret), interpret=interpret, name="flash_attention_fwd",
    )(q, k, v, valid)


def _dkv_per_head(q, k, v, valid, lse, do, delta, scale, softcap, blocks: Blocks, params, interpret: bool):
    """dk, dv with one program per (key tile, batch, query head): float32 [b, s, n, h] per query head, then summed
    over each kv head's group outside the kernel."""
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    sp = _specs(t, s, n, kv, h, blocks.k_bwd)
    dk, dv = pl.pallas_call(
        functools.partial(_dkv_kernel, scale=scale, softcap=softcap, block_q=blocks.q_bwd),
        grid=(s // blocks.k_bwd, b, n),
        in_specs=[sp["q_all"], sp["kv_tile"], sp["kv_tile"], sp["valid_tile"], sp["q_all"], sp["vec_all"],
                  sp["vec_all"]],
        out_specs=[sp["q_tile"], sp["q_tile"]],
        out_shape=[jax.ShapeDtypeStruct((b, s, n, h), jnp.float32)] * 2,
        compiler_params=params, interpret=interpret, name="flash_attention_dkv",
    )(q, k, v, valid, do, lse, delta)
    g = n // kv
    dk = dk.reshape(b, s, kv, g, h).sum(axis=3).astype(k.dtype)
    dv = dv.reshape(b, s, kv, g, h).sum(axis=3).astype(v.dtype)
    return dk, dv


def _dkv_grouped(q, k, v, valid, lse, do, delta, scale, softcap, blocks: Blocks, params, interpret: bool):
    """dk, dv with one program per (key tile, batch, kv head), its group's query heads summed in the kernel."""
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    g, rows = n // kv, blocks.k_bwd
    q_group = pl.BlockSpec((None, t, g, h), lambda i, bi, ki: (bi, 0, ki, 0))
    kv_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ki: (bi, i, ki, 0))
    vec_group = pl.BlockSpec((None, g, t), lambda i, bi, ki: (bi, ki, 0))
    valid_tile = pl.BlockSpec((None, rows), lambda i, bi, ki: (bi, i))
    return pl.pallas_call(
        functools.partial(_dkv_group_kernel, scale=scale, softcap=softcap, block_q=blocks.q_bwd, group=g),
        grid=(s // rows, b, kv),
        in_specs=[q_group, kv_tile, kv_tile, valid_tile, q_group, vec_group, vec_group],
        out_specs=[kv_tile, kv_tile],
        out_shape=[jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
        compiler_params=params, interpret=interpret, name="flash_attention_dkv_grouped",
    )(q, k, v, valid, do, lse, delta)


def _backward(q, k, v, valid, out, lse, do, scale, softcap, blocks: Blocks, interpret: bool):
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    delta = jnp.einsum("btnh,btnh->bnt", out.astype(jnp.float32), do.astype(jnp.float32))
    params = _compiler_params(blocks.backward(), interpret)
    dkv = _dkv_grouped if blocks.gqa == 1 and n > kv else _dkv_per_head
    dk, dv = dkv(q, k, v, valid, lse, do, delta, scale, softcap, blocks, params, interpret)
    sp = _specs(t, s, n, kv, h, blocks.q_bwd)
    dq = pl.pallas_call(
        functools.partial(_dq_kernel, scale=scale, softcap=softcap, block_k=blocks.k_bwd),
        grid=(t // blocks.q_bwd, b, n),
        in_specs=[sp["q_tile"], sp["kv_all"], sp["kv_all"], sp["valid_all"], sp["q_tile"], sp["vec_tile"],
                  sp["vec_tile"]],
        out_specs=sp["q_tile"],
        out_shape=jax.ShapeDtypeStruct(q.shape, q.dtype),
        compiler_params=params, interpret=interpret, name="flash_attention_dq",
    )(q, k, v, valid, do, lse, delta)
    return dq, dk, dv


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6, 7))
def _flash(q, k, v, valid, scale, softcap, blocks, interpret):
    return _forward(q, k, v, valid, scale, softcap, blocks, interpret)[0]


def _flash_fwd(q, k, v, valid, scale, softcap, blocks, interpret):
    out, lse = _forward(q, k, v, valid, scale, softcap, blocks, interpret)
    return out, (q, k, v, valid, out, lse)


def _flash_bwd(scale, softcap, blocks, interpret, res, do):
    q, k, v, valid, out, lse = res
    dq, dk, dv = _backward(q, k, v, valid, out, lse, do, scale, softcap, blocks, interpret)
    return dq, dk, dv, None


_flash.defvjp(_flash_fwd, _flash_bwd)


def saves_forward(prim, *_, **params) -> bool:
    """A remat policy (`jax.checkpoint`): keep the forward kernel's outputs (the attention output and its row
    log-sum-exp, the backward's residuals), so the backward pass does not run the forward kernel again."""
    name = params.get("name", params.get("name_and_src_info", ""))
    return prim.name == "pallas_call" and str(name).startswith("flash_attention_fwd")


def attention(q, k, v, kv_valid, *, scale: float, softcap: float | None, blocks: Blocks | None = None,
              interpret: bool = False):
    """Soft-capped attention over the valid keys: q [b t n h], k/v [b s kv h], kv_valid [b s] bool -> [b t n h].

    softmax_j(c * tanh(scale * q.k_j / c)) over the keys j with kv_valid, then the weighted sum of v; the same
    arithmetic as `paligemma._dot_attention`'s einsum path (float32 logits and softmax, probabilities cast to v's
    dtype before the second product). Differentiable in q, k, v (custom VJP with its own backward kernels).
    """
    blocks = blocks or Blocks()
    ctx = _BATCH_MESH.get()
    if ctx is not None:
        mesh, axes = ctx
        axes = tuple(a for a in axes if a in mesh.shape and mesh.shape[a] > 1)
        shards = math.prod(mesh.shape[a] for a in axes)
        if axes and q.shape[0] % shards == 0:  # else XLA's (gathered) placement: the same numbers
            local = functools.partial(_attention, scale=scale, softcap=softcap, blocks=blocks, interpret=interpret)
            spec = P(axes)
            return jax.shard_map(local, mesh=mesh, in_specs=(spec,) * 4, out_specs=spec, check_vma=False)(
                q, k, v, kv_valid)
    return _attention(q, k, v, kv_valid, scale=scale, softcap=softcap, blocks=blocks, interpret=interpret)


def _attention(q, k, v, kv_valid, *, scale: float, softcap: float | None, blocks: Blocks, interpret: bool):
    """`attention` on the arrays as given (one device's, inside `batch_sharded`)."""
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    if k.shape != v.shape or k.shape[0] != b or k.shape[3] != h or n % kv:
        raise ValueError(f"flash attention: q {q.shape}, k {k.shape}, v {v.shape}: expected q [b t n h] and "
                         f"k, v [b s kv h] with n a multiple of kv")
    if kv_valid.shape != (b, s):
        raise ValueError(f"flash attention: kv_valid {kv_valid.shape}, expected {(b, s)}")
    if h & (h - 1) or h < 16:
        raise ValueError(f"flash attention: head dim {h} must be a power of two >= 16")
    g = n // kv
    if blocks.gqa == 2 and g > 1:  # row t*g + i is query head i of each group at position t (mask: keys only)
        pack = lambda x: x.reshape(b, t, kv, g, h).transpose(0, 1, 3, 2, 4).reshape(b, t * g, kv, h)
        out = _attention(pack(q), k, v, kv_valid, scale=scale, softcap=softcap,
                         blocks=dataclasses.replace(blocks, gqa=0), interpret=interpret)
        return out.reshape(b, t, g, kv, h).transpose(0, 1, 3, 2, 4).reshape(b, t, n, h)
    # Queries: forward programs of q rows, dq programs and dk/dv loop steps of q_bwd rows; keys: forward loop steps
    # of k, dk/dv programs and dq loop steps of k_bwd.
    tp = _round_up(t, math.lcm(blocks.q, blocks.q_bwd))
    spad = _round_up(s, math.lcm(blocks.k, blocks.k_bwd))
    pad_t = [(0, 0), (0, tp - t), (0, 0), (0, 0)]
    pad_s = [(0, 0), (0, spad - s), (0, 0), (0, 0)]
    valid = jnp.pad(kv_valid.astype(jnp.int32), [(0, 0), (0, spad - s)])
    out = _flash(jnp.pad(q, pad_t), jnp.pad(k, pad_s), jnp.pad(v, pad_s), valid, float(scale),
                 None if softcap is None else float(softcap), blocks, interpret)
    return out[:, :t]
