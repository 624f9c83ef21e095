"""What every benchmark records beside its figures: the commit and the device."""
from __future__ import annotations

import json
import os
import platform
import re
import subprocess
from pathlib import Path


def commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def header(bench: str, script: str, argv) -> dict:
    """The fields every benchmark's JSON opens with: its name, the date, commit, device, jax version and the
    command line (`script` run with argv, shell-quoted)."""
    import datetime
    import shlex
    import sys

    import jax

    args = sys.argv[1:] if argv is None else argv
    return {"bench": bench, "date": datetime.date.today().isoformat(), "commit": commit(), "device": device(),
            "jax": jax.__version__, "command": f"python bench/{script} " + shlex.join(args)}


def write_json(path, obj, indent: int = 1) -> None:
    """obj as JSON at path, written to a temp file and renamed: a reader never sees half a result."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=indent)
    os.replace(tmp, path)


def times(f, n: int) -> list[float]:
    """Wall seconds of n calls of f, one after another (f blocks until its result is ready)."""
    import time

    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return ts


def rounds_order(n: int, rounds: int) -> list[list[int]]:
    """The order n timed things (exports, compiled variants) are timed in, per round: forward, then backward, and so
    on (A B, B A, ...), so that a drift of the machine over the run, or a cost of coming first or last, falls on each
    alike."""
    return [list(range(n)) if r % 2 == 0 else list(range(n))[::-1] for r in range(rounds)]


def percentile(xs, q: float) -> float:
    """The q-quantile (0..1) of xs, nearest rank."""
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


def device() -> str:
    import jax

    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"CPU, {os.cpu_count()} cores ({platform.processor() or platform.machine()})"
    return f"{d.platform.upper()}: {getattr(d, 'device_kind', str(d))}"


def dit_sampler(cfg, attn: str, tiles: str = "", two_pass: bool | None = None):
    """The DiT's guided DDIM as exported -> (fn(params, cog, state, state_mask, action_mask, x_T), policy config):
    `policy.sample_head` of the unrolled, unstacked inference config with DiT attention `attn`, block tiles `tiles`,
    two-pass LayerNorms or one-pass (None: the export's choice, `export.norm_two_pass`)."""
    import dataclasses

    from wh0_jax import policy
    from wh0_jax.infer import export as ex

    c = ex.inference_config(cfg, unstack=True, pack=True, dit_attn=attn, dit_norm_two_pass=two_pass).policy
    if tiles:
        c = dataclasses.replace(c, dit=dataclasses.replace(c.dit, block_tiles=tiles))
    return (lambda p, *rest: policy.sample_head(p, c, *rest, c.diffusion.cfg_scale)), c


def dit_sampler_program(cfg, attn: str, tiles: str = "", batch: int = 1, sharding=None):
    """`dit_sampler`'s fn -> (fn, abstract args): bf16 kernels, the head's param shapes from `policy.init` under
    eval_shape (nothing allocated), float32 inputs at `batch`, each on `sharding` if given."""
    import jax
    import jax.numpy as jnp

    from wh0_jax import policy

    fn, c = dit_sampler(cfg, attn, tiles)
    sds = lambda shape, dt: jax.ShapeDtypeStruct(shape, dt, sharding=sharding)  # noqa: E731
    head = jax.eval_shape(lambda r: policy.init(c, r), jax.random.key(0))["head"]
    params = {"head": jax.tree.map(lambda x: sds(x.shape, jnp.bfloat16 if x.ndim >= 2 else x.dtype), head)}
    a = (batch, c.chunk, c.action_dim)
    args = (params, sds((batch, c.backbone.width), jnp.float32), sds((batch, c.state_dim), jnp.float32),
            sds((batch, c.state_dim), jnp.float32), sds(a, jnp.float32), sds(a, jnp.float32))
    return fn, args


def _kernel_kind(name: str) -> str:
    n = name.lower()
    if any(k in n for k in ("gemm", "cublas", "cutlass", "nvjet", "matmul", "dot")):
        return "matmul"
    if any(k in n for k in ("flash", "fmha", "attention", "softmax")):
        return "attention"
    if any(k in n for k in ("memcpy", "memset", "copy")):
        return "copy"
    if any(k in n for k in ("reduce", "all-", "collective")):
        return "reduce"
    return "fusion/other"


def hlo_op_names(hlo_text: str) -> dict[str, str]:
    """Instruction name (and its kernel spelling, '.' -> '_') -> the op_name metadata of an optimised HLO module."""
    out = {}
    for m in re.finditer(r'^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?op_name="([^"]+)"', hlo_text, re.M):
        out[m.group(1)] = m.group(2)
        out[m.group(1).replace(".", "_").replace("-", "_")] = m.group(2)
    return out


def scope_of(op_name: str) -> str:
    """'jit(step)/transpose(jvp(..))/llm/layers/DecoderBlock/q/dot_general' -> 'bwd llm q/dot_general'."""
    bwd = "transpose(" in op_name
    skip = ("jit(", "jvp(", "transpose(", "vmap(", "checkpoint", "remat", "while", "body", "rematted", "cond",
            "closed_call")
    parts = [re.sub(r"\d+", "#", p) for p in op_name.split("/") if p and not p.startswith(skip)]
    area = "other"
    for key, label in (("VisionBlock", "vision"), ("img", "vision"), ("DiT", "dit"), ("head", "dit"),
                       ("blocks", "dit"), ("DecoderBlock", "llm"), ("llm", "llm"), ("adam", "optim"),
                       ("clip", "optim"), ("optax", "optim")):
        if key in op_name:
            area = label
            break
    return f"{'bwd' if bwd else 'fwd'} {area} {'/'.join(parts[-3:])}"


def save_hlo(hlo_text: str, tag: str) -> str | None:
    """With WH0_BENCH_HLO_DIR set, writes the optimised HLO text there as TAG.hlo.txt.gz (temp file, then rename)
    for reading offline (which fusions a kernel holds); -> the path, or None when the variable is unset."""
    import gzip

    d = os.environ.get("WH0_BENCH_HLO_DIR")
    if not d or not hlo_text:
        return None
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, re.sub(r"[^\w.\-]", "_", tag) + ".hlo.txt.gz")
    tmp = path + ".tmp"
    with gzip.open(tmp, "wt") as f:
        f.write(hlo_text)
    os.replace(tmp, path)
    return path


