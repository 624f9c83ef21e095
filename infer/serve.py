"""A websocket policy server for the robot PC (openpi style: msgpack + numpy frames, one request -> one reply).

On connect the server sends its metadata (config, image size, prompt length, platforms, artifact hash). Then each
request is a dict (see PolicyClient) and each reply is {"actions": [16, 102] or [b, 16, 102], "server_timing":
{"infer_ms": the policy call, "total_ms": arrival to reply, queueing and Inspire included}, "prior": {...}
[, "inspire": [16, 6]]}, or {"error": message}. Every connection is one robot: it has its own grasp prior (and
Inspire warm start); "reset": True starts its next episode and "prior": bool switches its prior. Inference runs
in one worker thread (the device serves one call at a time), never on the event loop, so connections are accepted
and served while a call is running. Binds to 127.0.0.1 unless told otherwise.

Several robots on one server (`max_batch` > 1): single-frame requests from different connections that are waiting
together run as one batched call (the artifact's batch dimension is symbolic), padded to the next size of
`batch_sizes(max_batch)` so that only those few sizes ever compile (`wh0 serve` compiles them before serving).
`batch_window_ms` > 0 also waits that long after the first request for others to join. Requests that carry their
own "rng", or several frames, run alone; a batch that fails on one request's input is rerun one by one, so only
that request gets the error. The reply's "server_timing" says the batch's size and the request's row in it.
"""
from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time

import numpy as np

from websockets.exceptions import ConnectionClosed

from wh0_jax.infer import wire
from wh0_jax.infer.prior import GraspPrior
from wh0_jax.infer.runtime import InputError, check_image, hands_of, place_state

log = logging.getLogger(__name__)
_META_KEYS = ("config", "step", "origin", "image_size", "prompt_len", "chunk", "platforms", "hash", "sampler",
              "versions")


def batch_sizes(max_batch: int) -> tuple[int, ...]:
    """The batch sizes a server with `max_batch` runs (powers of two below it, and itself): 4 -> (1, 2, 4)."""
    if int(max_batch) < 1:
        raise ValueError(f"max_batch: expected >= 1, got {max_batch}")
    sizes = [1]
    while sizes[-1] * 2 < max_batch:
        sizes.append(sizes[-1] * 2)
    return tuple(sorted({*sizes, int(max_batch)}))


def _group_key(req: dict):
    """Single-frame requests with equal keys can share a batched call (a request with its own "rng" gets a key of
    its own); None: not a single frame, it runs on its own path."""
    image = req.get("image")
    if not isinstance(image, np.ndarray) or image.ndim != 3 or "instruction" not in req:
        return None
    if req.get("rng") is not None:
        return object()
    state = req.get("state")
    return (None if state is None else np.shape(state), "intrinsics" in req, "fov" in req)


class _Work:
    """One request waiting for the worker, with the future its connection awaits."""
    __slots__ = ("req", "session", "loop", "future", "key")

    def __init__(self, req, session, loop, future):
        self.req, self.session, self.loop, self.future = req, session, loop, future
        self.key = _group_key(req)

    def done(self, reply=None, error: BaseException | None = None) -> None:
        def set_():
            if self.future.done():  # the connection went away meanwhile
                return
            if error is not None:
                self.future.set_exception(error)
            else:
                self.future.set_result(reply)
        self.loop.call_soon_threadsafe(set_)


class _Session:
    """Per-connection state: the grasp prior and the Inspire warm start."""

    def __init__(self, prior_cfg: dict, prior_enabled: bool | None):
        cfg = dict(prior_cfg)
        if prior_enabled is not None:
            cfg["enabled"] = prior_enabled
        self.prior = GraspPrior(**cfg)
        self.q_prev: dict = {}

    def prior_info(self) -> dict:
        return {"enabled": self.prior.enabled, "grasped": self.prior.grasped}


