"""PaliGemma / PaliGemma2 in Flax: SigLIP So400m/14 vision tower, linear projector, Gemma2 decoder.

Reads top to bottom like the model: config -> vision blocks -> decoder blocks -> `encode`.

Parameters are a plain pytree (`init_params`), layers are scanned (`nn.scan`) under a remat policy
taken from the config, compute runs in `cfg.dtype` (bf16 by default) over fp32 parameters.

How the inputs to the decoder are scaled (checked against transformers, see tests/test_paligemma_parity.py):
- transformers >= 5 (`Gemma2TextScaledWordEmbedding`) multiplies token embeddings by sqrt(width), cast to the
  weight dtype, *inside* the embedding; `inputs_embeds` handed to the decoder are not scaled again, and image
  features enter as the raw projector output.
- transformers 4.x divided the image features by sqrt(width) and multiplied every `inputs_embeds` row by
  sqrt(width) inside `Gemma2Model.forward`: the image features come out the same (up to rounding), text
  embeddings too, but anything a user inserted into `inputs_embeds` was multiplied by sqrt(width).
- VITRA (the PyTorch model Wh0 fine-tunes) was written against 4.x and inserts the FoV token and the learnable
  cognition token into `inputs_embeds`; so, for a VITRA checkpoint, both extra tokens are multiplied by
  sqrt(width). `PaliGemmaConfig.extra_embed_scale = "sqrt_width"` reproduces that; "none" gives the 5.x
  behaviour.
- transformers' PaliGemma uses 1-indexed RoPE positions (`arange + 1`); we use the 1-indexed count of valid
  tokens, which equals it on every valid position of a right-padded prompt and keeps padding in the middle of
  the sequence (prompt padding before the FoV/cognition tokens) from shifting positions.

Prefix-LM mask: every valid token of the prefix (image, prompt, FoV, cognition) attends to every valid token,
as PaliGemma's prefix and as transformers 4.x did for a forward without labels; padding is never attended to.
"""
from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.ad_checkpoint import checkpoint_name
from jaxtyping import Array, Bool, Float, Int

from wh0_jax.kernels import flash_attention, layer_scan, rms_norm
from wh0_jax.remat import RematPolicy, remat_block, remat_policy, stack_layers

AttnImpl = Literal["einsum", "einsum_head_major", "pallas", "cudnn", "xla"]


