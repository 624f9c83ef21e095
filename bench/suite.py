"""The accelerator measurements of the step-time and inference goals, in one run under one time budget.

    python bench/suite.py --peer-dir PEER_DIR --json-out suite.json                 # one H100 / H200, ~9 minutes
    python bench/suite.py --config tiny --batch 2 --stages attention,train_pallas,train_einsum \
        --attention-args "--batch 2 --seq 40 --heads 4 --kv-heads 2 --head-dim 32 --iters 2" \
        --train-args "--steps 1 --warmup 1"                                          # CPU smoke test

Stages, in this order (each a child process: one that fails or overruns ends only itself):
  attention     bench/attention.py over --tiles; picks the fastest Pallas tiles whose gradients match the float32
                einsum path (max rel err < --max-rel-err)
  train_pallas  bench/train_step.py: attn pallas, remat projections_and_flash (the paper configs'), those tiles, the
                vision tower's attention through cuDNN (SigLIP has no soft-cap), the decoder's RMSNorm backward kernel
  train_einsum  bench/train_step.py: the fastest configuration measured before the kernels (einsum, bf16 attention
                logits saved through remat, weights cast once): the baseline of the same run
  peer_step     PEER_DIR/peer_torch_step.py --batch B --compile --optim-impl fused --grad-ckpt (the peer's best)
  dit           bench/dit_sample.py at batch 1 and 4: the DiT's guided DDIM alone, as exported, with each DiT
                attention (reduce; "pallas", the attention as one Triton kernel; "block", each block as four)
  infer         bench/infer.py at batch 1 (the export's default layout, XLA's defaults; --profile traces it),
                PEER_DIR/peer_torch_infer.py first; after the dit stage, with its fastest DiT attention at batch 1
                among those whose actions match reduce's (`pick_dit`)
  variants      (not in the default run) the faster of the two train stages of this run (else --variant-base), once
                per --variant: one option on top of it each (default: every entry of VARIANTS, in order)
A stage starts only while its usual length fits in what is left of --budget-s, and runs with what is left as its
limit. The JSON is rewritten after each stage (a temp file, then a rename): a run stopped from outside keeps the
stages it finished. Prints one table: each stage's status, its figure, and ours / peer where both ran.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import write_json  # noqa: E402
from dit_sample import parse_row  # noqa: E402

HERE = Path(__file__).resolve().parent
STAGES = ("attention", "train_pallas", "train_einsum", "peer_step", "dit", "infer", "variants")
DEFAULT_STAGES = STAGES[:6]
# Seconds each stage usually takes on one H100 with a cold compilation cache (their first runs): a stage starts only
# when this much is left.
USUAL_S = {"attention": 100, "train_pallas": 150, "train_einsum": 100, "peer_step": 110, "infer": 300, "dit": 120,
           "variants": 100}
# The Pallas tile candidates (flash_attention.Blocks.spec: q,k,q_bwd,k_bwd,warps,stages[,gqa[,warps_bwd,
# stages_bwd[,bwd,ragged]]]), the configs' default first (the train stages' tiles when there is no attention stage):
# the backwards without padding over the probability / logit-gradient tiles (bwd 3: dk, dv from the tiles in a
# kernel of their own; bwd 1: dk, dv as two GEMMs over them), the forward in one or two pipeline stages, and last
# the two-kernel backward on padded inputs. Their times: bench/RESULTS.md, "Attention kernel alone".
TILES = ("64,64,32,32,4,1,1,4,2,3,1", "64,64,32,64,4,1,1,4,2,1,1", "64,64,32,64,4,2,1,0,0,1,1",
         "64,64,32,32,4,2,1,0,0,3,1", "64,64,32,64,4,2,1,8,2,3,1", "64,64,32,32,4,2,1")


# The step options the variants stage can time, each alone on top of the base configuration:
# name -> (train_step.py arguments, extra XLA_FLAGS). What each measured: bench/RESULTS.md, "Step options".
VARIANTS = {
    # The DiT's 12 blocks unrolled, each with every intermediate kept (its remat policy "none"): scanned, those
    # intermediates are copied into the scan's stacked buffers and sliced back out in the backward.
    "dit_unrolled": (["--set", "policy.dit.scan_layers=false"], ""),
    # The DiT's blocks with every intermediate kept (remat "none"), against the paper configs' DiT, which keeps only
    # the matmul outputs, so that the scan stacks those alone.
    "dit_remat_none": (["--set", "policy.dit.remat_policy='none'"], ""),  # quoted: a bare none is None
    # The backbone's last layer on all positions (`policy.cognition_only_last_layer=false`): no slice of the first
    # 25 layers out of the stack, for the last layer's 289 positions that the cognition feature does not need.
    "full_last_layer": (["--set", "policy.cognition_only_last_layer=false"], ""),
    # The decoder attention's two-kernel backward (a dk/dv and a dq kernel, each recomputing the probabilities, on
    # q, k, v padded to the tiles): the baseline of the tile backwards.
    "attn_two_kernel_bwd": (["--set", "policy.backbone.attn_blocks=(64,64,32,32,4,2,1)"], ""),
    # The decoder's training scan as lax.scan (`policy.backbone.scan_impl=lax`), which zero-fills its residual
    # buffers (and those of the stacked gradient) before the loop writes every slot; the default ("buffers",
    # `wh0_jax/kernels/layer_scan.py`) allocates them uninitialised.
    "scan_lax": (["--set", "policy.backbone.scan_impl=lax"], ""),
    # The DiT's blocks through flax's scan (`lax.scan`); the default scans them through `layer_scan` too.
    "dit_scan_lax": (["--set", "policy.dit.scan_impl=lax"], ""),
    # The decoder's (and the tower's) q|k|v and gate|up kernels held packed in the params, as the export holds them
    # (`policy.pack_projections`): one matmul each, forward and backward, with no per-step concatenation (as
    # `fuse_projections` has) and no sum of three input gradients.
    "packed_projections": (["--set", "policy.backbone.packed_projections=true"], ""),
    # The decoder's remat policy "dots_with_no_batch_dims_and_flash": the matmuls' outputs (q and k before RoPE)
    # and the attention kernel's, so the backward recomputes RoPE on q and k and each RMSNorm's reduction;
    # "projections_and_flash" (the base) keeps q, k after RoPE and the mean squares.
    "remat_dots_flash": (["--set", "policy.backbone.remat_policy=dots_with_no_batch_dims_and_flash"], ""),
    # The attention's dk, dv as two XLA GEMMs over the probability and logit-gradient tiles (bwd 1), which need q
    # and do transposed first; the default (bwd 3) computes them from the tiles in a Pallas kernel of its own that
    # reads q and do in place.
    "attn_bwd1": (["--set", "policy.backbone.attn_blocks=(64,64,32,64,4,1,1,4,2,1,1)"], ""),
    # The decoder's RMSNorms through XLA's derivative (`policy.backbone.norm_impl=xla`): several fusions a norm,
    # each reading the layer's activations again; the base's (the paper configs') backward is one Pallas kernel a
    # norm (`wh0_jax/kernels/rms_norm.py`), which also sums the gradients of the norm's consumers (q, k, v; gate,
    # up) and of the residual stream.
    "norm_xla": (["--set", "policy.backbone.norm_impl=xla"], ""),
    # The kernel for the norms before the attention and the MLP only, and for the one before the MLP only: a
    # kernel reads a stacked residual (the post-sublayer norms' inputs, the layer's input) as a copy of the
    # layer's slice, which XLA's fusions read in place.
    "norm_pallas_pre": (["--set", "policy.backbone.norm_impl=pallas_pre"], ""),
    "norm_pallas_mlp": (["--set", "policy.backbone.norm_impl=pallas_mlp"], ""),
    # AdamW's first moment in bf16 (optim.mu_dtype), 5 GiB less; the default keeps the exact float32 moments.
    "mu_bf16": (["--set", "optim.mu_dtype=bfloat16"], ""),
    # The step without CUDA-graph command buffers (XLA's default puts most kernels in them).
    "command_buffers_off": ([], "--xla_gpu_enable_command_buffer="),
    # The decoder and vision stacks unrolled (each layer rematerialised under the same policy), with cuBLAS for
    # every GEMM: none of the scan's residual stacking nor the weights' slices out of the stack, for more
    # temporaries (bench/gpu_compile.py reads them without a GPU) and a long compile. For a card with more memory.
    "no_scan_cublas": (["--set", "policy.backbone.scan_layers=false"], "--xla_gpu_enable_triton_gemm=false"),
    # The same with the DiT's 12 blocks unrolled too: the whole program unrolled needs fewer temporaries than the
    # scanned step, and compiles longer.
    "no_scan_dit_cublas": (["--set", "policy.backbone.scan_layers=false", "--set", "policy.dit.scan_layers=false"],
                           "--xla_gpu_enable_triton_gemm=false"),
    # The same with XLA's Triton GEMM fusions: last, for its compile may not end within the stage's time.
    "no_scan_dit": (["--set", "policy.backbone.scan_layers=false", "--set", "policy.dit.scan_layers=false"], ""),
}


def base_args(impl: str, tiles: str = "") -> list[str]:
    """train_step.py arguments of the two measured bases: "pallas" (with tiles) or "einsum"."""
    if impl == "pallas":
        if not tiles:
            raise ValueError("the pallas base needs its tiles")
        return ["--attn", "pallas", "--remat", "projections_and_flash",
                "--set", f"policy.backbone.attn_blocks=({tiles})", "--set", "policy.backbone.vision_attn_impl=cudnn",
                "--set", "policy.backbone.norm_impl=pallas"]
    if impl == "einsum":
        return ["--attn", "einsum", "--remat", "dots_with_no_batch_dims_and_attn_logits",
                "--set", "policy.backbone.attn_logits_dtype=bfloat16", "--set", "optim.cast_weights_once=true",
                "--set", "policy.backbone.vision_attn_impl=einsum", "--set", "policy.backbone.norm_impl=xla"]
    raise ValueError(f"base {impl!r}: expected 'pallas' or 'einsum'")


def pick_dit(rows: list[dict], max_rel_diff: float = 0.05) -> str | None:
    """The dit stage's fastest DiT attention at batch 1 among those that ran and whose actions are finite and
    within max_rel_diff (of the largest action) of the first attention's (reduce); None if none."""
    ok = [r for r in rows if r.get("batch") == 1 and "error" not in r and r.get("finite")
          and r["max_abs_diff"] <= max_rel_diff * r["max_abs"]]
    return min(ok, key=lambda r: r["p50_ms"])["attn"] if ok else None


