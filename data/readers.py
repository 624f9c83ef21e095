"""Episode readers for the converters: plain episode folders (WM-H and teleop) and LeRobot datasets.

Each reader yields (episode dict of wh0_jax.data.episode, frames), frames being an iterator of
(frame index, BGR uint8 [h, w, 3]). The folder format is documented in data/README.md.
"""
from __future__ import annotations

import glob
import json
import os
import re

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


# -- LeRobot datasets -------------------------------------------------------------------------------------------------
# v3.0 (written by LeRobot >= 0.4): many episodes per data parquet and per mp4. meta/episodes/chunk-*/file-*.parquet
# has one row per episode: its rows of the data files (dataset_from_index..dataset_to_index, the `index` column)
# and, per camera, its time span [from_timestamp, to_timestamp) inside the concatenated mp4. A row's frame is the
# one shown at from_timestamp + the row's `timestamp` (as LeRobotDataset decodes it). meta/tasks.parquet: task
# strings by task_index. v2.0 / v2.1: one parquet and one mp4 per episode (the span starts at 0), meta/episodes.jsonl
# and meta/tasks.jsonl (2.1 adds meta/episodes_stats.jsonl, which is not needed here).

LEROBOT_VERSIONS = ("v2.0", "v2.1", "v3.0")
TIMESTAMP_TOLERANCE_S = 1e-4  # LeRobotDataset's default tolerance_s between a row's timestamp and its frame's pts
DEFAULT_COLUMNS = {f"{h}_{k}": f"{h}_{k}" for h in HANDS for k in ("transl", "rot", "pose", "inspire_q", "kept")}
_SLICE = re.compile(r"^(?P<name>.+)\[(?P<a>-?\d*)(?P<colon>:?)(?P<b>-?\d*)\]$")


