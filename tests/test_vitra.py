"""VITRA checkpoint import: key layout, values, round trip, float64 references of VITRA's formulas, errors, CLI."""
from __future__ import annotations

import dataclasses
import json
import math
import os

import jax
import numpy as np
import pytest
from scipy.special import erf

from hf_tiny import IMAGE_TOKEN, TINY, save_tiny_hf
from wh0_jax import configs, hf, policy, vitra
from wh0_jax.hf import CheckpointError
from wh0_jax.policy_config import DiTConfig, PolicyConfig

# head_dim != width / heads in the backbone (fused-head splits are visible); DiT head_dim 12; state MLP 4d wide.
CFG = PolicyConfig(backbone=TINY, dit=DiTConfig(width=48, depth=2, heads=4, state_hidden=192, dtype="float32"),
                   repeats=1)
NET = "act_model.net."


# --------------------------------------------------------------------------------------------------------------
# VITRA's state dict, written from its module structure (transformers 4.47 PaliGemma, VITRA_Paligemma, its DiT)
# --------------------------------------------------------------------------------------------------------------

def vitra_keys(c: PolicyConfig) -> dict[str, tuple[int, ...]]:
    b, W, d = c.backbone, c.backbone.width, c.dit.width
    vw, p = b.vision_width, b.patch_size
    k: dict[str, tuple[int, ...]] = {}

    def lin(name, n_out, n_in, bias=True):
        k[name + ".weight"] = (n_out, n_in)
        if bias:
            k[name + ".bias"] = (n_out,)

    V = "backbone.vision_tower.vision_model."
    k[V + "embeddings.patch_embedding.weight"] = (vw, 3, p, p)
    k[V + "embeddings.patch_embedding.bias"] = (vw,)
    k[V + "embeddings.position_embedding.weight"] = ((b.image_size // p) ** 2, vw)
    for i in range(b.vision_depth):
        L = f"{V}encoder.layers.{i}."
        for n in ("layer_norm1", "layer_norm2"):
            k[L + n + ".weight"] = k[L + n + ".bias"] = (vw,)
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            lin(L + "self_attn." + n, vw, vw)
        lin(L + "mlp.fc1", b.vision_mlp, vw)
        lin(L + "mlp.fc2", vw, b.vision_mlp)
    k[V + "post_layernorm.weight"] = k[V + "post_layernorm.bias"] = (vw,)
    lin("backbone.multi_modal_projector.linear", W, vw)
    T = "backbone.language_model.model."
    k[T + "embed_tokens.weight"] = (b.vocab_size, W)
    for i in range(b.depth):
        L = f"{T}layers.{i}."
        lin(L + "self_attn.q_proj", b.heads * b.head_dim, W, bias=False)
        lin(L + "self_attn.k_proj", b.kv_heads * b.head_dim, W, bias=False)
        lin(L + "self_attn.v_proj", b.kv_heads * b.head_dim, W, bias=False)
        lin(L + "self_attn.o_proj", W, b.heads * b.head_dim, bias=False)
        lin(L + "mlp.gate_proj", b.mlp, W, bias=False)
        lin(L + "mlp.up_proj", b.mlp, W, bias=False)
        lin(L + "mlp.down_proj", W, b.mlp, bias=False)
        for n in ("input_layernorm", "post_attention_layernorm", "pre_feedforward_layernorm",
                  "post_feedforward_layernorm"):
            k[L + n + ".weight"] = (W,)
    k[T + "norm.weight"] = (W,)
    k["backbone.language_model.lm_head.weight"] = (b.vocab_size, W)
    lin("fov_encoder.projector.0", W, 2)
    lin("fov_encoder.projector.2", W, W)
    k["cognition_token"] = (W,)
    A, S = c.action_dim, c.state_dim
    lin(NET + "x_embedder.projector.0", d, 2 * A)
    lin(NET + "x_embedder.projector.2", d, d)
    lin(NET + "t_embedder.mlp.0", d, 256)
    lin(NET + "t_embedder.mlp.2", d, d)
    lin(NET + "z_embedder.linear", d, W)
    k[NET + "z_embedder.uncondition"] = (1, W)
    lin(NET + "state_embedder.projector.0", 4 * d, 2 * S)
    lin(NET + "state_embedder.projector.2", d, 4 * d)
    lin(NET + "state_embedder.projector.4", d, d)
    k[NET + "positional_embedding"] = (c.chunk + 2, d)
    for i in range(c.dit.depth):
        B = f"{NET}blocks.{i}."
        lin(B + "attn.qkv", 3 * d, d)
        k[B + "attn.q_norm.weight"] = k[B + "attn.k_norm.weight"] = (d // c.dit.heads,)
        lin(B + "attn.proj", d, d)
        lin(B + "mlp.fc1", int(d * c.dit.mlp_ratio), d)
        lin(B + "mlp.fc2", d, int(d * c.dit.mlp_ratio))
        lin(B + "adaLN_modulation.1", 6 * d, d)
    lin(NET + "final_layer.linear", A, d)
    lin(NET + "final_layer.adaLN_modulation.1", 2 * d, d)
    return k


def random_state(c: PolicyConfig, seed: int = 0, backbone: dict | None = None) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    sd = {}
    for name, shape in vitra_keys(c).items():
        fan_in = shape[1] if len(shape) >= 2 else 1
        x = rng.normal(0.0, 1.0 / math.sqrt(fan_in) if len(shape) >= 2 else 0.3, shape)
        if name.endswith("norm.weight"):  # timm RmsNorm weights live around 1
            x = 1.0 + x
        sd[name] = x.astype(np.float32)
    sd["backbone.language_model.lm_head.weight"] = sd["backbone.language_model.model.embed_tokens.weight"]
    if backbone is not None:
        sd.update(backbone)
    return sd


def _hf4_backbone(model) -> dict[str, np.ndarray]:
    """A transformers 5.x PaliGemma's state dict under VITRA's names (`backbone.` + transformers 4.x names).

    4.x wrapped the SigLIP transformer in SiglipVisionModel (`.vision_model`) and Gemma2 in Gemma2ForCausalLM.
    """
    ren = (("model.vision_tower.", "vision_tower.vision_model."), ("model.multi_modal_projector.", "multi_modal_projector."),
           ("model.language_model.", "language_model.model."), ("lm_head.", "language_model.lm_head."))
    out = {}
    for k, v in model.state_dict().items():
        for a, b in ren:
            if k.startswith(a):
                out["backbone." + b + k[len(a):]] = v.detach().float().numpy()
                break
        else:
            raise AssertionError(f"unexpected transformers key {k}")
    return out


@pytest.fixture(scope="module")
def tiny_hf(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("pg2"))
    return path, save_tiny_hf(path, seed=3)


@pytest.fixture(scope="module")
def converted(tiny_hf):
    _, model = tiny_hf
    sd = random_state(CFG, backbone=_hf4_backbone(model))
    params, report = vitra.convert_state_dict(sd, CFG)
    return sd, params, report


# --------------------------------------------------------------------------------------------------------------
# Layout and values
# --------------------------------------------------------------------------------------------------------------

def test_key_generator_matches_transformers_and_the_converter(tiny_hf):
    _, model = tiny_hf
    ours = {k: s for k, s in vitra_keys(CFG).items() if k.startswith("backbone.")}
    real = {k: tuple(v.shape) for k, v in _hf4_backbone(model).items()}
    assert ours == real  # the generator writes transformers' PaliGemma key set exactly
    table = {k: e.shape for k, e in vitra.layout(CFG).items()}
    gen = vitra_keys(CFG)
    gen.pop("backbone.language_model.lm_head.weight")
    assert table == gen


def test_convert_places_every_tensor(converted, tiny_hf):
    sd, params, report = converted
    path, _ = tiny_hf
    # Report: every key mapped once, the tied lm_head the only one ignored, nothing left over.
    assert report["counts"]["keys"] == len(sd) == report["counts"]["mapped"] + 1
    assert [r["key"] for r in report["ignored"]] == ["backbone.language_model.lm_head.weight"]
    assert sorted(r["key"] for r in report["mapped"]) == sorted(k for k in sd if "lm_head" not in k)
    # Structure and shapes are those of a freshly initialised policy.
    want = jax.eval_shape(lambda: policy.init(CFG, jax.random.PRNGKey(0)))
    assert jax.tree.structure(want) == jax.tree.structure(params)
    assert jax.tree.all(jax.tree.map(lambda w, p: w.shape == p.shape, want, params))
    # The backbone is exactly what the HF loader (checked against transformers) makes of the same weights.
    _, ref = hf.load_paligemma(path)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), params["backbone"], ref))
    # Fused / split tensors land where VITRA's modules read them.
    b, hd = TINY, TINY.head_dim
    q = sd["backbone.language_model.model.layers.2.self_attn.q_proj.weight"]
    np.testing.assert_array_equal(params["backbone"]["llm"]["layers"]["q"]["kernel"][2, :, 3], q[3 * hd:4 * hd].T)
    qkv = sd[NET + "blocks.1.attn.qkv.weight"]
    np.testing.assert_array_equal(params["head"]["blocks"]["qkv"]["kernel"][1], qkv.T)
    np.testing.assert_array_equal(params["head"]["blocks"]["k_norm"]["scale"][0], sd[NET + "blocks.0.attn.k_norm.weight"])
    np.testing.assert_array_equal(params["cog"], sd["cognition_token"][None])
    np.testing.assert_array_equal(params["head"]["uncond"], sd[NET + "z_embedder.uncondition"][0])
    np.testing.assert_array_equal(params["fov"]["fc1"]["kernel"], sd["fov_encoder.projector.0.weight"].T)
    np.testing.assert_array_equal(params["head"]["state_2"]["kernel"], sd[NET + "state_embedder.projector.2.weight"].T)
    np.testing.assert_array_equal(params["head"]["pos_embed"], sd[NET + "positional_embedding"])
    assert b.heads * hd != b.width  # the q split above is not a plain reshape of a square matrix


