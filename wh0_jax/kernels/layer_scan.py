"""A layer stack's scan whose backward keeps its residuals in buffers it allocates, not zero-filled ones.

`lax.scan` under reverse-mode AD stacks each iteration's residuals (what the remat policy saves) into buffers
of [length, ...], and the stacked gradient of the scanned inputs into others; it creates every one of them
filled with zeros before the loop overwrites each slot. For a decoder that saves its matmul outputs, that zero
fill is as large as the residuals themselves: about 27 GB a step for PaliGemma2-3B at batch 64 (its cost in the
step: bench/RESULTS.md, "Step options"). `scan_layers` is the same function with its own gradient
(`jax.custom_vjp`): its forward allocates those buffers uninitialised (`lax.empty`) and writes one slot per
layer, and its backward writes the gradient of each layer's slice the same way. Every slot is written, so no
value of the uninitialised memory is ever read. Under a mesh of several devices (the train step's
`flash_attention.batch_sharded` context, or more than one device in the process when there is none) the buffers
are zeros as lax.scan's: how XLA partitions an uninitialised buffer across devices is not established here, and a
replicated one would cost each device the whole batch's residuals.

The residuals are those of `jax.vjp` of one layer (so the layer's `jax.checkpoint` policy decides them, as for
`lax.scan`). A residual that is the layer's slice of `xs` (its weights, which the backward needs for the input
gradients) or one of `consts` is not stacked: the backward takes it from `xs` or `consts` again. Any other
residual is stacked, loop-invariant or not, so a layer should take what does not change from layer to layer
(RoPE tables, masks) through `consts` rather than compute it.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from wh0_jax.kernels import flash_attention


@jax.tree_util.register_static
class _Layout:
    """Static (not traced) description of one layer's residuals: the VJP's tree, and where each leaf comes from:
    ("res", j) the j-th stacked buffer, ("xs", k) the k-th leaf of the layer's slice of xs, ("const", k)."""

    def __init__(self, treedef, roles):
        self.treedef, self.roles = treedef, tuple(roles)


def _roles(leaves, xs_leaves, const_leaves):
    """Each residual leaf's source by identity (a tracer handed through unchanged is the same object)."""
    ids = {id(a): ("xs", k) for k, a in enumerate(xs_leaves)}
    ids.update({id(a): ("const", k) for k, a in enumerate(const_leaves)})
    roles, j = [], 0
    for a in leaves:
        r = ids.get(id(a))
        if r is None:
            r, j = ("res", j), j + 1
        roles.append(r)
    return roles


def _single_device() -> bool:
    ctx = flash_attention.batch_mesh()
    return ctx[0].size == 1 if ctx is not None else jax.device_count() == 1


def _buffer(shape, dtype):
    """An array of `shape` every slot of which the loop writes: uninitialised on one device, zeros on several."""
    return lax.empty(shape, dtype) if _single_device() else jnp.zeros(shape, dtype)


def _slice(xs, i):
    return jax.tree.map(lambda a: lax.dynamic_index_in_dim(a, i, 0, keepdims=False), xs)


def _layer_vjp(f, carry, x, consts):
    """f's output at (carry, x) and its VJP's residual leaves with their roles."""
    out, vjp = jax.vjp(lambda c, xi: f(c, xi, consts), carry, x)
    leaves, treedef = jax.tree.flatten(vjp)
    roles = _roles(leaves, jax.tree.leaves(x), jax.tree.leaves(consts))
    return out, [a for a, r in zip(leaves, roles) if r[0] == "res"], _Layout(treedef, roles)


def _length(xs) -> int:
    lengths = {a.shape[0] for a in jax.tree.leaves(xs)}
    if len(lengths) != 1:
        raise ValueError(f"scan_layers: every xs leaf needs the same leading (layer) axis, got {sorted(lengths)}")
    return lengths.pop()


def _is_float(a) -> bool:
    return jnp.issubdtype(a.dtype, jnp.inexact)


def scan_layers(f, carry, xs, consts=()):
    """`lax.scan(lambda c, x: (f(c, x, consts), None), carry, xs)[0]`: `f(carry, x_i, consts) -> carry` over
    the leading axis of `xs`, with the gradient described above. Gradients flow to `carry` and to the float
    leaves of `xs`; `consts` get none (masks, positions, tables: wrap `f` in `jax.checkpoint` for a remat
    policy, as for lax.scan)."""
    return _scan(f, carry, xs, consts)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def _scan(f, carry, xs, consts):
    return lax.scan(lambda c, x: (f(c, x, consts), None), carry, xs)[0]


def _scan_fwd(f, carry, xs, consts):
    n = _length(xs)
    # One layer traced abstractly for the buffers' shapes (the loop's own trace below must agree with it).
    _, res0, layout0 = jax.eval_shape(lambda c, x: _layer_vjp(f, c, x, consts), carry, _slice(xs, 0))
    bufs = [_buffer((n, *a.shape), a.dtype) for a in res0]
    layouts = []

    # The slot index is scanned over, not the loop's counter: with an offset XLA reads as the counter's, it
    # copies each residual into its slot with a device memcpy, slower on a GPU than the copy kernel it emits here.
    def body(state, i):
        c, bufs = state
        out, res, layout = _layer_vjp(f, c, _slice(xs, i), consts)
        if layout.roles != layout0.roles or [(a.shape, a.dtype) for a in res] != [(a.shape, a.dtype) for a in res0]:
            raise AssertionError("scan_layers: the layer's residuals differ between two traces of it")
        layouts.append(layout)
        return (out, [lax.dynamic_update_index_in_dim(b, a, i, 0) for b, a in zip(bufs, res)]), None

    (out, bufs), _ = lax.scan(body, (carry, bufs), jnp.arange(n))
    return out, (bufs, xs, consts, layouts[-1])


def _scan_bwd(f, saved, g):
    bufs, xs, consts, layout = saved
    xs_leaves, xs_tree = jax.tree.flatten(xs)
    const_leaves = jax.tree.leaves(consts)
    grads = [_buffer(a.shape, a.dtype) if _is_float(a) else None for a in xs_leaves]

    def body(state, i):
        g, grads = state
        src = {"res": _slice(bufs, i), "xs": _slice(xs_leaves, i), "const": const_leaves}
        vjp = jax.tree.unflatten(layout.treedef, [src[kind][k] for kind, k in layout.roles])
        g, gx = vjp(g)
        grads = [None if acc is None else lax.dynamic_update_index_in_dim(acc, d.astype(acc.dtype), i, 0)
                 for acc, d in zip(grads, jax.tree.leaves(gx))]
        return (g, grads), None

    (g, grads), _ = lax.scan(body, (g, grads), jnp.arange(_length(xs)), reverse=True)
    return g, jax.tree.unflatten(xs_tree, grads), jax.tree.map(lambda _: None, consts)


_scan.defvjp(_scan_fwd, _scan_bwd)
