"""`wh0 export --run RUN_DIR [--step N] --out policy.wh0` (or `--random-init --config NAME` for benchmarks)."""
from __future__ import annotations

import argparse
import os
import sys
import time


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="wh0 export", description="export a policy to one .wh0 artifact")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run directory (config.json, stats.json, params/<step>/)")
    src.add_argument("--random-init", action="store_true", help="random params of --config (benchmarks)")
    p.add_argument("--config", help="config name for --random-init (`wh0 config` lists them)")
    p.add_argument("--step", type=int, help="params step of the run (default: latest)")
    p.add_argument("--out", required=True, help="artifact path, e.g. policy.wh0")
    p.add_argument("--platforms", default="cpu,cuda", help="comma-separated jax platforms (default cpu,cuda)")
    p.add_argument("--tokenizer", help="tokenizer directory (default: the run's dataset tokenizer)")
    p.add_argument("--stats", help="--random-init: a statistics JSON (default identity)")
    p.add_argument("--params-dtype", default=None, choices=["compute", "stored"],
                   help="compute (default, `export.PARAMS_DTYPE`): kernels / embeddings in the compute dtype (bf16 "
                        "models: half the size, the same actions); stored: as trained (fp32)")
    p.add_argument("--seed", type=int, default=0, help="--random-init seed")
    p.add_argument("--no-prior", action="store_true", help="grasp prior off by default in the artifact")
    p.add_argument("--layers", default="unstacked", choices=["stacked", "unstacked"],
                   help="unstacked (default): each layer's weights stored and passed as their own arrays (not "
                        "sliced out of a stack per call); stacked: one array per stack, a tenth of the leaves")
    p.add_argument("--projections", default="packed", choices=["separate", "packed"],
                   help="packed (default): the backbone's q|k|v and gate|up kernels stored as one leaf each (one "
                        "matmul); separate: as trained")
    p.add_argument("--dit-attention", default="reduce", choices=["reduce", "einsum", "pallas", "block", "config"],
                   help="the DiT blocks' attention: reduce (default; fused reductions, the same function), einsum "
                        "(two batched matmuls, as trained), pallas (QK norm and attention in one Triton kernel on "
                        "CUDA, reduce on other platforms; at most policy.dit.attn_max_rows / 2 observations a "
                        "call, and loaded only by the jax that exported it), block (each whole block as four "
                        "fused Triton kernels at sampling on CUDA, reduce elsewhere; the same bounds), config (the "
                        "run's policy.dit.attn_impl)")
    p.add_argument("--fused-attention", default="pallas", choices=["pallas", "block", "none"],
                   help="a second function for CUDA alone, with the DiT's attention as fused Triton kernels "
                        "(default pallas), written beside the portable one; the runtime runs it on CUDA with the jax "
                        "that exported it, for calls of at most policy.dit.attn_max_rows / 2 observations, and the "
                        "portable function everywhere else; none: the portable function only")
    p.add_argument("--fused-batches", default=None, metavar="B[,B...]",
                   help="batch sizes for which the fused function is also written with the batch fixed, the "
                        "backbone's attention on the flash kernels in it (the decoder's where the config has them, "
                        "the vision tower's) (default: 1, `export.FUSED_BATCHES`; 'none' for none); the runtime runs "
                        "one for calls of exactly that many observations")
    a = p.parse_args(argv)

    from wh0_jax.infer import export as ex
    from wh0_jax.train.checkpoint import RunError

    plats = tuple(x.strip() for x in a.platforms.split(",") if x.strip())
    prior = dict(ex.DEFAULT_PRIOR, enabled=not a.no_prior)
    kw = dict(platforms=plats, tokenizer_dir=a.tokenizer, prior=prior,
              unstack=a.layers == "unstacked", pack=a.projections == "packed",
              dit_attn=None if a.dit_attention == "config" else a.dit_attention,
              fused_attn=None if a.fused_attention == "none" else a.fused_attention)
    if a.params_dtype is not None:  # else the export's default, `export.PARAMS_DTYPE`
        kw["params_dtype"] = a.params_dtype
    if a.fused_batches is not None:
        try:
            kw["fused_batches"] = ex.parse_fused_batches(a.fused_batches)
        except ValueError:
            print(f"wh0 export: --fused-batches {a.fused_batches!r}: expected a comma list of batch sizes",
                  file=sys.stderr)
            return 2
    t0 = time.perf_counter()
    try:
        if a.run:
            if not os.path.isdir(a.run):
                print(f"wh0 export: {a.run}: no such run directory", file=sys.stderr)
                return 2
            m = ex.export_run(a.run, a.out, a.step, **kw)
        else:
            if not a.config:
                print("wh0 export: --random-init needs --config NAME", file=sys.stderr)
                return 2
            m = ex.export_random(a.config, a.out, a.seed, stats_path=a.stats, **kw)
    except (ex.ExportError, RunError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"wh0 export: {e}", file=sys.stderr)
        return 1
    size = os.path.getsize(a.out) / 2 ** 20
    print(f"wrote {a.out} ({size:.1f} MiB) in {time.perf_counter() - t0:.1f} s: config {m['config']}, step "
          f"{m['step']}, {m['param_count']:,} params ({m['params_dtype']}, {m['layers']} layers, "
          f"{m['projections']} projections, {m['dit_attention']} DiT attention"
          f"{', fused ' + m['fused']['dit_attention'] + ' beside it for ' + str(m['fused']['platforms']) if 'fused' in m else ''}"
          f"{', fixed batches ' + str([x['batch'] for x in m['fused']['static']]) if m.get('fused', {}).get('static') else ''}"
          f"), platforms {m['platforms']}, "
          f"sha256 {m['hash'][:16]}")
    return 0
