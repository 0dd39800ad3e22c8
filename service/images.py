"""Image decoding with the size checked from the header first (no decompression bombs).

JPEG and PNG only, 8- or 16-bit, grey, RGB or RGBA (alpha is dropped, and said so).
"""

import struct

import cv2
import numpy as np

from mvs2d_contract import InputError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


class MalformedImage(InputError):
    """Corrupt, truncated or empty image data (HTTP 400)."""


class UnsupportedImage(InputError):
    """Not a JPEG or PNG (HTTP 415)."""


class ImageTooLarge(InputError):
    """More pixels than allowed (HTTP 413)."""


def image_size(data: bytes, field: str, view: int | None) -> tuple[str, int, int]:
    """(format, height, width) from the header alone."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise MalformedImage(field, "truncated PNG header", view)
        width, height = struct.unpack(">II", data[16:24])
        return "png", height, width
    if data.startswith(b"\xff\xd8"):
        return ("jpeg", *_jpeg_size(data, field, view))
    raise UnsupportedImage(field, "not a JPEG or PNG file", view)


def _jpeg_size(data: bytes, field: str, view: int | None) -> tuple[int, int]:
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise MalformedImage(field, "corrupt JPEG (bad marker)", view)
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        length = struct.unpack(">H", data[position + 2 : position + 4])[0]
        if marker in _JPEG_SOF:
            if position + 9 > len(data):
                break
            height, width = struct.unpack(">HH", data[position + 5 : position + 9])
            return height, width
        position += 2 + length
    raise MalformedImage(field, "truncated or corrupt JPEG (no frame header)", view)


def decode_image(
    data: bytes, field: str, view: int | None, max_pixels: int
) -> tuple[np.ndarray, list[str]]:
    """Decode to an RGB [h, w, 3] (or grey [h, w]) uint8/uint16 array; returns (image, warnings)."""
    if not data:
        raise MalformedImage(field, "empty image", view)
    kind, height, width = image_size(data, field, view)
    if height * width > max_pixels:
        raise ImageTooLarge(
            field, f"{width}x{height} is {height * width} pixels; at most {max_pixels}", view
        )
    if height == 0 or width == 0:
        raise MalformedImage(field, f"{kind.upper()} header says {width}x{height}", view)
    if kind == "jpeg" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise MalformedImage(field, "truncated JPEG (no end-of-image marker)", view)
    if kind == "png" and b"IEND" not in data[-12:]:
        raise MalformedImage(field, "truncated PNG (no IEND chunk)", view)
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.shape[:2] != (height, width):
        raise MalformedImage(field, f"corrupt {kind.upper()}: could not be decoded", view)
    warnings = []
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        warnings.append(f"{field if view is None else f'{field}[{view}]'}: alpha channel ignored")
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image, warnings
