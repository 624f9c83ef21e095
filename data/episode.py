"""Episodes (per-frame 3-D hand annotations) and the training sample of one frame: state, action chunk, masks.

An *episode* is a dict of NumPy arrays, the one form every reader (plain folders, LeRobot, VITRA annotations,
the demo generator) produces and `make_sample` consumes:

    episode_id   str
    source       str, one of wh0_jax.types.SOURCES
    instruction  str
    intrinsics   float64 [3, 3]   pinhole intrinsics of the frames, pixels
    image_hw     (int, int)       height, width of the frames the intrinsics refer to
    extrinsics   float64 [T, 4, 4] world -> camera of each frame (identity when poses are camera-frame already)
    {hand}_rot   float64 [T, 3, 3] wrist rotation, MANO canonical -> world     (hand in "left", "right")
    {hand}_transl float64 [T, 3]   wrist translation, world, metres
    {hand}_pose  float64 [T, 15, 3, 3] local MANO joint rotations
    {hand}_kept  bool [T]          frames where the hand is annotated (all False: hand absent)
    {hand}_betas float64 [10]      MANO shape
    meta         dict             free JSON-able metadata (e.g. the demo's target object position)

Actions follow VITRA's definition (rel_mode "step", action_type "angle", use_rel False): for chunk step i of
frame t, with a = t + i and b = a + 1, all in the camera frame of frame t,
    dt_i = t_cam(b) - t_cam(a),   dr_i = euler_xyz(R_cam(b) R_cam(a)^T),   theta_i = euler_xyz(pose(b)) (15 x 3),
valid when both a and b are annotated frames of the episode. One deliberate difference: VITRA clamps b to the
last frame when the window ends exactly there and keeps that (zero-motion) step valid; here a step whose b lies
past the episode end is masked, as every other out-of-episode step is.
"""
from __future__ import annotations

import numpy as np

from wh0_jax.data.geometry import euler_from_matrix
from wh0_jax.types import ACTION_DIM, CHUNK, HANDS, NUM_JOINTS, SOURCES, STATE_DIM, hand_slice

NORM_EPS = 1e-7  # VITRA's GaussianNormalizer epsilon, added to std


def hand_keys(hand: str) -> tuple[str, ...]:
    return tuple(f"{hand}_{k}" for k in ("rot", "transl", "pose", "kept", "betas"))


REQUIRED_KEYS = ("episode_id", "source", "instruction", "intrinsics", "image_hw", "extrinsics") + hand_keys(
    "left") + hand_keys("right")


def absent_hand(num_frames: int) -> dict:
    """Arrays of a hand that is never annotated (identity rotations, all frames not kept)."""
    eye = np.broadcast_to(np.eye(3), (num_frames, 3, 3)).copy()
    return {"rot": eye, "transl": np.zeros((num_frames, 3)),
            "pose": np.broadcast_to(np.eye(3), (num_frames, NUM_JOINTS, 3, 3)).copy(),
            "kept": np.zeros((num_frames,), bool), "betas": np.zeros((10,))}


def new_episode(episode_id: str, source: str, instruction: str, intrinsics, image_hw, hands: dict,
                extrinsics=None, meta: dict | None = None) -> dict:
    """Builds an episode from per-hand dicts {"rot","transl","pose","kept","betas"}; absent hands are filled in."""
    num_frames = None
    for h, d in hands.items():
        if h not in HANDS:
            raise ValueError(f"episode {episode_id}: unknown hand {h!r}")
        num_frames = len(d["transl"])
    if num_frames is None:
        raise ValueError(f"episode {episode_id}: no hand annotations")
    ep = {"episode_id": str(episode_id), "source": source, "instruction": str(instruction),
          "intrinsics": np.asarray(intrinsics, np.float64),
          "image_hw": (int(image_hw[0]), int(image_hw[1])),
          "extrinsics": (np.broadcast_to(np.eye(4), (num_frames, 4, 4)).copy() if extrinsics is None
                         else np.asarray(extrinsics, np.float64)),
          "meta": dict(meta or {})}
    for h in HANDS:
        d = hands.get(h) or absent_hand(num_frames)
        for k in ("rot", "transl", "pose", "kept", "betas"):
            ep[f"{h}_{k}"] = np.asarray(d[k], bool if k == "kept" else np.float64)
    validate_episode(ep)
    return ep


def num_frames(ep: dict) -> int:
    return int(ep["extrinsics"].shape[0])


def validate_episode(ep: dict) -> None:
    """Raises naming the episode id and field on a missing field, a wrong shape or NaN / inf in annotations."""
    eid = ep.get("episode_id", "?")
    for k in REQUIRED_KEYS:
        if k not in ep:
            raise KeyError(f"episode {eid}: missing field {k!r}")
    if ep["source"] not in SOURCES:
        raise ValueError(f"episode {eid}: source {ep['source']!r} not one of {SOURCES}")
    t = num_frames(ep)
    shapes = {"intrinsics": (3, 3), "extrinsics": (t, 4, 4)}
    for h in HANDS:
        shapes.update({f"{h}_rot": (t, 3, 3), f"{h}_transl": (t, 3), f"{h}_pose": (t, NUM_JOINTS, 3, 3),
                       f"{h}_kept": (t,), f"{h}_betas": (10,)})
    for k, shape in shapes.items():
        a = np.asarray(ep[k])
        if a.shape != shape:
            raise ValueError(f"episode {eid}: field {k!r} has shape {a.shape}, expected {shape}")
        if a.dtype != bool and not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(f"episode {eid}: field {k!r} has NaN or inf (first at index {bad})")
    if t < 2:
        raise ValueError(f"episode {eid}: {t} frames; at least 2 are needed for one action step")


