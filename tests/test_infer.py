"""Exported inference on the `tiny` config: export vs in-process sample, training preprocessing, the runtime's
imports, bad inputs and artifacts, NaN safety, the grasp prior and Inspire commands."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import zipfile

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wh0_jax import configs, policy, types
from wh0_jax.data import convert, episode, stats as dstats
from wh0_jax.infer import ArtifactError, GraspPrior, InputError, artifact as art, export as ex, load, runtime
from wh0_jax.tokenizer import build_word_tokenizer, load_tokenizer, tokenize
from wh0_jax.train.loop import train
from wh0_jax.train.synthetic import SyntheticLoader

CFG = configs.override(configs.get("tiny"), {"train.steps": 3, "train.ckpt_every": 3, "train.log_every": 3})
S = CFG.policy.backbone.image_size
WORDS = "pick up the red cup put apple in bowl open drawer".split()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A trained tiny run with non-trivial stats and a word tokenizer beside it."""
    out = str(tmp_path_factory.mktemp("run"))
    train(CFG, out, loader=SyntheticLoader(CFG), quiet=True)
    rng = np.random.default_rng(0)
    st = dstats.identity_stats()
    for k in st:
        st[k] = (rng.normal(0, 0.3, st[k].shape) if k.endswith("mean") else rng.uniform(0.2, 2.0, st[k].shape))
    dstats.write_stats(os.path.join(out, "stats.json"), st)
    tok = build_word_tokenizer(WORDS, os.path.join(out, "tok"))
    return out, tok


@pytest.fixture(scope="module")
def artifact(run, tmp_path_factory):
    out, tok = run
    path = str(tmp_path_factory.mktemp("art") / "policy.wh0")
    manifest = ex.export_run(out, path, tokenizer_dir=tok)
    return path, manifest


@pytest.fixture(scope="module")
def pol(artifact):
    return load(artifact[0])


@pytest.fixture(scope="module")
def trained(run):
    from wh0_jax.train.checkpoint import load_params

    cfg, params, _, step = load_params(run[0])
    return cfg, params


@pytest.fixture(scope="module")
def sample_fn():
    return jax.jit(lambda p, o, k: policy.sample(p, CFG.policy, o, jax.random.wrap_key_data(k, impl="threefry2x32")))


def _inputs(b, seed=0, h=48, w=64):
    rng = np.random.default_rng(seed)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(b)]
    instr = [["pick up the red cup", "open the drawer", "put the apple in the bowl", "cup"][i % 4] for i in range(b)]
    fov = rng.uniform(0.8, 1.3, (b, 2))
    state = rng.normal(0, 0.5, (b, 51)).astype(np.float32)
    return images, instr, fov, state


def test_manifest_describes_the_function(artifact, pol):
    path, m = artifact
    assert m["format"] == "wh0-policy" and m["platforms"] == ["cpu", "cuda"]
    assert m["inputs"]["image"] == {"shape": ["b", S, S, 3], "dtype": "uint8"}
    assert m["outputs"]["actions"] == {"shape": ["b", 16, 192], "dtype": "float32"}
    assert m["sampler"] == {"ddim_steps": 10, "cfg_scale": 5.0} and m["stats"] == "run"
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    assert {"sample.jaxexport", "params.bin", "stats.json", "config.json", "tokenizer/tokenizer.json"} <= names
    assert set(m["files"]) == names - {"manifest.json"} and len(m["hash"]) == 64
    assert pol.manifest["hash"] == m["hash"]


def test_exported_equals_in_process_sample(pol, trained, sample_fn):
    """Same obs, same key: the artifact's function and policy.sample agree to 1e-5 (fp32), batch 3 and 1."""
    _, params = trained
    obs = pol.preprocess(*_inputs(3))
    key = np.array([7, 11], np.uint32)
    got = pol.sample_normalized(obs, key)
    want = np.asarray(sample_fn(params, {k: obs[k] for k in runtime.OBS_ORDER}, key))
    assert got.shape == (3, 16, 192) and np.abs(want).max() > 0.1
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    one = {k: v[:1] for k, v in obs.items()}
    np.testing.assert_allclose(pol.sample_normalized(one, key),
                               np.asarray(sample_fn(params, {k: one[k] for k in runtime.OBS_ORDER}, key)),
                               rtol=1e-5, atol=1e-5)
    other = pol.sample_normalized(obs, np.array([7, 12], np.uint32))
    assert np.abs(other - got).max() > 1e-3  # the key matters
    n = pol._fn._cache_size()
    pol.sample_normalized(pol.preprocess(*_inputs(3, seed=9)), key)
    assert pol._fn._cache_size() == n  # new inputs of a seen batch size: no recompilation


def test_pipeline_is_the_training_pipeline(run, pol, trained, sample_fn):
    """image / FoV / prompt / state in, physical actions out == the data pipeline's functions around policy.sample."""
    out, tok_dir = run
    _, params = trained
    images, instr, _, state = _inputs(2, seed=3, h=60, w=80)
    k = np.array([[70.0, 0, 40.0], [0, 72.0, 30.0], [0, 0, 1]])
    hw = images[0].shape[:2]
    st = dstats.read_stats(os.path.join(out, "stats.json"))
    st32 = {n: np.asarray(v, np.float32) for n, v in st.items()}  # the loader's float32 stats
    tok = load_tokenizer(tok_dir)
    ref_obs = {"image": np.stack([convert.preprocess_frame(im[..., ::-1], k, S)[..., ::-1] for im in images]),
               "fov": np.stack([episode.fov_of(k, hw)] * 2)}
    ref_obs["tokens"], ref_obs["token_mask"] = tokenize(tok, instr, CFG.data.prompt_len)
    full = np.zeros((2, 212), np.float32)
    full[:, types.RIGHT] = state
    smask = np.broadcast_to(types.hand_state_mask(("right",)), (2, 212)).astype(np.float32)
    amask = np.broadcast_to(types.hand_action_mask(("right",)), (2, 16, 192)).astype(np.float32)
    norm = episode.normalize({"state": full, "state_mask": smask, "actions": np.zeros((2, 16, 192), np.float32),
                              "action_mask": amask}, st32)
    ref_obs.update(state=norm["state"], state_mask=smask, action_mask=amask)
    key = np.array([1, 2], np.uint32)
    want = episode.denormalize_actions(np.asarray(sample_fn(params, ref_obs, key), np.float64), st)[..., :102]
    want = want * amask[..., :102]
    obs = pol.preprocess(images, instr, None, state, "right", intrinsics=np.stack([k, k]))
    for name in ("image", "tokens", "token_mask", "fov", "state", "state_mask", "action_mask"):
        np.testing.assert_array_equal(obs[name], ref_obs[name], err_msg=name)
    got = pol.batch(images, instr, None, state, "right", intrinsics=np.stack([k, k]), rng=key)
    assert got.shape == (2, 16, 102) and not got[:, :, types.LEFT].any()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # A full-image FoV (principal point at the centre) gives the crop's FoV of the same camera.
    k_c = np.array([[70.0, 0, 40.0], [0, 72.0, 30.0], [0, 0, 1]])
    full_fov = np.array([2 * np.arctan(40.0 / 70.0), 2 * np.arctan(30.0 / 72.0)])
    np.testing.assert_allclose(runtime.crop_fov(full_fov, hw), episode.fov_of(k_c, hw), rtol=1e-6)


