"""Export a policy to one `.wh0` artifact: `policy.sample` through jax.export, params beside it (artifact.py).

    export_run(run_dir, "policy.wh0")                     # a trained run's params export (latest step)
    export_random("paligemma2_3b_224", "policy.wh0")      # random init, for benchmarks

The exported function is `sample(params, obs, key)` of wh0_jax.policy with the config's DDIM steps and CFG scale
(one compiled loop, cond and uncond in one DiT batch per step), a symbolic batch `b`, and one guard: a non-finite
action value (a numerical overflow; never seen for in-range inputs) is returned as 0 and counted per row, so the
function never returns NaN. Lowered for every platform asked for (`cpu`, `cuda`) in one multi-platform module;
for a CUDA export, also once more for CUDA alone with the DiT's attention as fused Triton kernels (`FUSED_ATTN`),
on the same params, which the runtime runs where it can (`runtime.fused_choice`), and (`FUSED_BATCHES`, batch 1 by
default) for fixed batch sizes with the backbone's attention as flash kernels too.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
from jax import export

import wh0_jax
from wh0_jax import configs, framing, paligemma, policy, types
from wh0_jax.errors import Wh0Error
from wh0_jax.infer import artifact as art
from wh0_jax.infer.runtime import OBS_ORDER, FastTokenizer
from wh0_jax.tokenizer import build_word_tokenizer, load_tokenizer, tokenize

PROBE_TEXTS = ("pick up the red cup", "Put the apple in the bowl.", "Left hand: None. Right hand: grasp the mug.",
               "open the drawer", "", "PLACE   the  sponge, then wipe!")
DEFAULT_PRIOR = {"enabled": True, "grasp_flexion": 0.7, "hold_calls": 2}


class ExportError(Wh0Error, RuntimeError):
    """An export that cannot be made (no tokenizer, tokenizer mismatch, bad params); names the path or key."""


def sample_function(cfg: configs.Config, treedef):
    """(param leaves, obs, key data uint32 [2]) -> (normalised actions [b, 16, 192], non-finite count [b] int32)."""
    pcfg = cfg.policy

    def fn(leaves, obs, key):
        params = jax.tree.unflatten(treedef, leaves)
        a = policy.sample(params, pcfg, obs, jax.random.wrap_key_data(key, impl="threefry2x32"))
        ok = jnp.isfinite(a)
        return jnp.where(ok, a, 0.0), jnp.sum(~ok, axis=(1, 2)).astype(jnp.int32)

    return fn


# The DiT attention implementations that run as Triton kernels on CUDA, compiled for policy.dit.attn_max_rows rows.
FUSED_DIT_ATTN = ("pallas", "block")


def max_batch(cfg: configs.Config) -> int | None:
    """The most observations one call of cfg's export serves: the DiT's fused kernels ("pallas", "block") are
    compiled for `attn_max_rows` rows (2 x batch); None (any batch) otherwise."""
    d = cfg.policy.dit
    return d.attn_max_rows // 2 if d.attn_impl in FUSED_DIT_ATTN else None


TRITON_CALL = "__gpu$xla.gpu.triton"


def uses_triton(cfg: configs.Config) -> bool:
    """Whether cfg's export holds Triton kernels (the DiT's fused attention "pallas" or blocks "block")."""
    return cfg.policy.dit.attn_impl in FUSED_DIT_ATTN


def obs_spec(cfg: configs.Config, batch="b") -> dict:
    """ShapeDtypeStructs of the exported obs (batch symbolic when `batch` is a str, bounded by `max_batch`)."""
    bound = max_batch(cfg)
    cons = () if bound is None else (f"{batch} <= {bound}",)
    (b,) = export.symbolic_shape(batch, constraints=cons) if isinstance(batch, str) else (batch,)
    p, s, l = cfg.policy, cfg.policy.backbone.image_size, cfg.data.prompt_len
    shapes = {"image": ((b, s, s, 3), jnp.uint8), "tokens": ((b, l), jnp.int32), "token_mask": ((b, l), jnp.bool_),
              "fov": ((b, types.FOV_DIM), jnp.float32), "state": ((b, p.state_dim), jnp.float32),
              "state_mask": ((b, p.state_dim), jnp.float32),
              "action_mask": ((b, p.chunk, p.action_dim), jnp.float32)}
    return {k: jax.ShapeDtypeStruct(*shapes[k]) for k in OBS_ORDER}


def cast_for_inference(params: dict, cfg: configs.Config) -> dict:
    """Kernels and embeddings in their module's compute dtype (what every matmul casts them to anyway)."""
    return policy.cast_compute(params, cfg.policy)