@dataclasses.dataclass(frozen=True)
class PaliGemmaConfig:
    # SigLIP So400m/14 (PaliGemma2-3B-224 vision tower, no pooling head).
    image_size: int = 224
    patch_size: int = 14
    vision_width: int = 1152
    vision_depth: int = 27
    vision_mlp: int = 4304
    vision_heads: int = 16
    vision_eps: float = 1e-6
    # The tower's LayerNorms' variance as E[(x - E[x])^2] (two passes, PyTorch's formula, as transformers' SigLIP
    # computes it) instead of flax's one-pass E[x^2] - E[x]^2: on a GPU XLA makes each one normalisation kernel
    # where the one-pass statistics take a reduction and a second kernel (as `DiTConfig.norm_two_pass`).
    vision_norm_two_pass: bool = False
    # Patch positions: "learn" is SigLIP's learned table (what checkpoints hold); "sincos2d" is a fixed 2-D sin-cos
    # table (big_vision ViT's option, no parameter) for towers trained from scratch, where a random learned table
    # leaves the patch position hard to read out early in training.
    vision_posemb: Literal["learn", "sincos2d"] = "learn"
    # Gemma2-2B decoder.
    vocab_size: int = 257216
    width: int = 2304
    depth: int = 26
    heads: int = 8
    kv_heads: int = 4
    head_dim: int = 256
    mlp: int = 9216
    rms_eps: float = 1e-6
    rope_theta: float = 10000.0
    query_pre_attn_scalar: float = 256.0
    attn_softcap: float | None = 50.0
    sliding_window: int | None = 4096  # on even layers, as Gemma2 (layer_types "sliding_attention")
    # Std of the decoder's weight init (Gemma's 0.02, about 1/sqrt(2304)); None: 1/sqrt(fan_in) (LeCun normal), for
    # narrow decoders trained from scratch, where 0.02 is several times too small and keeps the attention close to
    # uniform for thousands of steps (the demo: docs/demo.md).
    init_std: float | None = 0.02
    # How the FoV / cognition tokens inserted into the prefix are scaled (see the module docstring).
    extra_embed_scale: Literal["sqrt_width", "none"] = "sqrt_width"
    # Numerics and memory.
    dtype: str = "bfloat16"
    param_dtype: str = "float32"
    # What the layers keep for the backward (`remat.remat_policy`); here the weight matmuls' outputs, everything
    # else recomputed. The paper configs keep more ("projections_and_flash"); "nothing_saveable" needs the least
    # memory (bench/RESULTS.md, "Step options").
    remat_policy: RematPolicy = "dots_with_no_batch_dims_saveable"
    # "pallas": the decoder's attention as fused kernels with the soft-cap (`kernels/flash_attention.py`) on a GPU, the
    # einsum path elsewhere; the one-query last layer keeps the einsum path, and the vision tower its own choice.
    attn_impl: AttnImpl = "einsum"
    # The vision tower's attention. SigLIP has no soft-cap, so the fused "cudnn" kernel is exact there (the export
    # swaps it for einsum: `infer.export.portable_config`); "pallas": the flash kernels of the decoder's "pallas"
    # (forward; its head dim padded with zeros to a power of two), which a fixed-batch fused export function runs
    # (`infer.export.static_fused_config`). None: the decoder's choice ("pallas" -> "einsum").
    vision_attn_impl: Literal["einsum", "einsum_head_major", "cudnn", "xla", "pallas"] | None = None
    # Tiles of the "pallas" kernels (`flash_attention.Blocks`, in its field order): forward q, k; backward q, k;
    # warps; pipeline stages; then optionally the grouped-kv-head mode, the backward's warps and stages, the
    # backward's form and ragged (no padding). The default, the fastest in the whole step (bench/RESULTS.md, "Step
    # options"): the forward in one pipeline stage, dq in one kernel (4 warps, 2 stages) that also writes the
    # probability and logit-gradient tiles, and dk, dv from those tiles in a kernel of their own (bwd 3), which
    # reads q and do in place where bwd 1's two XLA GEMMs need them transposed; no padding.
    attn_blocks: tuple[int, ...] = (64, 64, 32, 32, 4, 1, 1, 4, 2, 3, 1)
    # dtype of the einsum path's q.k product; the soft-cap and softmax run in float32 either way. "bfloat16" is
    # what transformers' eager Gemma2 computes in a bf16 model, at half the memory traffic of the logits.
    attn_logits_dtype: Literal["float32", "bfloat16"] = "float32"
    scan_layers: bool = True
    scan_unroll: int = 1  # layers per scan iteration; >= depth unrolls the stack
    # How the training forward's scan over the decoder layers keeps its residuals: "buffers" (`layer_scan`: in
    # buffers it allocates uninitialised and fills, as its gradient's are) or "lax" (`lax.scan`, which zero-fills
    # each first: about 27 GB a step for the 3B decoder at batch 64; bench/RESULTS.md, "Step options"). The
    # same function and gradient either way; "buffers" needs scan_unroll 1 (else "lax" is used) and zero-fills too
    # under a mesh of several devices.
    scan_impl: Literal["lax", "buffers"] = "buffers"
    # One matmul for q, k, v (and one for the MLP's gate and up) on kernels concatenated per use; the params stay
    # as checkpoints hold them (separate q, k, v, gate, up). Fewer, wider matmuls, and no sum of three input
    # gradients in the backward. The same function (`test_fused_projections_are_the_same_function`).
    fuse_projections: bool = False
    # The params hold each block's q|k|v kernels (and the decoder MLP's gate|up) already concatenated, as one leaf
    # "qkv" (and "gate_up"): what an inference export stores (`policy.pack_projections`). One wider matmul each, as
    # with fuse_projections, and nothing concatenated per call; at batch 1 the narrow k and v matmuls (the tower's
    # 1152 wide, the decoder's 1024) each filled a small part of the GPU's processors.
    packed_projections: bool = False
    # The decoder's RMSNorms: "xla" (JAX's derivative, fused by XLA) or "pallas", whose backward is one kernel a
    # norm on a GPU that also sums the gradients of the norm's consumers and of the residual stream around it
    # (`kernels/rms_norm.py`); off a GPU the same function as "xla".
    # "pallas_pre": only the norms before the attention and the MLP (the post-sublayer norms' inputs are residuals
    # the scan stacks, which a kernel can only read as a copy of the layer's slice; XLA's fusions read in place);
    # "pallas_mlp": only the norm before the MLP (its input, the residual stream mid-layer, is recomputed anyway).
    norm_impl: Literal["xla", "pallas", "pallas_pre", "pallas_mlp"] = "xla"
    # The backward kernel's launch (`rms_norm.Blocks`: rows per program, rows per inner step, warps): the fastest
    # measured for each of the decoder's three kinds of norm (bench/rms_norm.py; bench/RESULTS.md, "RMSNorm kernel
    # alone").
    norm_blocks: tuple[int, int, int] = (16, 1, 4)

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def vision_head_dim(self) -> int:
        return self.vision_width // self.vision_heads


# --------------------------------------------------------------------------------------------------------------
# Shared pieces
# --------------------------------------------------------------------------------------------------------------

