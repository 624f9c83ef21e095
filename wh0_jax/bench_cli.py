"""`wh0 bench {train,train-run,loader,infer,retarget,attention,serve,scaling,suite} [ARGS...]`: the benchmarks.

They run from a source checkout's bench/ (an editable install).
"""
from __future__ import annotations

import os
import runpy
import sys

SCRIPTS = {"train": "train_step.py", "train-run": "train_run.py", "loader": "loader.py", "infer": "infer.py",
           "retarget": "retarget.py", "attention": "attention.py", "serve": "serve.py", "scaling": "scaling.py", "suite": "suite.py"}


def bench_dir() -> str:
    return os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench")


def main(argv):
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SCRIPTS:
        print(f"usage: wh0 bench {{{','.join(SCRIPTS)}}} [ARGS...]   (`wh0 bench NAME --help` for its arguments)",
              file=sys.stderr if argv and argv[0] not in ("-h", "--help") else sys.stdout)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    path = os.path.join(bench_dir(), SCRIPTS[argv[0]])
    if not os.path.exists(path):
        print(f"wh0 bench {argv[0]}: {path} not found; benchmarks run from a source checkout "
              "(pip install -e .)", file=sys.stderr)
        return 2
    old = sys.argv, list(sys.path)
    # As `python bench/NAME.py` runs it: its own folder first on the path (the scripts share bench/_common.py).
    sys.argv, sys.path[:0] = [path] + list(argv[1:]), [os.path.dirname(path)]
    try:
        runpy.run_path(path, run_name="__main__")
    except SystemExit as e:
        return int(e.code or 0)
    finally:
        sys.argv, sys.path[:] = old
    return 0
