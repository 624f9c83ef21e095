"""The DiT-B action decoder (VITRA / CogACT style) in Flax: epsilon prediction over a 16-step action chunk.

Reads like the model:
- condition c = Linear(cog) + timestep_embedding(t), driving adaLN-Zero in every block and the final layer;
- sequence [Linear(cog) | state token | 16 action tokens] + a learned positional embedding of length 18;
  the state token is an MLP of concat(state * state_mask, state_mask) (424 -> 3072 -> 768 -> 768, GELU), the
  action tokens an MLP of concat(x_t * action_mask, action_mask) (384 wide);
- blocks: LayerNorm (no affine) + shift/scale modulation, causal self-attention with a QK-norm (timm's `RmsNorm`
  as VITRA's DiT runs it, or a true RMS: `DiTConfig.qk_norm`), gated residuals; an MLP with tanh-GELU, mlp ratio 4;
- output: the last 16 tokens through the modulated final layer, projected to 192.
The adaLN projections and the final linear start at zero (adaLN-Zero), so an untrained head predicts eps = 0.

During training the cognition feature of some rows is replaced by the learned `uncond` vector (classifier-free
guidance); the caller passes which rows as a bool vector, so dropout and guidance share one code path.

A sampler knows its timesteps up front, so it runs the model in two parts: `DiT.prepare` once (the condition and
state tokens, and the adaLN modulations of every block and the final layer at every step, one batched matmul over
the stacked blocks, one per block when unscanned) and `DiT.denoise` per step (action tokens, blocks, output).
Together they are `DiT.__call__`.
"""
from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from wh0_jax.kernels import dit_attention, dit_block, dit_step, layer_scan
from wh0_jax.kernels.rms_norm import rms_normalize
from wh0_jax.policy_config import DiTConfig
from wh0_jax.remat import remat_block, remat_policy, stack_layers
from wh0_jax.types import ACTION_DIM, CHUNK, STATE_DIM

# timm / DiT conventions.
_xavier = nn.initializers.xavier_uniform()
_zeros = nn.initializers.zeros_init()


