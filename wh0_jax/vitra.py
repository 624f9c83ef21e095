"""VITRA's released model (`weights.pt`, its JSON config, its dataset statistics) -> our params and config.

VITRA (the human-video-pretrained model Wh0 fine-tunes) ships a PyTorch state dict of its `VITRA_Paligemma` module,
loaded there with `load_state_dict(strict=True)`; it was written against transformers 4.47 and timm 0.9. For a
policy config with backbone width W, DiT width d (h heads), action width A = 192, state width S = 212, chunk T:

    backbone.*                                  transformers PaliGemmaForConditionalGeneration, 4.x names
                                                (`vision_tower.vision_model.*`, `multi_modal_projector.*`,
                                                `language_model.model.*`) -> params["backbone"] through
                                                wh0_jax.hf's rename table (5.x names are read too)
    backbone.language_model.lm_head.weight      tied to the word embedding: reported as ignored
    fov_encoder.projector.{0,2}.{weight,bias}   Linear(2, W) - GELU - Linear(W, W) -> params["fov"]["fc1" / "fc2"]
    cognition_token                   [W]       -> params["cog"] [1, W]
    act_model.net.x_embedder.projector.{0,2}    Linear(2A, d) - GELU - Linear(d, d) -> head x_embed_1 / x_embed_2
    act_model.net.t_embedder.mlp.{0,2}          Linear(256, d) - SiLU - Linear(d, d) -> head t_embed_1 / t_embed_2
    act_model.net.z_embedder.linear             Linear(W, d) -> head z_embed
    act_model.net.z_embedder.uncondition [1, W] -> head uncond [W]
    act_model.net.state_embedder.projector.{0,2,4}  Linear(2S, 4d) - GELU - Linear(4d, d) - GELU - Linear(d, d)
                                                -> head state_1 / state_2 / state_3 (so DiTConfig.state_hidden = 4d)
    act_model.net.positional_embedding [T+2, d] -> head pos_embed
    act_model.net.blocks.{i}.attn.qkv          [3d, d] (output laid out [3, h, d/h], as ours) -> blocks qkv
    act_model.net.blocks.{i}.attn.{q,k}_norm.weight [d/h] -> blocks q_norm / k_norm scale
    act_model.net.blocks.{i}.attn.proj, .mlp.fc1, .mlp.fc2, .adaLN_modulation.1 -> blocks proj / fc1 / fc2 / adaLN
    act_model.net.final_layer.linear, .adaLN_modulation.1 -> head final / final_adaLN

Every torch `Linear` weight is [out, in]; our kernels are [in, out] (transposed). Per-layer tensors are stacked on a
leading layer axis (or kept as `name_{i}` entries for a config with scan_layers off). The sizes of the architecture
are read from the tensor shapes over a named config (`derive_config`); VITRA's JSON config is checked against them.

How VITRA computes, and how our model matches it (defaults unchanged: each point already holds or is a config field):
1. Scaling of the inserted tokens. transformers 4.47's Gemma2Model multiplies every `inputs_embeds` row by
   sqrt(W), and its `get_image_features` divides the projector output by sqrt(W) first. VITRA puts the raw FoV
   embedding and the raw cognition token into `inputs_embeds`, so both enter the decoder times sqrt(W), while image
   and text rows come out as in transformers 5.x. `PaliGemmaConfig.extra_embed_scale = "sqrt_width"` (the default)
   is that; "none" would be the 5.x reading.
2. Sequence and positions. VITRA builds [256 image placeholders | <bos> prompt \\n | padding] + [FoV, cognition]
   and moves the valid tokens to the left (`move_masked_to_left`), then uses positions 1..n. We keep
   [image | prompt with padding | FoV | cognition] and number positions by the running count of valid tokens, the
   same numbers on every valid token. `wh0_jax.policy.obs_from_vitra` takes VITRA's ids as they are (the "\\n"
   that PaliGemma's processor appends included; `wh0_jax.tokenizer.tokenize` writes <bos> prompt without it).
3. Prefix mask. VITRA calls PaliGemma's `_update_causal_mask(..., is_training=False)`: full attention over the
   prefix, padded keys masked. Ours is the same prefix-LM mask.
4. Where the cognition feature is read. `extract_cognition_token` gathers the final-norm hidden state
   (`hidden_states[-1]`, after Gemma2's final RMSNorm) at the last valid position, which after the move to the left
   is the cognition token. Ours reads the last position, which is always the cognition token.
5. DiT mask. Every VITRA DiT block adds a strictly-upper-triangular -inf mask: causal over [z | state | 16 actions].
   Ours is the same causal mask.
6. Embedder depths and activations: as listed above (exact-erf GELU in the action, state and FoV MLPs, SiLU in the
   timestep MLP, tanh-GELU in the block MLPs); ours has the same depths and activations.
7. Timestep embedding: 256 frequencies exp(-ln(10000) i / 128), [cos | sin], on the raw integer timestep (0..99;
   DDIM passes the original timesteps 90, 80, ..., 0): ours is the same.
8. qk-norm: timm `RmsNorm` (eps 1e-6, learned weight) over each head's d/h values of q and k, after the qkv split
   and before the 1/sqrt(d/h) scaling. With timm 0.9.10 and no apex it computes x * rsqrt(var(x) + eps) * w, var
   the unbiased variance (`torch.var`'s default: mean removed, divided by d/h - 1), not a mean square:
   `DiTConfig.qk_norm = "vitra"` (the default, and what `wh0 convert vitra` writes) is that; "rms" is a true RMS.
9. Classifier-free guidance: the `uncondition` vector replaces the cognition feature *before* z_embedder (also
   training-time dropout, p = 0.1); guidance eps_u + s (eps_c - eps_u) on all 192 channels (VITRA splits at
   `in_channels` = 384, past the end of its 192 outputs): ours is the same.
10. DDIM: VITRA re-masks only the DiT input (x * mask) and the final sample; we also re-mask x after every step.
    DDIM updates each element on its own, so the active dims are the same and the inactive ones are zero in both.

Fields of VITRA's JSON config that its code ignores: `action_model.hidden_size` (1024 in the release; the DiT size
comes from `model_type` alone). The human statistics' per-hand state vectors hold the hand's 51 values and 10 MANO
betas; `wh0_jax.data.stats.read_stats` keeps the 51.

Not visible in VITRA's public code (assumed, state here so a parity run can check them): the FoV MLP's activation
(its `MLPProjector` lives outside the published files; taken as Prismatic's gelu-mlp, exact GELU); whether its
Gemma2 ran eager attention with the 50.0 logit soft-cap (transformers 4.47's default for Gemma2) or SDPA without it
(`--set policy.backbone.attn_softcap=None` reproduces the latter); the diffusion factory's timestep rescaling (off
in DiT's `create_diffusion`).
"""
from __future__ import annotations

