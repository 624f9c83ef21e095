"""Inference latency of the exported policy: one call = camera image in -> 16 physical actions out, warm.

    python bench/infer.py [--config paligemma2_3b_224] [--run RUN_DIR] [--batch 1,4] [--iters 30]
                          [--params-dtype compute] [--peer PATH [--peer-args "--compile"]...] [--json-out FILE]
                          [--xla-opts "" --xla-opts "xla_gpu_graph_min_graph_size=1" ...] [--profile]
                          [--layout unstacked+packed,stacked,unstacked,stacked+packed]
                          [--config-variant "policy.dit.attn_impl=einsum" ...] [--pack-inputs off|on|both]
                          [--rounds N]

Exports the policy (random init of --config unless --run is given) to a temporary `.wh0`, loads it as the robot PC
would (`wh0_jax.infer.load`, hash check included) and times, per batch size: the whole call (centre crop + resize
of a 480x640 frame, tokenisation, state normalisation, the exported sample, un-normalisation; batch 1 with the
grasp prior), the exported function alone on preprocessed inputs ("fn") and the preprocessing alone ("pre");
p50 / p90 over --iters calls after warm-up. With more than one export or variant, all are loaded first and timed
in --rounds rounds (default 2), the order reversed every other round: timed one after the other, the second of two
exports came out 0.8-1.5 ms slower at batch 1 on an H100, whichever of the two it was (bench/RESULTS.md).
With --peer, the PyTorch peer script (peer_torch_infer.py) runs first in a child process of this run on the same
device (before JAX takes the card), once per --peer-args, and the table gives ours / peer.
Each --xla-opts (space-separated XLA options, e.g. command buffers) loads the artifact once more with them
(`load(..., compiler_options=...)`) and times it again: one row per variant and batch size. Each --layout is one
export (the param layout of `export_policy(..., unstack=..., pack=...)`), timed with every variant; each
--config-variant is one more export per layout, of the same random params under those config overrides (the DiT's
attention is the export's default, `export.DIT_ATTN`, unless a variant sets policy.dit.attn_impl). --fused both
loads each variant once more without the artifact's fused CUDA functions (`load(..., fused=False)`, rows "portable"),
--fused all also once with the fused function of the symbolic batch only (rows "symbolic"; `--fused-batches B,...`
has the export write fixed-batch fused functions); a row's "function" says which function served it, and its
"max_abs_diff" how far its first call's actions (the same inputs and key in every loaded policy) are from those of
the export's first row.
--profile traces the exported function of each variant at the first batch size (`jax.profiler`), then the whole call,
and prints their GPU kernel time by kind and their top kernels; with WH0_BENCH_HLO_DIR set, the optimised HLO and
the kernels of one traced call are written there (gzip).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import device, header, percentile, rounds_order, times, write_json  # noqa: E402


def _pct(ts, q) -> float:
    """The q-quantile of wall seconds ts, in ms."""
    return 1000 * percentile(ts, q)


def run_peer(path: str, batches: str, iters: int, extra: str, timeout: float) -> dict:
    """The peer script in a child process -> {"args", "results" [per batch] | "error"}."""
    fd, out = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    cmd = [sys.executable, path, "--batch", batches, "--iters", str(iters), "--json-out", out] + shlex.split(extra)
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        if r.returncode != 0:
            return {"args": extra, "error": f"exit {r.returncode}: {r.stderr[-1500:]}"}
        with open(out) as f:
            res = json.load(f)
        return {"args": extra, "results": res, "wall_s": time.perf_counter() - t0}
    except subprocess.TimeoutExpired:
        return {"args": extra, "error": f"timed out after {timeout:.0f} s"}
    except (OSError, json.JSONDecodeError) as e:
        return {"args": extra, "error": f"{type(e).__name__}: {e}"}
    finally:
        if os.path.exists(out):
            os.remove(out)


def _inputs(b: int, h: int, w: int):
    """A call's inputs for b robots: camera frames [h, w, 3] uint8, instructions, FoV, hand states."""
    rng = np.random.default_rng(b)
    images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(b)]
    return (images, ["pick up the red cup and put it in the bowl"] * b, np.full((b, 2), 1.1),
            rng.normal(0, 0.3, (b, 51)).astype(np.float32))


