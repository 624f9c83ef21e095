"""The `.wh0` policy artifact: one uncompressed zip holding everything the robot PC needs (NumPy + stdlib only).

Members:
    manifest.json      format and version, input/output shapes and dtypes, platforms, params index, sha256 of every
                       other member and one hash over them all
    sample.jaxexport   `jax.export`-serialized sample(params, obs, key) (StableHLO, symbolic batch)
    params.bin         the params' leaves, raw little-endian C-order bytes, 64-byte aligned (stored, so memory-mapped)
    stats.json         normalisation stats, VITRA format (identity when the run had none)
    config.json        the run's Config
    tokenizer/*        the tokenizer directory the prompts were tokenised with in training

Params are stored beside the function and passed in as arguments rather than closed over: closed-over params would
be StableHLO constants, and a 3B model's 12 GB cannot go through the 2 GB serialization limit; as arguments they are
memory-mapped from the zip, put on the device once, and the same function serves every checkpoint of a config.
"""
from __future__ import annotations

import hashlib
import json
import mmap
import os
import struct
import tempfile
import zipfile

import numpy as np

from wh0_jax.errors import Wh0Error

FORMAT = "wh0-policy"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
FUNCTION = "sample.jaxexport"
FUNCTION_FUSED = "sample_cuda_fused.jaxexport"  # optional: the same function with fused CUDA kernels (manifest "fused")
PARAMS = "params.bin"
STATS = "stats.json"
CONFIG = "config.json"
TOKENIZER = "tokenizer/"
_ALIGN = 64
_CHUNK = 1 << 24


class ArtifactError(Wh0Error, ValueError):
    """An artifact that cannot be used (missing member, another format version, hash mismatch); names the file."""


def dtype_of(name: str) -> np.dtype:
    """np.dtype from its name, including bfloat16 (ml_dtypes, which jax ships)."""
    if name == "bfloat16":
        import ml_dtypes

        return np.dtype(ml_dtypes.bfloat16)
    return np.dtype(name)


def _sha256_file(f, size: int) -> str:
    h = hashlib.sha256()
    left = size
    while left:
        b = f.read(min(_CHUNK, left))
        if not b:
            break
        h.update(b)
        left -= len(b)
    return h.hexdigest()


def total_hash(files: dict[str, str]) -> str:
    """One sha256 over the sorted (member name, member sha256) pairs."""
    h = hashlib.sha256()
    for name in sorted(files):
        h.update(f"{name}\0{files[name]}\n".encode())
    return h.hexdigest()


