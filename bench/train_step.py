#!/usr/bin/env python3
"""Step-time benchmark of the real `train_step` (policy loss + AdamW) on random weights and data on device.

Sequence as the PyTorch peer: 256 image + `--prompt-len` (32) prompt tokens + FoV + cognition = 290 tokens.
Every configuration of the sweep runs in its own subprocess (clean peak-memory numbers; an OOM ends only that
row). Prints one table and writes JSON. MFU uses an analytic model-FLOP count printed term by term, against the
bf16 matmul rate measured in the same run with a large `jnp.dot`.

    python bench/train_step.py --config paligemma2_3b_224 --batch 8,16,32,64 --remat nothing_saveable \
        --attn einsum --json-out results.json
    python bench/train_step.py --config tiny --batch 2 --steps 2 --warmup 1     # CPU smoke test

With --profile and WH0_BENCH_HLO_DIR set, the traced executable's optimised HLO is also written there (gzip).
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import re
import statistics
import subprocess
import sys
import time

from _common import print_profile, profile_kernels, write_json


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--batch", default="64", help="comma list of per-step batch sizes")
    p.add_argument("--remat", default=None, help="comma list of backbone remat policies (default: the config's)")
    p.add_argument("--attn", default=None, help="comma list of attention implementations: einsum,einsum_head_major,cudnn,xla")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    p.add_argument("--prompt-len", type=int, default=32)
    p.add_argument("--steps", type=int, default=10, help="timed steps")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps after compilation")
    p.add_argument("--devices", type=int, default=1, help="devices in the mesh (all on fsdp)")
    p.add_argument("--json-out", default=None)
    p.add_argument("--no-matmul", action="store_true", help="skip the bf16 matmul-rate measurement")
    p.add_argument("--peak-tflops", type=float, default=None, help="use this peak instead of measuring")
    p.add_argument("--timeout", type=int, default=900, help="seconds per configuration")
    p.add_argument("--profile", action="store_true", help="trace 3 extra steps and print a kernel breakdown")
    p.add_argument("--one-matmul", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--one", default=None, help=argparse.SUPPRESS)  # internal: run one configuration (JSON)
    return p.parse_args(argv)


# ------------------------------------------------------------------------------------------------------------
# Analytic FLOPs
# ------------------------------------------------------------------------------------------------------------

def flop_terms(cfg, batch: int, prompt_len: int) -> dict[str, float]:
    """Model FLOPs per step, term by term (multiply-add = 2 FLOPs; backward = 2x forward)."""
    import jax

    from wh0_jax import policy
    from wh0_jax.paligemma import count_params

    pc = cfg.policy
    bb = pc.backbone
    shapes = jax.eval_shape(lambda: policy.init(pc, jax.random.PRNGKey(0)))
    n_vis = count_params(shapes["backbone"]["img"])
    n_proj = count_params(shapes["backbone"]["proj"])
    n_lm = count_params(shapes["backbone"]["llm"]) - bb.vocab_size * bb.width
    head = shapes["head"]
    # DiT params counted on the tokens they touch: blocks on all 18, adaLN / embedders of c, state and the
    # cognition feature on one, action embed and output layer on the 16 action tokens.
    per_token = {"blocks": None, "x_embed_1": pc.chunk, "x_embed_2": pc.chunk, "final": pc.chunk}
    dit_flops = 0.0
    for k, v in head.items():
        n = count_params(v)
        if k == "blocks":
            n_ada = count_params(v.get("adaLN", {}))
            dit_flops += 6.0 * (n - n_ada) * batch * pc.repeats * (pc.chunk + 2) + 6.0 * n_ada * batch * pc.repeats
        elif k in ("pos_embed", "uncond"):
            continue
        else:
            dit_flops += 6.0 * n * batch * pc.repeats * per_token.get(k, 1)
    n_fov = count_params(shapes.get("fov", {}))
    r = pc.repeats
    p_img = bb.num_patches
    seq = p_img + prompt_len + 2
    dit_tokens = pc.chunk + 2
    d = pc.dit
    train_vis = 1 if pc.freeze_vision else 3
    terms = {
        "lm_fwd_bwd (6 N_lm B L)": 6.0 * n_lm * batch * seq,
        "projector (6 N_proj B 256)": 6.0 * n_proj * batch * p_img,
        "fov mlp (6 N_fov B)": 6.0 * n_fov * batch,
        f"vision fwd ({2 * train_vis} N_vis B 256)": 2.0 * train_vis * n_vis * batch * p_img,
        "dit fwd_bwd (6 N x tokens touched, B R seqs)": dit_flops,
        "lm attention (12 B L^2 H hd layers)": 12.0 * batch * seq ** 2 * bb.heads * bb.head_dim * bb.depth,
        "vision attention": 4.0 * train_vis * batch * p_img ** 2 * bb.vision_width * bb.vision_depth,
        "dit attention": 12.0 * batch * r * dit_tokens ** 2 * d.width * d.depth,
    }
    return terms


# ------------------------------------------------------------------------------------------------------------
# One configuration (subprocess)
# ------------------------------------------------------------------------------------------------------------

def abstract_step(cfg, devices, batch_example: dict):
    """(jitted train_step, its abstract (state, batch) with their shardings, mesh) on a data x FSDP mesh of
    `devices`, from `init_state`'s shapes alone: nothing is allocated. batch_example: arrays or ShapeDtypeStructs."""
    import jax

    from wh0_jax import sharding
    from wh0_jax.train.step import init_state, jit_train_step, state_shardings

    mesh = sharding.make_mesh(1, -1, devices=devices)
    abstract = jax.eval_shape(lambda r: init_state(cfg, r), jax.random.PRNGKey(0))
    shard = state_shardings(mesh, abstract)
    step = jit_train_step(cfg, mesh, shard, batch_example)
    state = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shard)
    batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=sharding.batch_sharding(mesh, v.ndim))
             for k, v in batch_example.items()}
    return step, (state, batch), mesh