class _Timed:
    """One loaded policy's calls at each batch size: its first call (the compile), then the wall times of its
    timed calls, gathered over one or more rounds. `tag` names it in the output; `meta` goes into each of its rows
    (the export's layout and config variant, the XLA-option variant, packed inputs, arguments a call)."""

    def __init__(self, pol, batches, h: int, w: int, warmup: int, tag: str, hlo_tag: str, meta: dict):
        self.pol, self.tag, self.hlo_tag, self.meta = pol, tag, hlo_tag, meta
        self.samples, self.first, self.outs, self.calls, self.function = {}, {}, {}, {}, {}
        key = np.array([0, 1], np.uint32)
        for b in batches:
            images, instr, fov, state = _inputs(b, h, w)
            if b == 1:
                call = lambda i=images, t=instr, f=fov, s=state: pol(i[0], t[0], f[0], s[0], "right")
            else:
                call = lambda i=images, t=instr, f=fov, s=state: pol.batch(i, t, f, s, "right")
            pre = lambda i=images, t=instr, f=fov, s=state: pol.preprocess(i, t, f, s, "right")
            t0 = time.perf_counter()
            self.outs[b] = call()
            self.first[b] = time.perf_counter() - t0
            obs = pre()
            fn = lambda o=obs: pol.sample_normalized(o, key)
            fn()
            self.function[b] = pol.last_info.get("function")  # which of the artifact's functions served batch b
            for _ in range(warmup):
                call()
            self.calls[b] = (call, pre, fn)
            self.samples[b] = ([], [], [])

    def round(self, b: int, iters: int) -> None:
        """iters more timed calls at batch b: the whole call, the preprocessing alone, the function alone."""
        for f, ts in zip(self.calls[b], self.samples[b]):
            ts += times(f, iters)

    def row(self, b: int) -> dict:
        ts, ps, fs = self.samples[b]
        out = self.outs[b]
        return {"batch": b, "p50_ms": _pct(ts, 0.5), "p90_ms": _pct(ts, 0.9), "fn_p50_ms": _pct(fs, 0.5),
                "fn_p90_ms": _pct(fs, 0.9), "pre_p50_ms": _pct(ps, 0.5), "first_call_s": self.first[b],
                "finite": bool(np.isfinite(out).all()), "out_shape": list(np.shape(out)), "timed_calls": len(ts),
                "function": self.function[b], **self.meta}