import dataclasses
import glob
import json
import os
from typing import Any, Callable, Mapping

import ml_dtypes
import numpy as np

from wh0_jax import hf
from wh0_jax.hf import CheckpointError
from wh0_jax.policy_config import PolicyConfig

# VITRA's DiT sizes (`DiT_models` in its action model): model_type -> (depth, width, heads).
DIT_SIZES = {"DiT-T": (3, 256, 4), "DiT-S": (6, 384, 4), "DiT-M": (12, 384, 6), "DiT-B": (12, 768, 12),
             "DiT-L": (24, 1024, 16)}
LM_HEAD = "backbone.language_model.lm_head.weight"
EMBED = "backbone.language_model.model.embed_tokens.weight"
_NET = "act_model.net."


@dataclasses.dataclass(frozen=True)
class Entry:
    """One tensor of VITRA's state dict: where it goes in our params and how it is reshaped."""
    path: tuple[str, ...]                 # our pytree path (the stacked path for a per-layer tensor)
    shape: tuple[int, ...]                # VITRA's shape
    fn: Callable[[np.ndarray], np.ndarray]   # VITRA -> ours
    inv: Callable[[np.ndarray], np.ndarray]  # ours -> VITRA
    layer: int | None = None              # the layer index of a per-layer tensor
    stack_at: int | None = None           # index in `path` of the layer container ("blocks", "layers")
    scanned: bool = True                  # stacked on a leading axis (else `container_{layer}` entries)

    def target(self) -> tuple[str, ...]:
        """Our path for this tensor (per-layer entries of an unscanned config get `name_{i}`)."""
        if self.layer is None or self.scanned:
            return self.path
        i = self.stack_at
        return self.path[:i] + (f"{self.path[i]}_{self.layer}",) + self.path[i + 1:]


