"""What an image's header says before decoding: here, a JPEG's EXIF orientation, which the
service does not apply (the image is used as stored) and says so."""

import cv2
import numpy as np
import pytest

from service.images import decode_image, header_warnings, read_header

from fixtures import with_exif

PICTURE = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)


@pytest.mark.parametrize("order", ["<", ">"])
def test_an_exif_orientation_is_read_and_reported_not_applied(order: str) -> None:
    plain = cv2.imencode(".jpg", PICTURE)[1].tobytes()
    turned = with_exif(plain, 6, order)
    header = read_header(turned, "references", 1, 10**6)
    assert header.orientation == 6 and (header.height, header.width) == (48, 64)
    image, warnings = decode_image(turned, "references", 1, 10**6)
    assert image.shape == (48, 64, 3)  # as stored, not turned
    np.testing.assert_array_equal(image, decode_image(plain, "references", 1, 10**6)[0])
    assert warnings == [
        "references[1]: EXIF orientation 6 (shown turned 90 degrees clockwise) ignored: the "
        "image is used as stored, 64x48, and so are its intrinsics and its depth"
    ]
    assert header_warnings(read_header(with_exif(plain, 1, order), "source", None, 10**6)) == []
    assert header_warnings(read_header(plain, "source", None, 10**6)) == []
