"""Image decoding with the size checked from the header first (no decompression bombs).

JPEG and PNG only, 8- or 16-bit, grey, RGB or RGBA (alpha is dropped, and said so). A JPEG's
EXIF orientation is read from its header and not applied: the image is used as stored, and said
so (a PNG's rare ``eXIf`` chunk is not read).
"""

import struct
from collections.abc import Iterator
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


MIN_IMAGE_SIDE = 32
"""The least side (pixels) of an image the service takes: a smaller one holds less than one cell
of the network's coarsest features (stride 32), and its depth would be made up by the upsampling
to the working resolution."""


def small_image_problem(height: int, width: int) -> str | None:
    """Why an image of ``height`` x ``width`` pixels is too small to take, or None."""
    if min(height, width) < MIN_IMAGE_SIDE:
        return f"{width}x{height} image: each side must be at least {MIN_IMAGE_SIDE} pixels"
    return None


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


def _jpeg_segments(data: bytes, field: str, view: int | None) -> Iterator[tuple[int, int]]:
    """(marker, position of its length field) of each JPEG segment header up to the frame."""
    position = 2
    while position + 4 <= len(data):
        if data[position] != 0xFF:
            raise MalformedImage(field, "corrupt JPEG (bad marker)", view)
        marker = data[position + 1]
        if marker == 0xFF:  # fill byte
            position += 1
            continue
        yield marker, position + 2
        position += 2 + struct.unpack(">H", data[position + 2 : position + 4])[0]


def _jpeg_size(data: bytes, field: str, view: int | None) -> tuple[int, int]:
    for marker, at in _jpeg_segments(data, field, view):
        if marker in _JPEG_SOF:
            if at + 7 > len(data):
                break
            height, width = struct.unpack(">HH", data[at + 3 : at + 7])
            return height, width
    raise MalformedImage(field, "truncated or corrupt JPEG (no frame header)", view)


def jpeg_orientation(data: bytes, field: str, view: int | None) -> int:
    """The EXIF Orientation tag (1-8) of a JPEG's APP1 segment; 1 (as stored) where it has none."""
    for marker, at in _jpeg_segments(data, field, view):
        if marker in _JPEG_SOF:
            break
        if marker == 0xE1 and data[at + 2 : at + 8] == b"Exif\x00\x00":
            return _tiff_orientation(data[at + 8 : at + struct.unpack(">H", data[at : at + 2])[0]])
    return 1


def _tiff_orientation(tiff: bytes) -> int:
    """Orientation (tag 0x0112) in IFD0 of an EXIF block's TIFF structure; 1 if absent or
    unreadable (a damaged EXIF block does not stop the image)."""
    order = {b"II": "<", b"MM": ">"}.get(tiff[:2])
    if order is None or len(tiff) < 8:
        return 1
    ifd = struct.unpack(order + "I", tiff[4:8])[0]
    if ifd + 2 > len(tiff):
        return 1
    for entry in range(struct.unpack(order + "H", tiff[ifd : ifd + 2])[0]):
        at = ifd + 2 + 12 * entry
        if at + 12 > len(tiff):
            break
        tag, kind = struct.unpack(order + "HH", tiff[at : at + 4])
        if tag == 0x0112 and kind == 3:  # SHORT
            value = struct.unpack(order + "H", tiff[at + 8 : at + 10])[0]
            return value if 1 <= value <= 8 else 1
    return 1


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
    orientation: int = 1
    """A JPEG's EXIF Orientation (1: as stored; 2-8: a viewer would turn or mirror it)."""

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

    Raises MalformedImage, UnsupportedImage, ImageTooLarge or (a side under
    :data:`MIN_IMAGE_SIDE`) InputError naming ``field`` (and ``view``).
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
    small = small_image_problem(height, width)
    if small:
        raise InputError(field, small, view)
    orientation = jpeg_orientation(data, field, view) if kind == "jpeg" else 1
    return EncodedImage(data, field, view, kind, height, width, orientation)


ORIENTATIONS = {
    2: "mirrored left to right",
    3: "turned 180 degrees",
    4: "mirrored top to bottom",
    5: "mirrored and turned 90 degrees counter-clockwise",
    6: "turned 90 degrees clockwise",
    7: "mirrored and turned 90 degrees clockwise",
    8: "turned 90 degrees counter-clockwise",
}
"""What a viewer does to an image of each EXIF Orientation before showing it."""


def header_warnings(encoded: EncodedImage) -> list[str]:
    """What the service ignores in a header: an EXIF Orientation. The image is used as stored
    (as OpenCV's ``IMREAD_UNCHANGED`` decodes it), so the caller's intrinsics must be those of
    the stored pixels, and the depth comes back in them."""
    if encoded.orientation == 1:
        return []
    where = encoded.field if encoded.view is None else f"{encoded.field}[{encoded.view}]"
    return [
        f"{where}: EXIF orientation {encoded.orientation} (shown {ORIENTATIONS[encoded.orientation]}"
        f") ignored: the image is used as stored, {encoded.width}x{encoded.height}, and so are "
        "its intrinsics and its depth"
    ]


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
    encoded = read_header(data, field, view, max_pixels)
    image, warnings = decode(encoded)
    return image, header_warnings(encoded) + warnings
