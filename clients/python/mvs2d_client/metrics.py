"""The paper's depth metrics (numpy), for ``mvs2d-client scan --eval``.

The same definitions as the training side's ``model_export.metrics`` (a test checks that the
two agree); the client is installed alone, so it keeps its own copy.
"""

import numpy as np

NAMES: tuple[str, ...] = (
    "abs_rel",
    "sq_rel",
    "rmse",
    "rmse_log",
    "log10",
    "delta_1.25",
    "delta_1.25^2",
    "delta_1.25^3",
)


def depth_metrics(
    prediction: np.ndarray, ground_truth: np.ndarray, min_depth: float, max_depth: float
) -> dict:
    """Metrics over pixels with ground truth in [min_depth, max_depth]; predictions clipped to it."""
    gt = np.asarray(ground_truth, dtype=np.float64)
    valid = np.isfinite(gt) & (gt >= min_depth) & (gt <= max_depth)
    if not valid.any():
        return dict.fromkeys(NAMES, float("nan"))
    gt = gt[valid]
    pred = np.clip(
        np.nan_to_num(np.asarray(prediction, dtype=np.float64)[valid], nan=min_depth),
        min_depth,
        max_depth,
    )
    ratio = np.maximum(pred / gt, gt / pred)
    return {
        "abs_rel": float(np.mean(np.abs(pred - gt) / gt)),
        "sq_rel": float(np.mean((pred - gt) ** 2 / gt)),
        "rmse": float(np.sqrt(np.mean((pred - gt) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(pred) - np.log(gt)) ** 2))),
        "log10": float(np.mean(np.abs(np.log10(pred) - np.log10(gt)))),
        "delta_1.25": float(np.mean(ratio < 1.25)),
        "delta_1.25^2": float(np.mean(ratio < 1.25**2)),
        "delta_1.25^3": float(np.mean(ratio < 1.25**3)),
    }
