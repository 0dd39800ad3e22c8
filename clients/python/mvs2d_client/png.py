"""Minimal PNG writing (8-bit grey/RGB, 16-bit grey) with numpy and zlib: no image library."""

import struct
import zlib

import numpy as np


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of [h, w] uint8/uint16 or [h, w, 3] uint8."""
    array = np.asarray(image)
    if array.dtype == np.uint16 and array.ndim == 2:
        depth, colour, rows = 16, 0, array.astype(">u2")
    elif array.dtype == np.uint8 and array.ndim == 2:
        depth, colour, rows = 8, 0, array
    elif array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3:
        depth, colour, rows = 8, 2, array
    else:
        raise ValueError(f"cannot write {array.dtype} {list(array.shape)} as PNG")
    height, width = array.shape[:2]
    raw = np.ascontiguousarray(rows).reshape(height, -1).view(np.uint8)
    filtered = np.concatenate([np.zeros((height, 1), np.uint8), raw], axis=1)  # filter type 0
    header = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", header)
        + _chunk(b"IDAT", zlib.compress(filtered.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )
