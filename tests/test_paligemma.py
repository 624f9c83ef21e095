"""The PaliGemma backbone against transformers, the HF loader's errors, and the 3B parameter count."""
from __future__ import annotations

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hf_tiny import IMAGE_TOKEN, TINY, save_tiny_hf
from jaxpr_walk import all_eqns
from wh0_jax import hf, paligemma, remat
from wh0_jax.configs import get


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("pg2"))
    model = save_tiny_hf(path)
    return path, model


def _inputs(cfg, b=3, l=7, seed=0):
    rng = np.random.default_rng(seed)
    pix = rng.uniform(-1, 1, (b, cfg.image_size, cfg.image_size, 3)).astype(np.float32)
    lens = np.array([l, 4, 1][:b])
    mask = np.arange(l)[None] < lens[:, None]
    tok = np.where(mask, rng.integers(4, 250, (b, l)), 0).astype(np.int32)
    return pix, tok, mask


def _hf_hidden(model, cfg, pix, tok, mask):
    import torch

    b, l = tok.shape
    p = cfg.num_patches
    ids = np.concatenate([np.full((b, p), IMAGE_TOKEN), tok], 1)
    am = np.concatenate([np.ones((b, p), bool), mask], 1)
    with torch.no_grad():
        out = model.model(input_ids=torch.tensor(ids), pixel_values=torch.tensor(pix.transpose(0, 3, 1, 2)),
                          attention_mask=torch.tensor(am.astype(np.int64)),
                          token_type_ids=torch.zeros(b, p + l, dtype=torch.long))  # all prefix: bidirectional
    return out.last_hidden_state.numpy(), am


@pytest.mark.parametrize("scan,packed", [(True, False), (False, False), (True, True)])
def test_encode_matches_transformers(tiny_ckpt, scan, packed):
    from wh0_jax import policy

    path, model = tiny_ckpt
    cfg, params = hf.load_paligemma(path, dtype="float32", remat_policy="none", scan_layers=scan)
    cfg = dataclasses.replace(cfg, dtype="float32")
    if not scan:  # unscanned layers: split the stacked arrays into per-layer entries
        params = policy.unstack_layers({"backbone": params})["backbone"]
    if packed:  # q|k|v and gate|up kernels as one leaf each, as an inference export holds them
        cfg = dataclasses.replace(cfg, packed_projections=True)
        params = policy.pack_projections({"backbone": params})["backbone"]
        assert "qkv" in params["llm"]["layers"] and "q" not in params["img"]["blocks"]
    pix, tok, mask = _inputs(cfg)
    ours = np.asarray(paligemma.encode(params, cfg, pix, tok, mask))
    ref, valid = _hf_hidden(model, cfg, pix, tok, mask)
    assert ours.shape == (3, cfg.num_patches + 7, cfg.width)
    err = np.abs(ours - ref)[valid].max()
    assert err <= 1e-4, err
    # Padding matters: changing a padded token changes nothing on valid positions.
    tok2 = np.where(mask, tok, 17)
    ours2 = np.asarray(paligemma.encode(params, cfg, pix, tok2, mask))
    np.testing.assert_allclose(ours2[valid], ours[valid], atol=1e-5)


@pytest.mark.parametrize("two_pass", [False, True])
def test_vision_tower_matches_transformers(tiny_ckpt, two_pass):
    """Either LayerNorm formula (`vision_norm_two_pass`) gives transformers' tower."""
    import torch

    path, model = tiny_ckpt
    cfg, params = hf.load_paligemma(path, remat_policy="none")
    cfg = dataclasses.replace(cfg, dtype="float32", vision_norm_two_pass=two_pass)
    pix, _, _ = _inputs(cfg)
    ours = np.asarray(paligemma.encode_vision(params, cfg, pix))
    with torch.no_grad():
        ref = model.model.vision_tower(torch.tensor(pix.transpose(0, 3, 1, 2))).last_hidden_state.numpy()
    assert np.abs(ours - ref).max() <= 1e-4


