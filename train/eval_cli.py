"""`wh0 eval --run RUN_DIR | --artifact FILE --data EVAL_DIR [--split eval] [--out DIR]`: grounding metrics.

Hand-object distance (paper section 5; the policy vs "No model", the initial pose) and per-source action MSE of a
trained run (its params export) or an exported artifact, on a dataset split (train/evaluate.py says exactly what is
measured). Writes DIR/eval_report.json and DIR/eval.png (predicted vs ground-truth wrist trajectories drawn on
sample frames, and the distance histogram); DIR defaults to RUN_DIR/eval (or next to the artifact).
Sampling is batched and jitted on the default backend, the batch split over all local devices.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time

import cv2
import numpy as np

from wh0_jax.train import evaluate as ev


# --------------------------------------------------------------------------------------------------------------
# Policies
# --------------------------------------------------------------------------------------------------------------

class RunPolicy:
    """A run's params export as an evaluation policy: `policy(batch, seed)` -> physical actions [b, 16, 192].

    Preprocessing is the training loader's: image resized to the training size (area filter), prompt tokenised
    with the dataset's tokenizer (empty when the run trained with `data.blank_instruction`), state normalised
    with the run's stats; the sampled chunk is un-normalised. Params are sharded over all local devices
    (FSDP rules), the batch over the same devices.
    """

    def __init__(self, run_dir: str, data_dir: str, cfg_scale: float | None = None, step: int | None = None):
        import jax

        from wh0_jax import policy, sharding
        from wh0_jax.data import read_stats, tokenizer_dir_for
        from wh0_jax.tokenizer import load_tokenizer
        from wh0_jax.train.checkpoint import RunError, load_params

        cfg, params, _, step = load_params(run_dir, step)
        stats_path = os.path.join(run_dir, "stats.json")
        if not os.path.exists(stats_path):
            raise RunError(f"{stats_path}: missing; the run's normalisation stats are needed to un-normalise actions")
        self.cfg, self.stats, self.chunk = cfg, read_stats(stats_path), cfg.policy.chunk
        self.blank = bool(cfg.data.blank_instruction)
        data_cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=data_dir))
        self._tok = load_tokenizer(tokenizer_dir_for(data_cfg))
        self._tokens: dict[str, tuple] = {}
        self.mesh = sharding.make_mesh(1, -1)
        self.devices = self.mesh.size
        self._params = jax.device_put(params, sharding.tree_shardings(self.mesh, params))
        scale = cfg.policy.diffusion.cfg_scale if cfg_scale is None else cfg_scale
        self._sample = jax.jit(lambda p, obs, rng: policy.sample(p, cfg.policy, obs, rng, scale))
        self.info = {"run": os.path.abspath(run_dir), "step": int(step), "config": cfg.name,
                     "blank_instruction": self.blank, "cfg_scale": scale, "devices": self.devices,
                     "backend": jax.default_backend()}

    def _tokenize(self, text: str):
        from wh0_jax.tokenizer import tokenize

        if text not in self._tokens:
            ids, mask = tokenize(self._tok, [text], self.cfg.data.prompt_len)
            self._tokens[text] = (ids[0], mask[0])
        return self._tokens[text]

    def __call__(self, batch: dict, seed: int) -> np.ndarray:
        import jax

        from wh0_jax import sharding, types
        from wh0_jax.data import normalize

        size, chunk = self.cfg.policy.backbone.image_size, self.chunk
        b = len(batch["instruction"])
        images = np.stack([img if img.shape[:2] == (size, size) else
                           cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA) for img in batch["image"]])
        toks = [self._tokenize("" if self.blank else t) for t in batch["instruction"]]
        z = np.zeros((b, chunk, types.ACTION_DIM), np.float32)
        state = normalize({"state": batch["state"], "state_mask": batch["state_mask"], "actions": z,
                           "action_mask": z}, self.stats)["state"]
        right = types.hand_action_mask((ev.HAND,), chunk)[:, : self.cfg.policy.action_dim]
        obs = {"image": images, "tokens": np.stack([t[0] for t in toks]), "token_mask": np.stack([t[1] for t in toks]),
               "fov": np.asarray(batch["fov"], np.float32), "state": state,
               "state_mask": np.asarray(batch["state_mask"], np.float32),
               "action_mask": np.broadcast_to(right, (b,) + right.shape).astype(np.float32)}
        out = self._sample(self._params, sharding.global_batch(self.mesh, obs), jax.random.PRNGKey(seed))
        norm = np.asarray(jax.device_get(out), np.float64)
        return norm * (np.asarray(self.stats["action_std"]) + ev.NORM_EPS) + np.asarray(self.stats["action_mean"])


class ArtifactPolicy:
    """An exported `.wh0` artifact (wh0_jax.infer.load) as an evaluation policy, through its own preprocessing."""

    def __init__(self, path: str, seed: int = 0):
        try:
            from wh0_jax.infer import artifact
            from wh0_jax.infer.runtime import load
        except ImportError as e:
            raise RuntimeError(f"--artifact {path}: this version has no artifact runtime (wh0_jax.infer)") from e
        from wh0_jax.data import read_stats

        self._p = load(path, seed=seed)
        self.chunk = self._p.chunk
        reader = artifact.Reader(path)
        try:
            raw = reader.read(artifact.STATS)
            cfg = json.loads(reader.read(artifact.CONFIG))
        finally:
            reader.close()
        with tempfile.TemporaryDirectory() as d:  # read_stats reads files
            with open(os.path.join(d, "stats.json"), "wb") as f:
                f.write(raw)
            self.stats = read_stats(os.path.join(d, "stats.json"))
        self.blank = bool(cfg.get("data", {}).get("blank_instruction", False))
        self.devices = 1
        self.info = {"artifact": os.path.abspath(path), "config": cfg.get("name"), "blank_instruction": self.blank,
                     "cfg_scale": self._p.manifest.get("cfg_scale")}

    def __call__(self, batch: dict, seed: int) -> np.ndarray:
        from wh0_jax import types

        text = ["" if self.blank else t for t in batch["instruction"]]
        # The frames are stored square, so the artifact's crop is the whole frame and the FoV is the stored one.
        import jax

        key = np.asarray(jax.random.key_data(jax.random.PRNGKey(seed)), np.uint32)  # the run's key: same noise
        phys = self._p.batch(list(batch["image"]), text, np.asarray(batch["fov"], np.float64), batch["state"],
                             hand=ev.HAND, rng=key)
        out = np.zeros(phys.shape[:2] + (types.ACTION_DIM,))
        out[..., : phys.shape[-1]] = phys
        return out


# --------------------------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------------------------

_GT, _PRED, _TARGET, _START = (60, 200, 60), (40, 40, 230), (0, 220, 255), (255, 255, 255)  # BGR


def _tile(d: dict, side: int) -> np.ndarray:
    img = cv2.cvtColor(d["image"], cv2.COLOR_RGB2BGR)
    scale = side / img.shape[0]
    img = cv2.resize(img, (side, side), interpolation=cv2.INTER_CUBIC)
    pix = lambda p: tuple(int(round(v * 16)) for v in ev.project(d["k"], p) * scale)  # 4-bit subpixel
    aa, sh = cv2.LINE_AA, 4
    for traj, col in ((d["gt"], _GT), (d["pred"], _PRED)):
        pts = np.array([pix(p) for p in traj if p[2] > 1e-3], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, col, 2, aa, sh)
        for q in pts[1:]:
            cv2.circle(img, tuple(q), 2 * 16, col, -1, aa, sh)
    cv2.circle(img, pix(d["gt"][0]), 4 * 16, _START, 2, aa, sh)
    t = pix(d["target"])
    cv2.drawMarker(img, (t[0] // 16, t[1] // 16), _TARGET, cv2.MARKER_CROSS, 14, 2, aa)
    r = d["row"]
    band = img.copy()
    cv2.rectangle(band, (0, 0), (side, 34), (0, 0, 0), -1)
    img = cv2.addWeighted(band, 0.55, img, 0.45, 0)
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, r["instruction"][:34], (4, 13), font, 0.4, (255, 255, 255), 1, aa)
    cv2.putText(img, f"{r['source']} policy {r['policy_cm']:.1f} cm | none {r['no_model_cm']:.1f}", (4, 28),
                font, 0.38, (255, 255, 255), 1, aa)
    return img


def _histogram(rows: list[dict], width: int, height: int) -> np.ndarray:
    img = np.full((height, width, 3), 255, np.uint8)
    series = [("policy", [r["policy_cm"] for r in rows], _PRED), ("No model", [r["no_model_cm"] for r in rows],
                                                                    (130, 130, 130))]
    top = max(max(v) for _, v, _ in series)
    bw = 2.0 if top <= 40 else float(np.ceil(top / 20))
    edges = np.arange(0, top + bw, bw)
    counts = [np.histogram(v, edges)[0] for _, v, _ in series]
    cmax = max(1, max(c.max() for c in counts))
    pad_l, pad_r, pad_t, pad_b = 50, 20, 40, 40
    w, h = width - pad_l - pad_r, height - pad_t - pad_b
    nb = len(edges) - 1
    font, aa = cv2.FONT_HERSHEY_SIMPLEX, cv2.LINE_AA
    cv2.rectangle(img, (pad_l, pad_t), (pad_l + w, pad_t + h), (0, 0, 0), 1)
    for i in range(nb):
        for j, ((_, _, col), c) in enumerate(zip(series, counts)):
            x0 = pad_l + int((i + j / 2) * w / nb) + 1
            x1 = pad_l + int((i + (j + 1) / 2) * w / nb) - 1
            y0 = pad_t + h - int(c[i] / cmax * (h - 5))
            if c[i]:
                cv2.rectangle(img, (x0, y0), (x1, pad_t + h), col, -1)
    for i in range(0, nb + 1, max(1, nb // 10)):
        x = pad_l + int(i * w / nb)
        cv2.putText(img, f"{edges[i]:.0f}", (x - 8, pad_t + h + 16), font, 0.4, (0, 0, 0), 1, aa)
    cv2.putText(img, f"{cmax}", (pad_l - 30, pad_t + 10), font, 0.4, (0, 0, 0), 1, aa)
    cv2.putText(img, "0", (pad_l - 15, pad_t + h), font, 0.4, (0, 0, 0), 1, aa)
    cv2.putText(img, "hand-object distance (cm)", (pad_l + w // 2 - 90, height - 6), font, 0.45, (0, 0, 0), 1, aa)
    x = pad_l
    for (name, v, col) in series:
        label = f"{name}: {np.mean(v):.1f} +- {np.std(v):.1f} cm"
        cv2.rectangle(img, (x, 14), (x + 12, 26), col, -1)
        cv2.putText(img, label, (x + 16, 25), font, 0.45, (0, 0, 0), 1, aa)
        x += 22 + int(cv2.getTextSize(label, font, 0.45, 1)[0][0])
    return img


def draw_report(draw: list[dict], path: str, num: int = 8, cols: int = 4, side: int = 240) -> str:
    """Sample frames (ground truth green, policy red, target yellow, start white) over the distance histogram."""
    if not draw:
        raise ValueError("nothing to draw: no evaluated episode")
    by_src: dict[str, list] = {}
    for d in draw:
        by_src.setdefault(d["row"]["source"], []).append(d)
    picks, lists = [], list(by_src.values())
    while len(picks) < min(num, len(draw)):  # round-robin over sources, evenly spaced within each
        for lst in lists:
            k = sum(1 for p in picks if p["row"]["source"] == lst[0]["row"]["source"])
            if k < len(lst) and len(picks) < num:
                picks.append(lst[(k * 7) % len(lst)] if len(lst) > 7 else lst[k])
    rows = (len(picks) + cols - 1) // cols
    grid = np.full((rows * side, cols * side, 3), 255, np.uint8)
    for i, d in enumerate(picks):
        r, c = divmod(i, cols)
        grid[r * side:(r + 1) * side, c * side:(c + 1) * side] = _tile(d, side)
    hist = _histogram([d["row"] for d in draw], cols * side, 260)
    out = np.concatenate([grid, hist], 0)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp.png"
    if not cv2.imwrite(tmp, out):
        raise OSError(f"{path}: cannot write the PNG")
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------------------------------

def parse(argv):
    p = argparse.ArgumentParser(prog="wh0 eval", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", help="run directory (its latest params export)")
    src.add_argument("--artifact", help="an exported policy artifact")
    p.add_argument("--data", required=True, help="dataset directory holding the split")
    p.add_argument("--split", default="eval")
    p.add_argument("--out", help="output directory (default RUN_DIR/eval)")
    p.add_argument("--step", type=int, help="params export step (default: latest)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--cfg-scale", type=float, help="classifier-free guidance (default: the config's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mse-stride", type=int, default=8, help="action MSE on every N-th frame of each episode")
    p.add_argument("--limit", type=int, help="evaluate only the first N episodes")
    p.add_argument("--quiet", action="store_true")
    return p.parse_args(argv)


def run_eval(a) -> dict:
    """The whole command for parsed args; returns the report (also written to OUT/eval_report.json)."""
    from wh0_jax.data import read_episodes_meta

    if a.run:
        pol = RunPolicy(a.run, a.data, a.cfg_scale, a.step)
        out = a.out or os.path.join(a.run, "eval")
    else:
        if a.cfg_scale is not None or a.step is not None:
            raise SystemExit("wh0 eval: --cfg-scale and --step apply to --run only (an artifact is fixed)")
        pol = ArtifactPolicy(a.artifact, a.seed)
        out = a.out or os.path.splitext(os.path.abspath(a.artifact))[0] + "_eval"
    batch = -(-a.batch_size // pol.devices) * pol.devices  # a multiple of the device count
    try:
        meta = read_episodes_meta(a.data, a.split)
    except (FileNotFoundError, KeyError):
        meta = []  # not the demo dataset: no known targets to compare the estimates with
    targets = {e["episode_id"]: np.asarray(e["target_xyz"], np.float64) for e in meta if "target_xyz" in e}
    objects = {e["episode_id"]: np.asarray([o["xyz"] for o in e["objects"]], np.float64)
               for e in meta if e.get("objects")}
    t0 = time.perf_counter()
    report, draw = ev.evaluate(pol, data_dir=a.data, split=a.split, batch_size=batch, mse_stride=a.mse_stride,
                               limit=a.limit, seed=a.seed, targets=targets, objects=objects,
                               log=None if a.quiet else print)
    report = {"policy": pol.info, "data": os.path.abspath(a.data), "seconds": round(time.perf_counter() - t0, 2),
              **report}
    os.makedirs(out, exist_ok=True)
    report["png"] = draw_report(draw, os.path.join(out, "eval.png"))
    path = os.path.join(out, "eval_report.json")
    with open(path + ".tmp", "w") as f:
        json.dump(report, f, indent=1)
    os.replace(path + ".tmp", path)
    report["json"] = path
    return report


def main(argv=None):
    a = parse(sys.argv[1:] if argv is None else argv)
    r = run_eval(a)
    d = r["hand_object_distance_cm"]
    fmt = lambda s: f"{s['mean']:.2f} +- {s['std']:.2f}"
    print(f"\nhand-object distance (cm), {r['episodes']} episodes of {r['split']!r}:")
    print(f"  policy               {fmt(d['policy'])}")
    print(f"  No model (initial)   {fmt(d['no_model'])}")
    print(f"  mean action chunk    {fmt(d['mean_chunk'])}   (a constant: the training-set mean action)")
    print(f"  ground-truth actions {fmt(d['gt_actions'])}")
    for src, v in d["per_source"].items():
        print(f"  {src:<8} policy {fmt(v['policy'])}   No model {fmt(v['no_model'])}")
    if "nearest_object_is_target" in r:
        g = r["nearest_object_is_target"]
        print(f"predicted wrist ends nearest the target object (not a distractor): {g['rate']:.0%} of {g['n']} "
              f"(mean action chunk: {g['mean_chunk_rate']:.0%})")
    if "target_error_cm" in r:
        print(f"target estimate vs known target: {fmt(r['target_error_cm'])} cm")
    print("action MSE (normalised): " + ", ".join(f"{k} {v:.4f}" for k, v in r["action_mse"].items()))
    print(f"report: {r['json']}\nfigure: {r['png']}")
    return 0
