"""Embodiment-aligned (EA) editing: which frames get the robot hand, and the edit jobs for them (appendix A).

Frames are sampled sparsely at a fixed interval with a fixed offset and each is edited independently with the
paper's robot-hand prompt and negative prompt; the edited frames keep the episode's hand annotations.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2
import numpy as np

from wh0_jax.data import wmh_prompts


@dataclasses.dataclass(frozen=True)
class EAConfig:
    """Frame selection. The paper fixes an interval and an offset without giving them; the defaults are ours."""

    interval: int = 8
    offset: int = 4


def ea_frames(num_frames: int, cfg: EAConfig = EAConfig()) -> np.ndarray:
    """Indices [k] int of the frames to edit: offset, offset + interval, ... below num_frames."""
    if cfg.interval < 1:
        raise ValueError(f"EA interval must be >= 1, got {cfg.interval}")
    if cfg.offset < 0:
        raise ValueError(f"EA offset must be >= 0, got {cfg.offset}")
    if num_frames < 0:
        raise ValueError(f"num_frames must be >= 0, got {num_frames}")
    return np.arange(cfg.offset, num_frames, cfg.interval, dtype=np.int64)


def ea_jobs(num_frames: int, cfg: EAConfig = EAConfig(),
            prompts: wmh_prompts.WmhPrompts = wmh_prompts.WmhPrompts()) -> list[dict]:
    """One edit job per selected frame: {frame, prompt, negative_prompt}."""
    pos, neg = wmh_prompts.ea_edit_prompts(prompts)
    return [{"frame": int(t), "prompt": pos, "negative_prompt": neg} for t in ea_frames(num_frames, cfg)]


def read_video_frames(path: str | Path, keep=None) -> tuple[dict[int, np.ndarray], int]:
    """Decode a video with OpenCV: ({index: BGR frame [h, w, 3] uint8} where `keep(index)` (all if None), count)."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FileNotFoundError(f"{path}: cannot open video")
    out, t = {}, 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            if keep is None or keep(t):
                out[t] = img
            t += 1
    finally:
        cap.release()
    return out, t


def export_ea_frames(video: str | Path, out_dir: str | Path, cfg: EAConfig = EAConfig(),
                     quality: int = 95) -> list[dict]:
    """Write the selected frames of `video` as `frame_{t:06d}.jpg` under `out_dir`; returns the jobs with files."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # one decoding pass: the selection is periodic, so frames are kept without knowing the count in advance
    keep = lambda t: t >= cfg.offset and (t - cfg.offset) % cfg.interval == 0
    imgs, n = read_video_frames(video, keep=keep)
    jobs = ea_jobs(n, cfg)
    for j in jobs:
        name = f"frame_{j['frame']:06d}.jpg"
        tmp = out_dir / f".{name}.tmp.jpg"
        if not cv2.imwrite(str(tmp), imgs[j["frame"]], [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise OSError(f"{tmp}: could not write JPEG")
        os.replace(tmp, out_dir / name)
        j["file"] = name
    return jobs
