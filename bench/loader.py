"""Loader throughput: samples/s of the full loader (record read + JPEG decode + resize + tokenise + normalise +
batch) per worker count, on a demo dataset stored at the benchmarked resolution.

    python bench/loader.py [--image-size 224 112] [--workers 0 1 2] [--batches 60] [--json bench/loader.json]

Prints a table and writes JSON. Worker rows use one decode thread per worker, so samples/s per core is
samples/s / max(1, workers) (workers = 0: the calling process alone).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import tempfile
import time

from _common import commit, write_json


def run(image_sizes, workers, batches: int, batch_size: int, data_root: str | None) -> list[dict]:
    from wh0_jax.configs import registry
    from wh0_jax.data import build_demo, make_loader, read_manifest, records

    rows = []
    root = data_root or tempfile.mkdtemp(prefix="wh0_loader_bench_")
    for size in image_sizes:
        data_dir = build_demo(os.path.join(root, f"demo_{size}"), seed=0, image_size=size,
                              counts={"train": {"wmh": 64, "teleop": 24}})
        base = registry.get("paligemma2_3b_224")
        cfg = dataclasses.replace(
            base, policy=dataclasses.replace(base.policy, backbone=dataclasses.replace(base.policy.backbone,
                                                                                       image_size=size)))
        for w in workers:
            # The demo's shards hold the centre crop (square frames: the same pixels in either framing).
            data = dataclasses.replace(cfg.data, data_dir=data_dir, batch_size=batch_size, num_workers=w,
                                       read_threads=1, prefetch=4, framing=records.framing_of(read_manifest(data_dir)))
            loader = make_loader(dataclasses.replace(cfg, data=data))
            try:
                for _ in range(max(3, 2 * w)):  # start-up: worker processes, first reads
                    next(loader)
                t0 = time.perf_counter()
                for _ in range(batches):
                    next(loader)
                dt = time.perf_counter() - t0
            finally:
                loader.close()
            sps = batches * batch_size / dt
            rows.append({"image_size": size, "workers": w, "read_threads": 1, "batch": batch_size,
                         "samples_per_s": round(sps, 1), "samples_per_s_per_core": round(sps / max(1, w), 1)})
            print(f"{size:>5} {w:>7} {sps:>12.1f} {sps / max(1, w):>14.1f}", flush=True)
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--image-size", type=int, nargs="+", default=[224, 112])
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--batches", type=int, default=60)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--data-root", default=None, help="where the benchmark datasets are built (default: temp)")
    p.add_argument("--json", default="bench/loader.json")
    a = p.parse_args(argv)
    print(f"{'size':>5} {'workers':>7} {'samples/s':>12} {'per core':>14}")
    rows = run(a.image_size, a.workers, a.batches, a.batch_size, a.data_root)
    out = {"benchmark": "loader", "date": time.strftime("%Y-%m-%d"), "commit": commit(),
           "machine": f"CPU, {os.cpu_count()} cores", "cpu": platform.processor() or platform.machine(),
           "command": "python bench/loader.py " + " ".join(argv if argv is not None else os.sys.argv[1:]),
           "rows": rows}
    os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
    write_json(a.json, out)
    print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
