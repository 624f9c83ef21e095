"""Shards: ArrayRecord files of one record per sample, their writer, and the dataset manifest.

A record is self-contained (its frame as JPEG at the training resolution plus its state / action chunk), so
reading a sample is one random access that touches no neighbour. Layout:

    b"WH0S" | uint32 header length | header (JSON) | payload

The header holds episode_id, t, source, instruction, fov, meta, the hands present and byte ranges into the
payload: the JPEG and, for the present hands only, state [nh*51] float32, state_ok [nh] uint8,
actions [chunk, nh*51] float32, valid [chunk, nh] uint8. `decode_sample` expands them back to the 212 / 192
layout exactly (masks in VITRA's space are per hand, so nothing is lost).
"""
from __future__ import annotations

import json
import os
import struct

import numpy as np

from wh0_jax import framing as framing_lib
from wh0_jax.errors import Wh0Error
from wh0_jax.types import ACTION_DIM, HAND_DIM, HANDS, STATE_DIM, hand_slice

MAGIC = b"WH0S"
MANIFEST = "manifest.json"
INSTRUCTIONS = "instructions.json"
FORMAT = "wh0-shards"
VERSION = 1
WRITER_OPTIONS = "group_size:1,uncompressed"  # one record per chunk: O(1) random access; JPEG is compressed
READER_OPTIONS = "readahead_buffer_size:0"
HEADER_FIELDS = ("episode_id", "t", "source", "instruction", "fov", "hands", "chunk", "image", "arrays")
ARRAY_FIELDS = ("state", "state_ok", "actions", "valid")


class BadRecordError(Wh0Error, ValueError):
    """A corrupt record or a missing field; the message names the shard file and record index."""


def encode_sample(sample: dict, image_jpeg: bytes, *, episode_id: str, t: int, source: str, instruction: str,
                  meta: dict | None = None) -> bytes:
    """One record from a make_sample output (unnormalised) and the frame's JPEG bytes."""
    chunk = sample["actions"].shape[0]
    hands = []
    for h in HANDS:
        s = hand_slice(h)
        if sample["state_mask"][s].any() or sample["action_mask"][:, s].any():
            hands.append(h)
    rest_s = np.ones(STATE_DIM, bool)
    rest_a = np.ones(ACTION_DIM, bool)
    for h in hands:
        rest_s[hand_slice(h)] = False
        rest_a[hand_slice(h)] = False
    if sample["state_mask"][rest_s].any() or sample["action_mask"][:, rest_a].any():
        raise ValueError(f"episode {episode_id} frame {t}: mask outside the hands' dims cannot be stored")
    state = np.zeros((0,), "<f4")
    state_ok = np.zeros((0,), np.uint8)
    actions = np.zeros((chunk, 0), "<f4")
    valid = np.zeros((chunk, 0), np.uint8)
    if hands:
        state = np.concatenate([sample["state"][hand_slice(h)] for h in hands]).astype("<f4")
        state_ok = np.array([sample["state_mask"][hand_slice(h)][0] > 0 for h in hands], np.uint8)
        actions = np.concatenate([sample["actions"][:, hand_slice(h)] for h in hands], axis=1).astype("<f4")
        valid = np.stack([sample["action_mask"][:, hand_slice(h)][:, 0] > 0 for h in hands], 1).astype(np.uint8)
    parts, arrays, off = [image_jpeg], {}, len(image_jpeg)
    for name, a in (("state", state), ("state_ok", state_ok), ("actions", actions), ("valid", valid)):
        b = np.ascontiguousarray(a).tobytes()
        arrays[name] = [off, len(b)]
        parts.append(b)
        off += len(b)
    header = {"episode_id": str(episode_id), "t": int(t), "source": source, "instruction": instruction,
              "fov": [float(x) for x in sample["fov"]], "hands": hands, "chunk": int(chunk),
              "image": [0, len(image_jpeg)], "arrays": arrays, "meta": meta or {}}
    hb = json.dumps(header, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(hb)) + hb + b"".join(parts)


