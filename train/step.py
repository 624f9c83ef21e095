"""The train state, the optimiser and the one jitted `train_step(state, batch) -> (state, metrics)`.

State = {step, params (trainable, fp32 master), frozen (the vision tower when frozen: no gradient, no optimiser
state, kept in the compute dtype), opt_state, rng, ema (optional)}. Everything is created sharded by
`jax.jit(init, out_shardings=...)` from `jax.eval_shape`, so no array is ever materialised unsharded.
"""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

from wh0_jax import policy, sharding
from wh0_jax.kernels import flash_attention
from wh0_jax.configs import Config
from wh0_jax.types import SOURCES


# --------------------------------------------------------------------------------------------------------------
# Frozen / trainable split
# --------------------------------------------------------------------------------------------------------------

def split_params(params: dict, freeze_vision: bool) -> tuple[dict, dict]:
    """(trainable, frozen): the vision tower goes to `frozen` when it is frozen (paper section 4)."""
    if not freeze_vision:
        return params, {}
    backbone = dict(params["backbone"])
    img = backbone.pop("img")
    trainable = {**params, "backbone": backbone}
    return trainable, {"backbone": {"img": img}}


def merge_params(trainable: dict, frozen: dict) -> dict:
    """Inverse of split_params."""
    if not frozen:
        return trainable
    return {**trainable, "backbone": {**trainable["backbone"], **frozen["backbone"]}}


# --------------------------------------------------------------------------------------------------------------
# Optimiser
# --------------------------------------------------------------------------------------------------------------

def lr_schedule(cfg: Config) -> optax.Schedule:
    o = cfg.optim
    warm = max(int(o.warmup_steps), 0)
    if o.schedule == "constant":
        main = optax.constant_schedule(o.lr)
    elif o.schedule == "cosine":
        main = optax.cosine_decay_schedule(o.lr, max(cfg.train.steps - warm, 1), alpha=0.1)
    else:
        raise ValueError(f"optim.schedule={o.schedule!r}: expected 'constant' or 'cosine'")
    if warm == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, o.lr, warm), main], [warm])


def _decay_mask(params):
    # Weight decay on matrices only: norms, biases, positional and special tokens are not decayed.
    return jax.tree.map(lambda x: x.ndim >= 2 and x.shape[-1] > 1 and x.shape[0] > 1, params)


def make_optimizer(cfg: Config) -> optax.GradientTransformation:
    """AdamW (appendix: lr 1e-5, wd 0.1, betas 0.9/0.95) after global-norm clipping at 1.0."""
    o = cfg.optim
    return optax.chain(
        optax.clip_by_global_norm(o.grad_clip),
        optax.adamw(lr_schedule(cfg), b1=o.b1, b2=o.b2, eps=o.eps, weight_decay=o.weight_decay,
                    mu_dtype=None if o.mu_dtype is None else jnp.dtype(o.mu_dtype), mask=_decay_mask),
    )


# --------------------------------------------------------------------------------------------------------------
# State
# --------------------------------------------------------------------------------------------------------------

def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def init_state(cfg: Config, rng: jax.Array, params: dict | None = None) -> dict:
    """The full train state from an rng (random policy) or from given params (a loaded checkpoint)."""
    p_rng, s_rng = jax.random.split(rng)
    if params is None:
        params = policy.init(cfg.policy, p_rng)
    trainable, frozen = split_params(params, cfg.policy.freeze_vision)
    trainable = _cast(trainable, jnp.dtype(cfg.optim.master_dtype))
    frozen = _cast(frozen, jnp.dtype(cfg.policy.backbone.dtype))
    state = {"step": jnp.zeros((), jnp.int32), "params": trainable, "frozen": frozen,
             "opt_state": make_optimizer(cfg).init(trainable), "rng": s_rng}
    if cfg.optim.ema_decay is not None:
        state["ema"] = trainable
    return state


def state_shardings(mesh, abstract_state):
    return sharding.tree_shardings(mesh, abstract_state)


def create_state(cfg: Config, mesh, rng: jax.Array, params: dict | None = None):
    """(state, shardings): the state built directly into its shardings."""
    fn = lambda r, p: init_state(cfg, r, p)
    abstract = jax.eval_shape(fn, rng, params)
    shard = state_shardings(mesh, abstract)
    p_shard = None if params is None else sharding.tree_shardings(mesh, params)
    state = jax.jit(fn, in_shardings=(sharding.replicated(mesh), p_shard), out_shardings=shard)(rng, params)
    return state, shard


# --------------------------------------------------------------------------------------------------------------
# The step
# --------------------------------------------------------------------------------------------------------------

def make_train_step(cfg: Config) -> Callable[[dict, dict], tuple[dict, dict]]:
    """The un-jitted step; `jit_train_step` wraps it with shardings and donation."""
    opt = make_optimizer(cfg)
    sched = lr_schedule(cfg)
    freeze_steps = int(cfg.optim.llm_freeze_steps)
    ema_decay = cfg.optim.ema_decay
    cast_once = bool(cfg.optim.cast_weights_once)

    def train_step(state: dict, batch: dict) -> tuple[dict, dict]:
        rng = jax.random.fold_in(state["rng"], state["step"])

        def loss_fn(trainable):
            # One cast of the fp32 master weights to the compute dtype per step (not one per layer use).
            weights = policy.cast_compute(trainable, cfg.policy) if cast_once else trainable
            return policy.loss(merge_params(weights, state["frozen"]), cfg.policy, batch, rng)

        (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(state["params"])
        updates, opt_state = opt.update(grads, state["opt_state"], state["params"])
        if freeze_steps > 0:  # VITRA's llm_freeze_step: the backbone waits while the head warms up
            hold = state["step"] < freeze_steps
            updates = {**updates, "backbone": jax.tree.map(lambda u: jnp.where(hold, jnp.zeros_like(u), u),
                                                           updates["backbone"])}
        params = optax.apply_updates(state["params"], updates)
        new = {**state, "step": state["step"] + 1, "params": params, "opt_state": opt_state}
        if ema_decay is not None:
            new["ema"] = jax.tree.map(lambda e, p: ema_decay * e + (1.0 - ema_decay) * p, state["ema"], params)
        out = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": sched(state["step"])}
        out.update({k: v for k, v in metrics.items() if k != "per_example_loss" and jnp.ndim(v) == 0})
        if "per_example_loss" in metrics and "source" in batch:
            per = metrics["per_example_loss"]
            for i, name in enumerate(SOURCES):
                sel = (batch["source"] == i).astype(per.dtype)
                n = sel.sum()
                out[f"loss/{name}"] = jnp.where(n > 0, (per * sel).sum() / jnp.maximum(n, 1.0), jnp.nan)
                out[f"count/{name}"] = n
        return new, out

    return train_step


def jit_train_step(cfg: Config, mesh, state_shard, batch_example: dict):
    """train_step jitted with explicit shardings, the state donated; the fused attention kernels, which XLA does
    not partition, run per batch shard (`flash_attention.batch_sharded`)."""
    batch_shard = {k: sharding.batch_sharding(mesh, jnp.ndim(v)) for k, v in batch_example.items()}
    step = make_train_step(cfg)

    def sharded_step(state, batch):
        with flash_attention.batch_sharded(mesh, sharding.BATCH_AXES):
            return step(state, batch)

    return jax.jit(sharded_step, in_shardings=(state_shard, batch_shard),
                   out_shardings=(state_shard, sharding.replicated(mesh)), donate_argnums=(0,))
