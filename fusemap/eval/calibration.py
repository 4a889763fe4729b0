"""Calibration of a map's class shares: does an object reported 80 % chair turn out a chair four
times in five? The expected calibration error (ECE) over the map's true positives.

Each object OMQ paired with a ground-truth object (its own assignment, :func:`evaluate`) gives
one sample: the confidence is the object's largest class share (background left out, as
:func:`~fusemap.types.classes.top_labels` takes the label), correct when that class is the
ground truth's. The ECE is the mean |confidence - accuracy| over ``bins`` equal-width bins of
confidence, weighted by the samples in each (Guo et al. 2017). False positives have no class to
be right about: what they cost is OMQ's false-positive quality, not calibration.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fusemap.types.classes import top_labels

from .formats import ResultsMap
from .omq import OMQResult, as_ground_truth, as_results_map, evaluate


@dataclass(frozen=True)
class Calibration:
    ece: float            # expected calibration error
    confidence: float     # mean confidence
    accuracy: float       # share of samples whose top class is right
    samples: int
    bins: tuple           # (lower edge, samples, mean confidence, accuracy) per non-empty bin

    def as_dict(self) -> dict:
        return {"ECE": self.ece, "confidence": self.confidence, "accuracy": self.accuracy, "samples": self.samples}


def calibration_samples(results, ground_truth, result: OMQResult | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(confidence, correct) of each paired map object, in pair order."""
    gt = as_ground_truth(ground_truth)
    res: ResultsMap = as_results_map(results)
    result = evaluate(res, gt) if result is None else result
    rows = np.array([p.proposal_index for p in result.pairs], np.int64)
    if not len(rows):
        return np.zeros(0, np.float64), np.zeros(0, bool)
    shares = res.label_probs[rows]
    top = top_labels(shares, res.class_list)
    truth = [gt.class_list[int(gt.class_ids[p.gt_index])] for p in result.pairs]
    correct = np.array([res.class_list[k] == t for k, t in zip(top, truth)], bool)
    return shares[np.arange(len(rows)), top].astype(np.float64), correct


def expected_calibration_error(confidence, correct, bins: int = 10) -> Calibration:
    """The ECE of samples (confidence in [0, 1], correct bool) over ``bins`` equal bins."""
    c = np.asarray(confidence, np.float64)
    y = np.asarray(correct, np.float64)
    if c.shape != y.shape or c.ndim != 1:
        raise ValueError(f"confidence and correct must be two 1-D arrays of one length, got {c.shape} and {y.shape}")
    if len(c) == 0:
        return Calibration(0.0, 0.0, 0.0, 0, ())
    idx = np.minimum((np.clip(c, 0, 1) * bins).astype(np.int64), bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        sel = idx == b
        if sel.any():
            gap = abs(c[sel].mean() - y[sel].mean())
            ece += gap * sel.sum() / len(c)
            rows.append((b / bins, int(sel.sum()), float(c[sel].mean()), float(y[sel].mean())))
    return Calibration(float(ece), float(c.mean()), float(y.mean()), len(c), tuple(rows))


def map_calibration(pairs: list, bins: int = 10) -> Calibration:
    """The ECE over several maps: ``pairs`` of (results, ground truth) documents or parsed maps."""
    conf, correct = zip(*(calibration_samples(r, g) for r, g in pairs)) if pairs else ((), ())
    return expected_calibration_error(np.concatenate(conf) if conf else [], np.concatenate(correct) if correct else [], bins)
