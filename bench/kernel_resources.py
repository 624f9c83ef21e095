"""What each Pallas (Triton) kernel needs of a GPU, without a GPU: shared memory, registers, spills, MMA kind.

    python bench/kernel_resources.py                                    # the 3B shapes, sm_90a (H100 / H200)
    python bench/kernel_resources.py --blocks 64,64,32,32,8,2 --blocks 64,64,64,32,8,1,1
    python bench/kernel_resources.py --dit block --block-tiles fuse_attention=false --arch 89

Lowers the kernels for CUDA on this machine (jax emits their Triton IR without a device) and compiles each
distinct one with the `triton` package (an optional tool: `pip install triton`) for --arch with its own num_warps
and num_stages; ptxas reports registers and spills. Kernels: the decoder's flash attention forward and backward
at --config's heads, batch --batch x the train benchmark's sequence (290 tokens at 224 px; one row per --blocks),
and the DiT sampler's kernels at batch 1 (--dit: block, pallas). A kernel whose shared memory is over the arch's
limit per block does not launch on that card; spills go to local memory. The Triton here is not the one XLA
compiles with, so the figures are close, not identical.
Prints a table and writes JSON (--json-out).
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import _common  # noqa: E402

# Shared memory a block may use (bytes) by compute capability: sm_80 163 KB, sm_86/89 99 KB, sm_90 227 KB.
SHARED_LIMIT = {80: 166912, 86: 101376, 89: 101376, 90: 232448}


def triton_modules(fn, args) -> list[dict]:
    """fn(*args) lowered for CUDA -> [{name, num_warps, num_stages, ttir}] of each Pallas Triton kernel in it, in
    order (one per call site). Reads the kernels where jax's Pallas lowering makes them (a private hook)."""
    import jax
    from jax._src.pallas.triton import lowering

    found, orig = [], lowering.lower_jaxpr_to_triton_module

    def hook(jaxpr, grid_mapping, platform, cc, *a, **k):
        res = orig(jaxpr, grid_mapping, platform, cc, *a, **k)
        caller = sys._getframe(1).f_locals  # pallas_call_lowering: its num_warps / num_stages
        found.append({"name": jaxpr.debug_info.func_name, "num_warps": int(caller.get("num_warps", 4)),
                      "num_stages": int(caller.get("num_stages", 3)),
                      "ttir": res.module.operation.get_asm(enable_debug_info=False)})
        return res

    lowering.lower_jaxpr_to_triton_module = hook
    try:
        jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",))
    finally:
        lowering.lower_jaxpr_to_triton_module = orig
    return found


def distinct(kernels: list[dict]) -> list[dict]:
    """One entry per distinct kernel (the same IR and launch), with how many call sites it has."""
    out: dict = {}
    for k in kernels:
        key = (k["ttir"], k["num_warps"], k["num_stages"])
        out.setdefault(key, {**k, "sites": 0})["sites"] += 1
    return list(out.values())


def compile_stats(kernel: dict, arch: int) -> dict:
    """Compile one kernel's Triton IR for `arch` (triton + ptxas -v) -> shared bytes, registers, spills, MMAs."""
    import triton
    from triton.backends.compiler import GPUTarget

    os.environ.setdefault("TRITON_DEFAULT_FP_FUSION", "1")
    with tempfile.TemporaryDirectory() as d:
        src = os.path.join(d, f"{kernel['name']}.ttir")
        Path(src).write_text(kernel["ttir"])
        k = triton.compile(src, target=GPUTarget("cuda", arch, 32),
                           options={"num_warps": kernel["num_warps"], "num_stages": kernel["num_stages"]})
        ptx = k.asm["ptx"]
        Path(src[:-5] + ".ptx").write_text(ptx)
        bin_dir = Path(triton.__file__).parent / "backends" / "nvidia" / "bin"
        ptxas = next((str(p) for p in (bin_dir / "ptxas-blackwell", bin_dir / "ptxas") if p.exists()), "ptxas")
        sm = f"sm_{arch}a" if arch >= 90 else f"sm_{arch}"
        log = subprocess.run([ptxas, "-v", f"--gpu-name={sm}", src[:-5] + ".ptx", "-o", os.devnull],
                             capture_output=True, text=True).stderr
    regs = re.search(r"Used (\d+) registers", log)
    spill = re.search(r"(\d+) bytes spill stores, (\d+) bytes spill loads", log)
    return {"shared": int(k.metadata.shared), "regs": int(regs.group(1)) if regs else None,
            "spill_stores": int(spill.group(1)) if spill else None,
            "spill_loads": int(spill.group(2)) if spill else None,
            "wgmma": ptx.count("wgmma.mma_async"), "mma_sync": ptx.count("mma.sync"),
            "triton": triton.__version__}


