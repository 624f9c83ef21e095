"""The DiT's persistent block kernel (`kernels.dit_step`): its phases in Pallas' interpreter against the blocks' XLA
path, and how the sampler reaches it."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wh0_jax import configs, dit
from wh0_jax.kernels import dit_block, dit_step


def _blocks(width=256, heads=4, depth=2, rows=2, two_pass=True):
    cfg = dataclasses.replace(configs.get("paligemma2_3b_224").policy.dit, width=width, heads=heads, depth=depth,
                              scan_layers=False, attn_impl="reduce", norm_two_pass=two_pass, remat_policy="none")
    x = jax.random.normal(jax.random.key(0), (rows, 18, width), jnp.float32).astype(jnp.bfloat16)
    block = dit.DiTBlock(cfg)
    layers = []
    for layer in range(depth):  # adaLN-Zero's zero init perturbed, so every weight matters
        p = block.init(jax.random.key(layer + 1), x, jnp.zeros((rows, width)))["params"]
        layers.append(jax.tree.map(lambda a, k=layer: (a + 0.02 * jax.random.normal(jax.random.key(k + 7), a.shape))
                                   .astype(jnp.bfloat16), p))
    mod = (0.3 * jax.random.normal(jax.random.key(9), (depth, rows, 6 * width))).astype(jnp.bfloat16)
    return cfg, x, mod, layers


@pytest.mark.parametrize("two_pass", [True, False])
def test_phases_compute_the_blocks(two_pass):
    """Each phase as its own kernel in the interpreter (the task code the persistent kernel runs between its
    barriers) gives the blocks' XLA path to bf16 rounding, on 36 token lines (one tile, masked past the last)."""
    cfg, x, mod, layers = _blocks(two_pass=two_pass)
    ref = np.asarray(dit.blocks_reference(x, mod, layers, cfg), np.float32)
    leaves = [tree[m][k] for tree in layers for m, k in dit_block.LEAVES]
    got = np.asarray(dit_step.pallas_blocks(x, mod, *leaves, cfg=cfg, split=True, interpret=True), np.float32)
    assert np.isfinite(got).all()
    assert np.abs(got - ref).max() <= 0.02 * np.abs(ref).max(), np.abs(got - ref).max()
    assert np.abs(got - ref).mean() <= 0.002 * np.abs(ref).max()


def test_tiles_past_one_and_the_primitive(monkeypatch):
    """Rows spanning two line tiles (4 rows: 72 lines), through the primitive `dit_step.blocks` as the sampler calls
    it; a symbolic row count and a width off the kernel's chunks are named."""
    cfg, x, mod, layers = _blocks(depth=1, rows=4)
    ref = np.asarray(dit.blocks_reference(x, mod, layers, cfg), np.float32)
    monkeypatch.setattr(dit_step, "INTERPRET", True)
    got = np.asarray(dit_step.blocks(x, mod, layers, cfg, xla=dit.blocks_reference), np.float32)
    assert np.abs(got - ref).max() <= 0.02 * np.abs(ref).max()
    monkeypatch.setattr(dit_step, "INTERPRET", False)  # off CUDA, without the interpreter: the XLA path itself
    np.testing.assert_array_equal(np.asarray(dit_step.blocks(x, mod, layers, cfg, xla=dit.blocks_reference),
                                             np.float32), ref)
    leaves = [tree[m][k] for tree in layers for m, k in dit_block.LEAVES]
    with pytest.raises(ValueError, match="multiples of 128"):
        dit_step.pallas_blocks(x[..., :96], mod, *leaves, cfg=dataclasses.replace(cfg, width=96, heads=2))


def test_the_sampler_takes_the_step_kernels_at_sampling_only():
    """attn_impl "step": the one-step model (training) is the reduce path, so its params and eps are reduce's."""
    cfg, x, mod, layers = _blocks(depth=1)
    c = jnp.zeros((2, cfg.width))
    step_block = dit.DiTBlock(dataclasses.replace(cfg, attn_impl="step"))
    a = step_block.apply({"params": layers[0]}, x, c, mod[0])[0]
    b = dit.DiTBlock(cfg).apply({"params": layers[0]}, x, c, mod[0])[0]
    np.testing.assert_array_equal(np.asarray(a, np.float32), np.asarray(b, np.float32))
