"""Normalisation statistics: per-dimension Gaussian mean / std of state and actions.

In memory: {"state_mean": [212], "state_std": [212], "action_mean": [192], "action_std": [192]} float64, with
mean 0 / std 1 on unused (padding, betas) dims. On disk: VITRA's statistics JSON, per hand
{"state_left": {"mean": [61], "std": [61]}, "action_left": {"mean": [51], "std": [51]}, "state_right": ...},
the 61 state values being the hand's 51 plus 10 MANO betas (unused here). So VITRA's published stats file loads
as is, and ours can be read by VITRA's code.
"""
from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from wh0_jax.types import ACTION_DIM, HAND_DIM, HANDS, STATE_DIM, hand_slice

VITRA_MISSING_HAND = 1e-4  # VITRA's read_dataset_statistics fills an absent left hand with this mean and std
MIN_STD = 1e-4              # computed stds are floored here, so a constant dim cannot blow up normalisation


def identity_stats() -> dict:
    return {"state_mean": np.zeros(STATE_DIM), "state_std": np.ones(STATE_DIM),
            "action_mean": np.zeros(ACTION_DIM), "action_std": np.ones(ACTION_DIM)}


def read_stats(path: str) -> dict:
    """Reads a statistics JSON (ours or VITRA's) -> {"state_mean" [212], "state_std", "action_mean" [192], ...}."""
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read statistics: {e}") from e
    out = identity_stats()
    if "state_right" not in d or "action_right" not in d:
        raise KeyError(f"{path}: statistics need 'state_right' and 'action_right' (VITRA format)")
    for h in HANDS:
        s = hand_slice(h)
        for kind in ("state", "action"):
            key = f"{kind}_{h}"
            if key in d:
                try:
                    mean = np.asarray(d[key]["mean"], np.float64)
                    std = np.asarray(d[key]["std"], np.float64)
                except (KeyError, TypeError) as e:
                    raise KeyError(f"{path}: field {key!r} needs 'mean' and 'std' lists") from e
                if mean.shape[0] < HAND_DIM or std.shape != mean.shape:
                    raise ValueError(f"{path}: field {key!r} has {mean.shape[0]} values, expected >= {HAND_DIM}")
                if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std))):
                    raise ValueError(f"{path}: field {key!r} has NaN or inf")
            else:
                mean = np.full(HAND_DIM, VITRA_MISSING_HAND)
                std = np.full(HAND_DIM, VITRA_MISSING_HAND)
            out[f"{kind}_mean"][s] = mean[:HAND_DIM]
            out[f"{kind}_std"][s] = std[:HAND_DIM]
    return out


def stats_to_json(stats: dict, extra: dict | None = None) -> dict:
    d = dict(extra or {})
    for h in HANDS:
        s = hand_slice(h)
        d[f"state_{h}"] = {"mean": list(stats["state_mean"][s]) + [0.0] * 10,
                           "std": list(stats["state_std"][s]) + [1.0] * 10}
        d[f"action_{h}"] = {"mean": list(stats["action_mean"][s]), "std": list(stats["action_std"][s])}
    return json.loads(json.dumps(d, default=float))


def write_stats(path: str, stats: dict, extra: dict | None = None) -> str:
    """Writes stats as VITRA-format JSON atomically (temp file + rename); returns path."""
    d = stats_to_json(stats, extra)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(d, f, indent=1)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


class StatsAccumulator:
    """Streaming per-dim mean / std over valid single steps, VITRA's way (action window 0: chunk row 0 only)."""

    def __init__(self):
        self.n_state = {h: 0 for h in HANDS}
        self.n_action = {h: 0 for h in HANDS}
        self.sums = {k: np.zeros(d) for k, d in (("s1", STATE_DIM), ("s2", STATE_DIM),
                                                  ("a1", ACTION_DIM), ("a2", ACTION_DIM))}

    def add(self, sample: dict) -> None:
        """sample: unnormalised make_sample output (state [212], actions [chunk, 192] and masks)."""
        st, sm = np.asarray(sample["state"], np.float64), sample["state_mask"]
        ac, am = np.asarray(sample["actions"][0], np.float64), sample["action_mask"][0]
        for h in HANDS:
            s = hand_slice(h)
            if sm[s][0] > 0:
                self.n_state[h] += 1
                self.sums["s1"][s] += st[s]
                self.sums["s2"][s] += st[s] ** 2
            if am[s][0] > 0:
                self.n_action[h] += 1
                self.sums["a1"][s] += ac[s]
                self.sums["a2"][s] += ac[s] ** 2

    def result(self) -> dict:
        out = identity_stats()
        for h in HANDS:
            s = hand_slice(h)
            for kind, n, k1, k2 in (("state", self.n_state[h], "s1", "s2"), ("action", self.n_action[h], "a1", "a2")):
                if n == 0:
                    continue  # hand never seen: identity (mean 0, std 1)
                mean = self.sums[k1][s] / n
                var = np.maximum(self.sums[k2][s] / n - mean ** 2, 0.0)
                out[f"{kind}_mean"][s] = mean
                out[f"{kind}_std"][s] = np.maximum(np.sqrt(var), MIN_STD)
        return out

    def counts(self) -> dict:
        return {"state": dict(self.n_state), "action": dict(self.n_action)}
