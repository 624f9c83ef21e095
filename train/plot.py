"""`wh0 plot RUN_DIR`: a run's loss curves (total and per source) drawn to RUN_DIR/loss.png with OpenCV."""
from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np

_COLORS = [(40, 40, 200), (40, 160, 40), (200, 90, 20), (150, 40, 150), (20, 150, 200), (0, 0, 0),
           (120, 120, 0), (0, 120, 255), (200, 0, 120), (100, 100, 100)]


def read_metrics(run_dir: str) -> list[dict]:
    path = os.path.join(run_dir, "metrics.jsonl")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no metrics (has the run logged a step yet?)")
    rows = []
    with open(path) as f:
        for i, line in enumerate(f):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{path}: line {i + 1} is not JSON: {e}") from e
    last = {}
    for r in rows:  # a resumed run may log a step twice: keep the latest
        last[r["step"]] = r
    return [last[s] for s in sorted(last)]


def plot_run(run_dir: str, out: str | None = None, keys=None) -> str:
    import cv2

    rows = read_metrics(run_dir)
    keys = keys or ["loss"] + sorted(k for k in rows[0] if k.startswith("loss/"))
    w, h, pad = 900, 500, 60
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([r["step"] for r in rows], float)
    series = {k: np.array([r.get(k) if r.get(k) is not None else np.nan for r in rows], float) for k in keys}
    # Inactive components (a hand no data has) log exactly zero: nothing to draw on a log axis.
    series = {k: v for k, v in series.items() if (np.isfinite(v) & (v > 0)).any()}
    vals = np.concatenate([v[np.isfinite(v) & (v > 0)] for v in series.values()])
    lo, hi = math.log10(vals.min()), math.log10(vals.max())
    hi = hi if hi > lo else lo + 1
    x0, x1 = steps.min(), max(steps.max(), steps.min() + 1)
    px = lambda s: int(pad + (s - x0) / (x1 - x0) * (w - 2 * pad))
    py = lambda v: int(h - pad - (math.log10(v) - lo) / (hi - lo) * (h - 2 * pad))
    cv2.rectangle(img, (pad, pad), (w - pad, h - pad), (0, 0, 0), 1)
    for i, (k, v) in enumerate(series.items()):
        pts = [(px(s), py(y)) for s, y in zip(steps, v) if np.isfinite(y) and y > 0]
        if len(pts) > 1:
            cv2.polylines(img, [np.array(pts, np.int32)], False, _COLORS[i % len(_COLORS)], 2, cv2.LINE_AA)
        cv2.putText(img, k, (w - pad - 150, pad + 20 + 20 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    _COLORS[i % len(_COLORS)], 1, cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        v = 10 ** (lo + frac * (hi - lo))
        cv2.putText(img, f"{v:.3g}", (5, py(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        s = x0 + frac * (x1 - x0)
        cv2.putText(img, f"{int(s)}", (px(s) - 10, h - pad + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    cv2.putText(img, f"{os.path.basename(os.path.abspath(run_dir))}: loss (log scale) vs step", (pad, pad - 15),
                cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    out = out or os.path.join(run_dir, "loss.png")
    tmp = out + ".tmp.png"
    cv2.imwrite(tmp, img)
    os.replace(tmp, out)
    return out


def main(argv):
    p = argparse.ArgumentParser(prog="wh0 plot", description=__doc__)
    p.add_argument("run_dir")
    p.add_argument("--out")
    a = p.parse_args(argv)
    print(plot_run(a.run_dir, a.out))
    return 0