# The params an export stores: "compute" (kernels and embeddings already in the compute dtype, `cast_for_inference`)
# or "stored" (as trained: fp32 master weights). The same actions to the bit (every matmul casts its kernel to the
# compute dtype either way), and for the bf16 3B policy half the artifact (6.4 against 12.7 GB) and less to move a
# call: XLA's deviceless compile of its fixed-batch function for an H100 reads and writes 13.1 GB a call by its
# shapes against 21.0 with fp32 params (the converts of every weight inside the call), 1,993 kernels against 2,045
# (bench/RESULTS.md, "Deviceless GPU compiles"). Every exported-call figure in bench/RESULTS.md was measured with
# "compute" (bench/infer.py's default from its first version on).
PARAMS_DTYPE = "compute"


# The exported DiT's attention: "reduce" (`dit.causal_attention`), the same function as training's einsum path to
# float rounding, with a faster call and first compile (bench/RESULTS.md, "Exported inference on the GPU").
DIT_ATTN = "reduce"


# Whether the exported DiT's LayerNorms take the variance in two passes, E[(x - E[x])^2] (PyTorch's and so VITRA's
# formula; `DiTConfig.norm_two_pass`) whatever the run trained with (flax's E[x^2] - E[x]^2 by default): the same
# function to float rounding. On CUDA, XLA then fuses each residual add, LayerNorm and modulation into one kernel
# where the one-pass statistics take three: 1,176 kernels for the batch-1 sampler against 1,546 in XLA's deviceless
# compile for an H200. On one H100 the sampler alone was 1.12x (batch 1) and 1.04x (batch 4) faster with it, and the
# whole export at batch 1, both exports timed in four interleaved rounds, 14.66 against 14.88 ms a call
# (bench/RESULTS.md, "The DiT's sampler alone" and "Exported inference on the GPU", 2026-12-23).
DIT_NORM_TWO_PASS = True


# The DiT attention of a second function the export writes beside the portable one, for CUDA only (None: none):
# "pallas", the QK-norm and attention of each block as one Triton kernel. Its actions are the main function's to
# bf16 rounding. The runtime runs it where it can (`runtime.fused_choice`: a CUDA machine with the jax that wrote
# the artifact, Triton's IR being read back only by that jax; a call of at most its `max_batch` observations) and
# the portable function everywhere else, so the artifact stays loadable by any jax. Measured before it was the
# default (bench/RESULTS.md, "Exported inference on the GPU"): the DiT's sampler 1.08x at batch 1 and 1.19x at
# batch 4 on an H100, the whole call 15.29 against 16.90 ms (batch 1) and 27.01 against 28.24 (batch 4) on an H200.
FUSED_ATTN = "pallas"
FUSED_PLATFORMS = ("cuda",)

# Batch sizes for which a CUDA export also writes the fused function with that batch fixed. A Triton grid cannot take
# the symbolic batch; with it fixed, the backbone's attention runs as the Pallas flash kernels (`static_fused_config`:
# the decoder's soft-capped ones where the config has `attn_impl="pallas"`, the vision tower's), and the DiT's
# attention kernel reads and writes its 18 tokens in place, with neither the padding to `attn_max_rows` rows nor a
# slice after it: 1,993 kernels a call of the 3B export at batch 1 against 2,341 of the symbolic fused function in
# XLA's deviceless compile for an H100. The runtime runs such a function for calls of exactly that many observations,
# under the same conditions as the fused one (`runtime.fused_choice`). Batch 1 (the robot's call) is the default: on
# one H200 its function took 11.66 against 11.87 ms (the symbolic fused one) and 12.25 (portable), the same actions,
# the three timed in 2 interleaved rounds in one process, and 12.06 / 12.21 / 12.79 on another (bench/RESULTS.md,
# "Exported inference on the GPU", 2026-12-24); it costs one more lowering at export and one more first compile.
FUSED_BATCHES: tuple[int, ...] = (1,)


