"""The Wh0 policy: PaliGemma2 backbone -> cognition feature -> DiT-B diffusion action decoder.

    params = init(cfg, rng)
    value, metrics = loss(params, cfg, batch, rng)
    actions = sample(params, cfg, obs, rng)          # [b, 16, 192], zero outside obs["action_mask"]

Params: {"backbone": {img, proj, llm} (PaliGemma), "fov": FoV MLP 2 -> width -> width (GELU),
"cog": [1, width] learnable cognition token, "head": the DiT, including its learned `uncond` vector}.

Batch (a dict of arrays; `obs` is the same without "actions"):
    image        uint8   [b, H, W, 3]    RGB, H = W = cfg.backbone.image_size; mapped to [-1, 1] inside
                                         (a float image is taken as already in [-1, 1], as SigLIP normalises)
    tokens       int32   [b, l]          prompt ids, right padded
    token_mask   bool    [b, l]          True on real prompt tokens
    fov          float32 [b, 2]          horizontal / vertical field of view, radians
    state        float32 [b, 212]        normalised hand state (types.STATE_DIM layout)
    state_mask   float32 [b, 212]        1 on valid state dims
    actions      float32 [b, 16, 192]    normalised action chunk (training only)
    action_mask  float32 [b, 16, 192]    1 on supervised dims; at sampling it selects the hand(s) generated
    source       int32   [b]             index into types.SOURCES; "teleop" takes the robot loss weights

The backbone prefix is [image | prompt | FoV token | cognition token]; the cognition feature is the final-norm
hidden state of the last position. The backbone runs once per example; the DiT sees each example `cfg.repeats`
times with independent noise and timesteps (repeated diffusion).

For checks against VITRA: `load(dir)` reads what `wh0 convert vitra` wrote, `obs_from_vitra(...)` turns VITRA's
model inputs into `obs`, `cognition` is the feature the DiT is conditioned on, and `sample(..., noise=x_T)` starts
DDIM from a given noise; `sample_head` is the DiT part of `sample`, from a given cognition feature.
"""
from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from wh0_jax import diffusion, types
from wh0_jax.dit import DiT
from wh0_jax.paligemma import PaliGemma
from wh0_jax.paligemma import init_params as _init_backbone
from wh0_jax.policy_config import DiffusionConfig, DiTConfig, PolicyConfig

__all__ = ["PolicyConfig", "DiTConfig", "DiffusionConfig", "init", "loss", "sample", "example_batch",
           "encode", "cognition", "head_eps", "sample_head", "trainable_mask", "cast_compute", "unstack_layers",
           "unstacked_config", "pack_projections", "packed_config", "adapt_layout", "load", "obs_from_vitra",
           "BATCH_KEYS", "OBS_KEYS"]

OBS_KEYS = ("image", "tokens", "token_mask", "fov", "state", "state_mask", "action_mask", "source")
BATCH_KEYS = OBS_KEYS + ("actions",)
_COG_INIT_ID = 10  # VITRA starts the cognition token from this row of the word embedding


class FovEncoder(nn.Module):
    """FoV [b 2] (radians) -> one prefix token [b width]: Linear-GELU-Linear."""
    width: int
    dtype: str = "float32"
    param_dtype: str = "float32"

    @nn.compact
    def __call__(self, fov):
        init = nn.initializers.normal(0.02)
        dense = lambda name: nn.Dense(self.width, dtype=jnp.dtype(self.dtype), param_dtype=jnp.dtype(self.param_dtype),
                                      kernel_init=init, bias_init=init, name=name)
        token = dense("fc2")(nn.gelu(dense("fc1")(fov), approximate=False))
        # At batch 1 XLA turned fc2 into a multiply + reduce and fused it into the prefix's concatenate, where every
        # output element redid the 2304-long sum. Behind the barrier fc2 stays its own kernels; it changes no number.
        return jax.lax.optimization_barrier(token)


def _backbone(cfg: PolicyConfig) -> PaliGemma:
    return PaliGemma(cfg.backbone)


def _fov(cfg: PolicyConfig) -> FovEncoder:
    return FovEncoder(cfg.backbone.width, cfg.backbone.dtype, cfg.backbone.param_dtype)


