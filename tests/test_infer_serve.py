"""The policy server and client: same actions as a direct call, batches, errors, per-connection prior, and an
event loop that keeps serving while a call runs."""
from __future__ import annotations

import threading
import time

import jax
import numpy as np
import pytest

from wh0_jax import configs, policy
from wh0_jax.infer import PolicyClient, export as ex, load, wire
from wh0_jax.infer.serve import PolicyServer
from wh0_jax.tokenizer import build_word_tokenizer

CFG = configs.get("tiny")
S = CFG.policy.backbone.image_size


@pytest.fixture(scope="module")
def pol(tmp_path_factory):
    d = tmp_path_factory.mktemp("serve")
    tok = build_word_tokenizer("pick up the cup".split(), str(d / "tok"))
    path = str(d / "p.wh0")
    ex.export_policy(CFG, policy.init(CFG.policy, jax.random.key(0)), path, tokenizer_dir=tok, platforms=("cpu",))
    return load(path)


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
