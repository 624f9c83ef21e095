"""The trainer: resume equality, frozen vision, FSDP on 8 simulated devices, error paths."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from cpu_devices import env_with_cpu_devices
from wh0_jax import configs, policy
from wh0_jax.train import checkpoint as ckpt
from wh0_jax.train.loop import NonFiniteLoss, train
from wh0_jax.train.synthetic import SyntheticLoader

CFG = configs.override(configs.get("tiny"), {"train.steps": 6, "train.ckpt_every": 3, "train.log_every": 1})


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("straight"))
    summary = train(CFG, out, loader=SyntheticLoader(CFG), quiet=True)
    return out, summary


def _params(run_dir):
    return ckpt.load_params(run_dir)[1]


def test_kill_and_resume_gives_the_same_params(straight, tmp_path):
    out, summary = straight
    assert summary["step"] == 6 and np.isfinite(summary["loss"])
    part = str(tmp_path / "resumed")
    first = train(CFG, part, loader=SyntheticLoader(CFG), quiet=True, stop_after=4)
    assert first["step"] == 4 and "params" not in first
    second = train(CFG, part, loader=SyntheticLoader(CFG), quiet=True, resume=True)
    assert second["step"] == 6
    a, b = _params(out), _params(part)
    diffs = jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x, np.float64) - y))), a, b))
    assert max(diffs) <= 1e-6, max(diffs)
    # Training moved the parameters: the comparison is not between two untouched initialisations.
    init = policy.init(CFG.policy, jax.random.split(jax.random.PRNGKey(CFG.train.seed))[0])
    moved = np.abs(np.asarray(a["head"]["x_embed"]["fc1"]["kernel"]) -
                   np.asarray(init["head"]["x_embed"]["fc1"]["kernel"])).max() if "x_embed" in a["head"] else None
    total = sum(float(np.abs(np.asarray(x) - np.asarray(y)).sum())
                for x, y in zip(jax.tree.leaves(a["head"]), jax.tree.leaves(init["head"])))
    assert total > 0, moved
    # Metrics were logged once per step, the resumed run appending to the same file.
    steps = [json.loads(l)["step"] for l in open(os.path.join(part, "metrics.jsonl"))]
    assert sorted(set(steps)) == list(range(1, 7))


def test_frozen_vision_is_bit_identical(straight):
    out, _ = straight
    trained = _params(out)["backbone"]["img"]
    init = policy.init(CFG.policy, jax.random.split(jax.random.PRNGKey(CFG.train.seed))[0])["backbone"]["img"]
    for x, y in zip(jax.tree.leaves(trained), jax.tree.leaves(init)):
        assert np.array_equal(np.asarray(x), np.asarray(y, np.asarray(x).dtype))
    # ... while the language model did change.
    llm_a = jax.tree.leaves(_params(out)["backbone"]["llm"])
    llm_b = jax.tree.leaves(policy.init(CFG.policy, jax.random.split(jax.random.PRNGKey(0))[0])["backbone"]["llm"])
    assert any(not np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(llm_a, llm_b))


def test_resume_with_another_config_is_refused(straight, tmp_path):
    out, _ = straight
    other = configs.override(CFG, {"policy.dit.depth": 3})
    with pytest.raises(ckpt.RunError, match="policy.dit"):
        train(other, out, loader=SyntheticLoader(other), quiet=True, resume=True)
    with pytest.raises(ckpt.RunError, match="already holds checkpoints"):
        train(CFG, out, loader=SyntheticLoader(CFG), quiet=True)


def test_truncated_checkpoint_is_a_clear_error(straight, tmp_path):
    import shutil

    out, _ = straight
    copy = str(tmp_path / "copy")
    shutil.copytree(out, copy)
    latest = os.path.join(copy, "ckpt", "6", "state")
    for root, _, files in os.walk(latest):
        for f in files:
            p = os.path.join(root, f)
            if os.path.getsize(p) > 64:
                with open(p, "r+b") as fh:
                    fh.truncate(16)
    cfg = configs.override(CFG, {"train.steps": 8})
    cfg_saved = configs.load(os.path.join(copy, "config.json"))
    with pytest.raises(ckpt.RunError, match="cannot restore"):
        train(configs.override(cfg_saved, {"train.steps": 8}), copy, loader=SyntheticLoader(cfg), quiet=True,
              resume=True)


class _NanLoader(SyntheticLoader):
    def __next__(self):
        b = super().__next__()
        if self.index >= 3:
            b["actions"] = np.full_like(b["actions"], np.nan)
        return b


def test_nan_loss_stops_with_step_and_checkpoint(tmp_path):
    cfg = configs.override(CFG, {"train.ckpt_every": 2})
    with pytest.raises(NonFiniteLoss, match=r"step 3.*ckpt/2"):
        train(cfg, str(tmp_path), loader=_NanLoader(cfg), quiet=True)


FSDP_SCRIPT = textwrap.dedent("""
    import jax, numpy as np
    from wh0_jax import configs, policy, sharding
    from wh0_jax.train.step import create_state, jit_train_step
    assert len(jax.devices()) == 8
    cfg = configs.override(configs.get("tiny"), {"data.batch_size": 8})
    batch = jax.device_get(policy.example_batch(cfg.policy, 8, jax.random.PRNGKey(3), prompt_len=8))
    out = {}
    # one device against a 2 (data) x 4 (fsdp) mesh: both of the mesh's axes at once
    for name, devs in (("one", jax.devices()[:1]), ("2x4", jax.devices())):
        mesh = sharding.make_mesh(2 if name == "2x4" else 1, -1, devices=devs)
        state, shard = create_state(cfg, mesh, jax.random.PRNGKey(0))
        step = jit_train_step(cfg, mesh, shard, batch)
        state, m = step(state, sharding.global_batch(mesh, batch))
        state, m = step(state, sharding.global_batch(mesh, batch))
        n_sharded = sum(1 for s in jax.tree.leaves(shard) if any(a is not None for a in s.spec))
        out[name] = (float(m["loss"]), jax.device_get(state["params"]), n_sharded)
    assert abs(out["2x4"][0] - out["one"][0]) < 1e-5, (out["2x4"][0], out["one"][0])
    d = max(float(np.max(np.abs(a - b))) for a, b in zip(jax.tree.leaves(out["2x4"][1]), jax.tree.leaves(out["one"][1])))
    assert d < 1e-5, d
    assert out["one"][2] == 0 and out["2x4"][2] > 0, (out["one"][2], out["2x4"][2])
    print("OK", out["one"][0], out["2x4"][2])
