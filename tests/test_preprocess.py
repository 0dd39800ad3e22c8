"""The engine's image preparation: pixel types, grey images and resizing give the network view
[3, H, W] in [0, 1] that the float image resized with OpenCV would give."""

import cv2
import numpy as np
import pytest

from mvs2d_contract import InputError
from service.preprocess import checked_image, write_view

RNG = np.random.default_rng(0)
PICTURE = RNG.integers(0, 256, (96, 128, 3), dtype=np.uint8)


def network_view(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    out = np.full((3, *size), np.nan, dtype=np.float32)
    array, white = checked_image(image, "source", None)
    write_view(array, white, out)
    return out


@pytest.mark.parametrize(
    ("size", "interpolation"),
    [((96, 128), None), ((64, 96), cv2.INTER_AREA), ((192, 224), cv2.INTER_LINEAR)],
)
def test_a_view_is_the_float_image_resized(size: tuple[int, int], interpolation) -> None:
    expected = PICTURE.astype(np.float32) / 255
    if interpolation is not None:
        expected = cv2.resize(expected, size[::-1], interpolation=interpolation)
    np.testing.assert_allclose(
        network_view(PICTURE, size), expected.transpose(2, 0, 1), rtol=0, atol=1e-7
    )


def test_pixel_types_and_layouts_agree() -> None:
    size = (64, 96)
    expected = network_view(PICTURE, size)
    as_uint16 = PICTURE.astype(np.uint16) * 257  # 255 -> 65535: the same values
    for image in (
        as_uint16,
        PICTURE / 255.0,
        PICTURE[:, ::-1][:, ::-1],
        np.asfortranarray(PICTURE),
    ):
        np.testing.assert_allclose(network_view(image, size), expected, rtol=0, atol=1e-6)


def test_a_grey_image_fills_three_channels() -> None:
    grey = PICTURE[..., 0]
    view = network_view(grey, (64, 96))
    np.testing.assert_array_equal(view[0], view[1])
    np.testing.assert_array_equal(view[0], view[2])
    np.testing.assert_array_equal(view[0], network_view(PICTURE, (64, 96))[0])


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((32, 32, 4), np.uint8), r"expected an \[h, w, 3\] RGB or \[h, w\] grey image"),
        (np.zeros((0, 40, 3), np.uint8), "40x0 image: each side must be at least 32 pixels"),
        (np.zeros((31, 640), np.uint8), "640x31 image: each side must be at least 32 pixels"),
        (np.zeros((1, 1, 3), np.uint16), "1x1 image: each side must be at least 32 pixels"),
        (np.full((32, 32, 3), 1.5), r"float images must hold finite values in \[0, 1\]"),
        (np.zeros((32, 32, 3), np.int32), "unsupported pixel type int32"),
    ],
)
def test_bad_images_are_refused(image: np.ndarray, message: str) -> None:
    with pytest.raises(InputError, match=message):
        checked_image(image, "references", 1)