class DenseParams(nn.Module):
    """The parameters of an `nn.DenseGeneral` of `features` (output dims) on the last input axis, unapplied.

    Same names ("kernel" [d, *features], "bias" [*features]), init and dtype as DenseGeneral's, so a block can
    concatenate several of them into one matmul (`fuse_projections`) and keep the checkpoint layout.
    """
    in_features: int
    features: tuple[int, ...]
    use_bias: bool = True
    param_dtype: str = "float32"
    kernel_init: callable = nn.initializers.lecun_normal()

    @nn.compact
    def __call__(self):
        pdt = jnp.dtype(self.param_dtype)
        n = int(np.prod(self.features))

        def init(rng, shape, dtype):  # DenseGeneral's: the initializer sees the flat [d, n] matrix
            return self.kernel_init(rng, (self.in_features, n), dtype).reshape(shape)

        kernel = self.param("kernel", init, (self.in_features,) + tuple(self.features), pdt)
        bias = (self.param("bias", lambda rng, shape, dtype: nn.initializers.zeros(rng, (n,), dtype).reshape(shape),
                           tuple(self.features), pdt) if self.use_bias else None)
        return kernel, bias


def fused_projection(x, params: list, dtype):
    """x [..., d] through the DenseParams `params` as one matmul on their kernels concatenated along the first
    feature axis (heads, or the MLP width) -> the outputs split back, one per param, in the compute dtype."""
    kernels = [k.astype(dtype) for k, _ in params]
    bias = None if params[0][1] is None else jnp.concatenate([b.astype(dtype) for _, b in params], axis=0)
    return packed_projection(x, jnp.concatenate(kernels, axis=1), bias, [k.shape[1] for k in kernels], dtype)


def packed_projection(x, kernel, bias, sizes, dtype):
    """x [..., d] through one kernel [d, f, ...] (bias [f, ...] or None) whose first feature axis packs several
    projections of `sizes` (summing to f) -> their outputs, split back, in the compute dtype."""
    y = jax.lax.dot_general(x.astype(dtype), kernel.astype(dtype), (((x.ndim - 1,), (0,)), ((), ())))
    if bias is not None:
        y = y + bias.astype(dtype)
    return jnp.split(y, np.cumsum(sizes)[:-1].tolist(), axis=x.ndim - 1)


class RMSNorm(nn.Module):
    """Gemma RMSNorm: x / rms(x) * (1 + w), computed in float32 (`rms_norm.rms_norm`: `outputs` copies of the
    result, then x itself if `passthrough`, so their gradients meet in the backward kernel of impl "pallas")."""
    eps: float = 1e-6
    impl: str = "xla"
    blocks: tuple[int, int, int] = (16, 1, 4)

    @nn.compact
    def __call__(self, x, outputs: int = 1, passthrough: bool = False):
        scale = self.param("scale", nn.initializers.zeros_init(), (x.shape[-1],))
        return rms_norm.rms_norm(x, scale, self.eps, outputs=outputs, passthrough=passthrough, impl=self.impl,
                                 blocks=rms_norm.Blocks(*self.blocks))


def make_attn_mask(input_mask: Bool[Array, "b s"], mask_ar: Int[Array, "b s"] | None = None) -> Bool[Array, "b s s"]:
    """Prefix-LM mask (big_vision convention): query i sees key j iff both valid and cumsum(ar)[j] <= cumsum(ar)[i].

    `mask_ar` all zeros (the default) is full bidirectional attention over the valid tokens: the PaliGemma prefix.
    A 1 at position j starts a causal block there (a suffix token sees the prefix and earlier suffix tokens).
    """
    if mask_ar is None:
        mask_ar = jnp.zeros_like(input_mask, dtype=jnp.int32)
    cum = jnp.cumsum(mask_ar, axis=1)
    attn = cum[:, None, :] <= cum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


_FLASH_MIN_QUERIES = 16  # fewer query rows (the one-query last layer) take the einsum path

# True while a function is traced for CUDA alone on a host whose jax is not on a GPU (`lowering_for_gpu`).
_LOWERING_FOR_GPU: contextvars.ContextVar = contextvars.ContextVar("paligemma_lowering_for_gpu", default=False)


@contextlib.contextmanager
def lowering_for_gpu():
    """While active, attn_impl "pallas" takes its GPU path (the Triton kernels, not the einsum fallback) whatever
    `jax.default_backend()` is: for tracing a function that is lowered for CUDA alone (`jax.export` with
    platforms=("cuda",)), as the export's fused CUDA functions are, from any host."""
    token = _LOWERING_FOR_GPU.set(True)
    try:
        yield
    finally:
        _LOWERING_FOR_GPU.reset(token)


