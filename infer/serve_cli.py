"""`wh0 serve policy.wh0 [--host 127.0.0.1] [--port 8000] [--no-prior] [--max-batch N] [--batch-window-ms MS]
[--warmup 1] [--compile-cache DIR]`."""
from __future__ import annotations

import argparse
import logging
import os
import sys


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="wh0 serve", description="serve an exported policy over websocket")
    p.add_argument("artifact", help="a .wh0 file written by `wh0 export`")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default localhost only)")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--no-prior", action="store_true", help="switch the grasp prior off for every connection")
    p.add_argument("--max-batch", type=int, default=1,
                   help="run waiting single-frame requests of up to N robots as one batched call (default 1: never)")
    p.add_argument("--batch-window-ms", type=float, default=0.0,
                   help="with --max-batch: wait this long after a request for others to join its batch")
    p.add_argument("--warmup", default="1", help="batch sizes to compile before serving (comma-separated; with "
                   "--max-batch the sizes it runs are added)")
    p.add_argument("--seed", type=int, default=0, help="sampling seed sequence of the server")
    p.add_argument("--no-verify", action="store_true", help="skip the artifact's hash check at load")
    p.add_argument("--compile-cache", default=os.path.join(os.path.expanduser("~"), ".cache", "wh0_jax_xla"),
                   help="persistent compilation cache directory ('' to disable)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")

    from wh0_jax.infer import ArtifactError, load
    from wh0_jax.infer.serve import PolicyServer, batch_sizes

    if a.max_batch < 1 or a.batch_window_ms < 0:
        p.error(f"--max-batch must be >= 1 and --batch-window-ms >= 0 (got {a.max_batch}, {a.batch_window_ms})")
    sizes = batch_sizes(a.max_batch)
    try:
        policy = load(a.artifact, verify=not a.no_verify, seed=a.seed, compile_cache=a.compile_cache or None)
    except ArtifactError as e:
        print(f"wh0 serve: {e}", file=sys.stderr)
        return 1
    warm = {int(b) for b in a.warmup.split(",") if b.strip()} | (set(sizes) if a.max_batch > 1 else set())
    policy.warmup(tuple(sorted(warm)))
    server = PolicyServer(policy, a.host, a.port, prior=False if a.no_prior else None, max_batch=a.max_batch,
                          batch_window_ms=a.batch_window_ms)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    return 0
