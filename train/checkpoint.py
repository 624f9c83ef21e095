"""Orbax checkpoints of a run: async saves every N steps, keep K, exact resume, params-only export.

A run directory holds:
    config.json      the run's Config (written once, checked on resume)
    stats.json       the normalisation stats the run trained with
    metrics.jsonl    one line of metrics per logged step
    ckpt/<step>/     Orbax: `state` (params, frozen, opt_state, step, rng[, ema]) and `data` (loader state)
    params/<step>/   params only (merged, EMA when kept), for inference and export

Every step directory is written under a temporary name and renamed when complete (Orbax's atomic commit, which
also leaves a `commit_success.txt` in it): a process killed mid-write leaves `<step>.orbax-checkpoint-tmp`,
which `committed_steps` never lists and the next manager removes.
"""
from __future__ import annotations

import json
import os
import threading
import time

import jax
import orbax.checkpoint as ocp

from wh0_jax import configs
from wh0_jax.errors import Wh0Error


class RunError(Wh0Error, RuntimeError):
    """A run directory or checkpoint that cannot be used; the message names the path."""


def _abstract(tree, shardings=None):
    if shardings is None:
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)
    return jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree, shardings)


COMMIT_FILE = "commit_success.txt"  # written by Orbax into a step's directory just before its commit rename


def manager(run_dir: str, keep: int, async_save: bool = True, on_commit=None) -> ocp.CheckpointManager:
    """Orbax's manager of run_dir/ckpt; on_commit() is called (in the writer thread) after each async commit."""
    # cleanup_tmp_directories: a save killed mid-write leaves its temporary directory; the next run removes it.
    async_opts = ocp.AsyncOptions(post_finalization_callback=on_commit) if async_save and on_commit else None
    opts = ocp.CheckpointManagerOptions(max_to_keep=keep, enable_async_checkpointing=async_save,
                                        create=True, cleanup_tmp_directories=True, async_options=async_opts)
    return ocp.CheckpointManager(os.path.abspath(os.path.join(run_dir, "ckpt")), options=opts)


def committed_steps(run_dir: str) -> list[int]:
    """The steps of run_dir/ckpt whose checkpoint was committed, ascending.

    A step counts once Orbax finalized it (its directory renamed from the temporary name) and the commit file is
    in it; a half-written step directory (killed, or a failed write) is never listed.
    """
    d = os.path.abspath(os.path.join(run_dir, "ckpt"))
    if not os.path.isdir(d):
        return []
    return sorted(s for s in ocp.path.step.checkpoint_steps(d)
                  if os.path.exists(os.path.join(d, str(s), COMMIT_FILE)))


def pinned_host_devices(state) -> list:
    """The GPUs holding `state`'s shards: Orbax copies a checkpoint off them through pinned host memory (its
    default on GPUs only)."""
    devs = {sh.device for x in jax.tree.leaves(state) if isinstance(x, jax.Array) for sh in x.addressable_shards}
    return [d for d in devs if d.platform == "gpu" and any(m.kind == "pinned_host" for m in d.addressable_memories())]


def prewarm_host_transfer(state) -> None:
    """Copies zeros shaped like each of `state`'s shards into pinned host memory once, shard by shard.

    Orbax's asynchronous save copies the state off a GPU into pinned host memory before it returns. The first copy
    of a process also grows the pinned pool that serves it (the full model's state is about 34 GB), which stalled
    the first save of a run for most of its blocking time; later saves reuse the pool. Run while the train step
    compiles, this moves that cost out of the training loop. Device memory: one shard of zeros at a time.
    """
    import jax.numpy as jnp
    from jax.sharding import SingleDeviceSharding

    held = []  # all at once, as a save holds them: the pool must grow to the whole state, not to one shard
    for x in jax.tree.leaves(state):
        if not isinstance(x, jax.Array):
            continue
        for sh in x.addressable_shards:
            if sh.device.platform != "gpu":
                continue
            z = jnp.zeros(sh.data.shape, x.dtype, device=sh.device)
            held.append(jax.device_put(z, SingleDeviceSharding(sh.device, memory_kind="pinned_host")))
            held[-1].block_until_ready()
            del z
    del held


