"""What the sampling geometry says about each reference: how much of the source it sees, how
long its epipolar lines are, and the warnings for those that cannot help."""

import numpy as np
import pytest

from mvs2d_contract.sampling import epipolar_sampling
from service.reference_checks import (
    MIN_LINE_CELLS,
    ReferenceView,
    reference_views,
    reference_warnings,
)

SIZE = (192, 256)
STRIDE = 8
FOCAL = 200.0
HYPOTHESES = 1 / np.linspace(1 / 10.1, 1 / 0.3, 32)[::-1]  # far to near, as the models hold them
NEAREST, FARTHEST = HYPOTHESES.min(), HYPOTHESES.max()


def camera(rotation_deg: float = 0.0, translation=(0.0, 0.0, 0.0)) -> np.ndarray:
    """ref_from_source: a turn about the camera's y axis, then a translation."""
    a = np.radians(rotation_deg)
    transform = np.eye(4)
    transform[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    transform[:3, 3] = translation
    return transform


def views_of(*transforms: np.ndarray, offsets=(0.0,)) -> list[ReferenceView]:
    k = np.array([[FOCAL, 0, SIZE[1] / 2], [0, FOCAL, SIZE[0] / 2], [0, 0, 1]])
    intrinsics = np.repeat(k[None, None], len(transforms) + 1, 1)
    grid, outside = epipolar_sampling(
        intrinsics, np.stack(transforms)[None], HYPOTHESES, STRIDE, SIZE, offsets
    )
    return reference_views(grid[0], outside[0], offsets.index(0.0))


def test_a_sideways_baseline_gives_the_disparity_range_in_cells() -> None:
    """A reference moved by b along x sees a pixel's line from f b / d_far to f b / d_near
    (f in feature cells): where the whole line is inside, its length is that difference."""
    baseline = 0.004
    (view,) = views_of(camera(translation=(-baseline, 0, 0)))
    expected = FOCAL / STRIDE * baseline * (1 / NEAREST - 1 / FARTHEST)
    assert expected < MIN_LINE_CELLS
    assert view.line_cells == pytest.approx(expected, rel=1e-4)
    assert view.seen_share > 0.95


def test_a_turn_alone_has_no_line_and_a_camera_facing_away_sees_nothing() -> None:
    moved, turned, away = views_of(
        camera(translation=(-0.1, 0, 0)), camera(rotation_deg=10), camera(rotation_deg=180)
    )
    assert moved.line_cells > 5 * MIN_LINE_CELLS
    assert turned.line_cells == pytest.approx(0, abs=1e-6) and turned.seen_share > 0.5
    assert away.seen_share == 0 and away.line_cells == 0


def test_a_band_stage_is_read_on_its_line() -> None:
    """With a band, the line's samples (offset 0) are measured, not the band's edges."""
    transform = camera(rotation_deg=2, translation=(-0.05, 0.01, 0.02))
    (line,) = views_of(transform)
    (band,) = views_of(transform, offsets=(-1.0, 0.0, 1.0))
    assert band == line


def test_only_the_references_that_cannot_help_are_reported() -> None:
    views = [ReferenceView(0.9, 12.0), ReferenceView(0.9, 0.2), ReferenceView(0.004, 5.0)]
    warnings = reference_warnings(views, "layer2", np.array([0.3, 0.001, 0.2]), "0.3-10.1 m")
    assert len(warnings) == 2
    assert warnings[0].startswith("references[1]: 0.001 from the source")
    assert "median 0.20 feature cells of layer2 over 0.3-10.1 m" in warnings[0]
    assert warnings[1].startswith("references[2]: sees 0.4% of the source")
    assert not any("; " in w for w in warnings)  # "; " joins them in the X-Warnings header
