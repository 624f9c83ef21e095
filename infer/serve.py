"""A websocket policy server for the robot PC (openpi style: msgpack + numpy frames, one request -> one reply).

On connect the server sends its metadata (config, image size, prompt length, platforms, artifact hash). Then each
request is a dict (see PolicyClient) and each reply is {"actions": [16, 102] or [b, 16, 102], "server_timing":
{"infer_ms": the policy call, "total_ms": arrival to reply, queueing and Inspire included}, "prior": {...}
[, "inspire": [16, 6]]}, or {"error": message}. Every connection is one robot: it has its own grasp prior (and
Inspire warm start); "reset": True starts its next episode and "prior": bool switches its prior. Inference runs
in one worker thread (the device serves one call at a time), never on the event loop, so connections are accepted
and served while a call is running. Binds to 127.0.0.1 unless told otherwise.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
import time

import numpy as np

from websockets.exceptions import ConnectionClosed

from wh0_jax.infer import wire
from wh0_jax.infer.prior import GraspPrior
from wh0_jax.infer.runtime import InputError

log = logging.getLogger(__name__)
_META_KEYS = ("config", "step", "origin", "image_size", "prompt_len", "chunk", "platforms", "hash", "sampler",
              "versions")


class _Session:
    """Per-connection state: the grasp prior and the Inspire warm start."""

    def __init__(self, prior_cfg: dict, prior_enabled: bool | None):
        cfg = dict(prior_cfg)
        if prior_enabled is not None:
            cfg["enabled"] = prior_enabled
        self.prior = GraspPrior(**cfg)
        self.q_prev: dict = {}


class PolicyServer:
    """Serves `policy` (a runtime.Policy) on ws://host:port. `serve_forever()` blocks; `start()` runs in a thread."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000, prior: bool | None = None):
        self.policy = policy
        self.host, self.port = host, int(port)
        self.prior_enabled = prior
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="wh0-infer")
        self._loop = None
        self._stop = None
        self._thread = None
        self._ready = threading.Event()
        self.metadata = {k: policy.manifest.get(k) for k in _META_KEYS}
        self.calls = 0

    # -- one request (worker thread) ------------------------------------------------------------------------
    def _infer(self, req: dict, session: _Session) -> dict:
        t0 = time.perf_counter()
        if "prior" in req:  # the robot switches its grasp prior on or off
            session.prior.enabled = bool(req["prior"])
        if req.get("reset"):
            session.prior.reset()
            session.q_prev = {}
            if "image" not in req:
                return {"reset": True}
        for k in ("image", "instruction"):
            if k not in req:
                raise InputError(f"request: missing key {k!r}; expected image, instruction, fov (or intrinsics)")
        image = req["image"]
        batched = isinstance(image, np.ndarray) and image.ndim == 4
        hand = req.get("hand", "right")
        if batched:
            instr = req["instruction"]
            if isinstance(instr, str):
                instr = [instr] * len(image)
            out = self.policy.batch(list(image), list(instr), req.get("fov"), req.get("state"), hand,
                                    intrinsics=req.get("intrinsics"), rng=req.get("rng"))
        else:
            as1 = lambda x: None if x is None else np.asarray(x)[None]
            state = as1(req.get("state"))
            out = self.policy.batch([image], [req["instruction"]], as1(req.get("fov")), state, hand,
                                    intrinsics=as1(req.get("intrinsics")), rng=req.get("rng"))[0]
            from wh0_jax.infer.runtime import hands_of, place_state

            hands = hands_of(hand)
            full = None if state is None else place_state(state[0], hands)[0][: out.shape[-1]]
            out = session.prior(out, hands, full)
        infer_ms = 1000 * (time.perf_counter() - t0)
        reply = {"actions": out, "prior": {"enabled": session.prior.enabled, "grasped": session.prior.grasped}}
        if req.get("inspire") and not batched:
            reply["inspire"] = self.policy.inspire(out, hand if hand != "both" else "right",
                                                   req.get("inspire_variant", "dexurdf"), warm=session.q_prev)
        reply["server_timing"] = {"infer_ms": infer_ms}
        return reply

    # -- the event loop ---------------------------------------------------------------------------------------
    async def _handler(self, ws):
        session = _Session(self.policy.manifest.get("prior", {}), self.prior_enabled)
        await ws.send(wire.pack(self.metadata))
        loop = asyncio.get_running_loop()
        try:
            async for msg in ws:
                t0 = time.perf_counter()
                try:
                    req = wire.unpack(msg)
                    if not isinstance(req, dict):
                        raise InputError(f"request: expected a dict, got {type(req).__name__}")
                    reply = await loop.run_in_executor(self._pool, self._infer, req, session)
                    self.calls += 1
                    if "server_timing" in reply:  # total: from the message's arrival, queueing included
                        reply["server_timing"]["total_ms"] = 1000 * (time.perf_counter() - t0)
                        log.info("call %d: %.1f ms", self.calls, reply["server_timing"]["infer_ms"])
                except (InputError, ValueError, TypeError, KeyError) as e:
                    reply = {"error": f"{type(e).__name__}: {e}"}
                except Exception as e:  # a failed call must not take the robot's connection down; it is logged
                    log.exception("policy call failed")
                    reply = {"error": f"{type(e).__name__}: {e}"}
                await ws.send(wire.pack(reply))
        except ConnectionClosed:  # the robot went away without a close frame; its session ends here
            log.info("connection dropped by the client")

    async def _main(self):
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        async with serve(self._handler, self.host, self.port, max_size=None, compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            log.info("serving %s on ws://%s:%d", self.policy.manifest.get("config"), self.host, self.port)
            await self._stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self._main())

    def start(self) -> "PolicyServer":
        """Serves in a background thread (port 0 picks a free port, then `self.port` holds it)."""
        self._thread = threading.Thread(target=self.serve_forever, daemon=True, name="wh0-serve")
        self._thread.start()
        if not self._ready.wait(30):
            raise RuntimeError(f"policy server did not start on {self.host}:{self.port}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
        self._pool.shutdown(wait=False)
