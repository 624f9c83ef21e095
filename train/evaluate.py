"""Evaluation of a trained policy on a dataset split: hand-object distance (paper section 5) and action MSE.

Per episode of the split (right hand, the paper's acting hand):
  - the target is estimated from the episode's own trajectory (`wh0_jax.metrics.estimate_target`): hand speed
    from the first action step of each frame (a norm, so any camera motion cancels), grasp state from the joint
    rotations of the state;
  - the evaluation frame is t0 = max(0, key - chunk), so the predicted chunk ends at the key frame;
  - the target is the wrist at the key frame expressed in the camera frame of t0 (the ground-truth chunk of t0,
    integrated from the state of t0);
  - policy: the distance after integrating the predicted (un-normalised) wrist actions of t0 up to the key frame;
    "No model": the distance from the wrist at t0; "Ground-truth actions": the ground-truth chunk (a check, ~0);
    "mean chunk": the policy's training-set mean action (its stats' action_mean) at every step, a constant that
    sees neither image nor instruction: what a policy that ignores its inputs and predicts the mean would reach.
Action MSE (normalised space, the training loss's units) is averaged over every `mse_stride`-th frame of every
episode plus t0, per source.

Data access reads records directly (two passes: the small per-frame arrays of every record, then the full
records of the frames evaluated), so an evaluation set of many episodes never holds all its images.
"""
from __future__ import annotations

import dataclasses
import os
import cv2
import numpy as np

from wh0_jax import metrics, types
from wh0_jax.data import records
from wh0_jax.data.episode import NORM_EPS

HAND = "right"


@dataclasses.dataclass
class Episode:
    episode_id: str
    source: str
    instruction: str
    frames: np.ndarray        # [T] frame index t of each record, sorted
    where: list               # [T] (shard path, record index)
    state: np.ndarray         # [T, 51] right-hand state (physical)
    state_ok: np.ndarray      # [T] bool
    step0: np.ndarray         # [T, 3] first action step's wrist translation
    step0_ok: np.ndarray      # [T] bool


def read_split_episodes(data_dir: str, split: str, hand: str = HAND) -> list[Episode]:
    """Pass 1: per episode of the split, the hand's state and first wrist step of every frame (no images)."""
    m = records.read_manifest(data_dir)
    if split not in m["splits"]:
        raise KeyError(f"{os.path.join(data_dir, records.MANIFEST)}: no split {split!r}; has {sorted(m['splits'])}")
    s = types.hand_slice(hand)
    rows: dict[str, list] = {}
    for shard in m["splits"][split]:
        path = os.path.join(data_dir, shard["path"])
        reader = records.open_reader(path)
        try:
            for i, raw in enumerate(reader.read_all()):
                d = records.decode_sample(raw, f"{path}: record {i}")
                h = d["header"]
                rows.setdefault(h["episode_id"], []).append(
                    (int(h["t"]), (path, i), h["source"], h["instruction"], d["state"][s].astype(np.float64),
                     bool(d["state_mask"][s][0] > 0), d["actions"][0, s][:3].astype(np.float64),
                     bool(d["action_mask"][0, s][0] > 0)))
        finally:
            reader.close()
    out = []
    for eid in sorted(rows):
        r = sorted(rows[eid], key=lambda x: x[0])
        out.append(Episode(eid, r[0][2], r[0][3], np.array([x[0] for x in r]), [x[1] for x in r],
                           np.stack([x[4] for x in r]), np.array([x[5] for x in r]),
                           np.stack([x[6] for x in r]), np.array([x[7] for x in r])))
    return out


def plan_episode(ep: Episode, chunk: int, window: int = 6) -> dict:
    """The key frame and evaluation frame t0 of an episode -> {"key", "t0", "n"} (n = key - t0 steps)."""
    if not np.array_equal(ep.frames, np.arange(len(ep.frames))):
        raise ValueError(f"episode {ep.episode_id}: frames are not contiguous (0..T-1); cannot find key frames")
    speed = np.linalg.norm(ep.step0, axis=-1)
    closure = metrics.grasp_closure(ep.state[:, 6:51])
    _, key = metrics.estimate_target(ep.state[:, :3], speed, closure, valid=ep.step0_ok & ep.state_ok,
                                     window=window)
    t0 = max(0, key.frame - chunk)
    return {"key": key.frame, "t0": t0, "n": key.frame - t0, "kind": key.kind}


def read_record(where) -> dict:
    path, i = where
    reader = records.open_reader(path)
    try:
        return records.decode_sample(reader.read([i])[0], f"{path}: record {i}")
    finally:
        reader.close()


def decode_image(jpeg: bytes, size: int | None, where: str) -> np.ndarray:
    """JPEG -> RGB uint8 [size, size, 3] (resized as the loader does; size None: as stored)."""
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise records.BadRecordError(f"{where}: field 'image' is not a decodable JPEG")
    if size is not None and img.shape[:2] != (size, size):
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def intrinsics_from_fov(fov, size: int) -> np.ndarray:
    """Pinhole intrinsics [3, 3] of the stored square image from its FoV (the data's fov_of, inverted)."""
    fh, fv = float(fov[0]), float(fov[1])
    c = size / 2.0
    return np.array([[c / np.tan(fh / 2), 0, c], [0, c / np.tan(fv / 2), c], [0, 0, 1.0]])


