"""The whole policy on the `tiny` config: batch layout, loss and its gradients, learning, sampling and export."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax import export

from wh0_jax import diffusion, policy, types
from wh0_jax.configs import get
from wh0_jax.infer.export import inference_config, inference_params

CFG = get("tiny").policy
B = 3
SRC = {name: types.source_id(name) for name in types.SOURCES}


def _live(params, seed=1):
    """The params with every all-zero leaf (adaLN-Zero, final layer, biases) set to small noise.

    At init the zero-initialised head gates shut every path but the final layer; perturbing them makes every
    parameter reachable, which is what a gradient check needs.
    """
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda x: jnp.asarray(0.05 * rng.standard_normal(x.shape), x.dtype) if not np.any(x) else x,
                        params)


@pytest.fixture(scope="module")
def params():
    return policy.init(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def live(params):
    return _live(params)


@pytest.fixture(scope="module")
def batch():
    b = policy.example_batch(CFG, B, jax.random.key(1))
    return dict(b, source=jnp.array([SRC["wmh"], SRC["teleop"], SRC["hoi4d"]], jnp.int32))


@pytest.fixture(scope="module")
def grad_fn():
    """One compiled (loss, metrics), grads function shared by the loss, gradient and learning tests."""
    return jax.jit(jax.value_and_grad(lambda p, b, r: policy.loss(p, CFG, b, r), has_aux=True))


@pytest.fixture(scope="module")
def sample_fn():
    return jax.jit(lambda p, o, r, s: policy.sample(p, CFG, o, r, cfg_scale=s))


def _obs(batch):
    return {k: v for k, v in batch.items() if k not in ("actions", "source")}


def test_example_batch_layout():
    b = policy.example_batch(CFG, 5, jax.random.key(3), prompt_len=6, hands=("left", "right"))
    s = CFG.backbone.image_size
    want = {"image": ((5, s, s, 3), jnp.uint8), "tokens": ((5, 6), jnp.int32), "token_mask": ((5, 6), jnp.bool_),
            "fov": ((5, 2), jnp.float32), "state": ((5, 212), jnp.float32), "state_mask": ((5, 212), jnp.float32),
            "actions": ((5, 16, 192), jnp.float32), "action_mask": ((5, 16, 192), jnp.float32),
            "source": ((5,), jnp.int32)}
    assert set(b) == set(want) == set(policy.BATCH_KEYS)
    for k, (shape, dtype) in want.items():
        assert b[k].shape == shape and b[k].dtype == dtype, k
    tm = np.asarray(b["token_mask"])
    assert np.all(tm[:, 0]) and np.all(np.diff(tm.astype(int), axis=1) <= 0)  # right padded, never empty
    assert np.all(np.asarray(b["tokens"])[~tm] == 0)
    np.testing.assert_array_equal(np.asarray(b["action_mask"][0]), types.hand_action_mask(("left", "right")))
    assert np.all(np.asarray(b["actions"])[np.asarray(b["action_mask"]) == 0] == 0)
    assert np.all((np.asarray(b["source"]) >= 0) & (np.asarray(b["source"]) < len(types.SOURCES)))
    right = policy.example_batch(CFG, 2, jax.random.key(3))
    assert np.asarray(right["action_mask"])[:, :, types.LEFT].sum() == 0


def test_init_layout_and_trainable_mask(params):
    w = CFG.backbone.width
    assert set(params) == {"backbone", "fov", "cog", "head"}
    assert set(params["backbone"]) == {"img", "proj", "llm"}
    assert params["cog"].shape == (1, w)
    assert params["fov"]["fc1"]["kernel"].shape == (2, w) and params["fov"]["fc2"]["kernel"].shape == (w, w)
    assert params["head"]["uncond"].shape == (w,)
    assert params["head"]["pos_embed"].shape == (CFG.chunk + 2, CFG.dit.width)
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(params))
    mask = policy.trainable_mask(params, CFG)
    assert jax.tree.structure(mask) == jax.tree.structure(params)
    assert not any(jax.tree.leaves(mask["backbone"]["img"]))
    assert all(jax.tree.leaves({k: v for k, v in mask.items() if k != "backbone"}))
    assert all(jax.tree.leaves(mask["backbone"]["llm"])) and all(jax.tree.leaves(mask["backbone"]["proj"]))
    assert all(jax.tree.leaves(policy.trainable_mask(params, dataclasses.replace(CFG, freeze_vision=False))))


def test_loss_value_metrics_and_determinism(params, batch, grad_fn):
    (value, m), _ = grad_fn(params, batch, jax.random.key(5))
    assert value.shape == () and value.dtype == jnp.float32 and np.isfinite(float(value))
    assert {"loss", "per_example_loss"} | {f"loss/{c}" for c in types.components()} <= set(m)
    assert m["per_example_loss"].shape == (B,) and m["per_example_loss"].dtype == jnp.float32
    assert float(m["loss"]) == float(value)
    # Right hand only: the left components have no supervised dims and report 0.
    assert float(m["loss/left_wrist"]) == 0.0 and float(m["loss/left_joints"]) == 0.0
    # An untrained head predicts eps = 0, so each component loss is E[noise^2] ~ 1.
    assert 0.7 < float(m["loss/right_joints"]) < 1.3
    (again, _), _ = grad_fn(params, batch, jax.random.key(5))
    (other, _), _ = grad_fn(params, batch, jax.random.key(6))
    assert float(again) == float(value) and float(other) != float(value)


def test_loss_source_weights_and_per_example(live, batch, grad_fn):
    """Robot rows weigh wrist 1.6 / joints 0.4; the per-example loss is the same formula row by row."""
    rng = jax.random.key(7)
    (_, human), _ = grad_fn(live, dict(batch, source=jnp.full((B,), SRC["wmh"], jnp.int32)), rng)
    (_, robot), _ = grad_fn(live, dict(batch, source=jnp.full((B,), SRC["teleop"], jnp.int32)), rng)
    (_, mixed), _ = grad_fn(live, batch, rng)  # wmh, teleop, hoi4d
    lw, lj = float(human["loss/right_wrist"]), float(human["loss/right_joints"])
    assert float(robot["loss/right_wrist"]) == lw  # same noise and timesteps: only the weights differ
    # Both right components are active on all 16 frames: equal weight in the average.
    assert float(human["loss"]) == pytest.approx((lw + lj) / 2, rel=1e-5)
    assert float(robot["loss"]) == pytest.approx((1.6 * lw + 0.4 * lj) / 2, rel=1e-5)
    # Same masks on every row: the batch loss is the mean of the per-example losses.
    assert float(human["loss"]) == pytest.approx(float(human["per_example_loss"].mean()), rel=1e-5)
    pe = np.asarray(mixed["per_example_loss"])
    np.testing.assert_allclose(pe[[0, 2]], np.asarray(human["per_example_loss"])[[0, 2]], rtol=1e-6)
    np.testing.assert_allclose(pe[1], np.asarray(robot["per_example_loss"])[1], rtol=1e-6)


def test_loss_ignores_unsupervised_dims(live, batch, grad_fn):
    rng = jax.random.key(8)
    (base, _), _ = grad_fn(live, batch, rng)
    junk = batch["actions"] + 5.0 * (1.0 - batch["action_mask"])
    (same, _), _ = grad_fn(live, dict(batch, actions=junk), rng)
    assert float(same) == float(base)


def test_nonzero_gradient_for_every_trainable_leaf(live, batch, grad_fn):
    # The uncond vector only gets a gradient where CFG dropout (p = 0.1) hit a row: sum over a few draws.
    grads = None
    for i in range(8):
        _, g = grad_fn(live, batch, jax.random.key(100 + i))
        grads = g if grads is None else jax.tree.map(lambda a, b: jnp.abs(a) + jnp.abs(b), grads, g)
    mask = policy.trainable_mask(live, CFG)
    flat_g = jax.tree_util.tree_leaves_with_path(grads)
    flat_m = jax.tree.leaves(mask)
    dead = [jax.tree_util.keystr(k) for (k, g), m in zip(flat_g, flat_m) if m and not np.any(np.asarray(g))]
    assert not dead, f"trainable leaves without gradient: {dead}"
    assert all(np.all(np.isfinite(np.asarray(g))) for _, g in flat_g)
    # Frozen vision: stop_gradient keeps every vision-tower gradient exactly zero.
    assert not any(np.any(np.asarray(g)) for g in jax.tree.leaves(grads["backbone"]["img"]))


def test_loss_accepts_bf16_vision_params(live, batch, grad_fn):
    """The trainer may keep the frozen tower as a separate bf16 copy: loss must not assume its dtype."""
    rng = jax.random.key(10)
    (ref, _), _ = grad_fn(live, batch, rng)
    p16 = dict(live, backbone=dict(live["backbone"], img=jax.tree.map(lambda x: x.astype(jnp.bfloat16),
                                                                       live["backbone"]["img"])))
    value, m = jax.jit(lambda p, b, r: policy.loss(p, CFG, b, r))(p16, batch, rng)
    assert np.isfinite(float(value)) and m["per_example_loss"].shape == (B,)
    assert float(value) == pytest.approx(float(ref), rel=5e-2)


def test_tiny_policy_overfits_one_batch(params, batch, grad_fn):
    """Fixed batch, noise and timesteps: Adam must drive the loss down 10x; the frozen tower never moves."""
    labels = jax.tree.map(lambda m: "train" if m else "frozen", policy.trainable_mask(params, CFG))
    opt = optax.multi_transform({"train": optax.adam(3e-3), "frozen": optax.set_to_zero()}, labels)
    update = jax.jit(lambda g, s, p: opt.update(g, s, p))
    p, state, rng = params, opt.init(params), jax.random.key(11)
    losses = []
    for _ in range(100):
        (value, _), grads = grad_fn(p, batch, rng)
        updates, state = update(grads, state, p)
        p = optax.apply_updates(p, updates)
        losses.append(float(value))
    first, last = np.mean(losses[:3]), np.mean(losses[-10:])
    assert np.all(np.isfinite(losses))
    assert last < first / 10, (first, last)
    for a, b in zip(jax.tree.leaves(p["backbone"]["img"]), jax.tree.leaves(params["backbone"]["img"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_sample_shapes_and_masked_dims_exactly_zero(live, batch, sample_fn):
    mask = jnp.stack([jnp.asarray(types.hand_action_mask(h)) for h in (("right",), ("left",), ("left", "right"))])
    obs = dict(_obs(batch), action_mask=mask)
    for s in (5.0, 1.0, 0.0):
        out = sample_fn(live, obs, jax.random.key(12), s)
        assert out.shape == (B, CFG.chunk, CFG.action_dim) and out.dtype == jnp.float32
        a = np.asarray(out)
        assert np.all(np.isfinite(a))
        assert np.all(a[np.asarray(mask) == 0] == 0.0), s
        assert np.all(np.abs(a[np.asarray(mask) == 1]).max() > 0)
    again = sample_fn(live, obs, jax.random.key(12), 0.0)
    np.testing.assert_array_equal(np.asarray(again), a)
    # Without an action mask the right hand is sampled (the paper's default).
    no_mask = {k: v for k, v in obs.items() if k != "action_mask"}
    right = sample_fn(live, no_mask, jax.random.key(12), 5.0)
    np.testing.assert_array_equal(np.asarray(right)[0], np.asarray(sample_fn(live, obs, jax.random.key(12), 5.0))[0])
    assert np.all(np.asarray(right)[:, :, types.LEFT] == 0) and np.all(np.asarray(right)[:, :, 102:] == 0)


def test_cfg_scale_one_equals_conditional_sampling(live, batch, sample_fn):
    obs = _obs(batch)
    rng = jax.random.key(13)

    @jax.jit
    def conditional(p, o, r):  # the plain sampler: one batch, the cognition feature only, no guidance
        cog = policy.encode(p, CFG, o)
        n = cog.shape[0]

        def eps(x, t):
            return policy.head_eps(p, CFG, x, t, cog, o["state"], o["state_mask"], o["action_mask"],
                                   jnp.zeros((n,), bool))

        x_T = jax.random.normal(r, (n, CFG.chunk, CFG.action_dim), jnp.float32)
        return diffusion.ddim_sample(eps, x_T, CFG.diffusion, mask=o["action_mask"])

    ref = np.asarray(conditional(live, obs, rng))
    guided1 = np.asarray(sample_fn(live, obs, rng, 1.0))
    np.testing.assert_allclose(guided1, ref, atol=1e-4 * np.abs(ref).max())
    guided5 = np.asarray(sample_fn(live, obs, rng, 5.0))
    assert np.abs(guided5 - ref).max() > 1e-3 * np.abs(ref).max()  # guidance does change the result


def _per_step_sample(p, cfg, obs, rng, scale):
    """`sample` written as the plain composition: DDIM over `head_eps` of the doubled (cond | uncond) batch."""
    cog = policy.encode(p, cfg, obs)
    two = lambda x: jnp.concatenate([x, x], axis=0)  # noqa: E731
    amask = obs["action_mask"]

    def eps2(x2, t2, uncond):
        return policy.head_eps(p, cfg, x2, t2, two(cog), two(obs["state"]), two(obs["state_mask"]), two(amask), uncond)

    x_T = jax.random.normal(rng, (cog.shape[0], cfg.chunk, cfg.action_dim), jnp.float32)
    return diffusion.ddim_sample(lambda x, t: diffusion.guided_eps(eps2, x, t, scale), x_T, cfg.diffusion, mask=amask)


@pytest.mark.parametrize("unroll", [False, True])
def test_sample_equals_per_step_head_eps(live, batch, unroll):
    """The sampler's prepare-once / denoise-per-step split computes what per-step head_eps calls do (fp32), looped
    and as exported (unrolled, unstacked params), for guidance 1 and 5, with right, left and both hands in one
    batch."""
    cfg = inference_config(get("tiny"), unstack=True).policy if unroll else CFG
    params = inference_params(live, get("tiny"), unstack=True) if unroll else live
    mask = jnp.stack([jnp.asarray(types.hand_action_mask(h)) for h in (("left", "right"), ("right",), ("left",))])
    obs = dict(_obs(batch), action_mask=mask)
    fast = jax.jit(lambda p, o, r, s: policy.sample(p, cfg, o, r, cfg_scale=s))
    ref = jax.jit(lambda p, o, r, s: _per_step_sample(p, CFG, o, r, s))  # the scanned model, stacked params
    for s in (1.0, 5.0):
        want = np.asarray(ref(live, obs, jax.random.key(15), s))
        got = np.asarray(fast(params, obs, jax.random.key(15), s))
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
        assert np.all(got[np.asarray(mask) == 0] == 0.0)


def test_sample_exports_with_symbolic_batch(live, batch, sample_fn):
    """The inference export: `sample` closed over params, batch dimension symbolic."""
    obs = _obs(batch)
    (b,) = export.symbolic_shape("b")
    spec = {k: jax.ShapeDtypeStruct((b,) + v.shape[1:], v.dtype) for k, v in obs.items()}
    key = jax.random.key(0)
    fn = jax.jit(lambda o, r: policy.sample(live, CFG, o, r))
    exp = export.export(fn)(spec, jax.ShapeDtypeStruct(key.shape, key.dtype))
    rng = jax.random.key(14)
    out = exp.call(obs, rng)
    ref = sample_fn(live, obs, rng, CFG.diffusion.cfg_scale)
    assert out.shape == (B, CFG.chunk, CFG.action_dim)
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), rtol=1e-4, atol=1e-4 * float(jnp.abs(ref).max()))
    one = exp.call({k: v[:1] for k, v in obs.items()}, rng)
    assert one.shape == (1, CFG.chunk, CFG.action_dim)


@pytest.mark.parametrize("scan", [True, False])
def test_cognition_only_last_layer_matches_full_layer(params, batch, scan):
    """The last decoder layer queried at the cognition position only: the same feature and the same gradients
    as running it over the whole prefix (float32; a sliding window shorter than the prefix on the even layers)."""
    bb = dataclasses.replace(CFG.backbone, dtype="float32", scan_layers=scan, sliding_window=5)
    full = dataclasses.replace(CFG, backbone=bb, dit=dataclasses.replace(CFG.dit, dtype="float32"),
                               cognition_only_last_layer=False)
    pruned = dataclasses.replace(full, cognition_only_last_layer=True)
    p = _live(params)
    if not scan:  # the same weights, one subtree per layer
        def unstack(tree, name, n):
            tree = dict(tree)
            stacked = tree.pop(name)
            return {**tree, **{f"{name}_{i}": jax.tree.map(lambda a: a[i], stacked) for i in range(n)}}
        p = dict(p, backbone=dict(p["backbone"], img=unstack(p["backbone"]["img"], "blocks", bb.vision_depth),
                                  llm=unstack(p["backbone"]["llm"], "layers", bb.depth)))
    # jitted: one program each, not the thousands of one-op programs of running them op by op
    with jax.default_matmul_precision("highest"):
        enc = [jax.jit(lambda q, b, c=c: policy.encode(q, c, b))(p, batch) for c in (pruned, full)]
        np.testing.assert_allclose(enc[0], enc[1], atol=1e-5)
        grads = [jax.jit(jax.grad(lambda q, b, c=c: policy.loss(q, c, b, jax.random.key(2))[0]))(p, batch)
                 for c in (full, pruned)]
    g_full, g_pruned = (jax.tree.leaves(g["backbone"]["llm"]) for g in grads)
    assert any(np.abs(g).max() > 1e-4 for g in g_full)  # the check sees real decoder gradients
    for a, b in zip(g_full, g_pruned):
        np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)


def _assert_layout_of(params, cfg):
    """params have exactly the tree (names, shapes, dtypes) that `policy.init(cfg)` gives."""
    want = jax.eval_shape(lambda k: policy.init(cfg, k), jax.random.key(0))
    assert jax.tree.structure(params) == jax.tree.structure(want)
    for g, w in zip(jax.tree.leaves(params), jax.tree.leaves(want)):
        assert (g.shape, g.dtype) == (w.shape, w.dtype)


def test_unstack_layers_is_the_unscanned_layout_with_the_same_loss(live, batch):
    """unstack_layers gives exactly the tree an unscanned config initialises (names, shapes, dtypes), layer i's
    leaves are slice i of the stacks, the caller's tree is untouched, and the unscanned model computes the same
    loss from it as the scanned one from the stacks; a second unstack changes nothing."""
    flat = policy.unstacked_config(CFG)
    got = policy.unstack_layers(live)
    _assert_layout_of(got, flat)
    assert "layers" in live["backbone"]["llm"] and "blocks" in live["head"]  # not changed in place
    last = CFG.backbone.depth - 1
    np.testing.assert_array_equal(got["backbone"]["llm"][f"layers_{last}"]["up"]["kernel"],
                                  live["backbone"]["llm"]["layers"]["up"]["kernel"][last])
    np.testing.assert_array_equal(got["head"]["blocks_0"]["qkv"]["kernel"], live["head"]["blocks"]["qkv"]["kernel"][0])
    assert jax.tree.structure(policy.unstack_layers(got)) == jax.tree.structure(got)
    rng = jax.random.key(3)
    a = jax.jit(lambda p: policy.loss(p, CFG, batch, rng)[0])(live)
    b = jax.jit(lambda p: policy.loss(p, flat, batch, rng)[0])(got)
    np.testing.assert_allclose(float(b), float(a), rtol=1e-6)


@pytest.mark.parametrize("unstack", [False, True])
def test_pack_projections_is_the_packed_layout_with_the_same_loss(live, batch, unstack):
    """pack_projections gives exactly the tree a packed_projections config initialises, its qkv / gate_up leaves
    are the separate kernels (and the tower's biases) side by side, and the packed model computes the same loss,
    stacked and unstacked; packing twice changes nothing."""
    base = policy.unstacked_config(CFG) if unstack else CFG
    params = policy.unstack_layers(live) if unstack else live
    cfg = policy.packed_config(base)
    got = policy.pack_projections(params)
    _assert_layout_of(got, cfg)
    dec = got["backbone"]["llm"]["layers_0" if unstack else "layers"]
    sep = params["backbone"]["llm"]["layers_0" if unstack else "layers"]
    ax = 0 if unstack else 1
    np.testing.assert_array_equal(dec["gate_up"]["kernel"],
                                  jnp.concatenate([sep["gate"]["kernel"], sep["up"]["kernel"]], axis=ax + 1))
    vis = got["backbone"]["img"]["blocks_1" if unstack else "blocks"]
    vsep = params["backbone"]["img"]["blocks_1" if unstack else "blocks"]
    np.testing.assert_array_equal(vis["qkv"]["bias"], jnp.concatenate([vsep[n]["bias"] for n in "qkv"], axis=ax))
    assert "q" in sep and "q" not in dec  # the caller's tree is not changed
    assert jax.tree.structure(policy.pack_projections(got)) == jax.tree.structure(got)
    rng = jax.random.key(3)
    a = jax.jit(lambda p: policy.loss(p, base, batch, rng)[0])(params)
    b = jax.jit(lambda p: policy.loss(p, cfg, batch, rng)[0])(got)
    np.testing.assert_allclose(float(b), float(a), rtol=1e-6)


@pytest.mark.parametrize("unstack", [False, True])
def test_pad_vision_mlp_is_the_wider_layout_with_the_same_features(live, batch, unstack):
    """pad_vision_mlp gives exactly the tree a config with the wider vision MLP initialises, the old weights in
    place and zeros around them, and the same image features and loss, stacked and unstacked; a tree already that
    wide comes back as it was, a narrower width is an error."""
    base = policy.unstacked_config(CFG) if unstack else CFG
    params = policy.unstack_layers(live) if unstack else live
    width = policy.padded_vision_mlp(base, 48)
    assert (CFG.backbone.vision_mlp, width) == (64, 96)
    cfg = dataclasses.replace(base, backbone=dataclasses.replace(base.backbone, vision_mlp=width))
    got = policy.pad_vision_mlp(params, width)
    _assert_layout_of(got, cfg)
    name, ax = ("blocks_1", 0) if unstack else ("blocks", 1)
    new, old = got["backbone"]["img"][name], params["backbone"]["img"][name]
    assert old["fc1"]["kernel"].shape[ax + 1] == 64  # the caller's tree is not changed
    k1, k2 = np.asarray(new["fc1"]["kernel"]), np.asarray(new["fc2"]["kernel"])
    np.testing.assert_array_equal(np.take(k1, np.arange(64), axis=ax + 1), old["fc1"]["kernel"])
    np.testing.assert_array_equal(np.take(k2, np.arange(64), axis=ax), old["fc2"]["kernel"])
    assert not np.any(np.take(k1, np.arange(64, 96), axis=ax + 1))
    assert not np.any(np.take(k2, np.arange(64, 96), axis=ax))
    assert jax.tree.structure(policy.pad_vision_mlp(got, width)) == jax.tree.structure(got)
    with pytest.raises(ValueError, match="fc1: width 96 > 64"):
        policy.pad_vision_mlp(got, 64)
    img = jnp.asarray(batch["image"]).astype(jnp.float32) / 127.5 - 1.0
    feats = lambda c: jax.jit(lambda p: policy._backbone(c).apply({"params": p["backbone"]}, img,  # noqa: E731
                                                                  method="embed_image"))
    np.testing.assert_allclose(feats(cfg)(got), feats(base)(params), rtol=1e-6, atol=1e-6)
    rng = jax.random.key(3)
    a = jax.jit(lambda p: policy.loss(p, base, batch, rng)[0])(params)
    b = jax.jit(lambda p: policy.loss(p, cfg, batch, rng)[0])(got)
    np.testing.assert_allclose(float(b), float(a), rtol=1e-6)


def test_adapt_layout_follows_the_config(live):
    """adapt_layout brings checkpoint-layout params to what a config's modules read: unchanged for the trained
    layout, unstacked per part, packed on request, and idempotent."""
    same = policy.adapt_layout(live, CFG)
    assert jax.tree.structure(same) == jax.tree.structure(live)
    head_flat = dataclasses.replace(CFG, dit=dataclasses.replace(CFG.dit, scan_layers=False))
    got = policy.adapt_layout(live, head_flat)
    assert "blocks_0" in got["head"] and "layers" in got["backbone"]["llm"]
    cfg = policy.packed_config(policy.unstacked_config(CFG))
    got = policy.adapt_layout(live, cfg)
    _assert_layout_of(got, cfg)
    assert jax.tree.structure(policy.adapt_layout(got, cfg)) == jax.tree.structure(got)