def _head(cfg: PolicyConfig) -> DiT:
    return DiT(cfg.dit, cond_dim=cfg.backbone.width, action_dim=cfg.action_dim, state_dim=cfg.state_dim,
               chunk=cfg.chunk)


# --------------------------------------------------------------------------------------------------------------
# Parameters
# --------------------------------------------------------------------------------------------------------------

def init(cfg: PolicyConfig, rng: jax.Array) -> dict:
    """Random policy parameters {"backbone", "fov", "cog", "head"} (fp32 unless cfg says otherwise)."""
    return _init(cfg, rng)


@jax.jit(static_argnums=0)  # one compiled init instead of thousands of eager ops
def _init(cfg: PolicyConfig, rng: jax.Array) -> dict:
    r_bb, r_fov, r_head = jax.random.split(rng, 3)
    backbone = _init_backbone(cfg.backbone, r_bb)
    fov = _fov(cfg).init(r_fov, jnp.zeros((1, types.FOV_DIM), jnp.float32))["params"]
    emb = backbone["llm"]["embedder"]["embedding"]
    cog = emb[min(_COG_INIT_ID, emb.shape[0] - 1)][None].astype(jnp.dtype(cfg.backbone.param_dtype))
    n = 1
    head = _head(cfg).init(
        r_head, jnp.zeros((n, cfg.chunk, cfg.action_dim)), jnp.zeros((n,), jnp.int32),
        jnp.zeros((n, cfg.backbone.width)), jnp.zeros((n, cfg.state_dim)), jnp.zeros((n, cfg.state_dim)),
        jnp.zeros((n, cfg.chunk, cfg.action_dim)), jnp.zeros((n,), bool))["params"]
    return {"backbone": backbone, "fov": fov, "cog": cog, "head": head}


_COMPUTE_LEAVES = ("kernel", "embedding")


def cast_compute(params: dict, cfg: PolicyConfig) -> dict:
    """Kernels and embeddings in their module's compute dtype: what every matmul casts them to anyway.

    The same numbers as letting each layer cast its own weights, done once over the whole tree: inside the
    scanned layer stack, a per-layer cast re-reads each fp32 layer in the forward, the rematerialised forward and
    the backward, and copies it out of the stack first. Under autodiff, the gradient comes back through the cast
    to the fp32 leaves (bf16 weight gradients, as PyTorch autocast computes them).
    """
    def cast(path, x):
        if getattr(path[-1], "key", None) not in _COMPUTE_LEAVES:
            return x
        dt = jnp.dtype(cfg.dit.dtype if getattr(path[0], "key", None) == "head" else cfg.backbone.dtype)
        return x.astype(dt) if x.dtype != dt else x
    return jax.tree_util.tree_map_with_path(cast, params)


# The scanned layer stacks: (path of the module, name of its stack); unscanned, layer i is `name_{i}` there.
_STACKS = ((("backbone", "img"), "blocks"), (("backbone", "llm"), "layers"), (("head",), "blocks"))


def _layer(a, i: int):
    """Slice i of a stacked leaf (an array, or the abstract value of one)."""
    if isinstance(a, jax.ShapeDtypeStruct):
        return jax.ShapeDtypeStruct(a.shape[1:], a.dtype)
    return a[i]


def unstacked_config(cfg: PolicyConfig) -> PolicyConfig:
    """cfg with every layer stack unscanned (the vision tower, the decoder, the DiT): one module per layer."""
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, scan_layers=False),
                               dit=dataclasses.replace(cfg.dit, scan_layers=False))


