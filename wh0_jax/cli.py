"""The `wh0` console script: `wh0 COMMAND [ARGS...]`.

Each command lives in its pipeline package and exposes `main(argv: list[str]) -> int | None`; it is imported only
when run, so `wh0 --help` stays fast and one pipeline's dependencies never load for another's command.

An error the project raises on purpose (bad input, run directory, checkpoint: `errors.raised_on_purpose`) ends
the command with one line on stderr and exit status 1; `--debug` (anywhere in the arguments) or WH0_DEBUG=1
shows its traceback. Any other exception is a bug and keeps its traceback.
"""
from __future__ import annotations

import importlib
import os
import sys

from wh0_jax.errors import message, raised_on_purpose

# command -> (module, one-line help). Pipelines add their commands here.
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("wh0_jax.train.cli", "co-train the policy (`wh0 train --config demo` trains on the demo data)"),
    "data": ("wh0_jax.data.cli", "datasets: demo, convert-wmh, convert-teleop, stats, inspect"),
    "retarget": ("wh0_jax.retarget.cli", "Inspire hand <-> MANO retargeting on .npz files"),
    "export": ("wh0_jax.infer.export_cli", "export a trained policy to one serialized artifact"),
    "serve": ("wh0_jax.infer.serve_cli", "serve an exported policy over websocket"),
    "eval": ("wh0_jax.train.eval_cli", "hand-object distance and action MSE of a run or artifact"),
    "bench": ("wh0_jax.bench_cli", "benchmarks: train, loader, infer, retarget"),
    "wmh": ("wh0_jax.data.wmh_cli", "WM-H construction tooling: instructions, stats, prompts, ingest"),
    "convert": ("wh0_jax.train.convert_cli", "convert checkpoints (hf, vitra) to our params"),
    "plot": ("wh0_jax.train.plot", "render a run's loss curves to a PNG"),
    "config": ("wh0_jax.configs.cli", "print a named config (or list them)"),
}


def _usage() -> str:
    lines = ["usage: wh0 COMMAND [ARGS...]", "", "commands:"]
    for name, (_, text) in COMMANDS.items():
        lines.append(f"  {name:<10} {text}")
    lines += ["", "`wh0 COMMAND --help` for a command's arguments; `--debug` shows the traceback of an error."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv or os.environ.get("WH0_DEBUG", "") not in ("", "0")
    argv = [a for a in argv if a != "--debug"]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"wh0: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[name][0]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            print(f"wh0 {name}: not available in this version ({module_name} is not built yet)", file=sys.stderr)
            return 2
        raise
    try:
        return int(module.main(rest) or 0)
    except Exception as e:
        if debug or not raised_on_purpose(e):
            raise
        print(f"wh0 {name}: {message(e)}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
