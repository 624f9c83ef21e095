"""The benchmark scripts keep working (tiny configs on CPU); their numbers are not asserted."""
from __future__ import annotations

import importlib
import importlib.util
import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.bench
def test_train_step_bench_runs_and_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "wh0_jax.cli", "bench", "train", "--config", "tiny", "--batch", "2",
                        "--steps", "2", "--warmup", "1", "--no-matmul", "--peak-tflops", "100", "--profile",
                        "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 1 and "error" not in rows[0], rows
    row = rows[0]
    assert row["batch"] == 2 and row["step_s_median"] > 0 and row["softcap_applied"]
    assert abs(row["samples_per_s"] - 2 / row["step_s_median"]) < 1e-6
    assert row["model_flops"] == sum(row["flop_terms"].values()) > 0
    # MFU: the achieved model rate over the given peak (the datasheet's when none is given, on a GPU)
    assert row["model_tflops"] == pytest.approx(row["model_flops"] / row["step_s_median"] / 1e12)
    assert row["peak_source"] == "given" and row["mfu"] == pytest.approx(row["model_tflops"] / 100)
    assert "samples/s" in r.stdout and "lm_fwd_bwd" in r.stdout  # the table and the FLOP terms are printed
    # --profile: the trace is read back (the CPU has no GPU kernels; the timed executable is the traced one)
    assert row["profile"]["compiler_options"] == "default" and row["profile"]["wall_ms"] > 0
    assert row["profile"]["top_ops_ms"] == [] and "by_scope_ms" in row["profile"]


def test_train_step_bench_reads_xla_rematerialisation_from_the_log():
    """bench/train_step.py keeps XLA's rematerialisation report of the step's compile (the child's stderr) in the
    row, without the log prefix; a compile that did not rematerialise gives None."""
    ts = _bench("train_step")
    log = ("I0000 00:00:1.0 1 other.cc:1] unrelated\n"
           "W1224 06:36:49.634597    2815 hlo_rematerialization.cc:3231] Can't reduce memory use below 62.10GiB "
           "(66683324483 bytes) by rematerialization; only reduced to 68.59GiB (73649212496 bytes), down from "
           "68.99GiB (74074551432 bytes) originally\n")
    assert ts.remat_note(log).startswith("Can't reduce memory use below 62.10GiB")
    assert "68.99GiB" in ts.remat_note(log) and ts.remat_note("I0000 nothing\n") is None


def test_infer_bench_rounds_alternate_the_order():
    """The interleaved rounds of bench/infer.py and bench/dit_sample.py: forward, backward, forward...: each timed
    thing goes first as often as last (to one round)."""
    order = _bench("_common").rounds_order
    assert order(3, 3) == [[0, 1, 2], [2, 1, 0], [0, 1, 2]]
    assert order(2, 1) == [[0, 1]] and order(1, 2) == [[0], [0]]


