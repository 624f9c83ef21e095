"""VITRA's released human-video annotations: `<dataset>/episodic_annotations/<episode_id>.npy` + the index.

Each .npy holds a pickled dict: extrinsics [T,4,4] (world -> camera), intrinsics [3,3], video_name,
video_decode_frame [T], anno_type ("left" / "right": the hand the episode was cut for), text {hand: [(text,
(start, end))]}, and per hand {beta [10], global_orient_worldspace [T,3,3], transl_worldspace [T,3],
hand_pose [T,15,3,3], kept_frames [T], ...}. `episode_frame_index.npz` lists (episode, frame) training pairs.
"""
from __future__ import annotations

import os

import numpy as np

from wh0_jax.data.episode import new_episode
from wh0_jax.types import HANDS

_HAND_FIELDS = {"rot": "global_orient_worldspace", "transl": "transl_worldspace", "pose": "hand_pose",
                "kept": "kept_frames", "betas": "beta"}


def _sentence(text: str) -> str:
    text = text.strip()
    return text if text.endswith(".") else text + "."


def vitra_instruction(text: dict, main: str) -> str:
    """VITRA's prompt, "Left hand: ... Right hand: ...": the main hand's first text, the other hand's first
    text or "None." (VITRA picks the other hand's text segment matching the frame and random rephrasings; one
    fixed prompt per episode here)."""
    sub = "right" if main == "left" else "left"
    main_text = _sentence(text[main][0][0]) if text.get(main) else "None."
    sub_text = _sentence(text[sub][0][0]) if text.get(sub) else "None."
    left, right = (main_text, sub_text) if main == "left" else (sub_text, main_text)
    return f"Left hand: {left} Right hand: {right}"


def read_vitra_episode(path: str, source: str = "wmh", image_hw: tuple[int, int] | None = None) -> dict:
    """An episode dict (wh0_jax.data.episode) from one VITRA annotation .npy.

    image_hw: size of the (undistorted) video frames; default (2 cy, 2 cx), as VITRA assumes.
    """
    try:
        epi = np.load(path, allow_pickle=True)
        epi = epi.item() if isinstance(epi, np.ndarray) else epi
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read VITRA annotation: {e}") from e
    if not isinstance(epi, dict):
        raise ValueError(f"{path}: expected a pickled dict, got {type(epi).__name__}")
    for k in ("extrinsics", "intrinsics", "anno_type", "text", "left", "right"):
        if k not in epi:
            raise KeyError(f"{path}: missing field {k!r}")
    hands = {}
    for h in HANDS:
        d = epi[h]
        out = {}
        for ours, theirs in _HAND_FIELDS.items():
            if theirs not in d:
                raise KeyError(f"{path}: missing field {h}.{theirs}")
            out[ours] = np.asarray(d[theirs])
        out["kept"] = out["kept"].astype(bool)
        hands[h] = out
    k = np.asarray(epi["intrinsics"], np.float64)
    hw = image_hw or (int(round(2 * k[1, 2])), int(round(2 * k[0, 2])))
    eid = os.path.splitext(os.path.basename(path))[0]
    meta = {"anno_type": epi["anno_type"], "video_name": str(epi.get("video_name", "")),
            "video_decode_frame": [int(x) for x in epi.get("video_decode_frame", [])]}
    try:
        return new_episode(eid, source, vitra_instruction(epi["text"], epi["anno_type"]), k, hw, hands,
                           extrinsics=epi["extrinsics"], meta=meta)
    except (KeyError, ValueError) as e:
        raise type(e)(f"{path}: {e}") from e


def read_vitra_index(path: str) -> list[tuple[str, int]]:
    """(episode_id, frame) pairs of VITRA's `episode_frame_index.npz` (index_frame_pair, index_to_episode_id)."""
    d = np.load(path, allow_pickle=True)
    for k in ("index_frame_pair", "index_to_episode_id"):
        if k not in d:
            raise KeyError(f"{path}: missing field {k!r}")
    ids = d["index_to_episode_id"]
    return [(str(ids[int(e)]), int(f)) for e, f in d["index_frame_pair"]]
