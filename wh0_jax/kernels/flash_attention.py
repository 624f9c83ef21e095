"""Fused (flash) attention with Gemma2's logit soft-cap: forward and backward kernels in Pallas (Triton, GPU).

cuDNN's fused attention cannot apply the soft-cap `c * tanh(s / c)` that Gemma2 puts on every attention logit, and
the einsum path writes the [b, heads, t, s] logits and probabilities to memory and reads them back several times
in the backward pass. These kernels keep each tile of logits on chip: the forward pass streams over key blocks
with an online softmax and saves only the output and the row log-sum-exp. The backward (`Blocks.bwd`) recomputes
the probabilities tile by tile, the soft-cap's derivative included: either in two kernels (dk and dv; dq), or
once, in the dq kernel, which then writes each tile's probabilities and logit gradients in bf16 (the values the
dk and dv products take) for dk and dv as two matmuls (XLA's GEMMs, or a third kernel).

Masking: a key-validity vector `kv_valid` [b, s], i.e. full bidirectional attention over the valid tokens, the
prefix-LM mask of PaliGemma's prefix (every query row must see at least one valid key). Grouped kv heads (GQA).
Sequences are padded to the block sizes outside the kernels, or (`Blocks.ragged`) not at all: the kernels mask
their loads and stores past the end of the sequence.

`interpret=True` runs the same kernels through Pallas' interpreter on any backend (the CPU tests use it). The
kernels' Triton calls have no jax.export compatibility guarantee and take no symbolic batch, so the exported policy's
portable and symbolic functions use the einsum path; only its fixed-batch fused CUDA functions run these kernels
(`infer.export.static_fused_config`), under the jax that exported them.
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


def batch_mesh():
    """The (mesh, axes) of the enclosing `batch_sharded` context, or None outside one."""
    return _BATCH_MESH.get()


def batch_shards(batch: int):
    """(mesh, axes) to run a kernel per batch shard over, inside `batch_sharded`: the context's axes of more than
    one device, when they divide `batch`; None outside the context or where they do not (XLA's placement then)."""
    ctx = batch_mesh()
    if ctx is None:
        return None
    mesh, axes = ctx
    axes = tuple(a for a in axes if a in mesh.shape and mesh.shape[a] > 1)
    if not axes or batch % math.prod(mesh.shape[a] for a in axes):
        return None
    return mesh, axes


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
    # The backward: 0 two kernels, one for dk and dv and one for dq, each recomputing the probabilities and dp
    # tile by tile; 1 the dq kernel alone, which also writes each tile's probabilities and logit gradients (bf16,
    # [b, heads, t, s]), and dk, dv as two matmuls over them (XLA's GEMMs): the logits and dp computed once; 2 a
    # kernel that only writes those tiles (two products a tile, no [rows, h] accumulator), dq, dk, dv as matmuls;
    # 3 as 1, with dk, dv from the tiles in a kernel of their own (per key tile and kv head, two products a query
    # step, reading q and do in place: no transposes around GEMMs). The tiles of 1-3 are two [b, heads, t, s] bf16
    # arrays held through one layer's backward (86 MB each at the 3B model's 290 tokens, batch 64): quadratic in
    # the sequence, so for long sequences (a 448 or 896 px tower) the recomputing pair (0) needs less memory.
    bwd: int = 0
    # 0: q, k, v padded to the tiles before the kernels (and the results sliced back); 1: no padding, the kernels
    # mask their loads and stores past the sequence end (no pad or slice copies around them).
    ragged: int = 0

    def __post_init__(self):
        for f in dataclasses.fields(self)[:4]:
            n = getattr(self, f.name)
            if n < 16 or n & (n - 1):
                raise ValueError(f"flash attention block {f.name}={n}: must be a power of two >= 16")
        if self.gqa not in (0, 1, 2):
            raise ValueError(f"flash attention gqa={self.gqa}: must be 0, 1 or 2")
        if self.bwd not in (0, 1, 2, 3):
            raise ValueError(f"flash attention bwd={self.bwd}: must be 0, 1, 2 or 3")
        if self.ragged not in (0, 1):
            raise ValueError(f"flash attention ragged={self.ragged}: must be 0 or 1")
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
        """"q,k,q_bwd,k_bwd,warps,stages[,gqa[,warps_bwd,stages_bwd[,bwd,ragged]]]": the tuple `attn_blocks` and
        bench/attention.py's --blocks take."""
        fields = dataclasses.astuple(self)
        n = (11 if self.bwd or self.ragged else 9 if self.warps_bwd or self.stages_bwd else 7 if self.gqa else 6)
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
# Kernels. Refs are one (batch, head) slice: q-like [rows, h], k-like [s_blk, h], vectors [s_blk] or [rows], where
# s_blk (t_blk) is the key (query) length rounded up to the tiles. `t_len` / `s_len` are the arrays' true lengths:
# a tile that runs past them is loaded masked (zeros) and stored masked; with lengths that are tile multiples (the
# padded inputs) no mask is built.
# ---------------------------------------------------------------------------------------------------------------

def _in_bounds(start, size: int, length: int):
    """[size] bool: which of the rows start .. start + size - 1 lie before `length`; None when every tile of
    `size` rows lies inside (length a multiple of size)."""
    if length % size == 0:
        return None
    return start + jnp.arange(size) < length


def _tile_mask(ndim: int, ok_rows, ok_cols):
    """The mask of an ndim-axis tile from its row mask (over the first axis) and, for a matrix, its column mask;
    None where both are None."""
    if ndim == 1:
        return ok_rows
    mask = None if ok_rows is None else ok_rows.reshape((ok_rows.shape[0],) + (1,) * (ndim - 1))
    if ok_cols is not None:
        mask = ok_cols[None, :] if mask is None else mask & ok_cols[None, :]
    return mask


def _masked_view(ref, idx):
    """ref.at[idx] for a masked load or store, whose view takes array indices (a Python int becomes int32)."""
    if idx is None:
        return ref
    idx = idx if isinstance(idx, tuple) else (idx,)
    return ref.at[tuple(jnp.int32(i) if isinstance(i, int) else i for i in idx)]


def _load(ref, idx, ok, other=0, ok_cols=None):
    """ref[idx], the rows where `ok` (a [rows] mask over the view's first axis, or None) is False, and for a matrix
    the columns where `ok_cols` is False, read as `other`."""
    if ok is None and ok_cols is None:
        return (ref if idx is None else ref.at[idx])[...]
    from jax.experimental.pallas import triton as plgpu
    view = _masked_view(ref, idx)
    return plgpu.load(view, mask=_tile_mask(len(view.shape), ok, ok_cols), other=other)


def _store(ref, idx, val, ok_rows, ok_cols=None):
    """ref[idx] = val on the rows (and, for a matrix, columns) where the masks hold (None: all)."""
    if ok_rows is None and ok_cols is None:
        (ref if idx is None else ref.at[idx])[...] = val
        return
    from jax.experimental.pallas import triton as plgpu
    plgpu.store(_masked_view(ref, idx), val, mask=_tile_mask(val.ndim, ok_rows, ok_cols))


_ALL = slice(None)


def _logits(q, k, valid, scale, softcap):
    """Scaled, soft-capped, masked logits [rows, keys] of one tile, and the soft-cap's derivative factor."""
    s, dcap = _capped(_dot(q, k, trans_b=True) * scale, softcap)
    return jnp.where(valid[None, :] != 0, s, _MASKED), dcap


def _forward_kernel(q_ref, k_ref, v_ref, valid_ref, o_ref, lse_ref, *, scale, softcap, block_k, t_len, s_len):
    rows = q_ref.shape[0]
    ok = _in_bounds(pl.program_id(0) * rows, rows, t_len)
    q = _load(q_ref, None, ok)

    def step(j, carry):
        acc, m, l = carry
        ks = pl.ds(j * block_k, block_k)
        kok = _in_bounds(j * block_k, block_k, s_len)
        s, _ = _logits(q, _load(k_ref, (ks, _ALL), kok), _load(valid_ref, ks, kok), scale, softcap)
        m_new = jnp.maximum(m, s.max(axis=1))
        p = jnp.exp(s - m_new[:, None])
        corr = jnp.exp(m - m_new)
        acc = acc * corr[:, None] + _dot(p.astype(v_ref.dtype), _load(v_ref, (ks, _ALL), kok))
        return acc, m_new, l * corr + p.sum(axis=1)

    init = (jnp.zeros((rows, q.shape[1]), jnp.float32), jnp.full((rows,), _MASKED, jnp.float32),
            jnp.zeros((rows,), jnp.float32))
    acc, m, l = jax.lax.fori_loop(0, pl.cdiv(s_len, block_k), step, init)
    _store(o_ref, None, (acc / l[:, None]).astype(o_ref.dtype), ok)
    _store(lse_ref, None, m + jnp.log(l), ok)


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
    """dk, dv of a key tile plus one query tile's contribution (q, do [rows, h]; lse, delta [rows]). Rows past the
    sequence end come in as zeros (q, do, lse, delta): their p is finite and do, dp - delta are 0, so they add 0."""
    p, dcap = _recompute(q, k, valid, lse, scale, softcap)
    dv = dv + _dot(p.astype(do.dtype), do, trans_a=True)
    ds = _logit_grad(p, _dot(do, v, trans_b=True), delta, dcap, scale)
    return dk + _dot(ds.astype(q.dtype), q, trans_a=True), dv


def _query_tile(q_ref, do_ref, lse_ref, delta_ref, i, block_q, t_len, head=None):
    """Query step i of a dk/dv program: q, do [block_q, h], lse, delta [block_q] (head: the group's query head
    of [t, group, h] / [group, t] refs), zeros past the sequence end."""
    qs = pl.ds(i * block_q, block_q)
    ok = _in_bounds(i * block_q, block_q, t_len)
    rows = (qs, _ALL) if head is None else (qs, head, _ALL)
    vec = qs if head is None else (head, qs)
    return (_load(q_ref, rows, ok), _load(do_ref, rows, ok), _load(lse_ref, vec, ok, 0.0),
            _load(delta_ref, vec, ok, 0.0))


def _dkv_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *,
                scale, softcap, block_q, t_len, s_len):
    rows = k_ref.shape[0]
    kok = _in_bounds(pl.program_id(0) * rows, rows, s_len)
    k, v, valid = _load(k_ref, None, kok), _load(v_ref, None, kok), _load(valid_ref, None, kok)

    def step(i, carry):
        return _dkv_accumulate(*carry, *_query_tile(q_ref, do_ref, lse_ref, delta_ref, i, block_q, t_len),
                               k, v, valid, scale, softcap)

    zeros = jnp.zeros(k.shape, jnp.float32)
    dk, dv = jax.lax.fori_loop(0, pl.cdiv(t_len, block_q), step, (zeros, zeros))
    _store(dk_ref, None, dk.astype(dk_ref.dtype), kok)
    _store(dv_ref, None, dv.astype(dv_ref.dtype), kok)