def _dot_attention(q, k, v, mask, *, scale, softcap, impl, logits_dtype="float32", kv_valid=None, blocks=None):
    """Multi-head attention with grouped kv heads.

    q: [b t n h], k/v: [b s k h], mask: [b t s] bool (or None) -> [b t n h].
    The einsum paths and "pallas" apply the logit soft-cap; cuDNN / XLA's fused path cannot, so they refuse a
    config that has one; off a GPU, "cudnn" is the same `dot_product_attention` call with XLA's implementation.
    `logits_dtype`: the dtype the einsum path's q.k product is stored in (soft-cap and softmax in float32).
    "pallas" takes the mask as `kv_valid` [b s] (bidirectional over the valid keys: `mask` must be that mask) and
    `blocks` (`flash_attention.Blocks`).
    """
    if impl == "pallas":
        on_gpu = jax.default_backend() == "gpu" or _LOWERING_FOR_GPU.get()
        if q.shape[1] >= _FLASH_MIN_QUERIES and (on_gpu or flash_attention.INTERPRET_OFF_GPU):
            if kv_valid is None:
                raise ValueError("attn_impl='pallas' needs the key-validity mask kv_valid [b, s]")
            h = q.shape[-1]
            hp = max(16, 1 << (h - 1).bit_length())  # the kernels' head dim: a power of two; zeros add nothing
            if hp != h:
                pad = lambda x: jnp.pad(x, [(0, 0)] * 3 + [(0, hp - h)])  # noqa: E731
                q, k, v = pad(q), pad(k), pad(v)
            out = flash_attention.attention(q, k, v, kv_valid, scale=scale, softcap=softcap, blocks=blocks,
                                            interpret=not on_gpu)
            return out[..., :h] if hp != h else out
        impl = "einsum"
    if impl in ("cudnn", "xla"):
        if softcap is not None:
            raise ValueError(f"attn_impl={impl!r} cannot apply the attention logit soft-cap {softcap}; "
                             "use attn_impl='einsum' or set attn_softcap=None")
        if impl == "cudnn" and jax.default_backend() != "gpu":
            impl = "xla"  # off a GPU: the same call through XLA (a config tuned for the GPU runs on the CPU)
        m = None if mask is None else mask[:, None, :, :]
        return jax.nn.dot_product_attention(q, k, v, mask=m, scale=scale, implementation=impl)
    b, t, n, h = q.shape
    kv = k.shape[2]
    q = q.reshape(b, t, kv, n // kv, h)
    if impl == "einsum_head_major":
        return _head_major_attention(q, k, v, mask, scale=scale, softcap=softcap, logits_dtype=logits_dtype)
    logits = jnp.einsum("btkgh,bskh->bkgts", q, k, preferred_element_type=jnp.dtype(logits_dtype))
    probs = _attention_probs(logits, mask, scale, softcap, v.dtype)
    out = jnp.einsum("bkgts,bskh->btkgh", probs, v)
    return out.reshape(b, t, n, h)


def _attention_probs(logits, mask, scale, softcap, dtype):
    """q.k logits [b k g t s] (tagged "attn_logits" for remat) -> scaled, soft-capped, masked softmax in float32,
    returned in `dtype`."""
    logits = checkpoint_name(logits, "attn_logits")
    logits = logits.astype(jnp.float32) * scale
    if softcap is not None:
        logits = jnp.tanh(logits / softcap) * softcap
    if mask is not None:
        logits = jnp.where(mask[:, None, None, :, :], logits, jnp.finfo(jnp.float32).min)
    return jax.nn.softmax(logits, axis=-1).astype(dtype)


def _head_major_attention(q, k, v, mask, *, scale, softcap, logits_dtype):
    """The einsum attention with q, k, v moved to head-major layout first ([b k g t h], [b k s h]).

    Every product (forward, and the backward autodiff derives from it) is then a plain batched matmul over (b, k)
    with its free and contracted dims in order, so XLA needs no transposes around the matmuls; the transposes are
    of q, k, v and the output only. Same arithmetic as the "einsum" path.
    """
    b, t, kv, g, h = q.shape
    qh = jnp.transpose(q, (0, 2, 3, 1, 4))              # [b k g t h]
    kh, vh = (jnp.transpose(x, (0, 2, 1, 3)) for x in (k, v))  # [b k s h]
    logits = jnp.einsum("bkgth,bksh->bkgts", qh, kh, preferred_element_type=jnp.dtype(logits_dtype))
    probs = _attention_probs(logits, mask, scale, softcap, v.dtype)
    out = jnp.einsum("bkgts,bksh->bkgth", probs, vh)
    return jnp.transpose(out, (0, 3, 1, 2, 4)).reshape(b, t, kv * g, h)


# --------------------------------------------------------------------------------------------------------------
# SigLIP vision tower
# --------------------------------------------------------------------------------------------------------------

def vision_attn_impl(cfg: PaliGemmaConfig) -> str:
    """The vision tower's attention implementation: `vision_attn_impl`, else the decoder's ("pallas" -> einsum)."""
    if cfg.vision_attn_impl is not None:
        return cfg.vision_attn_impl
    return "einsum" if cfg.attn_impl == "pallas" else cfg.attn_impl


def _vision_layer_norm(cfg: PaliGemmaConfig, name: str) -> nn.LayerNorm:
    """The tower's LayerNorm (`vision_norm_two_pass` picks the variance formula)."""
    return nn.LayerNorm(epsilon=cfg.vision_eps, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
                        use_fast_variance=not cfg.vision_norm_two_pass, name=name)


class VisionBlock(nn.Module):
    cfg: PaliGemmaConfig

    @nn.compact
    def __call__(self, x, _):
        cfg = self.cfg
        dt = jnp.dtype(cfg.dtype)
        pdt = jnp.dtype(cfg.param_dtype)
        n, h = cfg.vision_heads, cfg.vision_head_dim
        dense = lambda feats, name, axis=-1: nn.DenseGeneral(feats, axis=axis, dtype=dt, param_dtype=pdt, name=name)
        y = _vision_layer_norm(cfg, "ln1")(x)
        if cfg.packed_projections:
            w, b = DenseParams(cfg.vision_width, (3 * n, h), param_dtype=pdt, name="qkv")()
            q, k, v = packed_projection(y, w, b, (n, n, n), dt)
        elif cfg.fuse_projections:
            w = [DenseParams(cfg.vision_width, (n, h), param_dtype=pdt, name=nm)() for nm in ("q", "k", "v")]
            q, k, v = fused_projection(y, w, dt)
        else:
            q = dense((n, h), "q")(y)
            k = dense((n, h), "k")(y)
            v = dense((n, h), "v")(y)
        impl = vision_attn_impl(cfg)
        flash = {}
        if impl == "pallas":  # every patch sees every patch: all keys valid
            flash = dict(kv_valid=jnp.ones(k.shape[:2], bool), blocks=flash_attention.Blocks(*cfg.attn_blocks))
        a = _dot_attention(q, k, v, None, scale=h ** -0.5, softcap=None, impl=impl, **flash)
        x = x + dense(cfg.vision_width, "o", axis=(-2, -1))(a)
        y = _vision_layer_norm(cfg, "ln2")(x)
        y = dense(cfg.vision_mlp, "fc1")(y)
        y = nn.gelu(y, approximate=True)
        x = x + dense(cfg.vision_width, "fc2")(y)
        return x, None


def sincos2d_posemb(rows: int, cols: int, width: int, temperature: float = 10_000.0) -> Float[Array, "p d"]:
    """Fixed 2-D sin-cos table, row-major over the patch grid: [rows*cols, width], width a multiple of 4.

    A quarter of the channels each hold sin / cos of the column and sin / cos of the row at geometric frequencies.
    """
    if width % 4:
        raise ValueError(f"sincos2d position embedding needs vision_width divisible by 4, got {width}")
    n = width // 4
    freq = temperature ** (-jnp.arange(n, dtype=jnp.float32) / n)  # [n], from 1 down towards 1/temperature
    r, c = jnp.meshgrid(jnp.arange(rows, dtype=jnp.float32), jnp.arange(cols, dtype=jnp.float32), indexing="ij")
    ac = c.reshape(-1, 1) * freq  # [p n]
    ar = r.reshape(-1, 1) * freq
    return jnp.concatenate([jnp.sin(ac), jnp.cos(ac), jnp.sin(ar), jnp.cos(ar)], axis=1)


class VisionTower(nn.Module):
    """SigLIP: patchify -> + positions (learned or sincos2d) -> blocks -> post LayerNorm. [b 224 224 3] -> [b 256 1152]."""
    cfg: PaliGemmaConfig

    @nn.compact
    def __call__(self, pixels: Float[Array, "b h w 3"]) -> Float[Array, "b p d"]:
        cfg = self.cfg
        dt = jnp.dtype(cfg.dtype)
        pdt = jnp.dtype(cfg.param_dtype)
        p = cfg.patch_size
        x = nn.Conv(cfg.vision_width, (p, p), strides=(p, p), padding="VALID", dtype=dt, param_dtype=pdt,
                    name="patch")(pixels.astype(dt))
        b, gh, gw = x.shape[:3]
        x = x.reshape(b, -1, cfg.vision_width)
        if cfg.vision_posemb == "learn":
            pos = self.param("pos", nn.initializers.normal(1.0 / math.sqrt(cfg.vision_width)),
                             (cfg.num_patches, cfg.vision_width), pdt)
        elif cfg.vision_posemb == "sincos2d":
            pos = sincos2d_posemb(gh, gw, cfg.vision_width)
        else:
            raise ValueError(f"unknown vision_posemb {cfg.vision_posemb!r}; choose from ['learn', 'sincos2d']")
        x = x + pos.astype(dt)[None]
        if cfg.scan_layers:
            x, _ = stack_layers(VisionBlock, cfg, cfg.vision_depth, "blocks")(x, None)
        else:
            block = remat_block(VisionBlock, cfg)
            for i in range(cfg.vision_depth):
                x, _ = block(cfg, name=f"blocks_{i}")(x, None)
        return _vision_layer_norm(cfg, "post_ln")(x)


# --------------------------------------------------------------------------------------------------------------
# Gemma2 decoder
# --------------------------------------------------------------------------------------------------------------

def apply_rope(x: Float[Array, "b t n h"], positions: Int[Array, "b t"], theta: float) -> Float[Array, "b t n h"]:
    """Rotary embedding, half-split layout (as Gemma and transformers' rotate_half)."""
    h = x.shape[-1]
    inv_freq = 1.0 / (theta ** (jnp.arange(0, h, 2, dtype=jnp.float32) / h))
    ang = positions.astype(jnp.float32)[..., None] * inv_freq  # [b t h/2]
    sin, cos = jnp.sin(ang)[:, :, None, :], jnp.cos(ang)[:, :, None, :]
    x32 = x.astype(jnp.float32)
    x1, x2 = jnp.split(x32, 2, axis=-1)
    out = jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1)
    return out.astype(x.dtype)