def dit_export_args(picked: str, rows: list[dict]) -> list[str]:
    """The infer stage's options for the dit stage's pick: its attention (and block tiles) as --set, and where
    the row was compiled with XLA options ("ATTN+opts#i"), the export timed without and with them; a row of
    two-pass LayerNorms ("ATTN/two_pass") exports with them, any other row with one-pass LayerNorms."""
    row = parse_row(picked)
    args = ["--set", f"policy.dit.attn_impl={row.impl}"]
    if row.tiles:
        args += ["--set", f"policy.dit.block_tiles={row.tiles}"]
    args += ["--set", f"policy.dit.norm_two_pass={str(row.two_pass).lower()}"]
    opts = next((q.get("xla_opts") for q in rows if q.get("attn") == picked), None)
    if opts:
        args += ["--xla-opts", "", "--xla-opts", " ".join(f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                                                         for k, v in opts.items())]
    return args


def pick_tiles(rows: list[dict], max_rel_err: float) -> str | None:
    """Fastest matching Pallas row of bench/attention.py -> "q,k,q_bwd,k_bwd,warps,stages"."""
    ok = [r for r in rows if r.get("impl", "").startswith("pallas ") and "ms" in r
          and r.get("max_rel_err", float("inf")) < max_rel_err]
    return min(ok, key=lambda r: r["ms"])["impl"].split()[1] if ok else None


