"""Ingest of generated WM-H episodes: video + hand reconstruction -> WM-H episode folders, with quality filters.

Input, one folder per generated episode (`<generated>/<episode_id>/`):

    video.mp4    the generated video (any OpenCV-readable file named video.*)
    hands.npz    per-frame hand reconstruction (HaWoR-style, camera frame of each frame), per hand in left/right:
                   {hand}_valid          bool [T]          hand detected in the frame
                   {hand}_transl         float [T, 3]      wrist position, camera frame, metres
                   {hand}_global_orient  float [T, 3]      wrist rotation, axis-angle (or [T, 3, 3] matrices)
                   {hand}_hand_pose      float [T, 45]     15 MANO joint rotations, axis-angle (or [T, 15, 3]
                                                           / [T, 15, 3, 3])
                   {hand}_betas          float [10] or [T, 10]  MANO shape (averaged over valid frames)
                 a hand with no keys is absent; `intrinsics` float [3, 3] may be stored here too
    meta.json    optional: {"instruction", "hand", "intrinsics", "fps"}; the job manifest supplies what it lacks

Quality filters drop an episode (never silently: every decision and its reason is in the report) when the acting
hand is missing too often or too long, moves implausibly fast between frames (a reconstruction jump), sits at an
implausible depth, or has NaN / inf; frame-count mismatches and missing instructions are dropped too. The other
hand is kept where clean, and removed (with a warning) otherwise.

Output, one folder per kept episode (`<out>/<episode_id>/`): `meta.json` + `video.mp4` (or `frames/%06d.jpg`)
+ `annotations.npz` holding the episode arrays of `wh0_jax.data.episode` (`{hand}_rot`, `{hand}_transl`,
`{hand}_pose`, `{hand}_kept`, `{hand}_betas`, `extrinsics`, `intrinsics`).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from wh0_jax.data import episode as episode_lib
from wh0_jax.data import wmh_ea, wmh_manifest
from wh0_jax.data.geometry import rotations_to_matrices
from wh0_jax.types import HANDS, NUM_JOINTS

ANNOTATIONS = "annotations.npz"
META = "meta.json"
VIDEO = "video.mp4"
FRAMES = "frames"


@dataclasses.dataclass(frozen=True)
class QualityConfig:
    """Thresholds of the ingest filters. The paper names the failure modes, not numbers; the defaults are ours."""

    max_missing_fraction: float = 0.2   # acting hand undetected in more than this share of frames: drop
    max_missing_run: int = 8            # ... or for more consecutive frames than this: drop
    max_wrist_speed: float = 2.0        # m/s between consecutive detections; faster is a reconstruction jump
    max_wrist_angular_speed: float = 12.0  # rad/s, the same for the wrist rotation
    depth_range: tuple[float, float] = (0.05, 2.0)  # wrist z in the camera frame, metres
    min_frames: int = 8
    fps: float = 16.0                   # used when neither the video nor meta.json gives one (Wan I2V: 16 fps)


def _rotation_angle(r: np.ndarray) -> np.ndarray:
    """Angle of rotation matrices [..., 3, 3] -> [...] radians."""
    c = (np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.arccos(np.clip(c, -1.0, 1.0))


def read_reconstruction(path: str | Path) -> tuple[dict, np.ndarray | None]:
    """hands.npz -> ({hand: {valid, transl, rot [T,3,3], pose [T,15,3,3], betas [10]}} of present hands, K or None)."""
    path = Path(path)
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    hands = {}
    for h in HANDS:
        keys = [k for k in data if k.startswith(f"{h}_")]
        if not keys:
            continue
        for k in ("valid", "transl", "global_orient", "hand_pose"):
            if f"{h}_{k}" not in data:
                raise KeyError(f"{path}: hand {h!r} has {sorted(keys)} but no {h + '_' + k!r}")
        valid = np.asarray(data[f"{h}_valid"]).astype(bool).reshape(-1)
        t = valid.shape[0]
        transl = np.asarray(data[f"{h}_transl"], np.float64)
        if transl.shape != (t, 3):
            raise ValueError(f"{path}: {h}_transl has shape {transl.shape}, expected ({t}, 3)")
        rot = rotations_to_matrices(data[f"{h}_global_orient"], None, f"{path}: {h}_global_orient")
        pose = rotations_to_matrices(data[f"{h}_hand_pose"], NUM_JOINTS, f"{path}: {h}_hand_pose")
        if rot.shape[0] != t or pose.shape[0] != t:
            raise ValueError(f"{path}: hand {h!r} arrays disagree on the frame count ({t} valid flags)")
        betas = np.asarray(data.get(f"{h}_betas", np.zeros(10)), np.float64)
        if betas.ndim == 2:
            if betas.shape != (t, 10):
                raise ValueError(f"{path}: {h}_betas has shape {betas.shape}, expected (10,) or ({t}, 10)")
            ok = valid & np.all(np.isfinite(betas), axis=1)
            betas = betas[ok].mean(0) if ok.any() else np.zeros(10)
        if betas.shape != (10,):
            raise ValueError(f"{path}: {h}_betas has shape {betas.shape}, expected (10,) or ({t}, 10)")
        hands[h] = {"valid": valid, "transl": transl, "rot": rot, "pose": pose, "betas": betas}
    k = data.get("intrinsics")
    return hands, (None if k is None else np.asarray(k, np.float64))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) runs of True in a bool vector."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist()))


def hand_problems(hand: dict, fps: float, cfg: QualityConfig, acting: bool) -> list[str]:
    """Reasons a hand track is not usable; [] when it passes every filter."""
    valid = hand["valid"]
    n = valid.shape[0]
    probs = []
    finite = (np.all(np.isfinite(hand["transl"]), 1) & np.all(np.isfinite(hand["rot"]), (1, 2))
              & np.all(np.isfinite(hand["pose"]), (1, 2, 3)))
    bad = np.flatnonzero(valid & ~finite)
    if bad.size:
        probs.append(f"NaN or inf in {bad.size} detected frames (first {bad[:5].tolist()})")
    if not np.all(np.isfinite(hand["betas"])):
        probs.append("NaN or inf in MANO betas")
    ok = valid & finite
    if not ok.any():
        return probs + ["never detected"]
    if acting:
        missing = ~ok
        frac = float(missing.mean())
        if frac > cfg.max_missing_fraction:
            probs.append(f"missing in {int(missing.sum())}/{n} frames ({frac:.0%} > {cfg.max_missing_fraction:.0%})")
        runs = [(a, b) for a, b in _runs(missing) if b - a > cfg.max_missing_run]
        if runs:
            a, b = max(runs, key=lambda r: r[1] - r[0])
            probs.append(f"missing for {b - a} consecutive frames ({a}-{b - 1}; limit {cfg.max_missing_run})")
    idx = np.flatnonzero(ok)
    z = hand["transl"][idx, 2]
    lo, hi = cfg.depth_range
    out = idx[(z < lo) | (z > hi)]
    if out.size:
        probs.append(f"wrist depth outside [{lo}, {hi}] m in {out.size} frames (first {out[:5].tolist()}, "
                     f"z={hand['transl'][out[0], 2]:.3f})")
    if idx.size >= 2:
        dt = np.diff(idx) / fps
        speed = np.linalg.norm(np.diff(hand["transl"][idx], axis=0), axis=1) / dt
        r = hand["rot"][idx]
        ang = _rotation_angle(r[1:] @ np.swapaxes(r[:-1], -1, -2)) / dt
        for name, v, lim, unit in (("wrist jump", speed, cfg.max_wrist_speed, "m/s"),
                                   ("wrist rotation jump", ang, cfg.max_wrist_angular_speed, "rad/s")):
            j = np.flatnonzero(v > lim)
            if j.size:
                frames = [f"{idx[i]}->{idx[i + 1]}" for i in j[:3]]
                probs.append(f"{name}: {j.size} steps over {lim} {unit} (max {v.max():.2f} {unit} at frames "
                             f"{idx[int(v.argmax())]}->{idx[int(v.argmax()) + 1]}; first {', '.join(frames)})")
    return probs


def read_video(path: str | Path) -> tuple[list[np.ndarray], float | None]:
    """All frames of a video (BGR [h, w, 3] uint8) and its fps (None when the container has none)."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise FileNotFoundError(f"{path}: cannot open video")
    fps = cap.get(cv2.CAP_PROP_FPS) or None
    frames = []
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(img)
    finally:
        cap.release()
    return frames, (float(fps) if fps and np.isfinite(fps) and fps > 0 else None)


