"""The deployment-time grasp prior (paper appendix, "Deployment-time action prior"), NumPy only.

During the pre-contact phase, finger joints may only move toward closure: each finger joint's flexion is held at
or above the most-closed value the hand has reached so far (its state at each call and the executed part of every
chunk), which removes the premature opening motions raw predictions show near the object. Once the hand is
stably closed (mean flexion >= `grasp_flexion` for `hold_calls` consecutive calls) the grasp counts as reached
and the prior lets actions through unchanged, so the policy can release, until `reset()` starts the next approach.

Flexion is MANO's: the 12 joints of the index, middle, pinky and ring fingers (joints 0..11 of the 15 in the
action's theta) flex about their local z axis, +z on the right hand and -z on the left (MANO's mirrored axes);
with VITRA's extrinsic xyz Euler angles a pure flexion is the third angle. The thumb has no single closure axis
in that space and is left to the policy. Wrist motion is never touched.
"""
from __future__ import annotations

import numpy as np

from wh0_jax import types

FINGER_JOINTS = 12            # index, middle, pinky, ring x 3 (MANO joint order)
_FLEX_SIGN = {"right": 1.0, "left": -1.0}


def flexion_index(hand: str) -> np.ndarray:
    """Indices [12] of the finger flexion angles of `hand` in the 102-dim action / state layout."""
    s = types.hand_slice(hand)
    return s.start + 6 + 3 * np.arange(FINGER_JOINTS) + 2


class GraspPrior:
    """Stateful, switchable monotone-closure post-processor over physical action chunks [16, 102].

    enabled: False passes everything through. grasp_flexion: mean finger flexion (rad) that counts as closed
    (a natural fist is about 1.2). hold_calls: consecutive closed calls before the grasp counts as stable.
    execute_steps: how many steps of each chunk the robot executes before the next call (the floor follows those).
    """

    def __init__(self, enabled: bool = True, grasp_flexion: float = 0.7, hold_calls: int = 2,
                 execute_steps: int | None = None):
        if grasp_flexion <= 0 or hold_calls < 1:
            raise ValueError(f"GraspPrior: grasp_flexion must be > 0 and hold_calls >= 1, got {grasp_flexion}, "
                             f"{hold_calls}")
        self.enabled = bool(enabled)
        self.grasp_flexion = float(grasp_flexion)
        self.hold_calls = int(hold_calls)
        self.execute_steps = execute_steps
        self.reset()

    def reset(self) -> None:
        """Back to the pre-contact phase of a new approach (forgets the closure floor)."""
        self._floor = {h: None for h in types.HANDS}
        self._closed_calls = {h: 0 for h in types.HANDS}
        self.grasped = {h: False for h in types.HANDS}

    def state_dict(self) -> dict:
        return {"enabled": self.enabled, "grasped": dict(self.grasped), "closed_calls": dict(self._closed_calls),
                "floor": {h: None if f is None else f.tolist() for h, f in self._floor.items()}}

    def __call__(self, actions: np.ndarray, hands=("right",), state: np.ndarray | None = None) -> np.ndarray:
        """Applies the prior to one chunk of `hands`.

        actions [chunk, 102] physical; state [102] physical (the hand's current pose) or None -> [chunk, 102].
        """
        a = np.array(actions, np.float32, copy=True)
        if a.ndim != 2 or a.shape[1] < types.ACTIVE_ACTION_DIM:
            raise ValueError(f"GraspPrior: actions must be [chunk, {types.ACTIVE_ACTION_DIM}], got {a.shape}")
        if not self.enabled:
            return a
        n_exec = a.shape[0] if self.execute_steps is None else max(1, min(int(self.execute_steps), a.shape[0]))
        for h in hands:
            if self.grasped[h]:
                continue
            idx, sign = flexion_index(h), _FLEX_SIGN[h]
            flex = sign * a[:, idx]                                   # [chunk, 12], larger = more closed
            floor = self._floor[h]
            if state is not None:
                now = sign * np.asarray(state, np.float32)[idx]
                floor = now if floor is None else np.maximum(floor, now)
            start = flex[0] if floor is None else np.maximum(flex[0], floor)
            held = np.maximum.accumulate(np.concatenate([start[None], flex[1:]], 0), axis=0)
            a[:, idx] = sign * held
            self._floor[h] = held[n_exec - 1].copy()
            if float(held[n_exec - 1].mean()) >= self.grasp_flexion:
                self._closed_calls[h] += 1
                if self._closed_calls[h] >= self.hold_calls:
                    self.grasped[h] = True
            else:
                self._closed_calls[h] = 0
        return a
