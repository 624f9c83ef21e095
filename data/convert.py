"""Converters (episode folders, VITRA annotations, LeRobot) -> shards, and stats from shards without images."""
from __future__ import annotations

import glob
import json
import os
import shutil

import cv2
import numpy as np

from wh0_jax import framing as framing_lib
from wh0_jax.data import records
from wh0_jax.data.episode import CHUNK_RULES, make_sample, num_frames, square_crop_intrinsics
from wh0_jax.data.stats import StatsAccumulator, read_stats, write_stats
from wh0_jax.data.vitra import EGOEXO4D_CROP, EGOEXO4D_SIZE
from wh0_jax.types import HANDS

HUMAN_SOURCES = ("wmh",)  # the paper computes normalisation stats from WM-H (human) data only
JPEG_QUALITY = 92


def preprocess_frame(bgr: np.ndarray, intrinsics, image_size: int, framing: str = framing_lib.LEGACY) -> np.ndarray:
    """The stored (and deployed) image of a frame, by framing (wh0_jax.framing):

    "center_crop": the centre square of the short side, resized to image_size (area filter shrinking, bilinear
    growing); "vitra": the whole frame resized to image_size x image_size with PIL's bicubic, as PaliGemma's
    processor does in VITRA. bgr [h, w, 3] uint8 -> [image_size, image_size, 3] uint8. The FoV is the framing's
    (episode.fov_of).
    """
    if framing_lib.check(framing) == "vitra":
        return framing_lib.squash(bgr, image_size)
    _, (y0, x0, side, _) = square_crop_intrinsics(intrinsics, bgr.shape[:2])
    crop = bgr[y0:y0 + side, x0:x0 + side]
    interp = cv2.INTER_AREA if side > image_size else cv2.INTER_LINEAR
    return cv2.resize(crop, (image_size, image_size), interpolation=interp)


def _vitra_frames(ep: dict, video_root: str | None):
    """Frames of a VITRA episode from `<video_root>/<video_name>.*` at its video_decode_frame indices."""
    name = ep["meta"].get("video_name")
    if not video_root or not name:
        raise FileNotFoundError(f"episode {ep['episode_id']}: VITRA annotations need --video-root with "
                                f"<video_name>.mp4 files")
    files = sorted(glob.glob(os.path.join(video_root, name + ".*")))
    if not files:
        raise FileNotFoundError(f"{os.path.join(video_root, name)}.*: video of episode {ep['episode_id']} missing")
    decode = ep["meta"]["video_decode_frame"]
    egoexo = ep["episode_id"].split("_")[0] == "EgoExo4D"
    cap = cv2.VideoCapture(files[0])
    try:
        for t, f in enumerate(decode):
            cap.set(cv2.CAP_PROP_POS_FRAMES, int(f))
            ok, img = cap.read()
            if not ok:
                raise ValueError(f"{files[0]}: cannot decode frame {f} (episode {ep['episode_id']} t={t})")
            if egoexo and img.shape[:2] == (EGOEXO4D_SIZE, EGOEXO4D_SIZE):
                # The undistorted release: VITRA's frames are its centre 256/448 (the intrinsics' crop).
                side = int(round(EGOEXO4D_CROP))
                y0 = x0 = (EGOEXO4D_SIZE - side) // 2
                img = img[y0:y0 + side, x0:x0 + side]
            yield t, img
    finally:
        cap.release()


def iter_episodes(inputs, fmt: str, source: str, video_root: str | None = None, lerobot: dict | None = None):
    """(episode, frames iterator) of every input, in a deterministic order."""
    if fmt == "folder":
        from wh0_jax.data.readers import find_episode_folders, read_folder_episode

        for folder in find_episode_folders(inputs):
            yield read_folder_episode(folder, source)
    elif fmt == "vitra":
        from wh0_jax.data.vitra import read_vitra_episode

        files = []
        for p in inputs:
            files += [p] if p.endswith(".npy") else sorted(glob.glob(os.path.join(p, "**", "*.npy"), recursive=True))
        for f in files:
            ep = read_vitra_episode(f, source)
            yield ep, _vitra_frames(ep, video_root)
    elif fmt == "lerobot":
        from wh0_jax.data.readers import read_lerobot_episodes

        for root in inputs:
            yield from read_lerobot_episodes(root, source=source, **(lerobot or {}))
    else:
        raise ValueError(f"unknown input format {fmt!r}")


def _jpeg(bgr) -> bytes:
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def default_framing(fmt: str) -> str:
    """The framing a format converts with unless told: VITRA's for VITRA's annotations, the crop otherwise."""
    return "vitra" if fmt == "vitra" else framing_lib.LEGACY