def build_episode(episode_id: str, hands: dict, instruction: str, acting_hand: str, intrinsics: np.ndarray,
                  image_hw: tuple[int, int], num_video_frames: int, fps: float, cfg: QualityConfig = QualityConfig(),
                  source: str = "wmh", meta: dict | None = None) -> tuple[dict | None, dict]:
    """Apply the filters; -> (episode dict of `wh0_jax.data.episode`, or None if dropped; report entry)."""
    reasons, warnings = [], []
    if not instruction or not str(instruction).strip():
        reasons.append("no instruction")
    if acting_hand not in HANDS:
        reasons.append(f"acting hand {acting_hand!r} is not 'left' or 'right'")
    k = None if intrinsics is None else np.asarray(intrinsics, np.float64)
    if k is None or k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        reasons.append(f"no valid intrinsics (got {None if k is None else k.tolist()})")
    lengths = {h: d["valid"].shape[0] for h, d in hands.items()}
    if len(set(lengths.values())) > 1:
        reasons.append(f"hands disagree on the frame count: {lengths}")
    n = next(iter(lengths.values()), 0)
    if hands and n != num_video_frames:
        reasons.append(f"frame count mismatch: video has {num_video_frames}, reconstruction {n}")
    if n < cfg.min_frames:
        reasons.append(f"{n} frames, fewer than {cfg.min_frames}")
    kept_hands = {}
    for h in HANDS:
        if h not in hands:
            if h == acting_hand:
                reasons.append(f"acting hand {h}: not in the reconstruction")
            continue
        probs = hand_problems(hands[h], fps, cfg, acting=(h == acting_hand))
        if h == acting_hand:
            reasons += [f"acting hand {h}: {p}" for p in probs]
        elif probs:
            warnings += [f"other hand {h} removed: {p}" for p in probs]
            continue
        kept_hands[h] = hands[h]
    entry = {"episode_id": episode_id, "kept": not reasons, "reasons": reasons, "warnings": warnings,
             "frames": int(n), "acting_hand": acting_hand}
    if reasons:
        return None, entry
    out_hands = {}
    for h, d in kept_hands.items():
        ok = d["valid"] & np.all(np.isfinite(d["transl"]), 1)
        # undetected frames keep identity / zero placeholders; `kept` masks them out of states and actions
        rot = np.where(ok[:, None, None], np.nan_to_num(d["rot"]), np.eye(3))
        pose = np.where(ok[:, None, None, None], np.nan_to_num(d["pose"]), np.eye(3))
        transl = np.where(ok[:, None], np.nan_to_num(d["transl"]), 0.0)
        out_hands[h] = {"rot": rot, "transl": transl, "pose": pose, "kept": ok, "betas": d["betas"]}
        if h == acting_hand and not ok.all():
            warnings.append(f"acting hand {h}: {int((~ok).sum())} undetected frames masked")
    entry["missing_frames"] = {h: int((~d["kept"]).sum()) for h, d in out_hands.items()}
    ep = episode_lib.new_episode(episode_id, source, instruction, k, image_hw, out_hands,
                                 meta=dict(meta or {}) | {"acting_hand": acting_hand, "fps": fps,
                                                          "quality_warnings": warnings})
    return ep, entry


