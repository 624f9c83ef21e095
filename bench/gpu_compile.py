"""Compile the policy's GPU programs for an NVIDIA target on a machine without a GPU, and read what XLA made.

    python bench/gpu_compile.py [--target h100|h200|FILE.txtpb] [--what dit,export,export_fixed,train]
                                [--config paligemma2_3b_224] [--batch 1] [--train-batch 64]
                                [--dit-attention reduce,pallas] [--params-dtype compute|stored] [--set KEY=VALUE ...]
                                [--xla-opts "K=V [K=V ...]" ...]
                                [--hlo-dir DIR] [--json-out FILE]

XLA's deviceless compile (a CUDA topology built from a target description, `bench/gpu_targets/`) runs the whole
GPU compiler: fusion, layout, scheduling, buffer assignment, the Pallas kernels through XLA's Triton. No kernel
runs and nothing is autotuned (XLA's default tiles instead), so this gives no time. It gives, per program:

- kernels a call: the launches of the optimised HLO (fusions, custom calls, copies; a while loop's body times
  its trip count), and those per model scope (vision, llm, dit, optim, other);
- the CUDA graphs (XLA's command buffers) it runs as, and the launches outside them, which the host issues one by
  one at every call (read from XLA's thunk sequence);
- XLA's memory analysis: arguments, outputs, aliased, temporaries, for the target's memory (does it fit);
- the memory traffic its shapes imply (`traffic`: each launch's operands read and results written once, in-place
  updates and slices counted as what they touch), per model scope, and that at the target's bandwidth: a lower
  bound on the time memory-bound kernels take;
- the compile time on this machine.

Programs: "dit" (the DiT's guided DDIM alone, as `bench/dit_sample.py` times it), "export" (the exported
function at a fixed batch, as `infer.export` builds it), "export_fixed" (the fixed-batch fused function of
`export_policy(..., fused_batches=...)`: the backbone's attention on the flash kernels), "train" (the train step at --train-batch, as
`bench/train_step.py` times it). Each --xla-opts compiles every program once more with those options.

Needs the CUDA plugin of the installed jax (`pip install jax-cuda12-plugin==<jax version>`; no GPU, driver or
CUDA toolkit). The model picks its GPU paths (Pallas attention, cuDNN attention) from `jax.default_backend()`,
which is "cpu" here: the compile runs inside `gpu_paths()`, which answers "gpu" and the target's cuDNN version
for its duration. jax 0.10.2's deviceless compile cannot tile one of the train step's Triton GEMM fusions
("Couldn't find output tile sizes"); the train program is then compiled again with
`xla_gpu_enable_triton_gemm=false` (cuBLAS for every GEMM) and its row says so: its memory figure stays close
(40.6 GiB of temporaries at batch 64 here against 40.4 measured on an H100), its kernels are not the card's. Its
memory limit for rematerialisation is 80 % of the target's memory (there is no allocator to ask), under the paper
configs' 69 GiB step on an H100: XLA then clones fusions into the backward, which the card's compile (jax's
allocator at 95 %) did not, by its profile (bench/RESULTS.md); `--xla-opts "xla_gpu_memory_limit_slop_factor=150"`
compiles as the card did.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import os
import re
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import dit_sampler_program, header, scope_of, write_json  # noqa: E402

TARGETS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "gpu_targets")
# Instructions of an optimised GPU module that launch nothing (control flow is counted through its bodies).
_NO_LAUNCH = {"parameter", "constant", "bitcast", "get-tuple-element", "tuple", "while", "conditional", "call",
              "after-all", "add-dependency", "opt-barrier", "copy-done", "all-reduce-done", "all-gather-done",
              "collective-permute-done", "async-done", "send-done", "recv-done", "partition-id", "replica-id"}
_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*?) ([a-z][a-z0-9\-]*)\(", re.M)
_COMP = re.compile(r"^(ENTRY )?%([\w.\-]+) [^\n]*\{\n(.*?)^\}", re.M | re.S)


def target_config(name: str) -> str:
    """'h100' / 'h200' (bench/gpu_targets) or a path to a target description -> its text."""
    path = name if os.path.exists(name) else os.path.join(TARGETS, f"{name}.txtpb")
    if not os.path.exists(path):
        known = sorted(f[:-6] for f in os.listdir(TARGETS) if f.endswith(".txtpb"))
        raise ValueError(f"--target {name!r}: no such file, and not one of {known}")
    with open(path) as f:
        return f.read()


def target_field(text: str, field: str, default=None):
    m = re.search(rf"^\s*{field}:\s*\"?([^\"\n]+)\"?", text, re.M)
    return m.group(1) if m else default


def _computations(hlo_text: str, who: str) -> tuple[dict, str]:
    """An optimised HLO module's computations -> ({name: body text}, the ENTRY computation's name)."""
    comps, entry = {}, None
    for m in _COMP.finditer(hlo_text):
        comps[m.group(2)] = m.group(3)
        if m.group(1):
            entry = m.group(2)
    if entry is None:
        raise ValueError(f"{who}: no ENTRY computation in the HLO text")
    return comps, entry


def _walk_launches(comps: dict, entry: str, who: str, visit) -> None:
    """visit(computation, instruction, opcode, line, times) for every instruction one run of the module launches:
    a while body's `known_trip_count` times (once if XLA does not know it), nested loops multiplied, the bodies of
    calls and conditionals once, control flow itself not."""
    def walk(comp: str, times: int, depth: int = 0) -> None:
        if depth > 16:
            raise ValueError(f"{who}: computations nested deeper than 16 at {comp}")
        for line in comps[comp].splitlines():
            m = _INSTR.match(line)
            if not m:
                continue
            name, op = m.group(1), m.group(3)
            if op == "while":
                body = re.search(r"body=%([\w.\-]+)", line).group(1)
                trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
                walk(body, times * (int(trip.group(1)) if trip else 1), depth + 1)
            elif op in ("call", "conditional"):
                for callee in re.findall(r"(?:to_apply|branch_computations=\{|true_computation|false_computation)"
                                         r"=?%([\w.\-]+)", line):
                    walk(callee, times, depth + 1)
            elif op not in _NO_LAUNCH:
                visit(comp, name, op, line, times)

    walk(entry, 1)


def _op_name(line: str) -> str:
    tag = re.search(r'op_name="([^"]+)"', line)
    return tag.group(1) if tag else ""


def launches(hlo_text: str) -> list[tuple[str, str, str, int]]:
    """The kernels one run of an optimised HLO module launches: [(instruction, opcode, op_name, times)], a while
    body's instructions `known_trip_count` times (once if XLA does not know it), nested loops multiplied."""
    comps, entry = _computations(hlo_text, "launches")
    out: list[tuple[str, str, str, int]] = []
    _walk_launches(comps, entry, "launches",
                   lambda comp, name, op, line, times: out.append((name, op, _op_name(line), times)))
    return out


