"""`wh0 data inspect`: counts, a contact sheet of samples with their action trajectory, per-dim histograms."""
from __future__ import annotations

import json
import os

import cv2
import numpy as np

from wh0_jax.data import records
from wh0_jax.types import HANDS, hand_slice

TILE = 192
BAR = (160, 90, 30)  # BGR colour of histogram bars


def _trajectory_uv(sample: dict, hand: str, size: int) -> np.ndarray | None:
    """Wrist positions of the chunk (state + cumulative dt, camera frame of t) projected to pixels [k, 2]."""
    s = hand_slice(hand)
    if sample["state_mask"][s][0] == 0:
        return None
    p = [sample["state"][s][:3].astype(np.float64)]
    for i in range(sample["actions"].shape[0]):
        if sample["action_mask"][i, s][0] == 0:
            break
        p.append(p[-1] + sample["actions"][i, s][:3])
    p = np.array(p)
    f = np.array([size / 2 / np.tan(sample["fov"][0] / 2), size / 2 / np.tan(sample["fov"][1] / 2)])
    z = np.maximum(p[:, 2:3], 1e-3)
    return p[:, :2] / z * f + size / 2


def contact_sheet(samples: list[dict], cols: int = 4) -> np.ndarray:
    """BGR sheet: each sample's image with its wrist trajectory (green -> red) and instruction."""
    tiles = []
    for s in samples:
        img = cv2.imdecode(np.frombuffer(s["image_jpeg"], np.uint8), cv2.IMREAD_COLOR)
        size = img.shape[0]
        img = cv2.resize(img, (TILE, TILE), interpolation=cv2.INTER_NEAREST)
        for h in HANDS:
            uv = _trajectory_uv(s, h, size)
            if uv is None:
                continue
            uv = uv * TILE / size
            for i in range(len(uv) - 1):
                c = (0, int(255 * (1 - i / max(len(uv) - 1, 1))), int(255 * i / max(len(uv) - 1, 1)))
                cv2.line(img, tuple(np.round(uv[i]).astype(int)), tuple(np.round(uv[i + 1]).astype(int)), c, 2)
            cv2.circle(img, tuple(np.round(uv[0]).astype(int)), 4, (255, 255, 255), -1)
        hd = s["header"]
        cv2.rectangle(img, (0, 0), (TILE, 26), (0, 0, 0), -1)
        cv2.putText(img, hd["instruction"][:34], (3, 10), cv2.FONT_HERSHEY_SIMPLEX, 0.33, (255, 255, 255), 1)
        cv2.putText(img, f"{hd['source']} {hd['episode_id'][-14:]} t={hd['t']}", (3, 22),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.3, (200, 200, 200), 1)
        tiles.append(img)
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + cols], 1) for i in range(0, len(tiles), cols)]
    return np.concatenate(rows, 0)