class Saver:
    """The asynchronous checkpoints of one run: `save` returns once the state is copied off the device (Orbax
    writes it in a background thread); a write that fails is raised as a RunError naming its step and path.

    At most one save is in flight: the next `save` (or `wait`) first waits for it, so its error surfaces there.
    `written()` hands out (step, seconds from the start of the save to its commit) of the saves committed since.
    """

    def __init__(self, run_dir: str, keep: int, async_save: bool = True):
        self.mgr = manager(run_dir, keep, async_save, on_commit=self._on_commit)
        self.directory = str(self.mgr.directory)
        self.in_flight: int | None = None
        self._started: tuple[int, float] | None = None
        self._written: list[tuple[int, float]] = []
        self._warm: threading.Thread | None = None

    def _on_commit(self) -> None:  # Orbax's writer thread, once the step directory is renamed
        if self._started is not None:
            step, t0 = self._started
            self._written.append((step, time.perf_counter() - t0))

    def written(self) -> list[tuple[int, float]]:
        out = []
        while self._written:  # appended by the writer thread: pop, never clear under it
            out.append(self._written.pop(0))
        return out

    def _failed(self, step: int, e: BaseException) -> RunError:
        good = [s for s in committed_steps(os.path.dirname(self.directory)) if s != step]
        last = os.path.join(self.directory, str(good[-1])) if good else "none"
        return RunError(f"{os.path.join(self.directory, str(step))}: the checkpoint of step {step} could not be "
                        f"written ({type(e).__name__}: {e}); the last committed checkpoint is {last}")

    def wait(self) -> None:
        """Blocks until the save in flight is committed; raises RunError if it failed."""
        step, self.in_flight = self.in_flight, None
        try:
            self.mgr.wait_until_finished()
            self.mgr.check_for_errors()
        except Exception as e:  # Orbax re-raises the background thread's error (OSError, ValueError, ...)
            if step is None:
                raise
            raise self._failed(step, e) from e

    def prewarm(self, state: dict) -> None:
        """Starts `prewarm_host_transfer` of `state` in a background thread (joined by the first save)."""
        if pinned_host_devices(state):
            self._warm = threading.Thread(target=prewarm_host_transfer, args=(state,), daemon=True,
                                          name="ckpt-prewarm")
            self._warm.start()

    def save(self, step: int, state: dict, data_state) -> float:
        """Starts the checkpoint of `step`; returns the seconds the caller was blocked (waiting for the previous
        save, then the device-to-host copy)."""
        t0 = time.perf_counter()
        if self._warm is not None:
            self._warm.join()
            self._warm = None
        self.wait()
        self._started = (step, time.perf_counter())
        try:
            save(self.mgr, step, state, data_state)
        except Exception as e:
            raise self._failed(step, e) from e
        self.in_flight = step
        return time.perf_counter() - t0

    def restore(self, step: int | None, abstract_state, shardings) -> tuple[dict, object]:
        return restore(self.mgr, step, abstract_state, shardings)


def save(mgr: ocp.CheckpointManager, step: int, state: dict, data_state) -> None:
    mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state),
                                           data=ocp.args.JsonSave(data_state)))


def restore(mgr: ocp.CheckpointManager, step: int | None, abstract_state, shardings) -> tuple[dict, object]:
    """(state, data_state) at `step` (the latest committed when None), arrays placed with `shardings`."""
    if step is None:
        steps = committed_steps(os.path.dirname(str(mgr.directory)))
        step = steps[-1] if steps else None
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
    """Whether run_dir/ckpt holds a committed checkpoint."""
    return bool(committed_steps(run_dir))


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
    """Writes run_dir/params/<step> (replacing one there), committed atomically like a checkpoint."""
    path = os.path.abspath(os.path.join(run_dir, "params", str(step)))
    ckptr = ocp.StandardCheckpointer()
    try:
        ckptr.save(path, params, force=True)
        ckptr.wait_until_finished()
    except Exception as e:
        raise RunError(f"{path}: the params export of step {step} could not be written ({type(e).__name__}: "
                       f"{e})") from e
    return path


def latest_params_step(run_dir: str) -> int | None:
    """The latest committed params export of run_dir (a half-written one is never counted)."""
    d = os.path.join(run_dir, "params")
    steps = [int(x) for x in os.listdir(d) if x.isdigit() and os.path.exists(os.path.join(d, x, COMMIT_FILE))
             ] if os.path.isdir(d) else []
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