def test_compiler_options_reach_the_compile(artifact, pol):
    """XLA options given to load() compile the same function (same actions); a bad one is a clear error."""
    assert runtime.parse_compiler_options(["xla_gpu_graph_min_graph_size=1", "a=true", "b=FUSION,CUBLAS"]) == {
        "xla_gpu_graph_min_graph_size": 1, "a": True, "b": "FUSION,CUBLAS"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        runtime.parse_compiler_options(["no_value"])
    obs = pol.preprocess(*_inputs(2))
    key = np.array([3, 4], np.uint32)
    other = load(artifact[0], verify=False, compiler_options={"xla_gpu_graph_min_graph_size": 1})
    np.testing.assert_array_equal(other.sample_normalized(obs, key), pol.sample_normalized(obs, key))
    bad = load(artifact[0], verify=False, compiler_options={"xla_no_such_option": 1})
    with pytest.raises(Exception, match="xla_no_such_option"):
        bad.sample_normalized(obs, key)


def test_runtime_needs_only_jax_numpy_tokenizers(artifact, pol, tmp_path):
    """load + call in a process where flax, optax, orbax, grain, transformers, cv2 and the training code fail.

    It loads with a persistent compilation cache, which the call fills.
    """
    path, _ = artifact
    img = np.random.default_rng(5).integers(0, 256, (S, S, 3), dtype=np.uint8)
    np.save(tmp_path / "img.npy", img)
    code = textwrap.dedent(f"""
        import sys, numpy as np
        BLOCKED = ("flax", "optax", "orbax", "grain", "transformers", "cv2", "torch",
                   "wh0_jax.train", "wh0_jax.data", "wh0_jax.policy", "wh0_jax.configs", "wh0_jax.paligemma")
        class Block:
            def find_spec(self, name, path=None, target=None):
                if any(name == b or name.startswith(b + ".") for b in BLOCKED):
                    raise ImportError("blocked in this test: " + name)
        sys.meta_path.insert(0, Block())
        from wh0_jax.infer import load
        import os
        pol = load({path!r}, compile_cache={str(tmp_path / 'xla')!r})
        a = pol(np.load({str(tmp_path / 'img.npy')!r}), "pick up the red cup", [1.0, 1.0], np.zeros(51), rng=3)
        np.save({str(tmp_path / 'out.npy')!r}, a)
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("flax", "optax", "orbax", "grain", "cv2"))
        print("LOADED", bad)
        print("CACHED", len(os.listdir({str(tmp_path / 'xla')!r})) > 0)
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "LOADED []" in r.stdout
    assert "CACHED True" in r.stdout, r.stdout
    pol.prior.enabled = False
    try:
        want = pol(img, "pick up the red cup", [1.0, 1.0], np.zeros(51), rng=3)
    finally:
        pol.prior.enabled = True
    got = np.load(tmp_path / "out.npy")
    pol.prior.reset()
    # The subprocess ran with the prior on: compare the dims the prior does not touch, and the rest is >= ours.
    from wh0_jax.infer.prior import flexion_index

    free = np.setdiff1d(np.arange(102), flexion_index("right"))
    np.testing.assert_allclose(got[:, free], want[:, free], rtol=1e-6, atol=1e-6)
    assert np.all(got[:, flexion_index("right")] >= want[:, flexion_index("right")] - 1e-6)


def test_numpy_resize_matches_opencv():
    rng = np.random.default_rng(0)
    for side, size in ((100, 28), (97, 28), (28, 28), (20, 28), (513, 224)):
        img = rng.integers(0, 256, (side, side, 3), dtype=np.uint8)
        a = runtime.resize_square(img, size, use_cv2=True).astype(int)
        b = runtime.resize_square(img, size, use_cv2=False).astype(int)
        assert a.shape == b.shape == (size, size, 3)
        assert np.abs(a - b).max() <= 1, (side, size)


def test_device_resize_matches_the_numpy_resize(pol):
    """The accelerator's resize (float32 matmuls) is the NumPy path's up to float32 ties, shrinking and growing; the
    policy uses it when asked and gives the host path's obs otherwise."""
    rng = np.random.default_rng(1)
    for side, size in ((100, 28), (97, 28), (28, 28), (20, 28), (480, 224)):
        img = rng.integers(0, 256, (2, side, side, 3), dtype=np.uint8)
        got = np.asarray(runtime.resize_square_device(jnp.asarray(img), size)).astype(int)
        want = np.stack([runtime.resize_square(im, size, use_cv2=False) for im in img]).astype(int)
        assert got.shape == want.shape == (2, size, size, 3)
        assert np.abs(got - want).max() <= 1 and np.mean(got == want) > 0.999, (side, size)
    images, instr, fov, state = _inputs(2, seed=4, h=60, w=80)
    host = pol.preprocess(images, instr, fov, state, resize_on_device=False)
    dev = pol.preprocess(images, instr, fov, state, resize_on_device=True)
    assert isinstance(host["image"], np.ndarray) and not isinstance(dev["image"], np.ndarray)
    assert np.abs(np.asarray(dev["image"]).astype(int) - host["image"].astype(int)).max() <= 1
    for k in runtime.OBS_ORDER[1:]:
        np.testing.assert_array_equal(dev[k], host[k], err_msg=k)
    key = np.array([5, 6], np.uint32)
    np.testing.assert_allclose(pol.sample_normalized(dev, key), pol.sample_normalized(host, key), atol=0.05)
    mixed = pol.preprocess([images[0], images[1][:50]], instr, fov, state, resize_on_device=True)
    assert isinstance(mixed["image"], np.ndarray)  # crops of two sizes: resized on the host


def test_a_call_hands_over_the_obs_as_one_array(pol):
    """The obs' small arrays and the key travel as one int32 array, which the program splits back bit for bit
    (float32 fields bit-cast, the token mask as 0 / 1); an obs field of the wrong shape is an error naming it."""
    obs = pol.preprocess(*_inputs(2))
    key = np.array([7, 2 ** 32 - 1], np.uint32)
    image, small = pol._pack_obs(obs, key)
    assert small.dtype == np.int32 and small.ndim == 1 and image is obs["image"]
    got, got_key = jax.jit(pol._unpack_obs)(jnp.asarray(image), small)
    assert sorted(got) == sorted(runtime.OBS_ORDER)
    np.testing.assert_array_equal(np.asarray(got_key), key)
    for k in runtime.OBS_ORDER:
        g, w = np.asarray(got[k]), np.asarray(obs[k])
        assert g.dtype == w.dtype, k
        np.testing.assert_array_equal(g, w, err_msg=k)
    bad = dict(obs, state=obs["state"][:, :10])
    with pytest.raises(runtime.InputError, match=r"obs\['state'\]: expected shape \(2, 212\)"):
        pol._pack_obs(bad, key)


def test_packed_inputs_give_the_same_actions(artifact, pol, monkeypatch):
    """pack_inputs: small leaves in one buffer per dtype, the same function: the same actions bit for bit, on the
    device or host resize path, with fewer arrays a call."""
    plan, bufs = runtime.pack_leaves(pol._params, small=100)
    assert plan["n_big"] > 0 and len(bufs) < len(pol._params)
    for a, b in zip(runtime.unpack_leaves(plan, bufs), pol._params):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    monkeypatch.setattr(runtime, "SMALL_LEAF", 100)  # big and small leaves in the tiny model too
    packed = load(artifact[0], verify=False, pack_inputs=True)
    assert packed._plan["n_big"] > 0 and len(packed._params) == packed._plan["n_big"] + len(packed._plan["dtypes"])
    assert len(packed._params) < len(pol._params)
    key = np.array([5, 6], np.uint32)
    for dev in (False, True):
        obs = pol.preprocess(*_inputs(3), resize_on_device=dev)
        np.testing.assert_array_equal(packed.sample_normalized(obs, key), pol.sample_normalized(obs, key))
    images, instr, fov, state = _inputs(1, seed=4)
    np.testing.assert_array_equal(packed.batch(images, instr, fov, state, rng=3), pol.batch(images, instr, fov, state, rng=3))


def test_bad_inputs_are_clear_errors(pol):
    img, instr, fov, state = _inputs(1)
    img = img[0]
    cases = [
        (dict(image=img.astype(np.float32)), "image: expected dtype uint8"),
        (dict(image=img[..., :2]), r"image: expected shape \[h, w, 3\]"),
        (dict(image=img[None]), r"image: expected shape \[h, w, 3\]"),
        (dict(state=np.full(51, np.nan)), "state: NaN or inf"),
        (dict(state=np.zeros(50)), r"state: expected shape \(51,\), \(102,\) or \(212,\)"),
        (dict(hand="middle"), "hand: unknown hand 'middle'"),
        (dict(fov=[70.0, 50.0]), r"fov: .* outside \(0, pi\)"),
        (dict(fov=[1.0]), r"fov: expected \[2\]"),
        (dict(fov=None), "pass exactly one"),
    ]
    base = dict(image=img, instruction="pick up the cup", fov=fov[0], state=state[0], hand="right")
    for change, msg in cases:
        kw = dict(base, **change)
        with pytest.raises(InputError, match=msg):
            pol(kw["image"], kw["instruction"], kw["fov"], kw["state"], kw["hand"])
    with pytest.raises(InputError, match="hand='both' needs"):
        pol(img, "cup", fov[0], state[0], "both")


def test_bad_artifacts_are_clear_errors(artifact, tmp_path):
    path, m = artifact
    junk = tmp_path / "junk.wh0"
    junk.write_bytes(b"not a zip")
    with pytest.raises(ArtifactError, match="not a zip file"):
        load(str(junk))
    with pytest.raises(ArtifactError, match="no such artifact"):
        load(str(tmp_path / "missing.wh0"))

    def rewrite(name, edit_manifest=None, edit_member=None):
        out = tmp_path / name
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w") as dst:
            for n in src.namelist():
                data = src.read(n)
                if n == "manifest.json" and edit_manifest:
                    data = json.dumps(edit_manifest(json.loads(data))).encode()
                if edit_member and n == edit_member[0]:
                    data = edit_member[1](data)
                dst.writestr(n, data)
        return str(out)

    with pytest.raises(ArtifactError, match="format_version' is 99"):
        load(rewrite("v99.wh0", lambda d: dict(d, format_version=99)))
    with pytest.raises(ArtifactError, match=r"exported for platforms \['cuda'\].*'cpu'"):
        load(rewrite("cuda.wh0", lambda d: dict(d, platforms=["cuda"])))
    with pytest.raises(ArtifactError, match="member 'stats.json' has sha256"):
        load(rewrite("tampered.wh0", edit_member=("stats.json", lambda b: b.replace(b"0", b"1", 1))))
    with pytest.raises(ArtifactError, match="cannot be deserialized"):
        load(rewrite("fn.wh0", edit_member=("sample.jaxexport", lambda b: b[:100])), verify=False)


def test_finite_input_never_gives_nan(pol):
    img = np.full((S, S, 3), 255, np.uint8)
    out = pol.batch([img, img * 0], ["", "cup " * 200], np.array([[1e-6, 1e-6], [np.pi - 1e-6, 3.1]]),
                    np.array([np.full(51, 3e37), np.full(51, -3e37)], np.float32), "right", rng=0)
    assert np.all(np.isfinite(out))


def test_grasp_prior_monotone_closure_then_release():
    idx = runtime.types.hand_slice("right").start + 6 + 3 * np.arange(12) + 2
    rng = np.random.default_rng(0)
    p = GraspPrior(grasp_flexion=0.7, hold_calls=2)
    a = rng.normal(0, 0.05, (16, 102)).astype(np.float32)
    a[:, idx] = (np.linspace(0.0, 0.5, 16) + 0.2 * np.sin(np.arange(16)))[:, None]   # closing, with jitter
    out = p(a, ("right",), state=None)
    assert np.all(np.diff(out[:, idx], axis=0) >= 0)                         # never opens
    keep = np.setdiff1d(np.arange(102), idx)
    np.testing.assert_array_equal(out[:, keep], a[:, keep])                 # wrist, thumb, left untouched
    opening = a.copy()
    opening[:, idx] = 0.1                                                   # the next chunk tries to open
    out2 = p(opening, ("right",))
    np.testing.assert_allclose(out2[:, idx], np.broadcast_to(out[-1, idx], (16, 12)))
    # Closed for two calls: the grasp is reached, the prior lets the hand open again.
    closed = a.copy()
    closed[:, idx] = 1.0
    p(closed, ("right",)), p(closed, ("right",))
    assert p.grasped["right"]
    np.testing.assert_array_equal(p(opening, ("right",)), opening)
    p.reset()
    assert not p.grasped["right"] and np.all(np.diff(p(a, ("right",))[:, idx], axis=0) >= 0)
    # Left hand closes along -z; a closed state holds the floor from the first call; off means off.
    left = runtime.types.hand_slice("left").start + 6 + 3 * np.arange(12) + 2
    b = np.zeros((16, 102), np.float32)
    st = np.zeros(102, np.float32)
    st[left] = -0.4
    np.testing.assert_allclose(GraspPrior()(b, ("left",), st)[:, left], -0.4)
    np.testing.assert_array_equal(GraspPrior(enabled=False)(a, ("right",)), a)


def test_inspire_commands_within_limits(pol):
    from wh0_jax import retarget
    from wh0_jax.data import geometry

    rng = np.random.default_rng(1)
    a = np.zeros((16, 102), np.float32)
    a[:, 57:102] = rng.uniform(-0.3, 1.2, (16, 45))
    pose = runtime.mano_pose(a, "right")
    r = geometry.matrix_from_axis_angle(pose[:, 3:].reshape(16, 15, 3))
    np.testing.assert_allclose(geometry.euler_from_matrix(r).reshape(16, 45), a[:, 57:102], atol=1e-5)
    q = pol.inspire(a, "right")
    lo, hi = retarget.limits("dexurdf")
    assert q.shape == (16, 6) and np.all(q >= lo) and np.all(q <= hi) and np.all(np.isfinite(q))
    with pytest.raises(InputError, match="per hand"):
        pol.inspire(a, "both")


def test_compute_dtype_params_give_the_same_actions(tmp_path):
    """bf16-compute model: kernels stored in bf16 (half the bytes; the export's default) sample exactly what fp32
    params sample."""
    cfg = configs.override(configs.get("tiny"), {"policy.backbone.dtype": "bfloat16", "policy.dit.dtype": "bfloat16"})
    params = policy.init(cfg.policy, jax.random.key(0))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    a = ex.export_policy(cfg, params, str(tmp_path / "f32.wh0"), tokenizer_dir=tok, platforms=("cpu",),
                         params_dtype="stored")
    b = ex.export_policy(cfg, params, str(tmp_path / "bf16.wh0"), tokenizer_dir=tok, platforms=("cpu",))
    assert os.path.getsize(tmp_path / "bf16.wh0") < 0.7 * os.path.getsize(tmp_path / "f32.wh0")
    assert a["platforms"] == ["cpu"] and (a["params_dtype"], b["params_dtype"]) == ("stored", "compute")  # the default
    assert ex.PARAMS_DTYPE == "compute"
    pa, pb = load(str(tmp_path / "f32.wh0")), load(str(tmp_path / "bf16.wh0"))
    obs = pa.preprocess(*_inputs(2))
    key = np.array([3, 4], np.uint32)
    np.testing.assert_array_equal(pa.sample_normalized(obs, key), pb.sample_normalized(obs, key))


@pytest.mark.parametrize("pack", [False, True])
def test_unstacked_export_gives_the_same_actions(tmp_path, pack):
    """An export with each layer's weights as their own arrays (unstack), packed projections or not, passes the
    leaves of `policy.unstack_layers` (and `pack_projections`), says so in its manifest, and samples the same
    actions as the stacked export (float32, to rounding)."""
    cfg = configs.get("tiny")
    params = policy.init(cfg.policy, jax.random.key(0))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    a = ex.export_policy(cfg, params, str(tmp_path / "s.wh0"), tokenizer_dir=tok, platforms=("cpu",),
                         unstack=False, pack=False)
    kw = {} if pack else {"pack": False}  # unstacked and packed: the default
    b = ex.export_policy(cfg, params, str(tmp_path / "u.wh0"), tokenizer_dir=tok, platforms=("cpu",), **kw)
    assert (a["layers"], b["layers"]) == ("stacked", "unstacked")
    assert (a["projections"], b["projections"]) == ("separate", "packed" if pack else "separate")
    assert a["param_count"] == b["param_count"]
    pa, pb = load(str(tmp_path / "s.wh0")), load(str(tmp_path / "u.wh0"))
    assert len(pa._params) == len(jax.tree.leaves(params))
    flat = policy.unstack_layers(params)
    want_leaves = len(jax.tree.leaves(policy.pack_projections(flat) if pack else flat))
    assert len(pb._params) == want_leaves > len(pa._params)
    obs = pa.preprocess(*_inputs(2))
    key = np.array([3, 4], np.uint32)
    want = pa.sample_normalized(obs, key)
    np.testing.assert_allclose(pb.sample_normalized(obs, key), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())


def _live_head(params: dict) -> dict:
    """params with the head moved off adaLN-Zero's start (where eps = 0), so its actions depend on every block."""
    return {**params, "head": jax.tree.map(lambda x: x + 0.02 * jnp.cos(jnp.arange(x.size).reshape(x.shape)),
                                           params["head"])}


def test_reduce_attention_export_gives_the_same_actions(tmp_path, monkeypatch):
    """The export's default DiT attention, fused reductions (`export.DIT_ATTN` = "reduce"), samples the actions of
    an export with training's einsum attention from the same params (float32, to rounding); the manifest names
    each; dit_attn=None takes the config's."""
    cfg = configs.get("tiny")
    params = _live_head(policy.init(cfg.policy, jax.random.key(0)))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    me = ex.export_policy(cfg, params, str(tmp_path / "e.wh0"), tokenizer_dir=tok, platforms=("cpu",),
                          dit_attn="einsum")
    mr = ex.export_policy(cfg, params, str(tmp_path / "r.wh0"), tokenizer_dir=tok, platforms=("cpu",))
    assert (me["dit_attention"], mr["dit_attention"], ex.DIT_ATTN) == ("einsum", "reduce", "reduce")
    assert cfg.policy.dit.attn_impl == "einsum"  # training's; the stored config stays the run's
    stored = json.loads(art.Reader(str(tmp_path / "r.wh0")).read(art.CONFIG).decode())
    assert stored["policy"]["dit"]["attn_impl"] == "einsum"
    pe, pr = load(str(tmp_path / "e.wh0")), load(str(tmp_path / "r.wh0"))
    obs = pe.preprocess(*_inputs(2))
    key = np.array([5, 6], np.uint32)
    want = np.asarray(pe.sample_normalized(obs, key))
    assert np.abs(want).max() > 0
    np.testing.assert_allclose(np.asarray(pr.sample_normalized(obs, key)), want, rtol=1e-5,
                               atol=1e-5 * np.abs(want).max())
    red = configs.override(cfg, {"policy.dit.attn_impl": "reduce"})
    assert ex.inference_config(red, dit_attn=None).policy.dit.attn_impl == "reduce"
    assert ex.inference_config(red, dit_attn="einsum").policy.dit.attn_impl == "einsum"
    assert ex.inference_config(cfg, dit_attn=None).policy.dit.attn_impl == "einsum"
    # the DiT's LayerNorms: the export's choice (two-pass) whatever the run trained with, a two-pass run's kept,
    # either formula on request
    assert ex.DIT_NORM_TWO_PASS and not cfg.policy.dit.norm_two_pass
    assert ex.inference_config(cfg).policy.dit.norm_two_pass
    two = configs.override(cfg, {"policy.dit.norm_two_pass": "true"})
    assert ex.inference_config(two).policy.dit.norm_two_pass
    for want in (True, False):
        assert ex.inference_config(cfg, dit_norm_two_pass=want).policy.dit.norm_two_pass == want
        assert ex.inference_config(two, dit_norm_two_pass=want).policy.dit.norm_two_pass == want
    monkeypatch.setattr(ex, "DIT_NORM_TWO_PASS", False)
    assert not ex.inference_config(cfg).policy.dit.norm_two_pass and ex.inference_config(two).policy.dit.norm_two_pass


def test_fused_block_export(tmp_path, monkeypatch):
    """dit_attn="block": each DiT block as four Triton kernels in the CUDA branch; the kernels themselves, run in
    Pallas' interpreter inside a CPU export (symbolic batch, rows padded to attn_max_rows), sample the reduce
    export's actions (float32, to rounding)."""
    from wh0_jax.kernels import dit_block

    cfg = configs.override(configs.get("tiny"), {"policy.dit.attn_max_rows": 4})
    params = _live_head(policy.init(cfg.policy, jax.random.key(0)))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    mb = ex.export_policy(cfg, params, str(tmp_path / "b.wh0"), tokenizer_dir=tok, dit_attn="block")
    assert (mb["dit_attention"], mb["max_batch"], mb["kernels"], mb["platforms"]) == ("block", 2, ["triton"],
                                                                                     ["cpu", "cuda"])
    module = jax.export.deserialize(art.Reader(str(tmp_path / "b.wh0")).read(art.FUNCTION)).mlir_module()
    assert module.count("__gpu$xla.gpu.triton") == 4 * cfg.policy.dit.depth  # one step's, a function called per step
    monkeypatch.setattr(dit_block, "INTERPRET", True)
    mi = ex.export_policy(cfg, params, str(tmp_path / "i.wh0"), tokenizer_dir=tok, platforms=("cpu",),
                          dit_attn="block")
    mr = ex.export_policy(cfg, params, str(tmp_path / "r.wh0"), tokenizer_dir=tok, platforms=("cpu",))
    fn = lambda name: art.Reader(str(tmp_path / name)).read(art.FUNCTION)  # noqa: E731
    assert fn("i.wh0") != fn("r.wh0")  # the interpreted kernels, not XLA's path
    pi, pr = load(str(tmp_path / "i.wh0")), load(str(tmp_path / "r.wh0"))
    obs = pr.preprocess(*_inputs(2))
    key = np.array([5, 6], np.uint32)
    want = np.asarray(pr.sample_normalized(obs, key))
    assert np.abs(want).max() > 0 and mi["max_batch"] == 2
    np.testing.assert_allclose(np.asarray(pi.sample_normalized(obs, key)), want, rtol=1e-5,
                               atol=1e-5 * np.abs(want).max())


def test_fused_attention_export(tmp_path, monkeypatch):
    """dit_attn="pallas": one export for cpu and cuda with the DiT's Triton kernel in its CUDA branch; on the CPU it
    samples the reduce export's actions; its batch is bounded (manifest max_batch) and the runtime takes a larger
    one in chunks; on CUDA only the jax that wrote it loads it."""
    cfg = configs.override(configs.get("tiny"), {"policy.dit.attn_max_rows": 4})
    params = _live_head(policy.init(cfg.policy, jax.random.key(0)))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    mp = ex.export_policy(cfg, params, str(tmp_path / "p.wh0"), tokenizer_dir=tok, dit_attn="pallas")
    mr = ex.export_policy(cfg, params, str(tmp_path / "r.wh0"), tokenizer_dir=tok, platforms=("cpu",))
    assert (mp["dit_attention"], mp["max_batch"], mp["kernels"]) == ("pallas", 2, ["triton"])
    assert (mr["max_batch"], mr["kernels"]) == (None, [])
    assert mp["platforms"] == ["cpu", "cuda"]
    fn = art.Reader(str(tmp_path / "p.wh0")).read(art.FUNCTION)
    assert b"xla.gpu.triton" in fn and b"xla.gpu.triton" not in art.Reader(str(tmp_path / "r.wh0")).read(art.FUNCTION)
    pp, pr = load(str(tmp_path / "p.wh0")), load(str(tmp_path / "r.wh0"))
    obs = pr.preprocess(*_inputs(3))
    key = np.array([5, 6], np.uint32)
    want = np.asarray(pr.sample_normalized({k: v[:2] for k, v in obs.items()}, key))
    assert np.abs(want).max() > 0
    got = pp.sample_normalized(obs, key)  # 3 > max_batch 2: two calls
    assert got.shape == (3, 16, cfg.policy.action_dim) and len(pp.last_info["nonfinite"]) == 3
    np.testing.assert_allclose(got[:2], want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    np.testing.assert_allclose(got[2:], pp.sample_normalized({k: v[2:] for k, v in obs.items()}, np.array(
        np.random.SeedSequence([5, 6, 1]).generate_state(2, np.uint32))), rtol=1e-6)
    assert pp.batch(*_inputs(3)).shape == (3, 16, types.ACTIVE_ACTION_DIM)
    monkeypatch.setattr(runtime, "platform_name", lambda: "cuda")
    runtime._check_platform("p.wh0", mp)  # the jax that wrote it
    with pytest.raises(ArtifactError, match="Triton"):
        runtime._check_platform("p.wh0", {**mp, "versions": {**mp["versions"], "jax": "0.0.1"}})
    runtime._check_platform("r.wh0", {**mr, "platforms": ["cuda"], "versions": {"jax": "0.0.1"}})


def test_export_cli(run, tmp_path, capsys):
    from wh0_jax import cli

    out, tok = run
    path = str(tmp_path / "cli.wh0")
    assert cli.main(["export", "--run", out, "--out", path, "--tokenizer", tok, "--platforms", "cpu",
                     "--no-prior"]) == 0
    assert "unstacked layers, packed projections" in capsys.readouterr().out  # the default layout
    assert load(path).prior.enabled is False and load(path).manifest["projections"] == "packed"
    assert load(path).manifest["params_dtype"] == ex.PARAMS_DTYPE == "compute"   # the export's default
    assert cli.main(["export", "--run", out, "--out", path, "--tokenizer", tok, "--platforms", "cpu",
                     "--layers", "stacked", "--projections", "separate"]) == 0
    assert "stacked layers, separate projections" in capsys.readouterr().out
    assert load(path).manifest["layers"] == "stacked"
    # a CUDA export writes the fused function beside the portable one unless told not to
    assert cli.main(["export", "--run", out, "--out", path, "--tokenizer", tok]) == 0
    assert "fused pallas beside it for ['cuda'], fixed batches [1]" in capsys.readouterr().out
    assert load(path).manifest["fused"]["dit_attention"] == "pallas"
    assert [x["batch"] for x in load(path).manifest["fused"]["static"]] == [1]   # export.FUSED_BATCHES
    assert cli.main(["export", "--run", out, "--out", path, "--tokenizer", tok, "--fused-batches", "none"]) == 0
    assert "fixed batches" not in capsys.readouterr().out and "static" not in load(path).manifest["fused"]
    assert cli.main(["export", "--run", out, "--out", path, "--tokenizer", tok, "--fused-attention", "none"]) == 0
    assert "fused" not in capsys.readouterr().out and "fused" not in load(path).manifest
    assert cli.main(["export", "--run", str(tmp_path / "nope"), "--out", path]) == 2
    assert cli.main(["export", "--run", out, "--out", path]) == 1        # no tokenizer at hand
    assert "pass --tokenizer" in capsys.readouterr().err


def test_vitra_framing_export_and_loader_give_the_same_input(run, trained, tmp_path):
    """An export of a run on VITRA's framing and the loader over VITRA-framed shards give one frame (4:3 and 16:9)
    the same model input: the whole frame squashed (the loader's is that image after the shards' JPEG), VITRA's
    whole-frame FoV, the same tokens and normalised state; the device resize within a grey level."""
    import cv2

    from wh0_jax.data import make_loader

    out, tok = run
    _, params = trained
    stats_path = os.path.join(out, "stats.json")
    vcfg = configs.override(CFG, {"data.framing": "vitra"})
    path = str(tmp_path / "vitra.wh0")
    assert ex.export_policy(vcfg, params, path, stats=dstats.read_stats(stats_path), tokenizer_dir=tok,
                            platforms=("cpu",))["framing"] == "vitra"
    pol_v = load(path)
    rng = np.random.default_rng(8)
    root, frames = tmp_path / "eps", {}
    for name, (h, w) in {"wide43": (48, 64), "wide169": (36, 64)}.items():
        os.makedirs(root / name / "frames")
        k = np.array([[50.0, 0, w / 2], [0, 51.0, h / 2], [0, 0, 1]])
        yy, xx = np.mgrid[:h, :w]
        for t in range(3):
            img = np.stack([xx * 255 / w, yy * 255 / h, 128 + 60 * np.sin(xx / 5 + yy / 7 + t)], -1).astype(np.uint8)
            cv2.imwrite(str(root / name / "frames" / f"{t:06d}.jpg"), img)
            frames[(name, t)] = (cv2.imread(str(root / name / "frames" / f"{t:06d}.jpg")), k)
        np.savez(root / name / "annotations.npz", right_transl=rng.normal(0, 0.1, (3, 3)) + [0, 0, 0.5],
                 right_rot=rng.normal(0, 0.3, (3, 3)), right_pose=rng.normal(0, 0.3, (3, 45)))
        with open(root / name / "meta.json", "w") as f:
            json.dump({"instruction": "pick up the red cup", "intrinsics": k.tolist()}, f)
    ds = str(tmp_path / "ds")
    convert.convert([str(root)], ds, source="wmh", image_size=S, framing="vitra", tokenizer=tok)
    phys = {(s["header"]["episode_id"], s["header"]["t"]): s for _, s in convert.iter_samples(ds)}
    lcfg = configs.override(vcfg, {"data.data_dir": ds, "data.mixture": [["wmh", 1.0]], "data.batch_size": 6,
                                   "data.stats": stats_path, "data.tokenizer": tok})
    batch = next(make_loader(lcfg))       # one epoch: each of the six frames once
    st32 = {n: np.asarray(v, np.float32) for n, v in dstats.read_stats(stats_path).items()}
    for i in range(6):       # the frame of row i: the one whose normalised state the row holds
        key = min(phys, key=lambda kk: np.abs(episode.normalize(phys[kk], st32)["state"] - batch["state"][i]).sum())
        bgr, k = frames[key]
        obs = pol_v.preprocess([bgr[..., ::-1].copy()], ["pick up the red cup"], None,
                               phys[key]["state"][types.RIGHT][None], "right", intrinsics=k[None],
                               resize_on_device=False)
        squashed = convert.preprocess_frame(bgr, k, S, "vitra")
        np.testing.assert_array_equal(obs["image"][0], squashed[..., ::-1])
        stored = cv2.imdecode(np.frombuffer(convert._jpeg(squashed), np.uint8), cv2.IMREAD_COLOR)
        np.testing.assert_array_equal(batch["image"][i], stored[..., ::-1])      # the same image, stored as JPEG
        np.testing.assert_array_equal(obs["fov"][0], batch["fov"][i])
        np.testing.assert_allclose(obs["fov"][0], [2 * np.arctan(k[0, 2] / 50.0), 2 * np.arctan(k[1, 2] / 51.0)],
                                   rtol=1e-6)
        for name in ("tokens", "token_mask", "state", "state_mask"):
            np.testing.assert_array_equal(obs[name][0], batch[name][i], err_msg=name)
        dev = pol_v.preprocess([bgr[..., ::-1].copy()], ["pick up the red cup"], None, None, "right",
                               intrinsics=k[None], resize_on_device=True)
        assert np.abs(np.asarray(dev["image"][0]).astype(int) - obs["image"][0].astype(int)).max() <= 1
        # A whole-image FoV given instead of intrinsics is the model's FoV as it is (no crop).
        via_fov = pol_v.preprocess([bgr[..., ::-1].copy()], ["pick up the red cup"], obs["fov"].astype(np.float64),
                                   None, "right", resize_on_device=False)
        np.testing.assert_array_equal(via_fov["fov"][0], obs["fov"][0])


def test_fused_function_beside_the_portable_one(tmp_path, monkeypatch):
    """A CUDA export holds, beside its portable function, the same function with the DiT's fused attention
    (`export.FUSED_ATTN`) for CUDA alone; the runtime runs it only where it can (CUDA and the exporting jax) and
    for calls of at most its max_batch observations, the portable function otherwise."""
    cfg = configs.override(configs.get("tiny"), {"policy.dit.attn_max_rows": 4})
    params = _live_head(policy.init(cfg.policy, jax.random.key(0)))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    m = ex.export_policy(cfg, params, str(tmp_path / "f.wh0"), tokenizer_dir=tok)
    assert (m["dit_attention"], m["kernels"], m["max_batch"]) == ("reduce", [], None)
    static = [{"batch": n, "member": ex.fused_static_member(n), "decoder_attention": "einsum",
               "vision_attention": "pallas"} for n in ex.FUSED_BATCHES]  # the fixed-batch ones of the default
    assert m["fused"] == {"member": art.FUNCTION_FUSED, "dit_attention": "pallas", "platforms": ["cuda"],
                          "max_batch": 2, "kernels": ["triton"], **({"static": static} if static else {})}
    assert ex.FUSED_BATCHES == (1,) and all(x["member"] in m["files"] for x in static)
    r = art.Reader(str(tmp_path / "f.wh0"))
    main, fused = r.read(art.FUNCTION), r.read(art.FUNCTION_FUSED)
    assert b"xla.gpu.triton" in fused and b"xla.gpu.triton" not in main
    assert art.FUNCTION_FUSED in m["files"]  # hashed, so `verify` covers it
    from jax import export as jexport

    fe, me = jexport.deserialize(bytearray(fused)), jexport.deserialize(bytearray(main))
    n = len(jax.tree.leaves(ex.inference_params(params, cfg, True, True)))
    assert fe.in_avals[:n] == me.in_avals[:n] and fe.platforms == ("cuda",)
    # no fused function without CUDA, when asked for none, or when the main function is fused already
    for kw in ({"platforms": ("cpu",)}, {"fused_attn": None}, {"dit_attn": "pallas"}):
        mk = ex.export_policy(cfg, params, str(tmp_path / "n.wh0"), tokenizer_dir=tok, **kw)
        assert "fused" not in mk and art.FUNCTION_FUSED not in mk["files"], kw
    with pytest.raises(ex.ExportError, match="fused_attn"):
        ex.export_policy(cfg, params, str(tmp_path / "x.wh0"), tokenizer_dir=tok, fused_attn="einsum")
    # who runs it
    assert runtime.fused_choice(m) == (False, runtime.fused_choice(m)[1]) and "cpu" in runtime.fused_choice(m)[1]
    assert runtime.fused_choice(m, "cuda") == (True, "")
    old = {**m, "versions": {**m["versions"], "jax": "0.0.1"}}
    ok, why = runtime.fused_choice(old, "cuda")
    assert not ok and "0.0.1" in why and jax.__version__ in why
    assert runtime.fused_choice(mk, "cuda")[0] is False
    pol = load(str(tmp_path / "f.wh0"))  # on this CPU: the portable function
    assert pol.function == "portable"
    pol.sample_normalized(pol.preprocess(*_inputs(1)), np.array([1, 2], np.uint32))
    assert pol.last_info["function"] == "portable"
    with pytest.raises(ArtifactError, match="fused=True.*cpu"):
        load(str(tmp_path / "f.wh0"), fused=True)
    # The dispatch, with the fused function exported for this CPU (where Pallas falls back to XLA's reduce path):
    # batches up to max_batch take it, a larger one the portable function, each giving the portable actions.
    monkeypatch.setattr(ex, "FUSED_PLATFORMS", ("cpu",))
    # (no fixed-batch functions here: `test_fixed_batch_fused_functions` covers their dispatch)
    mc = ex.export_policy(cfg, params, str(tmp_path / "c.wh0"), tokenizer_dir=tok, platforms=("cpu", "cuda"),
                          fused_batches=())
    assert mc["fused"]["platforms"] == ["cpu"] and "static" not in mc["fused"]
    pf, pp = load(str(tmp_path / "c.wh0")), load(str(tmp_path / "c.wh0"), fused=False)
    assert (pf.function, pp.function, pf.fused_max_batch) == ("fused", "portable", 2)
    obs = pp.preprocess(*_inputs(3))
    key = np.array([5, 6], np.uint32)
    for b, want_fn in ((1, "fused"), (2, "fused"), (3, "portable")):
        o = {k: v[:b] for k, v in obs.items()}
        want = pp.sample_normalized(o, key)
        got = pf.sample_normalized(o, key)
        assert pf.last_info["function"] == want_fn and pp.last_info["function"] == "portable"
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # a fused function that fails on this machine is replaced by the portable one (loaded with fused=True: raised)
    pr = load(str(tmp_path / "c.wh0"), fused=True)

    def broken(*_):
        raise RuntimeError("no kernel image for this GPU")

    o = {k: v[:1] for k, v in obs.items()}
    pf._fn_fused = pr._fn_fused = broken
    np.testing.assert_allclose(pf.sample_normalized(o, key), pp.sample_normalized(o, key), rtol=1e-6)
    assert pf.function == "portable" and pf.last_info["function"] == "portable"
    with pytest.raises(RuntimeError, match="no kernel image"):
        pr.sample_normalized(o, key)


def test_fixed_batch_fused_functions(tmp_path, monkeypatch):
    """`fused_batches`: the fused function once more per batch size with the batch fixed, for CUDA alone, the
    backbone's attention on the flash kernels in it (the decoder's where the config has attn_impl "pallas"); the
    runtime runs one for calls of exactly its batch, before the symbolic fused function, with the portable actions,
    and drops it when it fails."""
    cfg = configs.override(configs.get("tiny"), {"policy.dit.attn_max_rows": 4, "data.prompt_len": 16,
                                                 "policy.backbone.attn_impl": "pallas"})  # 22 tokens: flash
    params = _live_head(policy.init(cfg.policy, jax.random.key(0)))
    tok = build_word_tokenizer(WORDS, str(tmp_path / "tok"))
    m = ex.export_policy(cfg, params, str(tmp_path / "s.wh0"), tokenizer_dir=tok, fused_batches=(1,))
    assert m["fused"]["static"] == [{"batch": 1, "member": ex.fused_static_member(1), "decoder_attention": "pallas",
                                     "vision_attention": "pallas"}]
    r = art.Reader(str(tmp_path / "s.wh0"))
    sym, fixed = r.read(art.FUNCTION_FUSED), r.read(ex.fused_static_member(1))
    assert ex.fused_static_member(1) in m["files"]
    from jax import export as jexport

    fe, se = jexport.deserialize(bytearray(fixed)), jexport.deserialize(bytearray(sym))
    # the decoder's flash kernels are Triton calls beside the DiT's: more of them in the fixed-batch function
    calls = [e.mlir_module().count("xla.gpu.triton") for e in (fe, se)]
    assert calls[0] > calls[1] > 0, calls
    n = len(jax.tree.leaves(ex.inference_params(params, cfg, True, True)))
    assert fe.in_avals[:n] == se.in_avals[:n] and fe.platforms == ("cuda",)
    assert fe.in_avals[n].shape[0] == 1 and not isinstance(se.in_avals[n].shape[0], int)
    # a run configured with the vision tower on the flash kernels still exports a portable (einsum) main function
    vis = configs.override(cfg, {"policy.backbone.vision_attn_impl": "pallas"})
    assert ex.fused_attentions(vis, "b", ("cpu", "cuda")) == {"decoder": "einsum", "vision": "einsum"}
    assert ex.fused_attentions(vis, 1, ("cuda",)) == {"decoder": "pallas", "vision": "pallas"}
    for bad in ((0,), ("2",), (True,)):
        with pytest.raises(ex.ExportError, match="fused_batches"):
            ex.export_policy(cfg, params, str(tmp_path / "x.wh0"), tokenizer_dir=tok, fused_batches=bad)
    # The dispatch, with every fused function exported for this CPU (the decoder then takes its einsum path).
    monkeypatch.setattr(ex, "FUSED_PLATFORMS", ("cpu",))
    mc = ex.export_policy(cfg, params, str(tmp_path / "c.wh0"), tokenizer_dir=tok, fused_batches=(3, 1))
    assert [(x["batch"], x["decoder_attention"], x["vision_attention"]) for x in mc["fused"]["static"]] == [
        (1, "einsum", "einsum"), (3, "einsum", "einsum")]
    pf, pp = load(str(tmp_path / "c.wh0")), load(str(tmp_path / "c.wh0"), fused=False)
    ps = load(str(tmp_path / "c.wh0"), fused_static=False)
    obs = pp.preprocess(*_inputs(4))
    key = np.array([5, 6], np.uint32)
    assert (pf.function_for(4), ps.function_for(3)) == ("portable", "portable")  # past both bounds; not loaded
    for b, runs in ((1, ((pf, "fused_static"), (ps, "fused"))), (2, ((pf, "fused"),)), (3, ((pf, "fused_static"),))):
        o = {k: v[:b] for k, v in obs.items()}
        want = pp.sample_normalized(o, key)
        for pol, name in runs:
            got = pol.sample_normalized(o, key)
            assert pol.last_info["function"] == name, (b, name)
            np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    # a fixed-batch function that fails is dropped: its batch goes to the symbolic fused function
    def broken(*_):
        raise RuntimeError("no kernel image for this GPU")

    pf._fn_static[1] = broken
    o = {k: v[:1] for k, v in obs.items()}
    want = pp.sample_normalized(o, key)
    np.testing.assert_allclose(pf.sample_normalized(o, key), want, rtol=1e-5, atol=1e-5 * np.abs(want).max())
    assert pf.last_info["function"] == "fused" and 1 not in pf._fn_static and 3 in pf._fn_static
