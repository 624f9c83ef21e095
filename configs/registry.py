"""The named configurations."""
from __future__ import annotations

import dataclasses

from wh0_jax.configs.base import (WH0_MIXTURE, Config, DataConfig, OptimConfig, PretrainConfig,
                                  TrainConfig)
from wh0_jax.paligemma import PaliGemmaConfig
from wh0_jax.policy_config import DiTConfig, PolicyConfig

# Paper appendix, data mixture table (robot R, WM-H-EA, WM-H per batch).
MIXTURES = {
    "wh0": WH0_MIXTURE,
    "robot_only": (("teleop", 1.0),),                                     # R = 1
    "no_embodiment_alignment": (("teleop", 0.4 / 1.4), ("wmh", 1.0 / 1.4)),  # R:W = 0.4:1
    "robot_hoi4d": (("teleop", 0.5), ("hoi4d", 0.5)),                     # VITRA real version, R:HOI4D = 1:1
    "wmh_5k": (("teleop", 1.0 / 2.0), ("wmh_ea", 0.06 / 2.0), ("wmh", 0.94 / 2.0)),  # R:W-EA:W = 1:0.06:0.94
    "wmh_25k": WH0_MIXTURE,
}

_TINY_BACKBONE = PaliGemmaConfig(
    image_size=28, patch_size=14, vision_width=32, vision_depth=2, vision_mlp=64, vision_heads=2,
    vocab_size=512, width=64, depth=2, heads=2, kv_heads=1, head_dim=32, mlp=128, query_pre_attn_scalar=32.0,
    dtype="float32", remat_policy="none")
_TINY_DIT = DiTConfig(width=64, depth=2, heads=2, state_hidden=128, dtype="float32")

# From scratch there is no VITRA checkpoint to match, so the FoV and cognition tokens are not scaled by
# sqrt(width): scaled, the constant cognition token drowns what the image and the prompt add to it.
# Sized for thousands of steps in CPU minutes: 64-pixel frames in 4 x 4 patches with fixed sin-cos positions.
# The decoder is initialised at 1/sqrt(fan_in) (LeCun), not Gemma's 0.02 (4.4 times too small at width 128), with
# eight heads of 16 dims: in backbone probes only this decoder learned to bind the colour word to its object
# (docs/demo.md).
_DEMO_BACKBONE = PaliGemmaConfig(
    image_size=64, patch_size=16, vision_width=64, vision_depth=2, vision_mlp=128, vision_heads=2,
    vision_posemb="sincos2d",
    vocab_size=512, width=128, depth=2, heads=8, kv_heads=8, head_dim=16, mlp=256, query_pre_attn_scalar=16.0,
    dtype="float32", remat_policy="none", extra_embed_scale="none", init_std=None)
# The demo trains from scratch (no VITRA checkpoint to match): its DiT keeps the true-RMS QK-norm its figures were
# measured with.
_DEMO_DIT = DiTConfig(width=128, depth=2, heads=4, state_hidden=256, dtype="float32", qk_norm="rms")

# The paper's model trains with the fastest exact step measured (bench/RESULTS.md, "Step options"): the decoder's
# attention as the fused soft-capped Pallas kernels, and cuDNN's fused attention in the frozen tower, which has no
# soft-cap; the decoder's remat policy keeps q and k after RoPE and each RMSNorm's mean square besides the matmul
# and kernel outputs, so its backward recomputes neither; the decoder's RMSNorms take their backward as one Pallas
# kernel a norm (`wh0_jax/kernels/rms_norm.py`); the DiT's blocks keep only their weight matmuls' outputs through
# remat (the scan stacks those, not every intermediate). Off a GPU (CPU, TPU) the kernels take XLA's paths, the same
# function; exports swap them for einsum. On a GPU without cuDNN's fused attention (before sm80):
# `--set policy.backbone.vision_attn_impl=einsum`.
_PAPER_POLICY = PolicyConfig(backbone=PaliGemmaConfig(
    attn_impl="pallas", remat_policy="projections_and_flash", vision_attn_impl="cudnn", norm_impl="pallas"),
    dit=DiTConfig(remat_policy="dots_with_no_batch_dims_saveable"))

_REGISTRY: dict[str, Config] = {
    # Tests: runs on CPU in seconds.
    "tiny": Config(
        name="tiny",
        policy=PolicyConfig(backbone=_TINY_BACKBONE, dit=_TINY_DIT, repeats=2),
        data=DataConfig(batch_size=4, prompt_len=8, framing="center_crop"),
        optim=OptimConfig(lr=1e-3),
        train=TrainConfig(steps=20, log_every=5, ckpt_every=10, keep=2),
    ),
    # The README's main job: a small policy trained on the procedural demo data on CPU in minutes.
    # The vision tower trains here (there is no pretrained one to keep frozen), unlike the paper's recipe.
    "demo": Config(
        name="demo",
        # Sampled with the paper's guidance 5: on the demo eval split 8.3 cm from the target against 10.5 cm
        # with the conditional model alone (guidance 1; docs/demo.md).
        policy=PolicyConfig(backbone=_DEMO_BACKBONE, dit=_DEMO_DIT, repeats=2, freeze_vision=False,
                            human_joint_weight=0.25, robot_joint_weight=0.25),
        data=DataConfig(batch_size=32, prompt_len=12, data_dir="demo_data", framing="center_crop"),
        optim=OptimConfig(lr=1e-3, weight_decay=0.01, warmup_steps=100, schedule="cosine"),
        train=TrainConfig(steps=2500, log_every=50, ckpt_every=500, keep=2),
        # The backbone first learns the referring task (which slot holds the named object), as PaliGemma's
        # pretraining teaches the paper's: from scratch the policy does not ground the instruction (docs/demo.md).
        pretrain=PretrainConfig(steps=1500, lr=2e-3, warmup_steps=100),
    ),
    # The paper's model: PaliGemma2-3B-224 + DiT-B, bf16 compute over fp32 params, on VITRA's framing (the whole
    # frame squashed to 224 x 224 with its whole FoV), the one VITRA's weights were trained on.
    "paligemma2_3b_224": Config(name="paligemma2_3b_224", policy=_PAPER_POLICY, data=DataConfig(framing="vitra")),
    # The paper's co-training recipe (section 4, appendix): from VITRA, R:W-EA:W = 0.28:0.04:0.68, 256 global.
    "wh0_50k": Config(
        name="wh0_50k",
        policy=_PAPER_POLICY,
        data=DataConfig(mixture=WH0_MIXTURE, batch_size=256, framing="vitra"),
        train=TrainConfig(steps=40000, ckpt_every=2000, init=None),
    ),
}
for _mix, _value in MIXTURES.items():  # the ablation mixtures, same model and recipe
    if _mix != "wh0":
        _REGISTRY[f"wh0_{_mix}"] = dataclasses.replace(
            _REGISTRY["wh0_50k"], name=f"wh0_{_mix}", data=dataclasses.replace(_REGISTRY["wh0_50k"].data,
                                                                             mixture=_value))


def names() -> list[str]:
    return sorted(_REGISTRY)


def get(name: str) -> Config:
    """The named config; unknown names raise with the list of known ones."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown config {name!r}; known: {names()}")
    return _REGISTRY[name]