def test_bf16_checkpoint_and_bf16_compute(tmp_path):
    import torch

    model = save_tiny_hf(str(tmp_path), seed=1, dtype=torch.bfloat16)
    cfg, params = hf.load_paligemma(str(tmp_path), dtype=None)
    assert params["llm"]["embedder"]["embedding"].dtype == np.dtype("bfloat16")
    cfg32, params32 = hf.load_paligemma(str(tmp_path))
    cfg32 = dataclasses.replace(cfg32, dtype="float32")
    pix, tok, mask = _inputs(cfg32)
    ref, valid = _hf_hidden(model.float(), cfg32, pix, tok, mask)
    ours32 = np.asarray(paligemma.encode(params32, cfg32, pix, tok, mask))
    assert np.abs(ours32 - ref)[valid].max() <= 1e-4
    ours16 = np.asarray(paligemma.encode(params32, dataclasses.replace(cfg32, dtype="bfloat16"), pix, tok, mask),
                        np.float32)
    rel = np.abs(ours16 - ref)[valid].mean() / np.abs(ref)[valid].mean()
    assert rel < 0.05, rel


def test_loader_errors(tiny_ckpt, tmp_path):
    from wh0_jax.hf import CheckpointError, iter_safetensors

    path, _ = tiny_ckpt
    with pytest.raises(CheckpointError, match="config.json"):
        hf.load_paligemma(str(tmp_path))
    # A checkpoint with one tensor reshaped, one removed and one extra.
    import safetensors.numpy as stn

    src = os.path.join(path, "model.safetensors")
    tensors = {k: np.asarray(v, np.float32) for k, v in iter_safetensors(src)}
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text(open(os.path.join(path, "config.json")).read())

    def write(t):
        stn.save_file(t, str(bad / "model.safetensors"))

    name = "multi_modal_projector.linear.weight"
    write({**tensors, name: tensors[name][:, :-1]})
    with pytest.raises(CheckpointError, match="multi_modal_projector.linear.weight.*shape"):
        hf.load_paligemma(str(bad))
    gone = "language_model.model.layers.1.mlp.up_proj.weight"
    write({k: v for k, v in tensors.items() if k != gone})
    with pytest.raises(CheckpointError, match=r"missing.*llm\.layers\.up\.kernel layers \[1\]"):
        hf.load_paligemma(str(bad))
    write({**tensors, "foo.bar": np.zeros(3, np.float32)})
    with pytest.raises(CheckpointError, match="unknown.*foo.bar"):
        hf.load_paligemma(str(bad))
    # A sharded checkpoint whose index names a missing shard.
    (bad / "model.safetensors.index.json").write_text(json.dumps({"weight_map": {"a": "model-00001.safetensors"}}))
    with pytest.raises(CheckpointError, match="missing"):
        hf.load_paligemma(str(bad))


def test_sharded_checkpoint_loads(tiny_ckpt, tmp_path):
    import safetensors.numpy as stn

    from wh0_jax.hf import iter_safetensors

    path, _ = tiny_ckpt
    tensors = {k: np.asarray(v) for k, v in iter_safetensors(os.path.join(path, "model.safetensors"))}
    keys = sorted(tensors)
    halves = {"model-00001-of-00002.safetensors": keys[::2], "model-00002-of-00002.safetensors": keys[1::2]}
    weight_map = {}
    for file, ks in halves.items():
        stn.save_file({k: tensors[k] for k in ks}, str(tmp_path / file))
        weight_map.update({k: file for k in ks})
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    (tmp_path / "config.json").write_text(open(os.path.join(path, "config.json")).read())
    _, a = hf.load_paligemma(str(tmp_path))
    _, b = hf.load_paligemma(path)
    assert jax.tree.all(jax.tree.map(lambda x, y: bool(np.array_equal(x, y)), a, b))


def test_3b_parameter_count_matches_transformers():
    import torch
    import transformers

    cfg = get("paligemma2_3b_224").policy.backbone
    shapes = jax.eval_shape(lambda: paligemma.init_params(cfg, jax.random.key(0)))
    ours = paligemma.count_params(shapes)
    kw = hf.hf_config_dict(cfg)
    text = transformers.Gemma2Config(**{k: v for k, v in kw["text_config"].items() if k != "model_type"})
    hf_cfg = transformers.PaliGemmaConfig(vision_config=transformers.SiglipVisionConfig(**kw["vision_config"]),
                                          text_config=text, projection_dim=cfg.width)
    with torch.device("meta"):
        model = transformers.PaliGemmaForConditionalGeneration(hf_cfg)
    theirs = sum(p.numel() for p in model.parameters())  # the tied lm_head counts once
    assert ours == theirs, (ours, theirs)
    assert 2.9e9 < ours < 3.1e9