def test_round_trip_is_the_identity(converted):
    sd, params, _ = converted
    back = vitra.to_state_dict(params, CFG)
    assert sorted(back) == sorted(sd)
    assert all(np.array_equal(back[k], sd[k]) for k in sd)
    again, _ = vitra.convert_state_dict(back, CFG)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), again, params))
    # Our random init -> VITRA layout -> ours, also for unscanned layers (per-layer entries).
    flat = dataclasses.replace(CFG, backbone=dataclasses.replace(TINY, scan_layers=False),
                               dit=dataclasses.replace(CFG.dit, scan_layers=False))
    mine = jax.device_get(policy.init(flat, jax.random.PRNGKey(1)))
    back, _ = vitra.convert_state_dict(vitra.to_state_dict(mine, flat), flat)
    assert "blocks_1" in back["head"] and "layers_2" in back["backbone"]["llm"]
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), back, mine))


# --------------------------------------------------------------------------------------------------------------
# VITRA's formulas in float64 NumPy
# --------------------------------------------------------------------------------------------------------------

def _gelu(x):
    return 0.5 * x * (1.0 + erf(x / math.sqrt(2.0)))


def _gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def _silu(x):
    return x / (1.0 + np.exp(-x))


def _ln(x):
    m = x.mean(-1, keepdims=True)
    return (x - m) / np.sqrt(((x - m) ** 2).mean(-1, keepdims=True) + 1e-6)


