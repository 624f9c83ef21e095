"""The DiT's blocks at sampling time as four fused kernels each on CUDA (Pallas / Triton); XLA's path elsewhere.

At batch 1 a DDIM step's 12 blocks run on 2 x 18 tokens (cond and uncond): every matmul is a few MB of weights
against a few dozen rows, and XLA's path is about 20 kernels of a few microseconds a block (most of the exported
function's kernels are the DiT's). `blocks(h, mod, layers, cfg, xla=...)` runs all of one step's blocks as one
primitive with one lowering per platform:
- CUDA: the hidden state is padded once per step to [max_rows, 32, width] (rows: 2 x batch; tokens: 18 -> 32, kept
  zero) and seen as [max_rows * 32, width] lines; each block is four kernels, one program per column tile, each
  looping over the groups of real rows (`Tiles.group` rows, cond and uncond of batch 1 by default, as one matmul
  tile; the padded rows are never touched):
  1. LayerNorm + shift/scale modulation + the qkv matmul (+ bias);
  2. for every head the QK-norm (`DiTConfig.qk_norm`), the causal softmax in float32 and the product with v,
     straight into the output projection (+ bias), the gate and the residual;
  3. LayerNorm + modulation + fc1 (+ bias) + tanh-GELU;
  4. fc2 (+ bias), the gate and the residual.
- every other platform: the caller's XLA path `xla(h, mod, layers, cfg)`, the function the kernels compute (the
  DiT passes `dit.blocks_reference`: its flax block with the "reduce" attention, block by block).
So a multi-platform `jax.export` holds both, and each platform runs its own. Forward only (no differentiation
rule): the one-step model that training runs is not this path. The kernels take plain arrays and the DiT's
config (`DiTConfig`: sizes, dtype, tiles); the model that calls them owns the reference.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.interpreters import mlir
from jaxtyping import Array, Float

from wh0_jax.kernels.dit_attention import Primitive, ShapedArray, attend, padded_tokens

if TYPE_CHECKING:  # the kernels read the config's sizes; the model's modules are not imported here
    from wh0_jax.policy_config import DiTConfig

LN_EPS = 1e-6   # dit._layer_norm
QK_EPS = 1e-6   # dit.qk_norm (of kind cfg.qk_norm)
# One block's parameters as the primitive takes them, in this order (the DiTBlock param tree's leaves; adaLN is
# computed beforehand by `DiT.prepare`).
LEAVES = (("qkv", "kernel"), ("qkv", "bias"), ("q_norm", "scale"), ("k_norm", "scale"), ("proj", "kernel"),
          ("proj", "bias"), ("fc1", "kernel"), ("fc1", "bias"), ("fc2", "kernel"), ("fc2", "bias"))


@dataclasses.dataclass(frozen=True)
class Tiles:
    """Column tile (output features per program) of each kernel and its K step; num_warps / num_stages of all.
    Each is cut to the largest power of two that divides its dimension."""
    qkv: int = 64
    proj: int = 32
    fc1: int = 64
    fc2: int = 32
    k_step: int = 128
    # fc2's K step (its K is the MLP width, 4x the others'): 0 takes k_step.
    fc2_k_step: int = 0
    num_warps: int = 4
    num_stages: int = 2
    # The rows (2 x batch) as a loop inside each program, the grid the column tiles alone (else a grid axis of
    # max_rows / group in an export, the programs past the real rows exiting at once).
    row_loop: bool = True
    # Rows per matmul tile (a power of two): 2 puts cond and uncond of batch 1 in one [64, k] tile, one pass.
    group: int = 2
    # The attention inside the projection's kernel (each program computes every head of its rows, the 18 tokens'
    # attention being cheap next to a launch) instead of a kernel of its own (one program per head).
    fuse_attention: bool = True


TILES = Tiles()
# Tests set this to run the kernels in Pallas' interpreter on every platform (the CPU included).
INTERPRET = False


def tiles_of(spec: str) -> Tiles:
    """"K=V,..." (`DiTConfig.block_tiles`) -> Tiles: those fields over the defaults; a clear error otherwise."""
    kinds = {f.name: f.type for f in dataclasses.fields(Tiles)}
    out = {}
    for item in (x.strip() for x in spec.split(",")):
        if not item:
            continue
        k, eq, v = item.partition("=")
        k, v = k.strip(), v.strip().lower()
        if not eq or k not in kinds:
            raise ValueError(f"dit_block tiles {spec!r}: {item!r} is not FIELD=VALUE of a Tiles field "
                             f"{sorted(kinds)}")
        if kinds[k] in ("bool", bool):
            if v not in ("true", "false", "1", "0"):
                raise ValueError(f"dit_block tiles {spec!r}: {k} takes true or false, got {v!r}")
            out[k] = v in ("true", "1")
        else:
            try:
                out[k] = int(v)
            except ValueError:
                raise ValueError(f"dit_block tiles {spec!r}: {k} takes an integer, got {v!r}") from None
    return dataclasses.replace(Tiles(), **out)


# ---- the param trees ------------------------------------------------------------------------------------------


def block_tree(leaves) -> dict:
    """One block's leaves (in `LEAVES` order) -> the DiTBlock param tree (without adaLN)."""
    tree: dict = {}
    for (mod, name), a in zip(LEAVES, leaves):
        tree.setdefault(mod, {})[name] = a
    return tree


