"""The policy server and client: same actions as a direct call, batches, errors, per-connection prior, an
event loop that keeps serving while a call runs, and several robots' requests sharing one batched call."""
from __future__ import annotations

import threading
import time

import jax
import numpy as np
import pytest

from wh0_jax import configs, policy
from wh0_jax.infer import PolicyClient, export as ex, load, wire
from wh0_jax.infer.serve import PolicyServer, batch_sizes
from wh0_jax.tokenizer import build_word_tokenizer

CFG = configs.get("tiny")
S = CFG.policy.backbone.image_size


@pytest.fixture(scope="module")
def artifact(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve")
    tok = build_word_tokenizer("pick up the cup".split(), str(d / "tok"))
    path = str(d / "p.wh0")
    ex.export_policy(CFG, policy.init(CFG.policy, jax.random.key(0)), path, tokenizer_dir=tok, platforms=("cpu",))
    return path


@pytest.fixture(scope="module")
def pol(artifact):
    return load(artifact)


@pytest.fixture(scope="module")
def server(pol):
    s = PolicyServer(pol, port=0).start()
    yield s
    s.stop()


def _obs(seed=0):
    rng = np.random.default_rng(seed)
    return {"image": rng.integers(0, 256, (40, 50, 3), dtype=np.uint8), "instruction": "pick up the cup",
            "fov": np.array([1.1, 0.9]), "state": rng.normal(0, 0.3, 51).astype(np.float32), "rng": 5}


def test_wire_round_trips_numpy():
    x = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.uint32(7), "c": [1, "x"], "d": np.zeros(0, bool)}
    y = wire.unpack(wire.pack(x))
    assert y["a"].dtype == np.float32 and np.array_equal(y["a"], x["a"]) and y["b"] == 7 and y["c"] == [1, "x"]
    assert y["d"].shape == (0,)


def test_server_matches_direct_call(server, pol):
    assert server.host == "127.0.0.1"
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as c:
        assert c.metadata["image_size"] == S and c.metadata["hash"] == pol.manifest["hash"]
        r = c.infer(dict(_obs(), prior=False))
        o = _obs()
        pol.prior.enabled = False
        try:
            want = pol(o["image"], o["instruction"], o["fov"], o["state"], rng=5)
        finally:
            pol.prior.enabled = True
        assert r["actions"].shape == (16, 102)
        assert r["server_timing"]["infer_ms"] > 0 and r["prior"]["enabled"] is False
        np.testing.assert_allclose(r["actions"], want, rtol=1e-6, atol=1e-6)
        on = c.infer(dict(_obs(), prior=True))
        assert on["prior"]["enabled"] is True and np.all(np.isfinite(on["actions"]))
        # A batch of 3 in one request.
        rb = c.infer({"image": np.stack([_obs(i)["image"] for i in range(3)]), "instruction": ["pick up"] * 3,
                      "fov": np.full((3, 2), 1.0), "rng": 1})
        assert rb["actions"].shape == (3, 16, 102) and np.all(np.isfinite(rb["actions"]))


def test_bad_request_is_an_error_reply_and_the_connection_lives(server):
    with PolicyClient(f"ws://127.0.0.1:{server.port}") as c:
        with pytest.raises(RuntimeError, match="image: expected dtype uint8"):
            c.infer(dict(_obs(), image=np.zeros((8, 8, 3), np.float32)))
        with pytest.raises(RuntimeError, match="missing key 'instruction'"):
            c.infer({"image": _obs()["image"]})
        assert c.infer(_obs())["actions"].shape == (16, 102)
        c.reset()


class _SlowPolicy:
    """A stand-in whose call takes 1.5 s, to see whether the event loop stays free meanwhile."""
    manifest = {"config": "slow", "prior": {"enabled": False}}

    def batch(self, images, *a, **k):
        time.sleep(1.5)
        return np.zeros((len(images), 16, 102), np.float32)


def test_inference_does_not_block_the_event_loop():
    s = PolicyServer(_SlowPolicy(), port=0).start()
    try:
        url = f"ws://127.0.0.1:{s.port}"
        slow = threading.Thread(target=lambda: PolicyClient(url).infer(_obs()))
        slow.start()
        time.sleep(0.3)                           # the slow call is running in the worker now
        t0 = time.perf_counter()
        c = PolicyClient(url, timeout=5)          # handshake + metadata are served by the event loop
        assert c.metadata["config"] == "slow"
        assert time.perf_counter() - t0 < 0.8
        c.close()
        slow.join(10)
    finally:
        s.stop()


def _robot_obs(i):
    o = _obs(i)
    del o["rng"]  # requests with their own rng run alone
    return dict(o, hand=("right", "left", "right")[i % 3])


