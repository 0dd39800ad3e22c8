"""Image decoding with the size checked from the header first (no decompression bombs).

JPEG and PNG only, 8- or 16-bit, grey, RGB or RGBA (alpha is dropped, and said so).
"""

import struct
from dataclasses import dataclass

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


@dataclass(frozen=True)
class EncodedImage:
    """A JPEG or PNG whose header passed :func:`read_header`, not decoded yet (``height`` x
    ``width`` pixels; ``field`` and ``view`` name it in errors)."""

    data: bytes
    field: str
    view: int | None
    kind: str
    height: int
    width: int

    @property
    def may_have_alpha(self) -> bool:
        """Whether decoding may find an alpha channel (and so warn that it is dropped): a PNG of
        colour type 4 or 6, or with a ``tRNS`` chunk before its image data. A JPEG never has one."""
        if self.kind != "png":
            return False
        if self.data[25] in (4, 6):
            return True
        position = 8
        while position + 8 <= len(self.data):
            length = struct.unpack(">I", self.data[position : position + 4])[0]
            chunk = self.data[position + 4 : position + 8]
            if chunk == b"tRNS":
                return True
            if chunk == b"IDAT":
                return False
            position += 12 + length
        return False


def read_header(data: bytes, field: str, view: int | None, max_pixels: int) -> EncodedImage:
    """Check what the header alone can tell (format, size, truncation) without decompressing.

    Raises MalformedImage, UnsupportedImage or ImageTooLarge naming ``field`` (and ``view``).
    """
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
    return EncodedImage(data, field, view, kind, height, width)


def decode(encoded: EncodedImage) -> tuple[np.ndarray, list[str]]:
    """Decode to an RGB [h, w, 3] (or grey [h, w]) uint8/uint16 array; returns (image, warnings)."""
    field, view, kind = encoded.field, encoded.view, encoded.kind
    image = cv2.imdecode(np.frombuffer(encoded.data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None or image.shape[:2] != (encoded.height, encoded.width):
        raise MalformedImage(field, f"corrupt {kind.upper()}: could not be decoded", view)
    warnings = []
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
        warnings.append(f"{field if view is None else f'{field}[{view}]'}: alpha channel ignored")
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image, warnings


def decode_image(
    data: bytes, field: str, view: int | None, max_pixels: int
) -> tuple[np.ndarray, list[str]]:
    """:func:`read_header` then :func:`decode`: (image, warnings)."""
    return decode(read_header(data, field, view, max_pixels))
