"""Several robots on one policy server: throughput and latency, with and without batching across connections.

    python bench/serve.py [--config demo] [--run RUN_DIR] [--robots 1,2,4] [--max-batch 1,4] [--requests 30]
                          [--window-ms 0] [--json-out FILE]

Exports the policy (random init of --config unless --run is given), loads it once and serves it with
`PolicyServer` on localhost, once per --max-batch (the sizes it runs compiled first, as `wh0 serve` does). For
each number of robots, that many client threads each open a connection and send --requests single-frame requests
one after another (a robot waits for its actions before sending the next frame: a closed loop), after two
untimed requests each. Reports per row: replies per second over all robots, the client-side round trip p50 / p90
(websocket + msgpack included), the server's own p50 of one call, and the mean batch the calls ran at.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import commit, device, header, percentile, write_json  # noqa: E402


def _robot(url: str, i: int, n: int, warm: int, h: int, w: int, out: list, start: threading.Barrier) -> None:
    from wh0_jax.infer import PolicyClient

    rng = np.random.default_rng(i)
    rec = {"rtt_ms": [], "infer_ms": [], "batch": [], "error": None}
    try:
        with PolicyClient(url, timeout=300) as c:
            def ask():
                obs = {"image": rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
                       "instruction": "pick up the red cup and put it in the bowl", "fov": np.array([1.1, 0.9]),
                       "state": rng.normal(0, 0.3, 51).astype(np.float32)}
                t0 = time.perf_counter()
                r = c.infer(obs)
                return 1000 * (time.perf_counter() - t0), r
            for _ in range(warm):
                ask()
            start.wait()
            t0 = time.perf_counter()
            for _ in range(n):
                ms, r = ask()
                rec["rtt_ms"].append(ms)
                rec["infer_ms"].append(r["server_timing"]["infer_ms"])
                rec["batch"].append(r["server_timing"]["batch"])
            rec["wall_s"] = time.perf_counter() - t0
    except Exception as e:  # noqa: BLE001 - reported in the row
        rec["error"] = f"{type(e).__name__}: {e}"
        start.abort()
    out[i] = rec


def run_row(url: str, robots: int, requests: int, h: int, w: int) -> dict:
    recs = [None] * robots
    start = threading.Barrier(robots)
    threads = [threading.Thread(target=_robot, args=(url, i, requests, 2, h, w, recs, start)) for i in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    errors = [r["error"] for r in recs if r["error"]]
    if errors:
        return {"robots": robots, "error": errors[0]}
    rtt = [x for r in recs for x in r["rtt_ms"]]
    wall = max(r["wall_s"] for r in recs)
    return {"robots": robots, "replies_per_s": robots * requests / wall, "rtt_p50_ms": percentile(rtt, 0.5),
            "rtt_p90_ms": percentile(rtt, 0.9),
            "infer_p50_ms": statistics.median(x for r in recs for x in r["infer_ms"]),
            "mean_batch": float(np.mean([x for r in recs for x in r["batch"]]))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="demo", help="config of the random-init export")
    p.add_argument("--run", help="export this run directory instead of a random init")
    p.add_argument("--robots", default="1,2,4", help="comma list of concurrent robots")
    p.add_argument("--max-batch", default="1,4", help="comma list of server --max-batch settings")
    p.add_argument("--window-ms", type=float, default=0.0, help="the server's --batch-window-ms")
    p.add_argument("--requests", type=int, default=30, help="timed requests per robot")
    p.add_argument("--params-dtype", default="compute", choices=["stored", "compute"])
    p.add_argument("--image-hw", default="480,640")
    p.add_argument("--json-out")
    a = p.parse_args(argv)


    from wh0_jax.infer import export as ex
    from wh0_jax.infer import load
    from wh0_jax.infer.serve import PolicyServer, batch_sizes

    tmp = tempfile.mkdtemp(prefix="wh0_bench_serve_")
    path = os.path.join(tmp, "policy.wh0")
    if a.run:
        m = ex.export_run(a.run, path, params_dtype=a.params_dtype)
    else:
        from wh0_jax import configs

        m = ex.export_random(configs.get(a.config), path, params_dtype=a.params_dtype)
    pol = load(path)
    h, w = (int(x) for x in a.image_hw.split(","))
    robots = [int(x) for x in a.robots.split(",") if x.strip()]
    rows = []
    for mb in (int(x) for x in a.max_batch.split(",") if x.strip()):
        pol.warmup(batch_sizes(mb))
        server = PolicyServer(pol, port=0, max_batch=mb, batch_window_ms=a.window_ms).start()
        try:
            for n in robots:
                row = {"max_batch": mb, **run_row(f"ws://127.0.0.1:{server.port}", n, a.requests, h, w)}
                rows.append(row)
                print(json.dumps(row), flush=True)
        finally:
            server.stop()
    print(f"\npolicy server, {m['config']} ({m['param_count']:,} params), {h}x{w} frames, {a.requests} requests a "
          f"robot, window {a.window_ms} ms; {device()}, commit {commit()}")
    print(f"{'max batch':>9} | {'robots':>6} | {'replies/s':>9} | {'rtt p50 ms':>10} | {'rtt p90 ms':>10} | "
          f"{'call p50 ms':>11} | {'mean batch':>10}")
    for r in rows:
        if "error" in r:
            print(f"{r['max_batch']:>9} | {r['robots']:>6} | {r['error'][:80]}")
            continue
        print(f"{r['max_batch']:>9} | {r['robots']:>6} | {r['replies_per_s']:>9.1f} | {r['rtt_p50_ms']:>10.2f} | "
              f"{r['rtt_p90_ms']:>10.2f} | {r['infer_p50_ms']:>11.2f} | {r['mean_batch']:>10.2f}")
    res = {**header("serve", "serve.py", argv), "config": m["config"], "param_count": m["param_count"],
           "image_hw": [h, w], "requests": a.requests, "window_ms": a.window_ms, "rows": rows}
    if a.json_out:
        write_json(a.json_out, res)
    os.remove(path)
    os.rmdir(tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())
