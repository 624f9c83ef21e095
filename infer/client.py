"""Client of `wh0 serve`: `PolicyClient(url).infer(obs) -> {"actions": [16, 102], "server_timing": {...}}`."""
from __future__ import annotations

from wh0_jax.infer import wire


class PolicyClient:
    """Blocking websocket client (openpi style: msgpack + numpy frames); the server's metadata is `metadata`.

    obs keys: "image" uint8 [h, w, 3] (or [b, h, w, 3] with "instruction" a list), "instruction", "fov" [2] or
    "intrinsics" [3, 3], "state" (optional), "hand", "rng" (optional), "reset" (optional, starts a new episode),
    "inspire" (optional, also return Inspire commands).
    """

    def __init__(self, url: str = "ws://127.0.0.1:8000", timeout: float = 60.0):
        from websockets.sync.client import connect

        # Entered like a context manager (websockets >= 17 wants that); `close` leaves it.
        self._ws = connect(url, max_size=None, open_timeout=timeout, compression=None).__enter__()
        self.timeout = timeout
        self.metadata = wire.unpack(self._ws.recv(timeout=timeout))

    def infer(self, obs: dict) -> dict:
        """One request -> {"actions": float32 [16, 102] or [b, 16, 102], "server_timing": {"infer_ms", ...}}."""
        self._ws.send(wire.pack(obs))
        reply = wire.unpack(self._ws.recv(timeout=self.timeout))
        if isinstance(reply, dict) and "error" in reply:
            raise RuntimeError(f"policy server: {reply['error']}")
        return reply

    def reset(self) -> None:
        """Starts a new episode on the server side (grasp prior back to pre-contact)."""
        self._ws.send(wire.pack({"reset": True}))
        wire.unpack(self._ws.recv(timeout=self.timeout))

    def close(self) -> None:
        self._ws.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