def histogram_counts(v: np.ndarray, bins: int) -> tuple[np.ndarray, bool]:
    """Counts [bins] of finite values v, and whether v is constant up to float32 rounding: a span of fewer than
    `bins` float32 steps, which has no `bins` distinct float32 bin edges (np.histogram refuses it). Such a
    column's counts all sit in the middle bin."""
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= bins * float(np.spacing(np.float32(max(abs(lo), abs(hi))))):
        cnt = np.zeros(bins, np.int64)
        cnt[bins // 2] = v.size
        return cnt, True
    return np.histogram(v.astype(np.float64), bins=bins, range=(lo, hi))[0], False


def histograms(values: np.ndarray, names: list[str], cols: int = 12, bins: int = 30) -> np.ndarray:
    """BGR grid of per-dimension histograms. values [n, d]."""
    w, h = 110, 70
    d = values.shape[1]
    rows = (d + cols - 1) // cols
    out = np.full((rows * h, cols * w, 3), 255, np.uint8)
    for j in range(d):
        v = values[:, j]
        v = v[np.isfinite(v)]
        if v.size == 0:
            continue
        cnt, constant = histogram_counts(v, bins)
        x0, y0 = (j % cols) * w, (j // cols) * h
        top = cnt.max() or 1
        for b, c in enumerate(cnt):
            bh = int((h - 24) * c / top)
            cv2.rectangle(out, (x0 + 4 + b * 3, y0 + h - 12 - bh), (x0 + 5 + b * 3, y0 + h - 12), BAR, -1)
        cv2.putText(out, names[j], (x0 + 3, y0 + 10), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (0, 0, 0), 1)
        label = f"= {v[0]:.3g}" if constant else f"{v.min():.2g}..{v.max():.2g}"
        cv2.putText(out, label, (x0 + 3, y0 + h - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.27, (80, 80, 80), 1)
    return out


def _dim_names(hand: str) -> list[str]:
    return ([f"{hand[0]}_dt{a}" for a in "xyz"] + [f"{hand[0]}_dr{a}" for a in "xyz"]
            + [f"{hand[0]}_j{j}{a}" for j in range(15) for a in "xyz"])


def inspect_dataset(data_dir: str, split: str = "train", out_dir: str = "inspect", num: int = 16, seed: int = 0,
                    max_hist_samples: int = 20000) -> dict:
    """Writes contact_sheet.png, histograms.png and report.json to out_dir; returns the report."""
    m = records.read_manifest(data_dir)
    if split not in m["splits"]:
        raise KeyError(f"{os.path.join(data_dir, records.MANIFEST)}: no split {split!r}; has {list(m['splits'])}")
    shards = m["splits"][split]
    total = sum(s["count"] for s in shards)
    rng = np.random.default_rng(seed)
    pick = set(rng.choice(total, size=min(num, total), replace=False).tolist()) if total else set()
    hist_every = max(1, total // max_hist_samples)
    samples, rows, valid_steps, offset = [], [], {h: 0 for h in HANDS}, 0
    for sh in shards:
        path = os.path.join(data_dir, sh["path"])
        reader = records.open_reader(path)
        for start in range(0, sh["count"], 512):
            idx = list(range(start, min(start + 512, sh["count"])))
            for i, raw in zip(idx, reader.read(idx)):
                g = offset + i
                if g not in pick and g % hist_every:
                    continue
                s = records.decode_sample(raw, f"{path}: record {i}")
                if g in pick:
                    samples.append(s)
                if g % hist_every == 0:
                    for h in HANDS:
                        sl = hand_slice(h)
                        if s["action_mask"][0, sl][0] > 0:
                            valid_steps[h] += 1
                    rows.append(np.where(s["action_mask"][0, :102] > 0, s["actions"][0, :102], np.nan))
        offset += sh["count"]
    os.makedirs(out_dir, exist_ok=True)
    report = {"data_dir": data_dir, "split": split, "samples": total, "counts": m["counts"].get(split, {}),
              "episodes": {}, "shards": len(shards), "image_size": m["image_size"],
              "sampled_for_histograms": len(rows), "valid_first_steps": valid_steps}
    for s in shards:
        report["episodes"][s["source"]] = report["episodes"].get(s["source"], 0) + s.get("episodes", 0)
    if samples:
        cv2.imwrite(os.path.join(out_dir, "contact_sheet.png"), contact_sheet(samples))
        report["contact_sheet"] = os.path.join(out_dir, "contact_sheet.png")
    if rows:
        vals = np.array(rows)
        keep = [j for j in range(102) if np.isfinite(vals[:, j]).any()]
        names = _dim_names("left") + _dim_names("right")
        cv2.imwrite(os.path.join(out_dir, "histograms.png"), histograms(vals[:, keep], [names[j] for j in keep]))
        report["histograms"] = os.path.join(out_dir, "histograms.png")
        # Constant (up to float32 rounding) action dims: drawn as one bar, listed here since they often mean a
        # sensor or column that never changed.
        report["constant_action_dims"] = [names[j] for j in keep
                                          if histogram_counts(vals[np.isfinite(vals[:, j]), j], 30)[1]]
    with open(os.path.join(out_dir, "report.json"), "w") as f:
        json.dump(report, f, indent=1)
    return report