def write(path: str, members: dict[str, bytes], params: list[np.ndarray], manifest: dict) -> str:
    """Writes the artifact atomically (temp file in the same folder, then rename); returns path.

    members: name -> bytes (everything but the params and the manifest); params: leaves in the function's order.
    The manifest gets "params" (index), "files" (sha256 per member) and "hash" filled in.
    """
    folder = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(folder, exist_ok=True)
    index, offset = [], 0
    for leaf in params:
        offset = -(-offset // _ALIGN) * _ALIGN
        index.append({"offset": offset, "shape": list(leaf.shape), "dtype": str(leaf.dtype)})
        offset += leaf.nbytes
    files = {name: hashlib.sha256(data).hexdigest() for name, data in members.items()}
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".wh0.tmp")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for name, data in members.items():
                zf.writestr(name, data)
            h = hashlib.sha256()
            info = zipfile.ZipInfo(PARAMS, date_time=(2020, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            info.file_size = offset
            with zf.open(info, "w", force_zip64=True) as f:
                pos = 0
                for entry, leaf in zip(index, params):
                    pad = b"\0" * (entry["offset"] - pos)
                    data = np.ascontiguousarray(leaf).astype(leaf.dtype.newbyteorder("<"), copy=False).tobytes()
                    for part in (pad, data):
                        f.write(part)
                        h.update(part)
                    pos = entry["offset"] + leaf.nbytes
            files[PARAMS] = h.hexdigest()
            manifest = dict(manifest, params=index, files=files, hash=total_hash(files))
            zf.writestr(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True))
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return path


class Reader:
    """Read access to an artifact: manifest, members as bytes, params as arrays memory-mapped from the zip."""

    def __init__(self, path: str):
        self.path = path
        if not os.path.isfile(path):
            raise ArtifactError(f"{path}: no such artifact file")
        try:
            self._zip = zipfile.ZipFile(path)
        except zipfile.BadZipFile as e:
            raise ArtifactError(f"{path}: not a {FORMAT} artifact (not a zip file: {e})") from e
        self.names = set(self._zip.namelist())
        if MANIFEST not in self.names:
            raise ArtifactError(f"{path}: not a {FORMAT} artifact (no {MANIFEST})")
        try:
            self.manifest = json.loads(self._zip.read(MANIFEST))
        except (json.JSONDecodeError, zipfile.BadZipFile, OSError) as e:
            raise ArtifactError(f"{path}: {MANIFEST} is unreadable: {e}") from e
        fmt, ver = self.manifest.get("format"), self.manifest.get("format_version")
        if fmt != FORMAT:
            raise ArtifactError(f"{path}: {MANIFEST} 'format' is {fmt!r}, expected {FORMAT!r}")
        if ver != FORMAT_VERSION:
            raise ArtifactError(f"{path}: {MANIFEST} 'format_version' is {ver!r}; this wh0_jax reads version "
                                f"{FORMAT_VERSION} (re-export the policy with this version)")
        for name in self.manifest.get("files", {}):
            if name not in self.names:
                raise ArtifactError(f"{path}: member {name!r} listed in {MANIFEST} is missing")
        self._file = open(path, "rb")
        self._mmap = None

    def read(self, name: str) -> bytes:
        if name not in self.names:
            raise ArtifactError(f"{self.path}: member {name!r} is missing")
        return self._zip.read(name)

    def verify(self) -> None:
        """Recomputes the sha256 of every member and the total hash; raises ArtifactError naming a mismatch."""
        files = self.manifest.get("files", {})
        for name, want in files.items():
            with self._zip.open(name) as f:
                got = _sha256_file(f, self._zip.getinfo(name).file_size)
            if got != want:
                raise ArtifactError(f"{self.path}: member {name!r} has sha256 {got[:12]}..., the manifest says "
                                    f"{want[:12]}... (corrupt or modified artifact)")
        if total_hash(files) != self.manifest.get("hash"):
            raise ArtifactError(f"{self.path}: {MANIFEST} 'hash' does not match its member hashes")

    def _data_offset(self, name: str) -> int:
        info = self._zip.getinfo(name)
        if info.compress_type != zipfile.ZIP_STORED:
            raise ArtifactError(f"{self.path}: member {name!r} is compressed; params must be stored")
        self._file.seek(info.header_offset)
        head = self._file.read(30)
        if head[:4] != b"PK\x03\x04":
            raise ArtifactError(f"{self.path}: member {name!r} has a bad local header")
        n_name, n_extra = struct.unpack("<HH", head[26:30])
        return info.header_offset + 30 + n_name + n_extra

    def params(self) -> list[np.ndarray]:
        """The params' leaves (read-only views of the memory-mapped zip), in the function's argument order."""
        index = self.manifest.get("params")
        if not isinstance(index, list):
            raise ArtifactError(f"{self.path}: {MANIFEST} has no 'params' index")
        base = self._data_offset(PARAMS)
        size = self._zip.getinfo(PARAMS).file_size
        if self._mmap is None:
            self._mmap = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        out = []
        for i, e in enumerate(index):
            dt = dtype_of(e["dtype"]).newbyteorder("<")
            n = int(np.prod(e["shape"], dtype=np.int64))
            if e["offset"] + n * dt.itemsize > size:
                raise ArtifactError(f"{self.path}: params leaf {i} ({e['shape']} {e['dtype']}) runs past the end "
                                    f"of {PARAMS} (truncated artifact)")
            out.append(np.frombuffer(self._mmap, dt, n, base + e["offset"]).reshape(e["shape"]))
        return out

    def tokenizer_files(self) -> dict[str, bytes]:
        return {n[len(TOKENIZER):]: self._zip.read(n) for n in sorted(self.names)
                if n.startswith(TOKENIZER) and not n.endswith("/")}

    def close(self) -> None:
        self._zip.close()
        # The mmap stays open while arrays view it; it closes when they are gone.
        self._file.close()