""")


def test_fsdp_on_8_devices_matches_one_device():
    env = env_with_cpu_devices(8)
    r = subprocess.run([sys.executable, "-c", FSDP_SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]


def test_loss_falls_on_demo_data(tmp_path):
    """The real loader on (a small) demo dataset: a tiny policy's loss falls clearly within its run."""
    from wh0_jax.data import build_demo

    data = build_demo(str(tmp_path / "demo"), image_size=28,
                      counts={"train": {"wmh": 16, "teleop": 8}, "eval": {"wmh": 4}})
    cfg = configs.override(configs.get("tiny"), {
        "data.data_dir": data, "data.batch_size": 16, "data.prompt_len": 12, "train.steps": 60,
        "train.log_every": 10, "train.ckpt_every": 60, "optim.lr": 2e-3, "optim.warmup_steps": 5,
        "policy.repeats": 4})
    out = str(tmp_path / "run")
    train(cfg, out, quiet=True)
    losses = [json.loads(l)["loss"] for l in open(os.path.join(out, "metrics.jsonl"))]
    assert losses[-1] < 0.6 * losses[0], losses
    assert os.path.exists(os.path.join(out, "stats.json"))
    from wh0_jax.train.plot import plot_run

    png = plot_run(out)
    import cv2

    img = cv2.imread(png)
    assert img is not None and img.shape == (500, 900, 3) and (img < 250).any(axis=2).mean() > 0.01


def test_casting_weights_once_gives_the_per_layer_cast_step():
    """cast_weights_once (one bf16 cast of the weights per step) is the same step as each layer casting its own."""
    from wh0_jax.train import step as st

    cfg = configs.override(CFG, {"policy.backbone.dtype": "bfloat16", "policy.dit.dtype": "bfloat16"})
    state = st.init_state(cfg, jax.random.PRNGKey(0))
    batch = policy.example_batch(cfg.policy, 4, jax.random.PRNGKey(1), prompt_len=cfg.data.prompt_len)
    outs = {}
    for once in (True, False):
        c = configs.override(cfg, {"optim.cast_weights_once": once})
        new, m = jax.jit(st.make_train_step(c))(jax.tree.map(lambda x: x, state), batch)
        outs[once] = (new["params"], m)
    (p1, m1), (p0, m0) = outs[True], outs[False]
    np.testing.assert_allclose(float(m1["loss"]), float(m0["loss"]), rtol=1e-5)
    np.testing.assert_allclose(float(m1["grad_norm"]), float(m0["grad_norm"]), rtol=1e-3)
    assert float(m1["grad_norm"]) > 0
    for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p0)):
        assert a.dtype == b.dtype == np.float32
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)