def timestep_embedding(t: Float[Array, "n"], dim: int, max_period: float = 10000.0) -> Float[Array, "n d"]:
    """Sinusoidal embedding of (possibly fractional) timesteps, [cos | sin] as GLIDE / DiT."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t.astype(jnp.float32)[:, None] * freqs[None]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[:, :1])], axis=-1)
    return emb


def modulate(x: Float[Array, "n s d"], shift: Float[Array, "n d"], scale: Float[Array, "n d"]):
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


class NormScale(nn.Module):
    """The weight of a QK-norm (timm's RmsNorm), starting at one -> [dim]."""
    dim: int

    @nn.compact
    def __call__(self):
        return self.param("scale", nn.initializers.ones_init(), (self.dim,))


def qk_norm(qk: Float[Array, "n s 2 H h"], w_q: Float[Array, "h"], w_k: Float[Array, "h"],
            eps: float = 1e-6, kind: str = "vitra") -> tuple[Float[Array, "n s H h"], Float[Array, "n s H h"]]:
    """The QK-norm over head_dim of q = qk[:, :, 0] and k = qk[:, :, 1], weighted by w_q and w_k -> (q, k).

    kind (`DiTConfig.qk_norm`): "vitra", timm 0.9.10's RmsNorm as VITRA runs it (x * rsqrt(unbiased variance +
    eps)), or "rms" (x * rsqrt(mean(x^2) + eps)); `dit_attention.qk_normalize`. One reduction for both; every
    element (and gradient) computed as separate norms of q and k would, in float32, cast back to qk's dtype.
    """
    r = rms_normalize(qk, eps) if kind == "rms" else dit_attention.qk_normalize(qk, eps, kind)
    return ((r[:, :, 0] * w_q.astype(jnp.float32)).astype(qk.dtype),
            (r[:, :, 1] * w_k.astype(jnp.float32)).astype(qk.dtype))


def causal_attention(q: Float[Array, "n s H h"], k: Float[Array, "n s H h"], v: Float[Array, "n s H h"],
                     impl: str = "einsum") -> Float[Array, "n s H h"]:
    """Causal softmax attention, logits in float32, probabilities in v's dtype -> [n s H h] in v's dtype.

    impl "einsum": two batched matmuls around the softmax. impl "reduce": the same sums written as broadcast
    products reduced over head_dim (logits) and over the keys (output), in float32; for the DiT's 18 tokens each is
    one fused reduction, where the matmuls come with transposes and casts of their own.
    """
    s, h = q.shape[1], q.shape[-1]
    causal = np.tril(np.ones((s, s), bool))
    neg = jnp.finfo(jnp.float32).min
    if impl == "einsum":
        logits = jnp.einsum("bqnh,bknh->bnqk", q, k, preferred_element_type=jnp.float32) * (h ** -0.5)
        probs = jax.nn.softmax(jnp.where(causal, logits, neg), axis=-1).astype(v.dtype)
        return jnp.einsum("bnqk,bknh->bqnh", probs, v)
    if impl == "reduce":
        f32 = jnp.float32
        logits = jnp.sum(q.astype(f32)[:, :, None] * k.astype(f32)[:, None], axis=-1) * (h ** -0.5)  # [b q k H]
        probs = jax.nn.softmax(jnp.where(causal[None, :, :, None], logits, neg), axis=2).astype(v.dtype)
        return jnp.sum(probs.astype(f32)[..., None] * v.astype(f32)[:, None], axis=2).astype(v.dtype)
    raise ValueError(f"DiT attn_impl {impl!r}: expected 'einsum' or 'reduce'")


def _dense(cfg: DiTConfig, feats: int, name: str, init=_xavier, use_bias: bool = True) -> nn.Dense:
    return nn.Dense(feats, use_bias=use_bias, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
                    kernel_init=init, bias_init=_zeros, name=name)


def _layer_norm(cfg: DiTConfig, name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=1e-6, use_bias=False, use_scale=False, dtype=jnp.dtype(cfg.dtype),
                        use_fast_variance=not cfg.norm_two_pass, name=name)


class DiTBlock(nn.Module):
    """adaLN-Zero transformer block: (x [n s d], c [n d]) -> (x, None), the form `stack_layers` scans.

    `mod` [n 6d], when given, is the block's adaLN output for c (shift, scale, gate of attention, then of the MLP),
    computed beforehand: the sampler computes it for every block and step at once; c is then not read.
    """
    cfg: DiTConfig

    @nn.compact
    def __call__(self, x, c, mod=None):
        cfg = self.cfg
        n_heads, d = cfg.heads, cfg.width
        h = d // n_heads
        if mod is None:
            mod = _dense(cfg, 6 * d, "adaLN", init=_zeros)(nn.silu(c))
        sh1, sc1, g1, sh2, sc2, g2 = jnp.split(mod, 6, axis=-1)

        y = modulate(_layer_norm(cfg, "norm1")(x), sh1, sc1)
        qkv = _dense(cfg, 3 * d, "qkv")(y)
        qkv = qkv.reshape(qkv.shape[:2] + (3, n_heads, h))  # timm layout: [3, heads, head_dim] on the output
        w_q, w_k = NormScale(h, name="q_norm")(), NormScale(h, name="k_norm")()
        if cfg.attn_impl == "pallas":  # QK norm and attention in one kernel on CUDA (inference only)
            a = dit_attention.attention(qkv, w_q, w_k, max_rows=cfg.attn_max_rows, qk_norm=cfg.qk_norm,
                                        xla=attention_reference)
        else:
            q, k = qk_norm(qkv[:, :, :2], w_q, w_k, kind=cfg.qk_norm)
            impl = "reduce" if cfg.attn_impl in ("block", "step") else cfg.attn_impl  # fused at sampling only
            a = causal_attention(q, k, qkv[:, :, 2], impl).reshape(x.shape[:2] + (d,))
        x = x + g1[:, None, :] * _dense(cfg, d, "proj")(a)

        y = modulate(_layer_norm(cfg, "norm2")(x), sh2, sc2)
        y = _dense(cfg, int(d * cfg.mlp_ratio), "fc1")(y)
        y = _dense(cfg, d, "fc2")(nn.gelu(y, approximate=True))
        x = x + g2[:, None, :] * y
        return x, None


def attention_reference(qkv: Float[Array, "n s 3 H h"], w_q: Float[Array, "h"], w_k: Float[Array, "h"],
                        eps: float = 1e-6, kind: str = "vitra") -> Float[Array, "n s d"]:
    """The blocks' QK norm (of `kind`, `DiTConfig.qk_norm`), then the "reduce" attention -> [n, s, H * h]: what
    attn_impl "pallas" computes in one kernel on CUDA (`kernels.dit_attention`), and runs on every other platform."""
    q, k = qk_norm(qkv[:, :, :2], w_q, w_k, eps, kind)
    n, s, _, heads, h = qkv.shape
    return causal_attention(q, k, qkv[:, :, 2], "reduce").reshape(n, s, heads * h)


def blocks_reference(h: Float[Array, "n s d"], mod: Float[Array, "L n 6d"], layers: list[dict],
                     cfg: DiTConfig) -> Float[Array, "n s d"]:
    """`DiTBlock` (attention "reduce") with layers[l] and its adaLN output mod[l], layer by layer: what attn_impl
    "block" computes as fused kernels on CUDA (`kernels.dit_block`), and runs on every other platform."""
    block = DiTBlock(dataclasses.replace(cfg, attn_impl="reduce", scan_layers=False, remat_policy="none"))
    for layer, p in enumerate(layers):
        h, _ = block.apply({"params": p}, h, None, mod[layer])
    return h


def _stacked_linear(p: dict, x: Float[Array, "m d"], dtype) -> Float[Array, "L m k"]:
    """x through each of L stacked Dense layers (kernel [L d k], bias [L k]) in one batched matmul -> [L m k].

    The same arithmetic as nn.Dense per layer (inputs and weights in `dtype`, bias added in `dtype`); batched
    over the layer axis, so the stacked kernel is read in place.
    """
    y = jnp.einsum("md,ldk->lmk", x.astype(dtype), p["kernel"].astype(dtype))
    return y + p["bias"].astype(dtype)[:, None, :]


class DiT(nn.Module):
    """eps_theta(x_t, t | cog, state): [n 16 192] noisy (normalised) actions -> [n 16 192] predicted noise (f32).

    `__call__` is the one-step model (training, `policy.head_eps`). A sampler that runs it for fixed timesteps
    splits it in two: `prepare` (once: the condition, the state token and every adaLN modulation of every step)
    and `denoise` (per step: the action tokens, the blocks and the output), which together compute `__call__`.
    """
    cfg: DiTConfig
    cond_dim: int                 # width of the cognition feature (the backbone's hidden size)
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    chunk: int = CHUNK

    def setup(self):
        cfg, d = self.cfg, self.cfg.width
        pdt = jnp.dtype(cfg.param_dtype)
        normal = nn.initializers.normal(0.02)
        # Classifier-free guidance: the learned uncond vector stands in for the cognition feature.
        self.uncond = self.param("uncond", normal, (self.cond_dim,), pdt)
        self.z_embed = _dense(cfg, d, "z_embed", init=normal)
        self.t_embed_1 = _dense(cfg, d, "t_embed_1", init=normal)
        self.t_embed_2 = _dense(cfg, d, "t_embed_2", init=normal)
        self.state_1 = _dense(cfg, cfg.state_hidden, "state_1")
        self.state_2 = _dense(cfg, d, "state_2")
        self.state_3 = _dense(cfg, d, "state_3")
        self.x_embed_1 = _dense(cfg, d, "x_embed_1")
        self.x_embed_2 = _dense(cfg, d, "x_embed_2")
        self.pos_embed = self.param("pos_embed", nn.initializers.normal(d ** -0.5), (self.chunk + 2, d), pdt)
        if cfg.scan_layers:  # (c broadcast, mod scanned over the layer axis)
            self.blocks = stack_layers(DiTBlock, cfg, cfg.depth, "blocks", in_axes=(nn.broadcast, 0))
        else:
            block = remat_block(DiTBlock, cfg)
            self.blocks = [block(cfg, name=f"blocks_{i}") for i in range(cfg.depth)]
        self.final_adaLN = _dense(cfg, 2 * d, "final_adaLN", init=_zeros)
        self.final_norm = _layer_norm(cfg, "final_norm")
        self.final = _dense(cfg, self.action_dim, "final", init=_zeros)

    # ---- pieces ------------------------------------------------------------------------------------------------

    def _dtype(self):
        return jnp.dtype(self.cfg.dtype)

    def cond_embed(self, cog: Float[Array, "n c"], uncond: Bool[Array, "n"]) -> Float[Array, "n d"]:
        """z = Linear(cog), with the uncond vector in place of cog on the `uncond` rows."""
        cog = jnp.where(uncond[:, None], self.uncond.astype(jnp.float32)[None], cog.astype(jnp.float32))
        return self.z_embed(cog.astype(self._dtype()))

    def time_embed(self, t: Int[Array, "n"]) -> Float[Array, "n d"]:
        """MLP of the sinusoidal embedding of the timesteps t."""
        te = self.t_embed_1(timestep_embedding(t, 256).astype(self._dtype()))
        return self.t_embed_2(nn.silu(te))

    def state_token(self, state: Float[Array, "n s"], state_mask: Float[Array, "n s"]) -> Float[Array, "n d"]:
        """The state token: MLP of concat(state * mask, mask)."""
        s = jnp.concatenate([state * state_mask, state_mask], axis=-1).astype(self._dtype())
        s = nn.gelu(self.state_1(s), approximate=False)
        s = nn.gelu(self.state_2(s), approximate=False)
        return self.state_3(s)

    def action_tokens(self, x_t: Float[Array, "n t a"], action_mask: Float[Array, "n t a"]) -> Float[Array, "n t d"]:
        """The action tokens: MLP of concat(x_t * mask, mask)."""
        xa = jnp.concatenate([x_t * action_mask, action_mask], axis=-1).astype(self._dtype())
        return self.x_embed_2(nn.gelu(self.x_embed_1(xa), approximate=False))

    def _pos(self, start: int, stop: int | None) -> Float[Array, "1 p d"]:
        """Positions start:stop of the learned positional embedding (0, 1: condition and state; 2: actions)."""
        return self.pos_embed.astype(self._dtype())[None, start:stop]

    def _adaln_all(self, sc: Float[Array, "m d"]) -> Float[Array, "L m 6d"]:
        """Every block's adaLN output for the rows sc (= silu(c)): one batched matmul over the stacked kernels of
        scanned blocks, read in place; one matmul per block for unscanned ones (no stacked copy of their kernels)."""
        p = self.variables["params"]
        if self.cfg.scan_layers:
            return _stacked_linear(p["blocks"]["adaLN"], sc, self._dtype())
        one = lambda a: {"kernel": a["kernel"][None], "bias": a["bias"][None]}  # noqa: E731
        return jnp.concatenate([_stacked_linear(one(p[f"blocks_{i}"]["adaLN"]), sc, self._dtype())
                                for i in range(self.cfg.depth)], axis=0)

    def run_blocks(self, h: Float[Array, "n s d"], c: Float[Array, "n d"] | None,
                   mod: Float[Array, "L n 6d"] | None = None) -> Float[Array, "n s d"]:
        """The DiT blocks on the tokens h, conditioned on c or on their precomputed adaLN outputs `mod`.

        attn_impl "block" with `mod` (the sampler): all blocks as one `dit_block.blocks` call (fused kernels on CUDA);
        "step": `dit_step.blocks` (one persistent kernel a block on CUDA; a static row count).
        """
        if self.cfg.attn_impl in ("block", "step") and mod is not None:
            p = self.variables["params"]
            if self.cfg.scan_layers:
                layers = [jax.tree.map(lambda a, i=i: a[i], p["blocks"]) for i in range(self.cfg.depth)]
            else:
                layers = [p[f"blocks_{i}"] for i in range(self.cfg.depth)]
            if self.cfg.attn_impl == "step":
                return dit_step.blocks(h, mod, layers, self.cfg, xla=blocks_reference)
            return dit_block.blocks(h, mod, layers, self.cfg, max_rows=self.cfg.attn_max_rows, xla=blocks_reference)
        if self.cfg.scan_layers and self.cfg.scan_impl == "buffers" and self.cfg.scan_unroll <= 1 \
                and not self.is_initializing():
            return self._scan_buffers(h, c, mod)
        if self.cfg.scan_layers:
            h, _ = self.blocks(h, c, mod)
        else:
            for i, block in enumerate(self.blocks):
                h, _ = block(h, c, None if mod is None else mod[i])
        return h

    def _scan_buffers(self, h, c, mod):
        """The scanned blocks through `layer_scan.scan_layers` (each block's slice of the stacked params, and of
        `mod` when given), rematerialised per the config as `stack_layers` does."""
        block = DiTBlock(self.cfg, parent=None)  # unbound: applied to each block's slice of the stack

        # c rides in the carry, unchanged: the scan's consts get no gradient, and c's comes from every block.
        def layer(h_c, p_mod, _):
            (h, c), (p, m) = h_c, p_mod
            return block.apply({"params": p}, h, c, m)[0], c

        if self.cfg.remat_policy != "none":
            layer = jax.checkpoint(layer, policy=remat_policy(self.cfg.remat_policy), prevent_cse=False)
        return layer_scan.scan_layers(layer, (h, c), (self.variables["params"]["blocks"], mod))[0]

    def output(self, h: Float[Array, "n s d"], final_mod: Float[Array, "n 2d"]) -> Float[Array, "n t a"]:
        """The last `chunk` tokens through the modulated final layer (final_mod = final_adaLN(silu(c))) -> f32."""
        shift, scale = jnp.split(final_mod, 2, axis=-1)
        h = modulate(self.final_norm(h[:, -self.chunk:]), shift, scale)
        return self.final(h).astype(jnp.float32)

    def _check(self, x_t):
        if x_t.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"DiT x_t: expected [n, {self.chunk}, {self.action_dim}], got {x_t.shape}")

    # ---- the model -----------------------------------------------------------------------------------------------

    def __call__(self, x_t: Float[Array, "n t a"], t: Int[Array, "n"], cog: Float[Array, "n c"],
                 state: Float[Array, "n s"], state_mask: Float[Array, "n s"], action_mask: Float[Array, "n t a"],
                 uncond: Bool[Array, "n"]) -> Float[Array, "n t a"]:
        self._check(x_t)
        z = self.cond_embed(cog, uncond)
        c = z + self.time_embed(t)
        s = self.state_token(state, state_mask)
        h = jnp.concatenate([z[:, None], s[:, None], self.action_tokens(x_t, action_mask)], axis=1)
        h = h + self._pos(0, None)
        h = self.run_blocks(h, c)
        return self.output(h, self.final_adaLN(nn.silu(c)))

    # ---- sampling: `prepare` once, `denoise` per step ------------------------------------------------------------

    def prepare(self, cog: Float[Array, "n c"], state: Float[Array, "n s"], state_mask: Float[Array, "n s"],
                uncond: Bool[Array, "n"], t: Int[Array, "S"]) -> dict:
        """Everything that does not depend on x_t, for the S timesteps t (the same for every row) of a sampler.

        -> {"prefix": [n 2 d] the condition and state tokens, "mod": [L S n 6d] each block's adaLN output at each
        step (one batched matmul over the stacked blocks), "final_mod": [S n 2d] the final layer's}.
        Step i of `denoise` with (prefix, mod[:, i], final_mod[i]) is `__call__` at t[i].
        """
        z = self.cond_embed(cog, uncond)
        c = z[None] + self.time_embed(t)[:, None]                     # [S n d]
        sc = nn.silu(c)
        mod = self._adaln_all(sc.reshape((-1, sc.shape[-1])))                                       # [L S*n 6d]
        mod = mod.reshape(mod.shape[:1] + sc.shape[:2] + mod.shape[-1:])                           # [L S n 6d]
        prefix = jnp.stack([z, self.state_token(state, state_mask)], axis=1) + self._pos(0, 2)
        return {"prefix": prefix, "mod": mod, "final_mod": self.final_adaLN(sc)}

    def denoise(self, x_t: Float[Array, "m t a"], action_mask: Float[Array, "m t a"], prefix: Float[Array, "n 2 d"],
                mod: Float[Array, "L n 6d"], final_mod: Float[Array, "n 2d"], groups: int = 1) -> Float[Array, "n t a"]:
        """One step's eps from `prepare`'s prefix, mod[:, i] and final_mod[i] -> [n t a] f32, n = groups * m.

        The m rows of x_t (and action_mask) serve each of the `groups` consecutive row blocks of the prefix
        (guidance: cond rows then uncond rows, the same x_t), so the action tokens are embedded once.
        """
        self._check(x_t)
        xa = self.action_tokens(x_t, action_mask) + self._pos(2, None)
        xa = jnp.broadcast_to(xa[None], (groups,) + xa.shape).reshape((-1,) + xa.shape[1:])
        h = self.run_blocks(jnp.concatenate([prefix, xa], axis=1), None, mod)
        return self.output(h, final_mod)