class LeRobotColumnsError(KeyError):
    """A LeRobot dataset lacks what our episodes need; the message says what is missing and how to supply it."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


def _pyarrow():
    try:
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError("reading LeRobot datasets needs pyarrow: pip install 'wh0-jax[lerobot]' "
                          "(or pip install pyarrow)") from e
    return pq


def _read_parquet(path: str, what: str, columns=None):
    pq = _pyarrow()
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: missing ({what})")
    try:
        return pq.read_table(path, columns=columns)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: cannot read {what}: {e}") from e


def _read_jsonl(path: str, what: str) -> list[dict]:
    try:
        with open(path) as f:
            lines = [(i, line) for i, line in enumerate(f, 1) if line.strip()]
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path}: missing ({what})") from e
    out = []
    for i, line in lines:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: line {i}: corrupt JSON: {e}") from e
    return out


def _column_array(table, name: str) -> np.ndarray:
    """A parquet column as float64 [T] (scalars) or [T, d] (lists, nested lists flattened per row)."""
    import pyarrow as pa

    col = table.column(name).combine_chunks()
    n = len(col)
    while pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        col = col.flatten()
    flat = np.asarray(col.to_numpy(zero_copy_only=False), np.float64)
    if n and flat.size != n and flat.size % n == 0:
        return flat.reshape(n, -1)
    if flat.size != n:
        raise ValueError(f"column {name!r}: rows of different lengths")
    return flat


def _numeric_columns(table) -> dict[str, np.ndarray]:
    import pyarrow as pa

    out = {}
    for name in table.column_names:
        t = table.schema.field(name).type
        while pa.types.is_list(t) or pa.types.is_fixed_size_list(t) or pa.types.is_large_list(t):
            t = t.value_type
        if pa.types.is_integer(t) or pa.types.is_floating(t) or pa.types.is_boolean(t):
            out[name] = _column_array(table, name)
    return out


def _select(columns: dict[str, np.ndarray], spec: str, where: str) -> np.ndarray | None:
    """Column `spec` ("name", "name[a:b]" or "name[k]") of the episode, or None when the column is absent."""
    if spec in columns:
        return columns[spec]
    m = _SLICE.match(spec)
    if not m or m["name"] not in columns:
        return None
    v = columns[m["name"]]
    if v.ndim != 2:
        raise ValueError(f"{where}: column {m['name']!r} is a scalar per row; {spec!r} cannot index it")
    a = int(m["a"]) if m["a"] else None
    b = int(m["b"]) if m["b"] else None
    if not m["colon"] and a is None:
        raise ValueError(f"{where}: column spec {spec!r}: expected 'name', 'name[a:b]' or 'name[k]'")
    out = v[:, a:b] if m["colon"] else v[:, a:a + 1 if a != -1 else None]
    if out.shape[1] == 0:
        raise ValueError(f"{where}: {spec!r} selects nothing of column {m['name']!r} (width {v.shape[1]})")
    return out


def load_wrist_hook(spec: str):
    """'module:function' or 'path/to/file.py:function' -> the function (see read_lerobot_episodes' wrist_hook)."""
    import importlib
    import importlib.util

    mod_name, sep, fn_name = spec.rpartition(":")
    if not sep or not mod_name or not fn_name:
        raise ValueError(f"wrist hook {spec!r}: expected 'module:function' or 'file.py:function'")
    try:
        if mod_name.endswith(".py"):
            if not os.path.isfile(mod_name):
                raise FileNotFoundError(f"wrist hook {spec!r}: {mod_name}: missing")
            ms = importlib.util.spec_from_file_location(os.path.splitext(os.path.basename(mod_name))[0], mod_name)
            module = importlib.util.module_from_spec(ms)
            ms.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ImportError as e:
        raise ImportError(f"wrist hook {spec!r}: cannot import {mod_name!r}: {e}") from e
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ValueError(f"wrist hook {spec!r}: {mod_name!r} has no function {fn_name!r}")
    return fn


def _apply_hook(hook, columns: dict, context: dict, n: int, where: str) -> dict:
    name = getattr(hook, "__qualname__", repr(hook))
    out = hook(columns, context)
    if not isinstance(out, dict):
        raise ValueError(f"{where}: wrist hook {name} returned {type(out).__name__}, not a dict of arrays")
    res = {}
    for k, v in out.items():
        v = np.asarray(v, np.float64)
        if v.ndim == 0 or v.shape[0] != n:
            raise ValueError(f"{where}: wrist hook {name} returned {k!r} of shape {v.shape}; expected {n} rows "
                             f"(one per frame of the episode) first")
        res[k] = v
    return res


def _missing_message(where: str, missing: list[str], columns: dict, features: dict) -> str:
    cols = ", ".join(f"{c} {list(columns[c].shape[1:]) or ''}".rstrip() for c in columns) or "none"
    named = [f"{k}: {v['names']}" for k, v in features.items()
             if isinstance(v, dict) and isinstance(v.get("names"), list) and k in columns]
    return (f"{where}: missing {', '.join(missing)}. Each hand needs its wrist pose in the camera frame "
            f"({{hand}}_transl [T,3] m; {{hand}}_rot [T,3] axis-angle, [T,9] or [T,3,3]; or in the robot base "
            f"frame with 'extrinsics' [T,16] base->camera) and its fingers ({{hand}}_pose, MANO [T,45], or "
            f"{{hand}}_inspire_q, 6 Inspire joint angles). The dataset's numeric columns: {cols}"
            + (f" (feature names: {'; '.join(named)})" if named else "")
            + ". Supply them with a column mapping (--columns '{\"right_transl\": \"<column>\" or "
              "\"<column>[a:b]\", ...}', or columns= in Python), or compute them per frame with a wrist hook "
              "(--wrist-hook module:function or file.py:function, or wrist_hook=fn); see data/README.md.")


def _lerobot_arrays(columns: dict, cols: dict, hook, context: dict, where: str, features: dict) -> dict:
    arrays = {}
    for ours, theirs in cols.items():
        v = _select(columns, theirs, where)
        if v is not None:
            arrays[ours] = v
    n = len(next(iter(columns.values()))) if columns else 0
    if hook is not None:
        arrays.update(_apply_hook(hook, columns, context, n, where))
    for h in HANDS:
        for k, width, shape in (("rot", 9, (3, 3)), ("pose", NUM_JOINTS * 9, (NUM_JOINTS, 3, 3))):
            key = f"{h}_{k}"
            if key in arrays and arrays[key].ndim == 2 and arrays[key].shape[1] == width:
                arrays[key] = arrays[key].reshape(-1, *shape)
        if f"{h}_kept" in arrays:
            arrays[f"{h}_kept"] = arrays[f"{h}_kept"].reshape(-1) > 0.5
    if "extrinsics" in arrays and arrays["extrinsics"].ndim == 2:
        arrays["extrinsics"] = arrays["extrinsics"].reshape(-1, 4, 4)
    present = [h for h in HANDS if f"{h}_transl" in arrays]
    missing = [] if present else ["a wrist pose for either hand ('right_transl' and 'right_rot', with 'right_pose' "
                                  "or 'right_inspire_q' for the fingers; or the same for 'left_')"]
    for h in present:
        missing += [f"'{h}_rot'"] if f"{h}_rot" not in arrays else []
        if f"{h}_pose" not in arrays and f"{h}_inspire_q" not in arrays:
            missing.append(f"'{h}_pose' (or '{h}_inspire_q')")
    if missing:
        raise LeRobotColumnsError(_missing_message(where, missing, columns, features))
    return arrays


def _lerobot_info(root: str) -> tuple[dict, str, str]:
    path = os.path.join(root, "meta", "info.json")
    try:
        with open(path) as f:
            info = json.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path}: missing (not a LeRobot dataset)") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt JSON: {e}") from e
    version = info.get("codebase_version")
    if version is None:
        raise KeyError(f"{path}: missing field 'codebase_version'")
    if version not in LEROBOT_VERSIONS:
        raise ValueError(f"{path}: LeRobot codebase_version {version!r} is not supported "
                         f"(this reader knows {', '.join(LEROBOT_VERSIONS)})")
    return info, version, path


