"""The map's calibration: the expected calibration error of its class shares over OMQ's pairs."""

import numpy as np
import pytest

from fusemap.eval.calibration import calibration_samples, expected_calibration_error, map_calibration
from fusemap.types.classes import CLASS_IDS, CLASS_LIST


def test_the_expected_calibration_error_of_known_samples():
    assert expected_calibration_error([0.9] * 10, [True] * 10).ece == pytest.approx(0.1)
    fair = expected_calibration_error([0.8] * 10, [True] * 8 + [False] * 2)
    assert fair.ece == pytest.approx(0.0) and fair.accuracy == pytest.approx(0.8) and fair.samples == 10
    mixed = expected_calibration_error([0.95, 0.95, 0.35, 0.35], [True, True, False, True])
    assert mixed.ece == pytest.approx(0.5 * 0.05 + 0.5 * 0.15) and len(mixed.bins) == 2
    assert expected_calibration_error([], []).samples == 0
    with pytest.raises(ValueError, match="two 1-D arrays of one length"):
        expected_calibration_error([0.5, 0.5], [True])


def _shares(cls, p):
    v = np.full(len(CLASS_LIST), (1 - p) / (len(CLASS_LIST) - 1))
    v[CLASS_IDS[cls]] = p
    return v.tolist()


def test_a_map_s_pairs_give_its_calibration_and_false_positives_do_not_count():
    gt = {"objects": [{"class": "chair", "centroid": [0, 0, 0.5], "extent": [0.5, 0.5, 1.0]},
                      {"class": "cup", "centroid": [2, 0, 0.8], "extent": [0.1, 0.1, 0.1]}],
          "class_list": list(CLASS_LIST)}
    results = {"objects": [{"label_probs": _shares("chair", 0.9), "centroid": [0, 0, 0.5], "extent": [0.5, 0.5, 1.0]},
                           {"label_probs": _shares("bowl", 0.6), "centroid": [2, 0, 0.8], "extent": [0.1, 0.1, 0.1]},
                           {"label_probs": _shares("tv", 0.99), "centroid": [5, 5, 1.0], "extent": [0.5, 0.1, 0.4]}],
               "class_list": list(CLASS_LIST)}
    conf, correct = calibration_samples(results, gt)
    assert sorted(zip(conf.round(3).tolist(), correct.tolist())) == [(0.6, False), (0.9, True)]
    cal = map_calibration([(results, gt)])
    assert cal.samples == 2 and cal.ece == pytest.approx((0.1 + 0.6) / 2) and cal.accuracy == 0.5