def unstack_layers(params: dict, parts=("backbone", "head")) -> dict:
    """Params of scanned stacks -> the same numbers in the layout of `unstacked_config`: each stack's [L, ...]
    leaves become L subtrees `name_0` ... `name_{L-1}` (each layer its own arrays, so nothing is sliced out of a
    stack when a layer runs). Only the stacks under `parts` (top-level keys) that the tree has; those already
    unstacked are left as they are."""
    out = dict(params)
    for path, name in _STACKS:
        if path[0] not in parts:
            continue
        node = out
        for key in path:  # copy the dicts on the way down: the caller's tree is not changed
            if key not in node:
                node = None
                break
            node[key] = dict(node[key])
            node = node[key]
        if node is None or name not in node:
            continue
        stacked = node.pop(name)
        depth = {int(x.shape[0]) for x in jax.tree.leaves(stacked)}
        if len(depth) != 1:
            raise ValueError(f"params/{'/'.join(path)}/{name}: leaves disagree on the layer count {sorted(depth)}")
        for i in range(depth.pop()):
            node[f"{name}_{i}"] = jax.tree.map(lambda a: _layer(a, i), stacked)
    return out


def packed_config(cfg: PolicyConfig) -> PolicyConfig:
    """cfg whose backbone params hold packed projections (`pack_projections`)."""
    return dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, packed_projections=True))


# (the packed leaf, the projections it packs) per block: the decoder's and the vision tower's.
_PACKS = {("backbone", "llm"): (("qkv", ("q", "k", "v")), ("gate_up", ("gate", "up"))),
          ("backbone", "img"): (("qkv", ("q", "k", "v")),)}


def pack_projections(params: dict) -> dict:
    """Params -> the same numbers in the layout of `packed_config`: in every decoder block q, k, v become one
    "qkv" kernel (concatenated along the heads) and gate, up one "gate_up" (along the MLP width); in every vision
    block q, k, v become one "qkv" (kernel and bias). Stacked and unstacked layouts alike; the caller's tree is
    not changed, and an already packed tree comes back as it was."""
    out = dict(params)
    for path, packs in _PACKS.items():
        parent = out
        for key in path:
            parent[key] = dict(parent[key])
            parent = parent[key]
        for name, block in list(parent.items()):
            if not isinstance(block, dict) or not (name in ("layers", "blocks") or name.startswith(("layers_",
                                                                                                "blocks_"))):
                continue
            stacked = 1 if name in ("layers", "blocks") else 0  # the leading layer axis of a scanned stack
            block = dict(block)
            for packed, parts in packs:
                if not all(pt in block for pt in parts):
                    continue
                leaves = [block.pop(pt) for pt in parts]
                # kernel [(L,) d, f, ...] on its first feature axis; bias [(L,) f, ...] on its first axis
                block[packed] = {k: jnp.concatenate([lf[k] for lf in leaves], axis=stacked + (k == "kernel"))
                                 for k in leaves[0]}
            parent[name] = block
    return out