def _tasks_table(root: str, version: str) -> dict[int, str]:
    if version == "v3.0":
        path = os.path.join(root, "meta", "tasks.parquet")
        table = _read_parquet(path, "the task list")
        if "task_index" not in table.column_names:
            raise KeyError(f"{path}: missing column 'task_index'")
        # LeRobot writes a pandas frame indexed by the task string: the index is stored as a column
        pandas = (table.schema.pandas_metadata or {}).get("index_columns", [])
        name = next((c for c in ["task", *[c for c in pandas if isinstance(c, str)]] if c in table.column_names),
                    None)
        if name is None:
            raise KeyError(f"{path}: no task string column (expected 'task' or the pandas index)")
        return dict(zip((int(i) for i in table.column("task_index").to_pylist()), table.column(name).to_pylist()))
    path = os.path.join(root, "meta", "tasks.jsonl")
    return {int(d["task_index"]): d["task"] for d in _read_jsonl(path, "the task list")}


def _v3_episodes(root: str, info: dict, camera: str) -> list[dict]:
    files = sorted(glob.glob(os.path.join(root, "meta", "episodes", "*", "*.parquet")))
    if not files:
        raise FileNotFoundError(f"{os.path.join(root, 'meta', 'episodes')}: no chunk-*/file-*.parquet "
                                f"(the episode index of a v3.0 dataset)")
    v = f"videos/{camera}/"
    need = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
            "dataset_to_index", v + "chunk_index", v + "file_index", v + "from_timestamp", v + "to_timestamp"]
    eps = []
    for path in files:
        table = _read_parquet(path, "episode index")
        lacking = [c for c in need if c not in table.column_names]
        if lacking:
            raise KeyError(f"{path}: missing column(s) {lacking}")
        for r in table.select(need).to_pylist():
            fmt = {"video_key": camera}
            eps.append({"index": int(r["episode_index"]), "length": int(r["length"]), "tasks": list(r["tasks"]),
                        "data": os.path.join(root, info["data_path"].format(
                            chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])),
                        "rows": (int(r["dataset_from_index"]), int(r["dataset_to_index"])),
                        "video": os.path.join(root, info["video_path"].format(
                            chunk_index=r[v + "chunk_index"], file_index=r[v + "file_index"], **fmt)),
                        "span": (float(r[v + "from_timestamp"]), float(r[v + "to_timestamp"])), "where": path})
    return sorted(eps, key=lambda e: e["index"])


