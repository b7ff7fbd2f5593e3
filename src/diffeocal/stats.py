"""Error statistics reported everywhere: mean, median, 95th percentile and max of |error|."""

from __future__ import annotations

import os
import platform
import time

import numpy as np


def error_norms(pred: np.ndarray, truth: np.ndarray, points: int = 1) -> np.ndarray:
    """``|pred_i - truth_i|`` per row ``(N,)``; with ``points = P`` measured points per row (``3 P`` columns) the
    RMS over them of each point's distance, ``sqrt(mean_j |pred_ij - truth_ij|^2)``: metres of one point."""
    d = np.asarray(pred) - np.asarray(truth)
    if points == 1:
        return np.linalg.norm(d, axis=1)
    return np.sqrt(np.mean(np.sum(d.reshape(d.shape[0], points, d.shape[1] // points) ** 2, axis=2), axis=1))


def summary(err: np.ndarray) -> dict:
    err = np.asarray(err)
    return {"mean": float(err.mean()), "median": float(np.median(err)), "p95": float(np.percentile(err, 95)),
            "max": float(err.max())}


def median_time(fn, repeats: int = 7, warmup: int = 2) -> float:
    """Median wall time of ``fn()`` in seconds after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def machine() -> str:
    """A short description of this machine, stored beside every measured number."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"