def _find(d, key):
    """The first value of `key` in a nested dict / list (the peer's JSON nests its result one level or two)."""
    if isinstance(d, dict):
        if key in d:
            return d[key]
        d = list(d.values())
    if isinstance(d, list):
        for x in d:
            v = _find(x, key)
            if v is not None:
                return v
    return None


def _run(cmd: list[str], limit: float, cwd: Path | None = None, xla_flags: str = "") -> dict:
    t0 = time.perf_counter()
    env = None
    if xla_flags:
        env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "") + " " + xla_flags).strip()}
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=max(limit, 1.0), cwd=cwd, env=env)
        res = {"rc": p.returncode, "stdout_tail": p.stdout[-3000:], "stderr_tail": p.stderr[-3000:]}
    except subprocess.TimeoutExpired:
        res = {"rc": None, "error": f"stopped at its limit of {limit:.0f} s"}
    res.update(command=shlex.join(cmd), wall_s=time.perf_counter() - t0)
    return res


def _failed(r: dict, what: str) -> str:
    """A stage's error: its last line of stderr, else the exit status."""
    last = [l for l in r.get("stderr_tail", "").splitlines() if l.strip()]
    return f"exit {r['rc']}, no {what}" + (f": {last[-1][:200]}" if last else "")


def _train(a, tmp: str, name: str, args: list[str], limit: float, xla_flags: str = "") -> dict:
    out = os.path.join(tmp, name + ".json")
    cmd = [sys.executable, str(HERE / "train_step.py"), "--config", a.config, "--batch", str(a.batch), "--no-matmul",
           "--timeout", str(int(max(limit - 15, 10))), *args, *shlex.split(a.train_args), "--json-out", out]
    res = _run(cmd, limit, xla_flags=xla_flags)
    if os.path.exists(out):
        rows = json.loads(Path(out).read_text())["rows"]
        res["row"] = {k: v for k, v in rows[0].items() if k not in ("flop_terms", "stderr_tail")}
        if "error" in rows[0]:
            res["error"] = rows[0]["error"]
    elif "error" not in res:
        res["error"] = _failed(res, "JSON")
    return res