class PolicyServer:
    """Serves `policy` (a runtime.Policy) on ws://host:port. `serve_forever()` blocks; `start()` runs in a thread."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000, prior: bool | None = None,
                 max_batch: int = 1, batch_window_ms: float = 0.0):
        self.policy = policy
        self.host, self.port = host, int(port)
        self.prior_enabled = prior
        self.sizes = batch_sizes(max_batch)
        self.max_batch = int(max_batch)
        self.batch_window_s = float(batch_window_ms) / 1000.0
        if self.batch_window_s < 0:
            raise ValueError(f"batch_window_ms: expected >= 0, got {batch_window_ms}")
        self._pending: collections.deque[_Work] = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._worker = threading.Thread(target=self._work_loop, daemon=True, name="wh0-infer")
        self._worker.start()
        self._loop = None
        self._stop = None
        self._thread = None
        self._ready = threading.Event()
        self.metadata = {k: policy.manifest.get(k) for k in _META_KEYS}
        self.calls = 0

    # -- requests (worker thread) ----------------------------------------------------------------------------
    def _prepare(self, req: dict, session: _Session) -> dict | None:
        """The request's session changes; a reply when there is nothing to infer, else None."""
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
        return None

    def _finish(self, req: dict, session: _Session, out: np.ndarray, timing: dict) -> dict:
        """One frame's actions -> its reply: the session's grasp prior, Inspire commands when asked."""
        hand = req.get("hand", "right")
        hands = hands_of(hand)
        state = req.get("state")
        full = None if state is None else place_state(np.asarray(state), hands)[0][: out.shape[-1]]
        out = session.prior(out, hands, full)
        reply = {"actions": out, "prior": session.prior_info()}
        if req.get("inspire"):
            reply["inspire"] = self.policy.inspire(out, hand if hand != "both" else "right",
                                                   req.get("inspire_variant", "dexurdf"), warm=session.q_prev)
        reply["server_timing"] = timing
        return reply

    def _infer(self, req: dict, session: _Session) -> dict:
        """A request that is not a single frame: several frames of one robot (no grasp prior), or a malformed one."""
        t0 = time.perf_counter()
        early = self._prepare(req, session)
        if early is not None:
            return early
        image = req["image"]
        if not (isinstance(image, np.ndarray) and image.ndim == 4):
            check_image(image)  # not a frame either: its error
        instr = req["instruction"]
        if isinstance(instr, str):
            instr = [instr] * len(image)
        out = self.policy.batch(list(image), list(instr), req.get("fov"), req.get("state"), req.get("hand", "right"),
                                intrinsics=req.get("intrinsics"), rng=req.get("rng"))
        return {"actions": out, "prior": session.prior_info(),
                "server_timing": {"infer_ms": 1000 * (time.perf_counter() - t0), "batch": 1, "row": 0}}

    def _infer_group(self, group: list[_Work]) -> None:
        """Single-frame requests (one `_group_key`, several connections or one) as one call, padded to a batch size."""
        live = []
        for w in group:
            try:
                early = self._prepare(w.req, w.session)
            except InputError as e:
                w.done(error=e)
                continue
            if early is not None:
                w.done(early)
            else:
                live.append(w)
        if live:
            self._call_rows(live)

    def _call_rows(self, live: list[_Work]) -> None:
        """The prepared single frames `live` as one policy call, each reply to its own connection."""
        t0 = time.perf_counter()
        n = len(live)
        size = next(b for b in self.sizes if b >= n)
        rows = live + [live[0]] * (size - n)  # padding rows repeat the first request; their outputs are dropped
        stack = lambda k: None if k not in rows[0].req else np.stack([np.asarray(w.req[k]) for w in rows])
        try:
            out = self.policy.batch([w.req["image"] for w in rows], [w.req["instruction"] for w in rows],
                                    stack("fov"), stack("state"), [w.req.get("hand", "right") for w in rows],
                                    intrinsics=stack("intrinsics"), rng=rows[0].req.get("rng") if n == 1 else None)
        except Exception as e:
            if n == 1:
                live[0].done(error=e)
            else:  # one request's bad input fails the batch: each alone, so only that one gets the error
                for w in live:
                    self._call_rows([w])
            return
        infer_ms = 1000 * (time.perf_counter() - t0)
        for i, w in enumerate(live):
            try:
                w.done(self._finish(w.req, w.session, out[i], {"infer_ms": infer_ms, "batch": n, "row": i}))
            except Exception as e:
                w.done(error=e)

    def _take(self) -> list[_Work] | None:
        """The next request and, when batching, the waiting ones that can share its call (None: stopping)."""
        with self._cond:
            while not self._pending and not self._closing:
                self._cond.wait()
            if self._closing:
                return None
            first = self._pending.popleft()
            if first.key is None or self.max_batch == 1:
                return [first]
            group = [first]
            deadline = time.monotonic() + self.batch_window_s
            while True:
                for w in list(self._pending):
                    if len(group) == self.max_batch:
                        break
                    if w.key == first.key:
                        self._pending.remove(w)
                        group.append(w)
                left = deadline - time.monotonic()
                if len(group) == self.max_batch or left <= 0 or self._closing:
                    return group
                self._cond.wait(left)

    def _work_loop(self) -> None:
        while (group := self._take()) is not None:
            if group[0].key is not None:
                self._infer_group(group)
                continue
            try:
                group[0].done(self._infer(group[0].req, group[0].session))
            except Exception as e:
                group[0].done(error=e)

    def _submit(self, req: dict, session: _Session):
        loop = asyncio.get_running_loop()
        w = _Work(req, session, loop, loop.create_future())
        with self._cond:
            self._pending.append(w)
            self._cond.notify()
        return w.future

    # -- the event loop ---------------------------------------------------------------------------------------
    async def _handler(self, ws):
        session = _Session(self.policy.manifest.get("prior", {}), self.prior_enabled)
        await ws.send(wire.pack(self.metadata))
        try:
            async for msg in ws:
                t0 = time.perf_counter()
                try:
                    req = wire.unpack(msg)
                    if not isinstance(req, dict):
                        raise InputError(f"request: expected a dict, got {type(req).__name__}")
                    reply = await self._submit(req, session)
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
            log.info("serving %s (%s function) on ws://%s:%d", self.policy.manifest.get("config"),
                     getattr(self.policy, "function", "portable"), self.host, self.port)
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
        with self._cond:
            self._closing = True
            self._cond.notify_all()
