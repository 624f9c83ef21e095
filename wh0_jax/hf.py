"""Hugging Face PaliGemma / PaliGemma2 checkpoints -> our config and parameter pytree (no torch needed).

The conversion is a table of renames and reshapes: each transformers tensor name maps to one path in our
pytree and a function that reshapes it (`Linear` weights are [out, in]; our kernels are [in, ...heads...]).
Both key layouts are read: transformers 4.x (`language_model.model.*`, `vision_tower.*`) and 5.x
(`model.language_model.*`, `model.vision_tower.*`). The table and its inverses are public (`backbone_rules`,
`rule_name`, `rule_inverse`, `hf4_name`) for checkpoints that nest a transformers PaliGemma (VITRA: `backbone.*`).

Tensors are read straight from the safetensors files with `numpy.memmap` (the format is an 8-byte header length,
a JSON header and raw little-endian data): `safetensors.numpy` cannot represent bfloat16, which is what the
released checkpoints hold; `ml_dtypes.bfloat16` can.
"""
from __future__ import annotations

import dataclasses
import json
import os
import re
import struct
from typing import Callable, Iterator

import ml_dtypes
import numpy as np

from wh0_jax.paligemma import PaliGemmaConfig

_ST_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_,
}


class CheckpointError(ValueError):
    """A checkpoint that cannot be converted: the message names the file and tensor."""


# --------------------------------------------------------------------------------------------------------------
# safetensors reading
# --------------------------------------------------------------------------------------------------------------

