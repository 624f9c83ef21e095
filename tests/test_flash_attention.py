"""The fused soft-capped attention kernels (Pallas) against the einsum attention: values, gradients, lowering."""
from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cpu_devices import env_with_cpu_devices
from jaxpr_walk import all_eqns
from wh0_jax import paligemma, policy, remat
from wh0_jax.kernels import flash_attention
from wh0_jax.configs import get

SMALL = flash_attention.Blocks(q=16, k=16, q_bwd=16, k_bwd=16)


def _qkv(b, t, n, kv, h, seed=0, scale=3.0):
    rng = np.random.default_rng(seed)
    q = jnp.asarray(rng.normal(0, scale, (b, t, n, h)), jnp.float32)
    k = jnp.asarray(rng.normal(0, scale, (b, t, kv, h)), jnp.float32)
    v = jnp.asarray(rng.normal(0, 1, (b, t, kv, h)), jnp.float32)
    return q, k, v


@pytest.mark.parametrize("softcap,blocks", [(5.0, SMALL), (None, flash_attention.Blocks(32, 16, 16, 32)),
                                            (5.0, dataclasses.replace(SMALL, gqa=1)),
                                            (5.0, dataclasses.replace(SMALL, gqa=2)),
                                            (5.0, dataclasses.replace(SMALL, ragged=1, gqa=1)),
                                            (5.0, dataclasses.replace(SMALL, bwd=1)),
                                            (5.0, dataclasses.replace(SMALL, bwd=2, ragged=1)),
                                            (None, flash_attention.Blocks(32, 16, 16, 32, bwd=1, ragged=1)),
                                            (5.0, dataclasses.replace(SMALL, bwd=2, ragged=1, gqa=2)),
                                            (5.0, dataclasses.replace(SMALL, bwd=3)),
                                            (5.0, flash_attention.Blocks(32, 16, 16, 32, bwd=3, ragged=1))])
def test_kernels_equal_einsum_attention(softcap, blocks):
    """Output and dq, dk, dv of the kernels (Pallas interpreter) equal the einsum path's on the valid rows:
    grouped kv heads, logits large enough that the soft-cap bends them, padded keys, lengths not a block multiple;
    each backward (`Blocks.bwd`), on padded inputs and on ragged ones (the kernels masking the sequence's end, where
    the interpreter fills blocks past an array's end with NaN: an unmasked read there would show)."""
    b, t, n, kv, h = 2, 37, 4, 2, 32
    q, k, v = _qkv(b, t, n, kv, h)
    valid = jnp.arange(t)[None] < jnp.array([[30], [37]])
    mask = valid[:, None, :] & valid[:, :, None]
    kw = dict(scale=h ** -0.5, softcap=softcap)
    rows = valid[:, :, None, None]
    w = jnp.asarray(np.random.default_rng(1).normal(0, 1, q.shape), jnp.float32) * rows

    def ref(q, k, v):
        return paligemma._dot_attention(q, k, v, mask, impl="einsum", **kw)

    def flash(q, k, v):
        return flash_attention.attention(q, k, v, valid, blocks=blocks, interpret=True, **kw)

    # Both in float32, with logits up to ~40 here (a float32 step there is 4e-6): on some CPUs the einsum path itself
    # is 7e-6 off a float64 softmax in the outputs, ~2e-5 in the gradients, and the kernels differ from it by as
    # much. A wrong mask, scale or cap moves them by more than 1e-2.
    np.testing.assert_allclose(np.asarray(flash(q, k, v) * rows), np.asarray(ref(q, k, v) * rows), rtol=1e-5,
                               atol=3e-5)
    g_ref = jax.grad(lambda *a: jnp.sum(ref(*a) * w), argnums=(0, 1, 2))(q, k, v)
    g_flash = jax.grad(lambda *a: jnp.sum(flash(*a) * w), argnums=(0, 1, 2))(q, k, v)
    for name, a, c in zip("qkv", g_flash, g_ref):
        assert float(jnp.abs(c).max()) > 0.1, name
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=6e-5, err_msg=f"d{name}")
    if softcap is not None:  # the cap is active: without it the output differs
        uncapped = flash_attention.attention(q, k, v, valid, scale=h ** -0.5, softcap=None, blocks=blocks,
                                             interpret=True)
        assert float(jnp.abs((uncapped - ref(q, k, v)) * rows).max()) > 1e-2


