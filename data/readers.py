"""Episode readers for the converters: plain episode folders (WM-H and teleop) and LeRobot datasets.

Each reader yields (episode dict of wh0_jax.data.episode, frames), frames being an iterator of
(frame index, BGR uint8 [h, w, 3]). The folder format is documented in data/README.md.
"""
from __future__ import annotations

import glob
import json
import os

import cv2
import numpy as np

from wh0_jax.data.episode import new_episode
from wh0_jax.data.geometry import rotations_to_matrices
from wh0_jax.types import HANDS, NUM_JOINTS

META = "meta.json"
ANNOTATIONS = "annotations.npz"


def intrinsics_from(meta: dict, arrays: dict, image_hw, where: str) -> np.ndarray:
    """Intrinsics [3,3] from meta/arrays 'intrinsics', else from meta 'fov' [h, v] radians (centred)."""
    if "intrinsics" in arrays:
        return np.asarray(arrays["intrinsics"], np.float64)
    if "intrinsics" in meta:
        return np.asarray(meta["intrinsics"], np.float64)
    if "fov" in meta:
        h, w = image_hw
        fh, fv = meta["fov"]
        return np.array([[w / 2 / np.tan(fh / 2), 0, w / 2], [0, h / 2 / np.tan(fv / 2), h / 2], [0, 0, 1.0]])
    raise KeyError(f"{where}: missing field 'intrinsics' (or 'fov')")


def inspire_to_mano_pose(q, hand: str, where: str) -> np.ndarray:
    """Inspire joint angles [T, 6] (or [T, 12]) -> MANO finger rotations [T, 15, 3] axis-angle (the solver's).

    Frames are solved independently (the solver is batched); the wrist orientation it also returns is not used:
    the wrist comes from `{hand}_rot` and meta `wrist_correction`.
    """
    q = np.asarray(q, np.float64)
    if q.ndim != 2 or q.shape[1] not in (6, 12):
        raise ValueError(f"{where}: expected [T, 6] or [T, 12] Inspire joint angles, got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{where}: NaN or inf in joint angles (frame {int(np.argwhere(~np.isfinite(q))[0, 0])})")
    from wh0_jax.retarget import inspire_to_mano

    pose = np.asarray(inspire_to_mano(q.astype(np.float32), hand=hand), np.float64)
    return pose[:, 3:].reshape(-1, NUM_JOINTS, 3)


def hands_from_arrays(arrays: dict, meta: dict, where: str) -> tuple[dict, int]:
    """Per-hand dicts from `{hand}_transl`, `{hand}_rot` (or `_global_orient`), `{hand}_pose` (or `_hand_pose`,
    or teleop's Inspire joint angles `{hand}_inspire_q` [T, 6], retargeted to MANO), optional `{hand}_kept` /
    `_valid`, `{hand}_betas`; a hand with no keys is absent. Wrist rotations are
    right-multiplied by meta `wrist_correction[hand]` (3x3, robot wrist -> MANO convention) when given."""
    hands, n = {}, None
    corr = meta.get("wrist_correction", {})
    for h in HANDS:
        if f"{h}_transl" not in arrays:
            continue
        transl = np.asarray(arrays[f"{h}_transl"], np.float64)
        t = transl.shape[0]
        if f"{h}_pose" not in arrays and f"{h}_hand_pose" not in arrays and f"{h}_inspire_q" in arrays:
            # Teleop: Inspire joint angles, retargeted to MANO finger rotations here.
            arrays = {**arrays, f"{h}_pose": inspire_to_mano_pose(arrays[f"{h}_inspire_q"], h, f"{where}: {h}_inspire_q")}
        keys = []
        for ours, alias in ((f"{h}_rot", f"{h}_global_orient"), (f"{h}_pose", f"{h}_hand_pose")):
            if ours not in arrays and alias not in arrays:
                raise KeyError(f"{where}: missing field {ours!r} (or {alias!r}"
                               + (f" or {h + '_inspire_q'!r}" if ours.endswith("_pose") else "") + ")")
            keys.append(ours if ours in arrays else alias)
        rot_key, pose_key = keys
        rot = rotations_to_matrices(arrays[rot_key], None, f"{where}: {rot_key}")
        if h in corr:
            rot = rot @ np.asarray(corr[h], np.float64)
        pose = rotations_to_matrices(arrays[pose_key], NUM_JOINTS, f"{where}: {pose_key}")
        kept_key = next((k for k in (f"{h}_kept", f"{h}_valid") if k in arrays), None)
        kept = np.asarray(arrays[kept_key], bool) if kept_key else np.ones(t, bool)
        betas = np.asarray(arrays.get(f"{h}_betas", np.zeros(10)), np.float64)
        if betas.ndim == 2:
            betas = betas[kept].mean(0) if kept.any() else betas.mean(0)
        hands[h] = {"rot": rot, "transl": transl, "pose": pose, "kept": kept, "betas": betas}
        if n is not None and t != n:
            raise ValueError(f"{where}: hands have {n} and {t} frames")
        n = t
    if not hands:
        raise KeyError(f"{where}: no hand annotations (expected e.g. 'right_transl', 'right_rot', 'right_pose')")
    return hands, n


