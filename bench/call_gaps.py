"""Where a launch-bound call's time goes beyond its kernels: the host's dispatch, one call's wall time, the rate of
calls queued back to back, with the inputs reused or fresh each call, under sets of XLA options.

    python bench/call_gaps.py [--config paligemma2_3b_224] [--batch 1,4] [--attn pallas]
                              [--xla-opts "K=V [K=V ...]" ...] [--iters 60] [--json-out FILE]

The program is the DiT's guided DDIM as exported (`bench/dit_sample.py`'s, about 1,300-1,550 kernels a call at batch
1), random head params already on the device. Per batch, attention and option set (the first set: none):
- dispatch: the host time until the jitted call returns (the work is queued, not done);
- call: the wall time of one call until its result is ready (what a robot waits for);
- queued: the time per call of 20 calls issued back to back, then waited for once (the device's own rate);
- "same" rows reuse the input arrays every call; "fresh" rows put new ones on the device before each call (as a
  robot's observations arrive), so whatever a call redoes when its buffers change shows there.
call - queued is the part of a call that is not kernels one after another: its launch, and the gaps around it.
An option this jax does not know is reported as a failed row; the other rows still run.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import dit_sampler_program, header, percentile, write_json  # noqa: E402


def _random_args(abstract, seed: int = 0):
    """Arrays for the sampler's abstract args: small normal values (params, feature, state, noise), masks of ones."""
    import jax
    import jax.numpy as jnp

    params, cog, state, state_mask, action_mask, x_t = abstract
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(jax.random.key(seed), len(leaves) + 3)
    normal = lambda k, s: (jax.random.normal(k, s.shape, jnp.float32) * 0.02).astype(s.dtype)  # noqa: E731
    params = jax.tree.unflatten(tree, [normal(k, s) for k, s in zip(keys, leaves)])
    return (params, normal(keys[-3], cog) * 50, normal(keys[-2], state) * 50, jnp.ones(state_mask.shape),
            jnp.ones(action_mask.shape), normal(keys[-1], x_t) * 50)


def measure(f, params, inputs, iters: int, fresh: bool) -> dict:
    """p50 dispatch and call ms over iters calls (the first tenth left out), and the queued ms a call."""
    import jax

    host = [np.asarray(x) for x in inputs]
    disp, call = [], []
    for _ in range(iters):
        args = tuple(jax.device_put(h) for h in host) if fresh else inputs
        if fresh:
            jax.block_until_ready(args)
        t0 = time.perf_counter()
        out = f(params, *args)
        t1 = time.perf_counter()
        out.block_until_ready()
        t2 = time.perf_counter()
        disp.append(t1 - t0)
        call.append(t2 - t0)
        del out
    skip = iters // 10
    t0 = time.perf_counter()
    jax.block_until_ready([f(params, *inputs) for _ in range(20)])
    queued = (time.perf_counter() - t0) / 20
    return {"dispatch_ms": 1e3 * percentile(disp[skip:], 0.5), "call_ms": 1e3 * percentile(call[skip:], 0.5),
            "queued_ms": 1e3 * queued}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--batch", default="1,4")
    p.add_argument("--attn", default="pallas", help="comma list of DiT attentions (as bench/dit_sample.py's)")
    p.add_argument("--xla-opts", action="append", default=None, metavar="'K=V [K=V ...]'",
                   help="(repeat) one more option set, compiled and measured beside the default")
    p.add_argument("--iters", type=int, default=60)
    p.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    from wh0_jax import configs
    from wh0_jax.infer.runtime import parse_compiler_options

    try:
        opt_sets = [{}] + [parse_compiler_options(o.split()) for o in a.xla_opts or []]
        batches = [int(b) for b in a.batch.split(",") if b.strip()]
    except ValueError as e:
        p.error(str(e))
    import jax

    cfg = configs.get(a.config)
    rows = []
    for attn in (x.strip() for x in a.attn.split(",") if x.strip()):
        for b in batches:
            fn, abstract = dit_sampler_program(cfg, attn, batch=b)
            params, *inputs = _random_args(abstract)
            for oi, opts in enumerate(opt_sets):
                name = f"{attn} b{b}" + (f" opts#{oi}" if oi else "")
                t0 = time.perf_counter()
                try:
                    f = jax.jit(fn, compiler_options=opts or None).lower(params, *inputs).compile()
                    for _ in range(3):
                        f(params, *inputs).block_until_ready()
                except Exception as e:  # noqa: BLE001 - an option or kernel this jax or card refuses: its row says so
                    rows.append({"name": name, "attn": attn, "batch": b, "xla_opts": opts,
                                 "error": f"{type(e).__name__}: {str(e)[:400]}"})
                    print(f"{name}: FAILED {rows[-1]['error'][:200]}", flush=True)
                    continue
                compile_s = time.perf_counter() - t0
                for fresh in (False, True):
                    r = {"name": name, "attn": attn, "batch": b, "xla_opts": opts, "inputs": "fresh" if fresh
                         else "same", "compile_s": compile_s, **measure(f, params, tuple(inputs), a.iters, fresh)}
                    rows.append(r)
                    print(f"{name} {r['inputs']}: dispatch {r['dispatch_ms']:.3f} ms, call {r['call_ms']:.3f}, "
                          f"queued {r['queued_ms']:.3f} a call", flush=True)
    print(f"\n{'program':<24} | {'inputs':<6} | {'dispatch ms':>11} | {'call ms':>8} | {'queued ms':>9} | "
          f"{'call - queued':>13}")
    for r in rows:
        if "error" in r:
            print(f"{r['name']:<24} | failed: {r['error'][:80]}")
            continue
        print(f"{r['name']:<24} | {r['inputs']:<6} | {r['dispatch_ms']:>11.3f} | {r['call_ms']:>8.3f} | "
              f"{r['queued_ms']:>9.3f} | {r['call_ms'] - r['queued_ms']:>13.3f}")
    for i, o in enumerate(opt_sets[1:], 1):
        print(f"opts#{i}: {o}")
    res = {**header("call_gaps", "call_gaps.py", argv), "config": cfg.name, "iters": a.iters,
           "xla_opts": opt_sets, "results": rows}
    if a.json_out:
        write_json(a.json_out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