def test_tokenizer_roundtrip(tmp_path):
    from wh0_jax.tokenizer import build_word_tokenizer, load_tokenizer, tokenize

    build_word_tokenizer(["pick", "the", "red", "cube"], str(tmp_path))
    tok = load_tokenizer(str(tmp_path))
    ids, mask = tokenize(tok, ["pick the red cube", "pick the blue ball"], 6)
    assert ids.shape == (2, 6) and mask.sum(1).tolist() == [5, 5]
    assert ids[0, 0] == tok.bos_token_id == 2
    assert ids[1, 3] == tok.unk_token_id  # "blue" is not in the vocabulary


def test_sincos2d_vision_posemb():
    """The fixed table: no `pos` parameter, distinct rows per patch, and it is what the tower adds."""
    cfg = dataclasses.replace(get("tiny").policy.backbone, image_size=56, vision_posemb="sincos2d")  # 4x4 patches
    params = paligemma.init_params(cfg, jax.random.key(0))
    assert "pos" not in params["img"]
    table = np.asarray(paligemma.sincos2d_posemb(4, 4, cfg.vision_width))
    assert table.shape == (cfg.num_patches, cfg.vision_width)
    d = np.linalg.norm(table[:, None] - table[None], axis=-1)
    assert d[~np.eye(len(table), dtype=bool)].min() > 0.1  # every patch position is told apart
    # Row-major: patch 1 is one column to the right of patch 0, patch 4 one row down; the column code moves first.
    q = cfg.vision_width // 4
    np.testing.assert_allclose(table[1, :q], np.sin(1.0 * 10_000.0 ** (-np.arange(q) / q)), atol=1e-6)
    np.testing.assert_allclose(table[4, 2 * q:3 * q], np.sin(1.0 * 10_000.0 ** (-np.arange(q) / q)), atol=1e-6)
    learned = dataclasses.replace(cfg, vision_posemb="learn")
    lp = jax.tree.map(lambda x: x, paligemma.init_params(learned, jax.random.key(0)))
    lp["img"]["pos"] = table  # the learned path with the fixed table gives the same features
    pix = np.random.default_rng(0).uniform(-1, 1, (2, 56, 56, 3)).astype(np.float32)
    np.testing.assert_allclose(np.asarray(paligemma.encode_vision(params, cfg, pix)),
                               np.asarray(paligemma.encode_vision(lp, learned, pix)), atol=1e-5)
    with pytest.raises(ValueError, match="vision_width divisible by 4"):
        paligemma.sincos2d_posemb(2, 2, 6)


def test_bf16_attention_logits_stay_close_to_float32():
    """attn_logits_dtype=bfloat16 stores q.k in bf16 (soft-cap, mask and softmax in float32): a bf16-rounding-sized
    change of the attention output, and the option is what the decoder uses."""
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.normal(0, 1, s), jnp.bfloat16) for s in ((2, 7, 4, 16), (2, 7, 2, 16), (2, 7, 2, 16)))
    mask = jnp.asarray(np.tril(np.ones((7, 7), bool))[None].repeat(2, 0))
    kw = dict(scale=0.25, softcap=50.0, impl="einsum")
    ref = paligemma._dot_attention(q, k, v, mask, **kw).astype(jnp.float32)
    low = paligemma._dot_attention(q, k, v, mask, logits_dtype="bfloat16", **kw).astype(jnp.float32)
    err = float(jnp.abs(low - ref).max())
    assert 0 < err < 0.05, err
    cfg = dataclasses.replace(get("tiny").policy.backbone, dtype="bfloat16")
    params = paligemma.init_params(cfg, jax.random.key(0))
    layers = dict(params["llm"]["layers"])  # sharper attention than at init, so the logits' rounding shows
    layers.update({n: {"kernel": layers[n]["kernel"] * 30.0} for n in ("q", "k")})
    params = {**params, "llm": {**params["llm"], "layers": layers}}
    pix = jnp.asarray(rng.uniform(-1, 1, (1, cfg.image_size, cfg.image_size, 3)), jnp.float32)
    tok, m = jnp.array([[2, 5, 9]]), jnp.ones((1, 3), bool)
    h32 = paligemma.encode(params, cfg, pix, tok, m)
    h16 = paligemma.encode(params, dataclasses.replace(cfg, attn_logits_dtype="bfloat16"), pix, tok, m)
    assert not np.array_equal(np.asarray(h32), np.asarray(h16))
    np.testing.assert_allclose(np.asarray(h16, np.float32), np.asarray(h32, np.float32), atol=0.1)