def padded_vision_mlp(cfg: PolicyConfig, multiple: int) -> int:
    """The vision MLP's width rounded up to `multiple` (SigLIP So400m's 4304 -> 4352 for 128)."""
    return -(-cfg.backbone.vision_mlp // multiple) * multiple


def pad_vision_mlp(params: dict, width: int) -> dict:
    """Params -> the same function with every vision block's MLP `width` wide: fc1's kernel and bias get zero
    columns, fc2's kernel zero rows (gelu(0) = 0, so the extra units add exact zeros). The GEMMs then take a
    width that tiles (XLA otherwise pads fc2's kernel to a tile multiple inside every call). Stacked and unstacked
    layouts alike; the caller's tree is not changed; a tree already that wide comes back as it was."""
    out = dict(params)
    if "img" not in out.get("backbone", {}):
        return out
    out["backbone"] = dict(out["backbone"])
    img = out["backbone"]["img"] = dict(out["backbone"]["img"])
    for name, block in list(img.items()):
        if not isinstance(block, dict) or not (name == "blocks" or name.startswith("blocks_")) or "fc1" not in block:
            continue
        lead = 1 if name == "blocks" else 0  # the leading layer axis of a scanned stack
        fc1, fc2 = block["fc1"], block["fc2"]
        extra = width - fc1["kernel"].shape[lead + 1]
        if extra < 0:
            raise ValueError(f"params/backbone/img/{name}/fc1: width {fc1['kernel'].shape[lead + 1]} > {width}")
        if extra == 0:
            continue

        def pad(x, axis):
            widths = [(0, 0)] * x.ndim
            widths[axis] = (0, extra)
            return jnp.pad(x, widths)

        block = dict(block)
        block["fc1"] = {**fc1, "kernel": pad(fc1["kernel"], lead + 1), "bias": pad(fc1["bias"], lead)}
        block["fc2"] = {**fc2, "kernel": pad(fc2["kernel"], lead)}
        img[name] = block
    return out


def adapt_layout(params: dict, cfg: PolicyConfig) -> dict:
    """Params in the layout checkpoints hold (scanned stacks, separate projections) -> the layout cfg's modules
    read: the stacks cfg unscans unstacked (`unstack_layers`), projections packed when cfg packs them
    (`pack_projections`). A tree already in that layout comes back as it was."""
    parts = tuple(p for p, scanned in (("backbone", cfg.backbone.scan_layers), ("head", cfg.dit.scan_layers))
                  if not scanned)
    if parts:
        params = unstack_layers(params, parts)
    return pack_projections(params) if cfg.backbone.packed_projections else params


def trainable_mask(params: dict, cfg: PolicyConfig) -> dict:
    """Pytree of bools like `params`: False on the vision tower when cfg.freeze_vision, True elsewhere."""
    mask = jax.tree.map(lambda _: True, params)
    if cfg.freeze_vision:
        mask["backbone"] = dict(mask["backbone"])
        mask["backbone"]["img"] = jax.tree.map(lambda _: False, params["backbone"]["img"])
    return mask


# --------------------------------------------------------------------------------------------------------------
# Forward pieces
# --------------------------------------------------------------------------------------------------------------

def _check(batch: dict, keys: tuple[str, ...], cfg: PolicyConfig) -> None:
    missing = [k for k in keys if k not in batch]
    if missing:
        raise KeyError(f"policy batch is missing {missing}; expected keys {list(keys)}")
    b = batch["image"].shape[0]
    s = cfg.backbone.image_size
    want = {"image": (b, s, s, 3), "fov": (b, types.FOV_DIM), "state": (b, cfg.state_dim),
            "state_mask": (b, cfg.state_dim), "action_mask": (b, cfg.chunk, cfg.action_dim),
            "actions": (b, cfg.chunk, cfg.action_dim), "source": (b,)}
    for k, shape in want.items():
        if k in keys and tuple(batch[k].shape) != shape:
            raise ValueError(f"policy batch[{k!r}]: expected shape {shape}, got {tuple(batch[k].shape)}")
    if batch["tokens"].shape != batch["token_mask"].shape or batch["tokens"].shape[0] != b:
        raise ValueError(f"policy batch: tokens {tuple(batch['tokens'].shape)} and token_mask "
                         f"{tuple(batch['token_mask'].shape)} must both be [{b}, l]")


def encode(params: dict, cfg: PolicyConfig, obs: dict) -> Float[Array, "b width"]:
    """Backbone over [image | prompt | FoV | cog] -> the cognition feature (float32) [b, width].

    With cfg.freeze_vision the vision tower runs under stop_gradient: no gradient reaches backbone.img.
    """
    bb = dict(params["backbone"])
    if cfg.freeze_vision:
        bb["img"] = jax.lax.stop_gradient(bb["img"])
    image = obs["image"]
    pixels = image.astype(jnp.float32) if jnp.issubdtype(image.dtype, jnp.floating) else (
        image.astype(jnp.float32) / 127.5 - 1.0)
    b = pixels.shape[0]
    fov = _fov(cfg).apply({"params": params["fov"]}, obs["fov"].astype(jnp.float32))
    cog = jnp.broadcast_to(params["cog"].astype(fov.dtype)[None], (b, 1, params["cog"].shape[-1]))
    extra = jnp.concatenate([fov[:, None, :], cog], axis=1)
    keep = 1 if cfg.cognition_only_last_layer else None
    hidden = _backbone(cfg).apply({"params": bb}, pixels, obs["tokens"], obs["token_mask"], extra=extra,
                                  keep_last=keep)
    return hidden[:, -1].astype(jnp.float32)


def cognition(params: dict, cfg: PolicyConfig, obs: dict) -> Float[Array, "b width"]:
    """The feature the DiT is conditioned on (final-norm hidden state of the cognition token) -> [b, width]."""
    return encode(params, cfg, obs)


def head_eps(params: dict, cfg: PolicyConfig, x_t, t, cog, state, state_mask, action_mask, uncond):
    """The DiT's epsilon prediction -> [n, 16, 192] float32 (`uncond` [n] bool swaps cog for the uncond vector)."""
    return _head(cfg).apply({"params": params["head"]}, x_t, t, cog, state, state_mask, action_mask, uncond)


def _repeat(x: Array, r: int) -> Array:
    """[b ...] -> [b * r ...], example-major (row j * r + i is example j).

    Example-major keeps each example's repeats next to it, so a batch sharded over devices stays sharded the same
    way after the repeat (repeat-major would make XLA replicate the repeated arrays across a data x fsdp mesh).
    """
    return jnp.broadcast_to(x[:, None], (x.shape[0], r) + x.shape[1:]).reshape((x.shape[0] * r,) + x.shape[1:])


def _source_weights(cfg: PolicyConfig, source) -> tuple[Array, Array]:
    """Per-example (wrist, joints) loss weights -> ([b], [b]) float32."""
    robot = np.zeros(len(types.SOURCES), bool)
    for name in types.ROBOT_SOURCES:
        robot[types.source_id(name)] = True
    is_robot = jnp.asarray(robot)[source.astype(jnp.int32)]
    wrist = jnp.where(is_robot, cfg.robot_wrist_weight, cfg.human_wrist_weight).astype(jnp.float32)
    joints = jnp.where(is_robot, cfg.robot_joint_weight, cfg.human_joint_weight).astype(jnp.float32)
    return wrist, joints


def _safe_div(a, b):
    return jnp.where(b > 0, a / jnp.maximum(b, 1e-12), 0.0)


# --------------------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------------------

def loss(params: dict, cfg: PolicyConfig, batch: dict, rng: jax.Array) -> tuple[Float[Array, ""], dict]:
    """Masked epsilon-MSE of repeated diffusion -> (scalar loss, metrics).

    Per component (types.components()): sum((eps_hat - eps)^2 * mask) / sum(mask), times its per-source
    weight; components averaged with weights = their active (example, frame) counts, as VITRA.
    metrics: "loss", "loss/<component>" (unweighted), "per_example_loss" [b] (same formula per example).
    """
    _check(batch, BATCH_KEYS, cfg)
    b = batch["image"].shape[0]
    r = cfg.repeats
    cog = encode(params, cfg, batch)

    r_t, r_noise, r_drop = jax.random.split(rng, 3)
    n = r * b
    x0 = _repeat(batch["actions"].astype(jnp.float32), r)
    amask = _repeat(batch["action_mask"].astype(jnp.float32), r)
    t = jax.random.randint(r_t, (n,), 0, cfg.diffusion.num_steps)
    noise = jax.random.normal(r_noise, x0.shape, jnp.float32)
    drop = jax.random.bernoulli(r_drop, cfg.cond_dropout, (n,))
    acp = jnp.asarray(diffusion.alphas_cumprod(cfg.diffusion), jnp.float32)
    x_t = diffusion.q_sample(x0, t, noise, acp) * amask
    eps = head_eps(params, cfg, x_t, t, _repeat(cog, r), _repeat(batch["state"].astype(jnp.float32), r),
                   _repeat(batch["state_mask"].astype(jnp.float32), r), amask, drop)

    sq = ((eps - noise) ** 2 * amask).reshape(b, r, cfg.chunk, cfg.action_dim)
    m = amask.reshape(b, r, cfg.chunk, cfg.action_dim)
    w_wrist, w_joints = _source_weights(cfg, batch["source"])
    metrics = {}
    tot_num = tot_den = jnp.zeros((), jnp.float32)
    ex_num = ex_den = jnp.zeros((b,), jnp.float32)
    for name, sl in types.components().items():
        w = w_wrist if name.endswith("wrist") else w_joints
        sq_e = sq[..., sl].sum(axis=(1, 2, 3))                     # [b]
        m_e = m[..., sl].sum(axis=(1, 2, 3))                       # [b]
        frames_e = m[..., sl].max(axis=-1).sum(axis=(1, 2))        # [b] active (repeat, frame) pairs
        metrics[f"loss/{name}"] = _safe_div(sq_e.sum(), m_e.sum())
        comp = _safe_div((w * sq_e).sum(), m_e.sum())
        tot_num = tot_num + comp * frames_e.sum()
        tot_den = tot_den + frames_e.sum()
        ex_num = ex_num + _safe_div(w * sq_e, m_e) * frames_e
        ex_den = ex_den + frames_e
    value = _safe_div(tot_num, tot_den)
    metrics["loss"] = value
    metrics["per_example_loss"] = _safe_div(ex_num, ex_den)
    return value, metrics


def sample(params: dict, cfg: PolicyConfig, obs: dict, rng: jax.Array,
           cfg_scale: float | None = None, noise: Float[Array, "b 16 192"] | None = None) -> Float[Array, "b 16 192"]:
    """DDIM (cfg.diffusion.sample_steps, eta 0) with classifier-free guidance -> actions [b, 16, 192].

    One code path for every guidance scale (default cfg.diffusion.cfg_scale): cond and uncond share one
    doubled DiT batch and the same noise. obs["action_mask"] (right hand when absent) is re-applied every step
    and to the output. noise: the initial x_T [b, 16, 192] (drawn from rng when None).
    """
    if "action_mask" not in obs:  # the paper's default: the right hand
        b = obs["image"].shape[0]
        right = jnp.asarray(types.hand_action_mask(("right",), cfg.chunk))[:, : cfg.action_dim]
        obs = dict(obs, action_mask=jnp.broadcast_to(right, (b, cfg.chunk, cfg.action_dim)))
    _check(obs, tuple(k for k in OBS_KEYS if k != "source"), cfg)
    scale = cfg.diffusion.cfg_scale if cfg_scale is None else cfg_scale
    cog = encode(params, cfg, obs)
    b = cog.shape[0]
    want = (b, cfg.chunk, cfg.action_dim)
    if noise is not None and tuple(noise.shape) != want:
        raise ValueError(f"sample: noise must have shape {want}, got {tuple(noise.shape)}")
    x_T = jax.random.normal(rng, want, jnp.float32) if noise is None else jnp.asarray(noise, jnp.float32)
    return sample_head(params, cfg, cog, obs["state"], obs["state_mask"], obs["action_mask"], x_T, scale)


def sample_head(params: dict, cfg: PolicyConfig, cog: Float[Array, "b width"], state: Float[Array, "b 212"],
                state_mask: Float[Array, "b 212"], action_mask: Float[Array, "b 16 192"],
                x_T: Float[Array, "b 16 192"], scale: float | Float[Array, ""]) -> Float[Array, "b 16 192"]:
    """The DiT part of `sample`: guided DDIM from x_T given the cognition feature -> actions [b, 16, 192].

    The same numbers as DDIM over `head_eps` of the doubled (cond | uncond) batch with `diffusion.guided_eps`,
    with the work that does not depend on x_t done once: the condition and state tokens, and the adaLN
    modulations of every block at every step in one matmul (`DiT.prepare`); each step then runs `DiT.denoise`.
    """
    head, variables = _head(cfg), {"params": params["head"]}
    b = cog.shape[0]
    two = lambda x: jnp.concatenate([x, x], axis=0)
    uncond = jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)], axis=0)
    amask = action_mask.astype(jnp.float32)
    ts = jnp.asarray(diffusion.ddim_timesteps(cfg.diffusion))
    pre = head.apply(variables, two(cog), two(state.astype(jnp.float32)), two(state_mask.astype(jnp.float32)),
                     uncond, ts, method=DiT.prepare)

    def step_eps(x, i):
        mod = jax.lax.dynamic_index_in_dim(pre["mod"], i, axis=1, keepdims=False)
        final_mod = jax.lax.dynamic_index_in_dim(pre["final_mod"], i, axis=0, keepdims=False)
        e = head.apply(variables, x, amask, pre["prefix"], mod, final_mod, groups=2, method=DiT.denoise)
        return diffusion.guide(e, scale)

    return diffusion.ddim_loop(step_eps, x_T, cfg.diffusion, mask=amask)


