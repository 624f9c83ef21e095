"""The DiT's fused blocks (`dit_block`): the kernels (Pallas' interpreter) compute the flax blocks, padded symbolic
rows included; the primitive lowers to four Triton kernels a block for CUDA and to XLA's path for the CPU in one
multi-platform export; the sampler with attn_impl="block" samples what "reduce" samples; it has no gradient."""
from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from wh0_jax.kernels import dit_block as db
from wh0_jax.dit import DiTBlock, blocks_reference
from wh0_jax.policy_config import DiTConfig

CHECKS = [export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")]
CFG = DiTConfig(width=128, depth=2, heads=4, dtype="float32", scan_layers=False)
SMALL = db.Tiles(qkv=32, proj=32, fc1=64, fc2=32, k_step=64)


def _layers(cfg, depth, n, s=18, seed=0):
    """Random block params (adaLN dropped: `mod` stands for it), tokens and adaLN outputs."""
    rng = np.random.default_rng(seed)
    d = cfg.width
    layers = []
    for layer in range(depth):
        p = DiTBlock(dataclasses.replace(cfg, attn_impl="reduce")).init(
            jax.random.PRNGKey(layer), jnp.zeros((n, s, d)), jnp.zeros((n, d)))["params"]
        p = jax.tree.map(lambda a: a + 0.1 * jnp.asarray(rng.normal(size=a.shape), a.dtype), p)
        p.pop("adaLN")
        layers.append(p)
    h = jnp.asarray(rng.normal(size=(n, s, d)), jnp.float32)
    mod = jnp.asarray(rng.normal(size=(depth, n, 6 * d)) * 0.5, jnp.float32)
    return h, mod, layers


def _leaves(layers):
    return [t[m][k] for t in layers for m, k in db.LEAVES]


@pytest.mark.parametrize("dtype,tol,two_pass,row_loop,fuse,group,fc2_k,qk_norm", [
    ("float32", 1e-5, False, True, True, 2, 0, "vitra"), ("float32", 1e-5, True, True, False, 1, 0, "vitra"),
    ("float32", 1e-5, False, False, True, 4, 0, "vitra"), ("float32", 1e-5, False, False, False, 2, 0, "vitra"),
    ("float32", 1e-5, False, True, True, 1, 0, "vitra"), ("bfloat16", 2e-2, False, True, True, 2, 0, "vitra"),
    ("float32", 1e-5, False, True, True, 2, 256, "vitra"), ("float32", 1e-5, False, True, True, 2, 0, "rms"),
    ("float32", 1e-5, False, True, False, 1, 0, "rms")])
def test_kernels_compute_the_flax_blocks(dtype, tol, two_pass, row_loop, fuse, group, fc2_k, qk_norm):
    """Each way of running the rows (a loop in each program, or a grid axis; 1, 2 or 4 rows a matmul tile, the
    3 rows padded to whole groups), the attention (in the projection's kernel, or its own), fc2's K step and
    either QK-norm computes the flax blocks."""
    cfg = dataclasses.replace(CFG, dtype=dtype, norm_two_pass=two_pass, qk_norm=qk_norm)
    h, mod, layers = _layers(cfg, 2, 3)
    want = np.asarray(blocks_reference(h, mod, layers, cfg), np.float32)
    # the reference is the flax block itself, layer after layer
    x = h
    for i, p in enumerate(layers):
        x, _ = DiTBlock(dataclasses.replace(cfg, attn_impl="reduce")).apply({"params": p}, x, None, mod[i])
    np.testing.assert_array_equal(np.asarray(x, np.float32), want)
    tiles = dataclasses.replace(SMALL, row_loop=row_loop, fuse_attention=fuse, group=group, fc2_k_step=fc2_k)
    got = jax.jit(lambda *a: db.pallas_blocks(*a, cfg=cfg, tiles=tiles, interpret=True))(h, mod, *_leaves(layers))
    got = np.asarray(got, np.float32)
    assert got.shape == (3, 18, 128) and np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=tol, atol=tol * np.abs(want).max())
    if qk_norm == "rms":  # the kernels take the config's QK-norm: the other norm's blocks are far from these
        other = np.asarray(blocks_reference(h, mod, layers, dataclasses.replace(cfg, qk_norm="vitra")))
        assert np.abs(other - want).max() > 1e-3 * np.abs(want).max()


@pytest.mark.parametrize("row_loop,group", [(True, 2), (False, 4)])
def test_symbolic_rows_are_padded_and_skipped(row_loop, group):
    """A symbolic row count (an export's 2 x batch) runs as max_rows padded rows, skipped and cut off; each call
    size gives the flax blocks' output for that many rows."""
    (b,) = export.symbolic_shape("b", constraints=("b <= 3",))
    h, mod, layers = _layers(CFG, 2, 6)
    leaves = _leaves(layers)
    tiles = dataclasses.replace(SMALL, row_loop=row_loop, group=group)
    f = jax.jit(lambda x, m: db.pallas_blocks(x, m, *leaves, cfg=CFG, max_rows=6, tiles=tiles, interpret=True))
    exp = export.export(f, platforms=["cpu"])(jax.ShapeDtypeStruct((2 * b, 18, 128), jnp.float32),
                                              jax.ShapeDtypeStruct((2, 2 * b, 768), jnp.float32))
    for n in (2, 6):
        want = np.asarray(blocks_reference(h[:n], mod[:, :n], layers, CFG))
        np.testing.assert_allclose(np.asarray(exp.call(h[:n], mod[:, :n])), want, rtol=1e-5,
                                   atol=1e-5 * np.abs(want).max())
    with pytest.raises(ValueError, match="max_rows"):
        export.export(jax.jit(lambda x, m: db.pallas_blocks(x, m, *leaves, cfg=CFG, tiles=SMALL, interpret=True)),
                      platforms=["cpu"])(jax.ShapeDtypeStruct((2 * b, 18, 128), jnp.float32),
                                         jax.ShapeDtypeStruct((2, 2 * b, 768), jnp.float32))