_ARRAY = re.compile(r"\b(pred|[suf](?:8|16|32|64)|bf16|f8e4m3fn|f8e5m2)\[([0-9,]*)\]")
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "f8e4m3fn": 1, "f8e5m2": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2,
          "s32": 4, "u32": 4, "f32": 4, "s64": 8, "u64": 8, "f64": 8}


def _arrays(shape_text: str, skip_s8: bool = False) -> int:
    """Bytes of the arrays written in an HLO shape (a tuple's summed); skip_s8: without s8 arrays (a library
    call's scratch workspace in its output tuple)."""
    total = 0
    for dt, dims in _ARRAY.findall(shape_text):
        if skip_s8 and dt == "s8":
            continue
        n = _BYTES.get(dt, 4)
        for d in filter(None, dims.split(",")):
            n *= int(d)
        total += n
    return total


def _parse(body: str) -> dict:
    """A computation's instructions -> {name: (opcode, operand names, result bytes, line)}."""
    out = {}
    for line in body.splitlines():
        m = _INSTR.match(line)
        if m:
            args = line[m.end():].split(")", 1)[0]
            ops = re.findall(r"%([\w.\-]+)", args)
            out[m.group(1)] = (m.group(3), ops, _arrays(m.group(2)), line)
    return out


def _fusion_bytes(ins: dict, operand_bytes: list[int], out_bytes: int) -> int:
    """Bytes a fusion reads and writes, its fused computation `ins` given: a parameter that is the buffer a
    dynamic-update-slice writes into in place is not read, one read only through dynamic slices or gathers reads
    the slices or rows, and a dynamic-update-slice result writes only its update."""
    params = {int(re.search(r"parameter\((\d+)\)", v[3]).group(1)): k for k, v in ins.items() if v[0] == "parameter"}
    users: dict = collections.defaultdict(list)
    for k, (op, ops, _, _) in ins.items():
        for i, o in enumerate(ops):
            users[o].append((op, i, k))
    read = 0
    for i, b in enumerate(operand_bytes):
        name = params.get(i)
        us = users.get(name, []) if name else []
        if us and all(op == "dynamic-update-slice" and pos == 0 for op, pos, _ in us):
            continue                                          # aliased in place
        if us and all(op in ("dynamic-slice", "gather") and pos == 0 for op, pos, _ in us):
            read += sum(ins[k][2] for *_, k in us)            # only the slices / gathered rows
        else:
            read += b
    root = next((v for v in ins.values() if v[3].lstrip().startswith("ROOT")), None)
    if root is None:
        return read + out_bytes
    parts = [ins[o] for o in root[1] if o in ins] if root[0] == "tuple" else [root]
    written = 0
    for op, ops, b, _ in parts:
        written += ins[ops[1]][2] if op == "dynamic-update-slice" and len(ops) > 1 and ops[1] in ins else b
    return read + written