def _save_events(events: list, steps: int, tag: str) -> None:
    """The kernels of the last of `steps` traced calls -> TAG.kernels.json.gz under WH0_BENCH_HLO_DIR (if set)."""
    import gzip

    d = os.environ.get("WH0_BENCH_HLO_DIR")
    if not d or not events:
        return
    events = sorted(events)
    last = events[-(len(events) // steps):]
    t0 = last[0][0]
    os.makedirs(d, exist_ok=True)
    path = os.path.join(d, re.sub(r"[^\w.\-]", "_", tag) + ".kernels.json.gz")
    with gzip.open(path + ".tmp", "wt") as f:
        json.dump([(a - t0, dur, n[:160], op) for a, dur, n, op in last], f)
    os.replace(path + ".tmp", path)
    print(f"kernels of the last traced call written to {path}", flush=True)


def profile_kernels(run_once, steps: int = 3, top: int = 30, hlo_text: str | None = None,
                    tag: str = "profile", write_hlo: bool = True) -> dict:
    """Trace `steps` calls of `run_once()` (each blocks) and break the GPU kernel time down.

    Returns per call: device kernel time, the wall time, the busy time (union of kernel intervals: wall - busy is
    time the GPU waited on the host), the kernel count, time by kind (matmul / attention / copy / reduce /
    fusion), the top kernels, and, given the optimised HLO text, time by model scope from its op_name metadata and
    the top (kernel, HLO instruction, scope) triples (one kernel name, e.g. a memcpy, can serve many instructions).
    The HLO text is also written by `save_hlo(hlo_text, tag)` (unless write_hlo is False), and with
    WH0_BENCH_HLO_DIR set every kernel of the last traced call (start and duration in ns from the call's first
    kernel, kernel name, HLO instruction) to TAG.kernels.json.gz beside it, for reading the gaps between kernels
    offline.
    """
    import collections
    import glob
    import tempfile
    import time

    import jax
    from jax.profiler import ProfileData

    saved = save_hlo(hlo_text, tag) if write_hlo else None
    if saved:
        print(f"optimised HLO written to {saved}", flush=True)
    run_once()
    d = tempfile.mkdtemp()
    with jax.profiler.trace(d):
        t0 = time.perf_counter()
        for _ in range(steps):
            run_once()
        wall = time.perf_counter() - t0
    files = glob.glob(f"{d}/**/*.xplane.pb", recursive=True)
    prof = ProfileData.from_file(files[0])
    names = hlo_op_names(hlo_text) if hlo_text else {}
    per, scopes, ops = collections.Counter(), collections.Counter(), collections.Counter()
    scope_n = collections.Counter()
    intervals, count, events = [], 0, []
    for plane in prof.planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            if not line.name.lower().startswith("stream"):
                continue
            for ev in line.events:
                per[ev.name] += ev.duration_ns
                count += 1
                intervals.append((ev.start_ns, ev.end_ns))
                hlo_op = str(dict(ev.stats).get("hlo_op") or "")
                events.append((ev.start_ns, ev.duration_ns, ev.name, hlo_op))
                if names:
                    op = hlo_op or ev.name
                    scope = scope_of(names.get(op, names.get(ev.name, op)))
                    scopes[scope] += ev.duration_ns
                    scope_n[scope] += 1
                    ops[(ev.name[:80], op, scope)] += ev.duration_ns
    busy, end = 0, None
    for a, b in sorted(intervals):
        if end is None or a > end:
            busy += b - a
            end = b
        elif b > end:
            busy += b - end
            end = b
    _save_events(events, steps, tag)
    kinds = collections.Counter()
    for n, t in per.items():
        kinds[_kernel_kind(n)] += t
    ms = lambda ns: ns / steps / 1e6
    return {"step_device_ms": ms(sum(per.values())), "wall_ms": wall / steps * 1e3, "busy_ms": ms(busy),
            "kernels_per_step": count / steps,
            "by_kind_ms": {k: ms(v) for k, v in kinds.most_common()},
            "top_kernels_ms": [(n[:120], ms(t)) for n, t in per.most_common(top)],
            "by_scope_ms": [(n, ms(t)) for n, t in scopes.most_common(40)],
            "kernels_by_scope": [(n, scope_n[n] / steps) for n, _ in scopes.most_common(40)],
            "top_ops_ms": [(k, op, sc, ms(t)) for (k, op, sc), t in ops.most_common(top)]}


def print_profile(pr: dict, title: str) -> None:
    print(f"\n{title}: {pr['step_device_ms']:.1f} ms of kernels, busy {pr['busy_ms']:.1f} of "
          f"{pr['wall_ms']:.1f} ms wall, {pr['kernels_per_step']:.0f} kernels per call")
    if pr.get("compiler_options"):
        print(f"  traced executable compiled with: {pr['compiler_options']}")
    for k, v in pr["by_kind_ms"].items():
        print(f"  {k:<14} {v:8.2f} ms")
    for n, v in pr["top_kernels_ms"]:
        print(f"  {v:8.2f} ms  {n}")
    if pr["by_scope_ms"]:
        print("  by model scope:")
        counts = dict(pr.get("kernels_by_scope", []))
        for n, v in pr["by_scope_ms"]:
            print(f"  {v:8.2f} ms  {counts.get(n, 0):6.0f} kernels  {n}")
    if pr.get("top_ops_ms"):
        print("  top HLO instructions (kernel, instruction, scope):")
        for k, op, sc, v in pr["top_ops_ms"]:
            print(f"  {v:8.2f} ms  {k}  {op}  {sc}")
