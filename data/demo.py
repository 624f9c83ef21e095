"""The built-in procedural demo dataset: table-top scenes, an instruction naming one object, a hand reaching it.

Each scene has two objects (colour x shape, one colour each: red and blue) at fixed slots across a table (left and
right; which object stands where random per scene; 30% of the training scenes show only the named one) seen by a
pinhole camera pitched down at it; the instruction names one
("pick the red cube"), and the right wrist moves from a start pose near the camera (below the objects in the image)
to that object's 3-D centre while the fingers close, so predicting the action chunk needs both the image and the
words.
Sources, as in the paper: `wmh` (a human hand), `wmh_ea` (frames of the same wmh episodes at a fixed interval and
offset, re-drawn with a robot hand: same actions, other pixels) and `teleop` (a robot hand in a fixed robot
workspace: grey table, fixed camera, steadier motion). The `eval` split uses colour-shape pairs that never occur
in `train` (neither as target nor as distractor); its episodes store the target's 3-D position in the camera
frame (`meta.target_xyz`, metres), which projects through `intrinsics` onto the drawn object.

Poses are generated in a table (world) frame and stored with the world -> camera extrinsics, so the demo also
exercises the frame change of the action maths. Deterministic given the seed: every episode has its own RNG.
"""
from __future__ import annotations

import json
import os
import shutil
import time

import cv2
import numpy as np

from wh0_jax.data import records
from wh0_jax.data.episode import make_sample, new_episode, num_frames
from wh0_jax.data.geometry import matrix_from_euler
from wh0_jax.data.stats import StatsAccumulator, write_stats

COLOURS = {  # RGB
    "red": (215, 40, 35), "green": (40, 170, 60), "blue": (35, 75, 215),
    "yellow": (235, 205, 30), "purple": (140, 55, 185), "orange": (245, 130, 25),
}
SHAPES = ("cube", "ball", "cone", "ring", "bar")
# The colours the scenes use: two. With more, the backbone probes took far longer to bind the colour word to its
# object (three: 86% after 2500 steps; all six: chance after 1500; docs/demo.md).
SCENE_COLOURS = ("red", "blue")
# Held out of train entirely (eval targets only): every colour and every shape still occurs in train.
EVAL_PAIRS = (("red", "cube"), ("blue", "ball"), ("red", "ring"))
TEMPLATES = ("pick the {} {}", "pick up the {} {}", "grasp the {} {}", "reach for the {} {}")
EXTRA_WORDS = ("left", "hand", "right", "none", "place", "on", "in", "a", ".", ":")

FRAMES = 24            # frames per episode: the reach (17-19 frames), the grasp closing, a short rest
EA_INTERVAL, EA_OFFSET = 4, 2   # WM-H-EA: every 4th frame from frame 2 is re-drawn with the robot hand
OBJECT_SIZE = 0.045    # half-extent, metres: about 9 pixels across at 64 pixels
NUM_OBJECTS = 2        # per scene, each of its own colour
# Objects stand at fixed slots across the table (world x, y; metres), left to right at one depth beyond the
# fingers of the start pose, each moved by a small jitter; which colour-shape stands where is random per scene.
# The named object's position is then one of a few discrete choices read from the image and the instruction, the
# simplest form of the grounding test (a model from scratch still does not learn it in CPU minutes: docs/demo.md).
# Two slots 48 cm apart (the outer patch columns of the 64-pixel frame), so the two end points are far apart.
SLOT_X, SLOT_Y = (-0.24, 0.24), 0.36
SLOT_JITTER = 0.01
# The wrist's start (world, metres): low at the near edge of the view, so the hand hides no object at first.
START_X, START_Y, START_Z = (-0.04, 0.16), (0.0, 0.06), (0.09, 0.13)
DEFAULT_COUNTS = {"train": {"wmh": 1536, "teleop": 384}, "eval": {"wmh": 96, "teleop": 32}}
# Train: consecutive episodes share a scene (camera, objects, background) and each reaches for another object of
# it, so the frame alone does not tell the target and the policy must read the instruction (the grounding test).
SCENE_VARIANTS = NUM_OBJECTS
# A share of the training scenes may show the named object alone (at its slot), where the image alone tells the
# target: in backbone probes it sped up learning to bind the colour word to its object (docs/demo.md).
SINGLE_SHARE = 0.3


