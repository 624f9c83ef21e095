#!/usr/bin/env python3
"""Scaling of the training step over devices, with the real loader feeding demo shards inside the measurement.

For each mesh (data x fsdp, on the first data*fsdp devices), the global batch is per-device batch x devices; the
loop is the trainer's: loader -> `make_array_from_process_local_data` -> jitted step, timed per step with the time
spent waiting for the loader reported apart. Prints one table and writes JSON: step time, samples/s, scaling
efficiency (samples/s on N / (N x samples/s on 1 device)), loader wait share, peak memory per device.

    python bench/scaling.py --config paligemma2_3b_224 --meshes 1x1,1x2,1x4,2x2 --per-device-batch 64
    XLA_FLAGS=--xla_force_host_platform_device_count=8 python bench/scaling.py --config tiny \
        --meshes 1x1,1x8,2x4 --per-device-batch 2 --steps 3     # CPU check of the same code path
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

from _common import write_json


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--meshes", default="1x1", help="comma list of DATAxFSDP meshes")
    p.add_argument("--per-device-batch", type=int, default=64)
    p.add_argument("--data", default=None, help="dataset directory (default: a demo dataset built at the "
                                                "config's image size in a temporary directory)")
    p.add_argument("--workers", type=int, default=0, help="loader worker processes")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--json-out", default=None)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    return p.parse_args(argv)


def measure(cfg, mesh_shape, devices, steps, warmup) -> dict:
    import jax

    from wh0_jax import data as wdata
    from wh0_jax import sharding
    from wh0_jax.train.step import create_state, jit_train_step

    d, f = mesh_shape
    mesh = sharding.make_mesh(d, f, devices=devices[:d * f])
    loader = wdata.make_loader(cfg, split="train", process_index=jax.process_index(),
                               process_count=jax.process_count())
    state, shard = create_state(cfg, mesh, jax.random.PRNGKey(0))
    first = next(loader)
    step = jit_train_step(cfg, mesh, shard, first)
    t0 = time.perf_counter()
    state, m = step(state, sharding.global_batch(mesh, first))
    jax.block_until_ready(m)
    compile_s = time.perf_counter() - t0
    times, waits = [], []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        batch = next(loader)
        t1 = time.perf_counter()
        state, m = step(state, sharding.global_batch(mesh, batch))
        jax.block_until_ready(m)
        t2 = time.perf_counter()
        if i >= warmup:
            times.append(t2 - t0)
            waits.append(t1 - t0)
    close = getattr(loader, "close", None)
    if close:
        close()
    mem = [dev.memory_stats() or {} for dev in devices[:d * f]]
    peaks = [x.get("peak_bytes_in_use") for x in mem if x.get("peak_bytes_in_use") is not None]
    med = statistics.median(times)
    return {"mesh": f"{d}x{f}", "devices": d * f, "global_batch": cfg.data.batch_size, "step_s_median": med,
            "samples_per_s": cfg.data.batch_size / med, "loader_wait_s_median": statistics.median(waits),
            "loader_wait_share": sum(waits) / sum(times), "compile_s": compile_s, "loss": float(m["loss"]),
            "peak_mem_gib_per_device_max": max(peaks) / 2 ** 30 if peaks else None}


def main(argv=None):
    a = parse(argv)
    import jax

    from wh0_jax import configs
    from wh0_jax.data import build_demo, read_manifest
    from wh0_jax.data.records import framing_of

    base = configs.get(a.config)
    meshes = [tuple(int(x) for x in m.split("x")) for m in a.meshes.split(",")]
    devices = jax.devices()
    need = max(d * f for d, f in meshes)
    if need > len(devices):
        print(f"bench/scaling: mesh needs {need} devices, {len(devices)} present", file=sys.stderr)
        return 2
    data = a.data or build_demo(os.path.join(tempfile.gettempdir(), f"wh0_demo_{base.policy.backbone.image_size}"),
                                image_size=base.policy.backbone.image_size)
    sets = {k: configs.parse_value(v) for k, v in (kv.split("=", 1) for kv in a.set)}
    rows = []
    for d, f in meshes:
        cfg = configs.override(base, {"data.framing": framing_of(read_manifest(data)),  # the dataset's (demo: crop)
                                      **sets, "data.data_dir": data, "data.batch_size": a.per_device_batch * d * f,
                                      "data.num_workers": a.workers, "mesh.data": d, "mesh.fsdp": f})
        try:
            rows.append(measure(cfg, (d, f), devices, a.steps, a.warmup))
        except Exception as e:  # an OOM or a failing mesh ends only its row
            rows.append({"mesh": f"{d}x{f}", "devices": d * f, "error": f"{type(e).__name__}: {str(e)[:300]}"})
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    one = next((r for r in rows if r.get("devices") == 1 and "samples_per_s" in r), None)
    for r in rows:
        if one and "samples_per_s" in r:
            r["scaling_efficiency"] = r["samples_per_s"] / (r["devices"] * one["samples_per_s"])
    print(f"\n{a.config}, per-device batch {a.per_device_batch}, {devices[0].device_kind}, loader workers {a.workers}")
    hdr = ["mesh", "devices", "batch", "step_s", "samples/s", "efficiency", "loader_wait", "mem_GiB/dev"]
    print(" | ".join(f"{h:>11}" for h in hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['mesh']:>11} | {r['devices']:>11} | error: {r['error']}")
            continue
        eff = f"{r['scaling_efficiency']:.1%}" if "scaling_efficiency" in r else "-"
        mem = f"{r['peak_mem_gib_per_device_max']:.1f}" if r["peak_mem_gib_per_device_max"] else "-"
        vals = [r["mesh"], r["devices"], r["global_batch"], f"{r['step_s_median']:.4f}", f"{r['samples_per_s']:.1f}",
                eff, f"{r['loader_wait_share']:.1%}", mem]
        print(" | ".join(f"{str(v):>11}" for v in vals))
    if a.json_out:
        write_json(a.json_out, {"config": a.config, "device": devices[0].device_kind, "rows": rows}, indent=2)
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