def _timm_rms(x, w):
    """timm 0.9.10's RmsNorm(head_dim) as VITRA's DiT runs it (no apex): x * rsqrt(var + 1e-6) * w, var
    `torch.var`'s default, the unbiased variance (divided by n - 1)."""
    return x / np.sqrt(x.var(-1, ddof=1, keepdims=True) + 1e-6) * w


def vitra_dit(sd, c: PolicyConfig, x, t, z, state, state_mask, x_mask, drop):
    """VITRA's DiT.forward (eval; `drop` forces the uncondition vector) -> eps [n, T, A], float64."""
    sd = {k: np.asarray(v, np.float64) for k, v in sd.items() if k.startswith(NET)}
    lin = lambda name, v: v @ sd[NET + name + ".weight"].T + sd[NET + name + ".bias"]
    s = np.concatenate([state * state_mask, state_mask], -1)
    s = lin("state_embedder.projector.4", _gelu(lin("state_embedder.projector.2",
                                                      _gelu(lin("state_embedder.projector.0", s)))))
    xa = lin("x_embedder.projector.2", _gelu(lin("x_embedder.projector.0", np.concatenate([x * x_mask, x_mask], -1))))
    freqs = np.exp(-math.log(10000.0) * np.arange(128) / 128)
    args = t[:, None].astype(np.float64) * freqs[None]
    te = lin("t_embedder.mlp.2", _silu(lin("t_embedder.mlp.0", np.concatenate([np.cos(args), np.sin(args)], -1))))
    ze = lin("z_embedder.linear", np.where(drop[:, None], sd[NET + "z_embedder.uncondition"], z))
    cond = ze + te
    h = np.concatenate([ze[:, None], s[:, None], xa], 1) + sd[NET + "positional_embedding"]
    n, L, d = h.shape
    H = c.dit.heads
    future = np.triu(np.ones((L, L), bool), 1)
    for i in range(c.dit.depth):
        B = f"blocks.{i}."
        sh1, sc1, g1, sh2, sc2, g2 = np.split(lin(B + "adaLN_modulation.1", _silu(cond))[:, None], 6, -1)
        y = _ln(h) * (1 + sc1) + sh1
        q, k, v = lin(B + "attn.qkv", y).reshape(n, L, 3, H, d // H).transpose(2, 0, 3, 1, 4)
        q, k = _timm_rms(q, sd[NET + B + "attn.q_norm.weight"]), _timm_rms(k, sd[NET + B + "attn.k_norm.weight"])
        a = np.where(future, -np.inf, q @ k.swapaxes(-1, -2) * (d // H) ** -0.5)
        a = np.exp(a - a.max(-1, keepdims=True))
        a = (a / a.sum(-1, keepdims=True)) @ v
        h = h + g1 * lin(B + "attn.proj", a.transpose(0, 2, 1, 3).reshape(n, L, d))
        y = _ln(h) * (1 + sc2) + sh2
        h = h + g2 * lin(B + "mlp.fc2", _gelu_tanh(lin(B + "mlp.fc1", y)))
    shift, scale = np.split(lin("final_layer.adaLN_modulation.1", _silu(cond))[:, None], 2, -1)
    return lin("final_layer.linear", _ln(h) * (1 + scale) + shift)[:, -c.chunk:]


def _head_inputs(n: int, seed: int = 1):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, CFG.chunk, CFG.action_dim)).astype(np.float32)
    z = rng.normal(size=(n, TINY.width)).astype(np.float32)
    state = rng.normal(size=(n, CFG.state_dim)).astype(np.float32)
    smask = (rng.uniform(size=(n, CFG.state_dim)) < 0.5).astype(np.float32)
    amask = (rng.uniform(size=(n, CFG.chunk, CFG.action_dim)) < 0.5).astype(np.float32)
    return x, z, state, smask, amask


def _with_qk_norm(c: PolicyConfig, kind: str) -> PolicyConfig:
    return dataclasses.replace(c, dit=dataclasses.replace(c.dit, qk_norm=kind))


def test_converted_dit_matches_vitra_float64(converted):
    """The converted DiT's eps is VITRA's DiT block (timm 0.9.10's QK-norm) in float64; with a true-RMS QK-norm the
    same weights are farther off than the tolerance."""
    sd, params, _ = converted
    n = 4
    x, z, state, smask, amask = _head_inputs(n)
    t = np.array([0, 17, 63, 99], np.int32)
    drop = np.array([False, True, False, True])
    assert CFG.dit.qk_norm == "vitra"
    ours = np.asarray(policy.head_eps(params, CFG, x, t, z, state, smask, amask, drop))
    ref = vitra_dit(sd, CFG, x, t, z, state, smask, amask, drop)
    scale = np.abs(ref).max()
    assert scale > 0.1  # adaLN and the final layer are random here, so the output is far from zero
    assert np.abs(ours - ref).max() <= 1e-5 * scale, np.abs(ours - ref).max()
    rms = np.asarray(policy.head_eps(params, _with_qk_norm(CFG, "rms"), x, t, z, state, smask, amask, drop))
    assert np.abs(rms - ref).max() > 1e-3 * scale


def _squaredcos_acp(T: int = 100) -> np.ndarray:
    """guided-diffusion's squaredcos_cap_v2 alphas_cumprod in float64 (VITRA's `create_diffusion` default)."""
    t = np.arange(T + 1, dtype=np.float64) / T
    abar = np.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    return np.cumprod(1.0 - np.minimum(1.0 - abar[1:] / abar[:-1], 0.999))


def vitra_sample(sd, c: PolicyConfig, noise, z, state, smask, amask, cfg_scale=5.0, steps=10):
    """VITRA's `ActionModel.sample` (DDIM over the respaced "ddim10" timesteps 90, ..., 0, eta 0, no clipping,
    cond and uncond halves through `forward_with_cfg`, guidance on every channel) in float64."""
    acp = _squaredcos_acp()
    ts = list(range(0, 100, 100 // steps))[::-1]
    x, n = np.asarray(noise, np.float64), len(noise)
    for i, t in enumerate(ts):
        tt = np.full((n,), t)
        e_c = vitra_dit(sd, c, x, tt, z, state, smask, amask, np.zeros(n, bool))
        e_u = vitra_dit(sd, c, x, tt, z, state, smask, amask, np.ones(n, bool))
        eps = e_u + cfg_scale * (e_c - e_u)
        a, a_prev = acp[t], (acp[ts[i + 1]] if i + 1 < len(ts) else 1.0)
        x0 = np.sqrt(1.0 / a) * x - np.sqrt(1.0 / a - 1.0) * eps
        x = np.sqrt(a_prev) * x0 + np.sqrt(1.0 - a_prev) * eps
    return x * amask


def test_converted_sampler_matches_vitra_float64(converted):
    """DDIM-10 with guidance 5 of the converted model (`policy.sample_head`, the sampler's prepare / denoise split)
    is VITRA's sampler in float64 from the same noise; the true-RMS QK-norm is farther off than the tolerance."""
    sd, params, _ = converted
    n = 3
    noise, z, state, smask, amask = _head_inputs(n, seed=4)
    assert (CFG.diffusion.sample_steps, CFG.diffusion.cfg_scale, CFG.diffusion.num_steps) == (10, 5.0, 100)
    ref = vitra_sample(sd, CFG, noise, z, state, smask, amask)
    scale = np.abs(ref).max()
    assert scale > 1.0
    run = jax.jit(lambda p, c: policy.sample_head(p, c, z, state, smask, amask, noise, 5.0), static_argnums=1)
    ours = np.asarray(run(params, CFG))
    assert np.abs(ours - ref).max() <= 2e-5 * scale, np.abs(ours - ref).max() / scale
    rms = np.asarray(run(params, _with_qk_norm(CFG, "rms")))
    assert np.abs(rms - ref).max() > 1e-2 * scale, np.abs(rms - ref).max() / scale


@pytest.mark.parametrize("attn", ["reduce", pytest.param("pallas", marks=pytest.mark.slow),
                                  pytest.param("block", marks=pytest.mark.slow)])
def test_converted_export_samples_what_policy_sample_samples(converted, attn):
    """The exported function (infer/) of the converted model, with the DiT attention it holds (the default
    "reduce"; "pallas" / "block", whose kernels' CPU lowering is XLA's path), samples `policy.sample`'s actions for
    the config's QK-norm (VITRA's), not the true RMS's."""
    from wh0_jax.configs.base import Config, DataConfig
    from wh0_jax.infer import export as ex
    from wh0_jax.infer.runtime import OBS_ORDER

    _, params, _ = converted
    cfg = Config(name="vitra_tiny", policy=CFG, data=DataConfig(prompt_len=8))
    spec = ex.obs_spec(cfg)
    batch = policy.example_batch(CFG, 2, jax.random.PRNGKey(3), prompt_len=8)
    obs = {k: np.asarray(batch[k]).astype(spec[k].dtype) for k in OBS_ORDER}
    key = np.array([5, 6], np.uint32)
    sample = lambda c: np.asarray(policy.sample(params, c, obs, jax.random.wrap_key_data(key, impl="threefry2x32")))
    want = sample(CFG)
    assert np.abs(want).max() > 0.1
    exp, leaves = ex.build(cfg, params, platforms=("cpu",), dit_attn=attn)
    got, bad = exp.call(leaves, obs, key)
    assert not np.any(np.asarray(bad))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert np.abs(sample(_with_qk_norm(CFG, "rms")) - want).max() > 1e-3 * np.abs(want).max()


def test_converted_fov_matches_vitra_float64(converted):
    sd, params, _ = converted
    fov = np.array([[0.9, 0.7], [1.3, 1.1]], np.float32)
    lin = lambda name, v: v @ sd[name + ".weight"].astype(np.float64).T + sd[name + ".bias"]
    ref = lin("fov_encoder.projector.2", _gelu(lin("fov_encoder.projector.0", fov.astype(np.float64))))
    ours = np.asarray(policy._fov(CFG).apply({"params": params["fov"]}, fov))
    np.testing.assert_allclose(ours, ref, atol=1e-5)


def test_cognition_matches_vitra_forward(converted, tiny_hf):
    """VITRA's backbone pass (transformers 4.47 semantics) rebuilt on the transformers model vs our cognition."""
    import torch

    sd, params, _ = converted
    _, model = tiny_hf
    rng = np.random.default_rng(2)
    b, l, P, W = 3, 6, TINY.num_patches, TINY.width
    lens = np.array([6, 3, 1])
    tmask = np.arange(l)[None] < lens[:, None]
    tok = np.where(tmask, rng.integers(4, 250, (b, l)), 0)
    ids = np.concatenate([np.full((b, P), IMAGE_TOKEN), tok], 1)
    am = np.concatenate([np.ones((b, P), bool), tmask], 1)
    pix = rng.uniform(-1, 1, (b, 3, TINY.image_size, TINY.image_size)).astype(np.float32)
    fov = rng.uniform(0.6, 1.4, (b, 2)).astype(np.float32)
    with torch.no_grad():
        m = model.model
        img = m.get_image_features(torch.tensor(pix)).pooler_output              # 4.47: proj / sqrt(W) * sqrt(W)
        emb = m.language_model.embed_tokens(torch.tensor(ids))                    # 4.47: raw * sqrt(W)
        emb[:, :P] = img
        t = lambda k: torch.tensor(sd[k])
        f = torch.nn.functional.gelu(torch.tensor(fov) @ t("fov_encoder.projector.0.weight").T
                                     + t("fov_encoder.projector.0.bias"))
        f = f @ t("fov_encoder.projector.2.weight").T + t("fov_encoder.projector.2.bias")
        extra = torch.stack([f, t("cognition_token").expand(b, W)], 1) * W ** 0.5  # inserted rows, times sqrt(W)
        emb = torch.cat([emb, extra], 1)
        valid = np.concatenate([am, np.ones((b, 2), bool)], 1)
        order = np.argsort(~valid, axis=1, kind="stable")                          # move_masked_to_left
        emb = torch.stack([emb[i, order[i]] for i in range(b)])
        valid = np.take_along_axis(valid, order, 1)
        keys = torch.where(torch.tensor(valid)[:, None, None, :], 0.0, torch.finfo(torch.float32).min)
        keys = keys.expand(b, 1, valid.shape[1], valid.shape[1])
        pos = torch.arange(1, valid.shape[1] + 1)[None].expand(b, -1)
        hs = m.language_model(inputs_embeds=emb, position_ids=pos,
                              attention_mask={"full_attention": keys, "sliding_attention": keys}).last_hidden_state
        ref = hs.numpy()[np.arange(b), valid.sum(1) - 1]                           # extract_cognition_token
    state = np.zeros((b, CFG.state_dim), np.float32)
    obs = policy.obs_from_vitra(pix, ids, am, fov, state, state, np.ones((b, CFG.chunk, CFG.action_dim), bool),
                                image_token_id=IMAGE_TOKEN)
    assert obs["tokens"].shape == (b, l) and obs["image"].shape == (b, 28, 28, 3)
    ours = np.asarray(policy.cognition(params, CFG, obs))
    assert np.abs(ref).max() > 0.1
    assert np.abs(ours - ref).max() <= 2e-4, np.abs(ours - ref).max()
    # The extra-token scaling matters: without it the feature differs.
    plain = dataclasses.replace(CFG, backbone=dataclasses.replace(TINY, extra_embed_scale="none"))
    assert np.abs(np.asarray(policy.cognition(params, plain, obs)) - ref).max() > 1e-2


# --------------------------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------------------------

def test_errors_name_the_keys(converted):
    sd, _, _ = converted
    with pytest.raises(CheckpointError, match=r"1 unknown key\(s\) \['act_model.net.extra.weight'\]"):
        vitra.convert_state_dict({**sd, NET + "extra.weight": np.zeros(3)}, CFG)
    gone = "backbone.language_model.model.layers.1.mlp.up_proj.weight"
    with pytest.raises(CheckpointError, match=r"1 missing key\(s\) \['backbone.language_model.model.layers.1.mlp"):
        vitra.convert_state_dict({k: v for k, v in sd.items() if k != gone}, CFG)
    key = NET + "blocks.0.attn.q_norm.weight"
    with pytest.raises(CheckpointError, match=r"blocks.0.attn.q_norm.weight: shape \(24,\), expected \(12,\)"):
        vitra.convert_state_dict({**sd, key: np.ones(24, np.float32)}, CFG)
    with pytest.raises(ValueError, match="state_hidden"):
        vitra.layout(dataclasses.replace(CFG, dit=dataclasses.replace(CFG.dit, state_hidden=100)))
    human = {"vla_name": "VITRA_Paligemma", "fwd_pred_next_n": 16, "use_fov": True, "use_state": "DiT",
             "untied_cognition_token": True, "state_encoder": {"state_dim": 212},
             "action_model": {"model_type": "DiT-B", "token_size": 2304, "action_dim": 192, "hidden_size": 1024}}
    with pytest.raises(CheckpointError, match=r"action_model.model_type=\(12, 768, 12\).*token_size=2304"):
        vitra.check_config(human, CFG)
    notes = vitra.check_config(human, configs.get("paligemma2_3b_224").policy)
    assert "hidden_size=1024 is unused" in notes[0]


# --------------------------------------------------------------------------------------------------------------
# CLI, load, init
# --------------------------------------------------------------------------------------------------------------

def test_convert_cli_load_and_init_vitra(tmp_path):
    torch = pytest.importorskip("torch")
    from wh0_jax.train import convert_cli
    from wh0_jax.data.stats import read_stats
    from wh0_jax.train.loop import init_params_from, with_init_stats

    cfg = configs.override(configs.get("tiny"), {"policy.dit.state_hidden": 256})
    sd = random_state(cfg.policy, seed=5)
    src = tmp_path / "VITRA-VLA-3B"
    (src / "checkpoints").mkdir(parents=True)
    (src / "statistics").mkdir()
    torch.save({k: torch.from_numpy(v) for k, v in sd.items()}, str(src / "checkpoints" / "weights.pt"))
    stats = {"state_right": {"mean": list(np.linspace(-1, 1, 61)), "std": list(np.linspace(0.5, 2, 61))},
             "action_right": {"mean": list(np.linspace(0, 1, 51)), "std": list(np.linspace(1, 3, 51))}}
    (src / "statistics" / "dataset_statistics.json").write_text(json.dumps(stats))
    out = str(tmp_path / "converted")
    args = ["vitra", "--src", str(src), "--out", out, "--config", "tiny", "--set", "policy.dit.state_hidden=256"]
    assert convert_cli.main(args) == 0
    report = json.load(open(os.path.join(out, "convert_report.json")))
    assert report["counts"]["mapped"] == len(sd) - 1 and report["source"]["config"] is None
    assert convert_cli.main(args) == 1  # never overwrites an export
    # Stats in our format, equal to VITRA's (absent left hand: VITRA's 1e-4 fill).
    ours, theirs = read_stats(os.path.join(out, "stats.json")), read_stats(str(src / "statistics" /
                                                                               "dataset_statistics.json"))
    assert all(np.allclose(ours[k], theirs[k]) for k in ours)
    assert np.allclose(ours["state_mean"][51:102], np.linspace(-1, 1, 61)[:51])
    # policy.load and --init-vitra give the converted params; the run normalises with VITRA's statistics.
    pcfg, params = policy.load(out)
    want, _ = vitra.convert_state_dict(sd, cfg.policy)
    assert pcfg == cfg.policy
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), params, want))
    init = init_params_from(cfg, f"vitra:{out}", jax.random.PRNGKey(0))
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), init, want))
    assert with_init_stats(cfg, f"vitra:{out}").data.stats == os.path.join(os.path.abspath(out), "stats.json")
    assert with_init_stats(cfg, "run:x") is cfg
    with pytest.raises(ValueError, match=r"differs from config.*dit.state_hidden"):
        init_params_from(configs.get("tiny"), f"vitra:{out}", jax.random.PRNGKey(0))
    # sample(noise=...) starts DDIM from the given noise: the rng no longer matters.
    obs = {k: v for k, v in policy.example_batch(cfg.policy, 2, jax.random.PRNGKey(3)).items() if k != "actions"}
    noise = np.random.default_rng(0).normal(size=(2, cfg.policy.chunk, cfg.policy.action_dim)).astype(np.float32)
    a1 = policy.sample(params, cfg.policy, obs, jax.random.PRNGKey(0), noise=noise)
    a2 = policy.sample(params, cfg.policy, obs, jax.random.PRNGKey(9), noise=noise)
    np.testing.assert_array_equal(np.asarray(a1), np.asarray(a2))
    assert np.abs(np.asarray(a1)).max() > 0