def _video_frames(path: str, keep=None):
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open video")
    try:
        i = 0
        want = None if keep is None else set(int(k) for k in keep)
        last = None if want is None else max(want, default=-1)
        while True:
            if last is not None and i > last:
                break
            ok, img = cap.read()
            if not ok:
                break
            if want is None or i in want:
                yield i, img
            i += 1
    finally:
        cap.release()


def _first_frame_hw(folder: str, meta: dict) -> tuple[int, int]:
    for _, img in _folder_frames(folder, meta):
        return img.shape[0], img.shape[1]
    raise ValueError(f"{folder}: no frames")


def _folder_frames(folder: str, meta: dict):
    video = meta.get("video") or next(iter(sorted(glob.glob(os.path.join(folder, "video.*")))), None)
    if video:
        yield from _video_frames(os.path.join(folder, video))
        return
    files = sorted(glob.glob(os.path.join(folder, meta.get("frames", "frames"), "*.jpg")))
    if not files:
        raise FileNotFoundError(f"{folder}: no video.* and no frames/*.jpg")
    for f in files:
        img = cv2.imread(f, cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{f}: cannot decode JPEG")
        yield int(os.path.splitext(os.path.basename(f))[0]), img


def read_folder_episode(folder: str, source: str = "wmh"):
    """One plain episode folder -> (episode, frames iterator). meta 'source' overrides `source`."""
    where = os.path.join(folder, META)
    try:
        with open(where) as f:
            meta = json.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{where}: missing") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"{where}: corrupt JSON: {e}") from e
    if "instruction" not in meta:
        raise KeyError(f"{where}: missing field 'instruction'")
    npz = os.path.join(folder, ANNOTATIONS)
    try:
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{npz}: missing") from e
    hands, _ = hands_from_arrays(arrays, meta, npz)
    image_hw = tuple(meta["image_hw"]) if "image_hw" in meta else _first_frame_hw(folder, meta)
    k = intrinsics_from(meta, arrays, image_hw, where)
    eid = meta.get("episode_id", os.path.basename(os.path.normpath(folder)))
    try:
        ep = new_episode(eid, meta.get("source", source), meta["instruction"], k, image_hw, hands,
                         extrinsics=arrays.get("extrinsics"), meta=meta.get("meta", {}))
    except (KeyError, ValueError) as e:
        raise type(e)(f"{folder}: {e}") from e
    return ep, _folder_frames(folder, meta)


def find_episode_folders(paths) -> list[str]:
    """Episode folders (with meta.json) among `paths`, or directly inside them; sorted."""
    out = []
    for p in paths:
        if os.path.isfile(os.path.join(p, META)):
            out.append(p)
        else:
            out += sorted(os.path.dirname(m) for m in glob.glob(os.path.join(p, "*", META)))
    if not out:
        raise FileNotFoundError(f"no episode folders (with {META}) in {list(paths)}")
    return out


# -- LeRobot (v2: meta/info.json, data/chunk-*/episode_*.parquet, videos/chunk-*/<key>/episode_*.mp4) ------------

DEFAULT_COLUMNS = {f"{h}_{k}": f"{h}_{k}" for h in HANDS for k in ("transl", "rot", "pose", "kept")}


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("reading LeRobot datasets needs pyarrow: pip install 'wh0-jax[lerobot]' "
                          "(or pip install pyarrow)") from e
    return pq


def read_lerobot_episodes(root: str, *, columns: dict | None = None, camera: str | None = None,
                          meta: dict | None = None, source: str = "teleop"):
    """Episodes of a LeRobot dataset (parquet + mp4) -> iterator of (episode, frames).

    columns: our array name ("right_transl", "right_rot", "right_pose", "right_kept", "extrinsics", ...) ->
    parquet column (defaults: the same names); camera: the video feature key (default: the first video feature);
    meta: as a folder's meta.json (intrinsics or fov, wrist_correction); the instruction is the episode's task.
    """
    pq = _pyarrow()
    info_path = os.path.join(root, "meta", "info.json")
    try:
        with open(info_path) as f:
            info = json.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{info_path}: missing (not a LeRobot v2 dataset)") from e
    meta = dict(meta or {})
    cols = dict(DEFAULT_COLUMNS, **(columns or {}))
    cols.setdefault("extrinsics", "extrinsics")
    videos = [k for k, v in info.get("features", {}).items() if v.get("dtype") == "video"]
    camera = camera or (videos[0] if videos else None)
    if camera is None:
        raise KeyError(f"{info_path}: no video feature; pass camera=")
    tasks = {}
    tasks_path = os.path.join(root, "meta", "tasks.jsonl")
    if os.path.exists(tasks_path):
        with open(tasks_path) as f:
            for line in f:
                if line.strip():
                    d = json.loads(line)
                    tasks[int(d["task_index"])] = d["task"]
    data_tmpl = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    video_tmpl = info.get("video_path",
                          "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    chunk_size = int(info.get("chunks_size", 1000))
    for e in range(int(info.get("total_episodes", 0))):
        fmt = {"episode_chunk": e // chunk_size, "episode_index": e, "video_key": camera}
        path = os.path.join(root, data_tmpl.format(**fmt))
        table = pq.read_table(path)
        names = set(table.column_names)
        arrays = {}
        for ours, theirs in cols.items():
            if theirs in names:
                arrays[ours] = np.stack([np.asarray(v, np.float64) for v in table.column(theirs).to_pylist()])
        if "task_index" not in names and "instruction" not in meta:
            raise KeyError(f"{path}: missing field 'task_index' (and no instruction given)")
        instruction = meta.get("instruction") or tasks.get(int(table.column("task_index")[0].as_py()))
        if instruction is None:
            raise KeyError(f"{tasks_path}: no task for episode {e}")
        for h in HANDS:
            for k in ("rot", "pose"):
                key = f"{h}_{k}"
                if key in arrays and arrays[key].ndim == 2:
                    n = arrays[key].shape[0]
                    w = arrays[key].shape[1]
                    if w == 9:
                        arrays[key] = arrays[key].reshape(n, 3, 3)
                    elif w == NUM_JOINTS * 9:
                        arrays[key] = arrays[key].reshape(n, NUM_JOINTS, 3, 3)
        if "extrinsics" in arrays and arrays["extrinsics"].ndim == 2:
            arrays["extrinsics"] = arrays["extrinsics"].reshape(-1, 4, 4)
        video = os.path.join(root, video_tmpl.format(**fmt))
        hands, _ = hands_from_arrays(arrays, meta, path)
        vfeat = info["features"][camera]
        shape = vfeat.get("shape", [])
        names_v = vfeat.get("names") or []
        if len(shape) == 3 and list(names_v[:2]) == ["height", "width"]:
            hw = (int(shape[0]), int(shape[1]))
        else:
            hw = next(((im.shape[0], im.shape[1]) for _, im in _video_frames(video, keep=[0])), None)
            if hw is None:
                raise ValueError(f"{video}: no frames")
        k = intrinsics_from(meta, arrays, hw, info_path)
        ep = new_episode(f"lerobot_{os.path.basename(os.path.normpath(root))}_{e:06d}", source, instruction, k,
                         hw, hands, extrinsics=arrays.get("extrinsics"), meta={"lerobot_episode": e})
        yield ep, _video_frames(video)
