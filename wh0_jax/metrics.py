"""Evaluation metrics: key interaction frames, target estimation, wrist integration, hand-object distance.

The paper's grounding metric (section 5, appendix "Hand-Object Distance Evaluation"):

1. Target. Key interaction frames of an episode's hand trajectory are local minima of hand speed that coincide
   (within a few frames) with a change of grasp / release state; the target is the hand (wrist or fingertip)
   position at the first grasp key frame.
2. Prediction. From the current wrist pose (frame t, in the camera frame of t), the predicted relative wrist
   actions (physical units: VITRA's "step" actions, `dt = t(b) - t(a)` and `dr = euler_xyz(R(b) R(a)^T)` in the
   camera frame of t) are integrated step by step into wrist positions.
3. Distance. || predicted wrist - target || in cm, mean +- std over episodes. "No model" is the same distance
   from the current (initial) pose.

Pure NumPy (float64), no I/O. Euler angles are extrinsic x-y-z, as the action space (SciPy's "xyz").
"""
from __future__ import annotations

import dataclasses

import numpy as np

GRASP, RELEASE = "grasp", "release"


# --------------------------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------------------------

def matrix_from_euler(e) -> np.ndarray:
    """Rotation matrices from extrinsic xyz Euler angles (R = Rz(c) Ry(b) Rx(a)). e [..., 3] -> [..., 3, 3]."""
    e = np.asarray(e, np.float64)
    ca, sa = np.cos(e[..., 0]), np.sin(e[..., 0])
    cb, sb = np.cos(e[..., 1]), np.sin(e[..., 1])
    cc, sc = np.cos(e[..., 2]), np.sin(e[..., 2])
    rows = [cc * cb, cc * sb * sa - sc * ca, cc * sb * ca + sc * sa,
            sc * cb, sc * sb * sa + cc * ca, sc * sb * ca - cc * sa,
            -sb, cb * sa, cb * ca]
    return np.stack(rows, axis=-1).reshape(e.shape[:-1] + (3, 3))


def rotation_angle(r) -> np.ndarray:
    """Angle of rotation matrices, radians. r [..., 3, 3] -> [...]."""
    r = np.asarray(r, np.float64)
    return np.arccos(np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0))


# --------------------------------------------------------------------------------------------------------------
# Key interaction frames and the target
# --------------------------------------------------------------------------------------------------------------

def speed_from_positions(positions) -> np.ndarray:
    """Forward-difference hand speed |p(t+1) - p(t)| per frame (the last frame repeats the one before).

    positions [T, 3] (or [T, k, 3]: the mean of k points) -> [T], units of positions per frame.
    """
    p = np.asarray(positions, np.float64)
    if p.ndim == 3:
        p = p.mean(axis=1)
    if p.ndim != 2 or p.shape[-1] != 3 or p.shape[0] < 2:
        raise ValueError(f"positions: expected [T>=2, 3] or [T, k, 3], got shape {np.shape(positions)}")
    v = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    return np.concatenate([v, v[-1:]])


def grasp_closure(joints_euler) -> np.ndarray:
    """How closed the hand is: the mean rotation angle of the 15 MANO joints. joints_euler [T, 45] -> [T] rad.

    Independent of the camera frame (joint rotations are local), so it can be read from any frame's state.
    """
    j = np.asarray(joints_euler, np.float64)
    if j.ndim != 2 or j.shape[-1] % 3:
        raise ValueError(f"joints_euler: expected [T, 3k], got shape {j.shape}")
    return rotation_angle(matrix_from_euler(j.reshape(j.shape[0], -1, 3))).mean(axis=-1)


@dataclasses.dataclass(frozen=True)
class KeyFrame:
    frame: int          # the key interaction frame (a local minimum of hand speed)
    kind: str           # GRASP (the hand closes) or RELEASE (it opens)
    change: int         # the frame where the grasp state changes


def grasp_changes(closure, *, min_change: float = 0.1, valid=None) -> list[tuple[int, str]]:
    """Frames where the binary grasp state (closure above the midpoint of its range) flips: [(frame, kind)].

    closure [T]; a range below `min_change` (radians) means the hand never grasps: no changes.
    """
    c = np.asarray(closure, np.float64)
    ok = np.ones(c.shape, bool) if valid is None else np.asarray(valid, bool)
    if ok.sum() < 2:
        return []
    lo, hi = c[ok].min(), c[ok].max()
    if hi - lo < min_change:
        return []
    closed = c > (lo + hi) / 2
    idx = np.flatnonzero(ok)
    out = []
    for a, b in zip(idx[:-1], idx[1:]):
        if closed[a] != closed[b]:
            out.append((int(b), GRASP if closed[b] else RELEASE))
    return out


def local_minima(speed, valid=None, rel_tol: float = 1e-6) -> np.ndarray:
    """Frames whose speed is <= both valid neighbours (plateaus count; ends compare with their one neighbour)."""
    s = np.asarray(speed, np.float64)
    ok = np.ones(s.shape, bool) if valid is None else np.asarray(valid, bool)
    idx = np.flatnonzero(ok)
    tol = rel_tol * (np.abs(s[ok]).max() if ok.any() else 0.0)
    out = []
    for j, t in enumerate(idx):
        left = s[idx[j - 1]] if j > 0 else np.inf
        right = s[idx[j + 1]] if j + 1 < len(idx) else np.inf
        if s[t] <= left + tol and s[t] <= right + tol:
            out.append(int(t))
    return np.asarray(out, np.int64)