def block_trees(leaves) -> list[dict]:
    """Every block's leaves, one block after another -> their param trees."""
    per = len(LEAVES)
    return [block_tree(leaves[i:i + per]) for i in range(0, len(leaves), per)]


# ---- the kernels ---------------------------------------------------------------------------------------------


def _gelu_tanh(x):  # jax.nn.gelu(approximate=True), written out
    return 0.5 * x * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * (x * x * x))))


def _plus_bias(acc, b_ref, dt):
    """A matmul's float32 tile plus its bias, rounded to the layer's dtype as nn.Dense's output is -> float32."""
    return (acc + b_ref[...].astype(jnp.float32)[None, :]).astype(dt).astype(jnp.float32)


class _Rows:
    """Where a program's rows are. The tokens are a 2-D [rows * tokens, features] view, so a group of `group` rows
    is `group * tokens` consecutive lines: one tile of M lines for every matmul. With `loop` every group of real
    rows runs in a loop inside the program (the grid is the column tiles alone); otherwise the grid's first axis is
    the group, the groups past the real rows exiting at once."""

    def __init__(self, n_ref, *, group: int, tokens: int, loop: bool):
        # n_ref: [the real row count, the block's layer] (data, not constants: so every layer's kernel is the same
        # kernel, compiled once)
        self.n_ref, self.group, self.tokens, self.loop = n_ref, group, tokens, loop
        self.layer = n_ref[1]
        self.col = pl.program_id(0 if loop else 1)        # (read outside any loop: Pallas' interpreter needs that)
        self.grid_group = None if loop else pl.program_id(0)

    @property
    def lines(self) -> int:
        return self.group * self.tokens

    def run(self, body):
        """body(g) for each of the program's groups g of real rows."""
        n_groups = (self.n_ref[0] + self.group - 1) // self.group
        if self.loop:
            jax.lax.fori_loop(0, n_groups, lambda g, c: (body(g), c)[1], jnp.int32(0))
        else:
            g = self.grid_group
            pl.when(g < n_groups)(lambda: body(g))

    def per_line(self, mod_ref, g, start, width):
        """mod[row, start:start + width] of each line's row -> [lines, width] float32."""
        f32 = jnp.float32
        if self.group == 1:
            return jnp.broadcast_to(mod_ref[self.layer, g, pl.ds(start, width)].astype(f32)[None, :],
                                    (self.lines, width))
        row = jax.lax.broadcasted_iota(jnp.int32, (self.lines, width), 0) // self.tokens
        out = jnp.zeros((self.lines, width), f32)
        for i in range(self.group):
            v = mod_ref[self.layer, g * self.group + i, pl.ds(start, width)].astype(f32)
            out = jnp.where(row == i, v[None, :], out)
        return out

    def valid(self, width, s_valid):
        """[lines, width]: the line is one of its row's s_valid real tokens (the rest is padding, kept zero)."""
        return jax.lax.broadcasted_iota(jnp.int32, (self.lines, width), 0) % self.tokens < s_valid