def test_paper_configs_take_vitras_qk_norm(tmp_path):
    """The paper's configs (VITRA fine-tuned) compute VITRA's QK-norm; the demo, trained from scratch, a true RMS.
    A run's config.json saved before the field existed loads as the true RMS its model computed."""
    paper = [n for n in configs.names() if n == "paligemma2_3b_224" or n.startswith("wh0_")]
    assert len(paper) >= 6
    assert all(configs.get(n).policy.dit.qk_norm == "vitra" for n in paper)
    assert configs.get("demo").policy.dit.qk_norm == "rms"
    path = str(tmp_path / "config.json")
    configs.save(configs.get("wh0_50k"), path)
    assert configs.load(path) == configs.get("wh0_50k")
    old = json.load(open(path))
    del old["policy"]["dit"]["qk_norm"]
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert configs.load(path).policy.dit.qk_norm == "rms"


def _other_sizes() -> configs.Config:
    """"tiny" with every size the tensor shapes determine changed (the backbone's head_dim and vision_heads kept:
    the shapes give only the products), the DiT VITRA's DiT-T (depth 3, width 256, 4 heads), MLP ratio 2."""
    t = configs.get("tiny")
    b = dataclasses.replace(t.policy.backbone, image_size=42, vision_width=48, vision_depth=1, vision_mlp=96,
                            vocab_size=300, width=96, depth=3, heads=4, kv_heads=2, mlp=160)
    d = dataclasses.replace(t.policy.dit, width=256, depth=3, heads=4, mlp_ratio=2.0, state_hidden=1024)
    return dataclasses.replace(t, policy=dataclasses.replace(t.policy, backbone=b, dit=d))