def _ask_together(url, obs_list):
    """Each obs from its own connection, all at once -> the replies (or the exceptions), in order."""
    out = [None] * len(obs_list)

    def one(i):
        try:
            with PolicyClient(url, timeout=60) as c:
                out[i] = c.infer(obs_list[i])
        except Exception as e:  # noqa: BLE001 - the test looks at it
            out[i] = e
    threads = [threading.Thread(target=one, args=(i,)) for i in range(len(obs_list))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    return out


def test_batch_sizes():
    assert batch_sizes(1) == (1,) and batch_sizes(4) == (1, 2, 4) and batch_sizes(6) == (1, 2, 4, 6)
    with pytest.raises(ValueError, match="max_batch"):
        batch_sizes(0)
    with pytest.raises(ValueError, match="batch_window_ms"):
        PolicyServer(_SlowPolicy(), port=0, max_batch=2, batch_window_ms=-1)


def test_robots_waiting_together_share_one_call(artifact):
    """Three connections' single frames in one batched call (a window long enough for all three): each robot gets
    its row of the same batched call made directly, left and right hands mixed."""
    s = PolicyServer(load(artifact, seed=3), port=0, prior=False, max_batch=3, batch_window_ms=20_000).start()
    try:
        replies = _ask_together(f"ws://127.0.0.1:{s.port}", [_robot_obs(i) for i in range(3)])
    finally:
        s.stop()
    assert all(isinstance(r, dict) for r in replies), replies
    assert [r["server_timing"]["batch"] for r in replies] == [3, 3, 3]
    rows = [r["server_timing"]["row"] for r in replies]
    assert sorted(rows) == [0, 1, 2]
    order = [_robot_obs(i) for i in np.argsort(rows)]
    want = load(artifact, seed=3).batch([o["image"] for o in order], [o["instruction"] for o in order],
                                        np.stack([o["fov"] for o in order]), np.stack([o["state"] for o in order]),
                                        [o["hand"] for o in order])
    for i, r in enumerate(replies):
        assert r["actions"].shape == (16, 102)
        np.testing.assert_allclose(r["actions"], want[rows[i]], rtol=1e-6, atol=1e-6)
    assert not np.allclose(replies[0]["actions"], replies[1]["actions"])


def test_a_bad_request_in_a_batch_fails_alone(artifact):
    s = PolicyServer(load(artifact), port=0, max_batch=3, batch_window_ms=20_000).start()
    try:
        obs = [_robot_obs(i) for i in range(3)]
        obs[1]["state"] = np.full(51, np.nan, np.float32)
        replies = _ask_together(f"ws://127.0.0.1:{s.port}", obs)
    finally:
        s.stop()
    assert isinstance(replies[1], RuntimeError) and "state" in str(replies[1]), replies[1]
    for r in (replies[0], replies[2]):
        assert isinstance(r, dict) and np.all(np.isfinite(r["actions"])) and r["server_timing"]["batch"] == 1


class _GatedPolicy:
    """A stand-in whose first call waits for the test, recording every call's batch size."""
    manifest = {"config": "gated", "prior": {"enabled": False}}

    def __init__(self):
        self.entered, self.gate = threading.Event(), threading.Event()
        self.sizes = []

    def batch(self, images, *a, **k):
        if not self.sizes:
            self.entered.set()
            self.gate.wait(60)
        self.sizes.append(len(images))
        return np.zeros((len(images), 16, 102), np.float32)


def test_requests_waiting_behind_a_call_run_as_one_padded_batch():
    """No window: what queued while the device was busy goes in one call, padded to a compiled size (3 -> 4); a
    request with its own rng runs alone."""
    p = _GatedPolicy()
    s = PolicyServer(p, port=0, max_batch=4).start()
    try:
        url = f"ws://127.0.0.1:{s.port}"
        out = []
        first = threading.Thread(target=lambda: _ask_together(url, [_robot_obs(0)]))
        obs = [_robot_obs(i) for i in range(3)] + [dict(_robot_obs(3), rng=7)]  # the last with its own rng
        waiting = threading.Thread(target=lambda: out.extend(_ask_together(url, obs)))
        first.start()
        assert p.entered.wait(30)  # the first request is in the device call, held by the gate
        waiting.start()
        t0 = time.monotonic()
        while len(s._pending) < 4 and time.monotonic() - t0 < 60:
            time.sleep(0.01)
        p.gate.set()
        first.join(60)
        waiting.join(60)
    finally:
        s.stop()
    assert p.sizes[0] == 1 and sorted(p.sizes[1:]) == [1, 4]  # the rng request ran alone
    assert [r["server_timing"]["batch"] for r in out] == [3, 3, 3, 1]