def traffic(hlo_text: str, top_n: int = 20) -> dict:
    """Memory traffic one run of an optimised HLO module implies from its shapes: every launch's operands read
    and results written once (in-place updates and slices as `_fusion_bytes` says; a library call's workspace
    left out) -> {"gb": total, "by_area": {area: gb}, "by_kind": {`_kind`: gb}, "top": the top_n launches
    [instruction, opcode, op_name, gb] (a loop body's times its trips)}. A lower bound of what the kernels move:
    a GEMM re-reading tiles, or a reduction reading twice, moves more; what stays in L2 between kernels, less."""
    comps, entry = _computations(hlo_text, "traffic")
    parsed = {k: _parse(v) for k, v in comps.items()}
    by_area: collections.Counter = collections.Counter()
    by_kind: collections.Counter = collections.Counter()
    per: list = []

    def visit(comp: str, name: str, op: str, line: str, times: int) -> None:
        ins = parsed[comp]
        _, ops, out_b, _ = ins[name]
        in_b = [ins[o][2] if o in ins else 0 for o in ops]
        if op == "fusion":
            callee = re.search(r"calls=%([\w.\-]+)", line)
            b = _fusion_bytes(parsed.get(callee.group(1), {}) if callee else {}, in_b, out_b)
        elif op in ("dynamic-slice", "gather"):
            b = 2 * out_b + sum(in_b[1:])
        elif op == "dynamic-update-slice":
            b = 2 * (in_b[1] if len(in_b) > 1 else 0)
        elif op == "custom-call":
            b = sum(in_b) + _arrays(re.match(r"\s*(?:ROOT )?%[\w.\-]+ = (.*?) custom-call\(", line).group(1),
                                    skip_s8=True)
        else:
            b = sum(in_b) + out_b
        tag = _op_name(line)
        by_area[area(tag)] += b * times
        by_kind[_kind(op, line)] += b * times
        per.append((b * times, name, op, tag))

    _walk_launches(comps, entry, "traffic", visit)
    top = [[name, op, tag, b / 1e9] for b, name, op, tag in sorted(per, key=lambda x: -x[0])[:top_n]]
    return {"gb": sum(by_area.values()) / 1e9, "by_area": {k: v / 1e9 for k, v in by_area.items()},
            "by_kind": {k: v / 1e9 for k, v in by_kind.items()}, "top": top}


def _kind(op: str, line: str) -> str:
    """A launch's kind for `traffic`: gemm (a library GEMM or XLA's Triton GEMM fusion), pallas (a Pallas /
    Triton kernel of ours), copy, or other (XLA's elementwise, reduction and slicing fusions)."""
    if op == "custom-call":
        target = re.search(r'custom_call_target="([^"]+)"', line)
        target = target.group(1) if target else ""
        return "pallas" if "xla.gpu.triton" in target else "gemm" if "cublas" in target else "other"
    if op == "fusion" and re.search(r'"kind":"__(triton_gemm|triton_nested_gemm_fusion|cublas)', line):
        return "gemm"
    return "copy" if op in ("copy", "copy-start") else "other"


def area(op_name: str) -> str:
    """The model part of a kernel's op_name: vision, llm, dit, optim or other (`_common.scope_of`'s areas)."""
    return scope_of(op_name).split()[1]


_THUNK = re.compile(r"^( *)\d+: (k\w+)", re.M)
# Thunks that launch nothing of their own (control flow, the command buffer itself).
_THUNK_CONTROL = {"kCommandBuffer", "kWhile", "kConditional", "kSequential", "kWaitForStreams", "kDynamicSliceFusion"}


