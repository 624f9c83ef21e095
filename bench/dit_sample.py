"""The DiT's guided DDIM alone (`policy.sample_head`: 10 steps, CFG, cond and uncond in one batch), as the export
runs it (every loop unrolled, each layer its own arrays, bf16 kernels), once per DiT attention implementation.

    python bench/dit_sample.py [--config paligemma2_3b_224] [--batch 1,4] [--attn reduce,pallas,block]
                               [--block-tiles K=V[,K=V...] ...] [--xla-opts "K=V [K=V ...]" ...]
                               [--other-norms] [--profile] [--iters 50] [--rounds N] [--json-out FILE]

Random head params and a random cognition feature already on the device; per batch size and attention: the first
call (compile), p50 / p90 of warm calls, and the largest difference of the actions from the first attention's.
The DiT is the launch-bound part of the exported function at batch 1 (about 2,500 of its 3,436 kernels), so this
times an attention kernel where it matters without exporting the 3B model. Each --xla-opts (space-separated XLA
options, as `bench/infer.py --xla-opts` and `infer.load(compiler_options=...)` take them) times every attention
once more compiled with them (rows "ATTN+opts#i"). The rows of a batch size are all compiled first, then timed in
interleaved rounds (--rounds), so that none gains from its place in the order.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time
from typing import NamedTuple

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (dit_sampler, header, percentile, print_profile, profile_kernels, rounds_order, times,  # noqa: E402
                     write_json)


# A row's name: ATTN, or "block[TILES]" for the block kernels with other tiles (--block-tiles), then "+opts#I" when
# compiled with the I-th --xla-opts, then "/two_pass" with two-pass LayerNorms (one-pass: nothing). `row_name` writes
# it and `parse_row` reads it back; nothing else parses it (bench/suite.py hands a picked row to the export).
TWO_PASS = "/two_pass"
_ROW = re.compile(r"(?P<impl>[a-z_]+)(?:\[(?P<tiles>[^\]]*)\])?(?:\+opts#(?P<opts>\d+))?"
                  rf"(?P<two_pass>{re.escape(TWO_PASS)})?")


class Row(NamedTuple):
    impl: str           # policy.dit.attn_impl
    tiles: str = ""     # policy.dit.block_tiles ("" for the defaults)
    opts: int = 0       # index of the --xla-opts set compiled with (0: none)
    two_pass: bool = False


def row_name(row: Row) -> str:
    """The row name of `row`: "block[fc2=64]+opts#1/two_pass"."""
    return (row.impl + (f"[{row.tiles}]" if row.tiles else "") + (f"+opts#{row.opts}" if row.opts else "")
            + (TWO_PASS if row.two_pass else ""))


def block_row(spec: str) -> str:
    """The row name of the block kernels with tiles `spec` (policy.dit.block_tiles): "block[spec]"."""
    return row_name(Row("block", spec))


def parse_row(name: str) -> Row:
    """A row name -> its Row; a name the grammar does not hold is a ValueError naming it."""
    m = _ROW.fullmatch(name)
    if m is None:
        raise ValueError(f"not a dit_sample row name: {name!r} (ATTN[TILES][+opts#I][/two_pass])")
    return Row(m["impl"], m["tiles"] or "", int(m["opts"] or 0), bool(m["two_pass"]))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--batch", default="1,4")
    p.add_argument("--attn", default="reduce,pallas,block", help="comma list of policy.dit.attn_impl values")
    p.add_argument("--block-tiles", action="append", default=[], metavar="K=V[,K=V...]",
                   help="(repeat) one more 'block' row with these `dit_block.Tiles` fields "
                        "(policy.dit.block_tiles), e.g. 'fc2_k_step=256,num_warps=8'; named block[...]")
    p.add_argument("--xla-opts", action="append", default=[], metavar="'K=V [K=V ...]'",
                   help="(repeat) every attention once more, compiled with these XLA options; rows ATTN+opts#i")
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--other-norms", action="store_true",
                   help="time every row once more with the DiT's other LayerNorm formula than the export's "
                        "(one-pass E[x^2] - E[x]^2 beside two-pass E[(x - E[x])^2], export.norm_two_pass); "
                        "two-pass rows are named ATTN/two_pass")
    p.add_argument("--profile", action="store_true",
                   help="trace each row at the first batch size and print its kernel breakdown (by HLO instruction "
                        "and model scope)")
    p.add_argument("--rounds", type=int, default=None,
                   help="timed rounds per batch size (default 2 when more than one row, else 1): every row compiled "
                        "first, then each timed --iters/rounds calls a round, the order reversed every other round")
    p.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    if a.rounds is not None and a.rounds < 1:
        p.error(f"--rounds {a.rounds}: expected 1 or more")
    import jax
    import jax.numpy as jnp

    from wh0_jax import configs, policy
    from wh0_jax.kernels import dit_block
    from wh0_jax.infer import export as ex
    from wh0_jax.infer.runtime import parse_compiler_options

    impls = [x.strip() for x in a.attn.split(",") if x.strip()]
    for spec in a.block_tiles:  # one more row each, named block[spec]
        try:
            dit_block.tiles_of(spec)
        except ValueError as e:
            p.error(f"--block-tiles: {e}")
        impls.append(block_row(spec))
    for name in impls:
        try:
            parse_row(name)
        except ValueError as e:
            p.error(f"--attn: {e}")
    try:
        opt_sets = [None] + [parse_compiler_options(o.split()) for o in a.xla_opts]
    except ValueError as e:
        p.error(f"--xla-opts: {e}")
    batches = [int(b) for b in a.batch.split(",") if b.strip()]
    cfg = configs.get(a.config)
    pcfg = ex.inference_config(cfg, unstack=True, pack=True, dit_attn=impls[0]).policy
    head = policy._head(pcfg)
    d, w = pcfg.backbone.width, pcfg.dit
    zeros = lambda *s: jnp.zeros(s, jnp.float32)  # noqa: E731
    v = jax.jit(head.init)(jax.random.key(0), zeros(1, pcfg.chunk, pcfg.action_dim), jnp.zeros((1,), jnp.int32),
                           zeros(1, d), zeros(1, pcfg.state_dim), zeros(1, pcfg.state_dim),
                           jnp.ones((1, pcfg.chunk, pcfg.action_dim)), jnp.zeros((1,), bool))
    # adaLN-Zero starts at zero: perturb the head so the actions depend on every block
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda x: (x + 0.02 * rng.standard_normal(x.shape)).astype(
        jnp.bfloat16 if x.ndim >= 2 else x.dtype), v["params"])
    params = {"head": params}
    print(f"DiT: width {w.width}, depth {w.depth}, heads {w.heads}, {pcfg.diffusion.sample_steps} DDIM steps, "
          f"CFG {pcfg.diffusion.cfg_scale}; {sum(x.size for x in jax.tree.leaves(params)):,} params", flush=True)
    ours = ex.norm_two_pass(cfg)  # the export's LayerNorm formula, then (--other-norms) the other one
    norms = (ours, not ours) if a.other_norms else (ours,)
    rows, first = [], {}
    for b in batches:
        r = np.random.default_rng(b)
        cog = jnp.asarray(r.normal(size=(b, d)), jnp.float32)
        st = jnp.asarray(r.normal(0, 0.3, (b, pcfg.state_dim)), jnp.float32)
        sm = jnp.ones((b, pcfg.state_dim), jnp.float32)
        am = jnp.ones((b, pcfg.chunk, pcfg.action_dim), jnp.float32)
        x = jnp.asarray(r.normal(size=(b, pcfg.chunk, pcfg.action_dim)), jnp.float32)
        compiled = []  # (row name, opts, jitted sampler, actions, first call s): every row compiled, then timed
        for (oi, opts), base, two_pass in ((o, i, n) for o in enumerate(opt_sets) for i in impls for n in norms):
            row = parse_row(base)._replace(opts=0 if opts is None else oi, two_pass=two_pass)
            impl = row_name(row)
            f = jax.jit(dit_sampler(cfg, row.impl, row.tiles, two_pass=two_pass)[0], compiler_options=opts)
            t0 = time.perf_counter()
            try:
                out = np.asarray(f(params, cog, st, sm, am, x))
            except Exception as e:  # a kernel that fails to compile on this card: say so, time the others
                rows.append({"batch": b, "attn": impl, "error": f"{type(e).__name__}: {str(e)[:2000]}"})
                print(f"batch {b} {impl}: FAILED {rows[-1]['error']}", flush=True)
                continue
            first_s = time.perf_counter() - t0
            for _ in range(a.warmup):
                f(params, cog, st, sm, am, x).block_until_ready()
            compiled.append((impl, opts, f, out, first_s))
        # the rows timed in rounds, the order reversed every other round (bench/_common.rounds_order)
        rounds = a.rounds or (2 if len(compiled) > 1 else 1)
        per_round = max(1, -(-a.iters // rounds))
        samples = [[] for _ in compiled]
        for order in rounds_order(len(compiled), rounds):
            for j in order:
                f = compiled[j][2]
                samples[j] += times(lambda: f(params, cog, st, sm, am, x).block_until_ready(), per_round)
        for (impl, opts, f, out, first_s), ts in zip(compiled, samples):
            ref = first.setdefault(b, out)
            prof = None
            if a.profile and b == batches[0]:
                hlo = f.lower(params, cog, st, sm, am, x).compile().as_text()
                prof = profile_kernels(lambda: f(params, cog, st, sm, am, x).block_until_ready(), steps=5,
                                       hlo_text=hlo, tag=f"dit_sample_{impl}_b{b}", write_hlo=False)
                print_profile(prof, f"DiT sampler {impl}, batch {b}")
            rows.append({"batch": b, "attn": impl, "xla_opts": opts or {}, "p50_ms": 1e3 * percentile(ts, 0.5),
                         "p90_ms": 1e3 * percentile(ts, 0.9), "first_call_s": first_s, "rounds": rounds,
                         "timed_calls": len(ts), "max_abs_diff": float(np.abs(out - ref).max()),
                         "max_abs": float(np.abs(ref).max()), "finite": bool(np.isfinite(out).all()),
                         **({"profile": prof} if prof else {})})
            q = rows[-1]
            print(f"batch {b} {impl}: p50 {q['p50_ms']:.3f} ms, p90 {q['p90_ms']:.3f}, first call {first_s:.1f} s, "
                  f"|diff| {q['max_abs_diff']:.3g} of {q['max_abs']:.3g} ({len(ts)} calls in {rounds} rounds)",
                  flush=True)
    print(f"\n{'batch':>5} | {'attention':<24} | {'p50 ms':>8} | {'p90 ms':>8} | {'first s':>7} | {'vs first':>8}")
    for q in rows:
        if "error" in q:
            print(f"{q['batch']:>5} | {q['attn']:<24} | failed: {q['error'][:80]}")
            continue
        base = next(r["p50_ms"] for r in rows if r["batch"] == q["batch"] and "error" not in r)
        print(f"{q['batch']:>5} | {q['attn']:<24} | {q['p50_ms']:>8.3f} | {q['p90_ms']:>8.3f} | "
              f"{q['first_call_s']:>7.1f} | {base / q['p50_ms']:>7.2f}x")
    for i, o in enumerate(opt_sets[1:], 1):
        print(f"opts#{i}: {o}")
    res = {**header("dit_sample", "dit_sample.py", argv), "config": cfg.name, "iters": a.iters,
           "xla_opts": [o or {} for o in opt_sets], "results": rows}
    if a.json_out:
        write_json(a.json_out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