def _variants(a, tmp: str, done: dict, tiles: str, left) -> dict:
    """Each variant's step on the faster base of this run's train stages (else --variant-base); the Pallas base
    with `tiles`, those of the train_pallas stage."""
    ran = {impl: done[f"train_{impl}"]["row"]["samples_per_s"] for impl in ("pallas", "einsum")
           if (done.get(f"train_{impl}") or {}).get("row", {}).get("samples_per_s")}
    base = max(ran, key=ran.get) if ran else a.variant_base
    r = {"base": base, "base_samples_per_s": ran.get(base), "runs": {}}
    for v in a.variant or list(VARIANTS):
        if left() < USUAL_S["variants"]:
            r["runs"][v] = {"skipped": f"{left():.0f} s left of the budget, {USUAL_S['variants']} s usual"}
            continue
        print(f"[suite] variant {v} on {base} ({left():.0f} s left)", file=sys.stderr, flush=True)
        args, flags = VARIANTS[v]
        r["runs"][v] = _train(a, tmp, f"variant_{v}", base_args(base, tiles) + args, left(), flags)
    return r


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--stages", default=",".join(DEFAULT_STAGES), help="comma list, run in the order above")
    p.add_argument("--variant", action="append", default=None, choices=sorted(VARIANTS),
                   help="variants stage: the options to try (repeat); default: all, in the order of VARIANTS")
    p.add_argument("--variant-base", default="pallas", choices=("pallas", "einsum"),
                   help="variants stage: the base when neither train stage ran in this run")
    p.add_argument("--tiles", action="append", default=None, help="Pallas tiles to try (repeat); default: " +
                   " ".join(TILES))
    p.add_argument("--max-rel-err", type=float, default=3e-2)
    p.add_argument("--peer-dir", help="folder of peer_torch_step.py and peer_torch_infer.py (peer stages skipped "
                   "without it)")
    p.add_argument("--attention-args", default="--iters 10", help="extra bench/attention.py arguments")
    p.add_argument("--train-args", default="--warmup 1 --steps 6", help="extra bench/train_step.py arguments")
    p.add_argument("--profile", action="store_true", help="train_pallas also traces 3 steps and keeps the kernel "
                   "breakdown (bench/train_step.py --profile; about 30 s more); infer traces the exported function "
                   "and the call (bench/infer.py --profile; a second compile)")
    p.add_argument("--dit-args", default="", help="extra bench/dit_sample.py arguments (e.g. \"--block-tiles "
                   "fc2_k_step=256\"): a block row with other tiles that wins is exported with them")
    p.add_argument("--infer-args", default="", help="extra bench/infer.py arguments (e.g. '--pack-inputs both')")
    p.add_argument("--budget-s", type=float, default=560.0, help="the whole run's seconds")
    p.add_argument("--json-out")
    a = p.parse_args(argv)
    stages = [s for s in a.stages.split(",") if s]
    bad = [s for s in stages if s not in STAGES]
    if bad:
        p.error(f"--stages: unknown {bad}; choose from {','.join(STAGES)}")
    stages = [s for s in STAGES if s in stages]
    t_start = time.perf_counter()
    left = lambda: a.budget_s - (time.perf_counter() - t_start)
    res = {"bench": "suite", "date": datetime.date.today().isoformat(), "config": a.config, "batch": a.batch,
           "command": "python bench/suite.py " + shlex.join(argv if argv is not None else sys.argv[1:]),
           "stages": {}}
    tiles = None  # the attention stage's pick
    dit_attn = None  # the dit stage's pick
    pallas_tiles = lambda: tiles or (a.tiles or TILES)[0]
    peer = Path(a.peer_dir).resolve() if a.peer_dir else None
    with tempfile.TemporaryDirectory() as tmp:
        for name in stages:
            if name == "peer_step" and peer is None:
                res["stages"][name] = {"skipped": "no --peer-dir"}
                continue
            if name == "train_pallas" and tiles is None and "attention" in stages:
                res["stages"][name] = {"skipped": "no Pallas tiles passed the attention stage"}
                continue
            if left() < USUAL_S[name]:
                res["stages"][name] = {"skipped": f"{left():.0f} s left of the budget, {USUAL_S[name]} s usual"}
                continue
            print(f"[suite] {name} ({left():.0f} s left)", file=sys.stderr, flush=True)
            if name == "attention":
                out = os.path.join(tmp, "attention.json")
                blocks = [x for t in (a.tiles or TILES) for x in ("--blocks", t)]
                r = _run([sys.executable, str(HERE / "attention.py"), *blocks, *shlex.split(a.attention_args),
                          "--json-out", out], left())
                if os.path.exists(out):
                    att = json.loads(Path(out).read_text())
                    r.update(rows=att["rows"], shape=att["shape"], device=att["device"], commit=att["commit"])
                    tiles = pick_tiles(att["rows"], a.max_rel_err)
                    r["picked_tiles"] = tiles
                elif "error" not in r:
                    r["error"] = _failed(r, "JSON")
            elif name == "train_pallas":
                t = pallas_tiles()
                r = _train(a, tmp, name, base_args("pallas", t) + (["--profile"] if a.profile else []), left())
                r["tiles"] = t
            elif name == "train_einsum":
                r = _train(a, tmp, name, base_args("einsum"), left())
            elif name == "variants":
                r = _variants(a, tmp, res["stages"], pallas_tiles(), left)
            elif name == "peer_step":
                out = os.path.join(tmp, "peer.json")
                r = _run([sys.executable, str(peer / "peer_torch_step.py"), "--batch", str(a.batch), "--compile",
                          "--optim-impl", "fused", "--grad-ckpt", "--json-out", out], left(), cwd=peer)
                if os.path.exists(out):
                    rec = json.loads(Path(out).read_text())
                    r.update(samples_per_s=_find(rec, "samples_per_s"), median_step_s=_find(rec, "median_step_s"),
                             peak_mem_gib=_find(rec, "peak_mem_gib"))
                if not r.get("samples_per_s"):
                    r.setdefault("error", _failed(r, "samples/s"))
            elif name == "dit":
                out = os.path.join(tmp, "dit.json")
                r = _run([sys.executable, str(HERE / "dit_sample.py"), "--config", a.config, "--batch", "1,4",
                          "--attn", "reduce,pallas,block", *shlex.split(a.dit_args), "--json-out", out], left())
                if os.path.exists(out):
                    r["results"] = json.loads(Path(out).read_text())["results"]
                    dit_attn = r["picked"] = pick_dit(r["results"])
                elif "error" not in r:
                    r["error"] = _failed(r, "JSON")
            else:  # infer
                out = os.path.join(tmp, "infer.json")
                cmd = [sys.executable, str(HERE / "infer.py"), "--config", a.config, "--batch", "1", "--iters", "30",
                       *(["--profile"] if a.profile else []), *shlex.split(a.infer_args), "--json-out", out]
                if peer is not None:
                    cmd += ["--peer", str(peer / "peer_torch_infer.py")]
                if dit_attn is not None:
                    cmd += dit_export_args(dit_attn, res["stages"]["dit"].get("results", []))
                r = _run(cmd, left())
                r["dit_attention"] = dit_attn or "export default"
                if os.path.exists(out):
                    inf = json.loads(Path(out).read_text())
                    r.update(results=inf["results"], peer=inf["peer"], export_s=inf["export_s"], load_s=inf["load_s"],
                             profiles=inf.get("profiles", {}))
                elif "error" not in r:
                    r["error"] = _failed(r, "JSON")
            res["stages"][name] = r
            res["total_s"] = time.perf_counter() - t_start
            if a.json_out:
                write_json(a.json_out, res)
    res["total_s"] = time.perf_counter() - t_start
    print_table(res)
    if a.json_out:
        write_json(a.json_out, res)
    runs = [*res["stages"].values(), *res["stages"].get("variants", {}).get("runs", {}).values()]
    return 0 if all("error" not in r for r in runs) else 1