# The decoder's norms that take the backward kernel under each `norm_impl` (the others take XLA's derivative).
_NORM_KERNELS = {"pallas": ("pre_attn_norm", "post_attn_norm", "pre_mlp_norm", "post_mlp_norm", "final_norm"),
                 "pallas_pre": ("pre_attn_norm", "pre_mlp_norm"), "pallas_mlp": ("pre_mlp_norm",)}


def _rms_norm(cfg: PaliGemmaConfig, name: str) -> RMSNorm:
    """The decoder's RMSNorm `name`, with the backward `cfg.norm_impl` gives it."""
    impl = "pallas" if name in _NORM_KERNELS.get(cfg.norm_impl, ()) else "xla"
    return RMSNorm(cfg.rms_eps, impl=impl, blocks=cfg.norm_blocks, name=name)


class DecoderBlock(nn.Module):
    cfg: PaliGemmaConfig

    @nn.compact
    def __call__(self, x, inputs, is_sliding, keep_last: int | None = None):
        """x [b s d] -> (x, None); with `keep_last` = k only the last k positions are queried and returned
        ([b k d]): keys and values still come from all s positions, so those k rows are what the full layer gives.
        """
        cfg = self.cfg
        positions, mask, local_mask, input_mask = inputs
        dt = jnp.dtype(cfg.dtype)
        pdt = jnp.dtype(cfg.param_dtype)
        init = nn.initializers.lecun_normal() if cfg.init_std is None else nn.initializers.normal(cfg.init_std)
        dense = lambda feats, name, axis=-1: nn.DenseGeneral(feats, axis=axis, use_bias=False, dtype=dt,
                                                            param_dtype=pdt, kernel_init=init, name=name)
        norm = lambda name: _rms_norm(cfg, name)
        # One copy of the normed x per projection that reads it (q, k, v; fused: q, or q and k|v) and x itself for
        # the residual stream: the backward kernel of norm_impl "pallas" sums their gradients (rms_norm.py).
        packed = cfg.packed_projections or cfg.fuse_projections
        uses = 3 if not packed else 1 if keep_last is None else 2
        *ys, x = norm("pre_attn_norm")(x, outputs=uses, passthrough=True)
        y_q, y_k, y_v = ys if uses == 3 else (ys[0], ys[-1], ys[-1])
        q_pos, m = positions, (mask if local_mask is None else jnp.where(is_sliding, local_mask, mask))
        if keep_last is not None:
            x, y_q, q_pos, m = x[:, -keep_last:], y_q[:, -keep_last:], positions[:, -keep_last:], m[:, -keep_last:]
        if cfg.packed_projections:
            nq, nkv = cfg.heads, cfg.kv_heads
            w, _ = DenseParams(cfg.width, (nq + 2 * nkv, cfg.head_dim), use_bias=False, param_dtype=pdt,
                               kernel_init=init, name="qkv")()
            if keep_last is None:
                q, k, v = packed_projection(y_q, w, None, (nq, nkv, nkv), dt)
            else:  # q on the kept rows only
                (q,) = packed_projection(y_q, w[:, :nq], None, (nq,), dt)
                k, v = packed_projection(y_k, w[:, nq:], None, (nkv, nkv), dt)
        elif cfg.fuse_projections:
            heads_w = lambda heads, name: DenseParams(cfg.width, (heads, cfg.head_dim), use_bias=False,
                                                      param_dtype=pdt, kernel_init=init, name=name)()
            wq, wk, wv = heads_w(cfg.heads, "q"), heads_w(cfg.kv_heads, "k"), heads_w(cfg.kv_heads, "v")
            if keep_last is None:
                q, k, v = fused_projection(y_q, [wq, wk, wv], dt)
            else:  # q on the kept rows only
                (q,) = fused_projection(y_q, [wq], dt)
                k, v = fused_projection(y_k, [wk, wv], dt)
        else:
            q = dense((cfg.heads, cfg.head_dim), "q")(y_q)
            k = dense((cfg.kv_heads, cfg.head_dim), "k")(y_k)
            v = dense((cfg.kv_heads, cfg.head_dim), "v")(y_v)
        q = apply_rope(q, q_pos, cfg.rope_theta)
        k = apply_rope(k, positions, cfg.rope_theta)
        q, k, v = (checkpoint_name(t, n) for t, n in ((q, "q"), (k, "k"), (v, "v")))
        flash = {}
        if cfg.attn_impl == "pallas":
            if local_mask is not None:
                raise ValueError(f"attn_impl='pallas' takes no sliding window: sliding_window={cfg.sliding_window} "
                                 f"is shorter than the sequence ({x.shape[1]})")
            flash = dict(kv_valid=input_mask, blocks=flash_attention.Blocks(*cfg.attn_blocks))
        a = _dot_attention(q, k, v, m, scale=cfg.query_pre_attn_scalar ** -0.5, softcap=cfg.attn_softcap,
                           impl=cfg.attn_impl, logits_dtype=cfg.attn_logits_dtype, **flash)
        a = dense(cfg.width, "o", axis=(-2, -1))(a)
        a = checkpoint_name(a, "attn_out")
        x = x + norm("post_attn_norm")(a)
        *ys, x = norm("pre_mlp_norm")(x, outputs=1 if packed else 2, passthrough=True)
        if cfg.packed_projections:
            w, _ = DenseParams(cfg.width, (2 * cfg.mlp,), use_bias=False, param_dtype=pdt, kernel_init=init,
                               name="gate_up")()
            gate, up = packed_projection(ys[0], w, None, (cfg.mlp, cfg.mlp), dt)
        elif cfg.fuse_projections:
            mlp_w = lambda name: DenseParams(cfg.width, (cfg.mlp,), use_bias=False, param_dtype=pdt,
                                             kernel_init=init, name=name)()
            gate, up = fused_projection(ys[0], [mlp_w("gate"), mlp_w("up")], dt)
        else:
            gate = dense(cfg.mlp, "gate")(ys[0])
            up = dense(cfg.mlp, "up")(ys[1])
        gate, up = checkpoint_name(gate, "gate"), checkpoint_name(up, "up")
        y = dense(cfg.width, "down")(nn.gelu(gate, approximate=True) * up)
        y = checkpoint_name(y, "mlp_out")
        x = x + norm("post_mlp_norm")(y)
        return x, None


