"""What passing the params costs a call: a jitted call's host-side time against the number of array arguments.

    python bench/dispatch.py [--config paligemma2_3b_224] [--args 1,100,300,712] [--iters 300] [--json-out FILE]

The exported policy takes its params as arguments, one device array per leaf: 712 leaves in the export's default
layout (unstacked + packed) of the 3B policy, 75 in the trained (stacked) layout. Each array is an argument the
runtime checks and hands to the executable at every call. This times a jitted function of N small device arrays
(two of them read, so nothing is pruned) that does no real work, synchronously, p50 of --iters calls, for each N;
and counts the config's param leaves in each export layout. The per-argument cost times the leaves is the share
of a call's latency that no kernel accounts for.
"""
from __future__ import annotations

import argparse
import sys

from _common import header, percentile, times, write_json


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--args", default="1,100,300,712", help="comma list of argument counts")
    p.add_argument("--iters", type=int, default=300)
    p.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from wh0_jax import configs, policy

    cfg = configs.get(a.config)
    shapes = jax.eval_shape(lambda k: policy.init(cfg.policy, k), jax.random.key(0))
    leaves = {"stacked": len(jax.tree.leaves(shapes)),
              "unstacked+packed": len(jax.tree.leaves(jax.eval_shape(
                  lambda t: policy.pack_projections(policy.unstack_layers(t)), shapes)))}
    print(f"{a.config} param leaves: " + ", ".join(f"{k} {v}" for k, v in leaves.items()), flush=True)
    f = jax.jit(lambda ps, x: x + ps[0][0] + ps[-1][0])
    rows = []
    for n in (int(x) for x in a.args.split(",") if x.strip()):
        ps = [jnp.full((256,), i, jnp.bfloat16) for i in range(n)]
        x = jnp.ones((3,), jnp.bfloat16)
        for _ in range(3):
            jax.block_until_ready(f(ps, x))
        ts = times(lambda: jax.block_until_ready(f(ps, x)), a.iters)
        rows.append({"args": n, "p50_us": 1e6 * percentile(ts, 0.5), "p90_us": 1e6 * percentile(ts, 0.9)})
    base = rows[0]
    print(f"\n{'args':>6} | {'p50 us':>8} | {'p90 us':>8} | {'us per arg beyond the first row':>32}")
    for r in rows:
        extra = (r["p50_us"] - base["p50_us"]) / (r["args"] - base["args"]) if r["args"] != base["args"] else 0.0
        r["us_per_arg"] = extra
        print(f"{r['args']:>6} | {r['p50_us']:>8.1f} | {r['p90_us']:>8.1f} | {extra:>32.3f}")
    res = {**header("dispatch", "dispatch.py", argv), "config": cfg.name, "param_leaves": leaves, "iters": a.iters,
           "results": rows}
    if a.json_out:
        write_json(a.json_out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
