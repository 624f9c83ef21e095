"""The action and state layout shared by every part (VITRA's padded MANO space).

Per frame, in the camera frame of the current observation:
`[dt_l(3), dr_l(3, Euler), theta_l(45 = 15 MANO joints x 3), dt_r, dr_r, theta_r]`; left hand 0:51, right 51:102.
Actions live in a 192-wide padded space (102:192 unused), state in a 212-wide space (0:102 as the actions,
192:212 MANO betas of both hands, unused by Wh0), so VITRA-trained weights map one to one.
"""
from __future__ import annotations

import numpy as np

ACTION_DIM = 192          # padded action width (VITRA)
ACTIVE_ACTION_DIM = 102   # paper eq. 1
STATE_DIM = 212           # padded state width (VITRA)
CHUNK = 16                # appendix: 16 future steps per chunk
HAND_DIM = 51             # 3 translation + 3 Euler + 45 joint values
NUM_JOINTS = 15
FOV_DIM = 2

HANDS = ("left", "right")
LEFT = slice(0, 51)
RIGHT = slice(51, 102)
BETAS = slice(192, 212)   # state only: 10 MANO betas per hand


def hand_slice(hand: str) -> slice:
    if hand == "left":
        return LEFT
    if hand == "right":
        return RIGHT
    raise ValueError(f"unknown hand {hand!r}; expected 'left' or 'right'")


def components() -> dict[str, slice]:
    """The four loss components over the action dims (wrist 6-D and 45 joints per hand)."""
    return {"left_wrist": slice(0, 6), "left_joints": slice(6, 51),
            "right_wrist": slice(51, 57), "right_joints": slice(57, 102)}


def hand_action_mask(hands=("right",), chunk: int = CHUNK) -> np.ndarray:
    """[chunk, ACTION_DIM] float mask with ones on the active dims of the given hands."""
    m = np.zeros((chunk, ACTION_DIM), np.float32)
    for h in hands:
        m[:, hand_slice(h)] = 1.0
    return m


def hand_state_mask(hands=("right",)) -> np.ndarray:
    """[STATE_DIM] float mask with ones on the state dims of the given hands (betas stay off)."""
    m = np.zeros((STATE_DIM,), np.float32)
    for h in hands:
        m[hand_slice(h)] = 1.0
    return m

# Data sources, as the paper names them; `batch["source"]` holds the index. Robot-data loss weights apply to
# "teleop"; the others are human-hand data (VITRA weights 1.0).
SOURCES = ("wmh", "wmh_ea", "teleop", "hoi4d")
ROBOT_SOURCES = ("teleop",)


def source_id(name: str) -> int:
    if name not in SOURCES:
        raise ValueError(f"unknown source {name!r}; expected one of {SOURCES}")
    return SOURCES.index(name)