@pytest.mark.bench
def test_infer_bench_times_each_layout_and_config_variant(tmp_path):
    """--layout and --config-variant: one export each (layouts x [base, variants]), each timed and named."""
    out = tmp_path / "infer.json"
    variant = "policy.dit.attn_impl=einsum policy.dit.norm_two_pass=false"
    r = subprocess.run([sys.executable, "bench/infer.py", "--config", "tiny", "--batch", "1", "--iters", "2",
                        "--warmup", "1", "--layout", "stacked", "--config-variant", variant,
                        "--rounds", "1", "--json-out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    # --rounds 1: each export timed (its --iters calls) and freed in turn, no interleaved rounds
    assert res["rounds"] == 1 and all(row["timed_calls"] == 2 for row in res["results"])
    assert "round 1 of" not in r.stdout
    assert [(row["layout"], row["config_variant"]) for row in res["results"]] == [("stacked", ""), ("stacked", variant)]
    assert all(row["finite"] and row["p50_ms"] > 0 for row in res["results"])
    base, var = res["exports"]["stacked"], res["exports"][f"stacked {variant}"]
    assert set(res["exports"]) == {"stacked", f"stacked {variant}"}
    assert base["param_leaves"] == var["param_leaves"]  # the same params
    assert f"stacked {variant}" in r.stdout
    # the export's default DiT attention and LayerNorms (two-pass), unless the variant names them
    assert (base["dit_attention"], base["dit_norm"]) == ("reduce", "two_pass")
    assert (var["dit_attention"], var["dit_norm"]) == ("einsum", "one_pass")
    bad = subprocess.run([sys.executable, "bench/infer.py", "--run", str(tmp_path), "--config-variant", "a=b"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "only with a random init" in bad.stderr


@pytest.mark.bench
def test_infer_bench_fused_all_and_fixed_batches(tmp_path):
    """--fused all --fused-batches: an export with a fixed-batch fused function, loaded three ways (every fused
    function, the symbolic one only, the portable one), each row naming what served it (on a CPU: the portable)."""
    out = tmp_path / "infer.json"
    r = subprocess.run([sys.executable, "bench/infer.py", "--config", "tiny", "--batch", "1", "--iters", "2",
                        "--warmup", "1", "--fused", "all", "--fused-batches", "1", "--rounds", "1",
                        "--json-out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert [row["xla_opts"] for row in res["results"]] == ["", "symbolic", "portable"]
    assert all(row["function"] == "portable" and row["finite"] for row in res["results"])
    assert all(row["max_abs_diff"] == 0.0 for row in res["results"])  # one function, the same key: the same actions
    fused = res["exports"]["unstacked+packed"]["fused"]
    assert [x["batch"] for x in fused["static"]] == [1]
    bad = subprocess.run([sys.executable, "bench/infer.py", "--fused-batches", "one"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert bad.returncode == 2 and "--fused-batches" in bad.stderr


@pytest.mark.bench
def test_infer_bench_runs_and_writes_json(tmp_path):
    """bench/infer.py end to end on a tiny random export (CPU), with a config override and the host resize."""
    out = tmp_path / "infer.json"
    r = subprocess.run([sys.executable, "bench/infer.py", "--config", "tiny", "--batch", "1,2", "--iters", "3",
                        "--warmup", "1", "--set", "policy.backbone.fuse_projections=true", "--host-resize",
                        "--xla-opts", "", "--xla-opts", "xla_gpu_graph_min_graph_size=1",
                        "--profile", "--json-out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT,
                       env={**os.environ, "WH0_BENCH_HLO_DIR": str(tmp_path / "hlo")})
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    # one optimised HLO per traced variant (the whole call's trace reads it, without writing it again)
    assert sorted(os.listdir(tmp_path / "hlo")) == [
        "infer_b1_unstacked_packed_default.hlo.txt.gz",
        "infer_b1_unstacked_packed_xla_gpu_graph_min_graph_size_1.hlo.txt.gz"]
    assert [(row["xla_opts"], row["batch"]) for row in res["results"]] == [
        ("", 1), ("", 2), ("xla_gpu_graph_min_graph_size=1", 1), ("xla_gpu_graph_min_graph_size=1", 2)]
    assert {(row["layout"], row["config_variant"]) for row in res["results"]} == {("unstacked+packed", "")}
    assert all(row["finite"] and row["p50_ms"] > 0 and row["fn_p50_ms"] > 0 and row["pre_p50_ms"] > 0
               for row in res["results"])
    assert res["results"][1]["out_shape"] == [2, 16, 102]
    # two variants: timed in 2 rounds by default, the second in the reverse order; --iters 3 -> 2 calls a round
    assert res["rounds"] == 2 and all(row["timed_calls"] == 4 and row["rounds"] == 2 for row in res["results"])
    assert "round 1 of 2: 2 calls each, order default, xla_gpu_graph_min_graph_size=1" in r.stdout
    assert "round 2 of 2: 2 calls each, order xla_gpu_graph_min_graph_size=1, default" in r.stdout
    assert res["overrides"] == ["policy.backbone.fuse_projections=true"] and res["resize_on_device"] is False
    assert "call p50 ms" in r.stdout
    # --profile traces each variant's exported function (no GPU kernels on the CPU, but the trace is read back)
    assert set(res["profiles"]) == {"default", "xla_gpu_graph_min_graph_size=1"}
    assert all(p["wall_ms"] > 0 and "by_kind_ms" in p for p in res["profiles"].values())
    assert all(p["call"]["wall_ms"] > 0 for p in res["profiles"].values())  # the whole call traced too
    # its optimised HLO comes back from the compilation cache, not from a second compile
    first = {row["xla_opts"] or "default": row["first_call_s"] for row in res["results"] if row["batch"] == 1}
    assert all(p["hlo_read_back_s"] < 0.5 * first[k] for k, p in res["profiles"].items()), (res["profiles"], first)


@pytest.mark.bench
def test_attention_bench_runs_and_writes_json(tmp_path):
    """bench/attention.py at a tiny shape: every implementation row (the Pallas one in the interpreter) times, and
    its gradients agree with the float32 einsum path's to bf16 rounding."""
    out = tmp_path / "attn.json"
    r = subprocess.run([sys.executable, "bench/attention.py", "--batch", "2", "--seq", "40", "--heads", "4",
                        "--kv-heads", "2", "--head-dim", "32", "--iters", "2", "--blocks", "16,16,16,16,4,2",
                        "--json-out", str(out)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert [row["impl"] for row in res["rows"]] == [
        "einsum logits float32", "einsum logits bfloat16", "einsum_head_major logits float32",
        "einsum_head_major logits bfloat16", "pallas 16,16,16,16,4,2"]
    assert all("error" not in row and row["ms"] > 0 for row in res["rows"]), res["rows"]
    assert all(0 < row["max_rel_err"] < 3e-2 for row in res["rows"]), res["rows"]
    assert res["flops"] == 6 * 2 * 2 * 4 * 40 * 40 * 32
    assert "TFLOP/s" in r.stdout


@pytest.mark.bench
def test_serve_bench_runs_and_writes_json(tmp_path):
    """bench/serve.py on a tiny random export: robots as client threads against the server, with and without
    batching across connections; every row has its replies, and no call ran at more than --max-batch."""
    out = tmp_path / "serve.json"
    r = subprocess.run([sys.executable, "bench/serve.py", "--config", "tiny", "--robots", "1,2", "--max-batch", "1,2",
                        "--requests", "3", "--image-hw", "48,64", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert [(row["max_batch"], row["robots"]) for row in res["rows"]] == [(1, 1), (1, 2), (2, 1), (2, 2)]
    for row in res["rows"]:
        assert "error" not in row, row
        assert row["replies_per_s"] > 0 and 0 < row["rtt_p50_ms"] <= row["rtt_p90_ms"]
        assert 1 <= row["mean_batch"] <= row["max_batch"]
    assert "replies/s" in r.stdout


def _bench(name: str):
    """The bench script `name` as a module (bench/ on the path while it imports)."""
    sys.path.insert(0, os.path.join(ROOT, "bench"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)


def _suite():
    return _bench("suite")


@pytest.mark.bench
def test_suite_picks_matching_tiles_and_runs_the_step_with_them(tmp_path):
    """bench/suite.py at a tiny config: the attention stage's fastest matching tiles go to the Pallas step; a
    stage without its inputs is skipped, not failed."""
    suite = _suite()
    rows = [{"impl": "einsum logits float32", "ms": 1.0, "max_rel_err": 1e-3},
            {"impl": "pallas 64,64,32,32,4,2", "ms": 3.0, "max_rel_err": 1e-3},
            {"impl": "pallas 32,32,32,32,4,2", "ms": 2.0, "max_rel_err": 0.5},   # fast but wrong
            {"impl": "pallas 128,64,64,32,8,2", "error": "shared memory"}]
    assert suite.pick_tiles(rows, 3e-2) == "64,64,32,32,4,2"
    assert suite.pick_tiles(rows[:1], 3e-2) is None
    out = tmp_path / "suite.json"
    r = subprocess.run([sys.executable, "bench/suite.py", "--config", "tiny", "--batch", "2",
                        "--stages", "attention,train_pallas,peer_step,variants", "--tiles", "16,16,16,16,4,2",
                        "--variant", "mu_bf16", "--variant", "command_buffers_off",
                        "--attention-args", "--batch 2 --seq 40 --heads 4 --kv-heads 2 --head-dim 32 --iters 2",
                        "--train-args", "--steps 1 --warmup 1", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    st = json.loads(out.read_text())["stages"]
    assert list(st) == ["attention", "train_pallas", "peer_step", "variants"]
    assert st["attention"]["picked_tiles"] == "16,16,16,16,4,2"
    row = st["train_pallas"]["row"]
    assert st["train_pallas"]["tiles"] == "16,16,16,16,4,2" and row["attn"] == "pallas" and row["samples_per_s"] > 0
    assert row["remat"] == "projections_and_flash" and row["softcap_applied"]
    assert st["peer_step"] == {"skipped": "no --peer-dir"}
    assert "train_pallas  | ok" in r.stdout
    # The variants stage: each option alone on the base that ran (pallas, the same tiles).
    var = st["variants"]
    assert var["base"] == "pallas" and var["base_samples_per_s"] == row["samples_per_s"]
    mu, cb = var["runs"]["mu_bf16"]["row"], var["runs"]["command_buffers_off"]["row"]
    assert mu["set"]["optim.mu_dtype"] == "bfloat16"
    assert mu["attn"] == "pallas" and mu["samples_per_s"] > 0
    assert mu["set"]["policy.backbone.attn_blocks"] == [16, 16, 16, 16, 4, 2]
    assert mu["set"]["policy.backbone.vision_attn_impl"] == "cudnn"
    # A variant of XLA flags reaches the step's process (the row records its XLA_FLAGS); the base's options stay.
    assert "--xla_gpu_enable_command_buffer=" in cb["xla_flags"]
    assert "optim.mu_dtype" not in cb["set"]
    assert cb["set"]["policy.backbone.attn_blocks"] == [16, 16, 16, 16, 4, 2]
    assert "  mu_bf16              | ok" in r.stdout


@pytest.mark.bench
def test_dit_sample_bench_times_each_attention(tmp_path):
    """bench/dit_sample.py, through the suite's dit stage: one row per DiT attention at batch 1, the same actions
    from each (off CUDA the fused kernels are the reduce path, so exactly those); the infer stage after it exports
    with its pick."""
    out = tmp_path / "suite.json"
    r = subprocess.run([sys.executable, "bench/suite.py", "--config", "tiny", "--stages", "infer,dit", "--dit-args",
                        "--batch 1 --block-tiles fc2_k_step=256,row_loop=false --iters 2 --warmup 1",
                        "--infer-args", "--iters 2 --warmup 1", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    stages = json.loads(out.read_text())["stages"]
    assert list(stages) == ["dit", "infer"]  # the dit stage first, whatever the order asked
    st = stages["dit"]
    assert st["picked"] == _suite().pick_dit(st["results"]) and stages["infer"]["dit_attention"] == st["picked"]
    assert "error" not in stages["infer"] and stages["infer"]["results"][0]["p50_ms"] > 0
    attns = ("reduce", "pallas", "block", "block[fc2_k_step=256,row_loop=false]")
    # each row in the export's LayerNorm formula (two-pass), as its name says
    assert [(q["batch"], q["attn"]) for q in st["results"]] == [(1, a + "/two_pass") for a in attns]
    assert all(q["finite"] and q["p50_ms"] > 0 and q["max_abs"] > 0 for q in st["results"])
    for q in st["results"]:
        assert q["max_abs_diff"] == 0, q
    assert "dit           | ok       | b1 reduce" in r.stdout


def test_dit_rows_name_the_block_tiles():
    """A dit row of the block kernels with other tiles -> the export's attn_impl and block_tiles; the tiles parse
    into dit_block.Tiles, and a bad field or value is named."""
    from wh0_jax.kernels import dit_block

    dit_sample = _bench("dit_sample")

    Row = dit_sample.Row
    assert dit_sample.parse_row(dit_sample.block_row("fc2_k_step=256,row_loop=false")) == Row(
        "block", "fc2_k_step=256,row_loop=false")
    assert dit_sample.parse_row("reduce") == Row("reduce") and dit_sample.parse_row("block") == Row("block")
    # the whole grammar, written and read back by the one pair of functions
    for row in (Row("reduce", opts=2), Row("pallas", two_pass=True), Row("block", "num_warps=8,fc2=64", 1, True)):
        assert dit_sample.parse_row(dit_sample.row_name(row)) == row
    assert dit_sample.row_name(Row("block", "fc2=64", 1, True)) == "block[fc2=64]+opts#1/two_pass"
    for bad in ("", "reduce+opts#", "block[fc2=64", "reduce/two_pass+opts#1"):
        with pytest.raises(ValueError, match="row name"):
            dit_sample.parse_row(bad)
    t = dit_block.tiles_of(" fc2_k_step=256, row_loop=false ,")
    assert t == dit_block.Tiles(fc2_k_step=256, row_loop=False)
    for bad, what in (("nope=1", "nope=1"), ("fc2=x", "integer"), ("row_loop=maybe", "true or false"),
                      ("fc2", "FIELD=VALUE")):
        with pytest.raises(ValueError, match=what):
            dit_block.tiles_of(bad)


@pytest.mark.bench
def test_dit_sample_times_each_attention_again_with_xla_options(tmp_path):
    """--xla-opts: every attention once more, compiled with the options (rows ATTN+opts#i, the same actions);
    --other-norms: every row once more with the other LayerNorm formula (the export's is two-pass, ATTN/two_pass;
    the other one-pass, ATTN: the same actions to float rounding); --profile traces each; a malformed option is
    refused; the suite hands such picks to the export with and without their options, and with their norms."""
    out = tmp_path / "dit.json"
    r = subprocess.run([sys.executable, "bench/dit_sample.py", "--config", "tiny", "--batch", "1", "--attn", "reduce",
                        "--iters", "3", "--xla-opts", "xla_cpu_enable_fast_math=false", "--profile", "--other-norms",
                        "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    rows = res["results"]
    assert [q["attn"] for q in rows] == ["reduce/two_pass", "reduce", "reduce+opts#1/two_pass", "reduce+opts#1"]
    # four rows: timed in 2 interleaved rounds by default, --iters 3 -> 2 calls a round
    assert all(q["rounds"] == 2 and q["timed_calls"] == 4 for q in rows)
    assert rows[0]["xla_opts"] == {} and rows[2]["xla_opts"] == {"xla_cpu_enable_fast_math": False}
    assert rows[2]["max_abs_diff"] == 0 and rows[2]["p50_ms"] > 0
    for q in (rows[1], rows[3]):  # another variance formula: float32 rounding away, not more
        assert 0 < q["max_abs_diff"] <= 1e-4 * q["max_abs"], q
    # --profile: each row traced (no GPU here: the trace holds no kernels, the wall time is real)
    assert all(q["profile"]["wall_ms"] > 0 and q["profile"]["kernels_per_step"] == 0 for q in rows)
    bad = subprocess.run([sys.executable, "bench/dit_sample.py", "--config", "tiny", "--xla-opts", "novalue"],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert bad.returncode != 0 and "--xla-opts" in bad.stderr and "KEY=VALUE" in bad.stderr
    suite = _suite()
    assert suite.dit_export_args("reduce+opts#1", rows) == [
        "--set", "policy.dit.attn_impl=reduce", "--set", "policy.dit.norm_two_pass=false", "--xla-opts", "",
        "--xla-opts", "xla_cpu_enable_fast_math=false"]
    assert suite.dit_export_args("block[row_loop=false]/two_pass", []) == [
        "--set", "policy.dit.attn_impl=block", "--set", "policy.dit.block_tiles=row_loop=false",
        "--set", "policy.dit.norm_two_pass=true"]
    assert suite.dit_export_args("block[num_warps=8]", []) == [
        "--set", "policy.dit.attn_impl=block", "--set", "policy.dit.block_tiles=num_warps=8",
        "--set", "policy.dit.norm_two_pass=false"]


@pytest.mark.bench
def test_rms_norm_bench_runs_and_writes_json(tmp_path):
    """bench/rms_norm.py at a tiny shape: a row per norm kind and implementation (the kernel in the interpreter),
    each timed, the kernel's gradients within bf16 rounding of XLA's."""
    out = tmp_path / "norm.json"
    r = subprocess.run([sys.executable, "bench/rms_norm.py", "--batch", "2", "--seq", "9", "--width", "48",
                        "--iters", "2", "--blocks", "8,1,4", "--blocks", "16,4,4", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert [(row["kind"], row["impl"]) for row in res["rows"]] == [
        (k, i) for k in ("pre_attn", "pre_mlp", "post") for i in ("xla", "pallas 8,1,4", "pallas 16,4,4")]
    assert all("error" not in row and row["ms"] > 0 for row in res["rows"]), res["rows"]
    assert all(row["max_rel_err"] < 2e-2 for row in res["rows"]), res["rows"]
    assert res["shape"] == [2, 9, 48] and "GB/s" in r.stdout


def test_every_suite_variant_names_real_config_keys_and_xla_flags():
    """Each entry of the suite's VARIANTS overrides keys the paper config has (with values it takes) and passes
    XLA_FLAGS in --flag=value form, so no variant fails on the GPU for a typo."""
    from wh0_jax import configs

    suite = _suite()
    cfg = configs.get("paligemma2_3b_224")
    for name, (args, flags) in suite.VARIANTS.items():
        sets = [args[i + 1] for i, x in enumerate(args) if x == "--set"]
        assert len(sets) * 2 == len(args), name
        # As train_step.py hands them over: override parses each value as the CLI does (quotes keep a string).
        configs.override(cfg, dict(kv.split("=", 1) for kv in sets))
        assert all(f.startswith("--xla_") and "=" in f for f in flags.split()), (name, flags)
    args, flags = suite.VARIANTS["no_scan_cublas"]
    assert "policy.backbone.scan_layers=false" in args and flags == "--xla_gpu_enable_triton_gemm=false"


def test_pick_dit_takes_the_fastest_that_matches():
    rows = [{"batch": 1, "attn": "reduce", "p50_ms": 5.0, "finite": True, "max_abs_diff": 0.0, "max_abs": 2.0},
            {"batch": 1, "attn": "pallas", "p50_ms": 1.0, "finite": True, "max_abs_diff": 0.5, "max_abs": 2.0},
            {"batch": 1, "attn": "block", "error": "CompileError: out of shared memory"},
            {"batch": 1, "attn": "einsum", "p50_ms": 0.5, "finite": False, "max_abs_diff": 0.0, "max_abs": 2.0},
            {"batch": 4, "attn": "block", "p50_ms": 0.1, "finite": True, "max_abs_diff": 0.0, "max_abs": 2.0},
            {"batch": 1, "attn": "block2", "p50_ms": 4.0, "finite": True, "max_abs_diff": 0.05, "max_abs": 2.0}]
    suite = _suite()
    assert suite.pick_dit(rows) == "block2"  # pallas' actions differ, block failed, einsum is not finite
    assert suite.pick_dit(rows[2:4]) is None


@pytest.mark.bench
def test_dispatch_bench_counts_leaves_and_times_calls(tmp_path):
    """bench/dispatch.py at the tiny config: the param leaves of each export layout (unstacking adds leaves), and
    one timed row per argument count."""
    out = tmp_path / "dispatch.json"
    r = subprocess.run([sys.executable, "bench/dispatch.py", "--config", "tiny", "--args", "1,50", "--iters", "5",
                        "--json-out", str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["param_leaves"]["unstacked+packed"] > res["param_leaves"]["stacked"] > 0
    assert [x["args"] for x in res["results"]] == [1, 50] and all(x["p50_us"] > 0 for x in res["results"])


def test_kernel_resources_finds_each_pallas_kernel_with_its_launch():
    """bench/kernel_resources.py's capture (no GPU, no triton): the flash attention's value and gradient lower to
    its forward, dk/dv and dq Triton kernels with the tiles' warps and stages, and the DiT block primitive to its
    four kernels, each layer a call site of the same four."""
    kr = _bench("kernel_resources")

    ks = kr.flash_kernels("32,32,16,16,8,3,1", batch=2)
    assert [k["name"] for k in ks] == ["flash_attention_fwd", "flash_attention_dkv_grouped", "flash_attention_dq"]
    assert all(k["num_warps"] == 8 and k["num_stages"] == 3 and "tt.dot" in k["ttir"] for k in ks)
    # the backward kernels' own warps and stages (8th and 9th fields)
    ks = kr.flash_kernels("32,32,16,16,8,3,0,4,1", batch=2)
    assert [(k["name"], k["num_warps"], k["num_stages"]) for k in ks] == [
        ("flash_attention_fwd", 8, 3), ("flash_attention_dkv", 4, 1), ("flash_attention_dq", 4, 1)]
    dit = kr.distinct(kr.dit_kernels("tiny", "block", "num_warps=2"))
    assert [k["name"] for k in dit] == ["dit_block_qkv", "dit_block_attn_proj", "dit_block_fc1", "dit_block_fc2"]
    from wh0_jax import configs
    depth = configs.get("tiny").policy.dit.depth
    assert all(k["sites"] == depth and k["num_warps"] == 2 for k in dit), [(k["name"], k["sites"]) for k in dit]


def _gpu_compile():
    return _bench("gpu_compile")


def test_gpu_compile_counts_each_launch_of_the_optimised_module():
    """bench/gpu_compile.py's counter on an optimised module (the CPU's here): a scan body's kernels count once per
    trip, the rest once, and each kernel keeps its op_name for the model area; a module without ENTRY is an error."""
    import jax
    import jax.numpy as jnp

    gc = _gpu_compile()

    def f(x):
        def body(c, _):
            return jnp.tanh(c @ c) + 1.0, None

        c, _ = jax.lax.scan(body, x, None, length=5)
        return (c * 2.0).sum()

    text = jax.jit(f).lower(jnp.ones((8, 8))).compile().as_text()
    ks = gc.launches(text)
    loop = [k for k in ks if "/while/body/" in k[2]]
    assert loop and all(n == 5 for *_, n in loop)
    assert all(n == 1 for *_, tag, n in ks if "/while/" not in tag)
    s = gc.summarize(text)
    assert s["kernels"] == 5 * len(loop) + len(ks) - len(loop)
    assert sum(s["by_opcode"].values()) == s["kernels"] and "while" not in s["by_opcode"]
    nested = (
        "%inner (p: f32[]) -> f32[] {\n  %p = f32[] parameter(0)\n"
        "  ROOT %fusion.1 = f32[] fusion(%p), kind=kLoop, calls=%x, metadata={op_name=\"jit(s)/llm/DecoderBlock/add\"}\n}\n"
        "%outer (q: f32[]) -> f32[] {\n  %q = f32[] parameter(0)\n"
        "  ROOT %while.2 = f32[] while(%q), condition=%c, body=%inner, backend_config={\"known_trip_count\":{\"n\":\"26\"}}\n}\n"
        "ENTRY %main (r: f32[]) -> f32[] {\n  %r = f32[] parameter(0)\n"
        "  %while.3 = f32[] while(%r), condition=%c, body=%outer, backend_config={\"known_trip_count\":{\"n\":\"3\"}}\n"
        "  ROOT %custom-call.4 = f32[] custom-call(%while.3), custom_call_target=\"__gpu$xla.gpu.triton\", "
        "metadata={op_name=\"jit(s)/DiT.denoise/blocks_0/qkv\"}\n}\n")
    assert gc.summarize(nested) == {"kernels": 79, "by_area": {"llm": 78, "dit": 1},
                                    "by_opcode": {"fusion": 78, "custom-call": 1}, "distinct_instructions": 2}
    with pytest.raises(ValueError, match="ENTRY"):
        gc.launches(nested.replace("ENTRY ", ""))


def test_gpu_compile_traffic_counts_what_each_launch_touches():
    """bench/gpu_compile.py's traffic estimate: a fusion reads its operands and writes its result, a loop body's
    launches count per trip, a dynamic-update-slice into a buffer in place moves only the update, a fusion that
    reads a stack only through a dynamic slice reads the slice (a table through a gather its rows), and a library
    call's s8 workspace is left out."""
    gc = _gpu_compile()
    text = (
        "%ew (a: f32[1024], b: f32[1024]) -> f32[1024] {\n  %a = f32[1024]{0} parameter(0)\n"
        "  %b = f32[1024]{0} parameter(1)\n  ROOT %add.1 = f32[1024]{0} add(%a, %b)\n}\n"
        "%dus (buf: bf16[8,256], u: bf16[1,256], i: s32[]) -> bf16[8,256] {\n  %buf = bf16[8,256]{1,0} parameter(0)\n"
        "  %u = bf16[1,256]{1,0} parameter(1)\n  %i = s32[] parameter(2)\n  %z = s32[] constant(0)\n"
        "  ROOT %d = bf16[8,256]{1,0} dynamic-update-slice(%buf, %u, %i, %z)\n}\n"
        "%ds (st: f32[8,256], i: s32[]) -> bf16[1,256] {\n  %st = f32[8,256]{1,0} parameter(0)\n"
        "  %i = s32[] parameter(1)\n  %z = s32[] constant(0)\n"
        "  %sl = f32[1,256]{1,0} dynamic-slice(%st, %i, %z), dynamic_slice_sizes={1,256}\n"
        "  ROOT %c = bf16[1,256]{1,0} convert(%sl)\n}\n"
        "%body (p: (f32[1024], bf16[8,256], f32[8,256], s32[])) -> (f32[1024], bf16[8,256], f32[8,256], s32[]) {\n"
        "  %p = (f32[1024]{0}, bf16[8,256]{1,0}, f32[8,256]{1,0}, s32[]) parameter(0)\n"
        "  %x = f32[1024]{0} get-tuple-element(%p), index=0\n  %buf = bf16[8,256]{1,0} get-tuple-element(%p), index=1\n"
        "  %st = f32[8,256]{1,0} get-tuple-element(%p), index=2\n  %i = s32[] get-tuple-element(%p), index=3\n"
        "  %w = bf16[1,256]{1,0} fusion(%st, %i), kind=kLoop, calls=%ds, metadata={op_name=\"jit(s)/llm/slice\"}\n"
        "  %y = f32[1024]{0} fusion(%x, %x), kind=kLoop, calls=%ew, metadata={op_name=\"jit(s)/llm/add\"}\n"
        "  %n = bf16[8,256]{1,0} fusion(%buf, %w, %i), kind=kLoop, calls=%dus, metadata={op_name=\"jit(s)/llm/dus\"}\n"
        "  ROOT %t = (f32[1024]{0}, bf16[8,256]{1,0}, f32[8,256]{1,0}, s32[]) tuple(%y, %n, %st, %i)\n}\n"
        "%gat (tab: bf16[1000,256], ids: s32[4,1]) -> bf16[4,256] {\n  %tab = bf16[1000,256]{1,0} parameter(0)\n"
        "  %ids = s32[4,1]{1,0} parameter(1)\n  ROOT %g = bf16[4,256]{1,0} gather(%tab, %ids), offset_dims={1}, "
        "collapsed_slice_dims={0}, start_index_map={0}, index_vector_dim=1, slice_sizes={1,256}\n}\n"
        "ENTRY %main (q: (f32[1024], bf16[8,256], f32[8,256], s32[]), m: bf16[64,64], tab: bf16[1000,256], "
        "ids: s32[4,1]) -> bf16[64,64] {\n"
        "  %q = (f32[1024]{0}, bf16[8,256]{1,0}, f32[8,256]{1,0}, s32[]) parameter(0)\n"
        "  %m = bf16[64,64]{1,0} parameter(1)\n  %tab = bf16[1000,256]{1,0} parameter(2)\n"
        "  %ids = s32[4,1]{1,0} parameter(3)\n"
        "  %emb = bf16[4,256]{1,0} fusion(%tab, %ids), kind=kLoop, calls=%gat, "
        "metadata={op_name=\"jit(s)/PaliGemma/PaliGemma.embed_image/img/gather\"}\n"
        "  %wl = (f32[1024]{0}, bf16[8,256]{1,0}, f32[8,256]{1,0}, s32[]) while(%q), condition=%c, body=%body, "
        "backend_config={\"known_trip_count\":{\"n\":\"8\"}}\n"
        "  %g = (bf16[64,64]{1,0}, s8[4194304]{0}) custom-call(%m, %m), custom_call_target=\"__cublas$gemm\", "
        "metadata={op_name=\"jit(s)/DiT.denoise/blocks_0/qkv\"}\n"
        "  ROOT %r = bf16[64,64]{1,0} get-tuple-element(%g), index=0\n}\n")
    t = gc.traffic(text)
    # the add; the f32 slice read and its bf16 write; the update read and written; two s32 indices
    per_trip = 3 * 1024 * 4 + (256 * 4 + 256 * 2) + 2 * 256 * 2 + 2 * 4
    assert t["by_area"]["llm"] * 1e9 == pytest.approx(8 * per_trip)
    assert t["by_area"]["dit"] * 1e9 == pytest.approx(3 * 64 * 64 * 2)      # two operands + the result, no s8
    assert t["by_area"]["vision"] * 1e9 == pytest.approx(2 * 4 * 256 * 2 + 4 * 4)  # the rows, not the table
    assert t["gb"] == pytest.approx(sum(t["by_area"].values())) == pytest.approx(sum(t["by_kind"].values()))
    assert t["by_kind"]["gemm"] == t["by_area"]["dit"] and t["top"][0][:2] == ["y", "fusion"]
    kinds = [("custom-call", 'custom_call_target="__gpu$xla.gpu.triton", backend_config="gemm"', "pallas"),
             ("custom-call", 'custom_call_target="__cublas$lt$matmul"', "gemm"),
             ("custom-call", 'custom_call_target="__cudnn$fmhaSoftmax"', "other"),
             ("fusion", 'backend_config={"fusion_backend_config":{"kind":"__triton_nested_gemm_fusion"}}', "gemm"),
             ("fusion", 'backend_config={"fusion_backend_config":{"kind":"__triton"}}', "other"), ("copy", "", "copy")]
    assert [gc._kind(op, line) for op, line, _ in kinds] == [k for *_, k in kinds]
    with pytest.raises(ValueError, match="ENTRY"):
        gc.traffic(text.replace("ENTRY ", ""))


def test_gpu_compile_reads_the_cuda_graphs_of_a_thunk_sequence():
    """bench/gpu_compile.py's reading of XLA's thunk sequence: kernels nested in a command buffer are in a graph,
    those before it and inside a while loop's body outside one are not; control thunks launch nothing."""
    gc = _gpu_compile()
    text = ("001: kCustomKernel  [source | next=000 (1)] loop_convert_fusion grid: [9, 1, 1]\n"
            "002: kConvolution   [prev=001 (1) | next=000 (1)] kConvolution\n"
            "000: kCommandBuffer [prev=002 (1) | sink] \n"
            "    001: kCustomKernel [source | next=002 (1)] a grid: [1, 1, 1]\n"
            "    002: kCublasLtMatmul [prev=001 (1) | sink] b\n"
            "003: kWhile [source | sink]\n"
            "    004: kCustomKernel [source | sink] c grid: [1, 1, 1]\n"
            "    005: kCommandBuffer [source | sink]\n"
            "        006: kCustomKernel [source | sink] d grid: [1, 1, 1]\n"
            "    007: kCopy [source | sink] e\n")
    assert gc.graph_summary(text) == {"graphs": 2, "in_graphs": 3, "outside": 4,
                                      "outside_kinds": {"kCustomKernel": 2, "kConvolution": 1, "kCopy": 1}}
    assert gc.graph_summary("") == {"graphs": 0, "in_graphs": 0, "outside": 0, "outside_kinds": {}}


def test_gpu_compile_targets_and_gpu_paths():
    """The target descriptions name their card and memory; an unknown target is named; inside gpu_paths the model
    sees a GPU backend and the target's cuDNN, and outside it jax's own answers are back."""
    import jax
    from jax._src.cudnn import fused_attention_stablehlo as fa

    gc = _gpu_compile()
    h100, h200 = gc.target_config("h100"), gc.target_config("h200")
    assert gc.target_field(h100, "device_description_str") == "NVIDIA H100 80GB HBM3"
    assert int(gc.target_field(h100, "device_memory_size")) == 81559 * 2 ** 20
    assert int(gc.target_field(h200, "device_memory_size")) == 143771 * 2 ** 20
    with pytest.raises(ValueError, match="h100"):
        gc.target_config("b200")
    before = (jax.default_backend, fa.check_cudnn_version, fa.check_compute_capability)
    with gc.gpu_paths(90800, 9.0):
        assert jax.default_backend() == "gpu" and fa.check_cudnn_version() == 90800
        assert fa.check_compute_capability("9.0") and not fa.check_compute_capability("10.0")
    assert (jax.default_backend, fa.check_cudnn_version, fa.check_compute_capability) == before
    assert jax.default_backend() == "cpu"


def _has_cuda_plugin() -> bool:
    try:
        return importlib.util.find_spec("jax_plugins.xla_cuda12") is not None
    except ImportError:  # no jax_plugins package at all
        return False


@pytest.mark.skipif(not _has_cuda_plugin(), reason="needs jax's CUDA plugin (deviceless GPU compile)")
@pytest.mark.bench
def test_gpu_compile_runs_each_program_for_an_h100(tmp_path):
    """With the CUDA plugin installed, the tiny config's three programs compile for an H100 without a device."""
    out = tmp_path / "gc.json"
    r = subprocess.run([sys.executable, "bench/gpu_compile.py", "--config", "tiny", "--what", "dit,export,train",
                        "--train-batch", "2", "--dit-attention", "reduce", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=900, cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert r.returncode == 0, r.stderr[-3000:]
    rows = json.loads(out.read_text())["results"]
    assert [q["program"] for q in rows] == ["dit", "export", "train"]
    assert all(q["kernels"] > 0 and q["memory_gib"]["argument"] > 0 for q in rows)
    assert all(q["graphs"] >= 1 and q["in_graphs"] > 0 for q in rows)  # XLA's command buffers, from its thunks
    assert rows[1]["by_area"].get("dit", 0) > 0 and rows[2]["by_area"].get("llm", 0) > 0
    assert all(q["traffic"]["gb"] > 0 and q["traffic"]["by_kind"].get("gemm", 0) > 0 for q in rows)
    assert "GB moved a run by its shapes" in r.stdout


@pytest.mark.bench
def test_train_run_bench_measures_wh0_train_beside_the_bare_step(tmp_path):
    """bench/train_run.py: `wh0 train` over real shards (a tiny demo) and the bare step, with the checkpoint's
    blocking time, its background write and its cost to the run."""
    from wh0_jax.data import build_demo

    data = build_demo(str(tmp_path / "demo"), image_size=28, counts={"train": {"wmh": 4, "teleop": 2}})
    out = tmp_path / "train_run.json"
    r = subprocess.run([sys.executable, "-m", "wh0_jax.cli", "bench", "train-run", "--config", "tiny", "--data",
                        data, "--steps", "8", "--ckpt-every", "4", "--log-every", "2", "--bare-steps", "2",
                        "--json-out", str(out)], capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    train, bare = res["train"], res["bare"]
    assert train["batch"] == 4 and train["clean_windows"] == 1 and train["samples_per_s"] > 0
    assert abs(train["samples_per_s"] - 4 / train["step_s"]) < 1e-6
    assert bare["samples_per_s"] > 0 and abs(res["ratio"] - train["samples_per_s"] / bare["samples_per_s"]) < 1e-9
    (c,) = train["checkpoints"]
    assert c["step"] == 4 and c["save_s"] > 0 and c["lost_s"] >= c["save_s"] and c["after_windows"] == 2
    assert c["write_s"] > 0  # reported at the latest with the next save, which waits for this one
    assert "wh0 train / bare" in r.stdout and res["commit"] and res["command"].startswith("python bench/")


@pytest.mark.bench
def test_call_gaps_bench_runs_and_reports_a_refused_option(tmp_path):
    """bench/call_gaps.py on the tiny DiT: dispatch, call and queued times for reused and fresh inputs; an XLA
    option this jax does not know is a failed row beside the others."""
    out = tmp_path / "gaps.json"
    r = subprocess.run([sys.executable, "bench/call_gaps.py", "--config", "tiny", "--batch", "1", "--attn", "reduce",
                        "--iters", "4", "--xla-opts", "xla_no_such_option=true", "--json-out", str(out)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    ok = [row for row in res["results"] if "error" not in row]
    assert [row["inputs"] for row in ok] == ["same", "fresh"]
    assert all(0 < row["dispatch_ms"] and 0 < row["queued_ms"] and 0 < row["call_ms"] for row in ok)
    (bad,) = [row for row in res["results"] if "error" in row]
    assert "xla_no_such_option" in bad["error"] and "call - queued" in r.stdout
