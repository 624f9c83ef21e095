"""Configs of the policy's parts: the DiT action decoder, the diffusion process and the whole policy.

They live apart from the modules that use them so that configs/ can be imported (and printed, saved, loaded)
without building any model. Every number from the paper has its home here, with the section cited.
"""
from __future__ import annotations

import dataclasses
from typing import Literal

from wh0_jax.paligemma import PaliGemmaConfig
from wh0_jax.types import ACTION_DIM, CHUNK, STATE_DIM


@dataclasses.dataclass(frozen=True)
class DiTConfig:
    width: int = 768        # appendix: DiT-B
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    state_hidden: int = 3072  # state MLP 424 -> 3072 -> 768 -> 768 (VITRA)
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    remat_policy: str = "none"
    scan_layers: bool = True
    scan_unroll: int = 1
    # The scan over the blocks, as the decoder's (`PaliGemmaConfig.scan_impl`): "buffers" (`layer_scan`, whose
    # residual and gradient buffers are not zero-filled first) or "lax" (flax's scan, `lax.scan`). The same
    # function and gradient; "buffers" needs scan_unroll 1 (else "lax" is used).
    scan_impl: Literal["lax", "buffers"] = "buffers"
    # The blocks' attention over their 18 tokens: "einsum" (two batched matmuls around a softmax) or "reduce" (the
    # same sums as broadcast multiplies reduced over head_dim and over the keys: XLA fuses each, with the QK norm
    # and the softmax's scaling, into one reduction kernel; at inference a block's attention is a few microsecond
    # kernels either way, so fewer of them is the point). The same function to float rounding.
    # "pallas" (inference only, `dit_attention`): the QK norm and the attention as one fused kernel on CUDA, XLA's
    # "reduce" path on other platforms; no gradient.
    # "block" (inference only, `dit_block`): at sampling (`DiT.denoise`) each whole block as four fused kernels on
    # CUDA (LayerNorm + modulation + qkv; QK norm + attention + projection + gated residual; LayerNorm + modulation
    # + fc1 + GELU; fc2 + gated residual), XLA's "reduce" path on other platforms and in the one-step model.
    # "step" (inference only, `dit_step`, a fixed batch): at sampling each block as one persistent kernel on CUDA
    # (its five phases separated by grid barriers), XLA's "reduce" path elsewhere; 0.31x reduce's sampler at batch 1
    # and 0.27x at batch 4 on an H200 (bench/RESULTS.md), so no export takes it.
    attn_impl: Literal["einsum", "reduce", "pallas", "block", "step"] = "einsum"
    # "pallas" / "block" with a symbolic batch (an export): the kernels are compiled for this many rows (2 x batch,
    # cond and uncond), so such an export serves at most attn_max_rows // 2 observations a call (the runtime
    # splits more).
    attn_max_rows: int = 16
    # "block": the kernels' tiles, `dit_block.Tiles` fields over its defaults as "K=V,..." (e.g.
    # "fc2_k_step=256,num_warps=8"); "" keeps `dit_block.TILES`.
    block_tiles: str = ""
    # LayerNorm variance as E[(x - E[x])^2] (two passes, as PyTorch's) instead of E[x^2] - E[x]^2 (flax's fast
    # default, one pass with two sums). The two-pass form is a chain of two row reductions each followed by
    # elementwise work, the pattern XLA's GPU compiler fuses, with the modulation after it, into one normalisation
    # kernel (as it does the softmax); the one-pass form is a two-output reduction and a separate kernel after it.
    norm_two_pass: bool = False
    # The QK-norm over each head's q and k (VITRA's DiT: timm's `RmsNorm`, eps 1e-6, a learned weight, after the
    # qkv split). "vitra": what timm 0.9.10's `RmsNorm` computes without apex, as VITRA's checkpoints were trained
    # and run: x * rsqrt(var(x) + eps) * w, var the unbiased variance over head_dim (mean removed, divided by
    # head_dim - 1; x itself is not centred). "rms": the root mean square, x * rsqrt(mean(x^2) + eps) * w.
    qk_norm: Literal["vitra", "rms"] = "vitra"


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    num_steps: int = 100          # appendix: 100 diffusion steps
    schedule: str = "squaredcos_cap_v2"  # appendix: squared-cosine schedule
    max_beta: float = 0.999
    sample_steps: int = 10        # appendix: DDIM 10 steps
    cfg_scale: float = 5.0        # appendix: classifier-free guidance 5.0
    eta: float = 0.0
    sample_unroll: bool = False   # unroll the DDIM loop (one straight-line program; inference latency)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    backbone: PaliGemmaConfig = PaliGemmaConfig()
    dit: DiTConfig = DiTConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    chunk: int = CHUNK              # appendix: 16 future steps
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    repeats: int = 8                # appendix: diffusion training repeated 8 times per example
    cond_dropout: float = 0.1       # CFG: cognition feature replaced by the learned uncond vector (VITRA)
    freeze_vision: bool = True      # section 4: vision encoder frozen
    # Only the cognition position's last hidden state is used, so the backbone's last layer queries only it
    # (keys / values still from the whole prefix): the same feature for 1/depth less decoder work.
    cognition_only_last_layer: bool = True
    # Loss component weights per source (VITRA: 1.0 for human data; robot wrist 1.6 / joints 0.4).
    human_wrist_weight: float = 1.0
    human_joint_weight: float = 1.0
    robot_wrist_weight: float = 1.6
    robot_joint_weight: float = 0.4
