"""A kinematic MANO skeleton and MANO-convention forward kinematics in JAX.

The MANO model files are licence-restricted, so we ship a skeleton with MANO's joint order and parents and rest
joint positions built from published anthropometry: segment lengths as fractions of hand length from Buchholz,
Armstrong & Goldstein, "Anthropometric data for describing the kinematics of the human hand", Ergonomics 35(3),
1992 (Table 1), for a hand length of 180 mm. Pose vectors follow MANO: `[..., 48]` = global orient (3) + 15 joints x
3 axis-angle, each joint rotating about its rest position in its parent's frame (rest frames are world-aligned),
full pose without the PCA and with `flat_hand_mean=True` (zero pose = flat hand). With a real `MANO_RIGHT.pkl`,
`load_mano(path)` replaces the rest joints by `J_regressor @ v_template` and the tips by MANO's tip vertices.

Model frame of the right hand (as MANO's): fingers point along -x, the back of the hand faces +y, the thumb is
towards +z. The left hand is its mirror image (x -> -x); mirroring a pose between hands flips the y and z
axis-angle components. Keypoints are returned relative to the wrist joint (real MANO adds `J_0 + transl`).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import pickle
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from . import _lanes as ln

# MANO joint order: wrist, index 1-3, middle 1-3, pinky 1-3, ring 1-3, thumb 1-3; then 5 tips
JOINT_NAMES = ("wrist", "index1", "index2", "index3", "middle1", "middle2", "middle3", "pinky1", "pinky2",
               "pinky3", "ring1", "ring2", "ring3", "thumb1", "thumb2", "thumb3")
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)
# tips appended in the order manopth / smplx use: thumb, index, middle, ring, pinky (MANO vertex ids below)
TIP_NAMES = ("thumb_tip", "index_tip", "middle_tip", "ring_tip", "pinky_tip")
TIP_VERTICES = (745, 317, 444, 556, 673)
TIP_PARENTS = (15, 3, 6, 12, 9)
KEYPOINT_NAMES = JOINT_NAMES + TIP_NAMES
NUM_KEYPOINTS = 21
# the 21 keypoints re-ordered as OpenPose / MediaPipe (wrist, thumb 1-4, index 1-4, ..., pinky 1-4)
TO_OPENPOSE = (0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20)
# per finger (thumb, index, middle, ring, pinky): its keypoints base -> tip in our 21 order
FINGER_CHAINS = ((13, 14, 15, 16), (1, 2, 3, 17), (4, 5, 6, 18), (10, 11, 12, 19), (7, 8, 9, 20))

HAND_LENGTH = 0.180  # m, wrist crease to middle fingertip
# Buchholz et al. 1992, segment length / hand length: metacarpal, proximal, middle, distal (thumb: no middle)
_BUCHHOLZ = {"thumb": (0.251, 0.196, 0.158), "index": (0.374, 0.265, 0.143, 0.097),
             "middle": (0.373, 0.277, 0.170, 0.108), "ring": (0.336, 0.259, 0.165, 0.107),
             "pinky": (0.295, 0.206, 0.117, 0.093)}
_CARPAL = 0.072  # wrist crease -> finger CMC row, the remainder of the middle finger's chain to hand length
# fan angles in the palm plane (deg, + towards the thumb): metacarpals from the wrist, phalanges of a flat hand
_METACARPAL_FAN = {"index": 15.0, "middle": 1.0, "ring": -11.0, "pinky": -25.0}
_FINGER_FAN = {"index": 5.0, "middle": 0.0, "ring": -5.0, "pinky": -12.0}
_THUMB_CMC = (0.024, 0.019, -0.010)     # (distal, radial, dorsal) m from the wrist
_THUMB_DIR = (0.78, 0.55, -0.30)        # flat-hand thumb direction (distal, radial, dorsal), normalised below


def _hand_to_model(dist, rad, dors):
    # right-hand MANO model axes: distal = -x, dorsal = +y, radial = +z
    return np.array([-dist, dors, rad])


def _skeleton_right() -> np.ndarray:
    L = HAND_LENGTH
    kp = np.zeros((NUM_KEYPOINTS, 3))
    chains = {"index": (1, 2, 3, 17), "middle": (4, 5, 6, 18), "pinky": (7, 8, 9, 20), "ring": (10, 11, 12, 19)}
    for f, (j1, j2, j3, tip) in chains.items():
        mc, pp, mp, dp = _BUCHHOLZ[f]
        a = math.radians(_METACARPAL_FAN[f])
        kp[j1] = _hand_to_model((_CARPAL + mc) * L * math.cos(a), (_CARPAL + mc) * L * math.sin(a), 0.0)
        b = math.radians(_FINGER_FAN[f])
        u = _hand_to_model(math.cos(b), math.sin(b), 0.0)
        kp[j2] = kp[j1] + pp * L * u
        kp[j3] = kp[j2] + mp * L * u
        kp[tip] = kp[j3] + dp * L * u
    mc, pp, dp = _BUCHHOLZ["thumb"]
    u = np.asarray(_THUMB_DIR) / np.linalg.norm(_THUMB_DIR)
    u = _hand_to_model(*u)
    kp[13] = _hand_to_model(*_THUMB_CMC)
    kp[14] = kp[13] + mc * L * u
    kp[15] = kp[14] + pp * L * u
    kp[16] = kp[15] + dp * L * u
    return kp


@dataclasses.dataclass(frozen=True)
class Skeleton:
    """Rest keypoints of one hand (wrist at the origin).

    rest: [21, 3] metres, KEYPOINT_NAMES order.
    """
    rest: np.ndarray
    hand: str = "right"
    source: str = "builtin"

    def __hash__(self):
        return hash((self.hand, self.source, self.rest.tobytes()))

    def __eq__(self, other):
        return isinstance(other, Skeleton) and self.hand == other.hand and np.array_equal(self.rest, other.rest)


MIRROR = np.diag([-1.0, 1.0, 1.0])


def mirror_pose(pose):
    """The same hand articulation for the other hand (MANO left <-> right): flip y and z axis-angle components.

    pose: [..., 3n] -> [..., 3n].
    """
    pose = jnp.asarray(pose)
    s = jnp.tile(jnp.array([1.0, -1.0, -1.0], pose.dtype), pose.shape[-1] // 3)
    return pose * s


@functools.lru_cache(maxsize=None)
def builtin_skeleton(hand: str = "right") -> Skeleton:
    """Our anthropometric MANO skeleton (mean hand, 180 mm) of one hand."""
    rest = _skeleton_right()
    if hand == "left":
        rest = rest @ MIRROR
    elif hand != "right":
        raise ValueError(f"unknown hand {hand!r}; expected 'left' or 'right'")
    rest.setflags(write=False)
    return Skeleton(rest=rest, hand=hand)


class _Stub:
    """Stands in for chumpy objects while unpickling; keeps their state so arrays can be read back."""

    def __init__(self, *a, **k):
        pass

    def __setstate__(self, state):
        self.__dict__["_state"] = state


class _NoChumpyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.startswith("chumpy"):
            return _Stub
        return super().find_class(module, name)


def _array(x, key, path):
    if isinstance(x, _Stub):
        st = x.__dict__.get("_state")
        if isinstance(st, dict) and "x" in st:
            return np.asarray(st["x"], float)
        raise ValueError(f"{path}: key {key!r} is a chumpy object without an 'x' array")
    if hasattr(x, "toarray"):   # scipy.sparse J_regressor
        return np.asarray(x.toarray(), float)
    return np.asarray(x, float)


def load_mano(path, hand: str | None = None) -> Skeleton:
    """Rest keypoints from a real MANO pickle (`MANO_RIGHT.pkl` / `MANO_LEFT.pkl`), without chumpy.

    Joints are `J_regressor @ v_template` (mean shape), tips the MANO tip vertices; both relative to the wrist.
    """
    path = Path(path)
    with open(path, "rb") as f:
        data = _NoChumpyUnpickler(f, encoding="latin1").load()
    for key in ("v_template", "J_regressor"):
        if key not in data:
            raise ValueError(f"{path}: missing key {key!r} (keys: {sorted(data)})")
    v = _array(data["v_template"], "v_template", path)
    jr = _array(data["J_regressor"], "J_regressor", path)
    if v.ndim != 2 or v.shape[1] != 3 or jr.shape != (16, v.shape[0]):
        raise ValueError(f"{path}: v_template {v.shape} / J_regressor {jr.shape}; expected [V,3] / [16,V]")
    joints = jr @ v
    rest = np.concatenate([joints, v[list(TIP_VERTICES)]], 0)
    rest = rest - joints[0]
    if hand is None:
        hand = "left" if "left" in path.name.lower() else "right"
    rest.setflags(write=False)
    return Skeleton(rest=rest, hand=hand, source=str(path.name))


def skeleton_for(hand: str, skeleton: Skeleton | None) -> Skeleton:
    if skeleton is None:
        return builtin_skeleton(hand)
    if skeleton.hand != hand:
        raise ValueError(f"skeleton is for the {skeleton.hand} hand ({skeleton.source}), asked for {hand!r}")
    return skeleton


# --- rotations ---------------------------------------------------------------------------------------------------
def axis_angle_to_matrix(aa):
    """Rodrigues with a safe small-angle branch (finite gradients at zero).

    aa: [..., 3] -> [..., 3, 3].
    """
    aa = jnp.asarray(aa)
    th2 = jnp.sum(aa * aa, -1)[..., None, None]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    x, y, z = aa[..., 0], aa[..., 1], aa[..., 2]
    o = jnp.zeros_like(x)
    K = jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)
    eye = jnp.eye(3, dtype=aa.dtype)
    return eye + a * K + b * (K @ K)


def matrix_to_axis_angle(R):
    """Inverse Rodrigues (angles in [0, pi)).

    R: [..., 3, 3] -> [..., 3].
    """
    R = jnp.asarray(R)
    cos = jnp.clip((jnp.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    th = jnp.arccos(cos)
    v = jnp.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = jnp.sin(th)
    small = s < 1e-6
    scale = jnp.where(small, 0.5, th / (2.0 * jnp.where(small, 1.0, s)))
    return v * scale[..., None]


# --- forward kinematics --------------------------------------------------------------------------------------------
# the 15 finger joints as three levels of five chains (index, middle, pinky, ring, thumb); level k's parent is
# level k-1 (the wrist for level 1), so FK is three batched steps instead of fifteen
_LEVELS = ((1, 4, 7, 10, 13), (2, 5, 8, 11, 14), (3, 6, 9, 12, 15))
_TIP_OF_CHAIN = (17, 18, 20, 19, 16)   # tip keypoint of each chain, same chain order
_ORDER = np.argsort(np.array((0,) + sum(_LEVELS, ()) + _TIP_OF_CHAIN))   # level-major -> KEYPOINT_NAMES order


def _fk_one(pose, rest):
    """pose [48], rest [21, 3] -> keypoints [21, 3] (wrist at origin, global orient applied)."""
    R = axis_angle_to_matrix(pose.reshape(16, 3))
    rest = jnp.asarray(rest, pose.dtype)
    G = jnp.broadcast_to(R[0], (5, 3, 3))
    t = jnp.zeros((5, 3), pose.dtype)
    prev = np.zeros(5, int)
    out = [t[:1]]
    for lv in _LEVELS:
        lv = np.asarray(lv)
        t = t + jnp.einsum("cij,cj->ci", G, rest[lv] - rest[prev])
        G = G @ R[lv]
        out.append(t)
        prev = lv
    tips = np.asarray(_TIP_OF_CHAIN)
    out.append(t + jnp.einsum("cij,cj->ci", G, rest[tips] - rest[prev]))
    return jnp.concatenate(out, 0)[_ORDER]


def _rodrigues_lanes(aa):
    """axis-angle (3 values) -> rotation [3][3] of values, with `axis_angle_to_matrix`'s small-angle branch."""
    if all(ln.const(v) for v in aa):
        v = np.asarray(aa, float)
        th = np.linalg.norm(v)
        K = np.cross(np.eye(3), v / th) if th > 0 else np.zeros((3, 3))
        return ln.const_mat(np.eye(3) + np.sin(th) * K + (1.0 - np.cos(th)) * K @ K)
    th2 = ln.dot(aa, aa)
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    x, y, z = aa
    K = ((0.0, ln.mul(-1.0, z), y), (z, 0.0, ln.mul(-1.0, x)), (ln.mul(-1.0, y), x, 0.0))
    # K @ K = aa aa^T - th2 I
    return tuple(tuple(ln.add(ln.add(float(i == j), ln.mul(a, K[i][j])),
                              ln.mul(b, ln.sub(ln.mul(aa[i], aa[j]), th2 if i == j else 0.0)))
                       for j in range(3)) for i in range(3))


