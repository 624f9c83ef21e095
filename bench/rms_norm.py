"""The decoder's RMSNorm alone: forward + backward through XLA ("xla") and through the fused kernel ("pallas").

    python bench/rms_norm.py                                   # the 3B decoder's rows at batch 64, bf16
    python bench/rms_norm.py --blocks 32,4,8 --blocks 16,2,4   # kernel launches (rms_norm.Blocks: rows,sub,warps)
    python bench/rms_norm.py --batch 2 --seq 8 --width 64 --iters 2   # CPU smoke (the kernel in the interpreter)

Times the value and gradient of sum(outputs * cotangents) in x and the scale for a decoder layer's three kinds of
norm: before the attention (3 outputs, for q, k and v, and the residual stream passed through), before the MLP (2
outputs and the passthrough) and after each sublayer (1 output). Median of --iters after warm-up; "GB/s" counts
the bytes the backward must move at least (x and every cotangent read, dx written, in bf16) over the whole
time, forward included. The largest relative error of dx and dscale against "xla" is printed beside. Prints a
table and writes JSON (--json-out).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import _common  # noqa: E402
from wh0_jax.kernels import rms_norm  # noqa: E402

KINDS = {"pre_attn": (3, True), "pre_mlp": (2, True), "post": (1, False)}


def _fn(impl, outputs, passthrough, blocks):
    def loss(x, w, cts):
        r = rms_norm.rms_norm(x, w, 1e-6, outputs=outputs, passthrough=passthrough, impl=impl, blocks=blocks)
        r = r if isinstance(r, tuple) else (r,)
        return sum(jnp.sum(a.astype(jnp.float32) * c.astype(jnp.float32)) for a, c in zip(r, cts))
    return jax.jit(jax.grad(loss, argnums=(0, 1)))


def _rel_err(got, ref) -> float:
    return max(float(jnp.max(jnp.abs(g.astype(jnp.float32) - r.astype(jnp.float32))) /
                     max(float(jnp.max(jnp.abs(r.astype(jnp.float32)))), 1e-30)) for g, r in zip(got, ref))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seq", type=int, default=290)
    ap.add_argument("--width", type=int, default=2304)
    ap.add_argument("--blocks", action="append", default=None, help="rows,sub,warps (repeat for a sweep)")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--json-out")
    a = ap.parse_args(argv)
    if jax.default_backend() != "gpu":
        rms_norm.INTERPRET_OFF_GPU = True
    shape = (a.batch, a.seq, a.width)
    ks = jax.random.split(jax.random.key(0), 3)
    x = (jax.random.normal(ks[0], shape) * 2 + 0.5).astype(jnp.bfloat16)
    w = jax.random.normal(ks[1], shape[-1:]) * 0.3
    blocks = [rms_norm.Blocks(*map(int, s.split(","))) for s in (a.blocks or ["32,4,8"])]
    rows = []
    for kind, (outputs, passthrough) in KINDS.items():
        cts = tuple(jax.random.normal(jax.random.fold_in(ks[2], i), shape).astype(jnp.bfloat16)
                    for i in range(outputs + passthrough))
        nbytes = 2 * x.size * (1 + len(cts) + 1)
        ref = None
        for impl, blk in [("xla", None)] + [("pallas", b) for b in blocks]:
            label = impl if blk is None else f"pallas {blk.rows},{blk.sub},{blk.warps}"
            f = _fn(impl, outputs, passthrough, blk)
            try:
                t0 = time.perf_counter()
                out = jax.block_until_ready(f(x, w, cts))
                compile_s = time.perf_counter() - t0
                ts = _common.times(lambda: jax.block_until_ready(f(x, w, cts)), a.iters)
                ms = statistics.median(ts) * 1e3
                ref = out if ref is None else ref
                rows.append(dict(kind=kind, impl=label, ms=ms, gb_s=nbytes / ms / 1e6, compile_s=compile_s,
                                 max_rel_err=_rel_err(out, ref)))
            except Exception as e:  # a launch that does not fit ends only its row
                rows.append(dict(kind=kind, impl=label, error=f"{type(e).__name__}: {str(e)[:300]}"))
            print(rows[-1], flush=True)
    print(f"\nRMSNorm fwd+bwd, x {shape} bf16; {_common.device()}, commit {_common.commit()}")
    print(f"{'norm':<10} {'implementation':<18} {'ms':>8} {'GB/s':>8} {'compile s':>10} {'rel err':>9}")
    for r in rows:
        if "error" in r:
            print(f"{r['kind']:<10} {r['impl']:<18} {r['error'][:80]}")
        else:
            print(f"{r['kind']:<10} {r['impl']:<18} {r['ms']:>8.3f} {r['gb_s']:>8.0f} {r['compile_s']:>10.1f} "
                  f"{r['max_rel_err']:>9.2e}")
    if a.json_out:
        _common.write_json(a.json_out, {**_common.header("rms_norm", "rms_norm.py", argv),
                                        "shape": list(shape), "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
