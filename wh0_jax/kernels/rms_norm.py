"""Gemma's RMSNorm, x / rms(x) * (1 + w), with its backward pass as one kernel (Pallas, Triton GPU).

The forward is XLA's: a row reduction and elementwise work that it fuses with the neighbouring residual adds and
casts. The backward is where XLA does poorly. Per norm it needs the row sum of g * n (n = x / rms(x), g = dy * (1
+ w)), then dx = (g - n * mean(g * n)) / rms(x), and the weight's gradient, a sum of dy * n over every row (a
column reduction). XLA splits that into several fusions, row reductions, column reductions into [128, d] partial
sums and the elementwise remainder, each reading the layer's activations again, for about twice the time the
bytes take. `rms_norm` with impl="pallas" does it in one pass over the rows: each program loads whole rows (the
width rounded up to a power of two, the columns past it masked), computes the row sum, writes dx and adds its
rows to one partial sum of the weight's gradient (its time in the step: bench/RESULTS.md, "Where the step
goes"). What a kernel reads out of the scan's stacked residuals (a layer's input, its attention and MLP outputs)
it reads as a copy of the layer's slice, which XLA's own fusions read in place.

Two more things land in the same kernel, or XLA would spend a pass of its own on them:
- `outputs` > 1 returns the normalized x several times (the same value): one per consumer, e.g. the q, k and v
  projections. Their input gradients then reach the kernel separately and are summed there, rather than by XLA
  before it (three [rows, d] arrays read, one written).
- `passthrough` returns x itself too, for the residual stream that goes around the norm: that path's gradient is
  added to dx in the kernel.

Off a GPU, "pallas" is the "xla" function (its derivative computed by JAX), unless INTERPRET_OFF_GPU, when the
kernel runs in Pallas' interpreter (the tests do). Under `flash_attention.batch_sharded` the kernel runs per
batch shard (`jax.shard_map`), as the attention kernels do: XLA does not partition a `pallas_call`.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
from jax.experimental import pallas as pl
from jax.sharding import PartitionSpec as P

from wh0_jax.kernels import flash_attention

INTERPRET_OFF_GPU = False


@dataclasses.dataclass(frozen=True)
class Blocks:
    """The backward kernel's launch: rows per program, rows per inner step (held in registers), warps."""
    rows: int = 16
    sub: int = 1
    warps: int = 4

    def __post_init__(self):
        for name in ("rows", "sub", "warps"):
            n = getattr(self, name)
            if n < 1 or n & (n - 1):
                raise ValueError(f"rms_norm Blocks {name}={n}: must be a power of two")
        if self.rows % self.sub:
            raise ValueError(f"rms_norm Blocks: rows={self.rows} must be a multiple of sub={self.sub}")


def mean_square(x):
    """The mean square over the last axis in float32 [..., 1], named "rms_mean_square" for remat policies."""
    x32 = x.astype(jnp.float32)
    return checkpoint_name(jnp.mean(x32 * x32, axis=-1, keepdims=True), "rms_mean_square")


def rms_normalize(x, eps: float, ms=None):
    """x / rms(x) over the last axis, in float32 (callers apply their own weight and cast back); ms: x's
    `mean_square`, when the caller has it."""
    # The mean square is named: a remat policy that saves it spares the backward the reduction over the row.
    return x.astype(jnp.float32) * jax.lax.rsqrt((mean_square(x) if ms is None else ms) + eps)


def _forward(x, scale, eps, outputs, passthrough):
    """-> (the outputs: `outputs` copies of the normed x, then x if passthrough; x's mean square)."""
    ms = mean_square(x)
    y = (rms_normalize(x, eps, ms) * (1.0 + scale.astype(jnp.float32))).astype(x.dtype)
    return (y,) * outputs + ((x,) if passthrough else ()), ms


