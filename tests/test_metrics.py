"""The paper's depth metrics against a hand-computed case."""

import math

import numpy as np
import pytest

from model_export.metrics import METRIC_NAMES, depth_metrics, mean_metrics, median_abs_rel


def test_hand_computed_case() -> None:
    gt = np.array([1.0, 2.0, 4.0, 0.0, 20.0])  # the last two are outside [0.5, 10]: ignored
    pred = np.array([1.5, 2.0, 3.0, 7.0, 1.0])
    m = depth_metrics(pred, gt, 0.5, 10.0)
    # valid: (1.5, 1), (2, 2), (3, 4)
    assert m["abs_rel"] == pytest.approx((0.5 / 1 + 0 + 1 / 4) / 3)
    assert m["sq_rel"] == pytest.approx((0.25 / 1 + 0 + 1 / 4) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt((0.25 + 0 + 1) / 3))
    assert m["abs_diff"] == pytest.approx(0.5)
    assert m["log10"] == pytest.approx((math.log10(1.5) + 0 + math.log10(4 / 3)) / 3)
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1.5) ** 2 + math.log(0.75) ** 2) / 3))
    assert m["delta_1.25"] == pytest.approx(1 / 3)  # ratios 1.5, 1, 1.333
    assert m["delta_1.25^2"] == pytest.approx(1.0)
    assert m["thre@0.1"] == pytest.approx(1 / 3)


def test_no_valid_pixels_gives_nan_and_mean_skips_it() -> None:
    empty = depth_metrics(np.ones(3), np.zeros(3), 0.5, 10)
    assert all(math.isnan(empty[name]) for name in METRIC_NAMES)
    full = depth_metrics(np.ones(3), np.ones(3), 0.5, 10)
    assert mean_metrics([empty, full])["abs_rel"] == 0.0


def test_median_abs_rel_stays_among_the_good_images() -> None:
    """Three good images and one far off: the mean follows the bad one, the median stays among
    the good ones; an image without valid pixels (NaN) is skipped."""
    gt = np.ones(4)
    good = [depth_metrics(gt * s, gt, 0.1, 10) for s in (1.1, 1.2, 1.3)]
    wrong = depth_metrics(gt * 5, gt, 0.1, 10)
    empty = depth_metrics(np.ones(3), np.zeros(3), 0.5, 10)
    images = [*good, wrong, empty]
    assert median_abs_rel(images) == pytest.approx(0.25)  # of 0.1, 0.2, 0.3, 4.0
    assert mean_metrics(images)["abs_rel"] == pytest.approx(4.6 / 4)


def test_the_client_computes_the_same_metrics() -> None:
    """The client package keeps its own copy (it is installed alone); the two must agree."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "clients" / "python"))
    from mvs2d_client.metrics import NAMES
    from mvs2d_client.metrics import depth_metrics as client_metrics

    rng = np.random.default_rng(0)
    gt = rng.uniform(0.1, 12, size=(40, 50))
    pred = gt * rng.uniform(0.7, 1.4, size=gt.shape)
    ours, theirs = depth_metrics(pred, gt, 0.3, 10.1), client_metrics(pred, gt, 0.3, 10.1)
    for name in NAMES:
        assert theirs[name] == pytest.approx(ours[name], rel=1e-12), name