class Decoder(nn.Module):
    """Gemma2 over given input embeddings (already scaled), returning final-norm hidden states."""
    cfg: PaliGemmaConfig

    def setup(self):
        cfg = self.cfg
        self.embedder = nn.Embed(cfg.vocab_size, cfg.width, dtype=jnp.dtype(cfg.dtype),
                                 param_dtype=jnp.dtype(cfg.param_dtype),
                                 embedding_init=nn.initializers.normal(1.0), name="embedder")
        if cfg.scan_layers:
            self.layers = stack_layers(DecoderBlock, cfg, cfg.depth, "layers", in_axes=(nn.broadcast, 0))
        else:
            # keep_last static: every call passes it (None but for the last layer of `_layers_keep_last`)
            block = remat_block(DecoderBlock, cfg, static_argnums=(4,))
            self.layer_list = [block(cfg, name=f"layers_{i}") for i in range(cfg.depth)]
        self.final_norm = _rms_norm(cfg, "final_norm")

    def embed(self, tokens: Int[Array, "b l"]) -> Float[Array, "b l d"]:
        # transformers casts sqrt(width) to the weight dtype before multiplying.
        scale = jnp.asarray(math.sqrt(self.cfg.width), jnp.dtype(self.cfg.param_dtype))
        return self.embedder(tokens) * scale.astype(jnp.dtype(self.cfg.dtype))

    def __call__(self, x: Float[Array, "b s d"], input_mask: Bool[Array, "b s"],
                 keep_last: int | None = None) -> Float[Array, "b s d"]:
        """-> final-norm hidden states [b s d]; with `keep_last` = k, those of the last k positions [b k d] only
        (the last layer then queries only those k positions: the same numbers for a fraction of its work)."""
        cfg = self.cfg
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1)  # 1-indexed, as transformers' PaliGemma
        mask = make_attn_mask(input_mask)
        local_mask = None
        if cfg.sliding_window is not None and cfg.sliding_window < x.shape[1]:
            dist = positions[:, :, None] - positions[:, None, :]
            local_mask = mask & (jnp.abs(dist) < cfg.sliding_window)
        is_sliding = (jnp.arange(cfg.depth) % 2 == 0)
        inputs = (positions, mask, local_mask, input_mask)
        x = x.astype(jnp.dtype(cfg.dtype))
        if keep_last is not None:
            return self.final_norm(self._layers_keep_last(x, inputs, is_sliding, keep_last))
        if cfg.scan_layers:
            x, _ = self.layers(x, inputs, is_sliding)
        else:
            for i, layer in enumerate(self.layer_list):
                x, _ = layer(x, inputs, is_sliding[i], None)
        return self.final_norm(x)

    def _layers_keep_last(self, x, inputs, is_sliding, keep_last: int):
        """All layers, the last one on the last `keep_last` queries only -> [b keep_last d] (before final norm)."""
        cfg = self.cfg
        if not cfg.scan_layers:
            for i, layer in enumerate(self.layer_list[:-1]):
                x, _ = layer(x, inputs, is_sliding[i], None)
            return self.layer_list[-1](x, inputs, is_sliding[-1], keep_last)[0]
        # The scanned stack's parameters, applied as a plain scan over the first depth - 1 layers (the same
        # remat policy and unrolling as `stack_layers`), then the last layer on its own.
        stacked = self.variables["params"]["layers"]
        block = DecoderBlock(cfg, parent=None)  # unbound: applied to each layer's slice of the stack

        def layer(x, p_sliding, inputs):
            p, sliding = p_sliding
            return block.apply({"params": p}, x, inputs, sliding)[0]

        if cfg.remat_policy != "none":
            layer = jax.checkpoint(layer, policy=remat_policy(cfg.remat_policy), prevent_cse=False)
        n = cfg.depth - 1
        # The slice is a copy: taken in the compute dtype that every use casts the kernels to anyway, it costs
        # half of an fp32 copy and saves the per-layer casts inside the scan (the norm scales stay float32).
        dt = jnp.dtype(cfg.dtype)
        head = jax.tree_util.tree_map_with_path(
            lambda path, a: a[:n].astype(dt) if getattr(path[-1], "key", None) == "kernel" else a[:n], stacked)
        unroll = max(1, min(cfg.scan_unroll, n))
        if cfg.scan_impl == "buffers" and unroll == 1:
            x = layer_scan.scan_layers(layer, x, (head, is_sliding[:n]), inputs)
        else:
            x, _ = jax.lax.scan(lambda x, ps: (layer(x, ps, inputs), None), x, (head, is_sliding[:n]),
                                unroll=unroll)
        last = jax.tree.map(lambda a: a[n], stacked)
        return block.apply({"params": last}, x, inputs, is_sliding[n], keep_last)[0]