def rms_norm(x, scale, eps: float, *, outputs: int = 1, passthrough: bool = False, impl: str = "xla",
             blocks: Blocks | None = None):
    """x [..., d] normalized and scaled by (1 + scale [d]), in float32, cast back to x's dtype.

    Returns the result alone when outputs == 1 and not passthrough; else a tuple of `outputs` copies of it, then
    x itself if `passthrough` (see the module docstring: the gradients of the copies and of x are summed in the
    backward kernel). impl "xla" (JAX's derivative) or "pallas" (the fused backward kernel, on a GPU).
    """
    if outputs < 1:
        raise ValueError(f"rms_norm: outputs={outputs}, must be >= 1")
    if impl not in ("xla", "pallas"):
        raise ValueError(f"rms_norm: impl={impl!r}, must be 'xla' or 'pallas'")
    if scale.shape != x.shape[-1:]:
        raise ValueError(f"rms_norm: scale {scale.shape} does not match the last axis of x {x.shape}")
    on_gpu = jax.default_backend() == "gpu"
    if impl == "pallas" and (on_gpu or INTERPRET_OFF_GPU):
        res = _norm(x, scale, float(eps), outputs, passthrough, blocks or Blocks(), not on_gpu)
    else:
        res = _forward(x, scale, eps, outputs, passthrough)[0]
    return res[0] if len(res) == 1 else res


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5, 6))
def _norm(x, scale, eps, outputs, passthrough, blocks, interpret):
    return _forward(x, scale, eps, outputs, passthrough)[0]


def _norm_fwd(x, scale, eps, outputs, passthrough, blocks, interpret):
    res, ms = _forward(x, scale, eps, outputs, passthrough)
    return res, (x, ms, scale)


def _norm_bwd(eps, outputs, passthrough, blocks, interpret, res, cts):
    x, ms, scale = res
    dys, dpass = cts[:outputs], (cts[outputs] if passthrough else None)
    dx, dscale = backward(x, ms, scale, dys, dpass, eps=eps, blocks=blocks, interpret=interpret)
    return dx, dscale.astype(scale.dtype)


_norm.defvjp(_norm_fwd, _norm_bwd)


def backward(x, ms, scale, dys, dpass=None, *, eps: float, blocks: Blocks | None = None, interpret: bool = False):
    """The norm's gradients by the kernel: x [..., d], ms [..., 1] (its saved mean square), scale [d], dys (the
    gradients of the outputs, a sequence of x's shape), dpass (of the passthrough, or None) -> (dx, dscale)."""
    blocks = blocks or Blocks()
    dys = tuple(dys)
    run = functools.partial(_backward_rows, eps=eps, blocks=blocks, interpret=interpret)
    shards = flash_attention.batch_shards(x.shape[0]) if x.ndim >= 2 else None
    if shards is not None:
        mesh, axes = shards
        spec = P(axes)
        extra = () if dpass is None else (dpass,)
        local = lambda x, ms, scale, dys, *extra: run(x, ms, scale, dys, extra[0] if extra else None)
        dx, partial = jax.shard_map(
            local, mesh=mesh, in_specs=(spec, spec, P(), (spec,) * len(dys)) + (spec,) * len(extra),
            out_specs=(spec, spec), check_vma=False)(x, ms, scale, dys, *extra)
        return dx, partial.sum(axis=0)
    dx, partial = run(x, ms, scale, dys, dpass)
    return dx, partial.sum(axis=0)