def _pairs(split: str) -> list[tuple[str, str]]:
    allp = [(c, s) for c in SCENE_COLOURS for s in SHAPES]
    return [p for p in allp if (p in EVAL_PAIRS) == (split == "eval")]


def vocabulary() -> list[str]:
    words = set(EXTRA_WORDS) | set(SCENE_COLOURS) | set(SHAPES)
    for t in TEMPLATES:
        words |= set(t.replace("{}", " ").split())
    return sorted(words)


def _camera(rng, source: str, size: int):
    """Intrinsics [3,3] at `size` and world->camera [4,4] of a camera at height h pitched down by phi."""
    if source == "teleop":
        hfov, phi, h = np.deg2rad(62.0), np.deg2rad(47.0), 0.46
    else:
        hfov, phi, h = np.deg2rad(rng.uniform(58, 74)), np.deg2rad(rng.uniform(40, 52)), rng.uniform(0.42, 0.5)
    f = (size / 2) / np.tan(hfov / 2)
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    # World: X right, Y forward along the table, Z up; the camera sits at (0, 0, h).
    c, s = np.cos(phi), np.sin(phi)
    r_cw = np.array([[1, 0, 0], [0, -s, -c], [0, c, -s]], np.float64)  # rows: camera x, y (down), z axes
    ext = np.eye(4)
    ext[:3, :3] = r_cw
    ext[:3, 3] = -r_cw @ np.array([0, 0, h])
    return k, ext


def _project(k, ext, p):
    """World points [..., 3] -> pixels [..., 2] and depth [...]."""
    cam = p @ ext[:3, :3].T + ext[:3, 3]
    uv = cam[..., :2] / cam[..., 2:3] * k[0, 0] + k[:2, 2]
    return uv, cam[..., 2]


def _scene(rng, split: str, source: str):
    """Objects [(colour, shape, world xyz)], the target index and the instruction.

    The objects of a scene have distinct colours; the target is a pair of the split, the others any pair allowed
    there (in train, never an eval pair).
    """
    pairs = _pairs(split)
    allowed = _pairs("train") if split == "train" else [(c, s) for c in SCENE_COLOURS for s in SHAPES]
    target = pairs[rng.integers(len(pairs))]
    objs = [target]
    while len(objs) < NUM_OBJECTS:
        p = allowed[rng.integers(len(allowed))]
        if all(p[0] != o[0] for o in objs):
            objs.append(p)
    pos = [np.array([x + rng.uniform(-SLOT_JITTER, SLOT_JITTER), SLOT_Y + rng.uniform(-SLOT_JITTER, SLOT_JITTER),
                     OBJECT_SIZE]) for x in SLOT_X[:NUM_OBJECTS]]
    order = rng.permutation(NUM_OBJECTS)
    objects = [(objs[i][0], objs[i][1], pos[j]) for j, i in enumerate(order)]
    tgt = int(np.where(order == 0)[0][0])
    instruction = TEMPLATES[rng.integers(len(TEMPLATES))].format(*target)
    if SINGLE_SHARE and split == "train" and rng.uniform() < SINGLE_SHARE:
        return [objects[tgt]], 0, instruction  # the named object alone at its slot
    return objects, tgt, instruction