def flash_kernels(spec: str, batch: int, config: str = "paligemma2_3b_224", prompt_len: int = 32) -> list[dict]:
    """The decoder attention's three kernels (value and gradient) with tiles `spec`, at `config`'s heads and the
    train benchmark's sequence (image + prompt_len prompt tokens + FoV + cognition)."""
    import jax
    import jax.numpy as jnp

    from wh0_jax import configs
    from wh0_jax.kernels import flash_attention as fa

    bb = configs.get(config).policy.backbone
    t, n, kv, h = bb.num_patches + prompt_len + 2, bb.heads, bb.kv_heads, bb.head_dim
    blocks = fa.Blocks(*(int(x) for x in spec.split(",")))
    q = jax.ShapeDtypeStruct((batch, t, n, h), jnp.bfloat16)
    k = jax.ShapeDtypeStruct((batch, t, kv, h), jnp.bfloat16)
    valid = jax.ShapeDtypeStruct((batch, t), jnp.bool_)

    def grads(q, k, v, valid):
        loss = lambda q, k, v: fa.attention(q, k, v, valid, scale=bb.query_pre_attn_scalar ** -0.5,  # noqa: E731
                                            softcap=bb.attn_softcap, blocks=blocks).astype(jnp.float32).sum()
        return jax.grad(loss, argnums=(0, 1, 2))(q, k, v)

    return triton_modules(grads, (q, k, k, valid))


def _default_tiles() -> str:
    from wh0_jax import paligemma
    from wh0_jax.kernels import flash_attention

    return flash_attention.Blocks(*paligemma.PaliGemmaConfig().attn_blocks).spec()


def dit_kernels(config: str, attn: str, tiles: str) -> list[dict]:
    """The DiT sampler's kernels (`policy.sample_head` as exported) at batch 1 with attention `attn`."""
    from wh0_jax import configs

    return triton_modules(*_common.dit_sampler_program(configs.get(config), attn, tiles))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--blocks", action="append", default=None, metavar="Q,K,QB,KB,WARPS,STAGES[,GQA]",
                    help="(repeat) flash attention tiles; default: the configs' (PaliGemmaConfig.attn_blocks)")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--dit", default="block", help="comma list of DiT attentions with kernels (block, pallas); "
                                                   "'' for none")
    ap.add_argument("--block-tiles", action="append", default=[], metavar="K=V[,K=V...]",
                    help="(repeat) one more 'block' row with these dit_block.Tiles fields")
    ap.add_argument("--config", default="paligemma2_3b_224")
    ap.add_argument("--arch", type=int, default=90, help="compute capability x 10: 90 (H100/H200), 89 (RTX 4090)")
    ap.add_argument("--json-out", default=None)
    a = ap.parse_args(argv)
    try:
        import triton  # noqa: F401
    except ImportError:
        ap.error("needs the `triton` package to compile the kernels (pip install triton)")
    limit = SHARED_LIMIT.get(a.arch, SHARED_LIMIT[90])
    groups = [(f"flash[{s}]", lambda s=s: flash_kernels(s, a.batch, a.config))
              for s in (a.blocks or [_default_tiles()])]
    groups += [(attn, lambda attn=attn: dit_kernels(a.config, attn, "")) for attn in a.dit.split(",") if attn]
    groups += [(f"block[{t}]", lambda t=t: dit_kernels(a.config, "block", t)) for t in a.block_tiles]
    rows = []
    print(f"{'group':<34} {'kernel':<28} {'sites':>5} {'warps':>5} {'stages':>6} {'shared B':>9} {'regs':>4} "
          f"{'spill st/ld':>11} {'mma':>9}  fits")
    for group, make in groups:
        for k in distinct(make()):
            r = {"group": group, "kernel": k["name"], "sites": k["sites"], "num_warps": k["num_warps"],
                 "num_stages": k["num_stages"]}
            try:
                r.update(compile_stats(k, a.arch))
                r["fits"] = r["shared"] <= limit
            except Exception as e:  # a kernel Triton cannot compile: say so, go on
                r["error"] = f"{type(e).__name__}: {str(e)[:300]}"
            rows.append(r)
            if "error" in r:
                print(f"{group:<34} {r['kernel']:<28} failed: {r['error'][:100]}")
                continue
            mma = f"wgmma {r['wgmma']}" if r["wgmma"] else f"mma {r['mma_sync']}"
            print(f"{group:<34} {r['kernel']:<28} {r['sites']:>5} {r['num_warps']:>5} {r['num_stages']:>6} "
                  f"{r['shared']:>9} {r['regs']:>4} {r['spill_stores']:>5}/{r['spill_loads']:<5} {mma:>9}  "
                  f"{'yes' if r['fits'] else 'NO (limit %d)' % limit}", flush=True)
    res = {**_common.header("kernel_resources", "kernel_resources.py", argv), "arch": a.arch,
           "shared_limit": limit, "results": rows}
    if a.json_out:
        _common.write_json(a.json_out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