def fused_static_member(batch: int) -> str:
    """The artifact member of the fused CUDA function of one fixed batch size."""
    return f"sample_cuda_fused_b{int(batch)}.jaxexport"


# The vision MLP's width in the export, rounded up to this multiple with zero weights (`policy.pad_vision_mlp`):
# SigLIP's 4304 is not a multiple of the GEMM tiles, and XLA padded fc2's kernel to 4352 inside every call (27
# pad kernels a call for the 3B export, bench/RESULTS.md).
VISION_MLP_MULTIPLE = 128


def inference_config(cfg: configs.Config, unstack: bool = False, pack: bool = False,
                     dit_attn: str | None = None, dit_norm_two_pass: bool | None = None) -> configs.Config:
    """cfg with every layer stack and the DDIM loop unrolled: one straight-line program.

    At batch 1 a call is bound by kernel count and by the loops' per-iteration work (the dynamic slice that copies
    each layer's weights out of the stack, the trip-count round trip). Unrolled, the call is faster for a longer
    first compile (bench/RESULTS.md, "History"; `load(..., compile_cache=DIR)` keeps it). Same numbers otherwise.
    unstack: the stacks unscanned instead (`policy.unstacked_config`; params in the layout of
    `policy.unstack_layers`, each layer's weights their own arrays): no layer's weights are sliced out of a stack,
    so a GEMM library call (cuBLAS) reads them in place, for 12 times the param leaves to pass per call.
    pack: the backbone's q|k|v and gate|up kernels packed into one leaf each (`policy.packed_config`; params of
    `policy.pack_projections`): one wider matmul each, nothing concatenated per call.
    dit_attn: the DiT blocks' attention (`DiTConfig.attn_impl`) in place of the config's (None: the config's).
    dit_norm_two_pass: the DiT's LayerNorms two-pass (True) or one-pass (False); None: two-pass when the config or
    `DIT_NORM_TWO_PASS` says so.
    The vision MLP is `VISION_MLP_MULTIPLE`-padded (`inference_params` gives the params of this config).
    """
    p = cfg.policy
    if unstack:
        p = policy.unstacked_config(p)
    if pack:
        p = policy.packed_config(p)
    bb = dataclasses.replace(p.backbone, scan_unroll=max(p.backbone.depth, p.backbone.vision_depth),
                             remat_policy="none", vision_mlp=policy.padded_vision_mlp(p, VISION_MLP_MULTIPLE))
    dit = dataclasses.replace(p.dit, scan_unroll=p.dit.depth, remat_policy="none",
                              attn_impl=dit_attn or p.dit.attn_impl,
                              norm_two_pass=norm_two_pass(cfg, dit_norm_two_pass))
    diff = dataclasses.replace(p.diffusion, sample_unroll=True)
    return dataclasses.replace(cfg, policy=dataclasses.replace(p, backbone=bb, dit=dit, diffusion=diff))


def norm_two_pass(cfg: configs.Config, dit_norm_two_pass: bool | None = None) -> bool:
    """Whether an export of cfg takes the DiT's LayerNorms two-pass: dit_norm_two_pass, or (None) the config's
    `policy.dit.norm_two_pass` or `DIT_NORM_TWO_PASS`."""
    if dit_norm_two_pass is None:
        return bool(cfg.policy.dit.norm_two_pass or DIT_NORM_TWO_PASS)
    return bool(dit_norm_two_pass)


