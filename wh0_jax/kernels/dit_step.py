"""The DiT's blocks at sampling time as one persistent Pallas (Triton) kernel a block on CUDA; XLA's path elsewhere.

At batch 1 a guided DDIM call runs 10 steps x 12 blocks on 36 token rows (cond and uncond), and XLA's path is about
ten kernels a block and step, each a few microseconds of work after a microsecond's gap: launch-bound
(bench/RESULTS.md). Here each block is one kernel of P programs (`PROGRAMS`, all resident at once) that runs the
block's five phases, each split into tasks over the programs, with a grid barrier (an atomic counter every program
adds to, then waits on) between two phases:
  A. LayerNorm + shift/scale modulation + the qkv matmul (+ bias)            tasks: line tiles x qkv column tiles
  B. per row and head: the QK-norm, the causal softmax, the product with v     tasks: rows x heads
  C. the output projection (+ bias), the gate, the residual                    tasks: line tiles x column tiles
  D. LayerNorm + modulation + fc1 (+ bias) + tanh-GELU                         tasks: line tiles x mlp column tiles
  E. fc2 (+ bias), the gate, the residual -> the block's output                tasks: line tiles x column tiles
The phases hand their results to each other through buffers in global memory (outputs of the kernel).

The tokens are a 2-D [rows * tokens, width] view; a line tile is 64 consecutive lines, masked past the last. The
kernel needs every program resident at once (a grid barrier otherwise waits forever): P stays below the SM count of
the cards it is meant for (an H100 / H200 has 132), and whatever runs it on another card must check the card's
SM count first (`PROGRAMS`); no export holds it.

Measured (bench/RESULTS.md, "The DiT's sampler alone", 2026-12-24, one H200): the barriers hold and the actions are
reduce's to bf16 rounding, but the sampler is 0.31x XLA's reduce path at batch 1 and 0.27x at batch 4. A program's
tasks run one after another, each a chain of dependent K-chunk loads, so the phases are slow however few kernels run.

`split=True` runs each phase as a kernel of its own (the same task code, no barrier): what Pallas' interpreter can
run (its programs run one after another), so the CPU tests check the phases' numbers; the barrier is the only part
they do not run. Forward only, a static row count (a fixed-batch function).
"""
from __future__ import annotations

import dataclasses
import functools
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.interpreters import mlir
from jaxtyping import Array, Float

from wh0_jax.kernels.dit_attention import Primitive, ShapedArray, attend, padded_tokens
from wh0_jax.kernels.dit_block import LEAVES, LN_EPS, QK_EPS, _gelu_tanh, block_trees

if TYPE_CHECKING:
    from wh0_jax.policy_config import DiTConfig

PROGRAMS = 72       # programs of each kernel (all resident: an H100 / H200 has 132 SMs)
MT = 64             # lines a tile
CK = 128            # K chunk of the matmuls (Triton's blocks are powers of two; the widths are multiples of it)
WARPS = 8
COLS = {"qkv": 32, "proj": 32, "fc1": 64, "fc2": 16}   # column tile of each matmul
# Tests set this to run the phases as separate kernels in Pallas' interpreter on every platform (the CPU included).
INTERPRET = False


