"""VITRA's released human-video annotations: `<dataset>/episodic_annotations/<episode_id>.npy` + the index.

Each .npy holds a pickled dict: extrinsics [T,4,4] (world -> camera), intrinsics [3,3], video_name,
video_decode_frame [T], anno_type ("left" / "right": the hand the episode was cut for), text {hand: [(text,
(start, end))]}, and per hand {beta [10], global_orient_worldspace [T,3,3], transl_worldspace [T,3],
hand_pose [T,15,3,3], kept_frames [T], ...}. `episode_frame_index.npz` lists (episode, frame) training pairs.

Samples of these episodes follow VITRA's `get_item_frame`: its window / mask rule (chunk rule "vitra",
wh0_jax.data.episode), its per-frame prompt (`frame_instruction`) and its FoV (framing "vitra").
"""
from __future__ import annotations

import os

import numpy as np

from wh0_jax.data.episode import frame_instruction, new_episode
from wh0_jax.types import HANDS

_HAND_FIELDS = {"rot": "global_orient_worldspace", "transl": "transl_worldspace", "pose": "hand_pose",
                "kept": "kept_frames", "betas": "beta"}


# VITRA's EgoExo4D frames: the undistorted 1408 x 1408 video resized to 448 and centre-cropped to 256
# (`get_item_frame`: compute_new_intrinsics_crop(K, 1408, 256 / 448 * 1408, H)).
EGOEXO4D_SIZE = 1408
EGOEXO4D_CROP = 256 / 448 * EGOEXO4D_SIZE


def _hand_text(text: dict, path: str) -> dict:
    """VITRA's {hand: [(text, (start, end)), ...]} -> {hand: [(text, start, end), ...]}."""
    out = {}
    for h in HANDS:
        segs = []
        for i, item in enumerate(text.get(h) or ()):
            try:
                sentence, (start, end) = item
                segs.append((str(sentence), int(start), int(end)))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{path}: text[{h!r}][{i}] is {item!r}, expected (text, (start, end))") from e
        out[h] = segs
    return out


def egoexo4d_intrinsics(k, size: int) -> np.ndarray:
    """VITRA's intrinsics of an EgoExo4D frame: the 1408-pixel camera's, centre-cropped to 256/448 of the frame
    and scaled to `size` pixels (`compute_new_intrinsics_crop`)."""
    k = np.asarray(k, np.float64)
    off = (EGOEXO4D_SIZE - EGOEXO4D_CROP) / 2
    sc = size / EGOEXO4D_CROP
    return np.array([[k[0, 0] * sc, 0, (k[0, 2] - off) * sc], [0, k[1, 1] * sc, (k[1, 2] - off) * sc], [0, 0, 1]])


def read_vitra_episode(path: str, source: str = "wmh", image_hw: tuple[int, int] | None = None) -> dict:
    """An episode dict (wh0_jax.data.episode) from one VITRA annotation .npy, with VITRA's sample rules: chunk
    rule "vitra", framing "vitra", the main hand (anno_type) and the per-hand text segments.

    image_hw: size of the (undistorted) video frames; default (2 cy, 2 cx), as VITRA assumes. EgoExo4D episodes
    (id "EgoExo4D_...") get VITRA's intrinsics of its 256/448 centre crop, at image_hw (default 256 x 256).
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
    if epi["anno_type"] not in HANDS:
        raise ValueError(f"{path}: field 'anno_type' is {epi['anno_type']!r}, not one of {HANDS}")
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
    eid = os.path.splitext(os.path.basename(path))[0]
    if eid.split("_")[0] == "EgoExo4D":
        hw = image_hw or (256, 256)
        k = egoexo4d_intrinsics(k, hw[0])
    else:
        hw = image_hw or (int(round(2 * k[1, 2])), int(round(2 * k[0, 2])))
    meta = {"anno_type": epi["anno_type"], "video_name": str(epi.get("video_name", "")),
            "video_decode_frame": [int(x) for x in epi.get("video_decode_frame", [])]}
    text = _hand_text(epi["text"], path)
    if not text[epi["anno_type"]]:
        raise ValueError(f"{path}: field 'text' has no segment for the main hand {epi['anno_type']!r}")
    try:
        ep = new_episode(eid, source, "", k, hw, hands, extrinsics=epi["extrinsics"], meta=meta,
                         chunk_rule="vitra", framing="vitra", main_hand=epi["anno_type"], hand_text=text)
    except (KeyError, ValueError) as e:
        raise type(e)(f"{path}: {e}") from e
    ep["instruction"] = frame_instruction(ep, 0)
    return ep


def read_vitra_index(path: str) -> list[tuple[str, int]]:
    """(episode_id, frame) pairs of VITRA's `episode_frame_index.npz` (index_frame_pair, index_to_episode_id)."""
    d = np.load(path, allow_pickle=True)
    for k in ("index_frame_pair", "index_to_episode_id"):
        if k not in d:
            raise KeyError(f"{path}: missing field {k!r}")
    ids = d["index_to_episode_id"]
    return [(str(ids[int(e)]), int(f)) for e, f in d["index_frame_pair"]]