def _trajectory(rng, source: str, target_xyz: np.ndarray):
    """World wrist translation [T,3], rotation [T,3,3], finger curls [T,15] and joint rotations [T,15,3,3]."""
    t = np.arange(FRAMES)
    # The reach spans about one action chunk, so a chunk predicted from the first frames ends at the object.
    reach = 17 if source != "teleop" else 19
    p0 = np.array([rng.uniform(*START_X), rng.uniform(*START_Y), rng.uniform(*START_Z)])
    tau = np.clip(t / (reach - 1), 0, 1)
    s = 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5          # minimum jerk
    arc = rng.uniform(0.02, 0.07) if source != "teleop" else rng.uniform(0.01, 0.03)
    transl = p0 + (target_xyz - p0) * s[:, None]
    transl[:, 2] += arc * np.sin(np.pi * s)
    jitter = 0.002 if source != "teleop" else 0.0005
    transl[1:reach] += rng.normal(0, jitter, (reach - 1, 3))
    # The wrist faces the middle of the table, not the target: the start pose must not tell which object it is.
    yaw = np.arctan2(SLOT_Y - p0[1], -p0[0])
    e0 = np.array([rng.uniform(-0.4, 0.4), rng.uniform(0.2, 0.5), yaw + rng.uniform(-0.3, 0.3)])
    # A small turn of the wrist, so the reach itself is most of the motion of the chunk.
    e1 = e0 + np.array([rng.uniform(-0.1, 0.1), rng.uniform(0.15, 0.3), rng.uniform(-0.1, 0.1)])
    eul = e0 + (e1 - e0) * s[:, None]
    rot = matrix_from_euler(eul)
    close_from = reach - 6
    grip = np.clip((t - close_from) / 8.0, 0, 1)
    open_c = rng.uniform(0.05, 0.3, 15)
    shut_c = rng.uniform(0.7, 1.2, 15)
    curl = open_c + (shut_c - open_c) * grip[:, None] + rng.normal(0, 0.01, (FRAMES, 15))
    spread = rng.uniform(-0.15, 0.15, 15)
    twist = rng.uniform(-0.1, 0.1, 15)
    je = np.stack([curl, np.broadcast_to(spread, curl.shape), np.broadcast_to(twist, curl.shape)], -1)
    pose = matrix_from_euler(je)
    return transl, rot, curl, pose


def _background(rng, source: str, size: int, k, ext, objects):
    """The static frame (wall, table, objects) as RGB uint8 [size, size, 3]."""
    if source == "teleop":
        wall, table = np.array([70, 75, 85]), np.array([120, 122, 128]) + rng.integers(-6, 6, 3)
    else:
        # Grey-ish, a little different every scene. With widely varied colours (an earlier version) a model trained
        # from scratch fitted the training scenes instead of finding the object: its position was not learned in
        # CPU minutes, even with one object per scene (docs/demo.md).
        wall = rng.integers(150, 190) + rng.integers(-10, 10, 3)
        table = rng.integers(115, 140) + rng.integers(-6, 6, 3)
    img = np.empty((size, size, 3), np.float32)
    img[:] = wall
    corners = np.array([[-1.5, 0.05, 0], [1.5, 0.05, 0], [1.5, 0.9, 0], [-1.5, 0.9, 0]])
    uv, _ = _project(k, ext, corners)
    poly = np.round(uv * 16).astype(np.int32)
    tmp = np.zeros((size, size), np.uint8)
    cv2.fillConvexPoly(tmp, poly, 255, cv2.LINE_AA, 4)
    a = (tmp.astype(np.float32) / 255)[..., None]
    img = img * (1 - a) + table * a
    img += rng.normal(0, 4, (size, size, 1))               # a little texture
    img = np.clip(img, 0, 255).astype(np.uint8)
    # Far objects first so near ones overlap them.
    for colour, shape, p in sorted(objects, key=lambda o: -o[2][1]):
        uv, z = _project(k, ext, p)
        r = k[0, 0] * OBJECT_SIZE / z
        _draw_object(img, uv, r, COLOURS[colour], shape)
    return img


def _pt(uv):
    return (int(round(uv[0] * 16)), int(round(uv[1] * 16)))


