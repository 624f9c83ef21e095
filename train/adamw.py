"""The clipped AdamW update as one elementwise pass per parameter, on optax's own optimiser state.

`make_optimizer`'s chain (global-norm clipping, Adam moments, decoupled weight decay on the matrices, the
learning-rate schedule, `apply_updates`) computes the same numbers in five tree maps; XLA fuses each map, but not
always the chain, so the 2.8 B fp32 params and their moments can be read and written more than once a step. Here
each leaf's new (param, mu, nu) is one expression of (grad, param, mu, nu), after one global-norm reduction.

The state stays the chain's (`make_optimizer(cfg).init(params)`): the same checkpoints load with either path, and
the two can be switched between runs. Chosen by `optim.fused_update`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import optax

_ADAM, _SCHED = optax.ScaleByAdamState, optax.ScaleByScheduleState


def _only(state, kind):
    found = [s for s in jax.tree.leaves(state, is_leaf=lambda s: isinstance(s, kind)) if isinstance(s, kind)]
    if len(found) != 1:
        raise ValueError(f"fused AdamW: expected one {kind.__name__} in the optimiser state, found {len(found)} "
                         "(a state not made by train.step.make_optimizer)")
    return found[0]


def _replace(state, kind, new):
    return jax.tree.map(lambda s: new if isinstance(s, kind) else s, state, is_leaf=lambda s: isinstance(s, kind))


def _inc(count):
    # optax's safe_increment: stops at the largest int32 instead of wrapping.
    return jnp.where(count < jnp.iinfo(jnp.int32).max, count + 1, count)


def fused_update(grads: dict, opt_state, params: dict, *, lr_fn, b1: float, b2: float, eps: float,
                 weight_decay: float, decay_mask: dict, max_norm: float, hold: dict | None = None):
    """(new_params, new_opt_state, grad_norm): what `optax.apply_updates(params, chain.update(...))` gives.

    `decay_mask` (a bool per leaf) says which leaves are decayed; `hold` (a scalar bool array per leaf, or None)
    zeroes a leaf's update while its moments still advance (the backbone during `llm_freeze_steps`).
    """
    adam, sched = _only(opt_state, _ADAM), _only(opt_state, _SCHED)
    treedef = jax.tree.structure(params)
    flat = lambda tree: treedef.flatten_up_to(tree)
    sq = optax.tree.norm(grads, squared=True)
    g_norm = jnp.sqrt(sq)
    trigger = g_norm < max_norm
    safe_norm = jnp.sqrt(jnp.where(trigger, 1.0, sq))
    count = _inc(adam.count)
    c1, c2 = 1 - b1 ** count, 1 - b2 ** count
    step = -lr_fn(sched.count)

    def leaf(g, p, m, v, dec, h):
        g = jax.lax.select(trigger, g, (g / safe_norm.astype(g.dtype)) * max_norm)
        m_new = (1 - b1) * g + b1 * m
        v_new = (1 - b2) * (g ** 2) + b2 * v
        u = (m_new / c1.astype(m_new.dtype)) / (jnp.sqrt(v_new / c2.astype(v_new.dtype)) + eps)
        if dec:
            u = u + weight_decay * p
        u = jnp.asarray(step, u.dtype) * u
        if h is not None:
            u = jnp.where(h, jnp.zeros_like(u), u)
        return (p + u).astype(p.dtype), m_new.astype(m.dtype), v_new.astype(v.dtype)

    holds = [None] * treedef.num_leaves if hold is None else flat(hold)
    out = [leaf(*a) for a in zip(flat(grads), flat(params), flat(adam.mu), flat(adam.nu), flat(decay_mask), holds)]
    new_params, mu, nu = (treedef.unflatten([o[i] for o in out]) for i in range(3))
    new_state = _replace(opt_state, _ADAM, _ADAM(count=count, mu=mu, nu=nu))
    new_state = _replace(new_state, _SCHED, _SCHED(count=_inc(sched.count)))
    return new_params, new_state, g_norm
