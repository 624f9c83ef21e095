"""The trainer: a loop around the jitted `train_step`, with the loader, checkpoints, metrics and resume.

Multi-host: `jax.distributed.initialize()` runs first when the environment names a coordinator (or when
`distributed=True`); each process then reads only its own part of the data (`process_index` of
`process_count`) and the batch becomes one global sharded array through `make_array_from_process_local_data`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import jax

from wh0_jax import configs, sharding
from wh0_jax.errors import Wh0Error
from wh0_jax.train import checkpoint as ckpt
from wh0_jax.train.step import create_state, jit_train_step, merge_params


class NonFiniteLoss(Wh0Error, RuntimeError):
    """The loss became NaN or inf; the message names the step and the last good checkpoint."""


def maybe_initialize_distributed(force: bool = False) -> None:
    """jax.distributed.initialize() on multi-process launches (coordinator in the environment)."""
    launched = any(k in os.environ for k in ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS"))
    # Asking jax.process_count() here would start the backends, after which initialize() is refused.
    if (force or launched) and not jax.distributed.is_initialized():
        jax.distributed.initialize()


def init_params_from(cfg: configs.Config, init: str | None, rng) -> dict | None:
    """Policy params from "hf:DIR" (backbone from a PaliGemma2 checkpoint), "run:DIR", "vitra:DIR" or None, in
    the layout of cfg (`policy.adapt_layout`: e.g. packed projections).

    "vitra:DIR" is what `wh0 convert vitra` wrote; its model must compute what cfg.policy does.
    """
    if init is None:
        return None
    from wh0_jax import policy

    params = _init_params_from(cfg, init, rng)
    return policy.adapt_layout(params, cfg.policy)


def _init_params_from(cfg: configs.Config, init: str, rng) -> dict:
    kind, _, path = init.partition(":")
    from wh0_jax import policy

    if kind == "hf":
        from wh0_jax import hf

        hf_cfg, backbone = hf.load_paligemma(path)
        want = cfg.policy.backbone
        arch = [f for f in ("image_size", "patch_size", "vision_width", "vision_depth", "vocab_size", "width",
                            "depth", "heads", "kv_heads", "head_dim", "mlp") if getattr(hf_cfg, f) != getattr(want, f)]
        if arch:
            raise ValueError(f"--init-hf {path}: checkpoint architecture differs from config "
                             f"{cfg.name!r} in {arch}")
        base = dataclasses.replace(cfg.policy, backbone=dataclasses.replace(
            cfg.policy.backbone, scan_layers=True, packed_projections=False))  # the layout of the checkpoint
        params = jax.device_get(policy.init(base, rng))
        params["backbone"] = backbone
        return params
    if kind == "run":
        _, params, _, _ = ckpt.load_params(path)
        return params
    if kind == "vitra":
        from wh0_jax.vitra import architecture_diff

        src_cfg, params, _, _ = ckpt.load_params(path)
        diff = architecture_diff(src_cfg.policy, cfg.policy)
        if diff:
            raise ValueError(f"--init-vitra {path}: the converted model ({src_cfg.name}) differs from config "
                             f"{cfg.name!r} in {diff}")
        return params
    raise ValueError(f"init {init!r}: expected 'hf:DIR', 'run:DIR' or 'vitra:DIR'")


def with_init_stats(cfg: configs.Config, init: str | None) -> configs.Config:
    """cfg with data.stats set to a "vitra:DIR" init's statistics (the paper reuses VITRA's), unless already set,
    and data.framing to VITRA's when unset (its weights were trained on whole frames, wh0_jax/framing.py)."""
    kind, _, path = (init or "").partition(":")
    if kind != "vitra":
        return cfg
    if cfg.data.framing is None:
        cfg = configs.override(cfg, {"data.framing": "vitra"})
    if cfg.data.stats:
        return cfg
    stats = os.path.join(os.path.abspath(path), "stats.json")
    if not os.path.exists(stats):
        raise ValueError(f"--init-vitra {path}: no stats.json (write the directory with `wh0 convert vitra`)")
    return configs.override(cfg, {"data.stats": stats})