class PaliGemma(nn.Module):
    cfg: PaliGemmaConfig

    def setup(self):
        cfg = self.cfg
        self.img = VisionTower(cfg, name="img")
        self.proj = nn.Dense(cfg.width, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
                             name="proj")
        self.llm = Decoder(cfg, name="llm")

    def embed_image(self, pixels: Float[Array, "b h w 3"]) -> Float[Array, "b p d"]:
        return self.proj(self.img(pixels))

    def embed_tokens(self, tokens: Int[Array, "b l"]) -> Float[Array, "b l d"]:
        return self.llm.embed(tokens)

    def scale_extra(self, x: Float[Array, "b k d"]) -> Float[Array, "b k d"]:
        if self.cfg.extra_embed_scale == "sqrt_width":
            return x * jnp.asarray(math.sqrt(self.cfg.width), x.dtype)
        return x

    def decode(self, x, input_mask, keep_last=None):
        return self.llm(x, input_mask, keep_last)

    def __call__(self, pixels, tokens, mask, extra=None, image_embeds=None, keep_last=None):
        """Prefix [image | prompt | extra] -> final-norm hidden states [b, p + l + k, d] (the last `keep_last` only
        when given)."""
        img = self.embed_image(pixels) if image_embeds is None else image_embeds
        parts = [img.astype(jnp.dtype(self.cfg.dtype)), self.embed_tokens(tokens)]
        b = tokens.shape[0]
        masks = [jnp.ones((b, img.shape[1]), bool), mask.astype(bool)]
        if extra is not None:
            parts.append(self.scale_extra(extra).astype(jnp.dtype(self.cfg.dtype)))
            masks.append(jnp.ones((b, extra.shape[1]), bool))
        return self.decode(jnp.concatenate(parts, axis=1), jnp.concatenate(masks, axis=1), keep_last)