def inference_params(params: dict, cfg: configs.Config, unstack: bool = False, pack: bool = False) -> dict:
    """Params of cfg -> the same numbers in the layout `inference_config(cfg, unstack, pack)` reads: stacks
    unstacked (`policy.unstack_layers`), projections packed (`policy.pack_projections`), the vision MLP padded
    with zeros (`policy.pad_vision_mlp`)."""
    if unstack:
        params = policy.unstack_layers(params)
    if pack:
        params = policy.pack_projections(params)
    return policy.pad_vision_mlp(params, policy.padded_vision_mlp(cfg.policy, VISION_MLP_MULTIPLE))


def portable_config(cfg: configs.Config) -> configs.Config:
    """cfg with the training-only fused attention kernels swapped for the einsum path, the same function: the
    decoder's `attn_impl="pallas"` (Triton kernels neither run on a CPU nor have jax.export's serialisation
    guarantee) and the vision tower's cuDNN attention (a custom call jax.export does not allow) or its "pallas"
    (the same Triton kernels)."""
    bb = cfg.policy.backbone
    swap = {}
    if bb.attn_impl == "pallas":
        swap["attn_impl"] = "einsum"
    if paligemma.vision_attn_impl(bb) in ("cudnn", "pallas"):
        swap["vision_attn_impl"] = "einsum"
    if not swap:
        return cfg
    return dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, backbone=dataclasses.replace(bb, **swap)))


def static_fused_config(cfg: configs.Config) -> configs.Config:
    """`portable_config(cfg)` with the backbone's attention on the Pallas flash kernels (Triton, so only for a
    function of a fixed batch lowered for CUDA alone): the decoder's where the config has "pallas" (the soft-capped
    kernels it trained with), the vision tower's always (no soft-cap and no mask; its head dim padded with zeros to a
    power of two). The same function to float rounding."""
    out = portable_config(cfg)
    swap = {"vision_attn_impl": "pallas"}
    if cfg.policy.backbone.attn_impl == "pallas":
        swap["attn_impl"] = "pallas"
    bb = dataclasses.replace(out.policy.backbone, **swap)
    return dataclasses.replace(out, policy=dataclasses.replace(out.policy, backbone=bb))


def _fixed_for_cuda(batch, platforms) -> bool:
    """Whether a function lowered at `batch` for `platforms` takes `static_fused_config`: a fixed batch, CUDA alone."""
    return isinstance(batch, int) and tuple(platforms) == ("cuda",)


def fused_attentions(cfg: configs.Config, batch="b", platforms=("cuda",)) -> dict:
    """{"decoder": ..., "vision": ...}: the backbone's attentions in a function of cfg lowered at `batch` for
    `platforms`: `static_fused_config`'s for a fixed batch lowered for CUDA alone, else the portable path's."""
    bb = (static_fused_config(cfg) if _fixed_for_cuda(batch, platforms) else portable_config(cfg)).policy.backbone
    return {"decoder": bb.attn_impl, "vision": paligemma.vision_attn_impl(bb)}


def _lower(run_cfg: configs.Config, treedef, leaves, platforms, batch="b") -> export.Exported:
    """The sample function of run_cfg on param leaves of `treedef`, exported for `platforms` at `batch` (a symbolic
    dimension when a str; a fixed batch for CUDA alone also runs the backbone's flash kernels, `static_fused_config`)."""
    flash = _fixed_for_cuda(batch, platforms)  # the vision tower's flash kernels at least
    fn_cfg = static_fused_config(run_cfg) if flash else portable_config(run_cfg)
    fn = jax.jit(sample_function(fn_cfg, treedef))
    spec = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves]
    # The fused attentions are Triton kernels on CUDA: jax.export does not promise that Triton's IR deserializes
    # under another jax, so the runtime runs such a function only with the jax that wrote it.
    checks = [export.DisabledSafetyCheck.custom_call(TRITON_CALL)] if uses_triton(run_cfg) or flash else []
    with paligemma.lowering_for_gpu() if flash else contextlib.nullcontext():
        return export.export(fn, platforms=tuple(platforms), disabled_checks=checks)(
            spec, obs_spec(run_cfg, batch), jax.ShapeDtypeStruct((2,), jnp.uint32))