def write_episode_folder(ep: dict, out_dir: str | Path, frames: list | dict | None = None,
                         video: str | Path | None = None, jpeg_quality: int = 95) -> Path:
    """Write one episode folder (meta.json, annotations.npz, video.mp4 or frames/) via a temp dir renamed in place.

    frames: BGR [h, w, 3] uint8, a list (every frame) or {frame index: image} (a sparse, EA episode).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    final = out_dir / ep["episode_id"]
    tmp = out_dir / f".{ep['episode_id']}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    arrays = {k: np.asarray(ep[k]) for k in ("intrinsics", "extrinsics")}
    for h in HANDS:
        for k in ("rot", "transl", "pose", "kept", "betas"):
            arrays[f"{h}_{k}"] = np.asarray(ep[f"{h}_{k}"])
    np.savez(tmp / ANNOTATIONS, **arrays)
    meta = {"episode_id": ep["episode_id"], "source": ep["source"], "instruction": ep["instruction"],
            "image_hw": list(ep["image_hw"]), "num_frames": episode_lib.num_frames(ep), "meta": ep["meta"]}
    if video is not None:
        shutil.copyfile(video, tmp / VIDEO)
        meta["video"] = VIDEO
    elif frames is not None:
        (tmp / FRAMES).mkdir()
        items = sorted(frames.items()) if isinstance(frames, dict) else list(enumerate(frames))
        if isinstance(frames, dict):
            meta["frame_indices"] = [int(t) for t, _ in items]
        for t, img in items:
            if not cv2.imwrite(str(tmp / FRAMES / f"{t:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]):
                raise OSError(f"{tmp / FRAMES / f'{t:06d}.jpg'}: could not write JPEG")
        meta["frames"] = FRAMES
    else:
        raise ValueError(f"episode {ep['episode_id']}: give the frames or the video file")
    (tmp / META).write_text(json.dumps(meta, indent=1, default=_json_default) + "\n")
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return final


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serializable")


def read_episode_folder(path: str | Path) -> tuple[dict, dict[int, np.ndarray]]:
    """An episode folder -> (episode dict, {frame index: BGR [h, w, 3] uint8}); raises naming the file and field.

    Dense folders have every frame; EA folders only the edited ones (meta.json `frame_indices`).
    """
    path = Path(path)
    try:
        meta = json.loads((path / META).read_text())
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path / META}: missing") from e
    for key in ("episode_id", "source", "instruction", "image_hw"):
        if key not in meta:
            raise KeyError(f"{path / META}: missing field {key!r}")
    with np.load(path / ANNOTATIONS) as z:
        arrays = {k: z[k] for k in z.files}
    ep = {"episode_id": meta["episode_id"], "source": meta["source"], "instruction": meta["instruction"],
          "image_hw": tuple(meta["image_hw"]), "meta": meta.get("meta", {}), **arrays}
    try:
        episode_lib.validate_episode(ep)
    except (KeyError, ValueError) as e:
        raise type(e)(f"{path / ANNOTATIONS}: {e}") from e
    if "video" in meta:
        frames, _ = read_video(path / meta["video"])
        return ep, dict(enumerate(frames))
    out = {}
    for f in sorted((path / meta.get("frames", FRAMES)).glob("*.jpg")):
        img = cv2.imread(str(f))
        if img is None:
            raise ValueError(f"{f}: cannot decode JPEG")
        out[int(f.stem)] = img
    want = meta.get("frame_indices")
    if want is not None and sorted(out) != sorted(want):
        raise ValueError(f"{path / META}: frame_indices {want[:8]}... do not match the JPEGs {sorted(out)[:8]}...")
    return ep, out


def ingest_ea(wmh_folder: str | Path, edited_dir: str | Path, out_dir: str | Path,
              ea_cfg: wmh_ea.EAConfig = wmh_ea.EAConfig(), suffix: str = "_ea") -> tuple[Path | None, dict]:
    """A WM-H-EA episode: the robot-hand frames of `edited_dir` (`frame_{t:06d}.jpg`) with the WM-H annotations.

    Frames must be exactly the EA selection (fixed interval and offset) of the episode; -> (folder or None, entry).
    """
    ep, _ = read_episode_folder(wmh_folder)
    eid = ep["episode_id"] + suffix
    want = wmh_ea.ea_frames(episode_lib.num_frames(ep), ea_cfg).tolist()
    edited_dir = Path(edited_dir)
    files = {int(p.stem.split("_")[-1]): p for p in edited_dir.glob("frame_*.jpg")}
    reasons = []
    if sorted(files) != want:
        missing, extra = sorted(set(want) - set(files)), sorted(set(files) - set(want))
        reasons.append(f"{edited_dir}: edited frames do not match the EA selection (interval {ea_cfg.interval}, "
                       f"offset {ea_cfg.offset}): missing {missing[:8]}, unexpected {extra[:8]}")
    frames = {}
    for t, p in sorted(files.items()):
        img = cv2.imread(str(p))
        if img is None:
            reasons.append(f"{p}: cannot decode JPEG")
        elif img.shape[:2] != tuple(ep["image_hw"]):
            reasons.append(f"{p}: edited frame is {img.shape[1]}x{img.shape[0]}, the episode "
                           f"{ep['image_hw'][1]}x{ep['image_hw'][0]}")
        else:
            frames[t] = img
    entry = {"episode_id": eid, "kept": not reasons, "reasons": reasons, "warnings": [], "frames": len(frames)}
    if reasons:
        return None, entry
    ea_ep = dict(ep, episode_id=eid, source="wmh_ea",
                 meta=dict(ep["meta"], wmh_episode=ep["episode_id"],
                           ea={"interval": ea_cfg.interval, "offset": ea_cfg.offset}))
    return write_episode_folder(ea_ep, out_dir, frames=frames), entry


def _video_file(ep_dir: Path) -> Path | None:
    vids = sorted(p for p in ep_dir.iterdir() if p.stem == "video" and p.is_file())
    return vids[0] if vids else None


def ingest_generated(generated: str | Path, out_dir: str | Path, manifest: str | Path | None = None,
                     cfg: QualityConfig = QualityConfig(), source: str = "wmh", frames_as: str = "video") -> dict:
    """Ingest every `<generated>/<episode_id>/` folder; -> report {episodes: [...], kept, dropped, config}."""
    generated, out_dir = Path(generated), Path(out_dir)
    jobs = wmh_manifest.entries_by_id(wmh_manifest.read_manifest(manifest)) if manifest else {}
    report = []
    for ep_dir in sorted(p for p in generated.iterdir() if p.is_dir() and not p.name.startswith(".")):
        eid = ep_dir.name
        meta = json.loads((ep_dir / META).read_text()) if (ep_dir / META).exists() else {}
        job = jobs.get(eid, {})
        video = _video_file(ep_dir)
        missing = [what for what, ok in (("video.*", video is not None),
                                         ("hands.npz", (ep_dir / "hands.npz").exists())) if not ok]
        if missing:
            report.append({"episode_id": eid, "kept": False, "reasons": [f"missing {', '.join(missing)}"],
                           "warnings": [], "frames": 0})
            continue
        frames, video_fps = read_video(video)
        hands, k_npz = read_reconstruction(ep_dir / "hands.npz")
        fps = float(meta.get("fps") or video_fps or cfg.fps)
        intrinsics = meta.get("intrinsics", k_npz)
        audit = {k: job[k] for k in ("seed", "scene_image", "edits", "vlm_prompt", "dynamics", "i2v_prompt", "ea",
                                     "models") if k in job}
        ep, entry = build_episode(
            eid, hands, meta.get("instruction", job.get("instruction", "")), meta.get("hand", job.get("hand", "right")),
            None if intrinsics is None else np.asarray(intrinsics, np.float64),
            frames[0].shape[:2] if frames else (0, 0), len(frames), fps, cfg, source, meta={"job": audit})
        if ep is not None:
            write_episode_folder(ep, out_dir, video=video if frames_as == "video" and video.suffix == ".mp4" else None,
                                 frames=frames)
        elif (out_dir / eid).exists():
            shutil.rmtree(out_dir / eid)  # an earlier run's folder of a now dropped episode contradicts the report
        report.append(entry)
    kept = sum(r["kept"] for r in report)
    return {"episodes": report, "kept": kept, "dropped": len(report) - kept,
            "config": dataclasses.asdict(cfg), "source": source}
