"""The DiT action decoder: shapes, adaLN-Zero init, causal mask, input masking, uncond, scan, DiT-B size."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpr_walk import all_eqns
from wh0_jax import dit
from wh0_jax.paligemma import count_params
from wh0_jax.policy_config import DiTConfig

CFG = DiTConfig(width=64, depth=2, heads=2, state_hidden=128, dtype="float32")
COND = 48
N = 3


def _inputs(seed=0, n=N):
    ks = jax.random.split(jax.random.key(seed), 4)
    amask = jnp.zeros((n, 16, 192)).at[:, :, 51:102].set(1.0)
    smask = jnp.zeros((n, 212)).at[:, 51:102].set(1.0)
    return dict(x_t=jax.random.normal(ks[0], (n, 16, 192)) * amask, t=jnp.array([0, 45, 99][:n]),
                cog=jax.random.normal(ks[1], (n, COND)), state=jax.random.normal(ks[2], (n, 212)) * smask,
                state_mask=smask, action_mask=amask, uncond=jnp.zeros((n,), bool))


def _model(cfg=CFG):
    return dit.DiT(cfg, cond_dim=COND)


def _perturb(params, seed=1):
    """Replaces the zero-initialised leaves by small noise so every path of the network is live."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(0.05 * rng.standard_normal(x.shape), x.dtype) if not np.any(x) else x,
                        params)


@pytest.fixture(scope="module")
def params():
    return jax.jit(lambda inp: _model().init(jax.random.key(0), **inp))(_inputs())["params"]


@pytest.fixture(scope="module")
def apply():
    return jax.jit(lambda p, inp: _model().apply({"params": p}, **inp))


def test_shapes_dtypes_and_adaln_zero_init(params, apply):
    out = apply(params, _inputs())
    assert out.shape == (N, 16, 192) and out.dtype == jnp.float32
    assert np.all(np.asarray(out) == 0.0)  # zero final layer and adaLN: an untrained head predicts eps = 0
    assert params["pos_embed"].shape == (18, CFG.width)
    assert params["uncond"].shape == (COND,)
    assert params["blocks"]["qkv"]["kernel"].shape == (CFG.depth, CFG.width, 3 * CFG.width)  # scanned layers
    assert params["blocks"]["q_norm"]["scale"].shape == (CFG.depth, CFG.width // CFG.heads)
    assert params["state_1"]["kernel"].shape == (2 * 212, CFG.state_hidden)
    assert params["x_embed_1"]["kernel"].shape == (2 * 192, CFG.width)
    for name in ("final", "final_adaLN"):
        assert not np.any(np.asarray(params[name]["kernel"]))
    assert not np.any(np.asarray(params["blocks"]["adaLN"]["kernel"]))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))


def test_causal_mask(params, apply):
    """Action frame k only sees the condition, the state and frames <= k."""
    p = _perturb(params)
    inp = _inputs()
    base = np.asarray(apply(p, inp))
    k = 5
    inp2 = dict(inp, x_t=inp["x_t"].at[:, k, 51:102].add(1.0))
    out = np.asarray(apply(p, inp2))
    np.testing.assert_array_equal(out[:, :k], base[:, :k])
    assert np.all(np.abs(out[:, k:] - base[:, k:]).max(axis=(0, 2)) > 1e-4)
    # The state token comes before every action token: changing it changes every frame.
    out = np.asarray(apply(p, dict(inp, state=inp["state"] + inp["state_mask"])))
    assert np.all(np.abs(out - base).max(axis=(0, 2)) > 1e-4)


def test_masked_inputs_are_ignored(params, apply):
    """x_t and state only enter multiplied by their masks."""
    p = _perturb(params)
    inp = _inputs()
    base = np.asarray(apply(p, inp))
    noisy = dict(inp, x_t=inp["x_t"] + 7.0 * (1 - inp["action_mask"]),
                 state=inp["state"] - 3.0 * (1 - inp["state_mask"]))
    np.testing.assert_array_equal(np.asarray(apply(p, noisy)), base)


def test_uncond_replaces_cognition_feature(params, apply):
    p = _perturb(params)
    inp = dict(_inputs(), uncond=jnp.array([True, False, True]))
    a = np.asarray(apply(p, inp))
    b = np.asarray(apply(p, dict(inp, cog=inp["cog"] * -2.0 + 1.0)))
    np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])  # the uncond rows never look at cog
    assert np.abs(a[1] - b[1]).max() > 1e-4
    manual = np.asarray(apply(p, dict(inp, uncond=jnp.zeros(3, bool),
                                      cog=jnp.where(inp["uncond"][:, None], p["uncond"][None], inp["cog"]))))
    np.testing.assert_allclose(a, manual, atol=1e-6)