def _ln_linear_kernel(n_ref, x_ref, mod_ref, w_ref, b_ref, o_ref, *, width, k_step, shift_col, scale_col,
                      two_pass, gelu, eps, rows):
    """Column tile j: for each group of rows, LayerNorm(x) modulated by mod -> @ w[:, tile] + b (-> tanh-GELU)."""
    f32 = jnp.float32
    rows = _Rows(n_ref, **rows)
    dt, m, nk = x_ref.dtype, rows.lines, width // k_step

    def body(g):
        lines = pl.ds(g * m, m)

        def chunk(k):
            return x_ref[lines, pl.ds(k * k_step, k_step)].astype(f32)

        def sums(k, c):
            xk = chunk(k)
            return c[0] + jnp.sum(xk, axis=-1), c[1] + jnp.sum(xk * xk, axis=-1)

        zero = jnp.zeros((m,), f32)
        s1, s2 = jax.lax.fori_loop(0, nk, sums, (zero, zero))
        mean = s1 / width
        if two_pass:
            var = jax.lax.fori_loop(0, nk, lambda k, c: c + jnp.sum(jnp.square(chunk(k) - mean[:, None]), axis=-1),
                                    zero) / width
        else:  # flax's fast variance E[x^2] - E[x]^2
            var = jnp.maximum(s2 / width - mean * mean, 0.0)
        rstd = jax.lax.rsqrt(var + eps)

        def matmul(k, acc):
            y = ((chunk(k) - mean[:, None]) * rstd[:, None]).astype(dt)           # the LayerNorm's output dtype
            shift = rows.per_line(mod_ref, g, shift_col + k * k_step, k_step)
            scale = rows.per_line(mod_ref, g, scale_col + k * k_step, k_step)
            y = (y.astype(f32) * (1.0 + scale) + shift).astype(dt)
            return acc + jnp.dot(y, w_ref[pl.ds(k * k_step, k_step), :].astype(dt), preferred_element_type=f32)

        acc = jax.lax.fori_loop(0, nk, matmul, jnp.zeros((m, o_ref.shape[-1]), f32))
        y = _plus_bias(acc, b_ref, dt)
        o_ref[lines, :] = (_gelu_tanh(y) if gelu else y).astype(o_ref.dtype)

    rows.run(body)