def test_bf16_first_moment_halves_it_and_keeps_the_step():
    """optim.mu_dtype=bfloat16: AdamW's first moment is held in bf16 (the second in float32), and two steps
    give the params of the float32-moment optimiser to bf16 rounding of the moment (Adam's step is ~lr a leaf)."""
    from wh0_jax.train import step as st

    batch = policy.example_batch(CFG.policy, 4, jax.random.PRNGKey(1), prompt_len=CFG.data.prompt_len)
    runs = {}
    for mu in (None, "bfloat16"):
        cfg = configs.override(CFG, {"optim.mu_dtype": mu, "optim.lr": 1e-3})
        state = st.init_state(cfg, jax.random.PRNGKey(0))
        step = jax.jit(st.make_train_step(cfg))
        for _ in range(2):
            state, m = step(state, batch)
        runs[mu] = state
    adam = lambda s: s["opt_state"][1][0]  # noqa: E731  (clip, adamw(scale_by_adam, ...))
    mu16, nu16 = adam(runs["bfloat16"]).mu, adam(runs["bfloat16"]).nu
    assert {x.dtype for x in jax.tree.leaves(mu16)} == {np.dtype("bfloat16")}
    assert {x.dtype for x in jax.tree.leaves(nu16)} == {np.dtype("float32")}
    assert {x.dtype for x in jax.tree.leaves(adam(runs[None]).mu)} == {np.dtype("float32")}
    moved = 0.0
    for a, b, p0 in zip(jax.tree.leaves(runs["bfloat16"]["params"]), jax.tree.leaves(runs[None]["params"]),
                        jax.tree.leaves(st.init_state(CFG, jax.random.PRNGKey(0))["params"])):
        assert a.dtype == b.dtype == np.float32
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)  # 2 steps of <= 1e-3, 2^-8 apart
        moved = max(moved, float(np.abs(np.asarray(b) - np.asarray(p0)).max()))
    assert moved > 1e-4  # the steps did move the params


def test_tensorboard_events_hold_the_logged_scalars(straight):
    """With the `tensorboard` extra (tensorboardX) the run writes tb/ events: the loss of every logged step."""
    pytest.importorskip("tensorboardX")
    import glob
    import struct

    from tensorboardX.proto import event_pb2

    out, _ = straight
    (path,) = glob.glob(os.path.join(out, "tb", "events.out.tfevents.*"))
    losses = {}
    with open(path, "rb") as f:
        while header := f.read(12):  # TFRecord: uint64 length, uint32 crc, data, uint32 crc
            (n,) = struct.unpack("<Q", header[:8])
            event = event_pb2.Event.FromString(f.read(n))
            f.read(4)
            for v in event.summary.value:
                if v.tag == "loss":
                    losses[event.step] = v.simple_value
    logged = {json.loads(l)["step"]: json.loads(l)["loss"] for l in open(os.path.join(out, "metrics.jsonl"))}
    assert sorted(losses) == sorted(logged) == list(range(1, 7))
    assert all(abs(losses[s] - logged[s]) < 1e-6 for s in logged)


FULL_DISK_SCRIPT = textwrap.dedent("""
    import os, resource, signal, sys
    from wh0_jax import configs
    from wh0_jax.train import checkpoint as ckpt
    from wh0_jax.train.loop import train
    from wh0_jax.train.synthetic import SyntheticLoader
    run = sys.argv[1]
    cfg = configs.override(configs.get("tiny"), {"train.steps": 6, "train.ckpt_every": 3, "train.log_every": 1})
    train(cfg, run, loader=SyntheticLoader(cfg), quiet=True, stop_after=3)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, like a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    try:
        train(cfg, run, loader=SyntheticLoader(cfg), quiet=True, resume=True)
    except ckpt.RunError as e:
        print("RunError:", e, flush=True)
    os._exit(0)
""")


def test_a_checkpoint_that_cannot_be_written_names_step_and_path(straight, tmp_path):
    """A write failing in the background (the file size limit standing in for a full disk) is a RunError naming
    the step and its path; the previous checkpoint stays restorable and the run then ends as an uninterrupted
    one. (In a subprocess: Orbax's failed writes leave asyncio tasks whose late tracebacks would disturb pytest.)"""
    out, _ = straight
    run = str(tmp_path / "run")
    r = subprocess.run([sys.executable, "-c", FULL_DISK_SCRIPT, run], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "JAX_PLATFORMS": "cpu"})
    line = [l for l in r.stdout.splitlines() if l.startswith("RunError:")]
    assert r.returncode == 0 and line, r.stdout[-2000:] + r.stderr[-3000:]
    assert line[0].startswith(f"RunError: {run}/ckpt/6: the checkpoint of step 6 could not be written (")
    assert line[0].endswith(f"); the last committed checkpoint is {run}/ckpt/3"), line[0]
    assert ckpt.committed_steps(run) == [3]
    done = train(CFG, run, loader=SyntheticLoader(CFG), quiet=True, resume=True)
    assert done["step"] == 6 and ckpt.committed_steps(run) == [3, 6]
    a, b = _params(out), _params(run)
    assert max(jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(np.asarray(x) - y))), a, b))) <= 1e-6