def test_scanned_equals_unrolled(params, apply):
    p = _perturb(params)
    flat = dict(p)
    blocks = flat.pop("blocks")
    for i in range(CFG.depth):
        flat[f"blocks_{i}"] = jax.tree.map(lambda x: x[i], blocks)
    unrolled = _model(dataclasses.replace(CFG, scan_layers=False))
    inp = _inputs()
    out = jax.jit(lambda q, x: unrolled.apply({"params": q}, **x))(flat, inp)
    np.testing.assert_allclose(np.asarray(out), np.asarray(apply(p, inp)), atol=1e-5)


@pytest.mark.parametrize("remat", ["none", "dots_with_no_batch_dims_saveable"])
def test_buffer_scan_is_the_same_function_and_gradient(params, remat):
    """scan_impl "buffers" (`layer_scan`, the default) and "lax" (flax's scan): the same eps and the same gradient
    in every parameter and in the conditioning; only "buffers" allocates its buffers uninitialised (lax.empty),
    one of them the stacked gradient of each block weight."""
    p, inp = _perturb(params), _inputs()

    def grads(impl):
        m = _model(dataclasses.replace(CFG, scan_impl=impl, remat_policy=remat))
        loss = lambda q, cog: jnp.sum(jnp.sin(m.apply({"params": q}, **{**inp, "cog": cog})))  # noqa: E731
        jaxpr = jax.make_jaxpr(jax.grad(loss, argnums=(0, 1)))(p, inp["cog"])
        empties = [tuple(e.params["shape"]) for e in all_eqns(jaxpr.jaxpr) if e.primitive.name == "empty"]
        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(p, inp["cog"]), empties

    (v0, g0), empty0 = grads("lax")
    (v1, g1), empty1 = grads("buffers")
    assert not empty0 and set(map(tuple, jax.tree.map(lambda a: a.shape, jax.tree.leaves(p["blocks"])))) <= set(empty1)
    np.testing.assert_allclose(float(v1), float(v0), rtol=1e-6)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(g0), jax.tree.leaves(g1)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6, err_msg=str(path))
    assert float(jnp.abs(g0[0]["blocks"]["fc1"]["kernel"]).max()) > 0


def test_reduce_attention_is_the_same_function(params, apply):
    """attn_impl="reduce" (broadcast products reduced): the same eps and parameter gradients as the einsum path
    (float32, to rounding), causal alike; in bf16 the same to bf16 rounding; an unknown impl is refused."""
    p = _perturb(params)
    inp = _inputs()
    red = _model(dataclasses.replace(CFG, attn_impl="reduce"))
    out = jax.jit(lambda q, x: red.apply({"params": q}, **x))(p, inp)
    ref = np.asarray(apply(p, inp))
    np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    loss = lambda m: jax.jit(jax.grad(lambda q: jnp.sum(jnp.sin(m.apply({"params": q}, **inp)))))  # noqa: E731
    g_red, g_ref = loss(red)(p), loss(_model())(p)
    for a, b in zip(jax.tree.leaves(g_red), jax.tree.leaves(g_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-4 * float(np.abs(b).max()) + 1e-9)
    q, k, v = (jax.random.normal(jax.random.key(i), (2, 18, 3, 16), jnp.bfloat16) for i in range(3))
    a, b = dit.causal_attention(q, k, v, "reduce"), dit.causal_attention(q, k, v, "einsum")
    assert a.dtype == b.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), atol=2e-2)
    k2 = k.at[:, 9:].set(0.0)  # later keys never reach earlier queries
    np.testing.assert_array_equal(np.asarray(dit.causal_attention(q, k2, v, "reduce")[:, :9], np.float32),
                                  np.asarray(a[:, :9], np.float32))
    with pytest.raises(ValueError, match="attn_impl"):
        dit.causal_attention(q, k, v, "flash")


def test_two_pass_layer_norm_is_the_same_function(params, apply):
    """norm_two_pass (the variance as the mean of centred squares): the same eps to float32 rounding, alone and
    with the reduce attention (the sampler's candidate pair)."""
    p = _perturb(params)
    inp = _inputs()
    ref = np.asarray(apply(p, inp))
    for extra in ({}, {"attn_impl": "reduce"}):
        m = _model(dataclasses.replace(CFG, norm_two_pass=True, **extra))
        out = jax.jit(lambda q, x: m.apply({"params": q}, **x))(p, inp)
        np.testing.assert_allclose(np.asarray(out), ref, rtol=1e-5, atol=1e-5 * np.abs(ref).max())
    # and it is another program: the centred form squares x - mean, the fast one x itself
    jaxpr = lambda c: str(jax.make_jaxpr(lambda q: _model(c).apply({"params": q}, **inp))(p))  # noqa: E731
    assert jaxpr(dataclasses.replace(CFG, norm_two_pass=True)) != jaxpr(CFG)