def read_safetensors_header(path: str) -> tuple[dict, int]:
    """Returns (header dict, byte offset of the data section)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(8)
            if len(raw) != 8:
                raise CheckpointError(f"{path}: truncated safetensors file (no header)")
            (n,) = struct.unpack("<Q", raw)
            header = json.loads(f.read(n))
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read safetensors header: {e}") from e
    return header, 8 + n


def iter_safetensors(path: str) -> Iterator[tuple[str, np.ndarray]]:
    """Yields (name, array) for every tensor of one file, memory-mapped (bf16 as ml_dtypes.bfloat16)."""
    header, start = read_safetensors_header(path)
    size = os.path.getsize(path)
    mm = np.memmap(path, dtype=np.uint8, mode="r")
    for name, info in header.items():
        if name == "__metadata__":
            continue
        dtype = _ST_DTYPES.get(info["dtype"])
        if dtype is None:
            raise CheckpointError(f"{path}: tensor {name!r} has unsupported dtype {info['dtype']}")
        b, e = info["data_offsets"]
        if start + e > size:
            raise CheckpointError(f"{path}: tensor {name!r} runs past the end of the file (truncated?)")
        yield name, mm[start + b:start + e].view(dtype).reshape(info["shape"])


def checkpoint_files(path: str) -> list[str]:
    """The safetensors files of a checkpoint directory (sharded through an index, or one file)."""
    if not os.path.isdir(path):
        raise CheckpointError(f"{path}: not a directory")
    index = os.path.join(path, "model.safetensors.index.json")
    if os.path.exists(index):
        with open(index) as f:
            files = sorted(set(json.load(f)["weight_map"].values()))
        missing = [x for x in files if not os.path.exists(os.path.join(path, x))]
        if missing:
            raise CheckpointError(f"{index}: lists shard files that are missing: {missing}")
        return [os.path.join(path, x) for x in files]
    files = sorted(x for x in os.listdir(path) if x.endswith(".safetensors"))
    if not files:
        raise CheckpointError(f"{path}: no *.safetensors file and no model.safetensors.index.json")
    return [os.path.join(path, x) for x in files]


# --------------------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------------------

def config_from_hf(path: str, **overrides) -> PaliGemmaConfig:
    """PaliGemmaConfig from a checkpoint's config.json (defaults filled in by transformers' config classes)."""
    cfg_path = os.path.join(path, "config.json")
    if not os.path.exists(cfg_path):
        raise CheckpointError(f"{cfg_path}: missing (a Hugging Face checkpoint directory has a config.json)")
    import transformers  # configuration classes only: no torch

    hf = transformers.PaliGemmaConfig.from_pretrained(path)
    t, v = hf.text_config, hf.vision_config
    if getattr(t, "model_type", "") not in ("gemma2", "gemma"):
        raise CheckpointError(f"{cfg_path}: text_config.model_type={t.model_type!r}, expected gemma2 or gemma")
    is_gemma2 = t.model_type == "gemma2"
    fields = dict(
        image_size=v.image_size, patch_size=v.patch_size, vision_width=v.hidden_size,
        vision_depth=v.num_hidden_layers, vision_mlp=v.intermediate_size, vision_heads=v.num_attention_heads,
        vision_eps=v.layer_norm_eps,
        vocab_size=t.vocab_size, width=t.hidden_size, depth=t.num_hidden_layers, heads=t.num_attention_heads,
        kv_heads=t.num_key_value_heads, head_dim=t.head_dim, mlp=t.intermediate_size, rms_eps=t.rms_norm_eps,
        rope_theta=float(_rope_theta(t)),
        query_pre_attn_scalar=float(getattr(t, "query_pre_attn_scalar", None) or t.head_dim),
        attn_softcap=getattr(t, "attn_logit_softcapping", None) if is_gemma2 else None,
        sliding_window=getattr(t, "sliding_window", None) if is_gemma2 else None,
    )
    if getattr(hf, "projection_dim", t.hidden_size) != t.hidden_size:
        raise CheckpointError(f"{cfg_path}: projection_dim {hf.projection_dim} != text hidden_size {t.hidden_size}")
    fields.update(overrides)
    return PaliGemmaConfig(**fields)


def _rope_theta(t) -> float:
    rp = getattr(t, "rope_parameters", None)
    if isinstance(rp, dict):
        if "rope_theta" in rp:
            return rp["rope_theta"]
        for sub in rp.values():  # per-layer-type dicts
            if isinstance(sub, dict) and "rope_theta" in sub:
                return sub["rope_theta"]
    return getattr(t, "rope_theta", 10000.0)


def hf_config_dict(cfg: PaliGemmaConfig) -> dict:
    """The transformers PaliGemmaConfig kwargs describing the same architecture (used by tests and the bench)."""
    return dict(
        vision_config=dict(hidden_size=cfg.vision_width, intermediate_size=cfg.vision_mlp,
                           num_hidden_layers=cfg.vision_depth, num_attention_heads=cfg.vision_heads,
                           image_size=cfg.image_size, patch_size=cfg.patch_size, layer_norm_eps=cfg.vision_eps,
                           hidden_act="gelu_pytorch_tanh", vision_use_head=False),
        text_config=dict(model_type="gemma2", vocab_size=cfg.vocab_size, hidden_size=cfg.width,
                         intermediate_size=cfg.mlp, num_hidden_layers=cfg.depth, num_attention_heads=cfg.heads,
                         num_key_value_heads=cfg.kv_heads, head_dim=cfg.head_dim, rms_norm_eps=cfg.rms_eps,
                         query_pre_attn_scalar=int(cfg.query_pre_attn_scalar),
                         attn_logit_softcapping=cfg.attn_softcap, final_logit_softcapping=30.0,
                         sliding_window=cfg.sliding_window or 4096, hidden_activation="gelu_pytorch_tanh"),
        projection_dim=cfg.width,
    )


# --------------------------------------------------------------------------------------------------------------
# The rename table
# --------------------------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class _Rule:
    pattern: str                     # regex over the canonical HF name; group 1 is the layer index if any
    path: tuple[str, ...]            # our pytree path
    fn: Callable[[np.ndarray, PaliGemmaConfig], np.ndarray]
    shape: Callable[[PaliGemmaConfig], tuple[int, ...]]  # expected HF shape
    inv: Callable[[np.ndarray, PaliGemmaConfig], np.ndarray] | None = None  # ours -> HF (None: fn is its own inverse)


def _T(x, c):
    return x.T


def _rules() -> list[_Rule]:
    V = r"vision\.encoder\.layers\.(\d+)\."
    L = r"text\.layers\.(\d+)\."
    vd = lambda c: c.vision_width
    lin = lambda o, i: (lambda c: (o(c), i(c)))
    vec = lambda n: (lambda c: (n(c),))
    heads_in = lambda n: (lambda x, c: x.T.reshape(x.shape[1], n(c), -1))  # [out=n*h, in] -> [in, n, h]
    heads_bias = lambda n: (lambda x, c: x.reshape(n(c), -1))
    heads_out = lambda n: (lambda x, c: x.T.reshape(n(c), -1, x.shape[0]))  # [out, in=n*h] -> [n, h, out]
    # The inverses, for writing our params back in transformers' layout.
    heads_in_inv = lambda x, c: x.reshape(x.shape[0], -1).T
    heads_bias_inv = lambda x, c: x.reshape(-1)
    heads_out_inv = lambda x, c: x.reshape(-1, x.shape[-1]).T
    vh = lambda c: c.vision_heads
    th, tkv = (lambda c: c.heads), (lambda c: c.kv_heads)
    ident = lambda x, c: x
    r = [
        _Rule(r"vision\.embeddings\.patch_embedding\.weight", ("img", "patch", "kernel"),
              lambda x, c: x.transpose(2, 3, 1, 0), lambda c: (c.vision_width, 3, c.patch_size, c.patch_size),
              lambda x, c: x.transpose(3, 2, 0, 1)),
        _Rule(r"vision\.embeddings\.patch_embedding\.bias", ("img", "patch", "bias"), ident, vec(vd)),
        _Rule(r"vision\.embeddings\.position_embedding\.weight", ("img", "pos"), ident,
              lambda c: (c.num_patches, c.vision_width)),
        _Rule(r"vision\.post_layernorm\.weight", ("img", "post_ln", "scale"), ident, vec(vd)),
        _Rule(r"vision\.post_layernorm\.bias", ("img", "post_ln", "bias"), ident, vec(vd)),
        _Rule(r"projector\.linear\.weight", ("proj", "kernel"), _T, lin(lambda c: c.width, vd)),
        _Rule(r"projector\.linear\.bias", ("proj", "bias"), ident, vec(lambda c: c.width)),
        _Rule(r"text\.embed_tokens\.weight", ("llm", "embedder", "embedding"), ident,
              lambda c: (c.vocab_size, c.width)),
        _Rule(r"text\.norm\.weight", ("llm", "final_norm", "scale"), ident, vec(lambda c: c.width)),
    ]
    for hf, ours in (("layer_norm1", "ln1"), ("layer_norm2", "ln2")):
        r += [_Rule(V + hf + r"\.weight", ("img", "blocks", ours, "scale"), ident, vec(vd)),
              _Rule(V + hf + r"\.bias", ("img", "blocks", ours, "bias"), ident, vec(vd))]
    for hf, ours in (("q_proj", "q"), ("k_proj", "k"), ("v_proj", "v")):
        r += [_Rule(V + r"self_attn\." + hf + r"\.weight", ("img", "blocks", ours, "kernel"), heads_in(vh),
                    lin(vd, vd), heads_in_inv),
              _Rule(V + r"self_attn\." + hf + r"\.bias", ("img", "blocks", ours, "bias"), heads_bias(vh), vec(vd),
                    heads_bias_inv)]
    r += [
        _Rule(V + r"self_attn\.out_proj\.weight", ("img", "blocks", "o", "kernel"), heads_out(vh), lin(vd, vd),
              heads_out_inv),
        _Rule(V + r"self_attn\.out_proj\.bias", ("img", "blocks", "o", "bias"), ident, vec(vd)),
        _Rule(V + r"mlp\.fc1\.weight", ("img", "blocks", "fc1", "kernel"), _T, lin(lambda c: c.vision_mlp, vd)),
        _Rule(V + r"mlp\.fc1\.bias", ("img", "blocks", "fc1", "bias"), ident, vec(lambda c: c.vision_mlp)),
        _Rule(V + r"mlp\.fc2\.weight", ("img", "blocks", "fc2", "kernel"), _T, lin(vd, lambda c: c.vision_mlp)),
        _Rule(V + r"mlp\.fc2\.bias", ("img", "blocks", "fc2", "bias"), ident, vec(vd)),
    ]
    w = lambda c: c.width
    qd, kvd = (lambda c: c.heads * c.head_dim), (lambda c: c.kv_heads * c.head_dim)
    r += [
        _Rule(L + r"self_attn\.q_proj\.weight", ("llm", "layers", "q", "kernel"), heads_in(th), lin(qd, w),
              heads_in_inv),
        _Rule(L + r"self_attn\.k_proj\.weight", ("llm", "layers", "k", "kernel"), heads_in(tkv), lin(kvd, w),
              heads_in_inv),
        _Rule(L + r"self_attn\.v_proj\.weight", ("llm", "layers", "v", "kernel"), heads_in(tkv), lin(kvd, w),
              heads_in_inv),
        _Rule(L + r"self_attn\.o_proj\.weight", ("llm", "layers", "o", "kernel"), heads_out(th), lin(w, qd),
              heads_out_inv),
        _Rule(L + r"mlp\.gate_proj\.weight", ("llm", "layers", "gate", "kernel"), _T, lin(lambda c: c.mlp, w)),
        _Rule(L + r"mlp\.up_proj\.weight", ("llm", "layers", "up", "kernel"), _T, lin(lambda c: c.mlp, w)),
        _Rule(L + r"mlp\.down_proj\.weight", ("llm", "layers", "down", "kernel"), _T, lin(w, lambda c: c.mlp)),
    ]
    for hf, ours in (("input_layernorm", "pre_attn_norm"), ("post_attention_layernorm", "post_attn_norm"),
                     ("pre_feedforward_layernorm", "pre_mlp_norm"), ("post_feedforward_layernorm", "post_mlp_norm")):
        r.append(_Rule(L + hf + r"\.weight", ("llm", "layers", ours, "scale"), ident, vec(w)))
    return r


_PREFIXES = [  # (hf prefix, canonical prefix): longest first; hub checkpoints and transformers 4.x / 5.x differ
    ("model.vision_tower.vision_model.", "vision."), ("vision_tower.vision_model.", "vision."),
    ("model.vision_tower.", "vision."), ("vision_tower.", "vision."),
    ("model.multi_modal_projector.", "projector."), ("multi_modal_projector.", "projector."),
    ("model.language_model.", "text."), ("language_model.model.", "text."),
]
_IGNORED = ("lm_head.weight", "language_model.lm_head.weight")  # tied to the embedding; we never compute logits


def _canonical(name: str) -> str | None:
    for hf, ours in _PREFIXES:
        if name.startswith(hf):
            return ours + name[len(hf):]
    return None


# Public pieces of the table, for converters of checkpoints that embed a transformers PaliGemma (VITRA).
IGNORED = _IGNORED
canonical_name = _canonical
_HF4_PREFIXES = (("vision.", "vision_tower.vision_model."), ("projector.", "multi_modal_projector."),
                 ("text.", "language_model.model."))


def backbone_rules() -> list[_Rule]:
    """The rename rules (regex over canonical names, our path, HF -> ours, expected HF shape, ours -> HF)."""
    return _rules()


def rule_depth(rule: _Rule, cfg: PaliGemmaConfig) -> int | None:
    """How many layers a per-layer rule stacks (vision or text depth); None for a rule without a layer index."""
    if "(\\d+)" not in rule.pattern:
        return None
    return cfg.vision_depth if rule.path[0] == "img" else cfg.depth


def rule_name(rule: _Rule, layer: int | None = None) -> str:
    """The canonical tensor name a rule matches (for `layer` when the rule is per layer)."""
    name = rule.pattern if layer is None else rule.pattern.replace("(\\d+)", str(layer))
    return name.replace("\\.", ".")


def rule_inverse(rule: _Rule, x: np.ndarray, cfg: PaliGemmaConfig) -> np.ndarray:
    """Our array -> the HF tensor of `rule` (one layer's slice for a per-layer rule)."""
    return (rule.inv or rule.fn)(x, cfg)


def hf4_name(canonical: str) -> str:
    """Canonical name -> the transformers 4.x state-dict name (`vision.` -> `vision_tower.vision_model.` ...)."""
    for ours, hf in _HF4_PREFIXES:
        if canonical.startswith(ours):
            return hf + canonical[len(ours):]
    raise ValueError(f"{canonical!r}: not a canonical PaliGemma tensor name")


_UNSET = object()


def load_paligemma(path: str, param_dtype: str | None = "float32", compute_dtype: str | None = None, *,
                   dtype=_UNSET, **config_overrides) -> tuple[PaliGemmaConfig, dict]:
    """(cfg, params) from a Hugging Face PaliGemma / PaliGemma2 checkpoint directory.

    param_dtype: the dtype every stored tensor is cast to ("float32" default, "bfloat16", or None to keep the
    file's); cfg.param_dtype says it (unless None). compute_dtype: cfg.dtype, the dtype the model computes in (None:
    `PaliGemmaConfig`'s default, bfloat16; "float32" for transformers' float32 numbers). dtype: the former name of
    param_dtype, still taken. Other keywords override config fields.
    Raises CheckpointError naming the file and tensor for a missing file, a wrong shape, unknown or missing keys.
    """
    if dtype is not _UNSET:
        if param_dtype != "float32":
            raise TypeError("load_paligemma: dtype is the former name of param_dtype; pass one of them")
        param_dtype = dtype
    if param_dtype is not None:
        config_overrides["param_dtype"] = str(np.dtype(param_dtype))
    if compute_dtype is not None:
        config_overrides["dtype"] = str(np.dtype(compute_dtype))
    dtype = param_dtype
    cfg = config_from_hf(path, **config_overrides)
    rules = [(re.compile(rule.pattern + "$"), rule) for rule in _rules()]
    layered: dict[tuple[str, ...], dict[int, np.ndarray]] = {}
    flat: dict[tuple[str, ...], np.ndarray] = {}
    unknown = []
    cast = (lambda x: x) if dtype is None else (lambda x: np.asarray(x, dtype=np.dtype(dtype)))
    for file in checkpoint_files(path):
        for name, arr in iter_safetensors(file):
            canon = _canonical(name)
            if canon is None:
                if name not in _IGNORED:
                    unknown.append(name)
                continue
            for rx, rule in rules:
                m = rx.match(canon)
                if m:
                    break
            else:
                unknown.append(name)
                continue
            want = rule.shape(cfg)
            if tuple(arr.shape) != tuple(want):
                raise CheckpointError(f"{file}: tensor {name!r} has shape {tuple(arr.shape)}, expected {want} "
                                      f"for the architecture in config.json")
            value = cast(rule.fn(np.asarray(arr), cfg))
            if m.groups():
                layered.setdefault(rule.path, {})[int(m.group(1))] = value
            else:
                flat[rule.path] = value
    if unknown:
        raise CheckpointError(f"{path}: {len(unknown)} unknown tensor(s) in the checkpoint: {sorted(unknown)[:20]}")
    missing = []
    for _, rule in rules:
        depth = rule_depth(rule, cfg)
        if depth is None:
            if rule.path not in flat:
                missing.append(".".join(rule.path))
            continue
        have = layered.get(rule.path, {})
        lack = [i for i in range(depth) if i not in have]
        if lack:
            missing.append(f"{'.'.join(rule.path)} layers {lack}")
        else:
            flat[rule.path] = np.stack([have[i] for i in range(depth)])
    if missing:
        raise CheckpointError(f"{path}: {len(missing)} tensor(s) missing from the checkpoint: {missing}")
    params: dict = {}
    for keys, value in flat.items():
        node = params
        for k in keys[:-1]:
            node = node.setdefault(k, {})
        node[keys[-1]] = value
    return cfg, params