def _remat_calls(jaxpr) -> int:
    """Rematerialised calls (jax.checkpoint) in a jaxpr, nested ones included."""
    return sum(e.primitive.name in ("checkpoint", "remat", "remat2") for e in all_eqns(jaxpr))


@pytest.mark.parametrize("policy,scan", [("nothing_saveable", True), ("dots_with_no_batch_dims_saveable", True),
                                         ("dots_with_no_batch_dims_and_attn_logits", True),
                                         ("save_dots_except_mlp", True), ("projections_and_flash", True),
                                         ("nothing_saveable", False),
                                         ("dots_with_no_batch_dims_saveable", False)])
def test_remat_policies_give_the_same_gradient(policy, scan):
    """Every remat policy is a memory/recompute trade only: the decoder's gradient is the one without remat,
    scanned or not; unscanned, every layer of the tower and of the decoder is its own rematerialised call (the
    policy is not dropped with the scan)."""
    cfg = dataclasses.replace(TINY, scan_layers=scan)
    params = paligemma.init_params(cfg, jax.random.key(1))
    pix, tok, mask = _inputs(cfg, b=2, l=5)

    def grads(c):
        def loss(llm):
            h = paligemma.encode({**params, "llm": llm}, c, pix, tok, mask)
            return jnp.sum(jnp.sin(h))
        return jax.jit(jax.grad(loss))(params["llm"])

    ref = grads(cfg)
    got = grads(dataclasses.replace(cfg, remat_policy=policy))
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(got)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6, err_msg=str(path))
    assert float(jnp.abs(ref["layers" if scan else "layers_0"]["q"]["kernel"]).max()) > 0
    if not scan:
        fwd = lambda c: jax.make_jaxpr(lambda p: paligemma.encode(p, c, pix, tok, mask))(params).jaxpr  # noqa: E731
        assert _remat_calls(fwd(cfg)) == 0
        assert _remat_calls(fwd(dataclasses.replace(cfg, remat_policy=policy))) == cfg.depth + cfg.vision_depth
    with pytest.raises(ValueError, match="unknown remat_policy"):
        remat.remat_policy("dots_and_everything")


def test_projections_policy_recomputes_no_norm_statistics_or_rope():
    """Under "projections_and_flash" the decoder's backward computes no RMSNorm reduction and no RoPE rotation
    (its concatenate) again: it has as many of them as without remat, where the dots policy recomputes both."""
    cfg = dataclasses.replace(TINY, scan_layers=True)
    params = paligemma.init_params(cfg, jax.random.key(1))
    pix, tok, mask = _inputs(cfg, b=2, l=5)

    def count(policy):
        c = dataclasses.replace(cfg, remat_policy=policy)
        loss = lambda llm: jnp.sum(paligemma.encode({**params, "llm": llm}, c, pix, tok, mask))  # noqa: E731
        eqns = list(all_eqns(jax.make_jaxpr(jax.grad(loss))(params["llm"]).jaxpr))
        n = {p: sum(e.primitive.name == p for e in eqns) for p in ("concatenate", "dot_general")}
        # the decoder norms' reductions: over the last axis of a [b, s, width] input
        n["norm_sums"] = sum(e.primitive.name == "reduce_sum" and e.params["axes"] == (2,)
                             and e.invars[0].aval.shape[-1] == cfg.width for e in eqns)
        return n

    none, dots, ours = count("none"), count("dots_with_no_batch_dims_saveable"), count("projections_and_flash")
    assert cfg.width != cfg.vision_width
    assert dots["norm_sums"] > none["norm_sums"] and dots["concatenate"] > none["concatenate"]  # it sees them
    assert ours["norm_sums"] == none["norm_sums"] and ours["concatenate"] == none["concatenate"]
    # no weight matmul run again either (both recompute the einsum attention's two products, which the
    # "_and_flash" half of the policy keeps on a GPU as the fused kernel's outputs)
    assert ours["dot_general"] == dots["dot_general"] == none["dot_general"] + 2


