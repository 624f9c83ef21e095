"""Device mesh and parameter shardings: a `data` x `fsdp` mesh and rules mapping parameter paths to axes.

Rules are (regex over the '/'-joined parameter path, PartitionSpec) pairs, first match wins; a parameter no
rule names gets the FSDP default: its largest dimension that the `fsdp` axis divides is sharded over `fsdp`
(the leading layer axis of scanned stacks is never sharded), and small parameters stay replicated. The batch is
sharded over both axes.
"""
from __future__ import annotations

import math
import re

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA, FSDP = "data", "fsdp"
BATCH_AXES = (DATA, FSDP)
MIN_SHARD_SIZE = 2 ** 14  # parameters smaller than this are replicated: sharding them only adds collectives

# Explicit rules for the largest matrices (paths as produced by `path_str`); everything else uses the default.
RULES: tuple[tuple[str, P], ...] = (
    (r"llm/embedder/embedding$", P(FSDP, None)),              # [vocab, width]: shard the vocabulary
    (r"llm/layers/(q|k|v)/kernel$", P(None, FSDP, None, None)),  # [L, width, heads, head_dim]
    (r"llm/layers/o/kernel$", P(None, None, None, FSDP)),     # [L, heads, head_dim, width]
    (r"llm/layers/(gate|up)/kernel$", P(None, None, FSDP)),   # [L, width, mlp]
    (r"llm/layers/down/kernel$", P(None, FSDP, None)),        # [L, mlp, width]
)


def make_mesh(data: int = 1, fsdp: int = -1, devices=None) -> Mesh:
    """A (data, fsdp) mesh over all (or the given) devices; -1 on fsdp takes the rest."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp == -1:
        if n % data:
            raise ValueError(f"mesh: {n} devices not divisible by data={data}")
        fsdp = n // data
    if data * fsdp != n:
        raise ValueError(f"mesh: data={data} x fsdp={fsdp} != {n} devices")
    return Mesh(np.asarray(devices).reshape(data, fsdp), (DATA, FSDP))


def path_str(path) -> str:
    parts = []
    for k in path:
        parts.append(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))))
    return "/".join(parts)


def _is_stacked(path: str) -> bool:
    return "/layers/" in f"/{path}/" or "/blocks/" in f"/{path}/"


def spec_for(path: str, shape: tuple[int, ...], fsdp_size: int, rules=RULES) -> P:
    """PartitionSpec of one parameter."""
    if fsdp_size <= 1 or math.prod(shape) < MIN_SHARD_SIZE:
        return P()
    for pattern, spec in rules:
        if re.search(pattern, path):
            if len(spec) == len(shape) and all(
                    ax is None or shape[i] % fsdp_size == 0 for i, ax in enumerate(spec)):
                return spec
            break  # the rule's dimension does not divide: fall back to the default
    first = 1 if _is_stacked(path) and len(shape) > 1 else 0
    dims = sorted(range(first, len(shape)), key=lambda i: -shape[i])
    for i in dims:
        if shape[i] % fsdp_size == 0 and shape[i] >= fsdp_size:
            spec = [None] * len(shape)
            spec[i] = FSDP
            return P(*spec)
    return P()


def tree_shardings(mesh: Mesh, tree, rules=RULES):
    """NamedShardings for every leaf of a pytree of arrays or ShapeDtypeStructs (scalars replicated)."""
    fsdp_size = mesh.shape[FSDP]

    def one(path, leaf):
        shape = tuple(getattr(leaf, "shape", ()))
        return NamedSharding(mesh, spec_for(path_str(path), shape, fsdp_size, rules))

    return jax.tree_util.tree_map_with_path(one, tree)


def batch_sharding(mesh: Mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dimension over data x fsdp, the rest replicated."""
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def global_batch(mesh: Mesh, local_batch: dict) -> dict:
    """Per-process numpy batch -> global jax arrays sharded over the batch axes (multi-host safe)."""
    return {k: jax.make_array_from_process_local_data(batch_sharding(mesh, np.ndim(v)), np.asarray(v))
            for k, v in local_batch.items()}