# --------------------------------------------------------------------------------------------------------------
# Public functions
# --------------------------------------------------------------------------------------------------------------

def _dummy_inputs(cfg: PaliGemmaConfig, b: int = 1, l: int = 2):
    return (jnp.zeros((b, cfg.image_size, cfg.image_size, 3), jnp.float32), jnp.zeros((b, l), jnp.int32),
            jnp.ones((b, l), bool))


def init_params(cfg: PaliGemmaConfig, rng: jax.Array) -> dict:
    """Random PaliGemma parameters as a plain pytree {'img', 'proj', 'llm'}."""
    return PaliGemma(cfg).init(rng, *_dummy_inputs(cfg))["params"]


def encode(params: dict, cfg: PaliGemmaConfig, pixels: Float[Array, "b h w 3"], tokens: Int[Array, "b l"],
           mask: Bool[Array, "b l"]) -> Float[Array, "b s d"]:
    """Final-norm hidden states over the prefix [256 image tokens | l prompt tokens] -> [b, 256 + l, width].

    pixels: float in [-1, 1]; tokens: int32 prompt ids; mask: True on real prompt tokens (right padding).
    """
    return PaliGemma(cfg).apply({"params": params}, pixels, tokens, mask)


def encode_vision(params: dict, cfg: PaliGemmaConfig, pixels: Float[Array, "b h w 3"]) -> Float[Array, "b p w"]:
    """SigLIP tower alone (post LayerNorm, before the projector) -> [b, 256, vision_width]."""
    return VisionTower(cfg).apply({"params": params["img"]}, pixels)


def count_params(tree) -> int:
    return int(sum(math.prod(x.shape) for x in jax.tree.leaves(tree)))