def _v2_episodes(root: str, info: dict, camera: str) -> list[dict]:
    path = os.path.join(root, "meta", "episodes.jsonl")
    chunk = int(info.get("chunks_size", 1000))
    data_tmpl = info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
    video_tmpl = info.get("video_path",
                          "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4")
    eps = []
    for i, d in enumerate(_read_jsonl(path, "the episode index")):
        for k in ("episode_index", "length"):
            if k not in d:
                raise KeyError(f"{path}: line {i + 1}: missing field {k!r}")
        e = int(d["episode_index"])
        fmt = {"episode_chunk": e // chunk, "episode_index": e, "video_key": camera}
        eps.append({"index": e, "length": int(d["length"]), "tasks": list(d.get("tasks", [])),
                    "data": os.path.join(root, data_tmpl.format(**fmt)), "rows": None,
                    "video": os.path.join(root, video_tmpl.format(**fmt)), "span": (0.0, None), "where": path})
    return sorted(eps, key=lambda e: e["index"])


def _episode_rows(ep: dict, cache: dict):
    """The episode's rows of its data file: those with `index` in dataset_from_index..to_index (v3.0)."""
    import pyarrow as pa

    where = f"episode {ep['index']} ({ep['data']})"
    if ep["data"] not in cache:
        cache.clear()  # consecutive episodes share a file; keep one
        cache[ep["data"]] = _read_parquet(ep["data"], f"data of episode {ep['index']}")
    table = cache[ep["data"]]
    if ep["rows"] is not None:
        if "index" not in table.column_names:
            raise KeyError(f"{ep['data']}: missing column 'index' (episode {ep['index']})")
        a, b = ep["rows"]
        idx = np.asarray(table.column("index").to_numpy(), np.int64)
        table = table.take(pa.array(np.nonzero((idx >= a) & (idx < b))[0]))
        if "episode_index" in table.column_names:
            other = set(table.column("episode_index").to_pylist()) - {ep["index"]}
            if other:
                raise ValueError(f"{where}: rows with index {a}..{b - 1} belong to episode(s) {sorted(other)}")
    if table.num_rows != ep["length"]:
        raise ValueError(f"{where}: {table.num_rows} rows, but the episode index says length {ep['length']}")
    return table


def _video_duration_s(path: str, codec: str | None = None) -> float | None:
    """The container's duration (None when it does not say); raises when OpenCV cannot decode the first frame."""
    cap = cv2.VideoCapture(path)
    try:
        if not cap.isOpened():
            raise ValueError(f"{path}: cannot open video")
        n, fps = cap.get(cv2.CAP_PROP_FRAME_COUNT), cap.get(cv2.CAP_PROP_FPS)
        if not cap.read()[0]:
            raise ValueError(f"{path}: OpenCV {cv2.__version__} decodes no frame of this video (codec "
                             f"{codec or 'unknown'}); LeRobot's default AV1 needs an OpenCV wheel that bundles "
                             f"the dav1d decoder: pip install 'wh0-jax[lerobot]' (opencv-python-headless >= 4.14, "
                             f"not 5.0)")
        return n / fps if n > 0 and fps > 0 else None
    finally:
        cap.release()


def _decode_from(path: str, start_s: float, tol: float):
    """(pts seconds, BGR frame) of `path` from the first frame at or after start_s - tol, in order.

    Seeks by timestamp; the decoder reports each frame's pts, so a seek that lands early is stepped forward and
    one that overshoots is redone from the start of the file."""
    for seek in ((start_s > 0), False):
        cap = cv2.VideoCapture(path)
        if not cap.isOpened():
            raise ValueError(f"{path}: cannot open video")
        try:
            if seek:
                cap.set(cv2.CAP_PROP_POS_MSEC, start_s * 1000.0)
            first = True
            while True:
                ok, img = cap.read()
                if not ok:
                    return
                pts = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                if pts < start_s - tol:
                    first = False
                    continue
                if first and seek and pts > start_s + tol:
                    break  # overshot: decode from the start instead
                first = False
                yield pts, img
        finally:
            cap.release()


def _span_frames(ep: dict, timestamps: np.ndarray, tol: float):
    """Row t's frame (the one at from_timestamp + timestamp[t]) for every row; checks the span's frame count."""
    start, end = ep["span"]
    want = start + np.asarray(timestamps, np.float64)
    where = f"episode {ep['index']}: {ep['video']}"
    i, count, last = 0, 0, None
    for pts, img in _decode_from(ep["video"], start, tol):
        if end is not None and pts >= end - tol:
            break
        count += 1
        last = pts
        if i < len(want) and want[i] < pts - tol:
            raise ValueError(f"{where}: no frame at {want[i]:.4f} s (row {i}, timestamp {timestamps[i]:.4f}); the "
                             f"nearest decoded is at {pts:.4f} s")
        if i < len(want) and abs(want[i] - pts) < tol:
            yield i, img
            i += 1
    span = f"[{start:.4f}, {end:.4f}) s" if end is not None else "the file"
    if count != ep["length"] or i != len(want):
        raise ValueError(f"{where}: {count} frames decoded in {span} (last at "
                         f"{'none' if last is None else f'{last:.4f} s'}), but the episode has {ep['length']} rows; "
                         f"the video is shorter than the episode or its timestamps do not match")


def _image_hw(info: dict, camera: str, video: str) -> tuple[int, int]:
    vfeat = info["features"][camera]
    shape, names = vfeat.get("shape", []), vfeat.get("names") or []
    if len(shape) == 3 and list(names[:2]) == ["height", "width"]:
        return int(shape[0]), int(shape[1])
    for _, img in _video_frames(video, keep=[0]):
        return img.shape[0], img.shape[1]
    raise ValueError(f"{video}: no frames")


def read_lerobot_episodes(root: str, *, columns: dict | None = None, camera: str | None = None,
                          meta: dict | None = None, source: str = "teleop", wrist_hook=None,
                          tolerance_s: float = TIMESTAMP_TOLERANCE_S):
    """Episodes of a LeRobot dataset (v2.0, v2.1 or v3.0, by meta/info.json codebase_version) -> iterator of
    (episode, frames iterator of (row t, BGR uint8 [h, w, 3])).

    columns: our array name ("right_transl", "right_rot", "right_pose", "right_inspire_q", "right_kept",
    "extrinsics", ...) -> parquet column, or a slice of one ("observation.state[20:26]"); defaults: the same names.
    wrist_hook: fn(columns, context) -> {our array name: [T, ...]} computing e.g. the wrist pose per frame from
    arm joint angles; columns = every numeric column of the episode ({name: float64 [T] or [T, d]}), context =
    {"episode_index", "fps", "features", "root"}; its arrays override the mapped ones ('module:function' strings
    are loaded). camera: the video feature key (default: the first); meta: as a folder's meta.json (intrinsics or
    fov, wrist_correction, instruction to override the tasks). The instruction is the task of the episode's rows.
    """
    info, version, info_path = _lerobot_info(root)
    meta = dict(meta or {})
    cols = dict(DEFAULT_COLUMNS, **(columns or {}))
    cols.setdefault("extrinsics", "extrinsics")
    if isinstance(wrist_hook, str):
        wrist_hook = load_wrist_hook(wrist_hook)
    features = info.get("features", {})
    videos = [k for k, v in features.items() if v.get("dtype") == "video"]
    camera = camera or (videos[0] if videos else None)
    if camera is None:
        raise KeyError(f"{info_path}: no video feature; pass camera=")
    if camera not in videos:
        raise KeyError(f"{info_path}: no video feature {camera!r} (has {videos})")
    if not ({"intrinsics", "fov"} & set(meta)):
        raise KeyError(f"{root}: a LeRobot dataset does not hold the camera intrinsics; pass meta={{'intrinsics': "
                       f"3x3}} or {{'fov': [h, v] radians}} (--meta JSON)")
    episodes = (_v3_episodes if version == "v3.0" else _v2_episodes)(root, info, camera)
    tasks = _tasks_table(root, version) if "instruction" not in meta else {}
    # Every file the episodes point at exists, and the mp4s are as long as the spans, before anything is yielded.
    durations = {}
    codec = (features[camera].get("info") or {}).get("video.codec")
    for ep in episodes:
        for key in ("data", "video"):
            if not os.path.isfile(ep[key]):
                raise FileNotFoundError(f"episode {ep['index']}: {ep[key]}: missing (named by {ep['where']})")
        if ep["video"] not in durations:
            durations[ep["video"]] = _video_duration_s(ep["video"], codec)
        end, dur = ep["span"][1], durations[ep["video"]]
        if end is not None and dur is not None and end > dur + 1.5 / float(info.get("fps", 30)):
            raise ValueError(f"episode {ep['index']}: {ep['video']}: video lasts {dur:.4f} s, but the episode's span "
                             f"ends at {end:.4f} s ({ep['where']})")
    cache = {}
    name = os.path.basename(os.path.normpath(root))
    for ep in episodes:
        e = ep["index"]
        table = _episode_rows(ep, cache)
        where = f"episode {e} ({ep['data']})"
        columns_np = _numeric_columns(table)
        context = {"episode_index": e, "fps": info.get("fps"), "features": features, "root": root}
        arrays = _lerobot_arrays(columns_np, cols, wrist_hook, context, where, features)
        if "timestamp" not in columns_np:
            raise KeyError(f"{where}: missing column 'timestamp'")
        if "instruction" in meta:
            instruction = meta["instruction"]
        else:
            if "task_index" not in columns_np:
                raise KeyError(f"{where}: missing column 'task_index' (and no instruction given)")
            ti = int(columns_np["task_index"][0])
            if ti not in tasks:
                raise KeyError(f"{where}: task_index {ti} is not in the dataset's task list")
            instruction = tasks[ti]
            if ep["tasks"] and instruction not in ep["tasks"]:
                raise ValueError(f"{where}: task {instruction!r} of its rows is not among the episode's tasks "
                                 f"{ep['tasks']} ({ep['where']})")
        hands, _ = hands_from_arrays(arrays, meta, where)
        hw = _image_hw(info, camera, ep["video"])
        k = intrinsics_from(meta, {}, hw, info_path)
        ep_meta = {"lerobot_episode": e, "lerobot_version": version}
        if len(ep["tasks"]) > 1:
            ep_meta["lerobot_tasks"] = ep["tasks"]
        episode = new_episode(f"lerobot_{name}_{e:06d}", source, instruction, k, hw, hands,
                              extrinsics=arrays.get("extrinsics"), meta=ep_meta)
        yield episode, _span_frames(ep, columns_np["timestamp"], tolerance_s)
