"""Images and cameras in, network inputs at the working resolution out (numpy + OpenCV).

Every view is resized to the working resolution (area filter when shrinking, bilinear when
enlarging) and its own intrinsics are scaled per axis (row 0 by W'/w, row 1 by H'/h).
"""

import cv2
import numpy as np

from mvs2d_contract import InputError, scale_intrinsics
from mvs2d_contract.onnx_io import SIZE_MULTIPLE

MIN_SIDE = 64
"""Smallest working side: the 1/32 feature map must be at least 2 pixels wide."""
MAX_SIDE = 2048


def as_float_rgb(image: np.ndarray, field: str, view: int | None) -> np.ndarray:
    """An image as float32 RGB [h, w, 3] in [0, 1].

    Accepts [h, w] (grey) or [h, w, 3] (RGB) arrays of uint8 (/255), uint16 (/65535) or
    float32/float64 already in [0, 1].
    """
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] != 3:
        raise InputError(
            field,
            f"expected an [h, w, 3] RGB or [h, w] grey image, got shape {list(array.shape)}",
            view,
        )
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise InputError(field, "image is empty", view)
    if array.dtype == np.uint8:
        return array.astype(np.float32) / 255.0
    if array.dtype == np.uint16:
        return array.astype(np.float32) / 65535.0
    if array.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(array)) or array.min() < 0 or array.max() > 1:
            raise InputError(field, "float images must hold finite values in [0, 1]", view)
        return array.astype(np.float32)
    raise InputError(
        field, f"unsupported pixel type {array.dtype} (want uint8, uint16 or float)", view
    )


def default_working_resolution(source_size: tuple[int, int], pixel_budget: int) -> tuple[int, int]:
    """(H, W), multiples of 32, with about ``pixel_budget`` pixels and the source's aspect.

    >>> default_working_resolution((480, 640), 192 * 256)
    (192, 256)
    >>> default_working_resolution((500, 741), 192 * 256)
    (192, 288)
    """
    height, width = source_size
    aspect = height / width
    h = max(MIN_SIDE, int(round(np.sqrt(pixel_budget * aspect) / SIZE_MULTIPLE)) * SIZE_MULTIPLE)
    w = max(MIN_SIDE, int(round(h / aspect / SIZE_MULTIPLE)) * SIZE_MULTIPLE)
    return min(h, MAX_SIDE), min(w, MAX_SIDE)


def check_working_resolution(size: tuple[int, int] | list[int]) -> tuple[int, int]:
    """Validate a caller's [H, W]: multiples of 32, each in [64, 2048]."""
    values = list(size)
    if len(values) != 2 or not all(isinstance(v, int | np.integer) for v in values):
        raise InputError("working_resolution", f"expected [height, width] integers, got {size!r}")
    for name, v in zip(("height", "width"), values, strict=True):
        if v % SIZE_MULTIPLE or not MIN_SIDE <= v <= MAX_SIDE:
            raise InputError(
                "working_resolution",
                f"{name} {v} must be a multiple of {SIZE_MULTIPLE} in [{MIN_SIDE}, {MAX_SIDE}]",
            )
    return int(values[0]), int(values[1])


def resize_view(
    image: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """Resize one float RGB view [h, w, 3] to ``size`` (H, W); returns ([3, H, W], K at H x W)."""
    height, width = size
    shrinking = height * width < image.shape[0] * image.shape[1]
    resized = cv2.resize(
        image, (width, height), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    )
    k = scale_intrinsics(intrinsics, image.shape[:2], size)
    return np.ascontiguousarray(resized.transpose(2, 0, 1)), k


def resize_output(values: np.ndarray, size: tuple[int, int], interpolation: str) -> np.ndarray:
    """Resize a [H', W'] output map to ``size`` (h, w) with ``nearest`` or ``bilinear``."""
    if values.shape == tuple(size):
        return values
    flag = cv2.INTER_NEAREST_EXACT if interpolation == "nearest" else cv2.INTER_LINEAR
    return cv2.resize(values, (size[1], size[0]), interpolation=flag)