def _train_figure(row: dict, peer_sps: float | None) -> str:
    mem = "-" if row["peak_mem_gib"] is None else f"{row['peak_mem_gib']:.1f}"
    fig = (f"{row['samples_per_s']:.1f} samples/s, step {row['step_s_median']:.4f} s, mem {mem} GiB, "
           f"compile {row['compile_s']:.0f} s")
    if peer_sps:
        fig += f", {row['samples_per_s'] / peer_sps:.2f}x the peer"
    return fig


def _outcome(r: dict) -> tuple[str, str]:
    """(status, its message) of a stage or a variant's run: skipped, error or ok."""
    if "skipped" in r:
        return "skipped", r["skipped"]
    return ("error", r["error"]) if "error" in r else ("ok", "")


def print_table(res: dict) -> None:
    st = res["stages"]
    peer_sps = (st.get("peer_step") or {}).get("samples_per_s")
    print(f"\nsuite: {res['config']} batch {res['batch']}, {res['total_s']:.0f} s")
    print(f"{'stage':<13} | {'status':<8} | figure")
    for name, r in st.items():
        status, fig = _outcome(r)
        if status == "ok" and name == "attention":
            ms = {row["impl"]: row.get("ms") for row in r["rows"]}
            fig = "; ".join(f"{k} {v:.2f} ms" for k, v in ms.items() if v is not None)
            fig += f"; picked {r['picked_tiles']}"
        elif status == "ok" and name.startswith("train"):
            fig = _train_figure(r["row"], peer_sps)
        elif status == "ok" and name == "peer_step":
            fig = f"{r['samples_per_s']:.1f} samples/s, step {r['median_step_s']:.4f} s"
        elif status == "ok" and name == "infer":
            fig = f"DiT {r.get('dit_attention', 'export default')}: " + "; ".join(
                f"{x['xla_opts'][:20] or 'default'} b{x['batch']}: call p50 {x['p50_ms']:.2f} ms, "
                f"fn {x['fn_p50_ms']:.2f}" for x in r["results"])
        elif status == "ok" and name == "dit":
            fig = "; ".join(f"b{x['batch']} {x['attn']} " + (f"{x['p50_ms']:.2f} ms" if "error" not in x else "failed")
                            for x in r["results"]) + f"; picked {r.get('picked')}"
        elif status == "ok" and name == "variants":
            base = r["base_samples_per_s"]
            fig = f"base {r['base']}" + (f" ({base:.1f} samples/s in this run)" if base else "")
        print(f"{name:<13} | {status:<8} | {str(fig)[:300]}")
        if status == "ok" and name == "variants":
            for v, vr in r["runs"].items():
                vs, vf = _outcome(vr)
                if vs == "ok":
                    vf = _train_figure(vr["row"], peer_sps)
                    if base:
                        vf += f", {vr['row']['samples_per_s'] / base:.3f}x the base"
                print(f"  {v:<20} | {vs:<8} | {str(vf)[:300]}")


if __name__ == "__main__":
    raise SystemExit(main())
