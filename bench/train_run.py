#!/usr/bin/env python3
"""`wh0 train`'s own throughput over real shards (loader, metrics and checkpoints included) beside the bare step.

Runs `wh0 train` for --steps steps with a checkpoint every --ckpt-every steps into a scratch run directory, then
the bare step of the same config and batch (`train_step.py`'s measurement: random data already on the device).
Both run in their own subprocess. From the run's metrics.jsonl (one line per --log-every steps):

  train samples/s     over the windows before the first checkpoint, the first window (compilation) left out
  ratio               that against the bare step's samples/s (the loader, host work and metrics' cost)
  per checkpoint      save_s: the time the loop was blocked in the save (ckpt_save_s: the device-to-host copy,
                      and any wait for the previous save); write_s: start of the save to its commit (the background
                      write); lost_s: save_s plus the extra time of the windows up to the next checkpoint over
                      the pre-checkpoint step time (what the checkpoint cost the run)

    python bench/train_run.py --config paligemma2_3b_224 --data DEMO_DIR --steps 40 --ckpt-every 20 \
        --log-every 5 --json-out train_run.json
    python bench/train_run.py --config tiny --data DIR --steps 6 --ckpt-every 3 --log-every 1   # CPU smoke test
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

from _common import header, write_json

HERE = os.path.dirname(os.path.abspath(__file__))


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paligemma2_3b_224")
    p.add_argument("--data", required=True, help="dataset directory (real shards: `wh0 data demo`, a conversion)")
    p.add_argument("--batch", type=int, default=None, help="data.batch_size (default: the config's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (both runs)")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--ckpt-every", type=int, default=20)
    p.add_argument("--log-every", type=int, default=5, help="metrics window (steps)")
    p.add_argument("--bare-steps", type=int, default=10, help="timed steps of the bare step")
    p.add_argument("--run-dir", default=None, help="keep the run here (default: a scratch directory, removed)")
    p.add_argument("--no-bare", action="store_true", help="skip the bare step")
    p.add_argument("--timeout", type=int, default=1800, help="seconds per subprocess")
    p.add_argument("--json-out", default=None)
    return p.parse_args(argv)


def windows(metrics: list[dict], batch: int, ckpt_every: int, steps: int) -> dict:
    """Throughput and checkpoint cost from metrics.jsonl rows (see the module docstring)."""
    rows = sorted((r for r in metrics if "step_time" in r), key=lambda r: r["step"])
    if len(rows) < 3:
        raise ValueError(f"{len(rows)} metrics windows: run more steps than 2 x --log-every")
    ckpts = [s for s in range(ckpt_every, steps, ckpt_every)]  # the final save ends the run: not counted
    first = ckpts[0] if ckpts else steps
    # A window's rows: `step` its last step, `step_time` its mean; window i spans (prev step, step].
    spans, prev = [], 0
    for r in rows:
        spans.append((prev, r["step"], r))
        prev = r["step"]
    clean = [(a, b, r) for a, b, r in spans[1:] if b <= first]
    if not clean:
        raise ValueError(f"no window between the compilation and the first checkpoint (step {first}): raise "
                         f"--ckpt-every or lower --log-every")
    clean_steps = sum(b - a for a, b, _ in clean)
    clean_time = sum((b - a) * r["step_time"] for a, b, r in clean)
    step_s = clean_time / clean_steps
    by_step = {r["step"]: r for r in metrics}
    written = {int(r["ckpt_write_step"]): r["ckpt_write_s"] for r in metrics if "ckpt_write_step" in r}
    per_ckpt = []
    for c in ckpts:
        nxt = min([s for s in ckpts if s > c] + [steps])
        after = [(a, b, r) for a, b, r in spans if a >= c and b <= nxt]
        extra = sum((b - a) * r["step_time"] for a, b, r in after) - sum(b - a for a, b, _ in after) * step_s
        save_s = by_step.get(c, {}).get("ckpt_save_s")
        per_ckpt.append({"step": c, "save_s": save_s, "write_s": written.get(c), "after_windows": len(after),
                         "after_step_s": (sum((b - a) * r["step_time"] for a, b, r in after) /
                                          max(sum(b - a for a, b, _ in after), 1)),
                         "lost_s": (save_s or 0.0) + max(extra, 0.0)})
    return {"batch": batch, "step_s": step_s, "samples_per_s": batch / step_s, "clean_windows": len(clean),
            "data_wait_s": sum((b - a) * r.get("data_wait", 0.0) for a, b, r in clean) / clean_steps,
            "checkpoints": per_ckpt}


def run_train(a, run_dir: str) -> dict:
    args = [sys.executable, "-m", "wh0_jax.cli", "train", "--config", a.config, "--data", a.data, "--out", run_dir,
            "--steps", str(a.steps), "--set", f"train.ckpt_every={a.ckpt_every}", "--set",
            f"train.log_every={a.log_every}", "--quiet"]
    if a.batch is not None:
        args += ["--set", f"data.batch_size={a.batch}"]
    if not any(kv.startswith("data.framing=") for kv in a.set):
        # The shards' framing, so that a paper config runs on the demo's (centre-crop) shards; the step is the same.
        from wh0_jax.data import read_manifest, records

        args += ["--set", f"data.framing={records.framing_of(read_manifest(a.data))}"]
    for kv in a.set:
        args += ["--set", kv]
    from wh0_jax.train.cli import GPU_MEM_FRACTION

    env = {"XLA_PYTHON_CLIENT_MEM_FRACTION": GPU_MEM_FRACTION, **os.environ}
    t0 = time.perf_counter()
    r = subprocess.run(args, capture_output=True, text=True, timeout=a.timeout, env=env)
    if r.returncode != 0:
        raise RuntimeError(f"wh0 train exited {r.returncode}:\n{r.stderr[-3000:]}")
    with open(os.path.join(run_dir, "metrics.jsonl")) as f:
        metrics = [json.loads(line) for line in f]
    with open(os.path.join(run_dir, "config.json")) as f:
        cfg = json.load(f)
    out = windows(metrics, cfg["data"]["batch_size"], a.ckpt_every, a.steps)
    out.update(wall_s=time.perf_counter() - t0, prompt_len=cfg["data"]["prompt_len"])
    return out


def run_bare(a, batch: int, prompt_len: int) -> dict:
    spec = {"config": a.config, "batch": batch, "remat": None, "attn": None, "prompt_len": prompt_len,
            "steps": a.bare_steps, "warmup": 2, "devices": 1, "set": dict(kv.split("=", 1) for kv in a.set),
            "profile": False}
    from wh0_jax.train.cli import GPU_MEM_FRACTION

    env = {"XLA_PYTHON_CLIENT_MEM_FRACTION": GPU_MEM_FRACTION, **os.environ}
    r = subprocess.run([sys.executable, os.path.join(HERE, "train_step.py"), "--one", json.dumps(spec)],
                       capture_output=True, text=True, timeout=a.timeout, env=env)
    lines = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]
    if not lines:
        raise RuntimeError(f"bare step exited {r.returncode}:\n{r.stderr[-3000:]}")
    row = json.loads(lines[-1][7:])
    return {k: row[k] for k in ("step_s_median", "step_s_p10", "step_s_p90", "samples_per_s", "device")}


def main(argv=None):
    a = parse(argv)
    scratch = a.run_dir is None
    run_dir = a.run_dir or tempfile.mkdtemp(prefix="wh0_train_run_")
    if not scratch and os.path.exists(os.path.join(run_dir, "ckpt")):
        print(f"train_run: {run_dir} already holds a run; give a new --run-dir", file=sys.stderr)
        return 2
    try:
        train = run_train(a, run_dir)
    finally:
        if scratch:
            shutil.rmtree(run_dir, ignore_errors=True)
    bare = None if a.no_bare else run_bare(a, train["batch"], train["prompt_len"])
    ratio = train["samples_per_s"] / bare["samples_per_s"] if bare else None
    print(f"\n{a.config}, batch {train['batch']}, {a.steps} steps, checkpoint every {a.ckpt_every}, windows of "
          f"{a.log_every}")
    print(f"  wh0 train   {train['samples_per_s']:10.2f} samples/s  ({train['step_s']:.4f} s/step over "
          f"{train['clean_windows']} windows before the first checkpoint, data wait "
          f"{train['data_wait_s'] * 1e3:.1f} ms/step)")
    if bare:
        print(f"  bare step   {bare['samples_per_s']:10.2f} samples/s  ({bare['step_s_median']:.4f} s/step median)"
              f"  ->  wh0 train / bare {ratio:.3f}")
    print("  checkpoint |   save_s (blocking) |  write_s (to commit) |  after s/step |  lost_s")
    for c in train["checkpoints"]:
        w = "-" if c["write_s"] is None else f"{c['write_s']:.3f}"
        s = "-" if c["save_s"] is None else f"{c['save_s']:.3f}"
        print(f"  {c['step']:>10} | {s:>19} | {w:>20} | {c['after_step_s']:13.4f} | {c['lost_s']:7.3f}")
    if a.json_out:
        write_json(a.json_out, {**header("train_run", "train_run.py", argv), "train": train, "bare": bare,
                                "ratio": ratio}, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