def graph_summary(thunk_text: str) -> dict:
    """XLA's thunk sequence (`*.thunk_sequence_after_thunk_passes.txt` of an `xla_dump_to` dump) -> the CUDA graphs
    (command buffers) and the launches outside them: {"graphs": n, "in_graphs": n, "outside": n, "outside_kinds":
    {kind: n}}. What runs outside a graph is launched one by one from the host at every call."""
    stack: list[int] = []  # the indents of the command buffers around the current line
    graphs = inside = 0
    outside: collections.Counter = collections.Counter()
    for m in _THUNK.finditer(thunk_text):
        indent, kind = len(m.group(1)), m.group(2)
        while stack and indent <= stack[-1]:
            stack.pop()
        if kind == "kCommandBuffer":
            graphs += 1
            stack.append(indent)
        elif kind not in _THUNK_CONTROL:
            if stack:
                inside += 1
            else:
                outside[kind] += 1
    return {"graphs": graphs, "in_graphs": inside, "outside": sum(outside.values()), "outside_kinds": dict(outside)}


def summarize(hlo_text: str) -> dict:
    """launches() counted: kernels a run, per model area (`area`) and per opcode, and the distinct instructions."""
    ks = launches(hlo_text)
    by_area: collections.Counter = collections.Counter()
    by_op: collections.Counter = collections.Counter()
    for _, op, tag, n in ks:
        by_area[area(tag)] += n
        by_op[op] += n
    return {"kernels": sum(n for *_, n in ks), "by_area": dict(by_area), "by_opcode": dict(by_op),
            "distinct_instructions": len(ks)}


@contextlib.contextmanager
def gpu_paths(cudnn_version: int, compute_capability: float):
    """The model's GPU code paths while compiling for a GPU from a CPU-only jax: `jax.default_backend()` answers
    "gpu", and jax's cuDNN attention checks answer the target's cuDNN version and compute capability."""
    import jax
    from jax._src.cudnn import fused_attention_stablehlo as fa

    saved = jax.default_backend, fa.check_cudnn_version, fa.check_compute_capability
    jax.default_backend = lambda: "gpu"
    fa.check_cudnn_version = lambda: cudnn_version
    fa.check_compute_capability = lambda cap: float(cap) <= compute_capability
    try:
        yield
    finally:
        jax.default_backend, fa.check_cudnn_version, fa.check_compute_capability = saved


def gpu_devices(config_text: str):
    """The one device of a deviceless CUDA topology for the target."""
    from jax.experimental import topologies

    try:
        topo = topologies.get_topology_desc(platform="cuda", topology_name="", target_config=config_text,
                                            topology="1x1x1")
    except Exception as e:  # noqa: BLE001 - the plugin is missing or refuses the description: say which
        raise SystemExit(f"gpu_compile: no CUDA topology ({type(e).__name__}: {e}); this needs the CUDA plugin of "
                         f"the installed jax: pip install jax-cuda12-plugin==<jax version>") from None
    return topo.devices


# ---- the programs ---------------------------------------------------------------------------------------------

def _sds(x, sharding):
    import jax

    return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)


def export_program(cfg, batch: int, attn: str, sharding, fixed: bool = False, params_dtype: str = "compute"):
    """The exported function at `batch` (fixed: the fixed-batch fused function, `export.static_fused_config`: the
    backbone's attention on the flash kernels) on params as `export_policy(..., params_dtype=...)` stores them."""
    import jax
    import jax.numpy as jnp

    from wh0_jax import policy
    from wh0_jax.infer import export as ex

    def shapes():
        p = policy.init(cfg.policy, jax.random.PRNGKey(0))
        p = ex.cast_for_inference(p, cfg) if params_dtype == "compute" else p
        return ex.inference_params(p, cfg, unstack=True, pack=True)

    leaves, treedef = jax.tree.flatten(jax.eval_shape(shapes))
    run_cfg = ex.inference_config(cfg, True, True, attn)
    fn_cfg = ex.static_fused_config(run_cfg) if fixed else ex.portable_config(run_cfg)
    fn = jax.jit(ex.sample_function(fn_cfg, treedef))
    obs = {k: _sds(v, sharding) for k, v in ex.obs_spec(run_cfg, batch=batch).items()}
    return fn, ([_sds(x, sharding) for x in leaves], obs, jax.ShapeDtypeStruct((2,), jnp.uint32, sharding=sharding))