class _Metrics:
    """metrics.jsonl writer plus TensorBoard when the `tensorboard` extra (tensorboardX) is installed.

    A run (re)starting at step `start` first drops the lines after it: the steps a killed process logged past
    its last checkpoint are trained again, so the file ends as an uninterrupted run's would.
    """

    def __init__(self, run_dir: str, start: int = 0):
        self.path = os.path.join(run_dir, "metrics.jsonl")
        self.f, self.tb, self.last_loss = None, None, float("nan")
        if jax.process_index() != 0:
            return
        if os.path.exists(self.path):
            self.last_loss = self._truncate(start)
        self.f = open(self.path, "a")
        try:
            from tensorboardX import SummaryWriter  # optional: pip install 'wh0-jax[tensorboard]'
        except ImportError:
            return
        # purge_step: TensorBoard hides the events a killed process wrote past `start`.
        self.tb = SummaryWriter(os.path.join(run_dir, "tb"), purge_step=start + 1 if start else None)

    def _truncate(self, start: int) -> float:
        """Keeps the lines of steps <= start (atomically); returns the last kept loss."""
        keep, loss = [], float("nan")
        with open(self.path) as f:
            for line in f:
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:  # a line cut by a kill mid-write
                    continue
                if isinstance(row, dict) and isinstance(row.get("step"), int) and row["step"] <= start:
                    keep.append(line if line.endswith("\n") else line + "\n")
                    loss = row.get("loss") if row.get("loss") is not None else float("nan")
        tmp = self.path + ".tmp"
        with open(tmp, "w") as f:
            f.writelines(keep)
        os.replace(tmp, self.path)
        return loss

    def write(self, step: int, values: dict) -> None:
        if self.f is None:
            return
        clean = {k: (None if not math.isfinite(v) else v) for k, v in values.items()}
        self.f.write(json.dumps({"step": step, **clean}) + "\n")
        self.f.flush()
        if self.tb is not None:
            for k, v in values.items():
                if math.isfinite(v):
                    self.tb.add_scalar(k, v, step)

    def close(self):
        if self.f:
            self.f.close()
        if self.tb is not None:
            self.tb.close()


def _progress(total: int, initial: int):
    try:
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, dynamic_ncols=True, disable=jax.process_index() != 0)
    except ImportError:
        return None


