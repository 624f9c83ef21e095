"""Scalar algebra over batch lanes, with constants folded while tracing.

A value is either a Python float (a constant of the model: folded, and dropped where it is 0 or 1) or an array
holding one scalar per frame. Small fixed-size kinematics written with these values (3-vectors, 3x3 rotations, a
6x6 LDL^T) trace to a few fused elementwise loops over the batch, with the structural zeros of the hand (a finger
tip does not move with another finger's joint) gone from the graph. A vmapped per-frame solver instead spends its
CPU time on many tiny batched matmuls and LAPACK calls. Everything stays jit-, vmap- and grad-able.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_SNAP = 1e-12   # model constants below this are structural zeros (rotation matrices from quaternions carry ~1e-17)


def const(x) -> bool:
    return isinstance(x, (int, float))


def snap(x) -> float:
    x = float(x)
    return 0.0 if abs(x) < _SNAP else x


def add(a, b):
    if const(a) and const(b):
        return float(a + b)
    if const(a) and a == 0:
        return b
    if const(b) and b == 0:
        return a
    return a + b


def sub(a, b):
    if const(b) and b == 0:
        return a
    if const(a) and a == 0 and not const(b):
        return -b
    return add(a, -b) if const(b) else a - b


def mul(a, b):
    if const(a) and const(b):
        return float(a * b)
    if const(b):
        a, b = b, a
    if const(a):
        if a == 0:
            return 0.0
        if a == 1:
            return b
        if a == -1:
            return -b
    return a * b


def div(a, b):
    if const(a) and a == 0:
        return 0.0
    if const(b):
        return mul(a, 1.0 / b)
    return a / b


def total(xs):
    out = 0.0
    for x in xs:
        out = add(out, x)
    return out


def dot(u, v):
    return total(mul(a, b) for a, b in zip(u, v))


def vadd(u, v):
    return tuple(add(a, b) for a, b in zip(u, v))


def vsub(u, v):
    return tuple(sub(a, b) for a, b in zip(u, v))


def vscale(s, v):
    return tuple(mul(s, a) for a in v)


def cross(u, v):
    return (sub(mul(u[1], v[2]), mul(u[2], v[1])), sub(mul(u[2], v[0]), mul(u[0], v[2])),
            sub(mul(u[0], v[1]), mul(u[1], v[0])))


def matvec(M, v):
    return tuple(dot(row, v) for row in M)


def matmul(A, B):
    cols = tuple(zip(*B))
    return tuple(tuple(dot(row, col) for col in cols) for row in A)


def const_vec(x):
    return tuple(snap(a) for a in np.asarray(x, float).reshape(-1))


def const_mat(M):
    return tuple(const_vec(row) for row in np.asarray(M, float).reshape(3, 3))


IDENTITY = const_mat(np.eye(3))


def hinge(axis, s, omc):
    """Rotation about a constant unit `axis` by the angle with sine `s` and 1 - cosine `omc` (Rodrigues)."""
    K = np.cross(np.eye(3), np.asarray(axis, float))   # K @ v = axis x v
    KK = K @ K
    return tuple(tuple(add(add(float(i == j), mul(snap(K[i, j]), s)), mul(snap(KK[i, j]), omc)) for j in range(3))
                 for i in range(3))


def elimination_order(pattern) -> list[int]:
    """Minimum-degree order of a symmetric sparsity pattern (bool [n, n]): LDL^T in this order has least fill."""
    P = np.array(pattern, bool)
    n = len(P)
    left, order = set(range(n)), []
    while left:
        i = min(left, key=lambda k: (sum(P[k, j] for j in left if j != k), k))
        nb = [j for j in left if j != i and P[i, j]]
        for a in nb:
            for b in nb:
                P[a, b] = True
        order.append(i)
        left.remove(i)
    return order


def solve_spd(A, b):
    """x with A x = b for a symmetric positive definite A (nested lists of values), by an unrolled LDL^T.

    The elimination order follows A's structural zeros, so a block-arrow system (the hand's) has no fill-in.
    """
    n = len(b)
    order = elimination_order([[not (const(A[i][j]) and A[i][j] == 0) for j in range(n)] for i in range(n)])
    M = [[A[order[i]][order[j]] for j in range(n)] for i in range(n)]
    L = [[0.0] * n for _ in range(n)]
    D = [0.0] * n
    for j in range(n):
        D[j] = sub(M[j][j], total(mul(mul(L[j][k], L[j][k]), D[k]) for k in range(j)))
        for i in range(j + 1, n):
            L[i][j] = div(sub(M[i][j], total(mul(mul(L[i][k], L[j][k]), D[k]) for k in range(j))), D[j])
    y = [0.0] * n
    for i in range(n):
        y[i] = sub(b[order[i]], total(mul(L[i][k], y[k]) for k in range(i)))
    x = [0.0] * n
    for i in reversed(range(n)):
        x[i] = sub(div(y[i], D[i]), total(mul(L[k][i], x[k]) for k in range(i + 1, n)))
    out = [0.0] * n
    for i, o in enumerate(order):
        out[o] = x[i]
    return out


def dense(tree, like):
    """The same nested values with constants broadcast to arrays shaped and typed like `like`."""
    if isinstance(tree, (list, tuple)):
        return [dense(t, like) for t in tree]
    return jnp.full(like.shape, tree, like.dtype) if const(tree) else tree


@jax.tree_util.register_pytree_node_class
class Packed:
    """Nested values split into their arrays (the pytree leaves, for loop carries) and their constants (static)."""

    def __init__(self, arrays, structure):
        self.arrays, self.structure = list(arrays), structure

    def tree_flatten(self):
        return self.arrays, self.structure

    @classmethod
    def tree_unflatten(cls, structure, arrays):
        return cls(arrays, structure)


def pack(tree, like=None, dense: bool = False):
    """Packs nested values; with dense=True, constants are kept as arrays too (a loop carry whose entries change)."""
    arrays = []

    def walk(t):
        if isinstance(t, (list, tuple)):
            return tuple(walk(x) for x in t)
        if const(t) and not dense:
            return ("const", t)
        arrays.append(jnp.full(like.shape, t, like.dtype) if const(t) else t)
        return ("array", len(arrays) - 1)
    return Packed(arrays, walk(tree))


def unpack(p: Packed):
    def walk(t):
        if isinstance(t[0], tuple):
            return [walk(x) for x in t]
        kind, v = t
        return v if kind == "const" else p.arrays[v]
    return walk(p.structure)