def parse_record(raw: bytes, where: str) -> tuple[dict, memoryview]:
    """Header and payload view of a record; raises BadRecordError naming `where` ("shard: record i")."""
    if len(raw) < 8 or raw[:4] != MAGIC:
        raise BadRecordError(f"{where}: not a wh0 sample record (bad magic)")
    (n,) = struct.unpack_from("<I", raw, 4)
    try:
        header = json.loads(bytes(raw[8:8 + n]))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BadRecordError(f"{where}: corrupt header: {e}") from e
    for k in HEADER_FIELDS:
        if k not in header:
            raise BadRecordError(f"{where}: missing field {k!r}")
    payload = memoryview(raw)[8 + n:]
    ends = [header["image"][0] + header["image"][1]]
    for k in ARRAY_FIELDS:
        if k not in header["arrays"]:
            raise BadRecordError(f"{where}: missing field {k!r}")
        ends.append(sum(header["arrays"][k]))
    if max(ends) > len(payload):
        raise BadRecordError(f"{where}: truncated payload ({len(payload)} bytes, needs {max(ends)})")
    return header, payload


def record_arrays(header: dict, payload: memoryview, where: str) -> dict:
    """The packed arrays of a parsed record: state [nh*51], state_ok [nh], actions [chunk, nh*51], valid."""
    nh, chunk = len(header["hands"]), header["chunk"]
    shapes = {"state": ((nh * HAND_DIM,), "<f4"), "state_ok": ((nh,), np.uint8),
              "actions": ((chunk, nh * HAND_DIM), "<f4"), "valid": ((chunk, nh), np.uint8)}
    out = {}
    for k, (shape, dt) in shapes.items():
        off, size = header["arrays"][k]
        a = np.frombuffer(payload[off:off + size], dtype=dt)
        if a.size != int(np.prod(shape)):
            raise BadRecordError(f"{where}: field {k!r} has {a.size} values, expected shape {shape}")
        out[k] = a.reshape(shape)
    return out


def image_bytes(header: dict, payload: memoryview) -> memoryview:
    off, size = header["image"]
    return payload[off:off + size]


def expand_into(header: dict, arrays: dict, state, state_mask, actions, action_mask) -> None:
    """Writes a record's packed arrays into zeroed full-width rows: [212], [212], [chunk, 192], [chunk, 192]."""
    for i, h in enumerate(header["hands"]):
        s = hand_slice(h)
        p = slice(i * HAND_DIM, (i + 1) * HAND_DIM)
        state[s] = arrays["state"][p]
        state_mask[s] = arrays["state_ok"][i]
        actions[:, s] = arrays["actions"][:, p]
        action_mask[:, s] = arrays["valid"][:, i:i + 1]


def decode_sample(raw: bytes, where: str = "record") -> dict:
    """A record -> dict of state [212], state_mask, actions [chunk, 192], action_mask, fov [2], image_jpeg, header."""
    header, payload = parse_record(raw, where)
    arrays = record_arrays(header, payload, where)
    chunk = header["chunk"]
    out = {"state": np.zeros(STATE_DIM, np.float32), "state_mask": np.zeros(STATE_DIM, np.float32),
           "actions": np.zeros((chunk, ACTION_DIM), np.float32),
           "action_mask": np.zeros((chunk, ACTION_DIM), np.float32)}
    expand_into(header, arrays, out["state"], out["state_mask"], out["actions"], out["action_mask"])
    out["fov"] = np.asarray(header["fov"], np.float32)
    out["image_jpeg"] = bytes(image_bytes(header, payload))
    out["header"] = header
    return out


