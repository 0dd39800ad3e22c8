"""Images and cameras in, network inputs at the working resolution out (numpy + OpenCV).

Every view is resized to the working resolution (area filter when shrinking, bilinear when
enlarging) and its own intrinsics are scaled per axis (row 0 by W'/w, row 1 by H'/h:
``mvs2d_contract.scale_intrinsics``).
"""

import cv2
import numpy as np

from mvs2d_contract import InputError
from mvs2d_contract.onnx_io import side_problem
from service.images import small_image_problem

PIXEL_RANGES = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}
"""Integer pixel types and the value that stands for 1.0; float images are already in [0, 1]."""


def checked_image(image: np.ndarray, field: str, view: int | None) -> tuple[np.ndarray, float]:
    """One caller's image, validated: the [h, w, 3] RGB or [h, w] grey array as given (each side
    at least ``service.images.MIN_IMAGE_SIDE``), and the value that stands for 1.0 in it (255 for
    uint8, 65535 for uint16, 1 for float in [0, 1])."""
    array = np.asarray(image)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise InputError(
            field,
            f"expected an [h, w, 3] RGB or [h, w] grey image, got shape {list(array.shape)}",
            view,
        )
    small = small_image_problem(*array.shape[:2])
    if small:
        raise InputError(field, small, view)
    if array.dtype in PIXEL_RANGES:
        return array, PIXEL_RANGES[array.dtype]
    if array.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(array)) or array.min() < 0 or array.max() > 1:
            raise InputError(field, "float images must hold finite values in [0, 1]", view)
        return array, 1.0
    raise InputError(
        field, f"unsupported pixel type {array.dtype} (want uint8, uint16 or float)", view
    )


def write_view(image: np.ndarray, white: float, out: np.ndarray) -> None:
    """Write one checked image into ``out`` [3, H, W] float32, in [0, 1] (its values / ``white``),
    resized to H x W (area filter when shrinking, bilinear when enlarging; grey fills all three
    channels). Channel by channel: each plane is converted and resized once, without an
    interleaved float copy."""
    height, width = out.shape[1:]
    planes = [image] if image.ndim == 2 else cv2.split(np.ascontiguousarray(image))
    same_size = image.shape[:2] == (height, width)
    shrinking = height * width < image.shape[0] * image.shape[1]
    interpolation = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
    for channel, plane in enumerate(planes):
        if same_size:
            np.divide(plane, np.float32(white), out=out[channel], dtype=np.float32)
            continue
        values = np.divide(plane, np.float32(white), dtype=np.float32)
        cv2.resize(values, (width, height), dst=out[channel], interpolation=interpolation)
    if len(planes) == 1:
        out[1:] = out[0]


def check_working_resolution(size: tuple[int, int] | list[int]) -> tuple[int, int]:
    """Validate a caller's [H, W]: multiples of 32, each in [64, 2048]."""
    values = list(size)
    if len(values) != 2 or not all(isinstance(v, int | np.integer) for v in values):
        raise InputError("working_resolution", f"expected [height, width] integers, got {size!r}")
    for name, v in zip(("height", "width"), values, strict=True):
        problem = side_problem(name, int(v))
        if problem:
            raise InputError("working_resolution", problem)
    return int(values[0]), int(values[1])


def resize_output(values: np.ndarray, size: tuple[int, int], interpolation: str) -> np.ndarray:
    """Resize a [H', W'] output map to ``size`` (h, w) with ``nearest`` or ``bilinear``."""
    if values.shape == tuple(size):
        return values
    flag = cv2.INTER_NEAREST_EXACT if interpolation == "nearest" else cv2.INTER_LINEAR
    return cv2.resize(values, (size[1], size[0]), interpolation=flag)
