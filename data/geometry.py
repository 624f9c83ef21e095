"""Rotation conversions used by the action maths (NumPy, batched over leading axes).

Euler angles are extrinsic x-y-z (R = Rz(c) @ Ry(b) @ Rx(a)), the convention of VITRA's action space
(SciPy's lower-case "xyz").
"""
from __future__ import annotations

import numpy as np


def euler_from_matrix(r: np.ndarray) -> np.ndarray:
    """Extrinsic xyz Euler angles of rotation matrices.

    r: [..., 3, 3] -> [..., 3] radians (a in [-pi, pi], b in [-pi/2, pi/2], c in [-pi, pi]).
    """
    r = np.asarray(r)
    sb = np.clip(-r[..., 2, 0], -1.0, 1.0)
    b = np.arcsin(sb)
    a = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    c = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    # Gimbal lock (|b| = pi/2): only a - c (or a + c) is defined; put it all in a, as SciPy does.
    lock = np.abs(sb) > 1.0 - 1e-9
    if np.any(lock):
        a_lock = np.where(sb > 0, np.arctan2(r[..., 0, 1], r[..., 1, 1]), np.arctan2(-r[..., 0, 1], r[..., 1, 1]))
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1)


def matrix_from_euler(e: np.ndarray) -> np.ndarray:
    """Rotation matrices from extrinsic xyz Euler angles.

    e: [..., 3] radians -> [..., 3, 3].
    """
    e = np.asarray(e, np.float64)
    ca, sa = np.cos(e[..., 0]), np.sin(e[..., 0])
    cb, sb = np.cos(e[..., 1]), np.sin(e[..., 1])
    cc, sc = np.cos(e[..., 2]), np.sin(e[..., 2])
    r = np.empty(e.shape[:-1] + (3, 3))
    r[..., 0, 0] = cc * cb
    r[..., 0, 1] = cc * sb * sa - sc * ca
    r[..., 0, 2] = cc * sb * ca + sc * sa
    r[..., 1, 0] = sc * cb
    r[..., 1, 1] = sc * sb * sa + cc * ca
    r[..., 1, 2] = sc * sb * ca - cc * sa
    r[..., 2, 0] = -sb
    r[..., 2, 1] = cb * sa
    r[..., 2, 2] = cb * ca
    return r


def matrix_from_axis_angle(v: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation matrices from axis-angle vectors (MANO's pose parameters).

    v: [..., 3] -> [..., 3, 3].
    """
    v = np.asarray(v, np.float64)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    small = theta < 1e-12
    k = v / np.where(small, 1.0, theta)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    kmat = np.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], axis=-1).reshape(v.shape[:-1] + (3, 3))
    s = np.sin(theta)[..., None]
    c = np.cos(theta)[..., None]
    eye = np.broadcast_to(np.eye(3), kmat.shape)
    r = eye + s * kmat + (1.0 - c) * (kmat @ kmat)
    return np.where(small[..., None], eye, r)


def axis_angle_from_matrix(r: np.ndarray) -> np.ndarray:
    """Axis-angle vectors of rotation matrices (inverse of `matrix_from_axis_angle` for angles < pi).

    r: [..., 3, 3] -> [..., 3].
    """
    r = np.asarray(r, np.float64)
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    theta = np.arccos(cos)
    w = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], axis=-1)
    s = np.sin(theta)
    scale = np.where(s > 1e-9, theta / (2.0 * np.where(s > 1e-9, s, 1.0)), 0.5)
    return w * scale[..., None]


def rotations_to_matrices(a, joints: int | None, where: str) -> np.ndarray:
    """Axis-angle ([T,3] / [T,J*3] / [T,J,3]) or matrices ([T,3,3] / [T,J,3,3]) -> matrices [T,(J,)3,3].

    joints: None for one rotation per frame (a wrist), J for per-joint rotations; `where` names the field in errors.
    """
    a = np.asarray(a, np.float64)
    t = a.shape[0]
    if joints is None:
        if a.shape == (t, 3):
            return matrix_from_axis_angle(a)
        if a.shape == (t, 3, 3):
            return a
    else:
        if a.shape in ((t, joints * 3), (t, joints, 3)):
            return matrix_from_axis_angle(a.reshape(t, joints, 3))
        if a.shape == (t, joints, 3, 3):
            return a
    raise ValueError(f"{where}: shape {a.shape} is neither axis-angle nor rotation matrices")
