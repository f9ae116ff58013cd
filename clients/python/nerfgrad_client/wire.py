"""The wire contract's encodings, public: float32 byte arrays, Vec3 and RmpParams messages.

The server (nerfgrad.api.grpc) imports this module and :mod:`nerfgrad_client.proto` (the
generated stubs), so the byte layout stated in geometry.proto (little-endian float32, row-major)
is written down exactly once, and a change to it is a change to this package's public API.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .proto import geometry_pb2 as pb

F32 = np.dtype("<f4")

#: The trailing-metadata keys of the contract (geometry.proto's error model): an UNAVAILABLE
#: from a full queue carries the server's retry hint in milliseconds, an INTERNAL error the id of
#: its log line, an INVALID_ARGUMENT (and other refusals of one field) the field it names, and a
#: query answer its scene version.
RETRY_AFTER_KEY = "retry-after-ms"
REQUEST_ID_KEY = "request-id"
FIELD_KEY = "field"
VERSION_KEY = "scene-version"


class WireError(ValueError):
    """A field whose bytes cannot be the array it claims to be (length not a whole number of rows)."""


def encode_f32(array: Any, cols: int | None = None, name: str = "array") -> bytes:
    """Bytes of ``array`` as little-endian float32, row-major.

    With ``cols``, the array must have shape (N, cols); a single row of shape (cols,) is taken as
    N = 1. Checked here because once flattened to bytes a wrong shape would read as another one.
    """
    a = np.ascontiguousarray(array, dtype=F32)
    if cols is not None:
        if a.shape == (cols,):
            a = a.reshape(1, cols)
        if a.ndim != 2 or a.shape[1] != cols:
            raise WireError(f"{name} must have shape (N, {cols}), got {a.shape}")
    return a.tobytes()


def decode_f32(data: bytes, cols: int | None = None, name: str = "array") -> np.ndarray:
    """The float32 array in ``data``: shape (N, cols), or (N,) when ``cols`` is None.

    Returns a read-only view of the message's buffer (no copy).
    """
    if len(data) % F32.itemsize:
        raise WireError(f"{name}: {len(data)} bytes is not a whole number of float32 values")
    a = np.frombuffer(data, dtype=F32)
    if cols is None:
        return a
    if a.size % cols:
        raise WireError(f"{name}: {a.size} float32 values is not a whole number of rows of {cols} "
                        f"(expected shape (N, {cols}), {4 * cols} bytes per row)")
    return a.reshape(-1, cols)


def vec3(v: Any) -> pb.Vec3:
    """A Vec3 message from any 3 numbers (a Plan tick makes three: a flat triple skips numpy)."""
    if isinstance(v, np.ndarray) and v.size == 3 and v.dtype.kind == "f":
        x, y, z = v.reshape(-1).tolist()
        return pb.Vec3(x=x, y=y, z=z)
    if isinstance(v, (list, tuple)) and len(v) == 3 and all(type(c) is float for c in v):
        return pb.Vec3(x=v[0], y=v[1], z=v[2])
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,):
        raise WireError(f"expected 3 numbers, got shape {np.shape(v)}")
    return pb.Vec3(x=float(a[0]), y=float(a[1]), z=float(a[2]))


def from_vec3(m: pb.Vec3) -> np.ndarray:
    return np.array((m.x, m.y, m.z), dtype=np.float64)


#: The RmpParams fields of the contract, in proto order.
RMP_PARAM_NAMES: tuple[str, ...] = tuple(f.name for f in pb.RmpParams.DESCRIPTOR.fields)


def params_message(params: Mapping[str, float] | None) -> pb.RmpParams | None:
    """An RmpParams message holding exactly the given overrides (None for none).

    Unknown names raise WireError here rather than being dropped silently.
    """
    if not params:
        return None
    unknown = sorted(set(params) - set(RMP_PARAM_NAMES))
    if unknown:
        raise WireError(f"unknown RMP parameter(s) {unknown}; known: {list(RMP_PARAM_NAMES)}")
    return pb.RmpParams(**{k: float(v) for k, v in params.items()})


def params_dict(m: pb.RmpParams | None) -> dict[str, float]:
    """The fields that are set in an RmpParams message (proto3 optional: presence is explicit)."""
    if m is None:
        return {}
    return {f.name: float(v) for f, v in m.ListFields()}
