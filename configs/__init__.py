"""Named configurations: frozen dataclasses in a registry, printable, saved with every run and loaded back.

`get(name)` returns a `Config`; `Config.policy` is the `PolicyConfig`. Overrides use dotted keys
(`override(cfg, {"train.steps": 10})`, the CLI's `--set train.steps=10`).
"""
from wh0_jax.configs.base import (Config, DataConfig, MeshConfig, OptimConfig, PretrainConfig, TrainConfig,
                                  from_dict, load, override, parse_value, save, to_dict)
from wh0_jax.configs.registry import MIXTURES, get, names

__all__ = ["Config", "DataConfig", "MeshConfig", "OptimConfig", "PretrainConfig", "TrainConfig", "MIXTURES",
           "from_dict", "get", "load", "names", "override", "parse_value", "save", "to_dict"]