def example_batch(cfg: PolicyConfig, batch_size: int, rng: jax.Array, prompt_len: int = 8,
                  hands: tuple[str, ...] = ("right",)) -> dict:
    """A valid random batch with every key of BATCH_KEYS (see the module docstring for shapes and dtypes)."""
    return _example_batch(cfg, batch_size, rng, prompt_len, tuple(hands))


@jax.jit(static_argnums=(0, 1, 3, 4))
def _example_batch(cfg: PolicyConfig, batch_size: int, rng: jax.Array, prompt_len: int,
                   hands: tuple[str, ...]) -> dict:
    ks = jax.random.split(rng, 7)
    b, s = batch_size, cfg.backbone.image_size
    image = jax.random.randint(ks[0], (b, s, s, 3), 0, 256, jnp.int32).astype(jnp.uint8)
    lens = jax.random.randint(ks[1], (b,), 1, prompt_len + 1)
    token_mask = jnp.arange(prompt_len)[None] < lens[:, None]
    tokens = jnp.where(token_mask, jax.random.randint(ks[2], (b, prompt_len), 3, cfg.backbone.vocab_size), 0)
    fov = jax.random.uniform(ks[3], (b, types.FOV_DIM), jnp.float32, 0.6, 1.4)
    state_mask = jnp.broadcast_to(jnp.asarray(types.hand_state_mask(hands)), (b, cfg.state_dim))
    state = jax.random.normal(ks[4], (b, cfg.state_dim), jnp.float32) * state_mask
    action_mask = jnp.broadcast_to(jnp.asarray(types.hand_action_mask(hands, cfg.chunk)),
                                   (b, cfg.chunk, cfg.action_dim))
    actions = jax.random.normal(ks[5], (b, cfg.chunk, cfg.action_dim), jnp.float32) * action_mask
    source = jax.random.randint(ks[6], (b,), 0, len(types.SOURCES), jnp.int32)
    return {"image": image, "tokens": tokens.astype(jnp.int32), "token_mask": token_mask, "fov": fov,
            "state": state, "state_mask": state_mask.astype(jnp.float32), "actions": actions,
            "action_mask": action_mask.astype(jnp.float32), "source": source}