def _profile_fn(pol, b: int, h: int, w: int, tag: str = "infer") -> dict:
    """Kernel breakdown of the exported function alone (preprocessed inputs of batch b), printed and returned."""
    from _common import print_profile, profile_kernels

    obs = pol.preprocess(*_inputs(b, h, w), "right")
    key = np.array([0, 1], np.uint32)
    pol.sample_normalized(obs, key)  # compiled (and cached) for this batch size
    t0 = time.perf_counter()
    try:  # the optimised HLO of what runs, for the model scopes: the same compile, read back from the cache
        hlo = pol.fn_for(b).lower(pol._params, *pol._pack_obs(obs, key)).compile().as_text()
    except Exception as e:  # the breakdown by kernel kind stands without it
        print(f"optimised HLO not read back ({type(e).__name__}: {str(e)[:200]}): no model scopes", flush=True)
        hlo = None
    hlo_s = time.perf_counter() - t0
    pr = profile_kernels(lambda: np.asarray(pol.sample_normalized(obs, key)), steps=5, hlo_text=hlo,
                         tag=tag)
    pr["hlo_read_back_s"] = hlo_s
    print_profile(pr, f"exported sample, batch {b} (HLO read back in {hlo_s:.1f} s)")
    # The whole call too (preprocessing, the resize and the copies to and from the device, the prior): what it
    # adds to the function on the device, and the wall time the device waits on the host.
    images, instr, fov, state = _inputs(b, h, w)
    call = ((lambda: pol(images[0], instr[0], fov[0], state[0], "right")) if b == 1 else
            (lambda: pol.batch(images, instr, fov, state, "right")))
    pr["call"] = profile_kernels(call, steps=5, hlo_text=hlo, tag=tag + "_call", write_hlo=False)
    print_profile(pr["call"], f"whole call, batch {b}")
    return pr


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224", help="config of the random-init export")
    p.add_argument("--run", help="export this run directory instead of a random init")
    p.add_argument("--batch", default="1,4")
    p.add_argument("--iters", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--params-dtype", default="compute", choices=["stored", "compute"])
    p.add_argument("--image-hw", default="480,640", help="camera frame size fed to the call")
    p.add_argument("--peer", help="path of peer_torch_infer.py: run it first, in a child process of this run")
    p.add_argument("--peer-args", action="append", default=None,
                   help="extra peer arguments, one peer run per use (default: one run, no extra arguments)")
    p.add_argument("--peer-timeout", type=float, default=240.0)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override of the random-init export (e.g. policy.backbone.fuse_projections=true)")
    p.add_argument("--host-resize", action="store_true",
                   help="resize the crop on the host (OpenCV) even when jax has an accelerator")
    p.add_argument("--xla-opts", action="append", default=None, metavar="'K=V [K=V ...]'",
                   help="XLA compiler options of the loaded policy, e.g. xla_gpu_graph_min_graph_size=1; repeat "
                        "for variants, each timed in turn (\"\" for the defaults)")
    p.add_argument("--pack-inputs", default="off", choices=("off", "on", "both"),
                   help="load with `pack_inputs` (the small param leaves packed: fewer arguments a call; the obs "
                        "travel as one array either way); both: each XLA-option variant once without, once with")
    p.add_argument("--fused", default="on", choices=("on", "off", "both", "all"),
                   help="on (the default, as `load` does): calls run the artifact's fused CUDA functions where this "
                        "machine can (`runtime.fused_choice`); off: the portable function only (`load(..., "
                        "fused=False)`); both: each XLA-option variant once with, once without them; all: as both, "
                        "and once more with the fused function of the symbolic batch only (`load(..., "
                        "fused_static=False)`, rows \"symbolic\")")
    p.add_argument("--fused-batches", default=None, metavar="B[,B...]",
                   help="batch sizes the export also writes fixed-batch fused functions for (`export_policy(..., "
                        "fused_batches=...)`; default: the export's, `export.FUSED_BATCHES`); 'none' for none")
    p.add_argument("--profile", action="store_true",
                   help="trace the exported function at the first batch size and print its kernel breakdown (by "
                        "model scope too: its optimised HLO is read back through the compilation cache)")
    p.add_argument("--compile-cache", default=None,
                   help="jax persistent compilation cache directory (default none, so 'first call' is a full "
                        "compile; --profile without it uses a temporary one)")
    p.add_argument("--layout", default="unstacked+packed",
                   help="comma list of param layouts to export and time in turn: stacked (the layer stacks as "
                        "trained), unstacked (each layer's weights their own arrays: export's unstack), and either "
                        "with '+packed' (q|k|v and gate|up kernels packed: export's pack); default: the export's")
    p.add_argument("--config-variant", action="append", default=[], metavar="'KEY=VALUE [KEY=VALUE ...]'",
                   help="(repeat) one more export per layout with these config overrides on top of --set (random "
                        "init only: the same params), e.g. 'policy.dit.attn_impl=einsum'; timed like the others")
    p.add_argument("--rounds", type=int, default=None,
                   help="timed rounds (default: 2 when more than one export or variant is timed, else 1). With 2 or "
                        "more, every export and variant is loaded first and all stay on the device; each round "
                        "times each of them --iters/rounds calls per batch size, the order reversed every other "
                        "round, so that the machine's drift and the cost of going first fall on each alike. 1: each "
                        "is loaded, timed and freed in turn (the least device memory)")
    p.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    if a.rounds is not None and a.rounds < 1:
        p.error(f"--rounds {a.rounds}: expected 1 or more")
    if a.config_variant and a.run:
        p.error("--config-variant changes the model's config: only with a random init (no --run)")
    cvariants = [""] + [v.strip() for v in a.config_variant if v.strip()]
    layouts = [x.strip() for x in a.layout.split(",") if x.strip()]
    known = {"stacked", "unstacked", "stacked+packed", "unstacked+packed"}
    if not layouts or set(layouts) - known:
        p.error(f"--layout {a.layout!r}: expected a comma list of {sorted(known)}")
    from wh0_jax.infer.runtime import parse_compiler_options

    packs = {"off": [False], "on": [True], "both": [False, True]}[a.pack_inputs]
    fuses = {"on": [None], "off": [False], "both": [None, False], "all": [None, "symbolic", False]}[a.fused]
    from wh0_jax.infer import export as ex

    fused_batches = None
    if a.fused_batches is not None:
        try:
            fused_batches = ex.parse_fused_batches(a.fused_batches)
        except ValueError:
            p.error(f"--fused-batches {a.fused_batches!r}: expected a comma list of batch sizes or 'none'")
    variants = [(" ".join(x for x in (v, "packed-inputs" if pk else "",
                                      {False: "portable", "symbolic": "symbolic"}.get(fz, "")) if x),
                 parse_compiler_options(v.split()), pk, fz)
                for v in (a.xla_opts or [""]) for pk in packs for fz in fuses]
    batches = [int(b) for b in a.batch.split(",") if b.strip()]
    t_start = time.perf_counter()

    peers = []
    if a.peer:  # before jax initialises the device, so both see the whole card
        for extra in a.peer_args or [""]:
            print(f"peer: {a.peer} {extra}".rstrip(), flush=True)
            peers.append(run_peer(a.peer, a.batch, a.iters, extra, a.peer_timeout))
            print(json.dumps(peers[-1])[:600], flush=True)

    import jax

    from wh0_jax.infer import load
    from wh0_jax.infer.runtime import use_compile_cache

    cache = a.compile_cache or (tempfile.mkdtemp(prefix="wh0_bench_cc_") if a.profile else None)
    if cache:  # before the export's first compile, so that every compile of this process goes through it
        use_compile_cache(cache)

    tmp = tempfile.mkdtemp(prefix="wh0_bench_infer_")
    h, w = (int(x) for x in a.image_hw.split(","))
    plan = [(lay, cv) for lay in layouts for cv in cvariants]
    rounds = a.rounds or (2 if len(plan) * len(variants) > 1 else 1)
    per_round = max(1, -(-a.iters // rounds))
    rows, profiles, exports, timed = [], {}, {}, []  # timed: the loaded _Timed policies of the rounds
    load_s = export_s = size_mb = m = None

    def partial():  # what is measured so far (a temp file, then a rename): a run stopped from outside keeps it
        if a.json_out:
            write_json(a.json_out, {"bench": "infer", "partial": True, "device": device(), "results": rows,
                                    "exports": exports, "profiles": profiles, "peer": peers, "rounds": rounds})

    refs = {}  # export -> {batch: the first call's actions of its first finished variant}

    def finish(t):  # one loaded policy's rows (and profile) from its samples
        ref = refs.setdefault((t.meta["layout"], t.meta["config_variant"]), dict(t.outs))
        for b in batches:
            # each loaded policy's first call at b has the same inputs and key: its actions against the first's
            diff = float(np.abs(np.asarray(t.outs[b], np.float64) - np.asarray(ref[b], np.float64)).max())
            r = {**t.row(b), "rounds": rounds, "max_abs_diff": diff}
            rows.append(r)
            print(f"{t.tag or 'default'} batch {b}: call p50 {r['p50_ms']:.2f} ms, p90 {r['p90_ms']:.2f}; fn p50 "
                  f"{r['fn_p50_ms']:.2f}; pre p50 {r['pre_p50_ms']:.2f}; first call {r['first_call_s']:.1f} s "
                  f"({r['timed_calls']} calls; function {r['function']}; actions within {diff:.3g} of the "
                  f"export's first row, largest {float(np.abs(ref[b]).max()):.3g})", flush=True)
        if a.profile:
            profiles[t.tag or "default"] = _profile_fn(t.pol, batches[0], h, w, t.hlo_tag)

    for i, (layout, cv) in enumerate(plan):
        path = os.path.join(tmp, f"policy{i}.wh0")
        t0 = time.perf_counter()
        unstack, pack = layout.startswith("unstacked"), layout.endswith("+packed")
        name = f"{layout} {cv}".strip()  # the export's name in rows, profiles and `exports`
        if a.run:
            m = ex.export_run(a.run, path, params_dtype=a.params_dtype, unstack=unstack, pack=pack,
                              **({} if fused_batches is None else {"fused_batches": fused_batches}))
        else:
            from wh0_jax import configs

            sets = dict(kv.split("=", 1) for kv in a.set + cv.split())
            cfg = configs.override(configs.get(a.config), sets)
            # a variant that names the DiT's attention gets it (None: the config's); the others the export's default
            dit_attn = None if "policy.dit.attn_impl" in sets else ex.DIT_ATTN
            # one that names the DiT's LayerNorm formula gets it, one-pass included (None: the export's choice)
            two_pass = cfg.policy.dit.norm_two_pass if "policy.dit.norm_two_pass" in sets else None
            m = ex.export_random(cfg, path, params_dtype=a.params_dtype, unstack=unstack, pack=pack,
                                 dit_attn=dit_attn, dit_norm_two_pass=two_pass,
                                 **({} if fused_batches is None else {"fused_batches": fused_batches}))
        export_s = time.perf_counter() - t0
        size_mb = os.path.getsize(path) / 2 ** 20
        print(f"exported {m['config']} ({m['param_count']:,} params, {size_mb:.0f} MiB, {name}) in "
              f"{export_s:.1f} s", flush=True)
        exports[name] = {"export_s": export_s, "artifact_mib": size_mb, "dit_attention": m["dit_attention"],
                         "dit_norm": m["dit_norm"], "fused": m.get("fused")}
        load_s = None
        for vname, opts, pk, fz in variants:
            t0 = time.perf_counter()
            pol = load(path, compiler_options=opts, verify=load_s is None, pack_inputs=pk,  # hash checked once
                       fused=None if fz == "symbolic" else fz, fused_static=fz != "symbolic")
            jax.block_until_ready(pol._params)
            if load_s is None:
                load_s = time.perf_counter() - t0
                exports[name]["load_s"] = load_s
                exports[name]["param_leaves"] = len(pol._plan["leaves"]) if pk else len(pol._params)
                print(f"artifact load (hash check + device put) {load_s:.2f} s, {exports[name]['param_leaves']} "
                      f"param leaves", flush=True)
            if a.host_resize:
                pol.resize_on_device = False
            resize_on_device = bool(pol.resize_on_device)
            tag = vname if len(layouts) == 1 and len(cvariants) == 1 else f"{name} {vname}".strip()
            hlo_tag = f"infer_b{batches[0]}_{name}_{vname or 'default'}"  # a file name by `save_hlo`
            t = _Timed(pol, batches, h, w, a.warmup, tag, hlo_tag,
                       {"xla_opts": vname, "layout": layout, "config_variant": cv, "pack_inputs": pk,
                        "call_args": len(pol._params)})
            if rounds == 1:  # timed now, then freed before the next is loaded
                for b in batches:
                    t.round(b, per_round)
                finish(t)
                del pol, t  # its device buffers go before the next variant's
            else:
                timed.append(t)
        os.remove(path)
        partial()
    for r, order in enumerate(rounds_order(len(timed), rounds) if timed else []):
        print(f"round {r + 1} of {rounds}: {per_round} calls each, order "
              f"{', '.join(timed[j].tag or 'default' for j in order)}", flush=True)
        for j in order:
            for b in batches:
                timed[j].round(b, per_round)
    for t in timed:
        finish(t)
    timed.clear()
    partial()

    peer_p50 = {}
    for pr in peers:
        for r in pr.get("results", []):
            peer_p50.setdefault(r["batch"], []).append((pr["args"], r["p50_ms"], r["p90_ms"]))
    print()
    print(f"{'export':<16} | {'variant':<24} | {'batch':>5} | {'call p50 ms':>11} | {'call p90 ms':>11} | "
          f"{'fn p50 ms':>9} | {'pre p50 ms':>10} | {'first call s':>12} | peer")
    print("-" * 136)
    for r in rows:
        peer = "; ".join(f"{args or 'default'}: p50 {p50:.1f} ms ({p50 / r['p50_ms']:.2f}x ours)"
                         for args, p50, _ in peer_p50.get(r["batch"], []))
        export_name = f"{r['layout']} {r['config_variant']}".strip()
        print(f"{export_name:<16} | {(r['xla_opts'] or 'default')[:24]:<24} | {r['batch']:>5} | "
              f"{r['p50_ms']:>11.2f} | {r['p90_ms']:>11.2f} | {r['fn_p50_ms']:>9.2f} | {r['pre_p50_ms']:>10.2f} | "
              f"{r['first_call_s']:>12.1f} | {peer or '-'}")
    for pr in peers:
        if "error" in pr:
            print(f"peer {pr['args'] or 'default'}: {pr['error'][-400:]}")
    res = {**header("infer", "infer.py", argv), "config": m["config"], "origin": m["origin"], "params_dtype": a.params_dtype,
           "param_count": m["param_count"], "platforms": m["platforms"], "artifact_mib": size_mb,
           "export_s": export_s, "load_s": load_s, "image_hw": [h, w], "iters": a.iters, "rounds": rounds,
           "results": rows,
           "overrides": a.set, "compile_cache": bool(a.compile_cache), "resize_on_device": resize_on_device,
           "peer": peers, "profiles": profiles, "exports": exports, "total_s": time.perf_counter() - t_start}
    print(f"\nartifact {size_mb:.0f} MiB, export {export_s:.1f} s, load {load_s:.2f} s, total {res['total_s']:.0f} s")
    if a.json_out:
        write_json(a.json_out, res)
    os.rmdir(tmp)
    if cache and not a.compile_cache:  # the temporary cache of --profile
        shutil.rmtree(cache, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