def _backward_rows(x, ms, scale, dys, dpass, *, eps, blocks: Blocks, interpret: bool):
    """`backward` on the arrays as given (one device's): -> dx and the [programs, d] partial sums of dscale."""
    shape, d = x.shape, x.shape[-1]
    n = math.prod(shape[:-1])
    for i, g in enumerate(tuple(dys) + (() if dpass is None else (dpass,))):
        if g.shape != shape:
            raise ValueError(f"rms_norm backward: gradient {i} has shape {g.shape}, expected x's {shape}")
    rows = min(blocks.rows, max(blocks.sub, 1 << max(0, (n - 1).bit_length())))
    # Whole rows in one tile each: Triton's tiles are powers of two, so a row of d is loaded as the next power of
    # two, the columns past d masked (they move no memory). One wide load per array and step keeps many bytes in
    # flight; a row cut into narrow column tiles was loaded one tile after another, at a quarter of the speed.
    width = 1 << max(0, (d - 1).bit_length())
    flat = lambda a: a.reshape(n, d)
    ins = [flat(x), ms.reshape(n).astype(jnp.float32), scale.astype(jnp.float32)]
    ins += [flat(g) for g in dys] + ([] if dpass is None else [flat(dpass)])
    row_block = pl.BlockSpec((rows, width), lambda i: (i, 0))
    in_specs = [row_block, pl.BlockSpec((rows,), lambda i: (i,)), pl.BlockSpec((width,), lambda i: (0,))]
    in_specs += [row_block] * (len(ins) - 3)
    programs = pl.cdiv(n, rows)
    kernel = functools.partial(_backward_kernel, eps=eps, n_dy=len(dys), has_pass=dpass is not None, rows=rows,
                               sub=min(blocks.sub, rows), d=d, n_rows=n)
    params = None
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        params = plgpu.CompilerParams(num_warps=blocks.warps, num_stages=1)
    dx, partial = pl.pallas_call(
        kernel, grid=(programs,), in_specs=in_specs,
        out_specs=[row_block, pl.BlockSpec((None, width), lambda i: (i, 0))],
        out_shape=[jax.ShapeDtypeStruct((n, d), x.dtype), jax.ShapeDtypeStruct((programs, d), jnp.float32)],
        compiler_params=params, interpret=interpret, name="rms_norm_bwd",
    )(*ins)
    return dx.reshape(shape), partial


def _backward_kernel(x_ref, ms_ref, w_ref, *refs, eps, n_dy, has_pass, rows, sub, d, n_rows):
    from jax.experimental.pallas import triton as plgpu
    dy_refs = refs[:n_dy]
    pass_ref = refs[n_dy] if has_pass else None
    dx_ref, dw_ref = refs[-2], refs[-1]
    width = x_ref.shape[-1]
    cols = None if width == d else jnp.arange(width) < d
    w1 = 1.0 + (w_ref[...] if cols is None else plgpu.load(w_ref, mask=cols, other=0.0)).astype(jnp.float32)
    first = pl.program_id(0) * rows
    ragged = n_rows % rows != 0

    def mask(ok):
        if ok is None:
            return None if cols is None else cols[None, :]
        return ok[:, None] if cols is None else ok[:, None] & cols[None, :]

    def load(ref, r, ok):
        m = mask(ok)
        view = ref.at[r, :]
        return (view[...] if m is None else plgpu.load(view, mask=m, other=0.0)).astype(jnp.float32)

    def step(i, dw):
        r = pl.ds(pl.multiple_of(i * sub, sub), sub)
        ok = (first + i * sub + jnp.arange(sub) < n_rows) if ragged else None
        ms = ms_ref[r] if ok is None else plgpu.load(ms_ref.at[r], mask=ok, other=1.0)
        inv = jax.lax.rsqrt(ms + eps)[:, None]  # [sub, 1]
        dy = load(dy_refs[0], r, ok)
        for ref in dy_refs[1:]:
            dy = dy + load(ref, r, ok)
        nrm = load(x_ref, r, ok) * inv
        g = dy * w1[None, :]
        mean = (jnp.sum(g * nrm, axis=1) / d)[:, None]
        dx = inv * (g - nrm * mean)
        if pass_ref is not None:
            dx = dx + load(pass_ref, r, ok)
        m = mask(ok)
        if m is None:
            dx_ref[r, :] = dx.astype(dx_ref.dtype)
        else:
            plgpu.store(dx_ref.at[r, :], dx.astype(dx_ref.dtype), mask=m)
        return dw + jnp.sum(dy * nrm, axis=0)

    dw = jax.lax.fori_loop(0, rows // sub, step, jnp.zeros((width,), jnp.float32))
    if cols is None:
        dw_ref[...] = dw
    else:
        plgpu.store(dw_ref, dw, mask=cols)
