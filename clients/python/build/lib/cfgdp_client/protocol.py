"""The wire format of `cfgdp serve` (docs/serving.md, "The array record"), the client's copy:
msgpack maps in binary websocket frames, numpy arrays as a documented record. The server's
copy is cfgdp_jax/serving/protocol.py; a test of the main repository sends the same messages
through both and compares the bytes.

An array is the map {"__ndarray__": true, "dtype": "<f4", "shape": [T_a, 7], "data": <bytes>}
(dtype: a little-endian numpy type string of ARRAY_DTYPES; data: the C-order bytes, exactly
prod(shape) * itemsize of them). numpy scalars travel as plain msgpack numbers.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

PROTOCOL = "cfgdp-serve/2"
TOKEN_ENV = "CFGDP_SERVE_TOKEN"  # the shared token, when token= is not given
DEFAULT_PORT = 8765
DEFAULT_MAX_MESSAGE_BYTES = 4 * 1024 * 1024
REQUESTS = ("info", "reset", "observe", "act")
ARRAY_DTYPES = ("|u1", "|i1", "<u2", "<i2", "<i4", "<i8", "<f2", "<f4", "<f8", "|b1")
MAX_NDIM = 8


class ProtocolError(ValueError):
    """A message that is not a valid cfgdp-serve message (the text says which part)."""


def _default(x: Any) -> Any:
    if isinstance(x, np.ndarray):
        a = np.ascontiguousarray(x)
        dtype = a.dtype.newbyteorder("<") if a.dtype.byteorder == ">" else a.dtype
        a = a.astype(dtype, copy=False)
        if a.dtype.str not in ARRAY_DTYPES:
            raise TypeError(f"array dtype {a.dtype} cannot be sent (one of {', '.join(ARRAY_DTYPES)})")
        return {"__ndarray__": True, "dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"cannot encode {type(x).__name__}")


def _decode_array(d: dict) -> Any:
    if d.get("__ndarray__") is not True:
        return d
    dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    if set(d) != {"__ndarray__", "dtype", "shape", "data"}:
        raise ProtocolError(f"array record: keys {sorted(map(str, d))}, expected __ndarray__, dtype, shape, data")
    if dtype not in ARRAY_DTYPES:
        raise ProtocolError(f"array record: dtype {dtype!r} not one of {', '.join(ARRAY_DTYPES)}")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise ProtocolError(f"array record: shape {shape!r} is not a list of <= {MAX_NDIM} sizes >= 0")
    if not isinstance(data, bytes):
        raise ProtocolError("array record: data is not bytes")
    np_dtype = np.dtype(dtype)
    n = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if n * np_dtype.itemsize != len(data):
        raise ProtocolError(f"array record: {len(data)} data bytes, shape {shape} of {dtype} needs "
                            f"{n * np_dtype.itemsize}")
    return np.frombuffer(data, np_dtype).reshape(shape)


def pack(msg: dict) -> bytes:
    """One message (a dict; numpy arrays anywhere inside) as msgpack bytes."""
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def unpack(data: bytes, *, max_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> dict:
    """The message of msgpack bytes; ProtocolError naming what is wrong (arrays are read-only)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError("expected a binary frame of msgpack, got a text frame")
    if len(data) > max_bytes:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, object_hook=_decode_array, strict_map_key=True,
                              use_list=True)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, ValueError, ...)
        raise ProtocolError(f"not a msgpack message ({type(e).__name__}: {e})") from None
    if not isinstance(msg, dict):
        raise ProtocolError(f"a message is a map, got {type(msg).__name__}")
    return msg
