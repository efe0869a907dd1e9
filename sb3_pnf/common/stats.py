"""Small statistics shared by evaluation, diagnostics and analysis: mean ± standard error, rank correlation."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np


def mean_stderr(values: Any) -> tuple[float, float]:
    """Mean and standard error of the mean (sample std with ddof=1 over sqrt(n); 0 for a single value)."""
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size == 0:
        return float("nan"), float("nan")
    if values.size == 1:
        return float(values[0]), 0.0
    return float(values.mean()), float(values.std(ddof=1) / math.sqrt(values.size))


def spearman(x: Any, y: Any) -> float:
    """Spearman rank correlation (ties broken by order; NaN pairs dropped)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    if x.size < 2:
        return float("nan")
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    if rx.std() == 0 or ry.std() == 0:
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.corrcoef(rx, ry)[0, 1])


__all__ = ["mean_stderr", "spearman"]