def build(cfg: configs.Config, params: dict, platforms=("cpu", "cuda"), unroll: bool = True, unstack: bool = True,
          pack: bool = True, dit_attn: str | None = DIT_ATTN, dit_norm_two_pass: bool | None = None):
    """-> (jax.export.Exported, param leaves) of the policy's sample for `platforms` (unrolled: `inference_config`,
    the leaves those of `inference_params`: unstacked and packed as asked, the vision MLP padded)."""
    exp, _, leaves, _ = build_with_fused(cfg, params, platforms, unroll, unstack, pack, dit_attn, dit_norm_two_pass,
                                         fused_attn=None)
    return exp, leaves


def fused_attn_of(dit_attn: str | None, platforms, fused_attn: str | None) -> str | None:
    """The DiT attention of the fused CUDA function an export writes beside its main one, or None: only when the
    export is for CUDA and its main function is not fused already."""
    if fused_attn is None or "cuda" not in tuple(platforms) or dit_attn in FUSED_DIT_ATTN:
        return None
    if fused_attn not in FUSED_DIT_ATTN:
        raise ExportError(f"fused_attn: {fused_attn!r}; expected one of {FUSED_DIT_ATTN} or None")
    return fused_attn


def build_with_fused(cfg: configs.Config, params: dict, platforms=("cpu", "cuda"), unroll: bool = True,
                     unstack: bool = True, pack: bool = True, dit_attn: str | None = DIT_ATTN,
                     dit_norm_two_pass: bool | None = None, fused_attn: str | None = FUSED_ATTN,
                     fused_batches=FUSED_BATCHES):
    """-> (main Exported for `platforms`, the fused Exported for `FUSED_PLATFORMS` or None, param leaves, {batch:
    fixed-batch fused Exported}): `build`'s function, (`fused_attn_of`) the same function with the DiT's attention
    `fused_attn` on the same leaves, and that fused function once more per size of `fused_batches` with the batch
    fixed (none without a fused function)."""
    batches = check_fused_batches(fused_batches)
    if unroll:
        params = inference_params(params, cfg, unstack, pack)
    leaves, treedef = jax.tree.flatten(params)
    run_cfg = inference_config(cfg, unstack, pack, dit_attn, dit_norm_two_pass) if unroll else cfg
    exp = _lower(run_cfg, treedef, leaves, platforms)
    fused = fused_attn_of(run_cfg.policy.dit.attn_impl, platforms, fused_attn) if unroll else None
    fused_exp, static = None, {}
    if fused is not None:
        fused_cfg = inference_config(cfg, unstack, pack, fused, dit_norm_two_pass)
        fused_exp = _lower(fused_cfg, treedef, leaves, FUSED_PLATFORMS)
        static = {n: _lower(fused_cfg, treedef, leaves, FUSED_PLATFORMS, batch=n) for n in batches}
    return exp, fused_exp, leaves, static


def parse_fused_batches(text: str) -> tuple[int, ...]:
    """A command line's "B[,B...]" or "none" -> the batch sizes for `fused_batches` (ValueError when not ints)."""
    if text.strip() == "none":
        return ()
    return tuple(int(x) for x in text.split(",") if x.strip())


def check_fused_batches(batches) -> tuple[int, ...]:
    """fused_batches -> sorted distinct positive ints (an ExportError names a bad entry)."""
    out = set()
    for n in batches or ():
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 1:
            raise ExportError(f"fused_batches: {n!r} is not a positive batch size")
        out.add(int(n))
    return tuple(sorted(out))