def run_one(spec: dict) -> dict:
    import jax
    import numpy as np

    cache = os.environ.get("WH0_COMPILE_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "wh0_jax_xla"))
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

    from wh0_jax import configs, policy, sharding
    from wh0_jax.train.step import create_state

    cfg = configs.get(spec["config"])
    upd = {"data.batch_size": spec["batch"], "data.prompt_len": spec["prompt_len"]}
    if spec.get("remat"):
        upd["policy.backbone.remat_policy"] = spec["remat"]
    if spec.get("attn"):
        upd["policy.backbone.attn_impl"] = spec["attn"]
        if spec["attn"] in ("cudnn", "xla"):  # the fused kernels cannot apply Gemma2's soft-cap: flagged in the row
            upd["policy.backbone.attn_softcap"] = None
    # The --set values as typed: override parses them as the CLI does (a Literal option such as "none" stays a
    # string, quotes keep one); the row records the values the config took.
    upd.update(spec.get("set", {}))
    cfg = configs.override(cfg, upd)
    tree, as_set = configs.to_dict(cfg), {}
    for key in spec.get("set", {}):
        node = tree
        for part in key.split("."):
            node = node[part]
        as_set[key] = node
    devices = jax.devices()[:spec["devices"]]
    rng = jax.random.PRNGKey(0)
    batch_np = jax.device_get(policy.example_batch(cfg.policy, cfg.data.batch_size, jax.random.PRNGKey(1),
                                                   prompt_len=cfg.data.prompt_len))
    # Compile from abstract values before any state exists: the autotuner then has the whole card.
    step, abstract_args, mesh = abstract_step(cfg, devices, batch_np)
    t0 = time.perf_counter()
    lowered = step.lower(*abstract_args)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    state, _ = create_state(cfg, mesh, rng)
    batch = sharding.global_batch(mesh, batch_np)
    mem = compiled.memory_analysis()
    mem = {k: getattr(mem, k) / 2 ** 30 for k in ("argument_size_in_bytes", "output_size_in_bytes",
                                                  "alias_size_in_bytes", "temp_size_in_bytes")
           if mem is not None and hasattr(mem, k)}
    print("MEMORY " + json.dumps(mem), file=sys.stderr, flush=True)
    for _ in range(spec["warmup"]):
        state, m = compiled(state, batch)
    jax.block_until_ready(state)
    times = []
    for _ in range(spec["steps"]):
        t0 = time.perf_counter()
        state, m = compiled(state, batch)
        jax.block_until_ready((state, m))
        times.append(time.perf_counter() - t0)
    loss = float(m["loss"])
    tag = f"train_b{spec['batch']}_{spec.get('attn') or 'default'}_{spec.get('remat') or 'default'}"
    breakdown = profile_breakdown(lowered, compiled, state, batch, tag=tag) if spec.get("profile") else None
    stats = devices[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    med = statistics.median(times)
    q = np.quantile(times, [0.1, 0.9])
    terms = flop_terms(cfg, spec["batch"], spec["prompt_len"])
    return {
        **{k: spec[k] for k in ("config", "batch", "devices")},
        "remat": cfg.policy.backbone.remat_policy, "attn": cfg.policy.backbone.attn_impl,
        "softcap_applied": cfg.policy.backbone.attn_softcap is not None,
        "set": as_set, "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "step_s_median": med, "step_s_p10": float(q[0]), "step_s_p90": float(q[1]),
        "samples_per_s": spec["batch"] / med, "samples_per_s_per_device": spec["batch"] / med / spec["devices"],
        "peak_mem_gib": None if peak is None else peak / 2 ** 30, "compile_s": compile_s, "loss": loss,
        "xla_memory_gib": mem, "profile": breakdown,
        "model_flops": sum(terms.values()), "flop_terms": terms,
        "device": devices[0].device_kind, "platform": devices[0].platform, "jax": jax.__version__,
    }


# Traced without CUDA-graph command buffers: a kernel replayed inside one carries no HLO instruction in the trace,
# so it could not be given a model scope. The timed rows keep the default (command buffers on).
TRACE_OPTIONS = {"xla_gpu_enable_command_buffer": ""}


def profile_breakdown(lowered, compiled, state, batch, steps: int = 3, top: int = 30, tag: str = "train") -> dict:
    """Device time per kernel over `steps` traced steps, grouped by kind, by model scope and by HLO instruction.

    On a GPU the traced executable is the same lowering compiled with `TRACE_OPTIONS` (every kernel attributed);
    its wall time per step is in the result beside the timed one, so the cost of the difference is visible.
    """
    import jax

    traced, options = compiled, "default"
    if jax.devices()[0].platform == "gpu":
        try:
            traced, options = lowered.compile(compiler_options=TRACE_OPTIONS), json.dumps(TRACE_OPTIONS)
        except Exception as e:  # an XLA without the option: trace the timed executable (scopes partly unknown)
            options = f"default ({type(e).__name__}: {str(e)[:200]})"
    box = {"state": state}

    def one():
        box["state"], m = traced(box["state"], batch)
        jax.block_until_ready((box["state"], m))

    pr = profile_kernels(one, steps=steps, top=top, hlo_text=traced.as_text(), tag=tag)
    pr["compiler_options"] = options
    return pr


# Dense bf16 tensor-core peak from the vendors' datasheets (TFLOP/s, no sparsity), by `device_kind` prefix.
DATASHEET_BF16_TFLOPS = {
    "NVIDIA H100 80GB HBM3": 989.4,  # H100 SXM
    "NVIDIA H100 PCIe": 756.0,
    "NVIDIA H100 NVL": 835.0,
    "NVIDIA H200": 989.4,
    "NVIDIA A100": 312.0,
}


def datasheet_tflops(device_kind: str) -> float | None:
    for k, v in DATASHEET_BF16_TFLOPS.items():
        if device_kind.startswith(k):
            return v
    return None


def matmul_tflops(n: int = 8192, chain: int = 32, reps: int = 5) -> float | None:
    """Sustained bf16 matmul rate of device 0: `chain` dependent n^3 products in one program, best of `reps`.

    One product per dispatch times launch gaps and the clock ramp with it; a chain inside one jit keeps the
    card busy for about `chain` x 1.4 ms (n = 8192) per measurement, after a warm-up of the same length.
    """
    import jax
    import jax.numpy as jnp

    if jax.devices()[0].platform == "cpu":
        return None
    x = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.bfloat16)
    # Scaled so that repeated products keep unit variance (no overflow to inf, which would change the work).
    w = (jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32) / n ** 0.5).astype(jnp.bfloat16)

    @jax.jit
    def f(x, w):
        return jax.lax.fori_loop(0, chain, lambda _, y: y @ w, x)

    f(x, w).block_until_ready()
    f(x, w).block_until_ready()
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(x, w).block_until_ready()
        ts.append(time.perf_counter() - t0)
    return 2 * n ** 3 * chain / min(ts) / 1e12


