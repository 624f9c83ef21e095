"""`wh0 convert vitra --src weights.pt|DIR --out DIR` and `wh0 convert hf --src DIR --out DIR`.

Both write a directory laid out like a finished run, so everything that reads a run's params export reads it
(`wh0 train --init-run` / `--init-vitra`, `wh0_jax.policy.load`, export and eval):

    config.json          our Config: the named --config with --set overrides, and (vitra) the sizes the tensor
                         shapes determine and VITRA's QK-norm
    params/0/            Orbax params checkpoint {"backbone", "fov", "cog", "head"}
    stats.json           the normalisation statistics (VITRA's, read and rewritten by wh0_jax.data.stats)
    convert_report.json  every source tensor and where it went (ignored ones with the reason)

Orbax rather than safetensors: it is the format runs already export and every reader already takes, and its
restore is checked against the config's parameter tree (shapes and structure), so a config / checkpoint mismatch
fails on load instead of computing something else. Torch is needed only to read VITRA's `.pt` file.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from wh0_jax import configs


def _config(name: str, sets: list[str]) -> configs.Config:
    cfg = configs.get(name)
    updates = dict(kv.split("=", 1) for kv in sets)
    return configs.override(cfg, updates) if updates else cfg


def _write(out: str, cfg: configs.Config, params: dict, report: dict, stats_src: str | None) -> None:
    from wh0_jax.train import checkpoint as ckpt

    os.makedirs(out, exist_ok=True)
    if os.path.isdir(os.path.join(out, "params")) and os.listdir(os.path.join(out, "params")):
        raise FileExistsError(f"{out}/params: already holds a params export; choose another --out")
    configs.save(cfg, os.path.join(out, "config.json"))
    if stats_src is not None:
        from wh0_jax.data.stats import read_stats, write_stats

        write_stats(os.path.join(out, "stats.json"), read_stats(stats_src))
    report["params"] = ckpt.save_params(out, 0, params)
    ckpt.write_json(os.path.join(out, "convert_report.json"), report)


def convert_vitra(src: str, out: str, cfg: configs.Config, vitra_config: str | None = None,
                  stats: str | None = None, dtype: str = "float32") -> dict:
    """Converts VITRA's release at `src` into `out` (see the module docstring); returns the report."""
    from wh0_jax import vitra

    files = vitra.find_files(src, config=vitra_config, stats=stats)
    if files["stats"] is None:
        raise vitra.CheckpointError(f"{src}: no statistics JSON found (a file with 'state_right'); pass --stats")
    state = vitra.read_weights(files["weights"])
    # The sizes come from the tensor shapes (over the named config), the QK-norm is VITRA's: the written config is
    # the model the checkpoint holds.
    policy_cfg, derived = vitra.derive_config({k: v.shape for k, v in state.items()}, cfg.policy,
                                              where=files["weights"])
    cfg = dataclasses.replace(cfg, policy=policy_cfg)
    notes = []
    if files["config"] is not None:
        with open(files["config"]) as f:
            notes = vitra.check_config(json.load(f), cfg.policy, where=files["config"])
    else:
        notes.append("no VITRA config JSON found: the architecture is read from the tensor shapes alone")
    params, report = vitra.convert_state_dict(state, cfg.policy, dtype=dtype, where=files["weights"])
    report = {"source": files, "config": cfg.name, "derived": derived, "notes": notes, **report}
    _write(out, cfg, params, report, files["stats"])
    return report


def convert_hf(src: str, out: str, cfg: configs.Config, seed: int = 0) -> dict:
    """PaliGemma2 backbone from a Hugging Face checkpoint, the rest of the policy at random init, into `out`."""
    import jax

    from wh0_jax.train.loop import init_params_from

    params = init_params_from(cfg, f"hf:{src}", jax.random.PRNGKey(seed))
    report = {"source": {"weights": src}, "config": cfg.name,
              "notes": [f"fov, cog and head are a random init (seed {seed})"]}
    _write(out, cfg, params, report, None)
    return report


def parse(argv):
    p = argparse.ArgumentParser(prog="wh0 convert", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="kind", required=True)
    v = sub.add_parser("vitra", help="VITRA's weights.pt (+ config and statistics) -> our params export")
    h = sub.add_parser("hf", help="a Hugging Face PaliGemma2 checkpoint -> our params export (random head)")
    for q, default in ((v, "paligemma2_3b_224"), (h, "paligemma2_3b_224")):
        q.add_argument("--src", required=True, help="weights.pt or the directory of the release"
                       if q is v else "checkpoint directory")
        q.add_argument("--out", required=True, help="output directory")
        q.add_argument("--config", default=default, help=f"our named config, one of {configs.names()}" + (
            "; the sizes the tensor shapes determine are taken from them (and printed)" if q is v else ""))
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    v.add_argument("--vitra-config", help="VITRA's JSON config (default: found next to the weights)")
    v.add_argument("--stats", help="VITRA's statistics JSON (default: found next to the weights)")
    v.add_argument("--dtype", default="float32", help="parameter dtype written (default float32)")
    h.add_argument("--seed", type=int, default=0, help="seed of the random fov / cog / head")
    return p.parse_args(argv)


def main(argv):
    a = parse(argv)
    cfg = _config(a.config, a.set)
    from wh0_jax.hf import CheckpointError

    asked = [kv.split("=", 1)[1] for kv in a.set if kv.split("=", 1)[0] == "policy.dit.qk_norm"]
    if a.kind == "vitra" and any(v != "vitra" for v in asked):
        print(f"wh0 convert vitra: --set policy.dit.qk_norm={asked[-1]}: VITRA's DiT computes timm 0.9.10's "
              f"RmsNorm (qk_norm 'vitra'), which every conversion writes", file=sys.stderr)
        return 1
    try:
        if a.kind == "vitra":
            report = convert_vitra(a.src, a.out, cfg, a.vitra_config, a.stats, a.dtype)
        else:
            report = convert_hf(a.src, a.out, cfg, a.seed)
    except (CheckpointError, FileExistsError, ValueError) as e:
        print(f"wh0 convert {a.kind}: {e}", file=sys.stderr)
        return 1
    counts = report.get("counts", {})
    print(f"config:  {cfg.name}")
    for d in report.get("derived", []):
        print(f"derived: {d} (from the tensor shapes)")
    if counts:
        print(f"tensors: {counts['mapped']} mapped, {counts['ignored']} ignored "
              f"({counts['parameters']:,} parameters), none left over")
    for note in report.get("notes", []):
        print(f"note:    {note}")
    print(f"params:  {report['params']}")
    print(f"report:  {os.path.join(os.path.abspath(a.out), 'convert_report.json')}")
    return 0