def _tokenizer_members(tok_dir: str | None, cfg: configs.Config, probes) -> tuple[dict, dict]:
    """Tokenizer files + the runtime tokenizer JSON, checked to tokenise the probes as training did."""
    made = None
    if tok_dir is None:
        made = tempfile.mkdtemp(prefix="wh0_tok_")
        words = sorted({w for t in PROBE_TEXTS for w in t.lower().split()})
        tok_dir = build_word_tokenizer(words, made)
    auto = load_tokenizer(tok_dir)
    backend = getattr(auto, "backend_tokenizer", None) or getattr(auto, "_tokenizer", None)
    if backend is None:
        raise ExportError(f"{tok_dir}: the tokenizer has no fast (tokenizers) backend; export needs one")
    runtime_json = backend.to_str()
    pad = auto.pad_token_id or 0
    fast = FastTokenizer(runtime_json, pad)
    texts = list(dict.fromkeys(list(PROBE_TEXTS) + list(probes)))
    want = tokenize(auto, texts, cfg.data.prompt_len)
    got = tokenize(fast, texts, cfg.data.prompt_len)
    for i, t in enumerate(texts):
        if not (np.array_equal(want[0][i], got[0][i]) and np.array_equal(want[1][i], got[1][i])):
            raise ExportError(f"{tok_dir}: the exported tokenizer tokenises {t!r} as {got[0][i].tolist()}, "
                              f"training's as {want[0][i].tolist()}")
    vocab = int(np.max(want[0])) if want[0].size else 0
    if vocab >= cfg.policy.backbone.vocab_size:
        raise ExportError(f"{tok_dir}: token id {vocab} >= the model's vocab_size {cfg.policy.backbone.vocab_size}")
    members = {}
    for name in sorted(os.listdir(tok_dir)):
        p = os.path.join(tok_dir, name)
        if os.path.isfile(p):
            with open(p, "rb") as f:
                members[art.TOKENIZER + name] = f.read()
    members[art.TOKENIZER + "runtime.json"] = runtime_json.encode()
    info = {"runtime": "runtime.json", "pad_id": int(pad), "verified_texts": len(texts),
            "source": "built-in word tokenizer (no tokenizer given)" if made else os.path.basename(
                os.path.normpath(tok_dir))}
    if made:
        for name in os.listdir(made):
            os.remove(os.path.join(made, name))
        os.rmdir(made)
    return members, info


def _aval_json(a) -> dict:
    return {"shape": [d if isinstance(d, int) else str(d) for d in a.shape], "dtype": str(a.dtype)}