def test_policy_with_pallas_attention_is_the_same_function(monkeypatch):
    """attn_impl='pallas' in the tiny policy: the same cognition feature and the same backbone gradients as einsum
    (the decoder's layers on the kernels, the one-query last layer and the vision tower on einsum)."""
    monkeypatch.setattr(flash_attention, "INTERPRET_OFF_GPU", True)
    cfg = get("tiny").policy
    cfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, remat_policy="dots_with_no_batch_dims_saveable"))
    fcfg = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, attn_impl="pallas",
                                                                 attn_blocks=(16, 16, 16, 16, 4, 2)))
    params = policy.init(cfg, jax.random.key(0))
    obs = policy.example_batch(cfg, 2, jax.random.key(1), prompt_len=14)
    obs["token_mask"] = obs["token_mask"].at[1, 9:].set(False)
    assert cfg.backbone.num_patches + 14 + 2 >= paligemma._FLASH_MIN_QUERIES
    w = jax.random.normal(jax.random.key(2), (2, cfg.backbone.width))

    f = jax.jit(lambda p: policy.cognition(p, fcfg, obs))(params)
    np.testing.assert_allclose(np.asarray(f), np.asarray(policy.cognition(params, cfg, obs)), rtol=1e-5, atol=1e-5)
    g_flash = jax.jit(jax.grad(lambda bb: jnp.sum(policy.cognition({**params, "backbone": bb}, fcfg, obs) * w)))(
        params["backbone"])
    g_ref = jax.grad(lambda bb: jnp.sum(policy.cognition({**params, "backbone": bb}, cfg, obs) * w))(
        params["backbone"])
    for (path, a), c in zip(jax.tree_util.tree_leaves_with_path(g_flash), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=1e-5,
                                   err_msg=jax.tree_util.keystr(path))
    assert float(jnp.abs(g_ref["llm"]["layers"]["q"]["kernel"][0]).max()) > 0  # a layer on the kernels


