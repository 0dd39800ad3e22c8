"""The paper's depth metrics over valid ground truth, without median scaling (numpy)."""

import numpy as np

METRIC_NAMES: tuple[str, ...] = (
    "abs_rel",
    "sq_rel",
    "log10",
    "rmse",
    "rmse_log",
    "abs_diff",
    "delta_1.25",
    "delta_1.25^2",
    "delta_1.25^3",
    "thre@0.1",
    "thre@0.25",
)
"""``thre@x``: the fraction of valid pixels with |pred - gt| < x (depth units)."""


def depth_metrics(
    prediction: np.ndarray, ground_truth: np.ndarray, min_depth: float, max_depth: float
) -> dict[str, float]:
    """Metrics over pixels with ``min_depth <= gt <= max_depth`` (any shape, same for both).

    Predictions are clipped to [min_depth, max_depth] first, as in the original evaluation, so
    that the logarithms exist. Returns NaN for every metric when no pixel is valid.

    >>> m = depth_metrics(np.array([1.0, 2.2]), np.array([1.0, 2.0]), 0.1, 10)
    >>> round(m["abs_rel"], 3), m["delta_1.25"]
    (0.05, 1.0)
    """
    gt = np.asarray(ground_truth, dtype=np.float64)
    valid = np.isfinite(gt) & (gt >= min_depth) & (gt <= max_depth)
    if not valid.any():
        return dict.fromkeys(METRIC_NAMES, float("nan"))
    gt = gt[valid]
    pred = np.clip(np.asarray(prediction, dtype=np.float64)[valid], min_depth, max_depth)
    ratio = np.maximum(pred / gt, gt / pred)
    diff = pred - gt
    log_diff = np.log(pred) - np.log(gt)
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "log10": float(np.mean(np.abs(np.log10(pred) - np.log10(gt)))),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean(log_diff**2))),
        "abs_diff": float(np.mean(np.abs(diff))),
        "delta_1.25": float(np.mean(ratio < 1.25)),
        "delta_1.25^2": float(np.mean(ratio < 1.25**2)),
        "delta_1.25^3": float(np.mean(ratio < 1.25**3)),
        "thre@0.1": float(np.mean(np.abs(diff) < 0.1)),
        "thre@0.25": float(np.mean(np.abs(diff) < 0.25)),
    }


def mean_metrics(per_sample: list[dict[str, float]]) -> dict[str, float]:
    """Average of per-image metrics (the paper averages per image), NaN samples skipped."""
    return {name: float(np.nanmean([m[name] for m in per_sample])) for name in METRIC_NAMES}


def median_abs_rel(per_sample: list[dict[str, float]]) -> float:
    """The median over images of the per-image AbsRel, NaN samples skipped. Beside the mean it
    shows whether a change moved most images or a few: one badly wrong scene can move a small
    split's mean more than every other scene together."""
    return float(np.nanmedian([m["abs_rel"] for m in per_sample]))
