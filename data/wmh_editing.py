"""Scene-aligned editing: guide rectangles for the image editor (appendix A, "Scene-Aligned Image Editing").

Each object gets a rectangle covering a fixed proportion of the image, its centre drawn uniformly inside the
reachable workspace region; several objects are placed one after another without overlap. The rectangle is drawn
on the scene image with OpenCV and the paper's edit prompt is filled with the object; the editor receives that
pair. Objects are inserted one edit at a time, so the guide of object k is drawn on the output of edit k-1.
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from wh0_jax.data import wmh_prompts


@dataclasses.dataclass(frozen=True)
class GuideConfig:
    """Guide-rectangle geometry. The paper gives no numbers; the defaults are ours."""

    area_fraction: float = 0.04    # of the image area, per rectangle ("a fixed proportion of the image")
    aspect: float = 1.0            # rectangle width / height, in pixels
    # reachable workspace as (x0, y0, x1, y1) fractions of width / height: the lower-middle of a top-down view,
    # where a hand entering from the bottom edge can act
    region: tuple[float, float, float, float] = (0.2, 0.3, 0.8, 0.85)
    gap: int = 4                   # pixels kept free between two rectangles
    max_tries: int = 200           # rejection-sampling draws per rectangle
    color: tuple[int, int, int] = (0, 0, 255)  # BGR
    thickness: int = 3


def rect_size(image_hw: tuple[int, int], cfg: GuideConfig) -> tuple[int, int]:
    """(width, height) in pixels of a rectangle covering `area_fraction` of the image."""
    h_img, w_img = image_hw
    area = cfg.area_fraction * h_img * w_img
    h = int(round(np.sqrt(area / cfg.aspect)))
    w = int(round(cfg.aspect * h))
    if not (0 < w <= w_img and 0 < h <= h_img):
        raise ValueError(f"guide rectangle {w}x{h} does not fit a {w_img}x{h_img} image "
                         f"(area_fraction={cfg.area_fraction}, aspect={cfg.aspect})")
    return w, h


def _overlaps(a: np.ndarray, b: np.ndarray, gap: int) -> bool:
    return not (a[2] + gap <= b[0] or b[2] + gap <= a[0] or a[3] + gap <= b[1] or b[3] + gap <= a[1])


def sample_guide_rects(image_hw: tuple[int, int], n: int, rng: np.random.Generator,
                       cfg: GuideConfig = GuideConfig()) -> np.ndarray:
    """`n` non-overlapping rectangles [n, 4] int (x0, y0, x1, y1; x1, y1 exclusive), centres in the region.

    Rectangles lie fully inside the image; centres are uniform over the part of the region where that holds.
    """
    h_img, w_img = image_hw
    w, h = rect_size(image_hw, cfg)
    rx0, ry0, rx1, ry1 = cfg.region
    if not (0.0 <= rx0 < rx1 <= 1.0 and 0.0 <= ry0 < ry1 <= 1.0):
        raise ValueError(f"guide region {cfg.region} must be (x0, y0, x1, y1) fractions with x0 < x1, y0 < y1")
    cx_lo, cx_hi = max(rx0 * w_img, w / 2), min(rx1 * w_img, w_img - w / 2)
    cy_lo, cy_hi = max(ry0 * h_img, h / 2), min(ry1 * h_img, h_img - h / 2)
    if cx_lo > cx_hi or cy_lo > cy_hi:
        raise ValueError(f"no {w}x{h} rectangle centred in region {cfg.region} fits a {w_img}x{h_img} image")
    rects: list[np.ndarray] = []
    for k in range(n):
        for _ in range(cfg.max_tries):
            cx, cy = rng.uniform(cx_lo, cx_hi), rng.uniform(cy_lo, cy_hi)
            x0 = min(max(int(round(cx - w / 2)), 0), w_img - w)
            y0 = min(max(int(round(cy - h / 2)), 0), h_img - h)
            r = np.array([x0, y0, x0 + w, y0 + h])
            if not any(_overlaps(r, o, cfg.gap) for o in rects):
                rects.append(r)
                break
        else:
            raise ValueError(f"could not place guide rectangle {k + 1} of {n} ({w}x{h}) without overlap in "
                             f"{cfg.max_tries} tries; lower area_fraction or n, or widen the region")
    return np.stack(rects).astype(np.int64) if rects else np.zeros((0, 4), np.int64)


def draw_guides(image: np.ndarray, rects: np.ndarray, cfg: GuideConfig = GuideConfig()) -> np.ndarray:
    """A copy of `image` [h, w, 3] uint8 (BGR) with the rectangles [n, 4] outlined."""
    out = np.ascontiguousarray(image).copy()
    for x0, y0, x1, y1 in np.asarray(rects, np.int64).reshape(-1, 4):
        cv2.rectangle(out, (int(x0), int(y0)), (int(x1) - 1, int(y1) - 1), cfg.color, cfg.thickness)
    return out


def object_phrase(adjective: str, noun: str) -> str:
    """'a red mug' / 'an orange cup': how an object is named in the edit prompt."""
    words = f"{adjective} {noun}".strip()
    return ("an " if words[:1] in "aeiou" else "a ") + words


@dataclasses.dataclass(frozen=True)
class EditStep:
    """One insertion: the object, its guide rectangle (x0, y0, x1, y1) and the filled edit prompt."""

    object: str
    rect: tuple[int, int, int, int]
    prompt: str


def plan_scene_edits(image_hw: tuple[int, int], objects: list[str], rng: np.random.Generator,
                     cfg: GuideConfig = GuideConfig(),
                     prompts: wmh_prompts.WmhPrompts = wmh_prompts.WmhPrompts()) -> list[EditStep]:
    """One `EditStep` per object, rectangles sampled without overlap, in insertion order."""
    rects = sample_guide_rects(image_hw, len(objects), rng, cfg)
    return [EditStep(obj, tuple(int(v) for v in r), wmh_prompts.scene_edit_prompt(obj, prompts))
            for obj, r in zip(objects, rects)]
