"""Issue 4: disparity metrics on hand-computed examples."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mocha_mvs.evaluation.metrics import StereoEvaluator, stereo_metrics


def test_hand_computed_values():
    gt = np.array([[10.0, 100.0, 50.0, 20.0],
                   [30.0, np.inf, 0.0, 200.0]])
    pred = np.array([[10.5, 104.0, 52.5, 23.5],
                     [37.0, 5.0, 9.0, 201.0]])
    valid = np.array([[True, True, True, True],
                      [True, True, False, True]])
    m = stereo_metrics(pred, gt, valid)
    # valid and finite: errors 0.5, 4, 2.5, 3.5, 7, 1 (the inf and the masked pixel are excluded)
    assert m["n_valid"] == 6
    assert m["epe"] == pytest.approx((0.5 + 4 + 2.5 + 3.5 + 7 + 1) / 6)
    assert m["bad_1.0"] == pytest.approx(100 * 4 / 6)  # 4, 2.5, 3.5, 7 (1.0 is not > 1)
    assert m["bad_3.0"] == pytest.approx(100 * 3 / 6)  # 4, 3.5, 7
    # D1: > 3 px and > 5 % of gt: 4 > 5 (no), 3.5 > 1 (yes), 7 > 1.5 (yes)
    assert m["d1"] == pytest.approx(100 * 2 / 6)


def test_max_disp_and_torch_input():
    gt = torch.tensor([[10.0, 250.0]])
    pred = torch.tensor([[14.0, 0.0]])
    m = stereo_metrics(pred, gt, max_disp=192)
    assert m["n_valid"] == 1 and m["epe"] == 4.0 and m["d1"] == 100.0


def test_no_valid_pixel_gives_nan():
    m = stereo_metrics(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2), bool))
    assert m["n_valid"] == 0 and math.isnan(m["epe"]) and math.isnan(m["d1"])


def test_evaluator_pools_pixels():
    ev = StereoEvaluator(thresholds=(3.0,))
    ev.process(np.array([[0.0, 0.0]]), np.array([[1.0, 10.0]]))  # errors 1, 10
    ev.process(np.array([[0.0]]), np.array([[1.0]]))  # error 1
    m = ev.evaluate()
    assert m["epe"] == pytest.approx(4.0) and m["bad_3.0"] == pytest.approx(100 / 3)
    ev.reset()
    assert math.isnan(ev.evaluate()["epe"])


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="shape"):
        stereo_metrics(np.zeros((2, 3)), np.zeros((3, 2)))
