"""`wh0 train --config NAME [--set key=value ...] [--steps N] [--data DIR] [--out RUN_DIR] [--resume]`.

With `pretrain.steps` > 0 (the demo config) the backbone is first pretrained on the referring task into
RUN_DIR/pretrain (reused when already there) and the policy starts from it; --init-* skips that stage.

--resume continues from the latest committed checkpoint in RUN_DIR if there is one and otherwise starts the run
(the stages included), so a scheduler can relaunch the same command line after any kill.
"""
from __future__ import annotations

import argparse
import os
import sys

from wh0_jax import configs


# jax's GPU allocator takes 75 % of a card's memory unless told otherwise. The paper configs' step at batch 64 on one
# 80 GB card holds 69.0 GiB (31.6 of state, 37.3 of XLA's temporaries; bench/RESULTS.md), more than 75 % of the
# card's 79.6, so `wh0 train` asks for this fraction unless the environment sets the allocator itself (a fraction,
# or allocation on demand); bench/train_step.py and bench/train_run.py give their steps the same fraction unless the
# environment sets one.
GPU_MEM_FRACTION = "0.95"
# XLA_CLIENT_MEM_FRACTION is jax's current name for the fraction: jax refuses to start with both names set.
_ALLOCATOR_ENV = ("XLA_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_MEM_FRACTION", "XLA_PYTHON_CLIENT_PREALLOCATE",
                  "XLA_PYTHON_CLIENT_ALLOCATOR")


def gpu_memory_env(environ) -> dict:
    """The allocator setting `wh0 train` adds to environ before jax starts: none when environ has its own."""
    if any(k in environ for k in _ALLOCATOR_ENV):
        return {}
    return {"XLA_PYTHON_CLIENT_MEM_FRACTION": GPU_MEM_FRACTION}


def parse(argv):
    p = argparse.ArgumentParser(prog="wh0 train", description=__doc__)
    p.add_argument("--config", default="demo", help=f"named config, one of {configs.names()}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--steps", type=int, help="train.steps")
    p.add_argument("--data", help="dataset directory (data.data_dir); the demo builds it if missing")
    p.add_argument("--out", help="run directory (default runs/<config>)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the latest checkpoint in --out if there is one, else start there")
    p.add_argument("--init-hf", metavar="DIR", help="backbone from a Hugging Face PaliGemma2 checkpoint")
    p.add_argument("--init-run", metavar="DIR", help="params from a previous run's params export")
    p.add_argument("--init-vitra", metavar="DIR", help="params and statistics from `wh0 convert vitra`'s output")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv):
    os.environ.update(gpu_memory_env(os.environ))  # before anything starts jax's backend
    a = parse(argv)
    cfg = configs.get(a.config)
    updates = dict(kv.split("=", 1) for kv in a.set)
    if a.steps is not None:
        updates["train.steps"] = a.steps
    if a.data is not None:
        updates["data.data_dir"] = a.data
    cfg = configs.override(cfg, updates) if updates else cfg
    out = a.out or os.path.join("runs", cfg.name)
    inits = [f"{k}:{v}" for k, v in (("hf", a.init_hf), ("run", a.init_run), ("vitra", a.init_vitra)) if v]
    if len(inits) > 1:
        print(f"wh0 train: give one of --init-hf, --init-run, --init-vitra (got {inits})", file=sys.stderr)
        return 2
    init = inits[0] if inits else None

    from wh0_jax import data as wdata

    # The manifest is written last: a build killed half-way has none and is built again.
    if cfg.name == "demo" and cfg.data.data_dir and not os.path.exists(os.path.join(cfg.data.data_dir,
                                                                                   "manifest.json")):
        print(f"building the demo dataset in {cfg.data.data_dir} ...", flush=True)
        wdata.build_demo(cfg.data.data_dir)
    if not cfg.data.data_dir:
        print("wh0 train: no dataset; pass --data DIR", file=sys.stderr)
        return 2
    print(cfg.to_json() if not a.quiet else f"config {cfg.name}", flush=True)
    from wh0_jax.train.checkpoint import check_config, has_checkpoints

    resume = a.resume
    if resume and os.path.exists(os.path.join(out, "config.json")):
        check_config(out, cfg)  # before any stage runs
    # Resuming from a policy checkpoint needs no stage before it; without one (killed in the pretraining stage,
    # say) the stages run again, a finished pretraining being reused.
    if cfg.pretrain.steps > 0 and not (resume and has_checkpoints(out)):
        if init is not None:
            print(f"wh0 train: pretrain.steps={cfg.pretrain.steps} is skipped: the params come from {init}",
                  flush=True)
        else:
            init = f"run:{pretrain_stage(cfg, os.path.join(out, 'pretrain'), a.quiet)}"

    from wh0_jax.train.loop import train

    summary = train(cfg, out, resume=resume, init=init, quiet=a.quiet)
    from wh0_jax.train.plot import plot_run

    png = plot_run(out) if summary["step"] > 0 else "none (no training step)"
    print(f"\nrun:        {os.path.abspath(out)}")
    print(f"checkpoint: {summary['checkpoint']}")
    if "params" in summary:
        print(f"params:     {summary['params']}")
    print(f"loss plot:  {png}")
    print(f"final loss: {summary['loss']:.4f} at step {summary['step']}")
    return 0


def pretrain_stage(cfg, pre_dir: str, quiet: bool = False) -> str:
    """The referring pretraining of the backbone (train/referring.py) into pre_dir, unless already done there."""
    from wh0_jax.train import referring

    if referring.done(cfg, pre_dir):
        print(f"referring pretraining: reusing {pre_dir}", flush=True)
        return pre_dir
    print(f"referring pretraining of the backbone ({cfg.pretrain.steps} steps) into {pre_dir} ...", flush=True)
    rep = referring.pretrain_backbone(cfg, pre_dir, quiet=quiet)
    ev = rep["eval_accuracy"]
    print(f"referring pretraining: {rep['seconds']:.0f} s, slot accuracy {rep['train_accuracy']:.3f} (train)"
          + (f", {ev:.3f} (held-out eval)" if ev is not None else ""), flush=True)
    return pre_dir