def test_head_major_attention_is_the_einsum_attention():
    """attn_impl='einsum_head_major' (q, k, v moved to head-major layout before the products) gives the einsum
    path's output and gradients: grouped heads, soft-cap and the prefix-LM mask included."""
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.normal(0, 1, s), jnp.float32) for s in ((2, 7, 4, 16), (2, 7, 2, 16), (2, 7, 2, 16)))
    mask = jnp.asarray(np.tril(np.ones((7, 7), bool))[None].repeat(2, 0)).at[1, :, 5:].set(False)
    kw = dict(scale=0.25, softcap=5.0)

    def f(impl):
        return lambda q, k, v: jnp.sum(jnp.sin(paligemma._dot_attention(q, k, v, mask, impl=impl, **kw)))

    np.testing.assert_allclose(np.asarray(paligemma._dot_attention(q, k, v, mask, impl="einsum_head_major", **kw)),
                               np.asarray(paligemma._dot_attention(q, k, v, mask, impl="einsum", **kw)),
                               rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.grad(f("einsum_head_major"), (0, 1, 2))(q, k, v), jax.grad(f("einsum"), (0, 1, 2))(q, k, v)):
        assert float(jnp.abs(b).max()) > 0
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    cfg = dataclasses.replace(TINY, scan_layers=True)
    params = paligemma.init_params(cfg, jax.random.key(2))
    pix, tok, m = _inputs(cfg, b=2, l=5)
    np.testing.assert_allclose(
        np.asarray(paligemma.encode(params, dataclasses.replace(cfg, attn_impl="einsum_head_major"), pix, tok, m)),
        np.asarray(paligemma.encode(params, cfg, pix, tok, m)), rtol=1e-5, atol=1e-5)


def test_vision_attention_impl_is_the_same_tower():
    """vision_attn_impl: the fused-attention API ("xla"; "cudnn", which off a GPU is "xla") gives the
    einsum tower's features; by default the tower follows the decoder, with "pallas" on einsum; the export swaps
    the tower's cuDNN attention for einsum (jax.export does not allow its custom call)."""
    from wh0_jax.infer import export

    cfg = dataclasses.replace(TINY, scan_layers=True)
    params = paligemma.init_params(cfg, jax.random.key(4))
    pix, _, _ = _inputs(cfg, b=2)
    ref = np.asarray(paligemma.encode_vision(params, cfg, pix))
    got = np.asarray(paligemma.encode_vision(params, dataclasses.replace(cfg, vision_attn_impl="xla"), pix))
    assert np.abs(ref).max() > 0
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    if jax.default_backend() != "gpu":  # a GPU config runs on the CPU: "cudnn" there is XLA's implementation
        got = np.asarray(paligemma.encode_vision(params, dataclasses.replace(cfg, vision_attn_impl="cudnn"), pix))
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    assert paligemma.vision_attn_impl(dataclasses.replace(cfg, attn_impl="pallas")) == "einsum"
    assert paligemma.vision_attn_impl(dataclasses.replace(cfg, attn_impl="einsum_head_major")) == "einsum_head_major"
    run = get("tiny")
    run = dataclasses.replace(run, policy=dataclasses.replace(run.policy, backbone=dataclasses.replace(
        run.policy.backbone, attn_impl="pallas", vision_attn_impl="cudnn")))
    bb = export.portable_config(run).policy.backbone
    assert (bb.attn_impl, bb.vision_attn_impl) == ("einsum", "einsum")
    assert export.portable_config(get("tiny")) == get("tiny")


@pytest.mark.parametrize("scan", [True, False])
def test_fused_projections_are_the_same_function(scan):
    """fuse_projections: the same params (names, shapes, init), the same features and gradients, whole stack and
    the last layer on the kept rows alone."""
    cfg = dataclasses.replace(TINY, scan_layers=scan, remat_policy="dots_with_no_batch_dims_saveable")
    fused = dataclasses.replace(cfg, fuse_projections=True)
    params = paligemma.init_params(cfg, jax.random.key(3))
    p_fused = paligemma.init_params(fused, jax.random.key(3))
    assert jax.tree.structure(p_fused) == jax.tree.structure(params)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(p_fused)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    pix, tok, mask = _inputs(cfg, b=2, l=5)
    for keep in (None, 2):
        def loss(llm, c):
            h = paligemma.PaliGemma(c).apply({"params": {**params, "llm": llm}}, pix, tok, mask, keep_last=keep)
            return jnp.sum(jnp.sin(h)), h
        (_, h0), g0 = jax.value_and_grad(loss, has_aux=True)(params["llm"], cfg)
        (_, h1), g1 = jax.value_and_grad(loss, has_aux=True)(params["llm"], fused)
        np.testing.assert_allclose(np.asarray(h1), np.asarray(h0), rtol=1e-5, atol=1e-5)
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g0), jax.tree.leaves(g1)):
            scale = float(np.abs(np.asarray(a)).max())  # float32 sums in another order: relative to the leaf
            assert scale > 0, path
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-6 * scale, err_msg=str(path))
    np.testing.assert_allclose(np.asarray(paligemma.encode_vision(params, fused, pix)),
                               np.asarray(paligemma.encode_vision(params, cfg, pix)), rtol=1e-5, atol=1e-5)


