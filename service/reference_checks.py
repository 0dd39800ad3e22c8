"""Whether each reference can help, read from the epipolar sampling the network is given.

A reference that sees none of the source, or whose epipolar lines are too short to tell the
depth hypotheses apart (no baseline: the camera only turned), adds nothing to the depth, and the
network averages it with the others all the same, which makes the depth worse (the sample room
at 288x384, bundled v2.1 on openvino/bf16, 2-core AMD EPYC with AVX512-BF16: AbsRel 0.050 with
one good reference, 0.065 with a useless one beside it, 0.72-0.79 with a useless one alone). The
request still runs as sent; its answer says so in ``warnings``, so that the caller can leave
such a reference out.

Both are read from the finest attention stage's grid and outside mask
(``mvs2d_contract.sampling``): what the network itself sees, at the working resolution.
"""

from dataclasses import dataclass

import numpy as np

MIN_SEEN_SHARE = 0.01
"""A reference that sees less than this share of the source's feature cells, at any of the
model's depth hypotheses, is reported."""
MIN_LINE_CELLS = 1.0
"""A reference whose epipolar lines are shorter than this, in feature cells (the median over
the cells it sees, from the first to the last hypothesis inside it), is reported: all the
model's hypotheses then sample within about one cell, where its keys barely differ."""
LINE_CELL_STEP = 2
"""The lines' length is measured on every second cell of each axis: a median needs no more."""


@dataclass(frozen=True)
class ReferenceView:
    """What one reference sees of the source at one attention stage."""

    seen_share: float
    """Share of the source's cells that fall inside the reference at >= 1 hypothesis."""
    line_cells: float
    """Median over the cells it sees of the epipolar segment's length inside it, from the first
    to the last hypothesis inside, in feature cells (a cell that sees one hypothesis: 0)."""


def reference_views(grid: np.ndarray, outside: np.ndarray, line_index: int) -> list[ReferenceView]:
    """Per reference, what it sees of the source: the share exactly, the lines' median length
    over every :data:`LINE_CELL_STEP`-th cell on each axis.

    Args:
        grid: [N, D*K, h, w, 2] one stage's normalised sample positions (x, y in [-1, 1]
            inside; hypothesis d's band sample k at d*K + k).
        outside: [N, D, h, w] bool, hypotheses outside the reference (or behind it).
        line_index: k of the band sample on the line itself (offset 0).
    """
    views, depths, height, width = outside.shape
    cells = np.array([(width - 1) / 2, (height - 1) / 2])  # normalised units -> cells
    step = LINE_CELL_STEP
    line = grid.reshape(views, depths, -1, height, width, 2)[:, :, line_index, ::step, ::step]
    seen = ~outside.all(1)  # [N, h, w]
    inside = ~outside[:, :, ::step, ::step]
    first = inside.argmax(1)[:, None, ..., None]
    last = (depths - 1 - inside[:, ::-1].argmax(1))[:, None, ..., None]
    span = np.take_along_axis(line, last, 1)[:, 0] - np.take_along_axis(line, first, 1)[:, 0]
    lengths = np.hypot(*np.moveaxis(span * cells, -1, 0))  # [N, h', w']
    sampled = seen[:, ::step, ::step]
    return [
        ReferenceView(float(seen[view].mean()), _median(lengths[view][sampled[view]]))
        for view in range(views)
    ]


def _median(values: np.ndarray) -> float:
    return float(np.median(values)) if values.size else 0.0


def reference_warnings(
    views: list[ReferenceView], stage: str, baselines: np.ndarray, depth_range: str
) -> list[str]:
    """The warnings for the references that cannot help (none where all can); none holds
    "; ", which joins warnings in the ``X-Warnings`` header.

    Args:
        views: per reference (:func:`reference_views`), at ``stage`` (e.g. ``layer2``).
        baselines: [N] each reference's distance from the source, in the poses' unit.
        depth_range: the model's hypotheses' range as text, e.g. ``0.3-10.1 m``.
    """
    warnings = []
    for index, (view, baseline) in enumerate(zip(views, baselines, strict=True)):
        where = f"references[{index}]"
        if view.seen_share < MIN_SEEN_SHARE:
            warnings.append(
                f"{where}: sees {view.seen_share:.1%} of the source at any depth in {depth_range}"
                f" (under {MIN_SEEN_SHARE:.0%}), yet it is averaged with the other references: "
                "check its pose, the pose convention and its intrinsics, or leave it out"
            )
        elif view.line_cells < MIN_LINE_CELLS:
            warnings.append(
                f"{where}: {round(baseline, 9):.3g} from the source (the poses' unit), its "
                f"epipolar lines span a median {view.line_cells:.2f} feature cells of {stage} over"
                f" {depth_range} (under {MIN_LINE_CELLS:g}): too short to tell depths apart, yet "
                "it is averaged with the other references (a reference needs a baseline, not "
                "only a rotation)"
            )
    return warnings
