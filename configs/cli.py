"""`wh0 config [NAME] [--set key=value ...]`: print a named config as JSON, or list the names."""
from __future__ import annotations

import argparse

from wh0_jax import configs


def main(argv):
    p = argparse.ArgumentParser(prog="wh0 config", description=__doc__)
    p.add_argument("name", nargs="?")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    a = p.parse_args(argv)
    if a.name is None:
        print("\n".join(configs.names()))
        return 0
    cfg = configs.get(a.name)
    cfg = configs.override(cfg, dict(kv.split("=", 1) for kv in a.set))
    print(cfg.to_json())
    return 0
