"""`wh0 train --config NAME [--set key=value ...] [--steps N] [--data DIR] [--out RUN_DIR] [--resume]`."""
from __future__ import annotations

import argparse
import os
import sys

from wh0_jax import configs


def parse(argv):
    p = argparse.ArgumentParser(prog="wh0 train", description=__doc__)
    p.add_argument("--config", default="demo", help=f"named config, one of {configs.names()}")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    p.add_argument("--steps", type=int, help="train.steps")
    p.add_argument("--data", help="dataset directory (data.data_dir); the demo builds it if missing")
    p.add_argument("--out", help="run directory (default runs/<config>)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint in --out")
    p.add_argument("--init-hf", metavar="DIR", help="backbone from a Hugging Face PaliGemma2 checkpoint")
    p.add_argument("--init-run", metavar="DIR", help="params from a previous run's params export")
    p.add_argument("--init-vitra", metavar="DIR", help="params and statistics from `wh0 convert vitra`'s output")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def main(argv):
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

    if cfg.name == "demo" and cfg.data.data_dir and not os.path.exists(cfg.data.data_dir):
        print(f"building the demo dataset in {cfg.data.data_dir} ...", flush=True)
        wdata.build_demo(cfg.data.data_dir)
    if not cfg.data.data_dir:
        print("wh0 train: no dataset; pass --data DIR", file=sys.stderr)
        return 2
    print(cfg.to_json() if not a.quiet else f"config {cfg.name}", flush=True)

    from wh0_jax.train.loop import train

    summary = train(cfg, out, resume=a.resume, init=init, quiet=a.quiet)
    from wh0_jax.train.plot import plot_run

    png = plot_run(out)
    print(f"\nrun:        {os.path.abspath(out)}")
    print(f"checkpoint: {summary['checkpoint']}")
    if "params" in summary:
        print(f"params:     {summary['params']}")
    print(f"loss plot:  {png}")
    print(f"final loss: {summary['loss']:.4f} at step {summary['step']}")
    return 0
