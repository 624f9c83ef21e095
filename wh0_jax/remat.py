"""How a stack of identical layers is rematerialised and scanned: the remat policies by name, one rematerialised
block, and the scanned stack. The decoder, the vision tower and the DiT all build their stacks with these."""
from __future__ import annotations

from typing import Literal

import flax.linen as nn
import jax

from wh0_jax.kernels import flash_attention

RematPolicy = Literal[
    "none", "nothing_saveable", "dots_saveable", "dots_with_no_batch_dims_saveable", "everything_saveable",
    "save_attn_out", "save_qkv_attn_out", "save_dots_except_mlp", "dots_with_no_batch_dims_and_attn_logits",
    "dots_with_no_batch_dims_and_flash", "projections_and_flash",
]


def remat_policy(name: str):
    """A `jax.checkpoint` policy by name (every name of `RematPolicy` but "none")."""
    cp = jax.checkpoint_policies
    policies = {
        "nothing_saveable": cp.nothing_saveable,
        "dots_saveable": cp.dots_saveable,
        "dots_with_no_batch_dims_saveable": cp.dots_with_no_batch_dims_saveable,
        "everything_saveable": cp.everything_saveable,
        # Names tagged with `checkpoint_name` inside the blocks.
        "save_attn_out": cp.save_only_these_names("attn_out"),
        "save_qkv_attn_out": cp.save_only_these_names("q", "k", "v", "attn_out"),
        "save_dots_except_mlp": cp.save_only_these_names("q", "k", "v", "attn_out", "mlp_out"),
        # The weight matmuls' outputs and the attention logits (q.k, in `attn_logits_dtype`): the backward then
        # re-runs no matmul at all, only elementwise work (RoPE, soft-cap, softmax, norms).
        "dots_with_no_batch_dims_and_attn_logits": cp.save_from_both_policies(
            cp.dots_with_no_batch_dims_saveable, cp.save_only_these_names("attn_logits")),
        # With attn_impl="pallas": the weight matmuls' outputs and the fused attention's output and log-sum-exp,
        # so the backward runs no forward kernel again (under the policies above it does).
        "dots_with_no_batch_dims_and_flash": cp.save_from_both_policies(
            cp.dots_with_no_batch_dims_saveable, flash_attention.saves_forward),
        # The same set by name, with q and k taken after RoPE (the attention kernels' inputs) in place of the
        # projections' outputs, and each RMSNorm's mean square (a scalar a row): the backward then recomputes
        # neither RoPE on q and k nor any norm's reduction, which under the policy above are each a pass over the
        # layer's activations. The same residual bytes, but for 4 floats a position. The names are the decoder
        # blocks': a vision tower trained too (freeze_vision off) keeps nothing under it, as under nothing_saveable.
        "projections_and_flash": cp.save_from_both_policies(
            cp.save_only_these_names("q", "k", "v", "attn_out", "gate", "up", "mlp_out", "rms_mean_square"),
            flash_attention.saves_forward),
    }
    if name not in policies:
        raise ValueError(f"unknown remat_policy {name!r}; choose from {sorted(policies) + ['none']}")
    return policies[name]


def remat_block(block_cls, cfg, static_argnums=(), prevent_cse: bool = True):
    """`block_cls` rematerialised per `cfg.remat_policy` (itself when "none"): what every layer of a stack is,
    scanned (`stack_layers`, where the scan keeps XLA from merging the recomputation, so no CSE guard) or unscanned
    (one block per layer, with the guard). static_argnums count `self` as 0, as nn.remat's."""
    if cfg.remat_policy == "none":
        return block_cls
    return nn.remat(block_cls, policy=remat_policy(cfg.remat_policy), prevent_cse=prevent_cse,
                    static_argnums=static_argnums)


def stack_layers(block_cls, cfg, length: int, name: str, in_axes=nn.broadcast):
    """Returns a module applying `length` copies of `block_cls`, scanned and rematerialised per the config.

    `cfg` needs `remat_policy`, `scan_layers` and `scan_unroll`; the block is `block(x, *inputs) -> (x, None)`.
    """
    cls = remat_block(block_cls, cfg, prevent_cse=not cfg.scan_layers)
    return nn.scan(cls, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=in_axes,
                   length=length, unroll=max(1, min(cfg.scan_unroll, length)),
                   metadata_params={nn.PARTITION_NAME: "layers"})(cfg, name=name)