def train(cfg: configs.Config, out_dir: str, *, resume: bool = False, init: str | None = None,
          stop_after: int | None = None, devices=None, quiet: bool = False, loader=None) -> dict[str, Any]:
    """Trains `cfg` into `out_dir`; returns a summary (run dir, last step, last loss, checkpoint path).

    resume: continue from the latest committed checkpoint of out_dir (params, optimiser, step, rng, loader
      position) if there is one; otherwise start at step 0 (and say so). A config.json that differs from cfg
      is refused either way.
    stop_after: end after this many steps of this call (the run stays resumable), for tests and preemption.
    loader: an iterator with get_state/set_state (default: the dataset loader of cfg.data).

    A process killed at any moment loses only the steps after its last committed checkpoint: the same call with
    resume=True continues from there to the params an uninterrupted run ends with.
    """

    maybe_initialize_distributed()
    cfg = with_init_stats(cfg, init or cfg.train.init)  # also on resume: the loader must keep its stats
    os.makedirs(out_dir, exist_ok=True)
    mesh = sharding.make_mesh(cfg.mesh.data, cfg.mesh.fsdp, devices=devices)
    pc, pi = jax.process_count(), jax.process_index()
    if cfg.data.batch_size % mesh.size:
        raise ValueError(f"data.batch_size={cfg.data.batch_size} must be divisible by the {mesh.size} devices")
    cfg_path = os.path.join(out_dir, "config.json")
    if resume:
        if os.path.exists(cfg_path):
            ckpt.check_config(out_dir, cfg)
        if not ckpt.has_checkpoints(out_dir):
            if pi == 0:
                print(f"{out_dir}: no checkpoint to resume from yet; starting at step 0", flush=True)
            resume = False
    elif ckpt.has_checkpoints(out_dir):
        raise ckpt.RunError(f"{out_dir}: already holds checkpoints; pass --resume or choose another --out")
    if pi == 0:
        configs.save(cfg, cfg_path)

    if loader is None:
        from wh0_jax import data as wdata

        loader = wdata.make_loader(cfg, split=cfg.data.split, process_index=pi, process_count=pc)
    stats = getattr(loader, "stats", None)
    if pi == 0 and stats is not None:
        ckpt.write_json(os.path.join(out_dir, "stats.json"), stats)

    rng = jax.random.PRNGKey(cfg.train.seed)
    params = None if resume else init_params_from(cfg, init or cfg.train.init, rng)
    state, shard = create_state(cfg, mesh, rng, params)
    saver = ckpt.Saver(out_dir, cfg.train.keep)
    if resume:
        state, data_state = saver.restore(None, state, shard)
        loader.set_state(data_state)
    step = int(jax.device_get(state["step"]))
    if resume and pi == 0:
        print(f"resuming {out_dir} at step {step}", flush=True)

    if cfg.train.ckpt_prewarm and cfg.train.ckpt_every <= cfg.train.steps:
        saver.prewarm(state)  # in a background thread, while the step compiles
    first = next(loader)
    step_fn = jit_train_step(cfg, mesh, shard, first)
    metrics_out = _Metrics(out_dir, step)
    bar = None if quiet else _progress(cfg.train.steps, step)
    per_proc = cfg.data.batch_size // pc
    last_loss, last_good = metrics_out.last_loss, (ckpt.committed_steps(out_dir) or [None])[-1]
    t_log, n_log, wait = time.perf_counter(), 0, 0.0
    pending = first
    steps_this_call = 0
    ok = False
    try:
        while step < cfg.train.steps and (stop_after is None or steps_this_call < stop_after):
            # The loader position after `pending` was drawn: a run resumed from the checkpoint written after
            # this step draws the batch that follows it.
            data_state = loader.get_state()
            batch = sharding.global_batch(mesh, pending)
            state, m = step_fn(state, batch)
            step += 1
            steps_this_call += 1
            n_log += 1
            t0 = time.perf_counter()
            pending = next(loader) if step < cfg.train.steps else None
            wait += time.perf_counter() - t0
            log_now = step % cfg.train.log_every == 0 or step == cfg.train.steps
            ckpt_now = step % cfg.train.ckpt_every == 0 or step == cfg.train.steps or (
                stop_after is not None and steps_this_call == stop_after)
            if log_now or ckpt_now:
                m = {k: float(v) for k, v in jax.device_get(m).items()}
                last_loss = m["loss"]
                if not math.isfinite(last_loss):
                    raise NonFiniteLoss(f"loss is {last_loss} at step {step}; last good checkpoint: "
                                        f"{os.path.join(out_dir, 'ckpt', str(last_good)) if last_good else 'none'}")
                dt = time.perf_counter() - t_log
                m.update(step_time=dt / n_log, samples_per_s=n_log * cfg.data.batch_size / dt,
                         data_wait=wait / n_log)
            if ckpt_now:
                # The blocking part of the save (waiting for the previous one, the device-to-host copy); the
                # write itself runs in the background. Not counted in the next window's step_time.
                m["ckpt_save_s"] = saver.save(step, state, data_state)
                last_good = step
            if log_now or ckpt_now:
                # An earlier save committed since the last line: seconds from its start to its commit.
                for w_step, w_s in saver.written():
                    m.update(ckpt_write_s=w_s, ckpt_write_step=w_step)
                metrics_out.write(step, m)
                if bar is not None:
                    bar.set_postfix(loss=f"{last_loss:.4f}", sps=f"{m['samples_per_s']:.1f}")
                    bar.update(n_log)
                elif not quiet and pi == 0:
                    print(f"step {step} loss {last_loss:.4f} {m['samples_per_s']:.1f} samples/s", flush=True)
                t_log, n_log, wait = time.perf_counter(), 0, 0.0
        ok = True
    finally:
        try:
            saver.wait()
        except ckpt.RunError:
            if ok:
                raise  # otherwise the error already on its way out is the one to report
        metrics_out.close()
        if bar is not None:
            bar.close()
    summary = {"run_dir": out_dir, "step": step, "loss": last_loss, "per_process_batch": per_proc,
               "checkpoint": os.path.join(out_dir, "ckpt", str(last_good)) if last_good else None}
    if step >= cfg.train.steps:
        if resume and steps_this_call == 0 and ckpt.latest_params_step(out_dir) == step:
            # The relaunch of a run that had finished (its last checkpoint and params export committed).
            summary["params"] = os.path.abspath(os.path.join(out_dir, "params", str(step)))
        else:
            params = jax.device_get(merge_params(state.get("ema", state["params"]), state["frozen"]))
            if pi == 0:
                summary["params"] = ckpt.save_params(out_dir, step, params)
    return summary