def fk_lanes(pose, rest, keypoints=tuple(range(NUM_KEYPOINTS))):
    """`mano_fk` on batch lanes (see `_lanes`): pose = 48 values (constants fold, e.g. a zero global orient).

    rest: [21, 3] -> per requested keypoint 3 values (wrist-relative).
    """
    rest = np.asarray(rest, float)
    R = [_rodrigues_lanes(pose[3 * j:3 * j + 3]) for j in range(16)]
    out = {0: (0.0, 0.0, 0.0)}
    for chain, tip in zip(zip(*_LEVELS), _TIP_OF_CHAIN):
        if not any(k in keypoints for k in chain + (tip,)):
            continue
        G, t, prev = R[0], out[0], 0
        for j in chain + (tip,):
            t = ln.vadd(t, ln.matvec(G, ln.const_vec(rest[j] - rest[prev])))
            out[j] = t
            if j != tip:
                G = ln.matmul(G, R[j])
            prev = j
    return [out[k] for k in keypoints]


@functools.partial(jax.jit, static_argnames=("hand", "skeleton"))
def mano_fk(pose, hand: str = "right", skeleton: Skeleton | None = None):
    """MANO-convention forward kinematics: 16 joints + 5 tips, metres, relative to the wrist joint.

    pose: [..., 48] (global orient + 15 x 3 axis-angle) -> [..., 21, 3] (KEYPOINT_NAMES order).
    """
    pose = jnp.asarray(pose, jnp.result_type(float))
    if pose.shape[-1] != 48:
        raise ValueError(f"mano pose must be [..., 48] (global orient + 15 x 3), got shape {pose.shape}")
    rest = skeleton_for(hand, skeleton).rest
    lead = pose.shape[:-1]
    out = jax.vmap(lambda p: _fk_one(p, rest))(pose.reshape(-1, 48))
    return out.reshape(lead + (NUM_KEYPOINTS, 3))