def test_init_std_none_is_lecun_normal():
    """init_std=None draws the decoder's kernels at 1/sqrt(fan_in) (fan_in: width for q, k, v, gate, up; heads x
    head_dim for o; mlp for down); the default keeps Gemma's 0.02. The embedding is unaffected."""
    cfg = dataclasses.replace(TINY, scan_layers=True, width=128, mlp=256, heads=4, kv_heads=2, head_dim=32)
    base = paligemma.init_params(cfg, jax.random.key(0))["llm"]
    lecun = paligemma.init_params(dataclasses.replace(cfg, init_std=None), jax.random.key(0))["llm"]
    fan_in = {"q": 128, "k": 128, "v": 128, "gate": 128, "up": 128, "o": 4 * 32, "down": 256}
    for name, n in fan_in.items():
        assert abs(float(jnp.std(base["layers"][name]["kernel"])) - 0.02) < 0.003, name
        # LeCun normal is truncated at 2 sigma and rescaled, so its sample std is close to 1/sqrt(fan_in).
        assert abs(float(jnp.std(lecun["layers"][name]["kernel"])) * np.sqrt(n) - 1) < 0.1, name
    np.testing.assert_array_equal(np.asarray(base["embedder"]["embedding"]), np.asarray(lecun["embedder"]["embedding"]))


def _doc_snippet(section: str) -> str:
    """The first ```python block under the heading `section` of docs/checkpoints.md."""
    text = open(os.path.join(os.path.dirname(__file__), "..", "docs", "checkpoints.md")).read()
    body = text.split(f"## {section}\n", 1)[1].split("\n## ", 1)[0]
    return body.split("```python\n", 1)[1].split("```", 1)[0]


def test_docs_loading_snippet_gives_float32_parity(tiny_ckpt):
    """docs/checkpoints.md's "Loading a PaliGemma2 checkpoint" snippet, run on the tiny checkpoint: float32 tensors computed in
    float32 are transformers' hidden states; the same load without compute_dtype computes in bfloat16."""
    path, model = tiny_ckpt
    code = _doc_snippet("Loading a PaliGemma2 checkpoint")
    assert '"paligemma2-3b-pt-224"' in code
    cfg = TINY
    pix, tok, mask = _inputs(cfg)
    ns = {"pixels": pix, "tokens": tok, "mask": mask}
    exec(code.replace('"paligemma2-3b-pt-224"', repr(path)), ns)
    assert (ns["cfg"].dtype, ns["cfg"].param_dtype) == ("float32", "float32")
    ref, valid = _hf_hidden(model, cfg, pix, tok, mask)
    assert np.abs(np.asarray(ns["h"]) - ref)[valid].max() <= 1e-4
    # param_dtype casts the tensors, compute_dtype is the config's dtype; `dtype=` is param_dtype's former name.
    c16, p16 = hf.load_paligemma(path, param_dtype="bfloat16")
    assert c16.dtype == "bfloat16" and c16.param_dtype == "bfloat16"
    assert all(x.dtype == np.dtype("bfloat16") for x in jax.tree.leaves(p16))
    c_old, p_old = hf.load_paligemma(path, dtype="bfloat16")
    assert c_old == c16 and jax.tree.all(jax.tree.map(lambda a, b: bool(np.array_equal(a, b)), p_old, p16))
    c_keep, p_keep = hf.load_paligemma(path, dtype=None, compute_dtype="float32")
    assert c_keep.dtype == "float32" and all(x.dtype == np.float32 for x in jax.tree.leaves(p_keep))
    with pytest.raises(TypeError, match="former name"):
        hf.load_paligemma(path, param_dtype="bfloat16", dtype="float32")
    cfg_bf16, params = hf.load_paligemma(path)
    assert (cfg_bf16.dtype, cfg_bf16.param_dtype) == ("bfloat16", "float32")
    err16 = np.abs(np.asarray(paligemma.encode(params, cfg_bf16, pix, tok, mask), np.float32) - ref)[valid].max()
    assert err16 > 1e-3  # bfloat16 compute is not float32 parity