def project(k: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Camera-frame points [..., 3] -> pixels [..., 2]."""
    z = np.maximum(p[..., 2:3], 1e-6)
    return (p[..., :2] / z) * np.array([k[0, 0], k[1, 1]]) + k[:2, 2]


def evaluate(policy, *, data_dir: str, split: str = "eval", batch_size: int = 32, mse_stride: int = 8,
             limit: int | None = None, seed: int = 0, targets: dict | None = None, objects: dict | None = None,
             log=print):
    """Runs a policy over a split -> (report dict, per-episode drawing data [{image, k, gt, pred, target, row}]).

    policy: `policy(batch, seed) -> physical actions [b, chunk, 192]` with `policy.chunk` and `policy.stats`
    (its normalisation stats, read_stats format, for the MSE in normalised units); batch holds the frames as
    stored: image uint8 [b, h, w, 3] RGB, instruction [b] str, fov [b, 2], state / state_mask [b, 212] (physical).
    targets: {episode_id: xyz} known targets (the demo's) to report the estimation error; objects: {episode_id:
    [n, 3]} every object of the scene (camera frame), to report how often the predicted wrist ends nearest the
    target object rather than a distractor.
    """
    chunk = int(policy.chunk)
    eps = read_split_episodes(data_dir, split)
    if limit:
        eps = eps[:limit]
    skipped, plans = {}, {}
    for ep in eps:
        try:
            plans[ep.episode_id] = plan_episode(ep, chunk)
        except ValueError as e:
            skipped[ep.episode_id] = str(e)
    ok_eps = [ep for ep in eps if ep.episode_id in plans]
    if not ok_eps:
        raise ValueError(f"{data_dir}: split {split!r}: no episode with a key interaction frame "
                         f"({len(eps)} episodes read; first reason: {next(iter(skipped.values()), 'none')})")
    # Items: (episode, t, is_distance_frame).
    items = []
    for ep in ok_eps:
        t0 = plans[ep.episode_id]["t0"]
        frames = sorted(set(range(0, len(ep.frames), max(1, mse_stride))) | {t0})
        items += [(ep, int(t), t == t0) for t in frames]
    s = types.hand_slice(HAND)

    preds, gts, gt_masks, states, fovs = [], [], [], [], []
    images = {}
    n_batches = (len(items) + batch_size - 1) // batch_size
    for bi in range(n_batches):
        part = items[bi * batch_size:(bi + 1) * batch_size]
        recs = [read_record(ep.where[t]) for ep, t, _ in part]
        n = len(part)
        imgs = []
        for (ep, t, is_d), r in zip(part, recs):
            where = f"{ep.where[t][0]}: record {ep.where[t][1]}"
            if r["header"]["t"] != t or r["header"]["episode_id"] != ep.episode_id:
                raise ValueError(f"{where} is not frame {t} of {ep.episode_id}")
            imgs.append(decode_image(r["image_jpeg"], None, where))
            if is_d:
                images[ep.episode_id] = imgs[-1]
        pad = list(range(n)) + [n - 1] * (batch_size - n)  # the last batch repeats its last row: one shape
        batch = {"image": np.stack([imgs[j] for j in pad]),
                 "instruction": [part[j][0].instruction for j in pad],
                 "fov": np.stack([recs[j]["fov"] for j in pad]).astype(np.float32),
                 "state": np.stack([recs[j]["state"] for j in pad]).astype(np.float32),
                 "state_mask": np.stack([recs[j]["state_mask"] for j in pad]).astype(np.float32)}
        out = np.asarray(policy(batch, seed * 100003 + bi), np.float64)
        if out.shape != (batch_size, chunk, types.ACTION_DIM):
            raise ValueError(f"policy returned actions of shape {out.shape}, expected ({batch_size}, {chunk}, "
                             f"{types.ACTION_DIM})")
        preds.append(out[:n])
        gts += [r["actions"][:chunk] for r in recs]
        gt_masks += [r["action_mask"][:chunk] for r in recs]
        states.append(batch["state"][:n])
        fovs.append(batch["fov"][:n])
        if log:
            log(f"eval: batch {bi + 1}/{n_batches}")
    pred_raw = np.concatenate(preds)
    gt_raw = np.stack(gts).astype(np.float64)
    gt_mask = np.stack(gt_masks).astype(np.float64)
    state = np.concatenate(states).astype(np.float64)
    fov = np.concatenate(fovs).astype(np.float64)
    std = np.asarray(policy.stats["action_std"], np.float64) + NORM_EPS
    mean = np.asarray(policy.stats["action_mean"], np.float64)
    mean_h = np.broadcast_to(mean[s], (chunk, s.stop - s.start))  # the constant "mean chunk" baseline
    pred_n = (pred_raw - mean) / std         # data.normalize
    gt_n = (gt_raw - mean) / std * gt_mask

    # Action MSE in normalised units over the ground-truth mask, per source and per part of the hand.
    src = np.array([ep.source for ep, _, _ in items])
    mse = {"all": metrics.masked_mse(pred_n, gt_n, gt_mask)}
    for name in sorted(set(src)):
        sel = src == name
        mse[name] = metrics.masked_mse(pred_n[sel], gt_n[sel], gt_mask[sel])
    for part_name, sl in (("wrist", slice(s.start, s.start + 6)), ("joints", slice(s.start + 6, s.stop))):
        mse[f"{HAND}_{part_name}"] = metrics.masked_mse(pred_n[..., sl], gt_n[..., sl], gt_mask[..., sl])

    # Hand-object distance on the t0 items.
    rows, draw = [], []
    for k, (ep, t, is_d) in enumerate(items):
        if not is_d:
            continue
        n = plans[ep.episode_id]["n"]
        hand_state, gt_h, pr_h = state[k, s], gt_raw[k][:, s], pred_raw[k][:, s]
        if n == 0 or not ep.state_ok[t] or gt_mask[k, :n, s.start].min() < 1:
            skipped[ep.episode_id] = f"frame {t}: no valid state or ground-truth chunk up to the key frame"
            continue
        p0, r0 = hand_state[:3], hand_state[3:6]
        gt_pos, _ = metrics.integrate_wrist(p0, r0, gt_h[:, :3], gt_h[:, 3:6], gt_mask[k, :, s.start])
        pr_pos, _ = metrics.integrate_wrist(p0, r0, pr_h[:, :3], pr_h[:, 3:6])
        mc_pos, _ = metrics.integrate_wrist(p0, r0, mean_h[:, :3], mean_h[:, 3:6])
        target = gt_pos[n]
        row = {"episode_id": ep.episode_id, "source": ep.source, "instruction": ep.instruction,
               "key_frame": plans[ep.episode_id]["key"], "t0": t, "steps": n,
               "policy_cm": float(metrics.distance_cm(pr_pos[n], target)),
               "no_model_cm": float(metrics.distance_cm(p0, target)),
               "mean_chunk_cm": float(metrics.distance_cm(mc_pos[n], target)),
               "gt_actions_cm": float(metrics.distance_cm(gt_pos[n], target))}
        row["pred_xyz"], row["target_xyz"] = pr_pos[n].tolist(), target.tolist()
        if targets and ep.episode_id in targets:
            row["target_error_cm"] = float(metrics.distance_cm(target, targets[ep.episode_id]))
        if objects and ep.episode_id in objects:
            obj = np.asarray(objects[ep.episode_id], np.float64)
            nearest = np.argmin(metrics.distance_cm(obj, target))
            row["nearest_object_is_target"] = bool(np.argmin(metrics.distance_cm(obj, pr_pos[n])) == nearest)
            row["mean_chunk_nearest_is_target"] = bool(np.argmin(metrics.distance_cm(obj, mc_pos[n])) == nearest)
        rows.append(row)
        img = images[ep.episode_id]
        draw.append({"image": img, "k": intrinsics_from_fov(fov[k], img.shape[0]),
                     "gt": gt_pos[: n + 1], "pred": pr_pos[: n + 1], "target": target, "row": row})
    if not rows:
        raise ValueError(f"{data_dir}: split {split!r}: no episode could be evaluated; reasons: "
                         f"{sorted(set(skipped.values()))[:3]}")
    report = {"split": split, "episodes": len(rows), "episodes_read": len(eps), "skipped": skipped,
              "evaluated_frames": len(items), "seed": seed,
              "hand_object_distance_cm": _distance_table(rows), "action_mse": mse, "per_episode": rows}
    if any("nearest_object_is_target" in r for r in rows):
        hits = [r["nearest_object_is_target"] for r in rows if "nearest_object_is_target" in r]
        base = [r["mean_chunk_nearest_is_target"] for r in rows if "nearest_object_is_target" in r]
        report["nearest_object_is_target"] = {"rate": float(np.mean(hits)), "n": len(hits),
                                              "mean_chunk_rate": float(np.mean(base))}
    if any("target_error_cm" in r for r in rows):
        report["target_error_cm"] = metrics.summarize([r["target_error_cm"] for r in rows if "target_error_cm" in r])
    return report, draw


def _distance_table(rows: list[dict]) -> dict:
    out = {}
    for key, name in (("policy_cm", "policy"), ("no_model_cm", "no_model"), ("mean_chunk_cm", "mean_chunk"),
                      ("gt_actions_cm", "gt_actions")):
        out[name] = metrics.summarize([r[key] for r in rows])
    per = {}
    for src in sorted({r["source"] for r in rows}):
        sel = [r for r in rows if r["source"] == src]
        per[src] = {name: metrics.summarize([r[key] for r in sel])
                    for key, name in (("policy_cm", "policy"), ("no_model_cm", "no_model"),
                                      ("mean_chunk_cm", "mean_chunk"))}
    out["per_source"] = per
    return out
