"""How a camera frame becomes the model's square image and its FoV (NumPy only; the data pipeline and the
exported policy's runtime both use it).

Two framings:
- "vitra": the whole frame resized to size x size, its aspect squashed, as PaliGemma's processor does to every
  frame in VITRA's training (`vitra/datasets/dataset.py` hands it the decoded frame) and inference; the FoV is the
  whole frame's as VITRA's dataset computes it (`compute_new_intrinsics_resize` then `calculate_fov`:
  `[2 atan(cx / fx), 2 atan(cy / fy)]` of the frame's intrinsics). The resize is the processor's: transformers'
  `SiglipImageProcessor` resamples with PIL's BICUBIC (its default, `resample: 3`), which `squash` reproduces
  to the grey level (PIL's fixed-point coefficients, horizontal pass then vertical, each rounded to 8 bits).
- "center_crop": the centre square of the short side, resized (OpenCV's area filter shrinking, bilinear
  growing); the FoV is that of the crop. Shards, runs and exports made before the option existed hold this one.
"""
from __future__ import annotations

import functools

import numpy as np

FRAMINGS = ("vitra", "center_crop")
LEGACY = "center_crop"   # what a manifest or config without a framing field holds

# PIL's 8-bit resampling: coefficients in fixed point with this many fractional bits (Resample.c).
_PRECISION_BITS = 32 - 8 - 2
_BICUBIC_A = -0.5        # PIL's bicubic (Keys) parameter; OpenCV's INTER_CUBIC uses -0.75 and no antialiasing
_BICUBIC_SUPPORT = 2.0
_BLOCK = 16              # output rows per banded matmul block in `squash`


def check(framing, where: str = "framing") -> str:
    """The framing name, or a ValueError naming `where`; None is the legacy framing."""
    if framing is None:
        return LEGACY
    if framing not in FRAMINGS:
        raise ValueError(f"{where}: framing {framing!r} not one of {FRAMINGS}")
    return framing


# --------------------------------------------------------------------------------------------------------------
# FoV
# --------------------------------------------------------------------------------------------------------------

def crop_box(hw) -> tuple[int, int, int]:
    """(y0, x0, side) of the centre square crop of an h x w image."""
    h, w = int(hw[0]), int(hw[1])
    side = min(h, w)
    return (h - side) // 2, (w - side) // 2, side


def vitra_fov(intrinsics, image_hw) -> np.ndarray:
    """VITRA's FoV of a whole frame: its intrinsics rescaled to the frame (`compute_new_intrinsics_resize`), then
    `calculate_fov(2 cy', 2 cx', K')`; equal to [2 atan(cx / fx), 2 atan(cy / fy)]. -> float32 [2] radians."""
    k = np.asarray(intrinsics, np.float64)
    h, w = float(image_hw[0]), float(image_hw[1])
    sx, sy = w / (2 * k[0, 2]), h / (2 * k[1, 2])
    fx, fy, cx, cy = k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy
    return np.array([2 * np.arctan(2 * cx / (2 * fx)), 2 * np.arctan(2 * cy / (2 * fy))], np.float32)


def crop_fov(intrinsics, image_hw) -> np.ndarray:
    """FoV of the centre square crop of an h x w frame with these intrinsics (VITRA's formula on the crop's
    principal point). -> float32 [2] radians."""
    y0, x0, _ = crop_box(image_hw)
    k = np.asarray(intrinsics, np.float64)
    return np.array([2 * np.arctan((k[0, 2] - x0) / k[0, 0]), 2 * np.arctan((k[1, 2] - y0) / k[1, 1])], np.float32)


def fov_of(intrinsics, image_hw, framing: str) -> np.ndarray:
    """The model's FoV input for a frame of size image_hw with these intrinsics. -> float32 [2] radians."""
    return vitra_fov(intrinsics, image_hw) if check(framing) == "vitra" else crop_fov(intrinsics, image_hw)


# --------------------------------------------------------------------------------------------------------------
# PIL's BICUBIC resize
# --------------------------------------------------------------------------------------------------------------

