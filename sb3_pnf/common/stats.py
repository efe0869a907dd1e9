"""
Small statistics shared by evaluation, diagnostics, analysis and the study report.

* :func:`mean_stderr`, :func:`spearman`: mean ± standard error, rank correlation; :func:`row_decimals`: the decimals
  of three significant digits, for tables;
* seed-matched comparisons that hold at a few seeds: :func:`paired_comparison` of two score sets on the same seeds,
  with a t interval on n − 1 degrees of freedom (:func:`t_interval`), a paired bootstrap percentile interval
  (:func:`bootstrap_interval`) and an exact sign-flip permutation p-value (:func:`sign_flip_pvalue`);
  :func:`is_degenerate` says when a bootstrap distribution cannot give an interval (every resample equal);
* :func:`correlation_interval`: the mean of correlations over runs with a t interval on Fisher's z scale, so that it
  stays within [−1, 1].
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Alternatives of :func:`sign_flip_pvalue`: the mean difference is not 0, above 0, below 0.
ALTERNATIVES = ("two-sided", "greater", "less")

#: Up to this many paired values :func:`sign_flip_pvalue` enumerates every sign flip (2^16 = 65 536 of them).
EXACT_MAX_N = 16


def row_decimals(values: Any) -> int:
    """
    The decimals that give the largest finite value of a set three significant digits, at least one: a table row's
    (UMaze's dataset Q-values near -4, whose variants differ by tenths, do not all read -4.0 beside walker2d's 250),
    or a difference's and its interval's, written alike so that neither claims a precision the other lacks.
    """
    finite = [abs(float(v)) for v in values if v is not None and math.isfinite(float(v))]
    largest = max(finite, default=0.0)
    return 1 if largest == 0 else max(1, 3 - (math.floor(math.log10(largest)) + 1))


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


def _finite_vector(values: Any, name: str = "values", min_size: int = 1) -> np.ndarray:
    """``values`` as a 1-d float64 array, refusing empty, too short, multi-dimensional or non-finite input."""
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a sequence of numbers, got {values!r}.") from None
    if array.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional (one value per seed), got shape {array.shape}.")
    if array.size < min_size:
        raise ValueError(f"{name} needs at least {min_size} value(s), got {array.size}.")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contains NaN or inf at positions {np.flatnonzero(~np.isfinite(array)).tolist()}.")
    return array


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie strictly between 0 and 1, got {confidence}.")


def paired_differences(x: Any, y: Any) -> np.ndarray:
    """
    ``x - y`` for two score sets on the same seeds (``x[i]`` and ``y[i]`` from seed i).

    :param x: scores of the variant, one per seed
    :param y: scores of the baseline on the same seeds, in the same order
    :return: the per-seed differences
    """
    x, y = _finite_vector(x, "x"), _finite_vector(y, "y")
    if x.shape != y.shape:
        raise ValueError(f"paired scores need one value per seed on both sides, got {x.size} and {y.size} values.")
    return x - y


def t_interval(values: Any, confidence: float = 0.95) -> tuple[float, float, float]:
    """
    Student-t interval of the mean: ``mean ± t_{(1+c)/2, n-1} · s / sqrt(n)``, with n − 1 degrees of freedom.

    :param values: at least two values (e.g. paired differences)
    :param confidence: coverage of the interval
    :return: (mean, low, high); zero width when all values are equal
    """
    # Imported here: scipy.stats costs ~0.9 s of import, and every training process imports this module (for
    # mean_stderr) while only reports need the t quantile.
    from scipy import stats as scipy_stats

    _check_confidence(confidence)
    values = _finite_vector(values, min_size=2)
    mean, se = mean_stderr(values)
    half_width = float(scipy_stats.t.ppf(0.5 + confidence / 2.0, df=values.size - 1)) * se
    return mean, mean - half_width, mean + half_width


#: Correlations are clipped to this magnitude before Fisher's z (arctanh is infinite at ±1).
MAX_CORRELATION = 1.0 - 1e-9


def correlation_interval(values: Any, confidence: float = 0.95) -> tuple[float, float, float]:
    """
    The mean of correlation coefficients (one per run) with a t interval, both on Fisher's z scale: ``z = arctanh(r)``,
    :func:`t_interval` of the z values, transformed back with tanh.

    A t interval on the coefficients themselves can reach past ±1 (from 3 runs of +0.6 it did); on the z scale the
    values are closer to normal and the interval, back on the correlation scale, stays within [−1, 1].

    :param values: at least two correlation coefficients in [−1, 1] (±1 are clipped to :data:`MAX_CORRELATION`)
    :param confidence: coverage of the interval
    :return: (mean, low, high), the mean being tanh of the mean z (the usual average of correlations)
    """
    values = _finite_vector(values, min_size=2)
    if np.any(np.abs(values) > 1.0):
        raise ValueError(f"correlation coefficients lie in [-1, 1], got {values[np.abs(values) > 1.0].tolist()}.")
    z = np.arctanh(np.clip(values, -MAX_CORRELATION, MAX_CORRELATION))
    mean, low, high = t_interval(z, confidence)
    return float(np.tanh(mean)), float(np.tanh(low)), float(np.tanh(high))


def bootstrap_distribution(
    values: Any, statistic: Callable[..., Any] = np.mean, reps: int = 10_000, seed: int = 0
) -> np.ndarray:
    """
    The statistic on ``reps`` resamples (with replacement) of ``values``. Resampling paired differences is the
    paired bootstrap: a seed's two scores stay together.

    :param values: the sample (e.g. paired differences)
    :param statistic: reduces an array along ``axis=1`` (``np.mean``, ``np.median``, ...)
    :param reps: resamples
    :param seed: seed of the resampling, so that a report is reproducible
    :return: (reps,) resampled statistics
    """
    values = _finite_vector(values)
    if reps < 1:
        raise ValueError(f"reps must be a positive number of resamples, got {reps}.")
    rng = np.random.default_rng(seed)
    samples = values[rng.integers(0, values.size, size=(reps, values.size))]
    return np.asarray(statistic(samples, axis=1), dtype=np.float64)


def percentile_interval(distribution: Any, confidence: float = 0.95) -> tuple[float, float]:
    """
    The percentile interval of a bootstrap distribution: its ``(1-c)/2`` and ``(1+c)/2`` quantiles.

    :param distribution: resampled statistics
    :param confidence: coverage of the interval
    """
    _check_confidence(confidence)
    distribution = _finite_vector(distribution, "distribution")
    low, high = np.quantile(distribution, [0.5 - confidence / 2.0, 0.5 + confidence / 2.0])
    return float(low), float(high)


def bootstrap_interval(values: Any, confidence: float = 0.95, reps: int = 10_000, seed: int = 0) -> tuple[float, float]:
    """
    Bootstrap percentile interval of the mean of ``values`` (of paired differences: the paired bootstrap).

    :param values: at least two values
    :param confidence: coverage of the interval
    :param reps: resamples
    :param seed: seed of the resampling
    """
    values = _finite_vector(values, min_size=2)
    return percentile_interval(bootstrap_distribution(values, reps=reps, seed=seed), confidence)


def is_degenerate(distribution: Any, rtol: float = 1e-9) -> bool:
    """
    Whether a bootstrap distribution cannot give an interval: every resample is the same value, so its interval has
    zero width (e.g. a probability of improvement of 0.00 [0.00, 0.00] from two seeds, where every resample puts all
    of one variant's runs below the other's). Says nothing about certainty: it means the sample is too small or too
    uniform for the bootstrap.

    :param distribution: the resampled statistics, or just an interval's bounds ``(low, high)``
    :param rtol: spread, relative to the values' magnitude (at least 1), below which they count as equal
    """
    values = np.asarray(distribution, dtype=np.float64).reshape(-1)
    if values.size == 0:
        raise ValueError("is_degenerate needs at least one resampled value, got none.")
    values = values[np.isfinite(values)]
    if values.size == 0:  # nothing finite: no interval either
        return True
    return bool(np.ptp(values) <= rtol * max(1.0, float(np.abs(values).max())))


def _sign_flip_means(differences: np.ndarray, n_resamples: int, seed: int) -> tuple[np.ndarray, bool]:
    """The mean under sign flips: all 2^n of them when n <= EXACT_MAX_N, else ``n_resamples`` random ones."""
    n = differences.size
    if n <= EXACT_MAX_N:
        signs = np.array(list(itertools.product((1.0, -1.0), repeat=n)))
        return signs @ differences / n, True
    rng = np.random.default_rng(seed)
    means = np.empty(n_resamples)
    for start in range(0, n_resamples, 10_000):  # bounded memory for long score sets
        stop = min(start + 10_000, n_resamples)
        means[start:stop] = rng.choice((1.0, -1.0), size=(stop - start, n)) @ differences / n
    return means, False


def sign_flip_pvalue(differences: Any, alternative: str = "two-sided", n_resamples: int = 100_000, seed: int = 0) -> float:
    """
    Permutation p-value of the mean paired difference under the null that each difference is as likely positive as
    negative (exchangeable pairs: a seed's two runs could have been swapped).

    Exact for up to :data:`EXACT_MAX_N` differences (every sign flip enumerated, the observed one included: the
    smallest p-value of n differences is ``2^-n`` one-sided, ``2^(1-n)`` two-sided); above that, ``n_resamples``
    random flips with a fixed seed and the add-one estimate ``(1 + hits) / (1 + n_resamples)``.

    :param differences: paired differences (variant − baseline per seed)
    :param alternative: "two-sided" (mean ≠ 0), "greater" (mean > 0) or "less" (mean < 0)
    :param n_resamples: random flips when the exact enumeration would be too long
    :param seed: seed of the random flips
    :return: the p-value
    """
    if alternative not in ALTERNATIVES:
        raise ValueError(f"alternative must be one of {ALTERNATIVES}, got {alternative!r}.")
    if n_resamples < 1:
        raise ValueError(f"n_resamples must be positive, got {n_resamples}.")
    differences = _finite_vector(differences, "differences")
    observed = float(differences.mean())
    means, exact = _sign_flip_means(differences, n_resamples, seed)
    # Flips that reproduce the observed mean up to rounding count as "as extreme" (sums in another order differ in
    # the last bits).
    tol = 1e-9 * max(1.0, float(np.abs(differences).max()))
    if alternative == "greater":
        hits = means >= observed - tol
    elif alternative == "less":
        hits = means <= observed + tol
    else:
        hits = np.abs(means) >= abs(observed) - tol
    if exact:
        return float(hits.mean())
    return float((1 + hits.sum()) / (1 + n_resamples))


@dataclass(frozen=True)
class PairedComparison:
    """
    A variant against a baseline on the seeds both finished (see :func:`paired_comparison`).

    :param n: paired seeds
    :param mean: mean difference (variant − baseline)
    :param t_low: low end of the t interval (n − 1 degrees of freedom); NaN from one seed
    :param t_high: high end of the t interval; NaN from one seed
    :param boot_low: low end of the paired-bootstrap percentile interval; NaN from one seed
    :param boot_high: high end of the paired-bootstrap interval; NaN from one seed
    :param boot_degenerate: every bootstrap resample gave the same mean (the interval has zero width); False from
        one seed, where no bootstrap is drawn
    :param p_two_sided: sign-flip p-value, mean ≠ 0
    :param p_greater: sign-flip p-value, mean > 0
    :param p_less: sign-flip p-value, mean < 0
    :param exact: the p-values enumerate every sign flip (else Monte Carlo)
    :param confidence: coverage of both intervals
    """

    n: int
    mean: float
    t_low: float
    t_high: float
    boot_low: float
    boot_high: float
    boot_degenerate: bool
    p_two_sided: float
    p_greater: float
    p_less: float
    exact: bool
    confidence: float


def paired_comparison(
    x: Any, y: Any, confidence: float = 0.95, reps: int = 10_000, seed: int = 0, n_resamples: int = 100_000
) -> PairedComparison:
    """
    Compare two score sets seed by seed: mean difference, t and paired-bootstrap intervals, sign-flip p-values.

    :param x: the variant's scores, one per seed
    :param y: the baseline's scores on the same seeds, in the same order
    :param confidence: coverage of the intervals
    :param reps: bootstrap resamples
    :param seed: seed of the bootstrap and of Monte Carlo sign flips
    :param n_resamples: random sign flips above :data:`EXACT_MAX_N` pairs
    :return: the comparison; with one pair the intervals are NaN (no interval from one seed)
    """
    _check_confidence(confidence)
    differences = paired_differences(x, y)
    nan = float("nan")
    t_low = t_high = boot_low = boot_high = nan
    degenerate = False  # one seed: no bootstrap is drawn, so nothing to call degenerate
    if differences.size >= 2:
        _, t_low, t_high = t_interval(differences, confidence)
        distribution = bootstrap_distribution(differences, reps=reps, seed=seed)
        boot_low, boot_high = percentile_interval(distribution, confidence)
        degenerate = is_degenerate(distribution)
    p_values = {alt: sign_flip_pvalue(differences, alt, n_resamples=n_resamples, seed=seed) for alt in ALTERNATIVES}
    return PairedComparison(
        n=int(differences.size),
        mean=float(differences.mean()),
        t_low=t_low,
        t_high=t_high,
        boot_low=boot_low,
        boot_high=boot_high,
        boot_degenerate=degenerate,
        p_two_sided=p_values["two-sided"],
        p_greater=p_values["greater"],
        p_less=p_values["less"],
        exact=differences.size <= EXACT_MAX_N,
        confidence=confidence,
    )


__all__ = [
    "ALTERNATIVES",
    "EXACT_MAX_N",
    "MAX_CORRELATION",
    "PairedComparison",
    "bootstrap_distribution",
    "bootstrap_interval",
    "correlation_interval",
    "is_degenerate",
    "mean_stderr",
    "paired_comparison",
    "paired_differences",
    "percentile_interval",
    "sign_flip_pvalue",
    "spearman",
    "t_interval",
]