def device_peak() -> dict:
    """The device's datasheet bf16 peak and its measured sustained matmul rate (None on CPU)."""
    import jax

    kind = jax.devices()[0].device_kind
    return {"device_kind": kind, "datasheet_tflops": datasheet_tflops(kind), "matmul_tflops": matmul_tflops()}


# ------------------------------------------------------------------------------------------------------------
# Driver
# ------------------------------------------------------------------------------------------------------------

def main(argv=None):
    a = parse(argv)
    if a.one is not None:
        print("RESULT " + json.dumps(run_one(json.loads(a.one))), flush=True)
        return 0
    if a.one_matmul:
        print("RESULT " + json.dumps(device_peak()), flush=True)
        return 0
    sets = dict(kv.split("=", 1) for kv in a.set)
    batches = [int(x) for x in a.batch.split(",")]
    remats = a.remat.split(",") if a.remat else [None]
    attns = a.attn.split(",") if a.attn else [None]
    dev = {"device_kind": None, "datasheet_tflops": None, "matmul_tflops": None}
    if not a.no_matmul:
        # In a subprocess: a JAX client in this process would hold most of the card during the sweep.
        out = subprocess.run([sys.executable, __file__, "--one-matmul"], capture_output=True, text=True)
        lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
        dev = json.loads(lines[-1][7:]) if lines else dev
    # MFU's denominator: --peak-tflops, else the datasheet's dense bf16 peak, else the measured matmul rate.
    peak = a.peak_tflops or dev["datasheet_tflops"] or dev["matmul_tflops"]
    peak_src = "given" if a.peak_tflops else "datasheet" if dev["datasheet_tflops"] else "measured matmul"
    from wh0_jax.train.cli import GPU_MEM_FRACTION

    rows = []
    for remat, attn, batch in itertools.product(remats, attns, batches):
        spec = dict(config=a.config, batch=batch, remat=remat, attn=attn, prompt_len=a.prompt_len,
                    steps=a.steps, warmup=a.warmup, devices=a.devices, set=sets, profile=a.profile)
        t0 = time.perf_counter()
        # The default allocator takes 75% of the card; a training step wants nearly all of it (`wh0 train`'s share).
        env = {"XLA_PYTHON_CLIENT_MEM_FRACTION": GPU_MEM_FRACTION, **os.environ}
        try:
            out = subprocess.run([sys.executable, __file__, "--one", json.dumps(spec)], capture_output=True,
                                 text=True, timeout=a.timeout, env=env)
            lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
            if lines:
                row = json.loads(lines[-1][7:])
                row["xla_remat"] = remat_note(out.stderr)
            else:
                err = out.stderr.strip().splitlines()
                oom = any("RESOURCE_EXHAUSTED" in l or "out of memory" in l.lower() for l in err)
                row = {**spec, "error": "OOM" if oom else (err[-1] if err else f"exit {out.returncode}"),
                       "stderr_tail": "\n".join(err[-25:])}
        except subprocess.TimeoutExpired:
            row = {**spec, "error": f"timeout after {a.timeout}s"}
        row["wall_s"] = time.perf_counter() - t0
        if "model_flops" in row and "step_s_median" in row:
            achieved = row["model_flops"] / row["step_s_median"] / 1e12
            row["model_tflops"] = achieved
            if peak:
                row["peak_tflops"], row["peak_source"] = peak, peak_src
                row["mfu"] = achieved / peak
            if dev["matmul_tflops"]:
                row["of_matmul_rate"] = achieved / dev["matmul_tflops"]
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "flop_terms"}), file=sys.stderr, flush=True)
    print_table(rows, peak, peak_src, dev)
    for r in rows:
        if isinstance(r.get("profile"), dict):
            print_profile(r["profile"], f"kernel time per step, batch {r['batch']} {r['remat']} {r['attn']}")
    if a.json_out:
        write_json(a.json_out, {"device": dev, "peak_tflops": peak, "peak_source": peak_src, "rows": rows},
                   indent=2)
    return 0 if all("error" not in r for r in rows) else 1