def convert(inputs, out: str, *, source: str, fmt: str = "folder", split: str = "train", image_size: int = 224,
            stats: str | None = None, tokenizer: str | None = None, shard_size: int = 4096,
            video_root: str | None = None, lerobot: dict | None = None, framing: str | None = None,
            chunk_rule: str | None = None, verbose: bool = False) -> str:
    """Converts episodes to shards in `out` (created, or extended: shards are added to the split).

    Every frame with an image becomes a sample (make_sample, unnormalised). Stats: `stats` (e.g. VITRA's file)
    is copied in; otherwise they are recomputed from the dataset's WM-H samples. Returns out.
    framing: the stored images' and FoVs' framing (wh0_jax.framing; None: `default_framing(fmt)`), recorded in the
    manifest; a dataset holds one. chunk_rule: make_sample's rule (None: each episode's own: "vitra" for VITRA's
    annotations, "episode_end" for episode folders and LeRobot).
    """
    framing = framing_lib.check(framing or default_framing(fmt), "convert: framing")
    if chunk_rule is not None and chunk_rule not in CHUNK_RULES:
        raise ValueError(f"convert: chunk_rule {chunk_rule!r} not one of {CHUNK_RULES}")
    created = not os.path.exists(out)
    os.makedirs(out, exist_ok=True)
    writers: dict[str, records.ShardWriter] = {}
    try:
        n_eps, n_samples = _convert_into(inputs, out, writers, source=source, fmt=fmt, split=split,
                                         image_size=image_size, stats=stats, tokenizer=tokenizer,
                                         shard_size=shard_size, video_root=video_root, lerobot=lerobot,
                                         framing=framing, chunk_rule=chunk_rule)
    except BaseException:
        # Nothing half-written: this call's shards go, and so does the folder if this call made it.
        for w in writers.values():
            w.abort()
        if created:
            shutil.rmtree(out, ignore_errors=True)
        raise
    if verbose:
        print(f"{out}: {n_eps} episodes, {n_samples} samples added to split {split!r}")
    return out


def _convert_into(inputs, out: str, writers: dict, *, source: str, fmt: str, split: str, image_size: int,
                  stats: str | None, tokenizer: str | None, shard_size: int, video_root: str | None,
                  lerobot: dict | None, framing: str, chunk_rule: str | None) -> tuple[int, int]:
    """The shards, tokenizer and manifest of `convert`; -> (episodes, samples) added."""
    path = os.path.join(out, records.MANIFEST)
    manifest = records.read_manifest(out) if os.path.exists(path) else None
    if manifest and manifest["image_size"] != image_size:
        raise ValueError(f"{path}: dataset images are {manifest['image_size']} px, not {image_size}")
    if manifest and records.framing_of(manifest) != framing:
        raise ValueError(f"{path}: dataset holds framing {records.framing_of(manifest)!r}; this conversion's is "
                         f"{framing!r} (a dataset holds one framing: pass --framing "
                         f"{records.framing_of(manifest)} or convert into another --out)")
    splits = {sp: list(v) for sp, v in (manifest or {}).get("splits", {}).items()}
    old_texts = {}
    if manifest and manifest.get("instructions"):
        with open(os.path.join(out, manifest["instructions"])) as f:
            old_texts = json.load(f)
    existing = splits.get(split, [])
    n_eps, n_samples = 0, 0
    for ep, frames in iter_episodes(inputs, fmt, source, video_root, lerobot):
        src = ep["source"]
        if src not in writers:
            first = sum(1 for s in existing if s["source"] == src)
            writers[src] = records.ShardWriter(out, split, src, shard_size, first_index=first)
        n = num_frames(ep)
        for t, bgr in frames:
            if t >= n:
                raise ValueError(f"episode {ep['episode_id']}: frame {t} but only {n} annotated frames")
            sample = make_sample(ep, t, rule=chunk_rule, framing=framing)
            img = preprocess_frame(bgr, ep["intrinsics"], image_size, framing)
            writers[src].write(records.encode_sample(sample, _jpeg(img), episode_id=ep["episode_id"], t=t,
                                                     source=src, instruction=sample["instruction"],
                                                     meta=ep["meta"].get("record_meta")), ep["episode_id"])
            n_samples += 1
        n_eps += 1
    splits[split] = existing + [s for w in writers.values() for s in w.close()]
    texts = {sp: set(v) for sp, v in old_texts.items()}
    for sp, shards in splits.items():
        for s in shards:
            texts.setdefault(sp, set()).update(s.get("instructions", ()))
    tok = _ensure_tokenizer(out, tokenizer, manifest, texts)
    # The manifest is written last and commits the conversion: killed before it, the dataset reads as it was
    # (or as none), and the same command writes the same shards again.
    stats_name = "stats.json"
    if stats:
        read_stats(stats)  # validate before copying
        tmp = os.path.join(out, stats_name + ".tmp")
        shutil.copyfile(stats, tmp)
        os.replace(tmp, os.path.join(out, stats_name))
    else:
        try:
            _write_stats_of(out, os.path.join(out, stats_name),
                            _iter_shard_samples(out, splits[split], set(HUMAN_SOURCES)), split)
            stats = stats_name
        except ValueError as e:
            print(f"warning: no normalisation stats written: {e}")
    keep = {k: v for k, v in (manifest or {}).items() if k in ("episodes",)}
    records.write_manifest(out, splits, image_size=image_size, stats=stats_name if stats else None,
                           tokenizer=tok, extra=keep, instructions={sp: sorted(t) for sp, t in texts.items()},
                           framing=framing)
    return n_eps, n_samples