def grasp_poses(closure, spread=None, hand: str = "right"):
    """Synthetic natural grasps of our skeleton: flexion synergy of all fingers and an opposing thumb.

    closure: [..., 5] in [0, 1] per finger (thumb, index, middle, ring, pinky), spread: [..., 4] abduction (rad) or
    None -> pose [..., 48] (global orient zero). Used for tests and benchmarks, not a learned prior.
    """
    c = jnp.asarray(closure, jnp.result_type(float))
    dt = c.dtype
    pose = jnp.zeros(c.shape[:-1] + (16, 3), dt)
    z, y = jnp.array([0.0, 0.0, 1.0], dt), jnp.array([0.0, 1.0, 0.0], dt)
    chains = {"index": (1, 2, 3), "middle": (4, 5, 6), "ring": (10, 11, 12), "pinky": (7, 8, 9)}
    for n, (f, (j1, j2, j3)) in enumerate(chains.items()):
        g = c[..., 1 + n, None]
        pose = pose.at[..., j1, :].set(1.15 * g * z)
        if spread is not None:
            pose = pose.at[..., j1, :].add(jnp.asarray(spread, dt)[..., n, None] * (1.0 - g) * y)
        pose = pose.at[..., j2, :].set(1.45 * g * z).at[..., j3, :].set(1.0 * g * z)
    rest = builtin_skeleton("right").rest
    u = rest[14] - rest[13]
    u = u / np.linalg.norm(u)
    curl = np.cross(u, np.array([0.0, -1.0, -0.5]))
    curl = jnp.asarray(curl / np.linalg.norm(curl), dt)
    g = c[..., 0, None]
    pose = pose.at[..., 13, :].set(g * (0.9 * jnp.array([1.0, 0.0, 0.0], dt) + 0.3 * curl))
    pose = pose.at[..., 14, :].set(0.6 * g * curl).at[..., 15, :].set(0.8 * g * curl)
    pose = pose.reshape(c.shape[:-1] + (48,))
    return mirror_pose(pose) if hand == "left" else pose