def test_bf16_compute_over_fp32_params(params, apply):
    cfg = dataclasses.replace(CFG, dtype="bfloat16", remat_policy="nothing_saveable")
    p = _perturb(params)
    out = jax.jit(lambda inp: _model(cfg).apply({"params": p}, **inp))(_inputs())
    ref = apply(p, _inputs())
    assert out.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(out)))
    rel = float(jnp.linalg.norm(out - ref) / jnp.linalg.norm(ref))
    assert rel < 5e-2, rel


def test_dit_b_parameter_count():
    """DiT-B as specified (width 768, 12 blocks, mlp 4x, state MLP 424-3072-768-768) on a 2304-wide backbone."""
    cfg, d, c, L = DiTConfig(), 768, 2304, 12
    shapes = jax.eval_shape(lambda: dit.DiT(cfg, cond_dim=c).init(jax.random.key(0), **{
        k: jnp.zeros(v.shape, v.dtype) for k, v in _inputs(n=1).items()} | {"cog": jnp.zeros((1, c))}))["params"]
    lin = lambda i, o: i * o + o  # noqa: E731
    block = lin(d, 6 * d) + lin(d, 3 * d) + 2 * (d // 12) + lin(d, d) + lin(d, 4 * d) + lin(4 * d, d)
    expected = (c + lin(c, d) + lin(256, d) + lin(d, d) + lin(424, 3072) + lin(3072, d) + lin(d, d)
                + lin(384, d) + lin(d, d) + 18 * d + L * block + lin(d, 2 * d) + lin(d, 192))
    assert count_params(shapes) == expected
    assert 125e6 < expected < 140e6  # DiT-B-sized
    assert shapes["blocks"]["fc1"]["kernel"].shape == (L, d, 4 * d)


@pytest.mark.parametrize("scan", [True, False])
def test_prepare_then_denoise_equals_call(params, apply, scan):
    """Sampling's split: `prepare` once for the timesteps, `denoise` per step == the one-step model at each t.

    With groups=2 the x_t rows serve a cond and an uncond copy of the batch, as guidance runs them.
    """
    p = _perturb(params)
    cfg, q = CFG, p
    if not scan:  # the same weights as unscanned blocks
        cfg = dataclasses.replace(CFG, scan_layers=False)
        q = {k: v for k, v in p.items() if k != "blocks"}
        for i in range(CFG.depth):
            q[f"blocks_{i}"] = jax.tree.map(lambda x: x[i], p["blocks"])
    inp = _inputs()
    ts = jnp.array([90, 40, 0])
    uncond = jnp.array([False] * N + [True] * N)
    two = lambda x: jnp.concatenate([x, x], axis=0)  # noqa: E731
    model = _model(cfg)
    pre = jax.jit(lambda q, i: model.apply({"params": q}, two(i["cog"]), two(i["state"]), two(i["state_mask"]),
                                           uncond, ts, method=dit.DiT.prepare))(q, inp)
    assert pre["prefix"].shape == (2 * N, 2, CFG.width)
    assert pre["mod"].shape == (CFG.depth, len(ts), 2 * N, 6 * CFG.width)
    assert pre["final_mod"].shape == (len(ts), 2 * N, 2 * CFG.width)
    denoise = jax.jit(lambda q, x, m, pre, i: model.apply(
        {"params": q}, x, m, pre["prefix"], pre["mod"][:, i], pre["final_mod"][i], groups=2, method=dit.DiT.denoise))
    for i, t in enumerate(np.asarray(ts)):
        got = np.asarray(denoise(q, inp["x_t"], inp["action_mask"], pre, i))
        want = np.asarray(apply(p, dict({k: two(v) for k, v in inp.items()}, t=jnp.full((2 * N,), t), uncond=uncond)))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
        assert np.abs(want[:N] - want[N:]).max() > 1e-4  # the uncond half does differ


@pytest.mark.parametrize("kind", ["vitra", "rms"])
def test_qk_norm_matches_the_float64_formula(kind):
    """`dit.qk_norm` against float64 NumPy: "vitra" is timm 0.9.10's RmsNorm as VITRA's DiT runs it (no apex),
    x * rsqrt(var(x) + eps) * w with torch.var's default unbiased variance (divided by h - 1) and x not centred;
    "rms" is x * rsqrt(mean(x^2) + eps) * w. Rows of variance about eps tell where eps sits; rows far from zero
    mean tell a variance from a mean square."""
    rng = np.random.default_rng(0)
    h, eps = 12, 1e-6
    x = rng.normal(size=(2, 3, 2, 4, h))
    x[:, 1] *= 1e-3             # variance ~ eps
    x[:, 2] = 0.5 * x[:, 2] + 3.0   # mean 3, spread 0.5
    w_q, w_k = rng.uniform(0.5, 1.5, h), rng.uniform(0.5, 1.5, h)
    q, k = dit.qk_norm(jnp.asarray(x, jnp.float32), jnp.asarray(w_q, jnp.float32), jnp.asarray(w_k, jnp.float32),
                       eps, kind)
    assert q.shape == k.shape == (2, 3, 4, h) and q.dtype == jnp.float32

    def ref(a, w):
        var = a.var(-1, ddof=1, keepdims=True) if kind == "vitra" else (a * a).mean(-1, keepdims=True)
        return a / np.sqrt(var + eps) * w

    want_q, want_k = ref(x[:, :, 0], w_q), ref(x[:, :, 1], w_k)
    np.testing.assert_allclose(np.asarray(q), want_q, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(k), want_k, rtol=2e-5, atol=1e-6)
    # The test tells the readings apart: eps outside the root, the biased variance, the other norm.
    a = x[:, :, 0]
    var = a.var(-1, ddof=1, keepdims=True) if kind == "vitra" else (a * a).mean(-1, keepdims=True)
    others = [a / (np.sqrt(var) + eps) * w_q,
              a / np.sqrt((a.var(-1, keepdims=True) if kind == "vitra" else var * h / (h - 1)) + eps) * w_q,
              a / np.sqrt(((a * a).mean(-1, keepdims=True) if kind == "vitra" else a.var(-1, ddof=1, keepdims=True))
                          + eps) * w_q]
    for other in others:
        assert np.abs(other - want_q).max() > 1e-3 * np.abs(want_q).max()
    torch = pytest.importorskip("torch")
    t = torch.tensor(a)
    np.testing.assert_allclose(torch.var(t, dim=-1, keepdim=True).numpy(), a.var(-1, ddof=1, keepdims=True),
                               rtol=1e-12)  # torch.var's default, as timm 0.9.10 calls it, is the unbiased one


def test_qk_norm_reaches_every_path(params):
    """`DiTConfig.qk_norm` is what every path computes: the one-step model under each attn_impl (training's einsum
    and reduce, and "pallas" / "block", XLA's paths on the CPU) and the sampler's split with the fused blocks
    (attn_impl "block" in `denoise`); the two norms give different eps; an unknown one is refused."""
    p, inp = _perturb(params), _inputs()
    ts = jnp.array([90, 0])
    eps = {}
    for kind in ("vitra", "rms"):
        outs = []
        for impl in ("einsum", "reduce", "pallas", "block"):
            m = _model(dataclasses.replace(CFG, qk_norm=kind, attn_impl=impl))
            outs.append(np.asarray(jax.jit(lambda q, x, m=m: m.apply({"params": q}, **x))(p, inp)))
        for o in outs[1:]:
            np.testing.assert_allclose(o, outs[0], rtol=1e-5, atol=1e-5 * np.abs(outs[0]).max())
        eps[kind] = outs[0]
        m = _model(dataclasses.replace(CFG, qk_norm=kind, attn_impl="block"))
        pre = m.apply({"params": p}, inp["cog"], inp["state"], inp["state_mask"], inp["uncond"], ts,
                      method=dit.DiT.prepare)
        denoise = jax.jit(lambda q, pre, i, m=m: m.apply({"params": q}, inp["x_t"], inp["action_mask"], pre["prefix"],
                                                         pre["mod"][:, i], pre["final_mod"][i], method=dit.DiT.denoise))
        for i, t in enumerate(np.asarray(ts)):
            got = np.asarray(denoise(p, pre, i))
            want = np.asarray(_model(dataclasses.replace(CFG, qk_norm=kind)).apply(
                {"params": p}, **dict(inp, t=jnp.full((N,), t))))
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert np.abs(eps["vitra"] - eps["rms"]).max() > 1e-3 * np.abs(eps["rms"]).max()
    with pytest.raises(ValueError, match="qk_norm 'l2'"):
        _model(dataclasses.replace(CFG, qk_norm="l2")).apply({"params": p}, **inp)