def _ensure_tokenizer(out: str, tokenizer: str | None, manifest: dict | None, texts: dict) -> str:
    name = "tokenizer"
    dst = os.path.join(out, name)
    if tokenizer:
        if os.path.abspath(tokenizer) != os.path.abspath(dst):
            shutil.copytree(tokenizer, dst, dirs_exist_ok=True)
        return name
    if manifest and manifest.get("tokenizer") and os.path.isdir(os.path.join(out, manifest["tokenizer"])):
        return manifest["tokenizer"]
    # No tokenizer given: a word-level one over the instructions, so the dataset is self-contained (real runs
    # use the PaliGemma tokenizer through cfg.data.tokenizer).
    from wh0_jax.tokenizer import build_word_tokenizer, words_of

    words = set()
    for split_texts in texts.values():
        for text in split_texts:
            words |= set(words_of(text))
    build_word_tokenizer(sorted(words), dst)
    return name


def iter_samples(data_dir: str, split: str = "train", sources=None, batch: int = 256):
    """Unnormalised samples (no image decode) of a dataset's split: iterator of (source, decoded dict)."""
    m = records.read_manifest(data_dir)
    if split not in m["splits"]:
        raise KeyError(f"{os.path.join(data_dir, records.MANIFEST)}: no split {split!r}")
    yield from _iter_shard_samples(data_dir, m["splits"][split], sources, batch)


def _iter_shard_samples(data_dir: str, shards: list[dict], sources=None, batch: int = 256):
    for sh in shards:
        if sources is not None and sh["source"] not in sources:
            continue
        path = os.path.join(data_dir, sh["path"])
        reader = records.open_reader(path)
        for start in range(0, sh["count"], batch):
            idx = list(range(start, min(start + batch, sh["count"])))
            for i, raw in zip(idx, reader.read(idx)):
                yield sh["source"], records.decode_sample(raw, f"{path}: record {i}")


def compute_dataset_stats(data_dir: str, split: str = "train", sources=HUMAN_SOURCES, out: str | None = None):
    """Normalisation stats from a dataset's `sources` samples (no image decode), written to `out` or to the
    dataset's stats.json (and the manifest). -> (stats, counts)."""
    samples = iter_samples(data_dir, split, set(sources))
    if out:
        return _write_stats_of(data_dir, out, samples, split, sources)
    stats, counts = _write_stats_of(data_dir, os.path.join(data_dir, "stats.json"), samples, split, sources)
    m = records.read_manifest(data_dir)
    if m.get("stats") != "stats.json":
        m["stats"] = "stats.json"
        tmp = os.path.join(data_dir, records.MANIFEST + ".tmp")
        with open(tmp, "w") as f:
            json.dump(m, f, indent=1)
        os.replace(tmp, os.path.join(data_dir, records.MANIFEST))
    return stats, counts


def _write_stats_of(data_dir: str, path: str, samples, split: str, sources=HUMAN_SOURCES):
    """The stats of `samples` ((source, sample) pairs of split) written to path -> (stats, counts)."""
    acc = StatsAccumulator()
    for _, s in samples:
        acc.add(s)
    counts = acc.counts()
    if not any(counts["action"][h] for h in HANDS):
        raise ValueError(f"{data_dir}: split {split!r} has no valid {list(sources)} samples to compute stats "
                         f"from; pass VITRA's statistics file (--stats) or convert WM-H data first")
    extra = {"dataset_name": f"{os.path.basename(os.path.normpath(data_dir))}_{'_'.join(sources)}",
             "num_samples": counts}
    stats = acc.result()
    write_stats(path, stats, extra)
    return stats, counts