def test_convert_cli_derives_the_sizes(tmp_path, capsys):
    """`wh0 convert vitra --config tiny` on a checkpoint of other sizes: the sizes come from the tensor shapes (each
    printed), VITRA's JSON config is checked against them, the QK-norm is VITRA's; the written config loads the
    params. Shapes that leave a size open, a JSON that disagrees and a true-RMS --set are clear errors."""
    torch = pytest.importorskip("torch")
    from wh0_jax.train import convert_cli

    other = _other_sizes()
    tiny = configs.get("tiny").policy
    sd = random_state(other.policy, seed=7)
    src = tmp_path / "release"
    src.mkdir()
    torch.save({k: torch.from_numpy(v) for k, v in sd.items()}, str(src / "weights.pt"))
    stats = {"state_right": {"mean": [0.0] * 61, "std": [1.0] * 61},
             "action_right": {"mean": [0.0] * 51, "std": [1.0] * 51}}
    (src / "dataset_statistics.json").write_text(json.dumps(stats))
    vitra_json = {"vla_name": "VITRA_Paligemma", "fwd_pred_next_n": 16, "use_fov": True, "use_state": "DiT",
                  "untied_cognition_token": True, "state_encoder": {"state_dim": 212},
                  "action_model": {"model_type": "DiT-T", "token_size": 96, "action_dim": 192}}
    (src / "vitra_config.json").write_text(json.dumps(vitra_json))
    out = str(tmp_path / "out")
    assert convert_cli.main(["vitra", "--src", str(src), "--out", out, "--config", "tiny"]) == 0
    printed = capsys.readouterr().out
    for line in ("policy.backbone.image_size: 28 -> 42", "policy.backbone.vision_width: 32 -> 48",
                 "policy.backbone.vision_depth: 2 -> 1", "policy.backbone.vocab_size: 512 -> 300",
                 "policy.backbone.width: 64 -> 96", "policy.backbone.depth: 2 -> 3", "policy.backbone.heads: 2 -> 4",
                 "policy.backbone.kv_heads: 1 -> 2", "policy.backbone.mlp: 128 -> 160", "policy.dit.width: 64 -> 256",
                 "policy.dit.depth: 2 -> 3", "policy.dit.heads: 2 -> 4", "policy.dit.mlp_ratio: 4.0 -> 2.0",
                 "policy.dit.state_hidden: 128 -> 1024"):
        assert f"derived: {line} (from the tensor shapes)" in printed, line
    assert "head_dim" not in printed and "qk_norm" not in printed  # kept: tiny's, and tiny's is VITRA's
    pcfg, params = policy.load(out)
    assert pcfg == other.policy and pcfg.dit.qk_norm == "vitra"
    want, _ = vitra.convert_state_dict(sd, other.policy)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(np.asarray(a), b)), params, want))
    report = json.load(open(os.path.join(out, "convert_report.json")))
    assert "policy.dit.depth: 2 -> 3" in report["derived"]
    # VITRA's JSON is checked against what the shapes say.
    (src / "vitra_config.json").write_text(json.dumps({**vitra_json, "action_model": {
        **vitra_json["action_model"], "token_size": 64}}))
    assert convert_cli.main(["vitra", "--src", str(src), "--out", str(tmp_path / "o2"), "--config", "tiny"]) == 1
    assert "token_size=64 (ours: 96)" in capsys.readouterr().err
    # A true-RMS QK-norm asked for is refused; a config that has one (the demo's) is converted with VITRA's.
    args = ["vitra", "--src", str(src), "--out", str(tmp_path / "o3"), "--config", "tiny",
            "--set", "policy.dit.qk_norm=rms"]
    assert convert_cli.main(args) == 1
    assert "qk_norm=rms" in capsys.readouterr().err
    shapes = {k: v.shape for k, v in sd.items()}
    demo, notes = vitra.derive_config(shapes, configs.get("demo").policy)
    assert demo.dit.qk_norm == "vitra" and "policy.dit.qk_norm: 'rms' -> 'vitra'" in notes
    # The shapes give heads x head_dim: a head_dim that does not divide them, or a missing tensor, is named.
    odd = dataclasses.replace(tiny, backbone=dataclasses.replace(tiny.backbone, head_dim=40))
    with pytest.raises(CheckpointError, match="set policy.backbone.head_dim"):
        vitra.derive_config(shapes, odd)
    gone = {k: v for k, v in shapes.items() if k != NET + "positional_embedding"}
    with pytest.raises(CheckpointError, match="no tensor 'act_model.net.positional_embedding'"):
        vitra.derive_config(gone, tiny)