@dataclasses.dataclass(frozen=True)
class _Shape:
    rows: int       # token rows (2 x batch)
    tokens: int     # 18
    width: int      # 768
    heads: int
    hidden: int     # mlp width
    two_pass: bool
    qk_norm: str

    @property
    def lines(self) -> int:
        return self.rows * self.tokens

    @property
    def tiles(self) -> int:
        return -(-self.lines // MT)

    @property
    def padded(self) -> int:
        return self.tiles * MT


def _tasks(n: int, body):
    """body(t) for the program's tasks t = pid, pid + P, ... < n."""
    pid, nprog = pl.program_id(0), pl.num_programs(0)
    count = (n - pid + nprog - 1) // nprog
    jax.lax.fori_loop(0, count, lambda i, c: (body(pid + i * nprog), c)[1], jnp.int32(0))


def _barrier(sync_ref, target):
    """Every program arrives (one atomic add after all its threads' stores), then waits until the counter reaches
    target (all P programs of this and every earlier barrier)."""
    from jax.experimental.pallas import triton as plt

    plt.debug_barrier()
    plt.atomic_add(sync_ref, (0,), jnp.int32(1))
    jax.lax.while_loop(lambda v: v < target, lambda v: plt.atomic_add(sync_ref, (0,), jnp.int32(0)),
                       plt.atomic_add(sync_ref, (0,), jnp.int32(0)))
    plt.debug_barrier()


class _Lines:
    """Tile m of the 2-D token view: its masked loads and stores, and each line's row for the modulation."""

    def __init__(self, s: _Shape, m):
        self.s, self.m0 = s, m * MT

    def _live(self, width):
        return jax.lax.broadcasted_iota(jnp.int32, (MT, width), 0) + self.m0 < self.s.lines

    def load(self, ref, col, width):
        from jax.experimental.pallas import triton as plt

        return plt.load(ref.at[pl.ds(self.m0, MT), pl.ds(col, width)], mask=self._live(width), other=0)

    def store(self, ref, col, value):
        from jax.experimental.pallas import triton as plt

        plt.store(ref.at[pl.ds(self.m0, MT), pl.ds(col, value.shape[-1])], value.astype(ref.dtype),
                  mask=self._live(value.shape[-1]))

    def per_line(self, mod_ref, layer, col, width):
        """mod[layer, row of each line, col:col + width] -> [MT, width] float32 (a tile spans a few rows)."""
        s, f32 = self.s, jnp.float32
        line = jax.lax.broadcasted_iota(jnp.int32, (MT, width), 0) + self.m0
        first = self.m0 // s.tokens
        out = jnp.zeros((MT, width), f32)
        for q in range(-(-MT // s.tokens) + 1):  # the rows a tile of MT lines can touch
            r = jnp.minimum(first + q, s.rows - 1)
            v = mod_ref[layer, r, pl.ds(col, width)].astype(f32)
            out = jnp.where(line // s.tokens == first + q, v[None, :], out)
        return out


def _norm_mod_matmul(x_ref, mod_ref, layer, lines: _Lines, s: _Shape, shift_col, scale_col, w_ref, col, width):
    """LayerNorm (no affine, `DiTConfig.norm_two_pass`) of the tile's lines, modulated, times w[:, col:col + width]
    -> [MT, width] float32. Chunk by chunk, each loaded again for each pass (from L2), none kept: the registers a
    program holds stay those of one [MT, CK] chunk."""
    f32, dt = jnp.float32, x_ref.dtype
    n = s.width // CK
    chunk = lambda c: lines.load(x_ref, c * CK, CK).astype(f32)  # noqa: E731
    mean = sum(jnp.sum(chunk(c), axis=-1) for c in range(n)) / s.width
    if s.two_pass:
        var = sum(jnp.sum(jnp.square(chunk(c) - mean[:, None]), axis=-1) for c in range(n)) / s.width
    else:  # flax's fast variance
        var = jnp.maximum(sum(jnp.sum(jnp.square(chunk(c)), axis=-1) for c in range(n)) / s.width - mean * mean, 0.0)
    rstd = jax.lax.rsqrt(var + LN_EPS)
    acc = jnp.zeros((MT, width), f32)
    for c in range(n):
        y = ((chunk(c) - mean[:, None]) * rstd[:, None]).astype(dt).astype(f32)
        scale = lines.per_line(mod_ref, layer, scale_col + c * CK, CK)
        shift = lines.per_line(mod_ref, layer, shift_col + c * CK, CK)
        y = (y * (1.0 + scale) + shift).astype(dt)
        acc += jnp.dot(y, w_ref[pl.ds(c * CK, CK), pl.ds(col, width)].astype(dt), preferred_element_type=f32)
    return acc


def _matmul(x_ref, lines: _Lines, k: int, w_ref, col, width):
    """x[tile, :k] @ w[:k, col:col + width] -> [MT, width] float32, a loop over K chunks."""
    def step(c, acc):
        x = lines.load(x_ref, c * CK, CK)
        return acc + jnp.dot(x, w_ref[pl.ds(c * CK, CK), pl.ds(col, width)].astype(x.dtype),
                             preferred_element_type=jnp.float32)

    return jax.lax.fori_loop(0, k // CK, step, jnp.zeros((MT, width), jnp.float32))


def _bias(acc, b_ref, col, width, dt):
    """nn.Dense's output: the product plus its bias, in the layer's dtype -> float32."""
    return (acc + b_ref[pl.ds(col, width)].astype(jnp.float32)[None, :]).astype(dt).astype(jnp.float32)


def _kernel(info_ref, h_ref, mod_ref, qkv_w, qkv_b, wq_ref, wk_ref, proj_w, proj_b, fc1_w, fc1_b, fc2_w, fc2_b,
            *rest, s: _Shape, phases: tuple, split: bool):
    """rest: the buffers as inputs (split: each phase's kernel takes the earlier ones' results), the counter, then
    the outputs: out, qkv, attention, h1, fc1's (GELU'd) output, the counter."""
    out_ref, qkv_ref, att_ref, h1_ref, f_ref, sync_ref = rest[-6:]
    f32, dt = jnp.float32, h_ref.dtype
    layer, d, hd = info_ref[0], s.width, s.width // s.heads
    nprog = pl.num_programs(0)

    def a(t):  # LN1 + modulation + qkv
        n = 3 * d // COLS["qkv"]
        lines, j = _Lines(s, t // n), (t % n) * COLS["qkv"]
        acc = _norm_mod_matmul(h_ref, mod_ref, layer, lines, s, 0, d, qkv_w, j, COLS["qkv"])
        lines.store(qkv_ref, j, _bias(acc, qkv_b, j, COLS["qkv"], dt))

    def b(t):  # attention of row r, head i
        from jax.experimental.pallas import triton as plt

        r, i = t // s.heads, t % s.heads
        tp = padded_tokens(s.tokens)
        live = jax.lax.broadcasted_iota(jnp.int32, (tp, hd), 0) < s.tokens
        at = lambda which: qkv_ref.at[pl.ds(r * s.tokens, tp), pl.ds(which * d + i * hd, hd)]  # noqa: E731
        q, k, v = (plt.load(at(w), mask=live, other=0) for w in range(3))
        rows_ = jax.lax.broadcasted_iota(jnp.int32, (tp, tp), 0)
        cols_ = jax.lax.broadcasted_iota(jnp.int32, (tp, tp), 1)
        o = attend(q, k, v, wq_ref[...], wk_ref[...], (cols_ <= rows_) & (cols_ < s.tokens), QK_EPS, s.qk_norm)
        plt.store(att_ref.at[pl.ds(r * s.tokens, tp), pl.ds(i * hd, hd)], o.astype(att_ref.dtype), mask=live)

    def residual(lines, x_ref, gate_col, j, width, y):
        g = lines.per_line(mod_ref, layer, gate_col + j, width)
        return lines.load(x_ref, j, width).astype(f32) + g * y

    def c(t):  # proj + gate + residual
        n = d // COLS["proj"]
        lines, j = _Lines(s, t // n), (t % n) * COLS["proj"]
        y = _bias(_matmul(att_ref, lines, d, proj_w, j, COLS["proj"]), proj_b, j, COLS["proj"], dt)
        lines.store(h1_ref, j, residual(lines, h_ref, 2 * d, j, COLS["proj"], y))

    def dd(t):  # LN2 + modulation + fc1 + GELU
        n = s.hidden // COLS["fc1"]
        lines, j = _Lines(s, t // n), (t % n) * COLS["fc1"]
        acc = _norm_mod_matmul(h1_ref, mod_ref, layer, lines, s, 3 * d, 4 * d, fc1_w, j, COLS["fc1"])
        y = _bias(acc, fc1_b, j, COLS["fc1"], dt)
        lines.store(f_ref, j, _gelu_tanh(y))

    def e(t):  # fc2 + gate + residual
        n = d // COLS["fc2"]
        lines, j = _Lines(s, t // n), (t % n) * COLS["fc2"]
        y = _bias(_matmul(f_ref, lines, s.hidden, fc2_w, j, COLS["fc2"]), fc2_b, j, COLS["fc2"], dt)
        lines.store(out_ref, j, residual(lines, h1_ref, 5 * d, j, COLS["fc2"], y))

    counts = {"a": s.tiles * 3 * d // COLS["qkv"], "b": s.rows * s.heads, "c": s.tiles * d // COLS["proj"],
              "d": s.tiles * s.hidden // COLS["fc1"], "e": s.tiles * d // COLS["fc2"]}
    bodies = {"a": a, "b": b, "c": c, "d": dd, "e": e}
    for n, ph in enumerate(phases):
        if n and not split:
            _barrier(sync_ref, (info_ref[1] + n) * nprog)
        _tasks(counts[ph], bodies[ph])


def block(h2, mod, layer: int, w, s: _Shape, *, split: bool = False, interpret: bool = False, sync=None,
          base: int = 0):
    """One block on the 2-D token view h2 [lines, width] -> (out [lines, width], sync). sync: the barrier counter
    (zeros when None) after `base` barriers of earlier kernels (so one counter serves a call's blocks)."""
    from jax.experimental.pallas import triton as plt

    dt, d = h2.dtype, s.width
    full = lambda shape: pl.BlockSpec(shape, lambda p: (0,) * len(shape))  # noqa: E731
    lp = s.padded  # the blocks span whole tiles of lines; the arrays hold the real ones (masked loads and stores)
    bufs = [jax.ShapeDtypeStruct((s.lines, n), dt) for n in (d, 3 * d, d, d, s.hidden)]
    shapes = [(lp, n) for n in (d, 3 * d, d, d, s.hidden)]
    out_shape = (*bufs, jax.ShapeDtypeStruct((1,), jnp.int32))
    sync = jnp.zeros((1,), jnp.int32) if sync is None else sync
    info = jnp.array([layer, base], jnp.int32)
    base = [full((2,)), full((lp, d)), full(mod.shape)] + [full(x.shape) for x in w]
    call = lambda phases, extra_specs, aliases: pl.pallas_call(  # noqa: E731
        functools.partial(_kernel, s=s, phases=phases, split=split), out_shape=out_shape, grid=(PROGRAMS,),
        in_specs=base + extra_specs, out_specs=tuple(full(sh) for sh in shapes) + (full((1,)),),
        input_output_aliases=aliases, compiler_params=plt.CompilerParams(num_warps=WARPS, num_stages=1),
        interpret=interpret, name=f"dit_step_{''.join(phases)}")
    n_in = len(base)
    if not split:  # one kernel: the buffers are its outputs alone, the counter in and out
        state = call(("a", "b", "c", "d", "e"), [full((1,))], {n_in: 5})(info, h2, mod, *w, sync)
        return state[0], state[5]
    state = [jnp.zeros(b.shape, b.dtype) for b in bufs] + [sync]
    for ph in "abcde":  # each phase its own kernel, the buffers carried from one to the next
        state = list(call((ph,), [full(sh) for sh in shapes] + [full((1,))], {n_in + k: k for k in range(6)})(
            info, h2, mod, *w, *state))
    return state[0], state[5]


def pallas_blocks(h: Float[Array, "n s d"], mod: Float[Array, "L n 6d"], *leaves, cfg: DiTConfig,
                  split: bool = False, interpret: bool = False):
    """All blocks on h (a static row count) -> [n, s, d]."""
    n, t, d = h.shape
    if not isinstance(n, int):
        raise ValueError("dit_step: the row count is symbolic (an export's batch); the kernel takes a fixed batch")
    if d % CK or int(d * cfg.mlp_ratio) % CK:
        raise ValueError(f"dit_step: width {d} and mlp width must be multiples of {CK}")
    s = _Shape(rows=n, tokens=t, width=d, heads=cfg.heads, hidden=int(d * cfg.mlp_ratio),
               two_pass=cfg.norm_two_pass, qk_norm=cfg.qk_norm)
    dt = jnp.dtype(cfg.dtype)
    x, m = h.astype(dt).reshape(n * t, d), mod.astype(dt)
    per, sync = len(LEAVES), jnp.zeros((1,), jnp.int32)
    for layer in range(mod.shape[0]):  # one counter for all blocks: four barriers a block
        x, sync = block(x, m, layer, leaves[layer * per:(layer + 1) * per], s, split=split, interpret=interpret,
                        sync=sync, base=4 * layer)
    return x.reshape(n, t, d).astype(h.dtype)


# ---- the primitive: the kernels on CUDA, the caller's XLA path on every other platform --------------------------

steps_p = Primitive("dit_step")


def _abstract(h, mod, *leaves, cfg, interpret, xla):
    return ShapedArray(h.shape, h.dtype)


def _xla(h, mod, *leaves, cfg, interpret, xla):
    if interpret:
        return pallas_blocks(h, mod, *leaves, cfg=cfg, split=True, interpret=True)
    return xla(h, mod, block_trees(leaves), cfg)


def _cuda(h, mod, *leaves, cfg, interpret, xla):
    return pallas_blocks(h, mod, *leaves, cfg=cfg, split=interpret, interpret=interpret)


steps_p.def_impl(_xla)
steps_p.def_abstract_eval(_abstract)
mlir.register_lowering(steps_p, mlir.lower_fun(_xla, multiple_results=False))
mlir.register_lowering(steps_p, mlir.lower_fun(_cuda, multiple_results=False), platform="cuda")


def blocks(h: Float[Array, "n s d"], mod: Float[Array, "L n 6d"], layers: list[dict], cfg: DiTConfig, *,
           xla) -> Float[Array, "n s d"]:
    """All L DiT blocks of one sampler step on h (a static row count), given each block's adaLN output mod[l] and
    param tree layers[l]: one persistent kernel a block on CUDA, `xla(h, mod, layers, cfg)` elsewhere."""
    if len(layers) != mod.shape[0]:
        raise ValueError(f"dit_step: {len(layers)} param trees for {mod.shape[0]} blocks of adaLN outputs")
    leaves = [tree[m][k] for tree in layers for m, k in LEAVES]
    cfg = dataclasses.replace(cfg, scan_layers=False, scan_unroll=1, remat_policy="none")
    return steps_p.bind(h, mod, *leaves, cfg=cfg, interpret=bool(INTERPRET), xla=xla)