# --------------------------------------------------------------------------------------------------------------
# Imported models
# --------------------------------------------------------------------------------------------------------------

def load(path: str) -> tuple[PolicyConfig, dict]:
    """(policy config, params) of a params export: a run directory or what `wh0 convert vitra` wrote."""
    from wh0_jax.train import checkpoint  # the export format lives with the trainer

    cfg, params, _, _ = checkpoint.load_params(path)
    return cfg.policy, params


def obs_from_vitra(pixel_values, input_ids, attention_mask, fov, current_state, current_state_mask, action_mask,
                   *, image_token_id: int = 257152) -> dict:
    """VITRA's model inputs (numpy) -> our `obs`.

    pixel_values [b, 3, H, W] float (SigLIP-normalised, [-1, 1]); input_ids / attention_mask [b, n] with the image
    placeholders (`image_token_id`, PaliGemma's <image>) leading every row and right padding; fov [b, 2];
    current_state / current_state_mask [b, 212]; action_mask [b, 16, 192] (bool or float).
    """
    ids = np.asarray(input_ids)
    am = np.asarray(attention_mask).astype(bool)
    is_img = ids == image_token_id
    p = int(is_img[0].sum())
    if p == 0 or not (is_img[:, :p].all() and not is_img[:, p:].any()):
        raise ValueError(f"obs_from_vitra: every row of input_ids must start with the same number of image tokens "
                         f"({image_token_id}) and have none after them; counts per row {is_img.sum(1).tolist()}")
    if not am[:, :p].all():
        raise ValueError("obs_from_vitra: attention_mask is False on image placeholder tokens")
    return {"image": np.asarray(pixel_values, np.float32).transpose(0, 2, 3, 1),
            "tokens": ids[:, p:].astype(np.int32), "token_mask": am[:, p:],
            "fov": np.asarray(fov, np.float32), "state": np.asarray(current_state, np.float32),
            "state_mask": np.asarray(current_state_mask, np.float32),
            "action_mask": np.asarray(action_mask, np.float32)}
