"""The unit of a scene's poses, in metres: given, or estimated from sparse points (``auto``).

MVS2D is metric (its depth hypotheses span about 0.3-10 m), so poses that are up to scale
(COLMAP and other SfM) need a scale: ``unit_scale`` is metres per pose unit. ``auto`` cannot know
the metric scale; it assumes an indoor scene and puts the median depth of the sparse points the
frames observe at :data:`TYPICAL_MEDIAN_DEPTH_M`. It is off by the ratio of the scene's real
median depth to that value; a metric answer needs a metric scale.
"""

import math
from dataclasses import dataclass

import numpy as np

TYPICAL_MEDIAN_DEPTH_M = 2.5
"""Median depth (metres) that ``auto`` gives the sparse points: that of indoor scenes as ScanNet's
(the frames measured here have per-frame medians of 2.1-3.3 m)."""

MIN_AUTO_POINTS = 20
"""Fewer sparse depths than this and ``auto`` refuses: a median of a handful is a guess."""


@dataclass(frozen=True)
class UnitScale:
    """``metres_per_unit`` of the poses and how it was set (``how``: for reports)."""

    metres_per_unit: float
    how: str

    def __str__(self) -> str:
        return f"1 unit = {self.metres_per_unit:.6g} m ({self.how})"


def given_unit_scale(metres_per_unit: float, how: str = "given") -> UnitScale:
    """A scale the caller states; refuses what is not a finite number > 0."""
    if not (math.isfinite(metres_per_unit) and metres_per_unit > 0):
        raise ValueError(
            f"unit scale must be a finite number of metres per unit > 0, got {metres_per_unit!r}"
        )
    return UnitScale(float(metres_per_unit), how)


def auto_unit_scale(depths: np.ndarray, source: str) -> UnitScale:
    """The scale that puts the median of ``depths`` (z-depths of sparse points in the views that
    observe them, in pose units; [M]) at :data:`TYPICAL_MEDIAN_DEPTH_M`.

    ``source`` names where the depths come from, for the error and the report.
    Raises ValueError with fewer than :data:`MIN_AUTO_POINTS` positive depths.
    """
    values = np.asarray(depths, dtype=np.float64).ravel()
    values = values[np.isfinite(values) & (values > 0)]
    if len(values) < MIN_AUTO_POINTS:
        raise ValueError(
            f"--unit-scale auto needs sparse points in front of the cameras: {source} has "
            f"{len(values)} (at least {MIN_AUTO_POINTS}); give the scale in metres per unit"
        )
    median = float(np.median(values))
    return UnitScale(
        TYPICAL_MEDIAN_DEPTH_M / median,
        f"auto: the median depth of {len(values)} sparse observations put at "
        f"{TYPICAL_MEDIAN_DEPTH_M} m; a guess for indoor scenes, not a measurement",
    )


def parse_unit_scale(text: str) -> float | str:
    """``--unit-scale`` values: metres per unit (a number > 0) or ``auto``."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"expected metres per unit (a number) or 'auto', got {text!r}") from None
    given_unit_scale(value)  # refuses 0, negatives, inf and nan
    return value
