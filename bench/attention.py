"""Attention alone: forward + backward of one decoder layer's soft-capped attention, per implementation and tiles.

    python bench/attention.py                                  # the 3B model's shape at batch 64, bf16
    python bench/attention.py --blocks 64,64,32,32,4,2 --blocks 128,64,64,32,8,2
    python bench/attention.py --batch 2 --seq 40 --heads 4 --kv-heads 2 --head-dim 32 --iters 2   # CPU smoke

Times `sum(attention(q, k, v) * w)`'s value and gradient in q, k, v (what the train step's backward needs of
each layer, without the remat recompute) for the einsum paths and the Pallas kernels, median of --iters after
warm-up, with the largest relative error of the gradients against the float32 einsum path (on the valid query
rows) and the products' FLOPs (q.k and p.v forward, dp, dq, dk, dv backward = 6 products of 2*b*n*t*s*h).
With --profile each Pallas row's kernels are traced too (time per call by kernel and HLO instruction).
Prints a table and writes JSON (--json-out). On a machine without a GPU the Pallas rows run in the interpreter
(correctness only, not a speed).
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
from wh0_jax import paligemma  # noqa: E402
from wh0_jax.kernels import flash_attention  # noqa: E402


def _fn(impl: str, blocks, mask, valid, scale, softcap, logits_dtype):
    def attn(q, k, v):
        if impl == "pallas":
            return flash_attention.attention(q, k, v, valid, scale=scale, softcap=softcap, blocks=blocks,
                                             interpret=jax.default_backend() != "gpu")
        return paligemma._dot_attention(q, k, v, mask, scale=scale, softcap=softcap, impl=impl,
                                        logits_dtype=logits_dtype)

    def loss(q, k, v, w):
        return jnp.sum(attn(q, k, v).astype(jnp.float32) * w)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))


def _max_rel_err(got, ref) -> float:
    """Largest of (max |got - ref| / max |ref|) over the three gradients (the scalar loss is a sum that cancels)."""
    (_, gg), (_, gr) = got, ref
    errs = []
    for x, y in zip(gg, gr):
        x, y = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
        errs.append(float(jnp.max(jnp.abs(x - y)) / jnp.maximum(jnp.max(jnp.abs(y)), 1e-30)))
    return max(errs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seq", type=int, default=290)
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--kv-heads", type=int, default=4)
    ap.add_argument("--head-dim", type=int, default=256)
    ap.add_argument("--softcap", type=float, default=50.0)
    ap.add_argument("--dtype", default="bfloat16")
    ap.add_argument("--impl", default="einsum,einsum_head_major,pallas", help="comma list")
    ap.add_argument("--blocks", action="append", default=None,
                    help="Pallas tiles (flash_attention.Blocks.spec; repeat for a sweep); default: the configs'")
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--profile", action="store_true",
                    help="trace 3 more calls of each Pallas row and print its kernels (time per call by kernel)")
    ap.add_argument("--json-out")
    a = ap.parse_args(argv)
    b, t, n, kv, h = a.batch, a.seq, a.heads, a.kv_heads, a.head_dim
    dt = jnp.dtype(a.dtype)
    ks = jax.random.split(jax.random.key(0), 4)
    q = (jax.random.normal(ks[0], (b, t, n, h)) * 2).astype(dt)
    k = (jax.random.normal(ks[1], (b, t, kv, h)) * 2).astype(dt)
    v = jax.random.normal(ks[2], (b, t, kv, h)).astype(dt)
    w = jax.random.normal(ks[3], (b, t, n, h))
    lens = t - (jnp.arange(b) % 5)                     # a few padded keys, as prompts of different lengths
    valid = jnp.arange(t)[None] < lens[:, None]
    mask = valid[:, None, :] & valid[:, :, None]
    w = w * valid[:, :, None, None]  # padded query rows are the model's padding: their outputs are not compared
    flops = 6 * 2 * b * n * t * t * h
    # The float32 einsum path on the same inputs: every row's gradients are compared with it.
    f32 = lambda x: x.astype(jnp.float32)
    ref = _fn("einsum", None, mask, valid, h ** -0.5, a.softcap, "float32")(f32(q), f32(k), f32(v), w)
    rows = []
    for impl in a.impl.split(","):
        variants = [None]
        if impl == "pallas":
            default = flash_attention.Blocks(*paligemma.PaliGemmaConfig().attn_blocks).spec()
            variants = [flash_attention.Blocks(*map(int, s.split(","))) for s in (a.blocks or [default])]
        for blocks in variants:
            for ldt in (("float32", "bfloat16") if impl.startswith("einsum") else ("float32",)):
                label = impl + ("" if blocks is None else " " + blocks.spec())
                if impl.startswith("einsum"):
                    label += f" logits {ldt}"
                f = _fn(impl, blocks, mask, valid, h ** -0.5, a.softcap, ldt)
                try:
                    t0 = time.perf_counter()
                    jax.block_until_ready(f(q, k, v, w))
                    compile_s = time.perf_counter() - t0
                    times = []
                    for _ in range(a.iters):
                        t0 = time.perf_counter()
                        jax.block_until_ready(f(q, k, v, w))
                        times.append(time.perf_counter() - t0)
                    ms = statistics.median(times) * 1e3
                    rows.append(dict(impl=label, ms=ms, tflops=flops / ms / 1e9, compile_s=compile_s,
                                     max_rel_err=_max_rel_err(f(q, k, v, w), ref)))
                    if a.profile and impl == "pallas":
                        hlo = f.lower(q, k, v, w).compile().as_text()
                        pr = _common.profile_kernels(lambda: jax.block_until_ready(f(q, k, v, w)), steps=3, top=20,
                                                     hlo_text=hlo, tag=f"attention_{blocks.spec()}",
                                                     write_hlo=False)
                        rows[-1]["profile"] = {k: pr[k] for k in ("step_device_ms", "kernels_per_step",
                                                                   "by_kind_ms", "top_ops_ms")}
                        _common.print_profile({**pr, "by_scope_ms": []}, f"kernels of {label}")
                except Exception as e:  # a tile that does not fit (shared memory, registers) ends only its row
                    rows.append(dict(impl=label, error=f"{type(e).__name__}: {str(e)[:300]}"))
                print(rows[-1], flush=True)
    print(f"\nattention fwd+bwd, b={b} t={t} heads={n} kv={kv} h={h} {a.dtype}, softcap {a.softcap}; "
          f"{_common.device()}, commit {_common.commit()}")
    print(f"{'implementation':<48} {'ms':>9} {'TFLOP/s':>9} {'compile s':>10} {'max rel err':>12}")
    for r in rows:
        if "error" in r:
            print(f"{r['impl']:<48} {r['error'][:80]}")
        else:
            print(f"{r['impl']:<48} {r['ms']:>9.3f} {r['tflops']:>9.1f} {r['compile_s']:>10.1f} "
                  f"{r['max_rel_err']:>12.2e}")
    if a.json_out:
        _common.write_json(a.json_out, dict(shape=dict(b=b, t=t, heads=n, kv_heads=kv, head_dim=h, dtype=a.dtype),
                                            flops=flops, device=_common.device(), commit=_common.commit(), rows=rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