def _dkv_group_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, dk_ref, dv_ref, *,
                      scale, softcap, block_q, group, t_len, s_len):
    """dk, dv of one kv head's key tile, summed over its `group` query heads in the accumulators: q-like refs are
    [t, group, h], vectors [group, t]; the outputs are the kv head's, in k's dtype (no per-query-head buffer)."""
    rows = k_ref.shape[0]
    kok = _in_bounds(pl.program_id(0) * rows, rows, s_len)
    k, v, valid = _load(k_ref, None, kok), _load(v_ref, None, kok), _load(valid_ref, None, kok)
    dk = dv = jnp.zeros(k.shape, jnp.float32)
    for gi in range(group):
        def step(i, carry, gi=gi):
            return _dkv_accumulate(*carry, *_query_tile(q_ref, do_ref, lse_ref, delta_ref, i, block_q, t_len, gi),
                                   k, v, valid, scale, softcap)

        dk, dv = jax.lax.fori_loop(0, pl.cdiv(t_len, block_q), step, (dk, dv))
    _store(dk_ref, None, dk.astype(dk_ref.dtype), kok)
    _store(dv_ref, None, dv.astype(dv_ref.dtype), kok)


def _dkv_tiles_kernel(q_ref, do_ref, p_ref, ds_ref, dk_ref, dv_ref, *, block_q, group, t_len, s_len):
    """dk, dv of one kv head's key tile from the written probability and logit-gradient tiles (bwd 3): refs
    q, do [t, group, h], p, ds [group, t, keys]; two products a query step (dv += p^T do, dk += ds^T q), nothing
    recomputed. Query rows past the sequence end read as zeros; key columns past it give rows not stored."""
    rows = dk_ref.shape[0]
    kok = _in_bounds(pl.program_id(0) * rows, rows, s_len)
    dk = dv = jnp.zeros(dk_ref.shape, jnp.float32)
    for gi in range(group):
        def step(i, carry, gi=gi):
            dk, dv = carry
            qs = pl.ds(i * block_q, block_q)
            ok = _in_bounds(i * block_q, block_q, t_len)
            q, do = _load(q_ref, (qs, gi, _ALL), ok), _load(do_ref, (qs, gi, _ALL), ok)
            p, ds = (_load(r, (gi, qs, _ALL), ok, 0, kok) for r in (p_ref, ds_ref))
            return dk + _dot(ds, q, trans_a=True), dv + _dot(p, do, trans_a=True)

        dk, dv = jax.lax.fori_loop(0, pl.cdiv(t_len, block_q), step, (dk, dv))
    _store(dk_ref, None, dk.astype(dk_ref.dtype), kok)
    _store(dv_ref, None, dv.astype(dv_ref.dtype), kok)


