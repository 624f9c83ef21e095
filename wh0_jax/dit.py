"""The DiT-B action decoder (VITRA / CogACT style) in Flax: epsilon prediction over a 16-step action chunk.

Reads like the model:
- condition c = Linear(cog) + timestep_embedding(t), driving adaLN-Zero in every block and the final layer;
- sequence [Linear(cog) | state token | 16 action tokens] + a learned positional embedding of length 18;
  the state token is an MLP of concat(state * state_mask, state_mask) (424 -> 3072 -> 768 -> 768, GELU), the
  action tokens an MLP of concat(x_t * action_mask, action_mask) (384 wide);
- blocks: LayerNorm (no affine) + shift/scale modulation, causal self-attention with RMSNorm on q and k,
  gated residuals; an MLP with tanh-GELU, mlp ratio 4;
- output: the last 16 tokens through the modulated final layer, projected to 192.
The adaLN projections and the final linear start at zero (adaLN-Zero), so an untrained head predicts eps = 0.

During training the cognition feature of some rows is replaced by the learned `uncond` vector (classifier-free
guidance); the caller passes which rows as a bool vector, so dropout and guidance share one code path.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from wh0_jax.paligemma import rms_normalize, stack_layers
from wh0_jax.policy_config import DiTConfig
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


class HeadRMSNorm(nn.Module):
    """RMSNorm over the last axis with a weight starting at one (timm's RmsNorm, used for QK-norm)."""
    eps: float = 1e-6

    @nn.compact
    def __call__(self, x):
        w = self.param("scale", nn.initializers.ones_init(), (x.shape[-1],))
        return (rms_normalize(x, self.eps) * w.astype(jnp.float32)).astype(x.dtype)


def _dense(cfg: DiTConfig, feats: int, name: str, init=_xavier, use_bias: bool = True) -> nn.Dense:
    return nn.Dense(feats, use_bias=use_bias, dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype),
                    kernel_init=init, bias_init=_zeros, name=name)


def _layer_norm(cfg: DiTConfig, name: str) -> nn.LayerNorm:
    return nn.LayerNorm(epsilon=1e-6, use_bias=False, use_scale=False, dtype=jnp.dtype(cfg.dtype), name=name)


class DiTBlock(nn.Module):
    """adaLN-Zero transformer block: (x [n s d], c [n d]) -> (x, None), the form `stack_layers` scans."""
    cfg: DiTConfig

    @nn.compact
    def __call__(self, x, c):
        cfg = self.cfg
        n_heads, d = cfg.heads, cfg.width
        h = d // n_heads
        mod = _dense(cfg, 6 * d, "adaLN", init=_zeros)(nn.silu(c))
        sh1, sc1, g1, sh2, sc2, g2 = jnp.split(mod, 6, axis=-1)

        y = modulate(_layer_norm(cfg, "norm1")(x), sh1, sc1)
        qkv = _dense(cfg, 3 * d, "qkv")(y)
        qkv = qkv.reshape(qkv.shape[:2] + (3, n_heads, h))  # timm layout: [3, heads, head_dim] on the output
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        q = HeadRMSNorm(name="q_norm")(q)
        k = HeadRMSNorm(name="k_norm")(k)
        s = x.shape[1]
        causal = jnp.tril(jnp.ones((s, s), bool))
        logits = jnp.einsum("bqnh,bknh->bnqk", q, k, preferred_element_type=jnp.float32) * (h ** -0.5)
        logits = jnp.where(causal, logits, jnp.finfo(jnp.float32).min)
        probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
        a = jnp.einsum("bnqk,bknh->bqnh", probs, v).reshape(x.shape[:2] + (d,))
        x = x + g1[:, None, :] * _dense(cfg, d, "proj")(a)

        y = modulate(_layer_norm(cfg, "norm2")(x), sh2, sc2)
        y = _dense(cfg, int(d * cfg.mlp_ratio), "fc1")(y)
        y = _dense(cfg, d, "fc2")(nn.gelu(y, approximate=True))
        x = x + g2[:, None, :] * y
        return x, None


class DiT(nn.Module):
    """eps_theta(x_t, t | cog, state): [n 16 192] noisy (normalised) actions -> [n 16 192] predicted noise (f32)."""
    cfg: DiTConfig
    cond_dim: int                 # width of the cognition feature (the backbone's hidden size)
    action_dim: int = ACTION_DIM
    state_dim: int = STATE_DIM
    chunk: int = CHUNK

    @nn.compact
    def __call__(self, x_t: Float[Array, "n t a"], t: Int[Array, "n"], cog: Float[Array, "n c"],
                 state: Float[Array, "n s"], state_mask: Float[Array, "n s"], action_mask: Float[Array, "n t a"],
                 uncond: Bool[Array, "n"]) -> Float[Array, "n t a"]:
        cfg = self.cfg
        dt = jnp.dtype(cfg.dtype)
        pdt = jnp.dtype(cfg.param_dtype)
        d = cfg.width
        if x_t.shape[1:] != (self.chunk, self.action_dim):
            raise ValueError(f"DiT x_t: expected [n, {self.chunk}, {self.action_dim}], got {x_t.shape}")

        # Classifier-free guidance: the learned uncond vector stands in for the cognition feature.
        null = self.param("uncond", nn.initializers.normal(0.02), (self.cond_dim,), pdt)
        cog = jnp.where(uncond[:, None], null.astype(jnp.float32)[None], cog.astype(jnp.float32))
        z = _dense(cfg, d, "z_embed", init=nn.initializers.normal(0.02))(cog.astype(dt))

        te = timestep_embedding(t, 256)
        te = _dense(cfg, d, "t_embed_1", init=nn.initializers.normal(0.02))(te.astype(dt))
        te = _dense(cfg, d, "t_embed_2", init=nn.initializers.normal(0.02))(nn.silu(te))
        c = z + te

        s = jnp.concatenate([state * state_mask, state_mask], axis=-1).astype(dt)
        s = nn.gelu(_dense(cfg, cfg.state_hidden, "state_1")(s), approximate=False)
        s = nn.gelu(_dense(cfg, d, "state_2")(s), approximate=False)
        s = _dense(cfg, d, "state_3")(s)

        xa = jnp.concatenate([x_t * action_mask, action_mask], axis=-1).astype(dt)
        xa = _dense(cfg, d, "x_embed_2")(nn.gelu(_dense(cfg, d, "x_embed_1")(xa), approximate=False))

        pos = self.param("pos_embed", nn.initializers.normal(d ** -0.5), (self.chunk + 2, d), pdt)
        h = jnp.concatenate([z[:, None], s[:, None], xa], axis=1) + pos.astype(dt)[None]

        if cfg.scan_layers:
            h, _ = stack_layers(DiTBlock, cfg, cfg.depth, "blocks")(h, c)
        else:
            for i in range(cfg.depth):
                h, _ = DiTBlock(cfg, name=f"blocks_{i}")(h, c)

        h = h[:, -self.chunk:]
        shift, scale = jnp.split(_dense(cfg, 2 * d, "final_adaLN", init=_zeros)(nn.silu(c)), 2, axis=-1)
        h = modulate(_layer_norm(cfg, "final_norm")(h), shift, scale)
        return _dense(cfg, self.action_dim, "final", init=_zeros)(h).astype(jnp.float32)