def key_frames(speed, closure, *, valid=None, window: int = 6, min_change: float = 0.1) -> list[KeyFrame]:
    """Key interaction frames: at each grasp / release change, the slowest local speed minimum within
    `window` frames of it (ties: the one nearest the change). speed [T], closure [T], valid [T] bool."""
    s = np.asarray(speed, np.float64)
    c = np.asarray(closure, np.float64)
    if s.shape != c.shape or s.ndim != 1:
        raise ValueError(f"speed {s.shape} and closure {c.shape} must both be [T]")
    minima = local_minima(s, valid)
    out = []
    for change, kind in grasp_changes(c, min_change=min_change, valid=valid):
        near = minima[np.abs(minima - change) <= window]
        if near.size == 0:
            continue  # the hand does not slow down around this change: not an interaction
        best = min(near, key=lambda t: (s[t], abs(int(t) - change), int(t)))
        out.append(KeyFrame(int(best), kind, change))
    return out


def estimate_target(points, speed, closure, *, valid=None, window: int = 6,
                    min_change: float = 0.1) -> tuple[np.ndarray, KeyFrame]:
    """The target position: `points` at the first grasp key frame (else the first key frame).

    points [T, 3] (wrist) or [T, k, 3] (fingertips: their mean); speed [T]; closure [T]
    -> (target [3], its KeyFrame). Raises ValueError when the trajectory has no key interaction frame.
    """
    p = np.asarray(points, np.float64)
    keys = key_frames(speed, closure, valid=valid, window=window, min_change=min_change)
    if not keys:
        raise ValueError("no key interaction frame: no grasp / release change near a local minimum of hand speed")
    grasps = [k for k in keys if k.kind == GRASP]
    key = (grasps or keys)[0]
    x = p[key.frame]
    return (x.mean(axis=0) if x.ndim == 2 else x), key


# --------------------------------------------------------------------------------------------------------------
# Integrating relative wrist actions
# --------------------------------------------------------------------------------------------------------------

def integrate_wrist(p0, r0, dt, dr, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """Wrist poses after each step of a relative action chunk, all in the camera frame of the chunk's frame.

    p(i+1) = p(i) + dt_i,  R(i+1) = euler(dr_i) R(i) (the data pipeline's step actions, inverted); masked steps
    hold the pose. p0 [..., 3], r0 [..., 3, 3] or [..., 3] (Euler), dt [..., n, 3], dr [..., n, 3] (physical
    units: metres, radians), mask [..., n] -> positions [..., n+1, 3], rotations [..., n+1, 3, 3] (index 0: start).
    """
    p0 = np.asarray(p0, np.float64)
    r0 = np.asarray(r0, np.float64)
    if r0.shape == p0.shape:  # Euler angles
        r0 = matrix_from_euler(r0)
    dt = np.asarray(dt, np.float64)
    dr = np.asarray(dr, np.float64)
    n = dt.shape[-2]
    m = np.ones(dt.shape[:-1]) if mask is None else np.asarray(mask, np.float64)
    if dt.shape != dr.shape or m.shape != dt.shape[:-1] or p0.shape != dt.shape[:-2] + (3,):
        raise ValueError(f"integrate_wrist: p0 {p0.shape}, dt {dt.shape}, dr {dr.shape}, mask {m.shape} disagree")
    pos = np.concatenate([p0[..., None, :], p0[..., None, :] + np.cumsum(dt * m[..., None], axis=-2)], axis=-2)
    step = matrix_from_euler(dr * m[..., None])
    rots = [r0]
    for i in range(n):
        rots.append(step[..., i, :, :] @ rots[-1])
    return pos, np.stack(rots, axis=-3)


def transfer_point(x, wrist_from, wrist_to) -> np.ndarray:
    """A point rigidly attached to the wrist, moved from one camera frame to another by the wrist's pose in both.

    x [..., 3] in frame A; wrist_from = (p [3], R [3, 3]) the wrist in frame A, wrist_to = (p, R) the same wrist
    pose seen in frame B -> x in frame B. (The wrist itself maps to wrist_to's p.)
    """
    pa, ra = (np.asarray(v, np.float64) for v in wrist_from)
    pb, rb = (np.asarray(v, np.float64) for v in wrist_to)
    return (np.asarray(x, np.float64) - pa) @ (rb @ ra.T).T + pb


# --------------------------------------------------------------------------------------------------------------
# Distances
# --------------------------------------------------------------------------------------------------------------

def distance_cm(a, b) -> np.ndarray:
    """Euclidean distance in cm between points in metres. a, b [..., 3] -> [...]."""
    return 100.0 * np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def summarize(values) -> dict:
    """{"mean", "std", "median", "n"} of a 1-D sample (population std, as mean +- std tables report)."""
    v = np.asarray(values, np.float64).reshape(-1)
    if v.size == 0:
        return {"mean": float("nan"), "std": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "median": float(np.median(v)), "n": int(v.size)}


def masked_mse(pred, target, mask) -> float:
    """sum((pred - target)^2 * mask) / sum(mask) over everything (nan when the mask is empty)."""
    m = np.asarray(mask, np.float64)
    d = (np.asarray(pred, np.float64) - np.asarray(target, np.float64)) ** 2 * m
    return float(d.sum() / m.sum()) if m.sum() > 0 else float("nan")
