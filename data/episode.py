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

Optional fields (set by `read_vitra_episode` for VITRA's annotations):

    chunk_rule   str              how `make_sample` bounds and masks a chunk (`CHUNK_RULES`; default "episode_end")
    framing      str              the framing whose FoV `make_sample` reports by default (wh0_jax.framing;
                                  default "center_crop")
    main_hand    str              VITRA's anno_type: the hand the episode was cut for
    hand_text    dict             {hand: [(text, start, end), ...]}: per-hand text segments over frames [start, end)

Actions follow VITRA's definition (rel_mode "step", action_type "angle", use_rel False): chunk step k of frame t
is the transition from frame a_k to frame b_k, all in the camera frame of frame t,
    dt_k = t_cam(b) - t_cam(a),   dr_k = euler_xyz(R_cam(b) R_cam(a)^T),   theta_k = euler_xyz(pose(b)) (15 x 3);
the state is frame t's, valid when the hand is annotated there. Which frames a step joins, and whether it is
valid, is the chunk rule's:

- "vitra" (VITRA's `get_item_frame` / `_prepare_side_window` / `_make_action_window_vec`; the rule of VITRA's
  annotations): each hand has a range [start, end]. The main hand's is [0, T-1]; the other hand's is [s, e-1] of
  its first text segment (s, e) holding t, or [0, T-1] when none does or it has no text. The window is
  win = t + arange(chunk), its frames idx = clip(win, start, end) and one extra frame
  clip(idx[-1] + 1, start, end); step k joins idx[k] to the next of those frames. A slot whose win lies outside
  the range is invalid, and so is the extra frame when any slot is; step k is valid iff both its frames are
  kept and valid. A window ending exactly on `end` thus keeps its last step, a valid zero wrist motion whose
  finger joints are the previous step's; an overflowing one has end - t valid steps.
- "episode_end" (our episode folders, WM-H and teleop, and the demo): a_k = t + k, b_k = a_k + 1, valid iff
  both are annotated frames of the episode. A step whose b lies past the last frame is masked, also when the
  window ends exactly there (VITRA keeps that step as a zero motion), so no chunk holds a made-up step.
"""
from __future__ import annotations

import numpy as np

from wh0_jax import framing as framing_lib
from wh0_jax.data.geometry import euler_from_matrix
from wh0_jax.types import ACTION_DIM, CHUNK, HANDS, NUM_JOINTS, SOURCES, STATE_DIM, hand_slice

NORM_EPS = 1e-7  # VITRA's GaussianNormalizer epsilon, added to std
CHUNK_RULES = ("episode_end", "vitra")
DEFAULT_CHUNK_RULE = "episode_end"


def hand_keys(hand: str) -> tuple[str, ...]:
    return tuple(f"{hand}_{k}" for k in ("rot", "transl", "pose", "kept", "betas"))


REQUIRED_KEYS = ("episode_id", "source", "instruction", "intrinsics", "image_hw", "extrinsics") + hand_keys(
    "left") + hand_keys("right")
OPTIONAL_KEYS = ("chunk_rule", "framing", "main_hand", "hand_text")


def absent_hand(num_frames: int) -> dict:
    """Arrays of a hand that is never annotated (identity rotations, all frames not kept)."""
    eye = np.broadcast_to(np.eye(3), (num_frames, 3, 3)).copy()
    return {"rot": eye, "transl": np.zeros((num_frames, 3)),
            "pose": np.broadcast_to(np.eye(3), (num_frames, NUM_JOINTS, 3, 3)).copy(),
            "kept": np.zeros((num_frames,), bool), "betas": np.zeros((10,))}


def new_episode(episode_id: str, source: str, instruction: str, intrinsics, image_hw, hands: dict,
                extrinsics=None, meta: dict | None = None, **optional) -> dict:
    """Builds an episode from per-hand dicts {"rot","transl","pose","kept","betas"}; absent hands are filled in.

    optional: the optional fields of the module docstring (chunk_rule, framing, main_hand, hand_text).
    """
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
    for k, v in optional.items():
        if k not in OPTIONAL_KEYS:
            raise ValueError(f"episode {episode_id}: unknown field {k!r}; optional fields are {OPTIONAL_KEYS}")
        ep[k] = v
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
    if ep.get("chunk_rule", DEFAULT_CHUNK_RULE) not in CHUNK_RULES:
        raise ValueError(f"episode {eid}: field 'chunk_rule' is {ep['chunk_rule']!r}, not one of {CHUNK_RULES}")
    framing_lib.check(ep.get("framing"), f"episode {eid}: field 'framing'")
    if ep.get("main_hand") is not None and ep["main_hand"] not in HANDS:
        raise ValueError(f"episode {eid}: field 'main_hand' is {ep['main_hand']!r}, not one of {HANDS}")
    for h, segs in (ep.get("hand_text") or {}).items():
        if h not in HANDS:
            raise ValueError(f"episode {eid}: field 'hand_text' has unknown hand {h!r}")
        for i, seg in enumerate(segs):
            if len(seg) != 3 or not isinstance(seg[0], str):
                raise ValueError(f"episode {eid}: hand_text[{h!r}][{i}] is {seg!r}, expected (text, start, end)")
            s0, e0 = int(seg[1]), int(seg[2])
            if not 0 <= s0 <= e0 <= t:
                raise ValueError(f"episode {eid}: hand_text[{h!r}][{i}] covers frames [{s0}, {e0}), outside the "
                                 f"episode's [0, {t})")


def square_crop_intrinsics(intrinsics, image_hw) -> tuple[np.ndarray, tuple[int, int, int, int]]:
    """Intrinsics after the centre square crop the images get, and the crop box (y0, x0, side, side)."""
    y0, x0, side = framing_lib.crop_box(image_hw)
    k = np.array(intrinsics, np.float64)
    k[0, 2] -= x0
    k[1, 2] -= y0
    return k, (y0, x0, side, side)


def fov_of(intrinsics, image_hw, framing: str = framing_lib.LEGACY) -> np.ndarray:
    """Horizontal and vertical FoV the model gets for frames of size image_hw with these intrinsics.

    "center_crop": that of the centre square crop (VITRA's formula, w = 2 cx, h = 2 cy, on the crop); "vitra":
    that of the whole frame as VITRA computes it (wh0_jax.framing.vitra_fov). -> float32 [2] radians.
    """
    return framing_lib.fov_of(intrinsics, image_hw, framing)


def text_segment(ep: dict, hand: str, t: int) -> tuple[str, int, int] | None:
    """The hand's first text segment (text, start, end) holding frame t (start <= t < end), or None.

    VITRA draws one at random when several overlap; the first is taken here so a sample is a function of (ep, t).
    """
    for seg in (ep.get("hand_text") or {}).get(hand) or ():
        if int(seg[1]) <= t < int(seg[2]):
            return str(seg[0]), int(seg[1]), int(seg[2])
    return None


def hand_range(ep: dict, hand: str, t: int) -> tuple[int, int]:
    """The frames [start, end] (inclusive) a hand's chunk of frame t stays in under the "vitra" rule."""
    n = num_frames(ep)
    main = ep.get("main_hand")
    if main is None or hand == main:
        return 0, n - 1
    seg = text_segment(ep, hand, t)
    return (seg[1], seg[2] - 1) if seg else (0, n - 1)


def _sentence(text: str) -> str:
    text = text.strip()
    return text if text.endswith(".") else text + "."


def frame_instruction(ep: dict, t: int) -> str:
    """The prompt of frame t: VITRA's "Left hand: ... Right hand: ..." for episodes with per-hand text (the main
    hand's first text; the other hand's segment holding t, or "None."), else the episode's instruction.

    VITRA also draws among rephrasings (text_rephrase) at random; the annotated text is taken here.
    """
    main = ep.get("main_hand")
    texts = ep.get("hand_text")
    if main is None or texts is None:
        return ep["instruction"]
    sub = "right" if main == "left" else "left"
    main_segs = texts.get(main) or ()
    main_text = _sentence(main_segs[0][0]) if main_segs else "None."
    seg = text_segment(ep, sub, t)
    sub_text = _sentence(seg[0]) if seg else "None."
    left, right = (main_text, sub_text) if main == "left" else (sub_text, main_text)
    return f"Left hand: {left} Right hand: {right}"


def chunk_frames(ep: dict, hand: str, t: int, chunk: int = CHUNK, rule: str | None = None):
    """Frames each chunk step joins and whether it is valid, under a chunk rule (module docstring).

    -> (a int [chunk], b int [chunk], step valid bool [chunk], state valid bool).
    """
    rule = rule or ep.get("chunk_rule", DEFAULT_CHUNK_RULE)
    n = num_frames(ep)
    kept = np.asarray(ep[f"{hand}_kept"], bool)
    win = t + np.arange(chunk)
    if rule == "vitra":
        start, end = hand_range(ep, hand, t)
        oob = (win < start) | (win > end)
        idx = np.clip(win, start, end)
        frames = np.append(idx, np.clip(idx[-1] + 1, start, end))
        ok = kept[frames].copy()
        if oob.any():
            ok[:chunk][oob] = False
            if idx[-1] + 1 > end:
                ok[-1] = False
        return frames[:-1], frames[1:], ok[:-1] & ok[1:], bool(ok[0])
    if rule != "episode_end":
        raise ValueError(f"episode {ep.get('episode_id')}: chunk rule {rule!r} not one of {CHUNK_RULES}")
    a, b = np.minimum(win, n - 1), np.minimum(win + 1, n - 1)
    return a, b, (win + 1 <= n - 1) & kept[a] & kept[b], bool(kept[t])


def _hand_window(ep: dict, hand: str, t: int, chunk: int, rule: str | None):
    """Per-hand state [51], state valid, actions [chunk, 51] and step validity [chunk], float64."""
    a, b, valid, state_ok = chunk_frames(ep, hand, t, chunk, rule)
    r_wc = ep["extrinsics"][t, :3, :3]
    t_wc = ep["extrinsics"][t, :3, 3]
    rot, transl, pose = ep[f"{hand}_rot"], ep[f"{hand}_transl"], ep[f"{hand}_pose"]
    r_a, r_b = r_wc @ rot[a], r_wc @ rot[b]
    dt = (transl[b] - transl[a]) @ r_wc.T
    dr = euler_from_matrix(r_b @ np.swapaxes(r_a, -1, -2))
    theta = euler_from_matrix(pose[b]).reshape(chunk, 3 * NUM_JOINTS)
    actions = np.concatenate([dt, dr, theta], axis=-1)
    actions[~valid] = 0.0
    state = np.concatenate([r_wc @ transl[t] + t_wc, euler_from_matrix(r_wc @ rot[t]),
                            euler_from_matrix(pose[t]).reshape(-1)])
    if not state_ok:
        state[:] = 0.0
    return state, state_ok, actions, valid


def make_sample(episode: dict, t: int, stats: dict | None = None, chunk: int = CHUNK, *, rule: str | None = None,
                framing: str | None = None) -> dict:
    """State, action chunk and masks of frame t (normalised when `stats` is given, see `read_stats`).

    rule: the chunk rule (`CHUNK_RULES`; None: the episode's `chunk_rule`, "episode_end" when it has none);
    framing: whose FoV (wh0_jax.framing; None: the episode's `framing`, "center_crop" when it has none).
    -> state float32 [212], state_mask float32 [212], actions float32 [chunk, 192],
       action_mask float32 [chunk, 192], fov float32 [2], instruction str (`frame_instruction`).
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
        st, st_ok, act, valid = _hand_window(episode, h, t, chunk, rule)
        state[s] = st
        state_mask[s] = float(st_ok)
        actions[:, s] = act
        action_mask[:, s] = valid[:, None]
    fr = framing if framing is not None else episode.get("framing", framing_lib.LEGACY)
    sample = {"state": state.astype(np.float32), "state_mask": state_mask,
              "actions": actions.astype(np.float32), "action_mask": action_mask,
              "fov": fov_of(episode["intrinsics"], episode["image_hw"], fr),
              "instruction": frame_instruction(episode, t)}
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

