"""
The report's statistics, computed on the tidy table (:func:`~sb3_pnf.study.report.collect.results_frame`) only:
Table-1 cells, paired differences against the baseline with their intervals, what rliable may aggregate and its
aggregates, performance-profile thresholds and the tasks at the floor. No prose: :mod:`.conclusions` says what the
numbers resolve, :mod:`.markdown` lays them out.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests

from sb3_pnf.common.stats import (
    MAX_CORRELATION,
    correlation_interval,
    is_degenerate,
    mean_stderr,
    paired_comparison,
    row_decimals,
    t_interval,
)
from sb3_pnf.study.report.collect import BASELINE, IN_BAND_KEYS, SPEARMAN_SETS, evaluation_stage

#: rliable's aggregates are reported only where every included task × variant has at least this many finished runs:
#: with fewer, the stratified bootstrap resamples a handful of runs per task, and its interval says more about those
#: few than about the variant.
MIN_RUNS_FOR_AGGREGATES = 5

#: A task where no variant's mean final normalised score reaches this (0: a random policy, 100: an expert) is at the
#: floor: every policy fails there, and score differences say little about the methods.
FLOOR_SCORE = 10.0


def score_cell(values: Sequence[float], decimals: int = 1) -> str:
    """A Table-1 cell: "mean ± s.e. (finished seeds)", "value (1)" from one seed, "—" from none."""
    if not values:
        return "—"
    if len(values) == 1:  # no standard error from one seed
        return f"{values[0]:.{decimals}f} (1)"
    mean, se = mean_stderr(values)
    return f"{mean:.{decimals}f} ± {se:.{decimals}f} ({len(values)})"


def score_table(
    frame: pd.DataFrame, key: str = "final_score", waiting: set[tuple[str, str]] | frozenset = frozenset()
) -> pd.DataFrame:
    """
    Table-1 layout: tasks as rows, variants as columns, cells "mean ± s.e. (finished seeds)" at the decimals of the
    task's row (:func:`row_decimals`); "—" where the runs are
    planned but none has finished, "waits for tuning" where they wait for a tuning group's choice, "n/a" where the
    study does not run that variant on that task.

    :param frame: the tidy table (of one stage)
    :param key: ``final_score`` or ``final_dataset_q``
    :param waiting: (task, variant) pairs whose runs wait for a tuning choice (not in ``frame`` yet)
    """
    planned = set(zip(frame["task"], frame["variant"]))
    done = frame[frame["finished"].astype(bool)]
    decimals = {task: row_decimals(v.dropna().tolist()) for task, v in done.groupby("task", sort=False)[key]}
    groups = done.groupby(["task", "variant"], sort=False)[key]
    cells = pd.Series(
        {(task, variant): score_cell(v.dropna().tolist(), decimals[task]) for (task, variant), v in groups}, dtype=object
    )
    if len(cells):
        cells.index = cells.index.set_names(["task", "variant"])
    table = cells.unstack("variant") if len(cells) else pd.DataFrame()
    table = table.reindex(index=frame["task"].unique(), columns=frame["variant"].unique()).astype(object)
    for task in table.index:
        for variant in table.columns:
            if pd.isna(table.at[task, variant]):
                table.at[task, variant] = (
                    "—" if (task, variant) in planned else "waits for tuning" if (task, variant) in waiting else "n/a"
                )
    return table.rename_axis(index="task", columns=None)


def paired_comparisons(
    frame: pd.DataFrame, baseline: str = BASELINE, key: str = "final_score", reps: int = 10_000, seed: int = 0
) -> pd.DataFrame:
    """
    Each variant against the baseline on the seeds both finished (same stage, task and seed), paired only where the two
    runs were trained on the same copy of the dataset and the same fit of the dynamics model: a seed whose two runs
    recorded different copies or fits compares the inputs as well as the variants, and is left out (listed in
    ``other_copy_seeds``). A run that recorded no copy or fit (a folder from before they were recorded) is kept.

    :param frame: the tidy table
    :param baseline: the variant compared with
    :param key: the column compared (``final_score``, ``final_dataset_q``, or a descriptive one such as ``tail_score``)
    :param reps: paired-bootstrap resamples
    :param seed: seed of the bootstrap
    :return: one row per (stage, task, variant) with at least one pair: ``seeds`` (the pairs compared),
        ``other_copy_seeds`` (the seeds left out: different copies of the dataset or fits of the dynamics), the fields
        of :class:`~sb3_pnf.common.stats.PairedComparison` and ``p_t`` (:func:`t_pvalue`); a (stage, task, variant)
        whose every seed was left out has no row and is listed in ``attrs["unpaired"]`` ((stage, task, variant) ->
        its seeds), so a report can say why it has no comparison
    """
    done = frame[frame["finished"] & frame[key].notna()]
    on = ["stage", "task", "seed"]
    inputs = [c for c in ("dataset", "dynamics") if c in done.columns]
    base = done[done["variant"] == baseline].drop_duplicates(on)[[*on, key, *inputs]]
    merged = done[done["variant"] != baseline].merge(base, on=on, suffixes=("", "_baseline"))
    rows = []
    unpaired: dict[tuple[str, str, str], list[int]] = {}
    for (stage, task, variant), group in merged.groupby(["stage", "task", "variant"], sort=False):
        group = group.sort_values("seed")
        differ = pd.Series(False, index=group.index)
        for column in inputs:  # recorded on both sides and not the same (a made-again input, e.g. on a new machine)
            mine, theirs = group[column].fillna(""), group[f"{column}_baseline"].fillna("")
            differ |= (mine != "") & (theirs != "") & (mine != theirs)
        kept = group[~differ]
        if kept.empty:
            unpaired[(stage, task, variant)] = group["seed"].astype(int).tolist()
            continue
        comparison = paired_comparison(kept[key], kept[f"{key}_baseline"], reps=reps, seed=seed)
        row = {"stage": stage, "task": task, "variant": variant, "seeds": kept["seed"].tolist(),
               "other_copy_seeds": group.loc[differ, "seed"].tolist(), **asdict(comparison)}  # fmt: skip
        row["p_t"] = t_pvalue(row)
        rows.append(row)
    table = pd.DataFrame(rows)
    if len(table):
        # one precision per task (and stage): the rows of a task compare variants in the same units, so a column reads
        # alike down them (-0.4 beside -19.9, not -0.38), and a quoted sentence as its row does
        per_task = table.groupby(["stage", "task"], sort=False)[["mean", "t_low", "t_high"]]
        decimals = per_task.apply(lambda bounds: row_decimals(bounds.to_numpy().ravel()))
        table["decimals"] = [int(decimals[key]) for key in zip(table["stage"], table["task"], strict=True)]
    table.attrs["unpaired"] = unpaired
    return table


def t_pvalue(comparison: Any) -> float:
    """
    The two-sided p-value of the paired t-test behind a comparison's t interval (n − 1 degrees of freedom), recovered
    from the interval: the p-value whose rejection at ``1 − confidence`` is the interval excluding 0. NaN from one seed.
    """
    n, low, high = int(comparison["n"]), float(comparison["t_low"]), float(comparison["t_high"])
    if n < 2 or not np.isfinite(low) or not np.isfinite(high):
        return float("nan")
    quantile = scipy_stats.t.ppf(0.5 + comparison["confidence"] / 2.0, n - 1)
    se = (high - low) / (2.0 * quantile)
    if se <= 0:
        return 0.0 if comparison["mean"] != 0 else 1.0
    return float(2.0 * scipy_stats.t.sf(abs(comparison["mean"]) / se, n - 1))


@dataclass(frozen=True)
class Multiplicity:
    """How many comparisons a section makes and how many hold once adjusted for their number (:func:`multiplicity`)."""

    n: int
    unadjusted: int
    holm: int
    bh: int
    #: per comparison, in the order given: (p, Holm-adjusted p, BH-adjusted p)
    adjusted: list[tuple[float, float, float]]
    alpha: float


def multiplicity(pvalues: Sequence[float], alpha: float = 0.05) -> Multiplicity:
    """
    Adjust a section's p-values for their number: Holm's step-down (the family-wise error rate) and Benjamini–Hochberg
    (the false discovery rate), from statsmodels' ``multipletests``. NaN p-values (one seed) are not comparisons.
    """
    values = np.asarray(pvalues, dtype=np.float64)
    valid = np.isfinite(values)
    holm = np.full(len(values), np.nan)
    bh = np.full(len(values), np.nan)
    if valid.any():
        holm[valid] = multipletests(values[valid], alpha=alpha, method="holm")[1]
        bh[valid] = multipletests(values[valid], alpha=alpha, method="fdr_bh")[1]
    return Multiplicity(
        n=int(valid.sum()),
        unadjusted=int((values[valid] <= alpha).sum()),
        holm=int((holm[valid] <= alpha).sum()),
        bh=int((bh[valid] <= alpha).sum()),
        adjusted=[(float(p), float(h), float(b)) for p, h, b in zip(values, holm, bh, strict=True)],
        alpha=alpha,
    )


@dataclass(frozen=True)
class AggregateGate:
    """What rliable may aggregate (:func:`aggregate_gate`), and where it may not, why."""

    #: the variants that run every task of the evaluation stage
    variants: list[str]
    tasks: list[str]
    #: the seeds that finished every task × variant pair (counted only where no pair is short)
    complete_seeds: list[int]
    #: (task, variant) -> its finished runs, for the pairs with fewer than ``min_runs``
    short: dict[tuple[str, str], int]
    min_runs: int

    @property
    def open(self) -> bool:
        """Whether there are aggregates: a variant on every task, ``min_runs`` runs per pair and as many seeds."""
        return bool(self.variants) and not self.short and len(self.complete_seeds) >= self.min_runs

    @property
    def seeds(self) -> list[int]:
        """The seeds to aggregate over (none where the gate is closed)."""
        return self.complete_seeds if self.open else []


def aggregate_gate(frame: pd.DataFrame, min_runs: int = MIN_RUNS_FOR_AGGREGATES) -> AggregateGate:
    """
    What rliable may aggregate: the variants that run every task (of the evaluation stage), and the seeds that finished
    every one of those task × variant pairs, provided every pair has at least ``min_runs`` finished runs.

    :param frame: the tidy table
    :param min_runs: finished runs needed per task × variant
    """
    frame = evaluation_stage(frame)
    tasks = list(frame["task"].unique())
    variants = [v for v in frame["variant"].unique() if set(frame.loc[frame["variant"] == v, "task"]) == set(tasks)]
    if not variants:
        return AggregateGate([], tasks, [], {}, min_runs)
    done = frame[frame["finished"] & frame["variant"].isin(variants)]
    counts = done.groupby(["task", "variant"]).size().reindex(pd.MultiIndex.from_product([tasks, variants]), fill_value=0)
    short = {(task, variant): int(n) for (task, variant), n in counts[counts < min_runs].items()}
    if short:  # the seeds are not counted: too few runs already close the gate
        return AggregateGate(variants, tasks, [], short, min_runs)
    complete = done.groupby("seed")["run_id"].count()
    seeds = sorted(int(s) for s in complete[complete == len(tasks) * len(variants)].index)
    return AggregateGate(variants, tasks, seeds, {}, min_runs)


def score_matrices(frame: pd.DataFrame, variants: Sequence[str], tasks: Sequence[str], seeds: Sequence[int]) -> dict[str, Any]:
    """``variant -> (n_seeds, n_tasks)`` final normalised scores / 100 (rliable's layout; paired across variants)."""
    done = evaluation_stage(frame)
    done = done[done["finished"]]
    table = done.pivot_table(index="seed", columns=["variant", "task"], values="final_score", aggfunc="first")
    return {variant: np.array([[table.at[s, (variant, t)] / 100.0 for t in tasks] for s in seeds]) for variant in variants}


def profile_thresholds(matrices: dict[str, np.ndarray], n: int = 41) -> np.ndarray:
    """
    Performance-profile thresholds τ from 0 up to the highest score observed (normalised scores / 100 can exceed 1,
    so a fixed [0, 1] would cut the profile off).
    """
    highest = max(float(np.max(m)) for m in matrices.values())
    return np.linspace(0.0, highest if highest > 0 else 1.0, n)


def rliable_aggregates(matrices: dict[str, np.ndarray], baseline: str, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95 % CIs; probability of improvement over ``baseline``; profiles."""
    from rliable import library as rly  # the [study] extra: only reports need rliable
    from rliable import metrics

    def aggregates(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    random_state = np.random.RandomState(seed)
    # rliable's StratifiedBootstrap draws its resamples from NumPy's global generator whatever random_state says (its
    # update_indices calls np.random.choice), so the same folder gave other intervals on every report: seed the global
    # generator for these calls, and give the caller's state back after
    global_state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # arch deprecates the RandomState that rliable hands it; the resamples do not come from it anyway
            warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
            points, intervals = rly.get_interval_estimates(matrices, aggregates, reps=reps, random_state=random_state)
            compared = [v for v in matrices if v != baseline and baseline in matrices]
            pairs = {f"{v},{baseline}": (matrices[v], matrices[baseline]) for v in compared}
            poi, poi_ci = (
                rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps, random_state=random_state)
                if pairs
                else ({}, {})
            )
            thresholds = profile_thresholds(matrices)
            profiles, profile_cis = rly.create_performance_profile(matrices, thresholds, reps=reps)
    finally:
        np.random.set_state(global_state)
    return {
        "points": points,
        "intervals": intervals,
        "poi": poi,
        "poi_ci": poi_ci,
        "thresholds": thresholds,
        "profiles": profiles,
        "profile_cis": profile_cis,
    }


def degenerate_intervals(agg: dict[str, Any]) -> list[str]:
    """The rliable intervals of zero width (every bootstrap resample gave the same value), named."""
    found = []
    for variant, interval in agg["intervals"].items():
        for j, metric in enumerate(("IQM", "mean")):
            if is_degenerate(np.asarray(interval)[:, j]):
                found.append(f"{metric} of {variant}")
    for pair, interval in agg["poi_ci"].items():
        if is_degenerate(np.ravel(interval)):
            found.append(f"probability of improvement of {pair.split(',')[0]}")
    return found


@dataclass
class FinalDraw:
    """
    Whether the final evaluations drew easier episodes than their re-evaluations went on to (:func:`final_draw`).

    The runs of one task and seed are evaluated from the same seed, so they start their final evaluations' episodes
    from the same states: one draw, counted once, as a group.
    """

    runs: int  # re-evaluated runs with a gap
    runs_above: int  # of them, those whose final evaluation scored above the re-evaluation's other episodes
    mean_gap: float  # the mean gap over those runs, in normalised score
    groups: int  # (task, seed) groups
    groups_above: int  # of them, those whose mean gap is above 0
    p: float  # the two-sided sign test of the groups (a binomial test at 1/2; ties left out)


def final_draw(frame: pd.DataFrame) -> FinalDraw | None:
    """
    The final evaluations' episodes against the rest of their re-evaluations (``final_episodes_gap``), over the
    evaluation stage's re-evaluated runs, with a sign test over (task, seed) groups; None where no run has a gap.
    """
    if "final_episodes_gap" not in frame.columns:
        return None
    rows = evaluation_stage(frame)
    rows = rows[rows["final_episodes_gap"].notna()]
    if rows.empty:
        return None
    gaps = rows["final_episodes_gap"].astype(float)
    groups = rows.groupby(["task", "seed"], sort=False)["final_episodes_gap"].mean()
    signed = groups[groups != 0]
    above = int((signed > 0).sum())
    p = float(scipy_stats.binomtest(above, len(signed), 0.5).pvalue) if len(signed) else math.nan
    return FinalDraw(len(rows), int((gaps > 0).sum()), float(gaps.mean()), len(groups), int((groups > 0).sum()), p)


def floor_tasks(evaluation: pd.DataFrame, floor: float = FLOOR_SCORE) -> list[dict[str, Any]]:
    """
    The tasks whose every variant's mean final score is below ``floor``, where some variant has two or more seeds
    finished (one run says nothing about a mean).

    :param evaluation: the evaluation stage of the tidy table
    :return: per such task, in the table's order: ``task``, ``variants`` (how many have finished runs), ``best`` (the
        variant with the highest mean) and ``best_mean``
    """
    done = evaluation[evaluation["finished"] & evaluation["final_score"].notna()]
    found = []
    for task, rows in done.groupby("task", sort=False):
        means = rows.groupby("variant")["final_score"].agg(["mean", "count"])
        if (means["count"] >= 2).any() and (means["mean"] < floor).all():
            best = means["mean"].idxmax()
            found.append({"task": task, "variants": len(means), "best": best, "best_mean": float(means.loc[best, "mean"])})
    return found


def _mean_interval(values: np.ndarray, confidence: float) -> tuple[float, float, float]:
    """The mean of ``values`` with its t interval (n − 1 degrees of freedom); NaN bounds from one value."""
    return t_interval(values, confidence) if len(values) > 1 else (float(values[0]), math.nan, math.nan)


def _one_sample_p(values: np.ndarray) -> float:
    """
    Two-sided one-sample t-test p-value of a mean of 0 (n − 1 df); NaN from one value. Values all alike give a t
    interval of zero width, which excludes 0 unless they are 0: p 0 or 1, as :func:`t_pvalue` gives.
    """
    if len(values) < 2:
        return float("nan")
    if np.ptp(values) == 0:
        return 0.0 if values[0] != 0 else 1.0
    return float(scipy_stats.ttest_1samp(values, 0.0).pvalue)


def _correlation_interval(values: np.ndarray, confidence: float) -> tuple[float, float, float]:
    """Correlations' mean with its t interval on Fisher's z scale (within [−1, 1]); NaN bounds from one value."""
    return correlation_interval(values, confidence) if len(values) > 1 else (float(values[0]), math.nan, math.nan)


def uncertainty_error_table(frame: pd.DataFrame, confidence: float = 0.95, states: str = "rollout") -> pd.DataFrame:
    """
    Claim (b) in numbers on one set of states: per task and variant of the evaluation stage, the mean over runs of each
    run's final rank correlation between the ensemble's uncertainty and the true model error, with a t interval over
    the runs (n − 1 degrees of freedom; none from one run), both on Fisher's z scale.

    :param states: the set (a key of :data:`~.collect.SPEARMAN_SETS`): by default the transitions sampled from the
        model rollout buffer
    :return: ``task, variant, n, mean, t_low, t_high`` (NaN interval below two runs); empty where no run recorded one
    """
    table = claim_b_table(frame, confidence)
    return table[table["states"] == states].drop(columns="states").reset_index(drop=True)


def claim_b_table(frame: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """
    Claim (b) on each of its sets of states (:data:`~.collect.SPEARMAN_SETS`: model-rollout transitions, seen states,
    perturbed states): per task and variant of the evaluation stage and per set, the mean over runs of each run's final
    Spearman on that set, with a t interval over the runs (n − 1 degrees of freedom; none from one run), both on
    Fisher's z scale (:func:`~sb3_pnf.common.stats.correlation_interval`), so the interval stays within [−1, 1].

    :return: ``task, variant, states, n, mean, t_low, t_high, p_t, values`` (NaN interval and p below two runs;
        ``p_t``: the t-test of a mean z of 0, the interval's own test; ``values``: the runs' own correlations, in seed
        order) in the table's order of tasks and variants, the sets in
        :data:`~.collect.SPEARMAN_SETS`' order; a set no run of a task and variant recorded (or a table without its
        column: one from before it was recorded) has no row
    """
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool)]
    rows = []
    for (task, variant), group in done.groupby(["task", "variant"], sort=False):
        group = group.sort_values("seed", kind="stable") if "seed" in group.columns else group
        for states, (_, column) in SPEARMAN_SETS.items():
            values = group[column].dropna().to_numpy(dtype=float) if column in group.columns else np.zeros(0)
            if len(values):
                mean, low, high = _correlation_interval(values, confidence)
                p_t = _one_sample_p(np.arctanh(np.clip(values, -MAX_CORRELATION, MAX_CORRELATION)))
                rows.append({"task": task, "variant": variant, "states": states, "n": len(values), "mean": mean,
                             "t_low": low, "t_high": high, "p_t": p_t, "values": tuple(values.tolist())})  # fmt: skip
    return pd.DataFrame(rows, columns=["task", "variant", "states", "n", "mean", "t_low", "t_high", "p_t", "values"])


def perturbed_seen_differences(frame: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """
    Whether claim (b)'s ranking holds off the data: per task and variant of the evaluation stage, the mean over runs of
    each run's final Spearman on its perturbed states minus its own on the seen states (paired: the same run, the same
    evaluation), with a t interval over the runs (n − 1 degrees of freedom; none from one run).

    :return: ``task, variant, n, mean, t_low, t_high, p_t, seeds`` (``p_t``: the t-test of a mean difference of 0);
        only runs that recorded both sets count, so a variant that perturbs nothing (COMBO, *Filter only*) has no row
    """
    columns = ["task", "variant", "n", "mean", "t_low", "t_high", "p_t", "seeds"]
    seen, perturbed = SPEARMAN_SETS["seen"][1], SPEARMAN_SETS["perturbed"][1]
    if seen not in frame.columns or perturbed not in frame.columns:
        return pd.DataFrame(columns=columns)
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done[seen].notna() & done[perturbed].notna()]
    rows = []
    for (task, variant), group in done.groupby(["task", "variant"], sort=False):
        group = group.sort_values("seed", kind="stable")
        differences = (group[perturbed] - group[seen]).to_numpy(dtype=float)
        mean, low, high = _mean_interval(differences, confidence)
        rows.append({"task": task, "variant": variant, "n": len(differences), "mean": mean, "t_low": low,
                     "t_high": high, "p_t": _one_sample_p(differences), "seeds": [int(s) for s in group["seed"]]})  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def in_band_table(frame: pd.DataFrame, confidence: float = 0.95) -> pd.DataFrame:
    """
    Claim (b) on the perturbed states the filter keeps (:func:`~.collect.in_band_summary`), descriptive: per task and
    variant of the evaluation stage with a perturbed set, over its finished runs, the mean share of the candidates
    inside the band; over the runs that kept enough of them (:data:`~.collect.MIN_IN_BAND`), the geometric mean of
    their median true error over the in-band seen states' (its t interval taken on the log ratio, so it stays
    positive), the mean share of them above the seen states' tail quantile, and the mean Spearman among them (on
    Fisher's z scale).

    :return: ``task, variant, n, share, shares, n_kept, ratio, ratio_low, ratio_high, ratios, tail_share, tail_shares, rho,
        rho_low, rho_high, rhos`` (``shares`` / ``ratios`` / ``tail_shares`` / ``rhos``: the runs' own values, in seed order;
        ``n_kept``: the runs that kept enough; NaN intervals from one value, NaN ratio, tail and ``rho`` where no run
        kept enough); a table without the columns (one from before they were recorded) gives no rows
    """
    columns = ["task", "variant", "n", "share", "shares", "n_kept", "ratio", "ratio_low", "ratio_high", "ratios",
               "tail_share", "tail_shares", "rho", "rho_low", "rho_high", "rhos"]  # fmt: skip
    share_column, ratio_column, tail_column, rho_column = IN_BAND_KEYS
    if not set(IN_BAND_KEYS) <= set(frame.columns):
        return pd.DataFrame(columns=columns)
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done[share_column].notna()]
    rows = []
    for (task, variant), group in done.groupby(["task", "variant"], sort=False):
        group = group.sort_values("seed", kind="stable")
        shares = group[share_column].to_numpy(dtype=float)
        kept = group[group[ratio_column].notna() & (group[ratio_column] > 0)]
        ratios = kept[ratio_column].to_numpy(dtype=float)
        tails = kept[tail_column].to_numpy(dtype=float)
        rhos = kept[rho_column].dropna().to_numpy(dtype=float)
        ratio = ratio_low = ratio_high = math.nan
        if len(ratios):
            ratio, ratio_low, ratio_high = (math.exp(v) for v in _mean_interval(np.log(ratios), confidence))
        rho = rho_low = rho_high = math.nan
        if len(rhos):
            rho, rho_low, rho_high = _correlation_interval(rhos, confidence)
        rows.append({"task": task, "variant": variant, "n": len(shares), "share": float(shares.mean()),
                     "shares": tuple(shares.tolist()), "n_kept": len(ratios), "ratio": ratio, "ratio_low": ratio_low,
                     "ratio_high": ratio_high, "ratios": tuple(ratios.tolist()),
                     "tail_share": float(tails.mean()) if len(tails) else math.nan, "tail_shares": tuple(tails.tolist()),
                     "rho": rho, "rho_low": rho_low, "rho_high": rho_high, "rhos": tuple(rhos.tolist())})  # fmt: skip
    return pd.DataFrame(rows, columns=columns)