def test_config_tiles_reach_the_kernels():
    """policy.dit.block_tiles ("K=V,...") are the kernels' tiles when none are passed: they compute the flax
    blocks, and a bad one is the kernels' error."""
    h, mod, layers = _layers(CFG, 2, 3)
    want = np.asarray(blocks_reference(h, mod, layers, CFG))
    cfg = dataclasses.replace(CFG, block_tiles="qkv=32,proj=32,fc1=64,fc2=32,k_step=64,fc2_k_step=256,group=4")
    got = jax.jit(lambda *a: db.pallas_blocks(*a, cfg=cfg, interpret=True))(h, mod, *_leaves(layers))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    with pytest.raises(ValueError, match="group 3"):
        db.pallas_blocks(h, mod, *_leaves(layers), cfg=dataclasses.replace(CFG, block_tiles="group=3"),
                         interpret=True)


def test_bad_shapes_are_named():
    h, mod, layers = _layers(CFG, 2, 2)
    odd = dataclasses.replace(CFG, width=120, heads=4)
    with pytest.raises(ValueError, match="head_dim 30"):
        db.pallas_blocks(h, mod, *_leaves(layers), cfg=odd, interpret=True)
    with pytest.raises(ValueError, match="mlp width 516 has no power-of-two tile"):
        db.pallas_blocks(h, mod, *_leaves(layers), cfg=dataclasses.replace(CFG, mlp_ratio=4.03125), interpret=True)
    with pytest.raises(ValueError, match="group 3"):
        db.pallas_blocks(h, mod, *_leaves(layers), cfg=CFG, tiles=db.Tiles(group=3), interpret=True)
    assert db._fit_tiles(CFG, db.Tiles()) == db.Tiles(qkv=64, proj=32, fc1=64, fc2=32, k_step=128, fc2_k_step=128)
    assert db._fit_tiles(CFG, db.Tiles(fc2_k_step=1024)).fc2_k_step == 512  # fc2's K: the MLP width, 512
    assert db._fit_tiles(dataclasses.replace(CFG, width=64, heads=2), db.Tiles()).k_step == 64
    with pytest.raises(ValueError, match="parameter arrays"):
        db.pallas_blocks(h, mod, *_leaves(layers)[:-1], cfg=CFG, tiles=SMALL, interpret=True)
    with pytest.raises(ValueError, match="param trees"):
        db.blocks(h, mod, layers[:1], CFG, xla=blocks_reference)


def test_primitive_lowers_per_platform(monkeypatch):
    """One export for cpu and cuda: four Triton kernels a block in the CUDA branch (five with the attention a
    kernel of its own; each way lowers), XLA's path run on the CPU."""
    (b,) = export.symbolic_shape("b", constraints=("b <= 4",))
    cfg = DiTConfig(width=768, depth=2, heads=12, dtype="bfloat16", scan_layers=False)
    _, _, layers = _layers(cfg, 2, 2)
    f = jax.jit(lambda x, m, ls: db.blocks(x, m, ls, cfg, max_rows=8, xla=blocks_reference))
    spec = (jax.ShapeDtypeStruct((2 * b, 18, 768), jnp.bfloat16),
            jax.ShapeDtypeStruct((2, 2 * b, 6 * 768), jnp.bfloat16),
            jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, jnp.bfloat16), layers))
    exp = export.export(f, platforms=["cpu", "cuda"], disabled_checks=CHECKS)(*spec)
    assert exp.platforms == ("cpu", "cuda")
    module = exp.mlir_module()
    assert module.count("__gpu$xla.gpu.triton") == 4 * 2
    # the layer index is an operand, not a constant of the kernel: the two layers' kernels are the same four
    kernels = re.findall(r'custom_call @__gpu\$xla\.gpu\.triton\(.*?ir = "([^"]*)"', module)
    assert len(kernels) == 8 and len(set(kernels)) == 4
    assert "triton" not in export.export(f, platforms=["cpu"])(*spec).mlir_module()
    for row_loop in (True, False):
        monkeypatch.setattr(db, "TILES", db.Tiles(row_loop=row_loop, fuse_attention=False))
        f = jax.jit(lambda x, m, ls: db.blocks(x, m, ls, cfg, max_rows=8, xla=blocks_reference))
        exp = export.export(f, platforms=["cuda"], disabled_checks=CHECKS)(*spec)
        assert exp.mlir_module().count("__gpu$xla.gpu.triton") == 5 * 2


def test_no_gradient():
    h, mod, layers = _layers(CFG, 2, 2)
    with pytest.raises(NotImplementedError, match="dit_blocks"):
        jax.grad(lambda x: db.blocks(x, mod, layers, CFG, xla=blocks_reference).sum())(h)