def square_crop_intrinsics(intrinsics, image_hw) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Intrinsics after the centre square crop the images get, and the crop box (y0, x0, side, side)."""
    h, w = int(image_hw[0]), int(image_hw[1])
    side = min(h, w)
    y0, x0 = (h - side) // 2, (w - side) // 2
    k = np.array(intrinsics, np.float64)
    k[0, 2] -= x0
    k[1, 2] -= y0
    return k, (y0, x0, side, side)


def fov_of(intrinsics, image_hw) -> np.ndarray:
    """Horizontal and vertical FoV of the centre-square-cropped image (VITRA's formula: w = 2 cx, h = 2 cy).

    -> float32 [2] radians.
    """
    k, _ = square_crop_intrinsics(intrinsics, image_hw)
    return np.array([2 * np.arctan(k[0, 2] / k[0, 0]), 2 * np.arctan(k[1, 2] / k[1, 1])], np.float32)


def _hand_window(ep: dict, hand: str, t: int, chunk: int):
    """Per-hand state [51], state valid, actions [chunk, 51] and step validity [chunk], float64."""
    n = num_frames(ep)
    kept = np.asarray(ep[f"{hand}_kept"], bool)
    a = t + np.arange(chunk)
    b = a + 1
    ac, bc = np.minimum(a, n - 1), np.minimum(b, n - 1)
    valid = (b <= n - 1) & kept[ac] & kept[bc]
    r_wc = ep["extrinsics"][t, :3, :3]
    t_wc = ep["extrinsics"][t, :3, 3]
    rot, transl, pose = ep[f"{hand}_rot"], ep[f"{hand}_transl"], ep[f"{hand}_pose"]
    r_a, r_b = r_wc @ rot[ac], r_wc @ rot[bc]
    dt = (transl[bc] - transl[ac]) @ r_wc.T
    dr = euler_from_matrix(r_b @ np.swapaxes(r_a, -1, -2))
    theta = euler_from_matrix(pose[bc]).reshape(chunk, 3 * NUM_JOINTS)
    actions = np.concatenate([dt, dr, theta], axis=-1)
    actions[~valid] = 0.0
    state = np.concatenate([r_wc @ transl[t] + t_wc, euler_from_matrix(r_wc @ rot[t]),
                            euler_from_matrix(pose[t]).reshape(-1)])
    if not kept[t]:
        state[:] = 0.0
    return state, bool(kept[t]), actions, valid


def make_sample(episode: dict, t: int, stats: dict | None = None, chunk: int = CHUNK) -> dict:
    """State, action chunk and masks of frame t (normalised when `stats` is given, see `read_stats`).

    -> state float32 [212], state_mask float32 [212], actions float32 [chunk, 192],
       action_mask float32 [chunk, 192], fov float32 [2].
    """
    n = num_frames(episode)
    if not 0 <= t < n:
        raise IndexError(f"episode {episode.get('episode_id')}: frame {t} out of range [0, {n})")
    state = np.zeros((STATE_DIM,), np.float64)
    state_mask = np.zeros((STATE_DIM,), np.float32)
    actions = np.zeros((chunk, ACTION_DIM), np.float64)
    action_mask = np.zeros((chunk, ACTION_DIM), np.float32)
    for h in HANDS:
        s = hand_slice(h)
        st, st_ok, act, valid = _hand_window(episode, h, t, chunk)
        state[s] = st
        state_mask[s] = float(st_ok)
        actions[:, s] = act
        action_mask[:, s] = valid[:, None]
    sample = {"state": state.astype(np.float32), "state_mask": state_mask,
              "actions": actions.astype(np.float32), "action_mask": action_mask,
              "fov": fov_of(episode["intrinsics"], episode["image_hw"])}
    return normalize(sample, stats) if stats is not None else sample


def normalize(sample: dict, stats: dict) -> dict:
    """Gaussian normalisation of state and actions (masked entries stay 0), over any leading batch axes.

    state [..., 212], actions [..., chunk, 192] with their masks; stats from `read_stats`.
    """
    out = dict(sample)
    out["state"] = ((sample["state"] - stats["state_mean"]) / (stats["state_std"] + NORM_EPS)
                    * sample["state_mask"]).astype(np.float32)
    out["actions"] = ((sample["actions"] - stats["action_mean"]) / (stats["action_std"] + NORM_EPS)
                      * sample["action_mask"]).astype(np.float32)
    return out


def denormalize_actions(actions: np.ndarray, stats: dict) -> np.ndarray:
    """Inverse of the action normalisation. actions [..., 192] -> [..., 192]."""
    return actions * (stats["action_std"] + NORM_EPS) + stats["action_mean"]