def export_policy(cfg: configs.Config, params: dict, out: str, *, stats: dict | None = None,
                  tokenizer_dir: str | None = None, platforms=("cpu", "cuda"), step: int | None = None,
                  origin: str = "run", params_dtype: str = PARAMS_DTYPE, probe_texts=(), prior: dict | None = None,
                  unstack: bool = True, pack: bool = True, dit_attn: str | None = DIT_ATTN,
                  dit_norm_two_pass: bool | None = None, fused_attn: str | None = FUSED_ATTN,
                  fused_batches=FUSED_BATCHES) -> dict:
    """Writes `out` (.wh0) for params of cfg; returns its manifest.

    stats: from data.read_stats (None: identity, i.e. un-normalised data); params_dtype (default `PARAMS_DTYPE`):
    "compute" (kernels / embeddings cast to the compute dtype: half the bytes for bf16 models, same results) or
    "stored" (as given);
    unstack: each layer's weights stored and passed as their own arrays (`inference_config`), not as stacks;
    pack: the backbone's q|k|v and gate|up kernels stored packed, one matmul each (`inference_config`).
    Both are the default: a faster call and half the first compile of the stacked layout with separate projections
    (bench/RESULTS.md, "Exported inference on the GPU").
    dit_attn: the DiT's attention in the export (default `DIT_ATTN`; None: the config's `policy.dit.attn_impl`).
    dit_norm_two_pass: the DiT's LayerNorms two-pass or one-pass (None: `norm_two_pass`'s choice).
    fused_attn: the DiT attention of the CUDA-only function written beside the main one (default `FUSED_ATTN`;
    None: none; also none when the export is not for CUDA or its main function is fused itself); the manifest's
    "fused" entry describes it, and the runtime picks between the two (`runtime.fused_choice`).
    fused_batches: batch sizes for which the fused function is also written with the batch fixed (default
    `FUSED_BATCHES`), the backbone's attention on the flash kernels in it (`static_fused_config`); the "fused"
    entry's "static" list names each (batch, member, decoder and vision attention), and the runtime runs one for
    calls of exactly its batch.
    """
    from wh0_jax.data.stats import identity_stats, stats_to_json

    if params_dtype == "compute":
        params = cast_for_inference(params, cfg)
    elif params_dtype != "stored":
        raise ExportError(f"params_dtype: {params_dtype!r}; expected 'stored' or 'compute'")
    dit_attn = dit_attn or cfg.policy.dit.attn_impl  # the attention the export runs, as the manifest names it
    exp, fused_exp, leaves, static = build_with_fused(cfg, params, platforms, unstack=unstack, pack=pack,
                                                      dit_attn=dit_attn, dit_norm_two_pass=dit_norm_two_pass,
                                                      fused_attn=fused_attn, fused_batches=fused_batches)
    # what max_batch, uses_triton and the manifest read: the DiT's attention and LayerNorms, as the export runs them
    kernel_cfg = inference_config(cfg, dit_attn=dit_attn, dit_norm_two_pass=dit_norm_two_pass)
    tok_members, tok_info = _tokenizer_members(tokenizer_dir, cfg, probe_texts)
    stats_json = stats_to_json(stats if stats is not None else identity_stats(),
                               {"source": "run" if stats is not None else "identity"})
    p = cfg.policy
    n_params = len(leaves)
    manifest = {
        "format": art.FORMAT, "format_version": art.FORMAT_VERSION,
        "versions": {"wh0_jax": wh0_jax.__version__, "jax": jax.__version__,
                     "calling_convention": exp.calling_convention_version},
        "config": cfg.name, "origin": origin, "step": step, "platforms": list(exp.platforms),
        "image_size": p.backbone.image_size, "framing": framing.check(cfg.data.framing, "cfg.data.framing"),
        "prompt_len": cfg.data.prompt_len, "chunk": p.chunk,
        "action_dim": p.action_dim, "state_dim": p.state_dim,
        "sampler": {"ddim_steps": p.diffusion.sample_steps, "cfg_scale": p.diffusion.cfg_scale},
        "compute_dtype": {"backbone": p.backbone.dtype, "dit": p.dit.dtype}, "params_dtype": params_dtype,
        "layers": "unstacked" if unstack else "stacked", "projections": "packed" if pack else "separate",
        "dit_attention": dit_attn, "dit_norm": "two_pass" if kernel_cfg.policy.dit.norm_two_pass else "one_pass",
        "max_batch": max_batch(kernel_cfg),
        **({"dit_block_tiles": kernel_cfg.policy.dit.block_tiles}
           if kernel_cfg.policy.dit.attn_impl == "block" and kernel_cfg.policy.dit.block_tiles else {}),
        "kernels": ["triton"] if uses_triton(kernel_cfg) else [],
        **({"fused": _fused_manifest(cfg, fused_exp, fused_attn, dit_norm_two_pass, static)}
           if fused_exp is not None else {}),
        "param_count": int(sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))),  # the model's, unpadded
        "inputs": {"params": f"{n_params} leaves (params index)",
                   **{k: _aval_json(a) for k, a in zip(sorted(OBS_ORDER), exp.in_avals[n_params:])},  # jax's dict order
                   "key": _aval_json(exp.in_avals[-1])},
        "outputs": {"actions": _aval_json(exp.out_avals[0]), "nonfinite": _aval_json(exp.out_avals[1])},
        "call": {"policy(image uint8 [h, w, 3], instruction, fov [2], state [51], hand)": "float32 [16, 102]",
                 "units": "physical (un-normalised with stats.json)",
                 "image": ("the whole image resized to the model's square (PIL bicubic), its whole FoV"
                           if framing.check(cfg.data.framing) == "vitra" else
                           "the centre square of the image resized, the FoV of that square")},
        "stats": stats_json["source"], "tokenizer": tok_info, "prior": dict(prior or DEFAULT_PRIOR),
    }
    members = {art.FUNCTION: bytes(exp.serialize()), art.STATS: json.dumps(stats_json, indent=1).encode(),
               art.CONFIG: cfg.to_json().encode(), **tok_members}
    if fused_exp is not None:
        members[art.FUNCTION_FUSED] = bytes(fused_exp.serialize())
    for n, e in static.items():
        members[fused_static_member(n)] = bytes(e.serialize())
    host = [np.asarray(jax.device_get(x)) for x in leaves]
    art.write(out, members, host, manifest)
    return art.Reader(out).manifest