def _bicubic(x: np.ndarray) -> np.ndarray:
    x = np.abs(x)
    a = _BICUBIC_A
    near = ((a + 2.0) * x - (a + 3.0)) * x * x + 1
    far = (((x - 5) * x + 8) * x - 4) * a
    return np.where(x < 1.0, near, np.where(x < 2.0, far, 0.0))


@functools.lru_cache(maxsize=32)
def bicubic_weights(n_in: int, n_out: int) -> np.ndarray:
    """PIL's BICUBIC coefficients resizing n_in samples to n_out, as the integers its 8-bit path uses.

    -> float64 [n_out, n_in] of integers (row sums about 2**22); out = floor((w @ x + 2**21) / 2**22), clipped.
    Shrinking, the kernel is stretched by the scale (PIL's antialiasing).
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"bicubic_weights: sizes must be >= 1, got {n_in} -> {n_out}")
    scale = n_in / n_out
    fscale = max(scale, 1.0)
    support = _BICUBIC_SUPPORT * fscale
    w = np.zeros((n_out, n_in), np.float64)
    for i in range(n_out):
        center = (i + 0.5) * scale
        lo = max(int(center - support + 0.5), 0)          # C's (int): toward zero, as PIL
        hi = min(int(center + support + 0.5), n_in)
        k = _bicubic(((np.arange(lo, hi, dtype=np.float64) - center) + 0.5) * (1.0 / fscale))
        total = k.sum()
        if total != 0.0:
            k = k / total
        one = float(1 << _PRECISION_BITS)
        w[i, lo:hi] = np.where(k < 0, np.trunc(-0.5 + k * one), np.trunc(0.5 + k * one))
    return w


@functools.lru_cache(maxsize=32)
def _blocks(n_in: int, n_out: int) -> tuple[tuple[int, int, int, int, np.ndarray], ...]:
    """The banded weights as (out_lo, out_hi, in_lo, in_hi, weights) blocks of `_BLOCK` output rows."""
    w = bicubic_weights(n_in, n_out)
    out = []
    for lo in range(0, n_out, _BLOCK):
        hi = min(lo + _BLOCK, n_out)
        cols = np.nonzero(w[lo:hi].any(axis=0))[0]
        a, b = (int(cols[0]), int(cols[-1]) + 1) if cols.size else (0, 1)
        out.append((lo, hi, a, b, np.ascontiguousarray(w[lo:hi, a:b])))
    return tuple(out)


def _round8(acc: np.ndarray) -> np.ndarray:
    """PIL's clip8 of the fixed-point sums (exact: the float64 sums of integer products are integers)."""
    return np.clip(np.floor((acc + float(1 << (_PRECISION_BITS - 1))) * (1.0 / (1 << _PRECISION_BITS))), 0, 255)


def squash(img: np.ndarray, size: int) -> np.ndarray:
    """VITRA's framing of a frame: uint8 [h, w, c] -> [size, size, c], the whole frame resized (aspect squashed) with
    PIL's BICUBIC, as transformers' SiglipImageProcessor does (`Image.resize((size, size), BICUBIC)`)."""
    img = np.asarray(img)
    if img.dtype != np.uint8 or img.ndim != 3:
        raise ValueError(f"squash: expected uint8 [h, w, c], got {img.dtype} {img.shape}")
    h, w, c = img.shape
    x = np.ascontiguousarray(img.transpose(2, 0, 1), np.float64)          # [c, h, w]
    if w != size:                                                          # horizontal pass first, as PIL
        rows = x.reshape(c * h, w)
        y = np.empty((c * h, size), np.float64)
        for lo, hi, a, b, wb in _blocks(w, size):
            y[:, lo:hi] = rows[:, a:b] @ wb.T
        x = _round8(y).reshape(c, h, size)
    if h != size:
        y = np.empty((c, size, x.shape[2]), np.float64)
        for lo, hi, a, b, wb in _blocks(h, size):
            for ch in range(c):
                y[ch, lo:hi] = wb @ x[ch, a:b]
        x = _round8(y)
    return np.ascontiguousarray(x.transpose(1, 2, 0)).astype(np.uint8)
