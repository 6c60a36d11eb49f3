"""Depth metrics, over the pixels where the ground truth is valid: the report's MSE and MAE
(Table I, metres² and metres), AbsRel, RMSE, δ<1.25, and coverage (the fraction of valid
ground-truth pixels a method gave depth for; a method that leaves holes is scored on the
pixels it filled)."""

from __future__ import annotations

import numpy as np


class Accumulator:
    """Sums over many batches; `result()` gives the metrics."""

    def __init__(self):
        self.n = 0
        self.valid = 0
        self.se = self.ae = self.rel = 0.0
        self.delta = 0

    def add(self, pred, truth, mask, pred_valid=None):
        pred = np.asarray(pred, dtype=np.float64)
        truth = np.asarray(truth, dtype=np.float64)
        m = np.asarray(mask).astype(bool) & np.isfinite(truth) & (truth > 0)
        self.valid += int(m.sum())
        if pred_valid is not None:
            m &= np.asarray(pred_valid).astype(bool)
        m &= np.isfinite(pred) & (pred > 0)
        p, t = pred[m], truth[m]
        self.n += p.size
        err = p - t
        self.se += float((err**2).sum())
        self.ae += float(np.abs(err).sum())
        self.rel += float((np.abs(err) / t).sum())
        self.delta += int((np.maximum(p / t, t / p) < 1.25).sum())

    def result(self) -> dict:
        n = max(self.n, 1)
        return {
            "mse_m2": self.se / n,
            "mae_m": self.ae / n,
            "abs_rel": self.rel / n,
            "rmse_m": (self.se / n) ** 0.5,
            "delta_1_25": self.delta / n,
            "coverage": self.n / max(self.valid, 1),
            "pixels": self.n,
        }