def _T(x):
    return x.T


def _same(x):
    return x


def layout(cfg: PolicyConfig) -> dict[str, Entry]:
    """Every key of VITRA's state dict for this architecture (transformers 4.x names) -> its Entry."""
    d, W = cfg.dit.width, cfg.backbone.width
    if cfg.dit.state_hidden != 4 * d:
        raise ValueError(f"VITRA's state embedder is 2S -> 4d -> d -> d: DiTConfig.state_hidden must be "
                         f"4 * width = {4 * d}, got {cfg.dit.state_hidden}")
    if d % cfg.dit.heads:
        raise ValueError(f"DiTConfig.width {d} is not divisible by heads {cfg.dit.heads}")
    out: dict[str, Entry] = {}
    b = cfg.backbone
    for rule in hf.backbone_rules():
        depth = hf.rule_depth(rule, b)
        fn = (lambda r: lambda x: r.fn(x, b))(rule)
        inv = (lambda r: lambda x: hf.rule_inverse(r, x, b))(rule)
        path = ("backbone",) + rule.path
        for layer in (range(depth) if depth is not None else (None,)):
            key = "backbone." + hf.hf4_name(hf.rule_name(rule, layer))
            out[key] = Entry(path, tuple(rule.shape(b)), fn, inv, layer, 2 if layer is not None else None,
                             b.scan_layers)

    def linear(key, path, n_out, n_in, layer=None, stack_at=None):
        for suffix, leaf, shape, f in (("weight", "kernel", (n_out, n_in), _T), ("bias", "bias", (n_out,), _same)):
            out[f"{key}.{suffix}"] = Entry(path + (leaf,), shape, f, f, layer, stack_at, cfg.dit.scan_layers
                                           if path[0] == "head" else True)

    linear("fov_encoder.projector.0", ("fov", "fc1"), W, 2)
    linear("fov_encoder.projector.2", ("fov", "fc2"), W, W)
    out["cognition_token"] = Entry(("cog",), (W,), lambda x: x[None], lambda x: x[0])
    A, S, T = cfg.action_dim, cfg.state_dim, cfg.chunk
    linear(_NET + "x_embedder.projector.0", ("head", "x_embed_1"), d, 2 * A)
    linear(_NET + "x_embedder.projector.2", ("head", "x_embed_2"), d, d)
    linear(_NET + "t_embedder.mlp.0", ("head", "t_embed_1"), d, 256)
    linear(_NET + "t_embedder.mlp.2", ("head", "t_embed_2"), d, d)
    linear(_NET + "z_embedder.linear", ("head", "z_embed"), d, W)
    out[_NET + "z_embedder.uncondition"] = Entry(("head", "uncond"), (1, W), lambda x: x[0], lambda x: x[None])
    linear(_NET + "state_embedder.projector.0", ("head", "state_1"), 4 * d, 2 * S)
    linear(_NET + "state_embedder.projector.2", ("head", "state_2"), d, 4 * d)
    linear(_NET + "state_embedder.projector.4", ("head", "state_3"), d, d)
    out[_NET + "positional_embedding"] = Entry(("head", "pos_embed"), (T + 2, d), _same, _same)
    mlp = int(d * cfg.dit.mlp_ratio)
    for i in range(cfg.dit.depth):
        k, p = f"{_NET}blocks.{i}.", ("head", "blocks")
        linear(k + "attn.qkv", p + ("qkv",), 3 * d, d, i, 1)
        for n in ("q_norm", "k_norm"):
            out[k + f"attn.{n}.weight"] = Entry(p + (n, "scale"), (d // cfg.dit.heads,), _same, _same, i, 1,
                                                cfg.dit.scan_layers)
        linear(k + "attn.proj", p + ("proj",), d, d, i, 1)
        linear(k + "mlp.fc1", p + ("fc1",), mlp, d, i, 1)
        linear(k + "mlp.fc2", p + ("fc2",), d, mlp, i, 1)
        linear(k + "adaLN_modulation.1", p + ("adaLN",), 6 * d, d, i, 1)
    linear(_NET + "final_layer.linear", ("head", "final"), A, d)
    linear(_NET + "final_layer.adaLN_modulation.1", ("head", "final_adaLN"), 2 * d, d)
    return out


def _normalise(key: str) -> str | None:
    """A backbone key in transformers 4.x form; None for the tied lm_head (under either layout)."""
    if not key.startswith("backbone."):
        return key
    rest = key[len("backbone."):]
    if rest in hf.IGNORED:
        return None
    canon = hf.canonical_name(rest)
    return key if canon is None else "backbone." + hf.hf4_name(canon)


def _some(xs: list, n: int = 40) -> str:
    xs = sorted(xs)
    return str(xs[:n]) + (f" ... and {len(xs) - n} more" if len(xs) > n else "")


def _path_str(e: Entry) -> str:
    s = "/".join(e.target())
    return f"{s}[{e.layer}]" if e.layer is not None and e.scanned else s


def _set(tree: dict, path: tuple[str, ...], value) -> None:
    for k in path[:-1]:
        tree = tree.setdefault(k, {})
    tree[path[-1]] = value


def _get(tree: dict, path: tuple[str, ...]):
    for k in path:
        tree = tree[k]
    return tree


def convert_state_dict(state: Mapping[str, Any], cfg: PolicyConfig, dtype: str | None = "float32",
                       where: str = "state dict") -> tuple[dict, dict]:
    """VITRA state dict (name -> array) -> (our params, report); every key mapped or the error lists the rest.

    Raises CheckpointError naming `where` and every unknown key, missing key and wrong shape (with the key).
    The report: {"mapped": [{"key", "to", "shape", "our_shape"}], "ignored": [{"key", "why"}], "counts"}.
    """
    entries = layout(cfg)
    cast = (lambda x: x) if dtype is None else (lambda x: np.asarray(x, dtype=np.dtype(dtype)))
    seen: dict[str, str] = {}
    unknown, bad_shape, ignored, mapped = [], [], [], []
    stacks: dict[tuple[str, ...], dict[int, np.ndarray]] = {}
    params: dict = {}
    for key, value in state.items():
        norm = _normalise(key)
        if norm is None:
            ignored.append({"key": key, "why": f"tied to {EMBED} (the word embedding); logits are never computed"})
            continue
        e = entries.get(norm)
        if e is None:
            unknown.append(key)
            continue
        if norm in seen:
            raise CheckpointError(f"{where}: {key!r} and {seen[norm]!r} are the same tensor under two layouts")
        seen[norm] = key
        arr = np.asarray(value)
        if tuple(arr.shape) != e.shape:
            bad_shape.append(f"{key}: shape {tuple(arr.shape)}, expected {e.shape} (-> {_path_str(e)})")
            continue
        ours = cast(e.fn(arr))
        if e.layer is not None and e.scanned:
            stacks.setdefault(e.path, {})[e.layer] = ours
        else:
            _set(params, e.target(), ours)
        mapped.append({"key": key, "to": _path_str(e), "shape": list(e.shape), "our_shape": list(ours.shape)})
    missing = sorted(k for k in entries if k not in seen)
    if unknown or missing or bad_shape:
        parts = []
        if unknown:
            parts.append(f"{len(unknown)} unknown key(s) {_some(unknown)}")
        if missing:
            parts.append(f"{len(missing)} missing key(s) {_some(missing)}")
        if bad_shape:
            parts.append(f"{len(bad_shape)} key(s) with the wrong shape for this config: {_some(bad_shape)}")
        raise CheckpointError(f"{where}: " + "; ".join(parts))
    for path, layers in stacks.items():
        _set(params, path, np.stack([layers[i] for i in range(len(layers))]))
    counts = {"keys": len(state), "mapped": len(mapped), "ignored": len(ignored),
              "parameters": int(sum(int(np.prod(m["shape"])) for m in mapped))}
    return params, {"mapped": mapped, "ignored": ignored, "counts": counts}


def to_state_dict(params: dict, cfg: PolicyConfig) -> dict[str, np.ndarray]:
    """Our params -> a VITRA state dict (transformers 4.x names, the tied lm_head included) that its strict load takes."""
    out = {}
    for key, e in layout(cfg).items():
        x = np.asarray(_get(params, e.target()))
        if e.layer is not None and e.scanned:
            x = x[e.layer]
        out[key] = np.ascontiguousarray(e.inv(x))
    out[LM_HEAD] = out[EMBED]
    return out


# --------------------------------------------------------------------------------------------------------------
# The architecture from the tensor shapes
# --------------------------------------------------------------------------------------------------------------

_VISION = "backbone.vision_tower.vision_model."
_TEXT = "backbone.language_model.model."


def derive_config(shapes: Mapping[str, tuple[int, ...]], cfg: PolicyConfig,
                  where: str = "state dict") -> tuple[PolicyConfig, list[str]]:
    """`cfg` with the sizes that a VITRA state dict's tensor shapes determine -> (config, "field: old -> new" notes).

    Derived: the backbone's image and patch size, vision width, depth and MLP, vocabulary, width, depth, MLP and
    the q / kv head counts; the DiT's width, depth, heads (width over the q-norm's size), mlp_ratio and
    state_hidden; chunk, action_dim and state_dim. The shapes give only the products heads x head_dim, so the
    backbone's head_dim and vision_heads stay cfg's (an error if they do not divide). The QK-norm is VITRA's.
    Raises CheckpointError naming `where` and the tensor when a tensor the sizes are read from is absent or
    malformed.
    """
    shp = {}
    for key, shape in shapes.items():
        norm = _normalise(key)
        if norm is not None:
            shp[norm] = tuple(int(n) for n in shape)

    def get(key: str, ndim: int) -> tuple[int, ...]:
        if key not in shp:
            raise CheckpointError(f"{where}: no tensor {key!r}, which the architecture is read from")
        if len(shp[key]) != ndim:
            raise CheckpointError(f"{where}: {key!r} has shape {shp[key]}, expected {ndim} dimensions")
        return shp[key]

    def count(prefix: str) -> int:
        idx = {int(k[len(prefix):].split(".", 1)[0]) for k in shp
               if k.startswith(prefix) and k[len(prefix):].split(".", 1)[0].isdigit()}
        if not idx:
            raise CheckpointError(f"{where}: no tensors {prefix}N.*, which the depth is read from")
        if idx != set(range(len(idx))):
            raise CheckpointError(f"{where}: layers {prefix}N.* are not numbered 0..{max(idx)}: {sorted(idx)}")
        return len(idx)

    b, dc = cfg.backbone, cfg.dit
    vw, _, patch, _ = get(_VISION + "embeddings.patch_embedding.weight", 4)
    n_pos = get(_VISION + "embeddings.position_embedding.weight", 2)[0]
    side = int(round(n_pos ** 0.5))
    if side * side != n_pos:
        raise CheckpointError(f"{where}: {n_pos} vision positions is not a square grid of patches")
    vocab, width = get(_TEXT + "embed_tokens.weight", 2)
    q_rows = get(_TEXT + "layers.0.self_attn.q_proj.weight", 2)[0]
    kv_rows = get(_TEXT + "layers.0.self_attn.k_proj.weight", 2)[0]
    if q_rows % b.head_dim or kv_rows % b.head_dim:
        raise CheckpointError(f"{where}: q / k projections of {q_rows} / {kv_rows} rows do not split into heads of "
                              f"head_dim {b.head_dim}: set policy.backbone.head_dim")
    if vw % b.vision_heads:
        raise CheckpointError(f"{where}: vision width {vw} does not split into {b.vision_heads} heads: set "
                              f"policy.backbone.vision_heads")
    backbone = dict(image_size=side * patch, patch_size=patch, vision_width=vw, vision_depth=count(_VISION +
                    "encoder.layers."), vision_mlp=get(_VISION + "encoder.layers.0.mlp.fc1.weight", 2)[0],
                    vocab_size=vocab, width=width, depth=count(_TEXT + "layers."), heads=q_rows // b.head_dim,
                    kv_heads=kv_rows // b.head_dim, mlp=get(_TEXT + "layers.0.mlp.gate_proj.weight", 2)[0])
    n_pos, d = get(_NET + "positional_embedding", 2)
    head_dim = get(_NET + "blocks.0.attn.q_norm.weight", 1)[0]
    if d % head_dim:
        raise CheckpointError(f"{where}: DiT width {d} is not a multiple of its q-norm's size {head_dim}")
    mlp = get(_NET + "blocks.0.mlp.fc1.weight", 2)[0]
    ratio = mlp / d
    if int(d * ratio) != mlp:
        raise CheckpointError(f"{where}: DiT MLP width {mlp} is not int(width * ratio) for width {d}")
    state_hidden, two_s = get(_NET + "state_embedder.projector.0.weight", 2)
    dit = dict(width=d, depth=count(_NET + "blocks."), heads=d // head_dim, mlp_ratio=ratio,
               state_hidden=state_hidden, qk_norm="vitra")
    top = dict(chunk=n_pos - 2, action_dim=get(_NET + "final_layer.linear.weight", 2)[0], state_dim=two_s // 2)
    notes = [f"policy.backbone.{k}: {getattr(b, k)!r} -> {v!r}" for k, v in backbone.items() if getattr(b, k) != v]
    notes += [f"policy.dit.{k}: {getattr(dc, k)!r} -> {v!r}" for k, v in dit.items() if getattr(dc, k) != v]
    notes += [f"policy.{k}: {getattr(cfg, k)!r} -> {v!r}" for k, v in top.items() if getattr(cfg, k) != v]
    out = dataclasses.replace(cfg, backbone=dataclasses.replace(b, **backbone), dit=dataclasses.replace(dc, **dit),
                              **top)
    return out, notes


# --------------------------------------------------------------------------------------------------------------
# VITRA's JSON config
# --------------------------------------------------------------------------------------------------------------

def check_config(vitra_cfg: dict, cfg: PolicyConfig, where: str = "VITRA config") -> list[str]:
    """Checks VITRA's JSON config describes `cfg`'s model; raises listing every mismatch, returns notes."""
    am = vitra_cfg.get("action_model", {})
    model_type = am.get("model_type", "DiT-B")
    want = {
        "vla_name": (vitra_cfg.get("vla_name", "VITRA_Paligemma"), "VITRA_Paligemma"),
        "use_fov": (vitra_cfg.get("use_fov", True), True),
        "use_state": (vitra_cfg.get("use_state", "DiT"), "DiT"),
        "untied_cognition_token": (vitra_cfg.get("untied_cognition_token", True), True),
        "fwd_pred_next_n": (vitra_cfg.get("fwd_pred_next_n", 16), cfg.chunk),
        "action_model.action_dim": (am.get("action_dim", 192), cfg.action_dim),
        "state_encoder.state_dim": (vitra_cfg.get("state_encoder", {}).get("state_dim", cfg.state_dim),
                                    cfg.state_dim),
        "train_dataset.action_type": (vitra_cfg.get("train_dataset", {}).get("action_type", "angle"), "angle"),
        "action_model.model_type": (DIT_SIZES.get(model_type, model_type),
                                    (cfg.dit.depth, cfg.dit.width, cfg.dit.heads)),
    }
    if am.get("token_size", -1) != -1:
        want["action_model.token_size"] = (am["token_size"], cfg.backbone.width)
    bad = [f"{k}={got!r} (ours: {exp!r})" for k, (got, exp) in want.items() if got != exp]
    if bad:
        raise CheckpointError(f"{where}: describes another model than this config: {bad}")
    notes = []
    if "hidden_size" in am:
        notes.append(f"action_model.hidden_size={am['hidden_size']} is unused by VITRA (the size comes from "
                     f"model_type {model_type!r})")
    return notes


# --------------------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------------------

def _json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def find_files(src: str, config: str | None = None, stats: str | None = None) -> dict[str, str | None]:
    """{"weights", "config", "stats"} for `src` (weights.pt, or a directory holding one, e.g. VITRA's release).

    A directory: `weights.pt`, else the one `*.pt` under `checkpoints/`, else the one `*.pt` below it. The JSON
    config (has "vla_name" / "action_model") and the statistics (have "state_right") are found by content in the
    directory, its `configs/` and `statistics/` (and the parent of a `.pt` given directly), unless given.
    """
    if os.path.isfile(src):
        weights, roots = src, [os.path.dirname(os.path.abspath(src))]
        roots.append(os.path.dirname(roots[0]))
    elif os.path.isdir(src):
        roots = [src]
        found = [os.path.join(src, "weights.pt")] if os.path.isfile(os.path.join(src, "weights.pt")) else []
        found = found or sorted(glob.glob(os.path.join(src, "checkpoints", "*.pt")))
        found = found or sorted(glob.glob(os.path.join(src, "**", "*.pt"), recursive=True))
        if len(found) != 1:
            raise CheckpointError(f"{src}: expected one weights file (weights.pt or checkpoints/*.pt), found "
                                  f"{found or 'none'}; pass the file as --src")
        weights = found[0]
    else:
        raise CheckpointError(f"{src}: no such file or directory")
    jsons = []
    for r in roots:
        for sub in ("", "configs", "statistics"):
            jsons += sorted(glob.glob(os.path.join(r, sub, "*.json")))

    def pick(given, test, what, flag):
        if given is not None:
            if not os.path.isfile(given):
                raise CheckpointError(f"{given}: {what} file not found")
            return given
        hits = [p for p in dict.fromkeys(jsons) if isinstance(d := _json(p), dict) and test(d)]
        if len(hits) > 1:
            raise CheckpointError(f"{src}: several {what} files {hits}; choose one with {flag}")
        return hits[0] if hits else None

    return {"weights": weights,
            "config": pick(config, lambda d: "vla_name" in d or "action_model" in d, "VITRA config", "--vitra-config"),
            "stats": pick(stats, lambda d: "state_right" in d, "statistics", "--stats")}


def read_weights(path: str) -> dict[str, np.ndarray]:
    """A torch state dict file -> {name: numpy array} (bf16 kept as ml_dtypes.bfloat16); needs torch."""
    try:
        import torch
    except ImportError as e:
        raise CheckpointError(f"{path}: reading a .pt file needs torch (pip install 'wh0-jax[convert]')") from e
    try:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # files in the legacy (non-zip) format cannot be memory-mapped
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types for truncated or foreign files
        raise CheckpointError(f"{path}: cannot read the state dict: {type(e).__name__}: {e}") from e
    if not isinstance(sd, Mapping):
        raise CheckpointError(f"{path}: expected a state dict (name -> tensor), got {type(sd).__name__}")
    out = {}
    for k, t in sd.items():
        if not isinstance(t, torch.Tensor):
            raise CheckpointError(f"{path}: entry {k!r} is a {type(t).__name__}, not a tensor")
        t = t.detach()
        out[k] = t.view(torch.int16).numpy().view(ml_dtypes.bfloat16) if t.dtype == torch.bfloat16 else t.numpy()
    return out


def architecture_diff(a: PolicyConfig, b: PolicyConfig) -> list[str]:
    """The fields in which two policy configs compute different functions (numerics and memory fields aside)."""
    skip = {"dtype", "param_dtype", "init_std", "remat_policy", "attn_impl", "vision_attn_impl", "attn_blocks",
            "attn_logits_dtype", "scan_layers", "scan_unroll", "scan_impl", "fuse_projections",
            "packed_projections", "norm_two_pass", "vision_norm_two_pass"}
    diff = []
    for part in ("backbone", "dit"):
        x, y = getattr(a, part), getattr(b, part)
        diff += [f"{part}.{f.name}" for f in dataclasses.fields(x)
                 if f.name not in skip and getattr(x, f.name) != getattr(y, f.name)]
    diff += [f for f in ("chunk", "action_dim", "state_dim") if getattr(a, f) != getattr(b, f)]
    return diff