class ShardWriter:
    """Writes records of one (split, source) to numbered shards; each is written under a temp name and renamed
    when complete, so a crash never leaves a half shard under a shard's name."""

    def __init__(self, out_dir: str, split: str, source: str, shard_size: int = 4096, first_index: int = 0):
        self.out_dir, self.split, self.source, self.shard_size = out_dir, split, source, shard_size
        self.first_index = first_index  # shard numbering continues after a dataset's existing shards
        os.makedirs(out_dir, exist_ok=True)
        self.shards: list[dict] = []
        self._writer = None
        self._count = 0
        self._episodes: set[str] = set()
        self._instructions: set[str] = set()

    def _open(self):
        from array_record.python.array_record_module import ArrayRecordWriter

        name = f"{self.split}-{self.source}-{self.first_index + len(self.shards):05d}.array_record"
        self._name = name
        self._tmp = os.path.join(self.out_dir, f".{name}.tmp")
        self._writer = ArrayRecordWriter(self._tmp, WRITER_OPTIONS)
        self._count = 0
        self._episodes = set()
        self._instructions = set()

    def write(self, record: bytes, episode_id: str | None = None) -> None:
        if self._writer is None:
            self._open()
        header, _ = parse_record(record, f"{self._name}: record {self._count}")
        self._writer.write(record)
        self._count += 1
        self._instructions.add(header["instruction"])
        if episode_id is not None:
            self._episodes.add(episode_id)
        if self._count >= self.shard_size:
            self._finish()

    def _finish(self):
        if self._writer is None:
            return
        self._writer.close()
        os.replace(self._tmp, os.path.join(self.out_dir, self._name))
        self.shards.append({"path": self._name, "source": self.source, "count": self._count,
                            "episodes": len(self._episodes), "instructions": sorted(self._instructions)})
        self._writer = None

    def close(self) -> list[dict]:
        """Finishes the open shard; returns the manifest entries of all shards written."""
        self._finish()
        return self.shards

    def abort(self) -> None:
        """Removes every shard this writer wrote (finished or not): a failed conversion leaves none behind."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None
            if os.path.exists(self._tmp):
                os.remove(self._tmp)
        for sh in self.shards:
            path = os.path.join(self.out_dir, sh["path"])
            if os.path.exists(path):
                os.remove(path)
        self.shards = []


def framing_of(manifest: dict) -> str:
    """The framing a dataset's images and FoVs hold (wh0_jax.framing); manifests without the field hold the
    centre crop, the only framing before the field existed."""
    return framing_lib.check(manifest.get("framing"), f"{MANIFEST}: field 'framing'")


def write_manifest(out_dir: str, splits: dict[str, list[dict]], *, image_size: int, stats: str | None,
                   tokenizer: str | None, extra: dict | None = None, instructions: dict | None = None,
                   framing: str = "center_crop") -> str:
    """Writes manifest.json (shards, counts per split and source, stats and tokenizer paths, the images' framing)
    atomically.

    The shards' instruction lists go to instructions.json ({split: sorted texts}), which the loader tokenises
    once up front; `instructions` adds texts of shards written earlier ({split: texts}).
    """
    counts = {sp: {} for sp in splits}
    texts = {sp: set((instructions or {}).get(sp, ())) for sp in splits}
    clean = {}
    for sp, shards in splits.items():
        clean[sp] = []
        for s in shards:
            counts[sp][s["source"]] = counts[sp].get(s["source"], 0) + s["count"]
            texts[sp] |= set(s.get("instructions", ()))
            clean[sp].append({k: v for k, v in s.items() if k != "instructions"})
    inst = os.path.join(out_dir, INSTRUCTIONS)
    with open(inst + ".tmp", "w") as f:
        json.dump({sp: sorted(t) for sp, t in texts.items()}, f)
    os.replace(inst + ".tmp", inst)
    m = {"format": FORMAT, "version": VERSION, "image_size": int(image_size), "framing": framing, "stats": stats,
         "tokenizer": tokenizer, "instructions": INSTRUCTIONS, "splits": clean, "counts": counts, **(extra or {})}
    path = os.path.join(out_dir, MANIFEST)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(m, f, indent=1)
    os.replace(tmp, path)
    return path


def read_manifest(data_dir: str) -> dict:
    path = os.path.join(data_dir, MANIFEST)
    try:
        with open(path) as f:
            m = json.load(f)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"{path}: no dataset manifest (build one with `wh0 data demo --out "
                                f"{data_dir}` or `wh0 data convert-wmh`)") from e
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: corrupt manifest: {e}") from e
    for k in ("format", "splits", "image_size"):
        if k not in m:
            raise KeyError(f"{path}: missing field {k!r}")
    if m["format"] != FORMAT:
        raise ValueError(f"{path}: format {m['format']!r}, expected {FORMAT!r}")
    return m


def open_reader(path: str):
    from array_record.python.array_record_module import ArrayRecordReader

    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: shard listed in the manifest is missing")
    return ArrayRecordReader(path, READER_OPTIONS)