def remat_note(stderr: str) -> str | None:
    """XLA's rematerialisation report in a compile's log (its HLO rematerialisation pass clones instructions when
    the program's peak is over the compile's memory limit, and says how far it got), or None when it did not run."""
    hits = [l.strip() for l in stderr.splitlines() if "hlo_rematerialization" in l or "by rematerialization" in l]
    return re.sub(r"^\S+ \S+\s+\d+ \S+\] ", "", hits[-1])[:300] if hits else None


def print_table(rows, peak, peak_src, dev):
    ok = [r for r in rows if "flop_terms" in r]
    if ok:
        print("\nmodel FLOPs per step, term by term (first row):")
        for k, v in ok[0]["flop_terms"].items():
            print(f"  {k:<40} {v:.4g}")
        print(f"  {'total':<40} {ok[0]['model_flops']:.4g}")
    if dev.get("device_kind"):
        print(f"\ndevice: {dev['device_kind']}; datasheet bf16 peak: {dev['datasheet_tflops'] or 'unknown'} TFLOP/s; "
              f"sustained bf16 matmul measured: {dev['matmul_tflops'] or 0:.1f} TFLOP/s")
    print(f"MFU against {peak:.1f} TFLOP/s ({peak_src})" if peak else "MFU: no peak (--no-matmul)")
    hdr = ["batch", "remat", "attn", "softcap", "step_med_s", "p10", "p90", "samples/s", "TFLOP/s", "MFU", "mem_GiB", "compile_s"]
    print(" | ".join(f"{h:>11}" for h in hdr))
    for r in rows:
        if "error" in r:
            print(f"{r['batch']:>11} | {str(r.get('remat')):>11} | {str(r.get('attn')):>11} | error: {r['error']}")
            continue
        vals = [r["batch"], r["remat"], r["attn"], r["softcap_applied"], f"{r['step_s_median']:.4f}",
                f"{r['step_s_p10']:.4f}", f"{r['step_s_p90']:.4f}", f"{r['samples_per_s']:.1f}",
                f"{r['model_tflops']:.1f}" if "model_tflops" in r else "-", f"{r['mfu']:.1%}" if "mfu" in r else "-",
                f"{r['peak_mem_gib']:.1f}" if r["peak_mem_gib"] is not None else "-", f"{r['compile_s']:.1f}"]
        print(" | ".join(f"{str(v):>11}" for v in vals))
    for r in rows:
        if r.get("xla_remat"):
            print(f"batch {r['batch']}, {r['remat']}: XLA rematerialised in the compile: {r['xla_remat']}")


if __name__ == "__main__":
    sys.exit(main())