def _fused_manifest(cfg: configs.Config, fused_exp: export.Exported, fused: str,
                    dit_norm_two_pass: bool | None, static: dict | None = None) -> dict:
    """The manifest's "fused" entry: which member, the DiT attention, platforms, batch bound and kernels; with
    fixed-batch functions, "static": [{batch, member, decoder_attention, vision_attention}] for each."""
    kcfg = inference_config(cfg, dit_attn=fused, dit_norm_two_pass=dit_norm_two_pass)
    out = {"member": art.FUNCTION_FUSED, "dit_attention": fused, "platforms": list(fused_exp.platforms),
           "max_batch": max_batch(kcfg), "kernels": ["triton"] if uses_triton(kcfg) else []}
    if static:
        out["static"] = [{"batch": n, "member": fused_static_member(n),
                          **{f"{k}_attention": v for k, v in fused_attentions(kcfg, n, e.platforms).items()}}
                         for n, e in static.items()]
    return out


def _probes_of(cfg: configs.Config) -> list[str]:
    """Instructions of the run's dataset (instructions.json), when it is at hand, to verify the tokenizer on."""
    d = cfg.data.data_dir
    path = os.path.join(d, "instructions.json") if d else None
    if not path or not os.path.isfile(path):
        return []
    with open(path) as f:
        texts = [t for split in json.load(f).values() for t in split]
    return texts[:2000]


def _tokenizer_dir_of(cfg: configs.Config) -> str | None:
    if cfg.data.tokenizer:
        return cfg.data.tokenizer
    if cfg.data.data_dir and os.path.isdir(os.path.join(cfg.data.data_dir, "tokenizer")):
        from wh0_jax.data import tokenizer_dir_for

        return tokenizer_dir_for(cfg)
    return None


def export_run(run_dir: str, out: str, step: int | None = None, *, tokenizer_dir: str | None = None, **kw) -> dict:
    """Exports a run directory's params (latest step when None) with its stats and tokenizer; returns the manifest."""
    from wh0_jax.data.stats import read_stats
    from wh0_jax.train.checkpoint import load_params

    cfg, params, stats_json, step = load_params(run_dir, step)
    stats = read_stats(os.path.join(run_dir, "stats.json")) if stats_json is not None else None
    tok = tokenizer_dir or _tokenizer_dir_of(cfg)
    if tok is None:
        raise ExportError(f"{run_dir}/config.json: neither data.tokenizer nor data.data_dir/tokenizer is at hand; "
                          f"pass --tokenizer DIR (the tokenizer the run trained with)")
    return export_policy(cfg, params, out, stats=stats, tokenizer_dir=tok, step=step, origin="run",
                         probe_texts=_probes_of(cfg), **kw)


def export_random(config: str | configs.Config, out: str, seed: int = 0, *, tokenizer_dir: str | None = None,
                  stats_path: str | None = None, **kw) -> dict:
    """Exports randomly initialised params of a named config (benchmarks); returns the manifest."""
    from wh0_jax.data.stats import read_stats

    cfg = configs.get(config) if isinstance(config, str) else config
    params = policy.init(cfg.policy, jax.random.key(seed))
    stats = read_stats(stats_path) if stats_path else None
    return export_policy(cfg, params, out, stats=stats, tokenizer_dir=tokenizer_dir, origin=f"random-init:{seed}",
                         **kw)