def _dq_kernel(q_ref, k_ref, v_ref, valid_ref, do_ref, lse_ref, delta_ref, *out_refs, scale, softcap,
               block_k, t_len, s_len, dq: bool, tiles: bool):
    """For a query tile: dq (`dq`: out_refs[0]) and / or (`tiles`: the last two out_refs, p_ref and ds_ref, [rows,
    s_blk] of [b, heads, t, s]) each key tile's probabilities and logit gradients, in the dtypes the dk / dv
    products take them. delta_ref: the rows' delta = sum(out * do) [rows], or (a [rows, h] ref) the forward's
    output tile, delta then computed here."""
    rows = q_ref.shape[0]
    ok = _in_bounds(pl.program_id(0) * rows, rows, t_len)
    q, do = _load(q_ref, None, ok), _load(do_ref, None, ok)
    lse = _load(lse_ref, None, ok, 0.0)
    if len(delta_ref.shape) == 2:
        delta = jnp.sum(_load(delta_ref, None, ok).astype(jnp.float32) * do.astype(jnp.float32), axis=1)
    else:
        delta = _load(delta_ref, None, ok, 0.0)

    def step(j, acc):
        ks = pl.ds(j * block_k, block_k)
        kok = _in_bounds(j * block_k, block_k, s_len)
        k = _load(k_ref, (ks, _ALL), kok)
        p, dcap = _recompute(q, k, _load(valid_ref, ks, kok), lse, scale, softcap)
        dp = _dot(do, _load(v_ref, (ks, _ALL), kok), trans_b=True)
        ds = _logit_grad(p, dp, delta, dcap, scale).astype(k.dtype)
        if tiles:
            p_ref, ds_ref = out_refs[-2:]
            _store(p_ref, (_ALL, ks), p.astype(p_ref.dtype), ok, kok)
            _store(ds_ref, (_ALL, ks), ds.astype(ds_ref.dtype), ok, kok)
        return acc + _dot(ds, k) if dq else acc

    acc = jnp.zeros(q.shape if dq else (), jnp.float32)
    acc = jax.lax.fori_loop(0, pl.cdiv(s_len, block_k), step, acc)
    if dq:
        _store(out_refs[0], None, acc.astype(out_refs[0].dtype), ok)


