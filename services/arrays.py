"""numpy arrays <-> pointsss.rpc.v1.Array (raw little-endian bytes with shape)."""

from __future__ import annotations

import math

import numpy as np

from pointsss.errors import InputError

from ._rpc import common_pb2

_ALLOWED = {"<f8", "<f4", "<i4", "<i8", "|u1"}


def to_message(array: np.ndarray, dtype: str | None = None) -> "common_pb2.Array":
    a = np.asarray(array)
    if dtype is not None:
        a = a.astype(np.dtype(dtype), copy=False)
    a = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    return common_pb2.Array(dtype=a.dtype.str, shape=list(a.shape), data=a.tobytes())


def from_message(msg: "common_pb2.Array", name: str, *, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Decode ``msg`` and check it against ``dtype`` and ``shape`` (None = any)."""
    if msg.dtype not in _ALLOWED:
        raise InputError(f"{name}: dtype {msg.dtype!r} is not supported; send one of {sorted(_ALLOWED)}")
    got_shape = tuple(int(s) for s in msg.shape)
    if len(got_shape) != len(shape) or any(w is not None and w != g for w, g in zip(shape, got_shape)):
        want = "x".join("M" if s is None else str(s) for s in shape)
        raise InputError(f"{name}: shape {got_shape} does not match ({want})")
    dt = np.dtype(msg.dtype)
    count = math.prod(got_shape)  # Python ints: a hostile shape cannot wrap around to match the data
    if len(msg.data) != count * dt.itemsize:
        raise InputError(f"{name}: {len(msg.data)} bytes do not hold shape {got_shape} of {msg.dtype}")
    a = np.frombuffer(msg.data, dtype=dt).reshape(got_shape)
    return a.astype(np.dtype(dtype), copy=False)