def test_vision_tower_on_the_flash_kernels_is_the_same_function(monkeypatch):
    """vision_attn_impl='pallas': the tower's attention on the flash kernels (all keys valid, no soft-cap), its head
    dim 24 padded with zeros to 32: the same cognition feature as the einsum path."""
    monkeypatch.setattr(flash_attention, "INTERPRET_OFF_GPU", True)
    cfg = get("tiny").policy
    bb = dataclasses.replace(cfg.backbone, image_size=56, vision_width=48, vision_heads=2)  # 16 patches, head dim 24
    cfg = dataclasses.replace(cfg, backbone=bb)
    fcfg = dataclasses.replace(cfg, backbone=dataclasses.replace(bb, vision_attn_impl="pallas",
                                                                 attn_blocks=(16, 16, 16, 16, 4, 2)))
    assert bb.num_patches >= paligemma._FLASH_MIN_QUERIES and bb.vision_head_dim == 24
    params = policy.init(cfg, jax.random.key(0))
    obs = policy.example_batch(cfg, 2, jax.random.key(1), prompt_len=6)
    run = lambda c: jax.jit(lambda p: policy.cognition(p, c, obs))  # noqa: E731
    assert "pallas_call" in str(jax.make_jaxpr(lambda p: policy.cognition(p, fcfg, obs))(params))
    assert "pallas_call" not in str(jax.make_jaxpr(lambda p: policy.cognition(p, cfg, obs))(params))
    want = np.asarray(run(cfg)(params))
    np.testing.assert_allclose(np.asarray(run(fcfg)(params)), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def test_export_of_a_pallas_config_uses_the_einsum_path(monkeypatch):
    """A run trained with attn_impl='pallas' exports (cpu and cuda) without the Triton calls, which have no
    serialisation guarantee (nor a symbolic batch): the exported function takes the einsum path, the same
    function."""
    from wh0_jax.configs import base
    from wh0_jax.infer import export

    cfg = base.override(get("tiny"), {"policy.backbone.attn_impl": "pallas", "data.prompt_len": 14})
    params = policy.init(cfg.policy, jax.random.key(0))
    # Traced as on a GPU host, where the layers would otherwise take the Triton kernels (and the export fail).
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    exp, _ = export.build(cfg, params, platforms=("cpu", "cuda"), unroll=False)
    assert "xla.gpu.triton" not in exp.mlir_module()
    assert export.portable_config(cfg).policy.backbone.attn_impl == "einsum"


@pytest.mark.parametrize("gqa,bwd,ragged", [(0, 0, 0), (1, 0, 1), (1, 1, 1), (1, 2, 1), (1, 3, 1)])
def test_kernels_lower_for_the_gpu(gqa, bwd, ragged):
    """The forward and backward kernels lower to Triton for CUDA (checked here without a GPU) at the 3B model's
    attention shape in bf16: three fused calls (gqa=1: the dk/dv kernel per kv head), or two with the tiles'
    backward (bwd 1: dq and the tiles in one kernel, 2: the tiles alone, dk, dv and dq as GEMMs; 3: as 1, dk and
    dv from the tiles in a third kernel); ragged: no pad around them."""
    b, t, n, kv, h = 2, 290, 8, 4, 256
    q = jax.ShapeDtypeStruct((b, t, n, h), jnp.bfloat16)
    k = jax.ShapeDtypeStruct((b, t, kv, h), jnp.bfloat16)
    valid = jax.ShapeDtypeStruct((b, t), jnp.bool_)

    def grads(q, k, v, valid):
        f = lambda q, k, v: flash_attention.attention(q, k, v, valid, scale=h ** -0.5, softcap=50.0,
                                                      blocks=flash_attention.Blocks(gqa=gqa, bwd=bwd, ragged=ragged))
        return jax.grad(lambda *a: f(*a).astype(jnp.float32).sum(), argnums=(0, 1, 2))(q, k, v)

    exp = jax.export.export(jax.jit(grads), platforms=["cuda"],
                            disabled_checks=[jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")])
    text = exp(q, k, k, valid).mlir_module()
    dkv = "flash_attention_dkv_grouped" if gqa else "flash_attention_dkv"
    names = {0: (dkv, "flash_attention_dq"), 1: ("flash_attention_dq_tiles",), 2: ("flash_attention_tiles",),
             3: ("flash_attention_dq_tiles", "flash_attention_dkv_tiles")}[bwd]
    found = set(re.findall(r'name = "(flash_attention\w*)"', text))
    assert found == {"flash_attention_fwd", *names}, found
    assert ("stablehlo.pad" in text) == (not ragged)


SHARDED_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from wh0_jax import configs, policy, sharding
    from wh0_jax.kernels import flash_attention
    from wh0_jax.train.step import create_state, jit_train_step
    assert len(jax.devices()) == 8
    mesh = sharding.make_mesh(2, 4)
    rng = np.random.default_rng(0)
    b, t, n, kv, h = 8, 24, 4, 2, 16
    q = jnp.asarray(rng.normal(0, 2, (b, t, n, h)), jnp.float32)
    k = jnp.asarray(rng.normal(0, 2, (b, t, kv, h)), jnp.float32)
    v = jnp.asarray(rng.normal(0, 1, (b, t, kv, h)), jnp.float32)
    valid = jnp.arange(t)[None] < jnp.asarray(rng.integers(10, t + 1, (b, 1)))
    blocks = flash_attention.Blocks(16, 16, 16, 16)
    f = lambda q, k, v, m: jnp.sum(flash_attention.attention(q, k, v, m, scale=0.25, softcap=5.0, blocks=blocks,
                                                             interpret=True) ** 2)
    grads = lambda *a: jax.value_and_grad(f, argnums=(0, 1, 2))(*a)

    def sharded(*a):
        with flash_attention.batch_sharded(mesh, sharding.BATCH_AXES):
            return grads(*a)

    args = [jax.device_put(x, sharding.batch_sharding(mesh, x.ndim)) for x in (q, k, v, valid)]
    # In the context the kernels run on each device's batch row (a manual computation on [1, ...] blocks), and
    # give the unsharded value and gradients; outside it XLA places them.
    text = jax.jit(sharded).lower(*args).as_text()
    assert "manual_computation" in text and "tensor<1x24x4x16xf32>" in text
    assert "manual_computation" not in jax.jit(grads).lower(*args).as_text()
    (val, g), (val0, g0) = jax.jit(sharded)(*args), grads(q, k, v, valid)
    assert abs(float(val) - float(val0)) < 1e-4 * abs(float(val0)), (val, val0)
    for a, c in zip(g, g0):
        assert float(jnp.abs(a - c).max()) < 1e-4 * float(jnp.abs(c).max())
    # The RMSNorm's backward kernel too: per batch shard in the context, the unsharded gradients.
    from wh0_jax.kernels import rms_norm
    rms_norm.INTERPRET_OFF_GPU = True
    x = jnp.asarray(rng.normal(0, 2, (b, t, 48)), jnp.float32)
    w = jnp.asarray(rng.normal(0, 0.3, (48,)), jnp.float32)
    nl = lambda x, w: sum(jnp.sum(jnp.sin(y)) for y in rms_norm.rms_norm(x, w, 1e-6, outputs=2, passthrough=True,
                                                                         impl="pallas"))
    ngrads = lambda x, w: jax.grad(nl, argnums=(0, 1))(x, w)

    def nsharded(x, w):
        with flash_attention.batch_sharded(mesh, sharding.BATCH_AXES):
            return ngrads(x, w)

    xs = jax.device_put(x, sharding.batch_sharding(mesh, 3))
    text = jax.jit(nsharded).lower(xs, w).as_text()
    assert "manual_computation" in text and "tensor<1x24x48xf32>" in text
    for a, c in zip(jax.jit(nsharded)(xs, w), ngrads(x, w)):
        assert float(jnp.abs(a - c).max()) < 1e-4 * float(jnp.abs(c).max())
    # The train step enters the context: a Pallas config's decoder layers (attention and norms) run per shard on
    # the 2 x 4 mesh.
    flash_attention.INTERPRET_OFF_GPU = True
    cfg = configs.override(configs.get("tiny"), {"data.batch_size": 8, "data.prompt_len": 14,
                                                 "policy.backbone.attn_impl": "pallas",
                                                 "policy.backbone.norm_impl": "pallas",
                                                 "policy.backbone.attn_blocks": (16, 16, 16, 16, 4, 2)})
    batch = jax.device_get(policy.example_batch(cfg.policy, 8, jax.random.PRNGKey(3), prompt_len=14))
    state, shard = create_state(cfg, mesh, jax.random.PRNGKey(0))
    text = jit_train_step(cfg, mesh, shard, batch).lower(state, sharding.global_batch(mesh, batch)).as_text()
    assert "manual_computation" in text
    print("OK")
""")


def test_kernels_run_per_batch_shard_under_a_mesh():
    """XLA does not partition a pallas_call: inside `batch_sharded` (which the train step enters) the kernels run
    on each device's batch shard through shard_map, with the unsharded results (8 CPU devices, interpreter)."""
    env = env_with_cpu_devices(8)
    r = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]


def test_bad_shapes_and_blocks_are_refused():
    q, k, v = _qkv(1, 20, 4, 2, 32)
    valid = jnp.ones((1, 20), bool)
    with pytest.raises(ValueError, match="power of two"):
        flash_attention.Blocks(q=24)
    with pytest.raises(ValueError, match="warps_bwd=3"):
        flash_attention.Blocks(warps_bwd=3)
    with pytest.raises(ValueError, match="stages=0"):
        flash_attention.Blocks(stages=0)
    b = flash_attention.Blocks(64, 64, 32, 32, 8, 2, 1, 4, 1)
    assert b.spec() == "64,64,32,32,8,2,1,4,1" and flash_attention.Blocks(*map(int, b.spec().split(","))) == b
    assert (b.backward().warps, b.backward().stages) == (4, 1) and flash_attention.Blocks(gqa=2).spec().count(",") == 6
    b = flash_attention.Blocks(64, 64, 64, 64, 4, 2, 1, 0, 0, 2, 1)
    assert b.spec() == "64,64,64,64,4,2,1,0,0,2,1" and flash_attention.Blocks(*map(int, b.spec().split(","))) == b
    with pytest.raises(ValueError, match="bwd=4"):
        flash_attention.Blocks(bwd=4)
    with pytest.raises(ValueError, match="ragged=2"):
        flash_attention.Blocks(ragged=2)
    with pytest.raises(ValueError, match="kv_valid"):
        flash_attention.attention(q, k, v, valid[:, :10], scale=1.0, softcap=None, interpret=True)
    with pytest.raises(ValueError, match="multiple of kv"):
        flash_attention.attention(q, k[:, :, :1].repeat(3, 2), v[:, :, :1].repeat(3, 2), valid, scale=1.0,
                                  softcap=None, interpret=True)
    params = paligemma.init_params(get("tiny").policy.backbone, jax.random.key(0))
    cfg = dataclasses.replace(get("tiny").policy.backbone, attn_impl="pallas", sliding_window=4)
    pix = jnp.zeros((1, cfg.image_size, cfg.image_size, 3))
    tok, m = jnp.ones((1, 14), jnp.int32), jnp.ones((1, 14), bool)
    with pytest.raises(ValueError, match="sliding window"):
        paligemma.encode(params, cfg, pix, tok, m)


def _pallas_calls(jaxpr, found):
    found += [str(e.params.get("name", e.params.get("name_and_src_info", ""))).split()[0]
              for e in all_eqns(jaxpr) if e.primitive.name == "pallas_call"]
    return found


@pytest.mark.parametrize("policy_name,forward_calls,bwd", [("dots_with_no_batch_dims_saveable", 2, 0),
                                                           ("dots_with_no_batch_dims_and_flash", 1, 0),
                                                           ("dots_with_no_batch_dims_and_flash", 1, 1),
                                                           ("projections_and_flash", 1, 1),
                                                           ("projections_and_flash", 1, 3)])
def test_remat_policy_keeps_the_forward_kernel_outputs(policy_name, forward_calls, bwd):
    """Under a remat'd layer the dots policy runs the forward kernel again in the backward; the "_and_flash"
    policy keeps its outputs, so the gradient has one forward and the backward's kernels (dk/dv and dq; bwd 1 on
    ragged inputs, the one dq-and-tiles kernel; bwd 3, the configs' default, that and the dk/dv-from-tiles
    kernel), and the same values."""
    q, k, v = _qkv(1, 30, 2, 1, 16)
    valid = jnp.ones((1, 30), bool)
    w = jnp.asarray(np.random.default_rng(2).normal(0, 0.3, (16, 16)), jnp.float32)
    blocks = dataclasses.replace(SMALL, bwd=bwd, ragged=int(bwd > 0))

    def layer(x):
        o = flash_attention.attention(x @ w, k, v, valid, scale=0.25, softcap=5.0, blocks=blocks, interpret=True)
        return jnp.sin(o) @ w

    grad = jax.grad(lambda x: jax.checkpoint(layer, policy=remat.remat_policy(policy_name))(x).sum())
    calls = _pallas_calls(jax.make_jaxpr(grad)(q).jaxpr, [])
    backward = {0: ["flash_attention_dkv", "flash_attention_dq"], 1: ["flash_attention_dq_tiles"],
                3: ["flash_attention_dq_tiles", "flash_attention_dkv_tiles"]}[bwd]
    assert sorted(calls) == sorted(["flash_attention_fwd"] * forward_calls + backward), calls
    np.testing.assert_allclose(np.asarray(grad(q)), np.asarray(jax.grad(lambda x: layer(x).sum())(q)),
                               rtol=1e-5, atol=1e-6)
