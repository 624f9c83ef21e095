"""Frames: robot base -> camera, and the fixed rotation between the Inspire hand frame and the MANO wrist frame.

Inspire hand frame (see `inspire.py`): +z towards the fingers, +y dorsal, +x to the thumb (right hand).
MANO model frame (see `mano.py`): fingers along -x, dorsal +y, thumb towards +z (right hand).
So for the right hand a vector v given in the Inspire frame is `R_MANO_FROM_INSPIRE["right"] @ v` in MANO's:
Inspire x (thumb side) -> MANO +z, Inspire y (dorsal) -> MANO +y, Inspire z (distal) -> MANO -x, i.e. a -90 deg
rotation about y. The left hands are mirror images of the right ones under x -> -x, so R_left = M R_right M.
The MANO wrist joint is placed at the Inspire hand origin (the wrist flange); no translation between them.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .mano import MIRROR, axis_angle_to_matrix, matrix_to_axis_angle

_R_RIGHT = np.array([[0.0, 0.0, -1.0],
                     [0.0, 1.0, 0.0],
                     [1.0, 0.0, 0.0]])
R_MANO_FROM_INSPIRE = {"right": _R_RIGHT, "left": MIRROR @ _R_RIGHT @ MIRROR}


def wrist_correction(hand: str = "right") -> np.ndarray:
    """R [3, 3] with v_mano = R @ v_inspire for one hand."""
    try:
        return R_MANO_FROM_INSPIRE[hand]
    except KeyError:
        raise ValueError(f"unknown hand {hand!r}; expected 'left' or 'right'") from None


def inspire_to_mano_frame(x, hand: str = "right"):
    """Points or vectors from the Inspire hand frame to the MANO model frame.

    x: [..., 3] -> [..., 3].
    """
    x = jnp.asarray(x)
    return x @ jnp.asarray(wrist_correction(hand).T, x.dtype)


def mano_to_inspire_frame(x, hand: str = "right"):
    """Inverse of `inspire_to_mano_frame`.

    x: [..., 3] -> [..., 3].
    """
    x = jnp.asarray(x)
    return x @ jnp.asarray(wrist_correction(hand), x.dtype)


def transform_points(T, x):
    """Applies homogeneous transforms.

    T: [..., 4, 4], x: [..., N, 3] -> [..., N, 3].
    """
    T = jnp.asarray(T)
    x = jnp.asarray(x, T.dtype)
    return jnp.einsum("...ij,...nj->...ni", T[..., :3, :3], x) + T[..., None, :3, 3]


def base_to_camera(x_base, T_cam_base):
    """Points in the robot base frame -> camera frame, with the camera extrinsics T_cam_base (base -> camera).

    x_base: [..., N, 3], T_cam_base: [..., 4, 4] -> [..., N, 3].
    """
    return transform_points(T_cam_base, x_base)


def wrist_in_camera(T_base_wrist, T_cam_base, hand: str = "right"):
    """MANO wrist position and global orient in the camera frame from the Inspire wrist pose in the base frame.

    T_base_wrist: [..., 4, 4] (Inspire hand frame -> base), T_cam_base: [..., 4, 4]
    -> (wrist position [..., 3], global orient axis-angle [..., 3]). For a real MANO model, `transl` is the wrist
    position minus its rest wrist joint `J_0`.
    """
    T = jnp.einsum("...ij,...jk->...ik", jnp.asarray(T_cam_base), jnp.asarray(T_base_wrist))
    R = T[..., :3, :3] @ jnp.asarray(wrist_correction(hand).T, T.dtype)
    return T[..., :3, 3], matrix_to_axis_angle(R)


def hand_orient(hand: str = "right"):
    """Axis-angle [3] of the MANO wrist in the Inspire hand frame: `inspire_to_mano` puts it in pose[:3]."""
    return matrix_to_axis_angle(jnp.asarray(wrist_correction(hand).T))


__all__ = ["R_MANO_FROM_INSPIRE", "wrist_correction", "inspire_to_mano_frame", "mano_to_inspire_frame",
           "transform_points", "base_to_camera", "wrist_in_camera", "hand_orient", "axis_angle_to_matrix",
           "matrix_to_axis_angle"]
