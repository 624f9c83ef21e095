"""msgpack with numpy arrays, in openpi-client's layout ({"__ndarray__": True, "data", "dtype", "shape"})."""
from __future__ import annotations

import functools

import msgpack
import numpy as np


def _encode(obj):
    if isinstance(obj, (np.ndarray, np.generic)):
        if obj.dtype.kind in "VOc":
            raise TypeError(f"wire: arrays of dtype {obj.dtype} cannot be sent")
        if isinstance(obj, np.generic):
            return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    return obj


def _decode(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"]).copy()
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


pack = functools.partial(msgpack.packb, default=_encode)
unpack = functools.partial(msgpack.unpackb, object_hook=_decode)
