"""Pinhole intrinsics: validation and resizing.

``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` in pixels of the image it belongs to, with the
origin at the centre of the top-left pixel. Resizing an image from (w, h) to (w', h') scales the
first row of K by w'/w and the second by h'/h (no half-pixel shift: the convention the original
MVS2D weights were trained with).
"""

import numpy as np

from mvs2d_contract.errors import GeometryError

_FIELD = "intrinsics"


def as_per_view_intrinsics(intrinsics: np.ndarray, num_views: int) -> np.ndarray:
    """Broadcast one shared 3x3 K to all views, or check one K per view.

    Args:
        intrinsics: [3, 3] (shared by every view) or [V, 3, 3] (source first).
        num_views: V, source included.
    Returns:
        [V, 3, 3] float64.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.shape == (3, 3):
        return np.repeat(k[None], num_views, axis=0)
    if k.ndim == 3 and k.shape[1:] == (3, 3):
        if k.shape[0] != num_views:
            raise GeometryError(
                _FIELD,
                f"got {k.shape[0]} matrices for {num_views} views (give one, or one per view)",
            )
        return k
    raise GeometryError(
        _FIELD, f"expected shape [3, 3] or [{num_views}, 3, 3], got {list(k.shape)}"
    )


def validate_intrinsics(intrinsics: np.ndarray) -> None:
    """Raise :class:`GeometryError` naming the view unless every K is a usable pinhole matrix.

    Args:
        intrinsics: [V, 3, 3]. Checks: finite, last row (0, 0, 1), K[1, 0] = 0, fx > 0, fy > 0.
    """
    k = np.asarray(intrinsics, dtype=np.float64)
    if k.ndim != 3 or k.shape[1:] != (3, 3):
        raise GeometryError(_FIELD, f"expected shape [V, 3, 3], got {list(k.shape)}")
    for view, kv in enumerate(k):
        if not np.all(np.isfinite(kv)):
            raise GeometryError(_FIELD, "holds NaN or Inf", view)
        if not np.allclose(kv[2], (0.0, 0.0, 1.0), atol=1e-9) or abs(kv[1, 0]) > 1e-9:
            raise GeometryError(
                _FIELD,
                f"not a pinhole matrix (want [[fx,s,cx],[0,fy,cy],[0,0,1]], got {kv.tolist()})",
                view,
            )
        if kv[0, 0] <= 0 or kv[1, 1] <= 0:
            raise GeometryError(
                _FIELD, f"focal lengths must be > 0, got fx={kv[0, 0]:g}, fy={kv[1, 1]:g}", view
            )


def principal_point_warnings(intrinsics: np.ndarray, sizes: list[tuple[int, int]]) -> list[str]:
    """A warning per view whose principal point lies outside its image: most often intrinsics
    of another image size (ScanNet's 1296x968 colour camera given for 640x480 frames), which
    the network would take at their word.

    Args:
        intrinsics: [V, 3, 3] pixels of each view's image, source first.
        sizes: V (height, width) of the images as sent.
    """
    warnings = []
    for view, (kv, (height, width)) in enumerate(zip(intrinsics, sizes, strict=True)):
        cx, cy = kv[0, 2], kv[1, 2]
        if -0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5:
            continue
        image = "source" if view == 0 else f"references[{view - 1}]"
        warnings.append(
            f"{_FIELD}[{view}]: principal point ({cx:g}, {cy:g}) lies outside the {image} image "
            f"({width}x{height}): intrinsics of another image size? They are taken in pixels of "
            "each image as sent"
        )
    return warnings


def scale_intrinsics(
    intrinsics: np.ndarray, from_size: tuple[int, int], to_size: tuple[int, int]
) -> np.ndarray:
    """Intrinsics of an image resized from ``from_size`` to ``to_size`` (both (height, width)).

    >>> k = np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> scale_intrinsics(k, (480, 640), (240, 320))[:2].tolist()
    [[250.0, 0.0, 160.0], [0.0, 250.0, 120.0]]
    """
    k = np.array(intrinsics, dtype=np.float64, copy=True)
    k[..., 0, :] *= to_size[1] / from_size[1]
    k[..., 1, :] *= to_size[0] / from_size[0]
    return k