def _head_attention(qkv_ref, wq_ref, wk_ref, rows: _Rows, g, i, *, heads, head_dim, s_valid, eps, qk_norm):
    """Head i of the rows of group g -> [lines, head_dim] in qkv's dtype (`dit_attention.attend`, each line
    attending causally to the real tokens of its own row)."""
    m, width, tokens = rows.lines, heads * head_dim, rows.tokens
    lines = pl.ds(g * m, m)
    a = jax.lax.broadcasted_iota(jnp.int32, (m, m), 0)
    b = jax.lax.broadcasted_iota(jnp.int32, (m, m), 1)
    keep = (b <= a) & (a // tokens == b // tokens) & (b % tokens < s_valid)  # causal, within the row, real keys
    return attend(qkv_ref[lines, pl.ds(i * head_dim, head_dim)], qkv_ref[lines, pl.ds(width + i * head_dim, head_dim)],
                  qkv_ref[lines, pl.ds(2 * width + i * head_dim, head_dim)], wq_ref[...], wk_ref[...], keep, eps,
                  qk_norm)


def _gated_residual(x_ref, mod_ref, o_ref, rows: _Rows, g, y, *, gate_col, s_valid):
    """o[group g][:, tile] = x[group g][:, tile] + gate * y (y: the layer's output tile, float32); padding zero."""
    m, bn = rows.lines, o_ref.shape[-1]
    lines = pl.ds(g * m, m)
    out = x_ref[lines, :].astype(jnp.float32) + rows.per_line(mod_ref, g, gate_col + rows.col * bn, bn) * y
    o_ref[lines, :] = jnp.where(rows.valid(bn, s_valid), out, 0.0).astype(o_ref.dtype)


def _attention_kernel(n_ref, qkv_ref, wq_ref, wk_ref, o_ref, *, heads, head_dim, s_valid, eps, qk_norm, rows):
    """Head i (the column axis of the grid): each group's attention of head i -> o[group][:, head i's columns]."""
    rows = _Rows(n_ref, **rows)

    def body(g):
        o_ref[pl.ds(g * rows.lines, rows.lines), :] = _head_attention(
            qkv_ref, wq_ref, wk_ref, rows, g, rows.col, heads=heads, head_dim=head_dim, s_valid=s_valid,
            eps=eps, qk_norm=qk_norm).astype(o_ref.dtype)

    rows.run(body)


def _attn_proj_kernel(n_ref, qkv_ref, wq_ref, wk_ref, w_ref, b_ref, x_ref, mod_ref, o_ref, *, heads, head_dim,
                      gate_col, s_valid, eps, qk_norm, rows):
    """Column tile j: for each group of rows, every head's attention through the output projection's column tile,
    gated, onto the residual x[:, tile]."""
    f32 = jnp.float32
    rows = _Rows(n_ref, **rows)
    dt = qkv_ref.dtype

    def body(g):
        def head(i, acc):  # a loop, not unrolled: Triton keeps one head's buffers, not all of them at once
            o = _head_attention(qkv_ref, wq_ref, wk_ref, rows, g, i, heads=heads, head_dim=head_dim,
                                s_valid=s_valid, eps=eps, qk_norm=qk_norm)
            return acc + jnp.dot(o, w_ref[pl.ds(i * head_dim, head_dim), :].astype(dt), preferred_element_type=f32)

        acc = jax.lax.fori_loop(0, heads, head, jnp.zeros((rows.lines, o_ref.shape[-1]), f32))
        y = _plus_bias(acc, b_ref, dt)
        _gated_residual(x_ref, mod_ref, o_ref, rows, g, y, gate_col=gate_col, s_valid=s_valid)

    rows.run(body)


def _linear_residual_kernel(n_ref, a_ref, w_ref, b_ref, x_ref, mod_ref, o_ref, *, k_step, gate_col, s_valid,
                            rows):
    """Column tile j: for each group of rows, x[:, tile] + gate * (a @ w[:, tile] + b)."""
    f32 = jnp.float32
    rows = _Rows(n_ref, **rows)
    dt, m = a_ref.dtype, rows.lines

    def body(g):
        def matmul(k, acc):
            a = a_ref[pl.ds(g * m, m), pl.ds(k * k_step, k_step)]
            return acc + jnp.dot(a, w_ref[pl.ds(k * k_step, k_step), :].astype(dt), preferred_element_type=f32)

        acc = jax.lax.fori_loop(0, a_ref.shape[-1] // k_step, matmul, jnp.zeros((m, o_ref.shape[-1]), f32))
        y = _plus_bias(acc, b_ref, dt)
        _gated_residual(x_ref, mod_ref, o_ref, rows, g, y, gate_col=gate_col, s_valid=s_valid)

    rows.run(body)


def _fit(n: int, tile: int, what: str) -> int:
    """The largest power of two <= tile that divides n (a tile of the kernels: Triton's blocks are powers of two)."""
    t = 1 << (int(tile).bit_length() - 1)
    while n % t:
        t //= 2
    if t < 16:
        raise ValueError(f"dit_block: the {what} {n} has no power-of-two tile >= 16 (Triton's dot needs 16)")
    return t


def _fit_tiles(cfg: DiTConfig, tiles: Tiles) -> Tiles:
    d, hidden = cfg.width, int(cfg.width * cfg.mlp_ratio)
    head_dim = d // cfg.heads
    if head_dim & (head_dim - 1) or head_dim < 16:
        raise ValueError(f"dit_block: head_dim {head_dim} must be a power of two >= 16 for the kernels")
    if tiles.group < 1 or tiles.group & (tiles.group - 1):
        raise ValueError(f"dit_block: Tiles.group {tiles.group} must be a power of two (rows per matmul tile)")
    return dataclasses.replace(tiles, qkv=_fit(3 * d, tiles.qkv, "qkv width"), proj=_fit(d, tiles.proj, "width"),
                               fc1=_fit(hidden, tiles.fc1, "mlp width"), fc2=_fit(d, tiles.fc2, "width"),
                               k_step=min(_fit(d, tiles.k_step, "width"), _fit(hidden, tiles.k_step, "mlp width")),
                               fc2_k_step=_fit(hidden, tiles.fc2_k_step or tiles.k_step, "mlp width"))


def pallas_blocks(h: Float[Array, "n s d"], mod: Float[Array, "L n 6d"], *leaves, cfg: DiTConfig,
                  max_rows: int | None = None, tiles: Tiles | None = None, interpret: bool = False):
    """The blocks as kernels on h -> [n, s, d] (interpret: Pallas' interpreter, any platform).

    A symbolic n (an export's 2 x batch) is padded to max_rows (required then); the kernels skip the rows past n.
    tiles: None takes cfg.block_tiles (over the defaults), or `TILES` when that is "".
    """
    from jax.experimental.pallas import triton as pltriton

    tiles = _fit_tiles(cfg, tiles or (tiles_of(cfg.block_tiles) if cfg.block_tiles else TILES))
    n, s, d = h.shape
    depth, per = mod.shape[0], len(LEAVES)
    if len(leaves) != depth * per:
        raise ValueError(f"dit_block: {len(leaves)} parameter arrays for {depth} blocks, expected {depth * per}")
    rows = n if isinstance(n, int) else max_rows
    if rows is None:
        raise ValueError("dit_block: the row count is symbolic (an export); the kernels need max_rows, the most "
                         "rows (2 x batch) the export serves")
    heads, hidden = cfg.heads, int(d * cfg.mlp_ratio)
    head_dim = d // heads
    dt = jnp.dtype(cfg.dtype)
    sp, group = padded_tokens(s), tiles.group
    rows = -(-rows // group) * group  # whole groups
    zero = jnp.zeros((), dt)
    # The tokens as a 2-D view [rows * sp, width]: a group of rows is m consecutive lines.
    x = jax.lax.pad(h.astype(dt), zero, ((0, rows - n, 0), (0, sp - s, 0), (0, 0, 0))).reshape(rows * sp, d)
    modp = jax.lax.pad(mod.astype(dt), zero, ((0, 0, 0), (0, rows - n, 0), (0, 0, 0)))
    n32 = jnp.asarray(n, jnp.int32)
    params = pltriton.CompilerParams(num_warps=tiles.num_warps, num_stages=tiles.num_stages)
    loop = tiles.row_loop
    where = dict(rows=dict(group=group, tokens=sp, loop=loop))
    # Every block holds all lines; a program indexes its group's (or loops over them). g: the grid's indices, the
    # last one the column tile (or head).
    spec = lambda shape, at: pl.BlockSpec(shape, lambda *g: at(g[-1]))  # noqa: E731
    full = lambda width: spec((rows * sp, width), lambda j: (0, 0))  # noqa: E731
    tile = lambda bn: spec((rows * sp, bn), lambda j: (0, j))  # noqa: E731
    cols = lambda k, bn: spec((k, bn), lambda j: (0, j))  # noqa: E731
    bias = lambda bn: spec((bn,), lambda j: (j,))  # noqa: E731
    vec = spec((head_dim,), lambda j: (0,))

    mods = spec((depth, rows, 6 * d), lambda j: (0, 0, 0))

    def call(kernel, name, n_out, bn, in_specs, *args):  # (info: the current layer's, set in the loop below)
        grid = (n_out // bn,) if loop else (rows // group, n_out // bn)
        return pl.pallas_call(
            kernel, out_shape=jax.ShapeDtypeStruct((rows * sp, n_out), dt), grid=grid,
            in_specs=[spec((2,), lambda j: (0,))] + in_specs, out_specs=tile(bn),
            compiler_params=params, interpret=interpret, name=name)(info, *args)

    for layer in range(depth):
        qkv_w, qkv_b, wq, wk, proj_w, proj_b, fc1_w, fc1_b, fc2_w, fc2_b = leaves[layer * per:(layer + 1) * per]
        info = jnp.stack([n32, jnp.int32(layer)])
        ln = functools.partial(_ln_linear_kernel, width=d, k_step=tiles.k_step, two_pass=cfg.norm_two_pass,
                               eps=LN_EPS, **where)
        att = dict(heads=heads, head_dim=head_dim, s_valid=s, eps=QK_EPS, qk_norm=cfg.qk_norm, **where)
        qkv = call(functools.partial(ln, shift_col=0, scale_col=d, gelu=False), "dit_block_qkv", 3 * d, tiles.qkv,
                   [full(d), mods, cols(d, tiles.qkv), bias(tiles.qkv)], x, modp, qkv_w, qkv_b)
        if tiles.fuse_attention:
            x = call(functools.partial(_attn_proj_kernel, gate_col=2 * d, **att), "dit_block_attn_proj", d,
                     tiles.proj, [full(3 * d), vec, vec, cols(d, tiles.proj), bias(tiles.proj), tile(tiles.proj),
                                  mods], qkv, wq, wk, proj_w, proj_b, x, modp)
        else:
            a = call(functools.partial(_attention_kernel, **att), "dit_block_attn", d, head_dim,
                     [full(3 * d), vec, vec], qkv, wq, wk)
            x = call(functools.partial(_linear_residual_kernel, k_step=_fit(d, tiles.k_step, "width"),
                                       gate_col=2 * d, s_valid=s, **where), "dit_block_proj", d, tiles.proj,
                     [full(d), cols(d, tiles.proj), bias(tiles.proj), tile(tiles.proj), mods],
                     a, proj_w, proj_b, x, modp)
        y = call(functools.partial(ln, shift_col=3 * d, scale_col=4 * d, gelu=True), "dit_block_fc1", hidden,
                 tiles.fc1, [full(d), mods, cols(d, tiles.fc1), bias(tiles.fc1)], x, modp, fc1_w, fc1_b)
        x = call(functools.partial(_linear_residual_kernel, k_step=tiles.fc2_k_step, gate_col=5 * d, s_valid=s,
                                   **where), "dit_block_fc2", d, tiles.fc2,
                 [full(hidden), cols(hidden, tiles.fc2), bias(tiles.fc2), tile(tiles.fc2), mods],
                 y, fc2_w, fc2_b, x, modp)
    out = jax.lax.slice_in_dim(jax.lax.slice_in_dim(x.reshape(rows, sp, d), 0, n, axis=0), 0, s, axis=1)
    return out.astype(h.dtype)


# ---- the primitive: the kernels on CUDA, the caller's XLA path on every other platform --------------------------

blocks_p = Primitive("dit_blocks")


def _abstract(h, mod, *leaves, cfg, max_rows, interpret, xla):
    return ShapedArray(h.shape, h.dtype)


def _xla(h, mod, *leaves, cfg, max_rows, interpret, xla):
    if interpret:
        return pallas_blocks(h, mod, *leaves, cfg=cfg, max_rows=max_rows, interpret=True)
    return xla(h, mod, block_trees(leaves), cfg)


def _cuda(h, mod, *leaves, cfg, max_rows, interpret, xla):
    return pallas_blocks(h, mod, *leaves, cfg=cfg, max_rows=max_rows, interpret=interpret)


# No differentiation rule: jax.grad through it raises "Differentiation rule for 'dit_blocks' not implemented".
blocks_p.def_impl(_xla)
blocks_p.def_abstract_eval(_abstract)
mlir.register_lowering(blocks_p, mlir.lower_fun(_xla, multiple_results=False))
mlir.register_lowering(blocks_p, mlir.lower_fun(_cuda, multiple_results=False), platform="cuda")


def blocks(h: Float[Array, "n s d"], mod: Float[Array, "L n 6d"], layers: list[dict], cfg: DiTConfig,
           max_rows: int | None = None, *, xla) -> Float[Array, "n s d"]:
    """All L DiT blocks of one sampler step on the tokens h, given each block's adaLN output mod[l] and param tree
    layers[l] (a DiTBlock's params; adaLN not read): the fused kernels on CUDA (a symbolic n padded to max_rows),
    `xla(h, mod, layers, cfg)` elsewhere."""
    if len(layers) != mod.shape[0]:
        raise ValueError(f"dit_block: {len(layers)} param trees for {mod.shape[0]} blocks of adaLN outputs")
    leaves = [tree[m][k] for tree in layers for m, k in LEAVES]
    cfg = dataclasses.replace(cfg, scan_layers=False, scan_unroll=1, remat_policy="none")  # what the kernels read
    return blocks_p.bind(h, mod, *leaves, cfg=cfg, max_rows=None if max_rows is None else int(max_rows),
                         interpret=bool(INTERPRET), xla=xla)
