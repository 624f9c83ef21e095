"""Orbax checkpoints of a run: async saves every N steps, keep K, exact resume, params-only export.

A run directory holds:
    config.json      the run's Config (written once, checked on resume)
    stats.json       the normalisation stats the run trained with
    metrics.jsonl    one line of metrics per logged step
    ckpt/<step>/     Orbax: `state` (params, frozen, opt_state, step, rng[, ema]) and `data` (loader state)
    params/<step>/   params only (merged, EMA when kept), for inference and export
"""
from __future__ import annotations

import json
import os

import jax
import orbax.checkpoint as ocp

from wh0_jax import configs


class RunError(RuntimeError):
    """A run directory or checkpoint that cannot be used; the message names the path."""


def _abstract(tree, shardings=None):
    if shardings is None:
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


def manager(run_dir: str, keep: int, async_save: bool = True) -> ocp.CheckpointManager:
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=async_save,
                                        create=True)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, "ckpt")), options=opts)


def save(mgr: ocp.CheckpointManager, step: int, state: dict, data_state) -> None:
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           data=ocp.args.JsonSave(data_state)))


def restore(mgr: ocp.CheckpointManager, step: int | None, abstract_state, shardings) -> tuple[dict, object]:
    """(state, data_state) at `step` (latest when None), arrays placed with `shardings`."""
    step = mgr.latest_step() if step is None else step
    if step is None:
        raise RunError(f"{mgr.directory}: no checkpoint to resume from")
    target = _abstract(abstract_state, shardings)
    try:
        out = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                        data=ocp.args.JsonRestore()))
    except Exception as e:  # orbax raises many types for truncated or foreign checkpoints
        raise RunError(f"{mgr.directory}/{step}: cannot restore the checkpoint (truncated, or written by another "
                       f"config?): {type(e).__name__}: {e}") from e
    return out["state"], out["data"]


def has_checkpoints(run_dir: str) -> bool:
    """Whether run_dir/ckpt holds any checkpoint entry."""
    d = os.path.join(run_dir, "ckpt")
    return os.path.isdir(d) and bool(os.listdir(d))


def write_json(path: str, obj) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
    os.replace(tmp, path)


def check_config(run_dir: str, cfg: configs.Config) -> None:
    """On resume: the saved config must describe the same model and optimiser; raises naming what differs."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.exists(path):
        raise RunError(f"{path}: missing; {run_dir} is not a run directory")
    saved = configs.load(path).to_dict()
    now = cfg.to_dict()
    diff = [f"{part}.{k}" for part in ("policy", "optim") for k in sorted(set(saved[part]) | set(now[part]))
            if saved[part].get(k) != now[part].get(k)]
    if diff:
        raise RunError(f"{path}: the run was made with another config; differing fields: {diff}")


def save_params(run_dir: str, step: int, params: dict) -> str:
    path = os.path.abspath(os.path.join(run_dir, "params", str(step)))
    ckptr = ocp.StandardCheckpointer()
    ckptr.save(path, params, force=True)
    ckptr.wait_until_finished()
    return path


def latest_params_step(run_dir: str) -> int | None:
    d = os.path.join(run_dir, "params")
    steps = [int(x) for x in os.listdir(d) if x.isdigit()] if os.path.isdir(d) else []
    return max(steps) if steps else None


def load_params(run_dir: str, step: int | None = None) -> tuple[configs.Config, dict, dict | None, int]:
    """(cfg, params, stats, step) of a run's params-only export (latest when step is None)."""
    cfg = configs.load(os.path.join(run_dir, "config.json"))
    step = latest_params_step(run_dir) if step is None else step
    if step is None:
        raise RunError(f"{run_dir}/params: no params export (a run writes one when it ends)")
    path = os.path.abspath(os.path.join(run_dir, "params", str(step)))
    if not os.path.isdir(path):
        raise RunError(f"{path}: no params export at step {step}")
    from wh0_jax import policy

    abstract = jax.eval_shape(lambda: policy.init(cfg.policy, jax.random.PRNGKey(0)))
    try:
        params = ocp.StandardCheckpointer().restore(path, _abstract(abstract))
    except Exception as e:
        raise RunError(f"{path}: cannot restore params (truncated or another config?): {e}") from e
    stats_path = os.path.join(run_dir, "stats.json")
    stats = None
    if os.path.exists(stats_path):
        with open(stats_path) as f:
            stats = json.load(f)
    return cfg, params, stats, step
