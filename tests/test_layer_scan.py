"""`layer_scan.scan_layers`: lax.scan's function and gradient, with residual buffers it allocates itself."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxpr_walk import all_eqns
from wh0_jax import policy
from wh0_jax.kernels import flash_attention, layer_scan
from wh0_jax.configs import get

L = 5


def _layer(c, x, k):
    """A layer with a weight cast, a per-layer flag, a const table, a matmul kept by the policy and one not."""
    h = jnp.tanh(c @ x["w"].astype(jnp.bfloat16).astype(jnp.float32)) * k[0]
    h = jnp.where(x["flag"], h, -h)
    return c + jnp.sin(h) @ x["v"]


def _inputs():
    r = np.random.default_rng(0)
    xs = {"w": jnp.asarray(r.standard_normal((L, 3, 6)), jnp.float32),
          "v": jnp.asarray(0.3 * r.standard_normal((L, 6, 3)), jnp.float32)}
    c = jnp.asarray(r.standard_normal((4, 3)), jnp.float32)
    consts = (jnp.asarray(r.uniform(0.5, 1.0, (4, 6)), jnp.float32), None, jnp.ones(3, bool))
    return c, xs, consts, jnp.arange(L) % 2 == 0


@pytest.mark.parametrize("policy_name", [None, "dots_with_no_batch_dims_saveable", "nothing_saveable"])
def test_same_values_and_gradients_as_lax_scan(policy_name):
    f = _layer if policy_name is None else jax.checkpoint(
        _layer, policy=getattr(jax.checkpoint_policies, policy_name))
    c, xs, consts, flag = _inputs()

    def ref(c, xs):
        return lax.scan(lambda c, x: (f(c, x, consts), None), c, dict(xs, flag=flag))[0]

    def ours(c, xs):
        return layer_scan.scan_layers(f, c, dict(xs, flag=flag), consts)

    loss = lambda fn: lambda c, xs: jnp.sum(fn(c, xs) ** 2)
    (va, ga), (vb, gb) = (jax.jit(jax.value_and_grad(loss(fn), argnums=(0, 1)))(c, xs) for fn in (ref, ours))
    assert float(va) > 0
    np.testing.assert_allclose(vb, va, rtol=1e-6)
    assert all(float(jnp.abs(g).max()) > 1e-3 for g in jax.tree.leaves(ga))  # every input gets a real gradient
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)


def test_stacks_computed_residuals_only():
    """The weights, the flag and the const are taken again in the backward, not stacked; the layer's input and
    the matmul output the policy keeps are the stacked residuals, in buffers of [L, ...] from lax.empty."""
    f = jax.checkpoint(_layer, policy=jax.checkpoint_policies.dots_with_no_batch_dims_saveable)
    c, xs, consts, flag = _inputs()
    x0 = jax.tree.map(lambda a: a[0], dict(xs, flag=flag))
    _, res, layout = jax.eval_shape(lambda c, x: layer_scan._layer_vjp(f, c, x, consts), c, x0)
    assert sorted(a.shape for a in res) == [(4, 3), (4, 6)]
    assert {r for r in layout.roles if r[0] != "res"} == {("xs", 0), ("xs", 1), ("xs", 2), ("const", 0)}
    jaxpr = jax.make_jaxpr(jax.grad(lambda c, xs: jnp.sum(layer_scan.scan_layers(f, c, dict(xs, flag=flag),
                                                                                  consts))))(c, xs)
    empties = sorted(e.params["shape"] for e in all_eqns(jaxpr.jaxpr) if e.primitive.name == "empty")
    # two residual buffers, and the gradients of w and v
    assert empties == sorted([(L, 4, 3), (L, 4, 6), (L, 3, 6), (L, 6, 3)])


def test_zero_filled_under_a_mesh_of_several_devices():
    """Under the train step's batch-sharded context of a mesh of several devices the buffers are zeros (lax.scan's
    way, whose partitioning is settled); on a one-device mesh they are uninitialised. The same gradient."""
    c, xs, consts, flag = _inputs()

    class TwoDevices:  # what the context holds that the scan reads: the mesh's size
        size = 2

    one = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("data",))
    for mesh, uninitialised in ((TwoDevices(), False), (one, True)):
        # a fresh layer function each time, as each trace of the decoder makes (traces are cached per function)
        f = jax.checkpoint(lambda c, x, k: _layer(c, x, k), policy=jax.checkpoint_policies.nothing_saveable)
        grad = jax.grad(lambda c: jnp.sum(layer_scan.scan_layers(f, c, dict(xs, flag=flag), consts) ** 2))
        with flash_attention.batch_sharded(mesh, ("data",)):
            jaxpr = jax.make_jaxpr(grad)(c)
            got = grad(c)
        assert any(e.primitive.name == "empty" for e in all_eqns(jaxpr.jaxpr)) == uninitialised
        want = jax.grad(lambda c: jnp.sum(lax.scan(lambda c, x: (f(c, x, consts), None), c,
                                                   dict(xs, flag=flag))[0] ** 2))(c)
        np.testing.assert_allclose(got, want, rtol=1e-5)  # two programs: float32 sums in another order


def test_needs_one_layer_axis():
    c, xs, consts, _ = _inputs()
    with pytest.raises(ValueError, match="leading"):
        layer_scan.scan_layers(_layer, c, dict(xs, flag=jnp.zeros(L + 1, bool)), consts)


@pytest.mark.parametrize("remat", ["none", "projections_and_flash"])
def test_policy_loss_and_gradients_match_lax_scan(remat):
    """The tiny policy's loss and every gradient are the same with either scan over the decoder layers
    (float32; the training path: the last layer on the cognition position only)."""
    base = get("tiny").policy
    bb = dataclasses.replace(base.backbone, dtype="float32", remat_policy=remat, scan_impl="lax")
    lax_cfg = dataclasses.replace(base, backbone=bb, dit=dataclasses.replace(base.dit, dtype="float32"))
    assert lax_cfg.cognition_only_last_layer
    buf_cfg = dataclasses.replace(lax_cfg, backbone=dataclasses.replace(bb, scan_impl="buffers"))
    params = jax.tree.map(lambda a: a + 0.02 if not np.any(a) else a, policy.init(lax_cfg, jax.random.key(0)))
    batch = policy.example_batch(lax_cfg, 2, jax.random.key(1))
    with jax.default_matmul_precision("highest"):
        out = [jax.jit(jax.value_and_grad(lambda p, c=c: policy.loss(p, c, batch, jax.random.key(2))[0]))(params)
               for c in (lax_cfg, buf_cfg)]
        jaxpr = jax.make_jaxpr(jax.grad(lambda p: policy.loss(p, buf_cfg, batch, jax.random.key(2))[0]))(params)
    (la, ga), (lb, gb) = out
    np.testing.assert_allclose(lb, la, rtol=1e-6)
    llm = [g for g in jax.tree.leaves(ga["backbone"]["llm"])]
    assert any(float(jnp.abs(g).max()) > 1e-4 for g in llm)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-7)
    # The decoder's stacked weights are sliced again in the backward, never copied into residual buffers: every
    # buffer from lax.empty of a weight's shape is its gradient's, one per stacked decoder leaf.
    n = buf_cfg.backbone.depth - 1
    stacked = jax.tree.leaves(params["backbone"]["llm"]["layers"])
    weight_shapes = sorted((n, *a.shape[1:]) for a in stacked)
    empties = [tuple(e.params["shape"]) for e in all_eqns(jaxpr.jaxpr) if e.primitive.name == "empty"]
    assert sorted(s for s in empties if s in weight_shapes) == weight_shapes