def _draw_object(img, uv, r, rgb, shape):
    c, sh, aa = _pt(uv), 4, cv2.LINE_AA
    col = tuple(int(x) for x in rgb)
    dark = tuple(int(x * 0.55) for x in rgb)
    ri = int(round(r * 16))
    if shape == "cube":
        pts = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * ri + c
        cv2.fillConvexPoly(img, pts.astype(np.int32), col, aa, sh)
        cv2.polylines(img, [pts.astype(np.int32)], True, dark, 1, aa, sh)
    elif shape == "ball":
        cv2.circle(img, c, ri, col, -1, aa, sh)
        cv2.circle(img, (c[0] - ri // 3, c[1] - ri // 3), max(ri // 3, 8), (255, 255, 255), -1, aa, sh)
    elif shape == "cone":
        pts = np.array([[0, -1.2], [1.05, 0.9], [-1.05, 0.9]]) * ri + c
        cv2.fillConvexPoly(img, pts.astype(np.int32), col, aa, sh)
        cv2.polylines(img, [pts.astype(np.int32)], True, dark, 1, aa, sh)
    elif shape == "ring":
        cv2.circle(img, c, int(ri * 0.8), col, max(1, int(round(r * 0.55))), aa, sh)
    elif shape == "bar":
        pts = np.array([[-1.5, -0.55], [1.5, -0.55], [1.5, 0.55], [-1.5, 0.55]]) * ri + c
        cv2.fillConvexPoly(img, pts.astype(np.int32), col, aa, sh)
        cv2.polylines(img, [pts.astype(np.int32)], True, dark, 1, aa, sh)
    else:
        raise ValueError(f"unknown shape {shape!r}")


SEGMENTS = (0.032, 0.022, 0.018)  # finger segment lengths, metres


def _skeleton(transl, rot, curl):
    """World points of the hand skeleton of one frame: wrist [3], knuckles [5,3], finger chains [5,4,3]."""
    f, side, n = rot[:, 0], rot[:, 1], rot[:, 2]
    knuckles, chains = [], []
    for i in range(5):
        if i == 0:   # thumb
            base = transl + 0.025 * f - 0.035 * side
            fdir = 0.7 * f - 0.7 * side
        else:
            base = transl + 0.075 * f + (i - 2.5) * 0.019 * side
            fdir = f
        knuckles.append(base)
        pts, p, ang = [base], base, 0.0
        for j in range(3):
            ang += curl[i * 3 + j]
            d = np.cos(ang) * fdir - np.sin(ang) * n
            p = p + SEGMENTS[j] * (0.8 if i == 0 else 1.0) * d
            pts.append(p)
        chains.append(pts)
    return transl, np.array(knuckles), np.array(chains)


def _draw_hand(img, k, ext, transl, rot, curl, robot: bool, skin=(225, 180, 150)):
    wrist, knuckles, chains = _skeleton(transl, rot, curl)
    pts = np.concatenate([wrist[None], knuckles, chains.reshape(-1, 3)], 0)
    uv, z = _project(k, ext, pts)
    if np.any(z < 0.05):
        return
    scale = k[0, 0] / float(np.mean(z))
    w_uv, k_uv, c_uv = uv[0], uv[1:6], uv[6:].reshape(5, 4, 2)
    aa, sh = cv2.LINE_AA, 4
    if robot:
        body, dark, joint = (165, 168, 178), (60, 62, 70), (25, 25, 30)
        back = _project(k, ext, transl - 0.05 * rot[:, 0])[0]
        cv2.line(img, _pt(back), _pt(w_uv), (40, 60, 120), max(2, int(scale * 0.03)), aa, sh)
        palm = np.array([w_uv, k_uv[1], k_uv[4]])
        cv2.fillConvexPoly(img, np.round(np.concatenate([palm, [w_uv]]) * 16).astype(np.int32), body, aa, sh)
        cv2.polylines(img, [np.round(palm * 16).astype(np.int32)], True, dark, 1, aa, sh)
        th = max(1, int(round(scale * 0.009)))
        for chain in c_uv:
            for a, b in zip(chain[:-1], chain[1:]):
                cv2.line(img, _pt(a), _pt(b), dark, th + 1, aa, sh)
            for p in chain[1:]:
                cv2.circle(img, _pt(p), max(8, int(scale * 0.006 * 16)), joint, -1, aa, sh)
    else:
        col = tuple(int(x) for x in skin)
        edge = tuple(int(x * 0.7) for x in skin)
        palm = np.array([w_uv, k_uv[0], k_uv[1], k_uv[4]])
        hull = cv2.convexHull(np.round(palm * 16).astype(np.int32))
        cv2.fillConvexPoly(img, hull, col, aa, sh)
        th = max(1, int(round(scale * 0.016)))
        cv2.line(img, _pt(w_uv - (k_uv[2] - w_uv) * 0.6), _pt(w_uv), col, th + 2, aa, sh)  # forearm
        for chain in c_uv:
            for a, b in zip(chain[:-1], chain[1:]):
                cv2.line(img, _pt(a), _pt(b), edge, th + 1, aa, sh)
                cv2.line(img, _pt(a), _pt(b), col, th, aa, sh)


def make_demo_episode(seed: int, split: str, source: str, index: int, size: int = 112):
    """One procedural episode and its frames: (episode dict, RGB frames uint8 [T, size, size, 3])."""
    sid = {"train": 0, "eval": 1}[split]
    srcid = {"wmh": 0, "teleop": 1}[source]
    variants = SCENE_VARIANTS if split == "train" else 1
    rng = np.random.default_rng([seed, sid, srcid, index // variants])
    k, ext = _camera(rng, source, size)
    objects, tgt, instruction = _scene(rng, split, source)
    transl, rot, curl, pose = _trajectory(rng, source, objects[tgt][2])
    skin = (rng.integers(170, 245), rng.integers(125, 195), rng.integers(95, 165))
    bg = _background(rng, source, size, k, ext, objects)
    if index % variants:  # the same scene, another object of it as the target, its own motion
        own = np.random.default_rng([seed, sid, srcid, index // variants, index % variants])
        tgt = (tgt + index % variants) % len(objects)
        instruction = TEMPLATES[own.integers(len(TEMPLATES))].format(*objects[tgt][:2])
        transl, rot, curl, pose = _trajectory(own, source, objects[tgt][2])
    target_world = objects[tgt][2]
    eid = f"demo_{split}_{source}_{index:05d}"
    target_cam = ext[:3, :3] @ target_world + ext[:3, 3]
    meta = {"target_xyz": [float(x) for x in target_cam], "target": list(objects[tgt][:2]),
            "objects": [{"colour": c, "shape": s, "xyz": [float(x) for x in ext[:3, :3] @ p + ext[:3, 3]]}
                        for c, s, p in objects]}
    hands = {"right": {"rot": rot, "transl": transl, "pose": pose, "kept": np.ones(FRAMES, bool),
                       "betas": np.zeros(10)}}
    ep = new_episode(eid, source, instruction, k, (size, size), hands, extrinsics=np.repeat(ext[None], FRAMES, 0),
                     meta=meta)
    robot = source == "teleop"

    def render(t, robot_hand=robot):
        img = bg.copy()
        _draw_hand(img, k, ext, transl[t], rot[t], curl[t], robot_hand, skin)
        return img

    return ep, render


def read_episodes_meta(data_dir: str, split: str = "eval") -> list[dict]:
    """Per-episode metadata of a demo split: episode_id, source, instruction, frames, intrinsics [3x3],
    target_xyz (camera frame, metres), target [colour, shape], objects [{colour, shape, xyz}]."""
    m = records.read_manifest(data_dir)
    path = os.path.join(data_dir, m.get("episodes") or "episodes.json")
    try:
        with open(path) as f:
            eps = json.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path}: no episode metadata (only the demo dataset has it)") from e
    if split not in eps:
        raise KeyError(f"{path}: no split {split!r}; has {sorted(eps)}")
    return eps[split]


def _jpeg(rgb: np.ndarray, quality: int = 92) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def build_demo(out_dir: str, seed: int = 0, *, image_size: int = 112, counts: dict | None = None,
               overwrite: bool = False, shard_size: int = 2048, verbose: bool = False) -> str:
    """Writes the demo dataset (shards, manifest, stats.json, tokenizer/, episodes.json) to out_dir; returns it.

    An existing demo with the same parameters is kept unless `overwrite`.
    """
    counts = counts or DEFAULT_COUNTS
    params = {"seed": int(seed), "image_size": int(image_size), "counts": counts, "frames": FRAMES,
              "scene_variants": SCENE_VARIANTS,
              "layout": {"slots_x": list(SLOT_X[:NUM_OBJECTS]), "slot_y": SLOT_Y, "jitter": SLOT_JITTER,
                         "object_size": OBJECT_SIZE, "colours": list(SCENE_COLOURS),
                         "single_share": SINGLE_SHARE}}
    manifest_path = os.path.join(out_dir, records.MANIFEST)
    if os.path.exists(manifest_path) and not overwrite:
        try:
            if records.read_manifest(out_dir).get("demo") == json.loads(json.dumps(params)):
                return out_dir
        except (ValueError, KeyError):
            pass
    start = time.time()
    os.makedirs(out_dir, exist_ok=True)
    if os.path.exists(manifest_path):
        os.remove(manifest_path)  # the dataset is invalid until the new manifest lands
    from wh0_jax.tokenizer import build_word_tokenizer

    tok_dir = os.path.join(out_dir, "tokenizer")
    if os.path.isdir(tok_dir):
        shutil.rmtree(tok_dir)
    build_word_tokenizer(vocabulary(), tok_dir)
    acc = StatsAccumulator()
    splits: dict[str, list[dict]] = {}
    episodes_meta: dict[str, list[dict]] = {}
    for split, per_source in counts.items():
        writers = {s: records.ShardWriter(out_dir, split, s, shard_size) for s in ("wmh", "wmh_ea", "teleop")}
        episodes_meta[split] = []
        for source, n in per_source.items():
            for i in range(n):
                ep, render = make_demo_episode(seed, split, source, i, image_size)
                episodes_meta[split].append({"episode_id": ep["episode_id"], "source": source,
                                             "instruction": ep["instruction"], "frames": num_frames(ep),
                                             "intrinsics": ep["intrinsics"].tolist(), **ep["meta"]})
                rec_meta = {"target_xyz": ep["meta"]["target_xyz"]}
                for t in range(num_frames(ep)):
                    sample = make_sample(ep, t)
                    if split == "train" and source == "wmh":
                        acc.add(sample)
                    rec = records.encode_sample(sample, _jpeg(render(t)), episode_id=ep["episode_id"], t=t,
                                                source=source, instruction=ep["instruction"], meta=rec_meta)
                    writers[source].write(rec, ep["episode_id"])
                    if source == "wmh" and split == "train" and t % EA_INTERVAL == EA_OFFSET:
                        rec = records.encode_sample(sample, _jpeg(render(t, robot_hand=True)),
                                                    episode_id=ep["episode_id"] + "_ea", t=t, source="wmh_ea",
                                                    instruction=ep["instruction"], meta=rec_meta)
                        writers["wmh_ea"].write(rec, ep["episode_id"] + "_ea")
        splits[split] = [s for w in writers.values() for s in w.close()]
    stats_name = "stats.json"
    write_stats(os.path.join(out_dir, stats_name), acc.result(),
                extra={"dataset_name": "demo_wmh", "num_samples": acc.counts()})
    with open(os.path.join(out_dir, "episodes.json"), "w") as f:
        json.dump(episodes_meta, f)
    records.write_manifest(out_dir, splits, image_size=image_size, stats=stats_name, tokenizer="tokenizer",
                           extra={"demo": params, "episodes": "episodes.json"})
    if verbose:
        print(f"demo dataset: {out_dir} in {time.time() - start:.1f}s")
    return out_dir
