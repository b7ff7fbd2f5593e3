"""Error statistics reported everywhere: per-row error norms, and their mean, median, 95th percentile and max."""

from __future__ import annotations

import numpy as np


def error_norms(pred: np.ndarray, truth: np.ndarray, points: int = 1) -> np.ndarray:
    """``|pred_i - truth_i|`` per row ``(N,)``; with ``points = P`` measured points per row (``3 P`` columns) the
    RMS over them of each point's distance, ``sqrt(mean_j |pred_ij - truth_ij|^2)``: metres of one point."""
    d = np.asarray(pred) - np.asarray(truth)
    if points == 1:
        return np.linalg.norm(d, axis=1)
    return np.sqrt(np.mean(np.sum(d.reshape(d.shape[0], points, d.shape[1] // points) ** 2, axis=2), axis=1))


def summary(err: np.ndarray) -> dict:
    """``{"mean", "median", "p95", "max"}`` of the errors ``err: (N,)``."""
    err = np.asarray(err)
    return {"mean": float(err.mean()), "median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
            "max": float(err.max())}