def train_program(cfg, batch: int, devices):
    """The train step at `batch` as bench/train_step.py compiles it (`train_step.abstract_step`)."""
    import jax

    from train_step import abstract_step
    from wh0_jax import configs, policy

    cfg = configs.override(cfg, {"data.batch_size": batch})
    example = jax.eval_shape(lambda: policy.example_batch(cfg.policy, batch, jax.random.PRNGKey(1),
                                                          prompt_len=cfg.data.prompt_len))
    step, args, _ = abstract_step(cfg, devices, example)
    return step, args


def compile_row(fn, args, opts: dict, hlo_path: str | None) -> dict:
    import glob
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:  # XLA's thunk sequence, for the CUDA graphs it made
        dump = opts.get("xla_dump_to") or tmp  # a dump the options ask for is kept where they put it
        t0 = time.perf_counter()
        compiled = fn.lower(*args).compile(compiler_options={"xla_dump_hlo_pass_re": "NONE", **opts,
                                                             "xla_dump_to": dump})
        row = {"compile_s": time.perf_counter() - t0}
        thunks = glob.glob(os.path.join(dump, "*.thunk_sequence_after_thunk_passes.txt"))
        if thunks:  # this compile's: the newest (a folder of the options' may hold earlier ones)
            with open(max(thunks, key=os.path.getmtime)) as f:
                row.update(graph_summary(f.read()))
    text = compiled.as_text()
    row.update(summarize(text))
    row["traffic"] = traffic(text)
    m = compiled.memory_analysis()
    if m is not None:
        row["memory_gib"] = {k: getattr(m, f"{k}_size_in_bytes") / 2 ** 30
                             for k in ("argument", "output", "alias", "temp")}
    if hlo_path:
        with open(hlo_path + ".tmp", "w") as f:
            f.write(text)
        os.replace(hlo_path + ".tmp", hlo_path)
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", default="h100", help="h100, h200 (bench/gpu_targets) or a target description file")
    p.add_argument("--what", default="dit,export", help="comma list of dit, export, export_fixed, train")
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--batch", type=int, default=1, help="batch of the dit and export programs")
    p.add_argument("--train-batch", type=int, default=64)
    p.add_argument("--dit-attention", default="reduce,pallas", help="the DiT attentions of dit and export")
    p.add_argument("--params-dtype", default="compute", choices=["compute", "stored"],
                   help="the export programs' params: in the compute dtype (the export's default) or as trained")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override (as bench/train_step.py's), for every program")
    p.add_argument("--xla-opts", action="append", default=[], metavar="'K=V [K=V ...]'",
                   help="(repeat) every program once more, compiled with these XLA options")
    p.add_argument("--hlo-dir", default=None, help="write each program's optimised HLO text there")
    p.add_argument("--json-out", default=None)
    a = p.parse_args(argv)
    from wh0_jax import configs
    from wh0_jax.infer.runtime import parse_compiler_options

    try:
        text = target_config(a.target)
        opt_sets = [{}] + [parse_compiler_options(o.split()) for o in a.xla_opts]
    except ValueError as e:
        p.error(str(e))
    whats = [w.strip() for w in a.what.split(",") if w.strip()]
    bad = sorted(set(whats) - {"dit", "export", "export_fixed", "train"})
    if bad:
        p.error(f"--what: unknown {bad}; expected dit, export, export_fixed, train")
    import jax

    devices = gpu_devices(text)
    cudnn = 90000
    dnn = re.search(r"dnn_version_info \{\s*major: (\d+)\s*minor: (\d+)", text)
    if dnn:
        cudnn = int(dnn.group(1)) * 10000 + int(dnn.group(2)) * 100
    cc = re.search(r"cuda_compute_capability \{\s*major: (\d+)(?:\s*minor: (\d+))?", text)
    capability = float(f"{cc.group(1)}.{cc.group(2) or 0}") if cc else 9.0
    cfg = configs.get(a.config)
    try:
        sets = dict(kv.split("=", 1) for kv in a.set)
        cfg = configs.override(cfg, {k: configs.parse_value(v) for k, v in sets.items()})
    except ValueError as e:
        p.error(f"--set: {e}")
    sharding = jax.sharding.SingleDeviceSharding(devices[0])
    if a.hlo_dir:
        os.makedirs(a.hlo_dir, exist_ok=True)
    jobs = []
    for w in whats:
        attns = [x.strip() for x in a.dit_attention.split(",") if x.strip()] if w != "train" else ["config"]
        jobs += [(w, at) for at in attns]
    rows = []
    with gpu_paths(cudnn, capability):
        for (oi, opts), (what, attn) in ((o, j) for o in enumerate(opt_sets) for j in jobs):
            name = f"{what} {attn}" + (f" +opts#{oi}" if oi else "")
            if what == "dit":
                fn, args = dit_sampler_program(cfg, attn, batch=a.batch, sharding=sharding)
                fn = jax.jit(fn)
            elif what in ("export", "export_fixed"):
                fn, args = export_program(cfg, a.batch, attn, sharding, fixed=what == "export_fixed",
                                          params_dtype=a.params_dtype)
            else:
                fn, args = train_program(cfg, a.train_batch, devices)
            hlo = os.path.join(a.hlo_dir, re.sub(r"[^\w.\-]", "_", name) + ".hlo.txt") if a.hlo_dir else None
            row = {"name": name, "program": what, "dit_attention": attn,
                   "batch": a.train_batch if what == "train" else a.batch, "xla_opts": opts}
            try:
                row.update(compile_row(fn, args, opts, hlo))
            except Exception as e:  # noqa: BLE001 - a program XLA cannot compile: its row says why
                msg = f"{type(e).__name__}: {str(e)[:400]}"
                if what == "train" and "output tile sizes" in msg and "xla_gpu_enable_triton_gemm" not in opts:
                    retry = {**opts, "xla_gpu_enable_triton_gemm": False}
                    row.update(compile_row(fn, args, retry, hlo), triton_gemm_off=True, first_error=msg)
                else:
                    row["error"] = msg
            rows.append(row)
            mem = row.get("memory_gib", {})
            print(f"{name}: " + (f"FAILED {row['error']}" if "error" in row else
                                 f"{row['kernels']} kernels {row['by_area']}, temp {mem.get('temp', 0):.2f} GiB, "
                                 f"args {mem.get('argument', 0):.2f} GiB, compile {row['compile_s']:.1f} s"
                                 + (" (Triton GEMMs off)" if row.get("triton_gemm_off") else "")), flush=True)
    print(f"\ntarget {target_field(text, 'device_description_str', a.target)}, {a.config}, jax {jax.__version__}")
    print(f"{'program':<28} | {'kernels':>7} | {'vision':>6} | {'llm':>6} | {'dit':>6} | {'optim':>5} | "
          f"{'other':>6} | {'graphs':>6} | {'outside':>7} | {'temp GiB':>8} | {'args GiB':>8} | {'compile s':>9}")
    for r in rows:
        name = r["name"]
        if "error" in r:
            print(f"{name:<28} | failed: {r['error'][:90]}")
            continue
        ar, mem = collections.Counter(r["by_area"]), r.get("memory_gib", {})
        print(f"{name:<28} | {r['kernels']:>7} | {ar['vision']:>6} | {ar['llm']:>6} | {ar['dit']:>6} | "
              f"{ar['optim']:>5} | {ar['other']:>6} | {r.get('graphs', '-'):>6} | {r.get('outside', '-'):>7} | "
              f"{mem.get('temp', 0):>8.2f} | {mem.get('argument', 0):>8.2f} | "
              f"{r['compile_s']:>9.1f}" + ("  (Triton GEMMs off)" if r.get("triton_gemm_off") else ""))
    bw = float(target_field(text, "memory_bandwidth", 0) or 0)  # bytes/s
    for r in rows:
        t = r.get("traffic")
        if t:
            print(f"{r['name']}: {t['gb']:.2f} GB moved a run by its shapes"
                  + (f" ({1e3 * t['gb'] * 1e9 / bw:.2f} ms at {bw / 1e12:.2f} TB/s)" if bw else "") + ": "
                  + ", ".join(f"{k} {v:.2f}" for k, v in sorted(t["by_area"].items(), key=lambda kv: -kv[1]))
                  + "; by kind " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(t["by_kind"].items(),
                                                                             key=lambda kv: -kv[1])))
    for r in rows:
        if r.get("outside_kinds"):
            print(f"{r['name']}: outside the graphs " + ", ".join(f"{n} {k}" for k, n in
                                                                sorted(r["outside_kinds"].items())))
    for i, o in enumerate(opt_sets[1:], 1):
        print(f"opts#{i}: {o}")
    res = {**header("gpu_compile", "gpu_compile.py", argv), "target": a.target,
           "target_device": target_field(text, "device_description_str", ""), "config": cfg.name, "set": a.set,
           "params_dtype": a.params_dtype,
           "xla_opts": opt_sets, "results": rows}
    if a.json_out:
        write_json(a.json_out, res)
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