# ---------------------------------------------------------------------------------------------------------------
# pallas_call wrappers: q [b, t, n, h], k/v [b, s, kv, h], valid [b, s] int32, padded to the tiles or (ragged) not
# ---------------------------------------------------------------------------------------------------------------

def _lengths(t: int, s: int, blocks: Blocks):
    """The lengths the "whole sequence" blocks span: t and s rounded up to every kernel's tiles."""
    return _round_up(t, math.lcm(blocks.q, blocks.q_bwd)), _round_up(s, math.lcm(blocks.k, blocks.k_bwd))


def _specs(t_blk, s_blk, n, kv, h, rows):
    """BlockSpecs for a grid (row block, batch, head): q-like tiles, whole k/v of the head's kv head, vectors."""
    g = n // kv
    q_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ni: (bi, i, ni, 0))
    q_all = pl.BlockSpec((None, t_blk, None, h), lambda i, bi, ni: (bi, 0, ni, 0))
    kv_all = pl.BlockSpec((None, s_blk, None, h), lambda i, bi, ni: (bi, 0, ni // g, 0))
    kv_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ni: (bi, i, ni // g, 0))
    valid_all = pl.BlockSpec((None, s_blk), lambda i, bi, ni: (bi, 0))
    valid_tile = pl.BlockSpec((None, rows), lambda i, bi, ni: (bi, i))
    vec_tile = pl.BlockSpec((None, None, rows), lambda i, bi, ni: (bi, ni, i))
    vec_all = pl.BlockSpec((None, None, t_blk), lambda i, bi, ni: (bi, ni, 0))
    tile_rows = pl.BlockSpec((None, None, rows, s_blk), lambda i, bi, ni: (bi, ni, i, 0))
    return dict(q_tile=q_tile, q_all=q_all, kv_all=kv_all, kv_tile=kv_tile, valid_all=valid_all,
                valid_tile=valid_tile, vec_tile=vec_tile, vec_all=vec_all, tile_rows=tile_rows)


def _forward(q, k, v, valid, scale, softcap, blocks: Blocks, interpret: bool):
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    sp = _specs(*_lengths(t, s, blocks), n, kv, h, blocks.q)
    kernel = functools.partial(_forward_kernel, scale=scale, softcap=softcap, block_k=blocks.k, t_len=t, s_len=s)
    return pl.pallas_call(
        kernel, grid=(pl.cdiv(t, blocks.q), b, n),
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
    sp = _specs(*_lengths(t, s, blocks), n, kv, h, blocks.k_bwd)
    dk, dv = pl.pallas_call(
        functools.partial(_dkv_kernel, scale=scale, softcap=softcap, block_q=blocks.q_bwd, t_len=t, s_len=s),
        grid=(pl.cdiv(s, blocks.k_bwd), b, n),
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
    t_blk, _ = _lengths(t, s, blocks)
    q_group = pl.BlockSpec((None, t_blk, g, h), lambda i, bi, ki: (bi, 0, ki, 0))
    kv_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ki: (bi, i, ki, 0))
    vec_group = pl.BlockSpec((None, g, t_blk), lambda i, bi, ki: (bi, ki, 0))
    valid_tile = pl.BlockSpec((None, rows), lambda i, bi, ki: (bi, i))
    return pl.pallas_call(
        functools.partial(_dkv_group_kernel, scale=scale, softcap=softcap, block_q=blocks.q_bwd, group=g,
                          t_len=t, s_len=s),
        grid=(pl.cdiv(s, rows), b, kv),
        in_specs=[q_group, kv_tile, kv_tile, valid_tile, q_group, vec_group, vec_group],
        out_specs=[kv_tile, kv_tile],
        out_shape=[jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
        compiler_params=params, interpret=interpret, name="flash_attention_dkv_grouped",
    )(q, k, v, valid, do, lse, delta)


def _dkv_from_tiles(q, k, v, do, p, ds, blocks: Blocks, params, interpret: bool):
    """dk, dv [b, s, kv, h] from p, ds [b, n, t, s]: one program per (key tile, batch, kv head)."""
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    g, rows = n // kv, blocks.k_bwd
    t_blk, _ = _lengths(t, s, blocks)
    q_group = pl.BlockSpec((None, t_blk, g, h), lambda i, bi, ki: (bi, 0, ki, 0))
    tile_group = pl.BlockSpec((None, g, t_blk, rows), lambda i, bi, ki: (bi, ki, 0, i))
    kv_tile = pl.BlockSpec((None, rows, None, h), lambda i, bi, ki: (bi, i, ki, 0))
    return pl.pallas_call(
        functools.partial(_dkv_tiles_kernel, block_q=blocks.q_bwd, group=g, t_len=t, s_len=s),
        grid=(pl.cdiv(s, rows), b, kv),
        in_specs=[q_group, q_group, tile_group, tile_group],
        out_specs=[kv_tile, kv_tile],
        out_shape=[jax.ShapeDtypeStruct(k.shape, k.dtype), jax.ShapeDtypeStruct(v.shape, v.dtype)],
        compiler_params=params, interpret=interpret, name="flash_attention_dkv_tiles",
    )(q, do, p, ds)


def _dq(q, k, v, valid, lse, do, delta, scale, softcap, blocks: Blocks, params, interpret: bool, *, dq: bool,
        tiles: bool):
    """[dq [b, t, n, h]] (`dq`) + [p, ds [b, n, t, s] in q's dtype] (`tiles`): one kernel over the query tiles.
    delta: [b, n, t], or the forward's output [b, t, n, h] for the kernel to compute it from."""
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    sp = _specs(*_lengths(t, s, blocks), n, kv, h, blocks.q_bwd)
    out_specs, out_shape = [], []
    if dq:
        out_specs, out_shape = [sp["q_tile"]], [jax.ShapeDtypeStruct(q.shape, q.dtype)]
    if tiles:
        out_specs += [sp["tile_rows"]] * 2
        out_shape += [jax.ShapeDtypeStruct((b, n, t, s), q.dtype)] * 2
    name = "flash_attention_dq" + ("_tiles" if dq and tiles else "") if dq else "flash_attention_tiles"
    return pl.pallas_call(
        functools.partial(_dq_kernel, scale=scale, softcap=softcap, block_k=blocks.k_bwd, t_len=t, s_len=s, dq=dq,
                          tiles=tiles),
        grid=(pl.cdiv(t, blocks.q_bwd), b, n),
        in_specs=[sp["q_tile"], sp["kv_all"], sp["kv_all"], sp["valid_all"], sp["q_tile"], sp["vec_tile"],
                  sp["q_tile"] if delta.ndim == 4 else sp["vec_tile"]],
        out_specs=out_specs, out_shape=out_shape,
        compiler_params=params, interpret=interpret, name=name,
    )(q, k, v, valid, do, lse, delta)


def _backward(q, k, v, valid, out, lse, do, scale, softcap, blocks: Blocks, interpret: bool):
    b, t, n, h = q.shape
    s, kv = k.shape[1], k.shape[2]
    params = _compiler_params(blocks.backward(), interpret)
    if blocks.bwd == 3:  # (the kernel computes delta from the output)
        dq, p, ds = _dq(q, k, v, valid, lse, do, out, scale, softcap, blocks, params, interpret, dq=True,
                        tiles=True)
        return (dq, *_dkv_from_tiles(q, k, v, do, p, ds, blocks, params, interpret))
    if blocks.bwd:
        *dq, p, ds = _dq(q, k, v, valid, lse, do, out, scale, softcap, blocks, params, interpret,
                         dq=blocks.bwd == 1, tiles=True)
        g = n // kv
        p, ds = (x.reshape(b, kv, g, t, s) for x in (p, ds))
        by_group = lambda x: x.reshape(b, t, kv, g, h)
        # dk, dv: summed over the (query head, query position) pairs of each kv head; float32 accumulation.
        kv_grad = lambda tile, x, dtype: jnp.einsum("bkgts,btkgh->bskh", tile, by_group(x),
                                                    preferred_element_type=jnp.float32).astype(dtype)
        if not dq:
            dq = [jnp.einsum("bkgts,bskh->btkgh", ds, k, preferred_element_type=jnp.float32)
                  .astype(q.dtype).reshape(b, t, n, h)]
        return dq[0], kv_grad(ds, q, k.dtype), kv_grad(p, do, v.dtype)
    delta = jnp.einsum("btnh,btnh->bnt", out.astype(jnp.float32), do.astype(jnp.float32))
    dkv = _dkv_grouped if blocks.gqa == 1 and n > kv else _dkv_per_head
    dk, dv = dkv(q, k, v, valid, lse, do, delta, scale, softcap, blocks, params, interpret)
    (dq,) = _dq(q, k, v, valid, lse, do, delta, scale, softcap, blocks, params, interpret, dq=True, tiles=False)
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
    shards = batch_shards(q.shape[0])  # None: XLA's (gathered) placement, the same numbers
    if shards is not None:
        mesh, axes = shards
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
    valid = kv_valid.astype(jnp.int32)
    scale, softcap = float(scale), None if softcap is None else float(softcap)
    if blocks.ragged:  # the kernels mask the ends of the sequences themselves
        return _flash(q, k, v, valid, scale, softcap, blocks, interpret)
    # Queries: forward programs of q rows, dq programs and dk/dv loop steps of q_bwd rows; keys: forward loop steps
    # of k, dk/dv programs and dq loop steps of k_bwd.
    tp, spad = _lengths(t, s, blocks)
    pad_t = [(0, 0), (0, tp - t), (0, 0), (0, 0)]
    pad_s = [(0, 0), (0, spad - s), (0, 0), (0, 0)]
    valid = jnp.pad(valid, [(0, 0), (0, spad - s)])
    out = _flash(jnp.pad(q, pad_t), jnp.pad(k, pad_s), jnp.pad(v, pad_s), valid, scale, softcap, blocks, interpret)
    return out[:, :t]
