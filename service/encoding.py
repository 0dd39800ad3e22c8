"""Answer bodies: npz, JSON with base64 little-endian float32, or 16-bit PNG."""

import base64
import io

import cv2
import numpy as np

MAX_PNG_MILLIMETRES = 65535


def encode_array(values: np.ndarray) -> dict:
    little = np.ascontiguousarray(values, dtype="<f4")
    return {
        "data": base64.b64encode(little.tobytes()).decode(),
        "shape": list(little.shape),
        "dtype": "float32",
    }


def encode_npz(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **{name: values.astype(np.float32) for name, values in arrays.items()})
    return buffer.getvalue()


def depth_png(depth_m: np.ndarray) -> tuple[bytes, int]:
    """16-bit PNG of depth in millimetres (0 = no depth); also how many pixels became 0 because
    they were not finite, not positive or beyond 65.535 m."""
    millimetres = np.round(np.nan_to_num(depth_m, nan=-1.0) * 1000.0)
    invalid = (millimetres <= 0) | (millimetres > MAX_PNG_MILLIMETRES) | ~np.isfinite(depth_m)
    image = np.where(invalid, 0, millimetres).astype(np.uint16)
    return _png(image), int(invalid.sum())


def confidence_png(confidence: np.ndarray) -> bytes:
    return _png(np.round(np.clip(confidence, 0, 1) * 65535).astype(np.uint16))


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return data.tobytes()
