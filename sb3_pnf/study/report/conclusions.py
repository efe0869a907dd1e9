"""
The report's judgements, as prose: what a paired comparison resolves, the answer to each of the paper's questions,
the tasks at the floor, the scale an answer holds at, and the caveats that follow from the numbers (too few runs for
aggregates, degenerate bootstraps). Every function is pure: it takes numbers computed by :mod:`.statistics` and
returns the sentence(s); no other module of the report writes a judgement.

Questions 1 to 3 and the controls are each answered by paired comparisons (:func:`paired_answer` per task,
:func:`verdict` for the summary, :func:`summary_line`); question 4 by the per-run distances (:func:`distance_answer`,
:func:`missing_distances_answer`).

A comparison is a row of :func:`~sb3_pnf.study.report.statistics.paired_comparisons` (a ``pd.Series``, or any
mapping with its fields: ``n``, ``mean``, ``t_low``, ``t_high``, ``p_two_sided``, ``confidence`` and, optionally,
``other_copy_seeds``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from sb3_pnf.common.stats import row_decimals

if TYPE_CHECKING:
    from sb3_pnf.study.report.statistics import AggregateGate, FinalDraw, Multiplicity

#: A row of :func:`~sb3_pnf.study.report.statistics.paired_comparisons`: ``pd.Series`` or a mapping of its fields.
Comparison = Mapping[str, Any]

#: The summary's verdict for a comparison whose variant (or the one it is compared with) waits for a tuning choice.
WAITS = "waits for tuning"


#: A comparison's p-values adjusted for the number its section makes: (Holm-adjusted p, Benjamini–Hochberg q), from
#: :func:`~sb3_pnf.study.report.statistics.multiplicity`; None where the comparison is not counted.
Adjusted = tuple[float, float]


def _p(value: float) -> str:
    """A p-value after its name: "= 0.113", or "< 0.001" (three decimals would print 0.000, as if it were 0)."""
    return "< 0.001" if value < 0.0005 else f"= {value:.3f}"


def adjusted_words(adjusted: Adjusted, resolved: bool, alpha: float = 0.05) -> str:
    """
    A comparison's p-values adjusted for the section's number of comparisons and, for one resolved unadjusted
    (``resolved``), whether that holds under each adjustment.
    """
    holm, bh = adjusted
    said = f"Holm p {_p(holm)}, BH q {_p(bh)}"
    if not resolved:
        return said
    # Holm's adjusted p is never below BH's q: holding under Holm, it holds under both
    holds = "both" if holm <= alpha else "BH only" if bh <= alpha else "neither"
    return f"{said}: holds under {holds}"


def _resolved(comparison: Comparison) -> bool:
    """Whether the t interval of the paired difference excludes 0."""
    return comparison["t_low"] > 0 or comparison["t_high"] < 0


def verdict(comparison: Comparison | None, variant: str, adjusted: Adjusted | None = None, alpha: float = 0.05) -> str:
    """
    What a paired comparison resolves, in a few words (the summary of the questions).

    :param comparison: the comparison of ``variant`` with the other variant (None: no paired seed)
    :param variant: the variant compared (named when it is resolved higher or lower)
    :param adjusted: its Holm-adjusted p and BH q among the section's comparisons (None: not counted, or not known):
        a difference resolved unadjusted that neither adjustment holds is said without emphasis, "only unadjusted",
        so a reader skimming the summary does not take it for a finding
    """
    if comparison is None:
        return "no paired seed yet"
    if comparison["n"] < 2:
        return "one seed only"
    if _resolved(comparison):
        side = "higher" if comparison["t_low"] > 0 else "lower"
        if adjusted is not None and min(adjusted) > alpha:  # BH's q is never above Holm's p: min is BH's
            return f"{variant} {side} only unadjusted"
        return f"{variant} *{side}*"
    return "not resolved"


def _what(variant: str, other: str, quantity: str, task: str) -> str:
    return f"{variant} − {other}, {quantity}, on {task}"


def paired_answer(
    comparison: Comparison | None,
    variant: str,
    other: str,
    quantity: str,
    task: str,
    fmt: str | None = None,
    descriptive: str | None = None,
    unpaired: Sequence[int] = (),
    adjusted: Adjusted | None = None,
) -> str:
    """
    One sentence (a Markdown bullet): the paired difference, its t interval, its p-value, what it resolves and, for a
    counted comparison, whether that holds once adjusted for the section's number of comparisons.

    :param comparison: ``variant`` against ``other`` on ``task`` (None: no seed has finished both, or, with
        ``unpaired``, every seed that has was trained on different inputs)
    :param unpaired: the seeds both finished on different dataset copies or dynamics fits, where no seed pairs
    :param quantity: what is compared, in words (e.g. "final normalised score")
    :param fmt: the format of the difference and its interval (None: :func:`difference_format`)
    :param descriptive: the mark of a comparison outside the verdicts (:func:`unsettled`), said right after what is
        compared; None: a counted comparison
    :param adjusted: its Holm-adjusted p and BH q among the section's comparisons (None: not counted, or not known)
    """
    what = _what(variant, other, quantity, task) + (f" — {descriptive}" if descriptive else "")
    row = comparison
    f = fmt or (difference_format(row) if row is not None else "+.2f")
    if row is None and unpaired:
        return (
            f"* {what}: no pair: seed {', '.join(map(str, unpaired))} finished both, but its two runs were trained on "
            "different copies of the dataset or fits of the dynamics, so their difference would compare the inputs too."
        )
    if row is None:
        return f"* {what}: no seed has finished both yet."
    if row["n"] < 2:
        return f"* {what}: {row['mean']:{f}} from one seed: no interval, no conclusion."
    if _resolved(row):
        side = "higher" if row["t_low"] > 0 else "lower"
        # a descriptive comparison's final values were read before a curve settled: a direction, not a verdict
        judged = (f"{variant} ended {side}, a direction read before the curves settled, not a verdict (the t interval "
                  "excludes 0" if descriptive else f"{variant} is {side} (the t interval excludes 0")  # fmt: skip
        # The sign-flip test makes no normality assumption; with few seeds it cannot reach small p-values at all.
        smallest = 2.0 ** (1 - row["n"])
        if row["p_two_sided"] <= 0.05:
            judged += "; so does the sign-flip test)"
        elif row["p_two_sided"] <= smallest:
            judged += (
                f"; every seed agrees in sign, which at {row['n']} seeds is the sign-flip test's smallest p-value, "
                f"{smallest:.3g}: it cannot reach 0.05 below 6 seeds)"
            )
        else:
            judged += "; not every seed's difference has its sign, and the sign-flip test does not confirm it)"
    else:
        judged = "no difference resolved at this number of seeds"
    level = round(100 * row["confidence"])
    crossed = list(row.get("other_copy_seeds") or [])
    copies = (
        f" (seed {', '.join(map(str, crossed))} left out: its two runs were trained on different copies of the dataset "
        "or fits of the dynamics)"
        if crossed
        else ""
    )
    # The t-test p is the one the multiplicity adjustment takes (the interval's own test); the sign-flip p beside it.
    t_p = f"t-test p {_p(row['p_t'])}, " if "p_t" in row and math.isfinite(row["p_t"]) else ""
    once = (
        f"; adjusted for the number of comparisons, {adjusted_words(adjusted, _resolved(row))}" if adjusted is not None else ""
    )
    return (
        f"* {what}: {row['mean']:{f}}, {level} % t interval [{row['t_low']:{f}}, {row['t_high']:{f}}] over "
        f"{row['n']} paired seeds{copies}, {t_p}sign-flip p = {row['p_two_sided']:.3f} (two-sided): {judged}{once}."
    )


def waiting_answer(variant: str, other: str, quantity: str, task: str) -> str:
    """The sentence for a comparison that cannot be made yet: one of its variants waits for a tuning choice."""
    return f"* {_what(variant, other, quantity, task)}: waits for the tuning choice."


def difference_format(comparison: Comparison) -> str:
    """
    The format of a paired difference and its t interval, as the comparison tables write them, so a quoted verdict
    reads as its table row does: the decimals its task's rows share (``decimals``, from
    :func:`~sb3_pnf.study.report.statistics.paired_comparisons`), else one for the three
    (:func:`~sb3_pnf.common.stats.row_decimals` of them): three significant digits of the widest, at least one decimal.
    """
    shared = comparison.get("decimals")
    if shared is not None and shared == shared:  # absent (or NaN) in a comparison made elsewhere, e.g. by hand
        return f"+.{int(shared)}f"
    return interval_format(comparison)


def interval_format(comparison: Comparison) -> str:
    """
    One format for a difference and its t interval: the decimals that give the widest of the three three significant
    digits (:func:`~sb3_pnf.common.stats.row_decimals`), so "+0.29 [-0.83, +1.40]", not "+0.287 [-0.825, +1.4]".
    """
    values = [comparison["mean"], comparison.get("t_low", math.nan), comparison.get("t_high", math.nan)]
    return f"+.{row_decimals(values)}f"


def where_text(
    task: str, comparison: Comparison | None, fmt: str | None = None, adjusted: Adjusted | None = None
) -> str:
    """
    A task in a summary line: with its number of paired seeds and, from two on, the mean difference and its t
    interval, so a quoted verdict carries its interval whichever way it points; a resolved one also says whether it
    holds once adjusted for the number of comparisons (``adjusted``).
    """
    if comparison is None:
        return task
    if comparison["n"] < 2:
        return f"{task} ({comparison['n']})"
    f = fmt or difference_format(comparison)
    once = f"; {adjusted_words(adjusted, resolved=True)}" if adjusted is not None and _resolved(comparison) else ""
    interval = f"{comparison['mean']:{f}} [{comparison['t_low']:{f}}, {comparison['t_high']:{f}}]"
    return f"{task} ({comparison['n']}: {interval}{once})"


def summary_line(label: str, variant: str, other: str, quantity: str, verdicts: Mapping[str, Sequence[str]]) -> str:
    """
    One line of the summary: a comparison's verdicts and where each holds.

    :param label: the question's short name ("Q1", "Controls")
    :param verdicts: verdict (:func:`verdict`, or :data:`WAITS`) -> the tasks it holds on (:func:`where_text`: with
        their paired seeds, mean difference and t interval)
    """
    said = "; ".join(f"{judged} on {', '.join(where)}" for judged, where in verdicts.items())
    return f"* {label} · {variant} vs {other}, {quantity}: {said}."


def distance_answer(
    comparison: Comparison, variant: str, baseline: str, quantity: str, task: str, adjusted: Adjusted | None = None
) -> str:
    """Question 4 on one task: the paired difference of the per-run median distances (:func:`interval_format`)."""
    return paired_answer(comparison, variant, baseline, quantity, task, fmt=interval_format(comparison), adjusted=adjusted)


def missing_distances_answer(variant: str, baseline: str, quantity: str, task: str, missing: Sequence[str]) -> str:
    """
    Question 4 on a task where no seed has the distances of both variants.

    :param missing: the variants with no distances at all (empty: both have some, for different seeds)
    """
    why = (f"{missing[0]}: no model of a finished run on this machine, none recorded" if missing
           else "they are known for different seeds")  # fmt: skip
    return f"* {_what(variant, baseline, quantity, task)}: no seed has the distances of both here ({why})."


def floor_sentence(task: str, variants: int, best: str, best_mean: float, floor: float, q_unsettled: bool = False) -> str:
    """
    A task whose every variant scores near a random policy (:func:`~.statistics.floor_tasks`): its score
    comparisons say little about the methods.

    :param variants: how many variants have finished runs there
    :param best: the variant with the highest mean final score, ``best_mean``
    :param floor: the score no variant's mean reaches
    :param q_unsettled: the convergence pilot's dataset-Q curve of the task had not settled (its dataset Q
        comparisons are descriptive too)
    """
    critic = (
        "its dataset Q-value comparisons are descriptive too (the pilot's dataset-Q curve had not settled)."
        if q_unsettled
        else "its dataset Q-value comparisons still say what PnF did to the critic."
    )
    return (
        f"At the floor on {task}: no variant's mean final score reaches {floor:g} (0 is a random policy, "
        f"100 an expert; of the {variants} variants with finished runs the highest is {best}'s, "
        f"{best_mean:.1f}): every policy fails there at "
        f"this scale, so its score comparisons say little about the methods; {critic}"
    )


def scale_sentence(
    steps: int, paper_steps: int, settings: Sequence[str] | None = None, datasets: Sequence[str] | None = None
) -> str:
    """
    The scale the answers hold at: ``steps`` gradient steps per run beside the paper's ``paper_steps`` and, where
    known (:func:`~.scale.study_scale`), the settings and datasets that differ from the defaults.
    """
    budget = f"{steps:,} gradient steps per run" + (
        f" against the paper's 500 epochs (read as {paper_steps:,} at 1,000 steps an epoch)" if steps < paper_steps else ""
    )
    if settings is None or datasets is None:
        return f"Scale: these runs are {budget}; an answer holds at that scale, not at the paper's."
    networks = (f"with other settings than this package's COMBO defaults (each as the study set it, against this "
                f"package's default, not the paper's: {'; '.join(settings)})" if settings
                else "at this package's COMBO defaults")  # fmt: skip
    data = "on reduced datasets (" + "; ".join(datasets) + ")" if datasets else "on datasets of their recipes' full size"
    reduced = steps < paper_steps or settings or datasets
    ending = "; an answer holds at that scale, not at the paper's." if reduced else "."
    return f"Scale: these runs are {budget}, {networks}, {data}{ending}"


def no_aggregates_note(gate: AggregateGate) -> str:
    """Why rliable aggregates nothing (a closed :class:`~.statistics.AggregateGate`), and what to read instead."""
    if not gate.variants:
        return "No rliable aggregates: no variant runs on every task."
    min_runs = gate.min_runs
    if gate.short:
        listed = "; ".join(f"{task} × {variant}: {n}" for (task, variant), n in gate.short.items())
        # the variants that run on every task: a control run on some tasks only is not aggregated at all
        over = f"the variants run on every task, {', '.join(gate.variants)}"
        return (
            f"No rliable aggregates: they are reported only where every task × variant ({over}) has at least {min_runs} "
            f"finished runs (from fewer, the stratified bootstrap resamples a handful of runs per task, and its interval "
            f"says more about those few than about the variant). Finished runs below that: {listed}. The per-seed "
            "values are shown instead; the paired comparisons above are the statistics to read at this size."
        )
    seeds = gate.complete_seeds
    return (
        f"No rliable aggregates: only {len(seeds)} seeds finished every task for every variant (seeds "
        f"{', '.join(map(str, seeds)) or 'none'}); the paired, stratified bootstrap needs {min_runs}. The per-seed "
        "values are shown instead."
    )


def degenerate_pairs_note(named: Sequence[str]) -> str:
    """The paired comparisons (``named``: "VARIANT on TASK") whose bootstrap interval has zero width, and why."""
    return (
        f"Degenerate bootstrap ({', '.join(named)}): every paired difference is the same, so every resample gives the "
        "same mean and the interval has zero width; that is a property of the few values, not certainty."
    )


def descriptive_aggregates_note(seeds: int, min_seeds: int) -> str:
    """The rliable intervals from fewer than ``min_seeds`` seeds per task: description, not a confidence interval."""
    return (
        f"With {seeds} seeds per task the stratified bootstrap resamples {seeds} runs per task: its percentile intervals "
        f"are shown for description only (below {min_seeds} seeds per task they are narrower than their nominal 95 % "
        "and cover less); the paired t intervals of the questions are the statistics to read."
    )


def unsettled_aggregates_note(tasks: Sequence[str]) -> str:
    """The aggregates pool final scores of ``tasks`` whose score curve the convergence pilot had not seen settle."""
    return (
        f"The aggregates pool every task's final scores, {', '.join(tasks)} included, whose score curve had not settled "
        "in the convergence pilot within these runs' steps: there they compare learning speeds as much as final "
        "policies."
    )


def narrow_bootstrap_note(min_seeds: int) -> str:
    """Below ``min_seeds`` paired seeds the percentile bootstrap is too narrow: the t interval is the one to read."""
    return (
        "The percentile bootstrap is shown for description only: it never reaches beyond the observed differences "
        "(from 3 seeds or fewer its 2.5 and 97.5 percentiles are the smallest and the largest difference: a resample "
        f"of the smallest alone has chance 1/n^n, at least 1/27, above 2.5 %) and below {min_seeds} paired seeds it "
        "is narrower than the t interval and covers less than its nominal level, too narrow: read the t interval, "
        "which the verdicts use."
    )


def degenerate_aggregates_note(named: Sequence[str]) -> str:
    """The rliable intervals of zero width (``named``, :func:`~.statistics.degenerate_intervals`), and why."""
    return (
        f"Degenerate bootstrap distributions ({'; '.join(named)}): every resample gave the same value, so the "
        "interval has zero width. It reflects the few runs (e.g. all of one variant's runs below all of the "
        "other's in every resample), not certainty."
    )


def multiplicity_sentences(counts: Multiplicity, names: Sequence[str], descriptive: int = 0) -> list[str]:
    """
    How many comparisons the questions make, how many resolve unadjusted and how many survive an adjustment for their
    number (Holm: family-wise; Benjamini–Hochberg: false discovery rate), naming those that survive.

    :param counts: :func:`~sb3_pnf.study.report.statistics.multiplicity` of the comparisons' t-test p-values
    :param names: each comparison, in the same order
    :param descriptive: how many comparisons with at least two paired seeds are shown as descriptive only (not in
        ``counts``), said as left out
    """
    if counts.n == 0:
        left_out = (f"; the {descriptive} descriptive {'one' if descriptive == 1 else 'ones'} with two or more are left "
                    "out" if descriptive else "")  # fmt: skip
        return [f"Multiplicity: none of the comparisons these answers count has two paired seeds yet{left_out}; "
                "nothing to adjust."]  # fmt: skip
    level = f"{counts.alpha:g}"
    survivors = [name for name, (_, holm, _) in zip(names, counts.adjusted, strict=True) if holm <= counts.alpha]
    bh_only = [name for name, (_, holm, bh) in zip(names, counts.adjusted, strict=True) if bh <= counts.alpha < holm]
    chance = counts.alpha * counts.n
    text = (
        f"Multiplicity: these answers make {counts.n} comparison{'' if counts.n == 1 else 's'} with at least two "
        "paired seeds"
        + (f", leaving out {descriptive} descriptive comparison{'' if descriptive == 1 else 's'} with two or more "
           "paired seeds" if descriptive else "")
        + f"; {counts.unadjusted} "
        f"resolve unadjusted (t-test p ≤ {level}, the t interval excluding 0), where chance alone would give about "
        f"{chance:.2f} ({counts.n} × {level}) if no variant differed. Adjusted for their number, {counts.holm} hold "
        "under Holm's step-down "
        f"(family-wise error {level}) and {counts.bh} under Benjamini–Hochberg (false discovery rate {level})"
    )
    if survivors:
        text += ": " + "; ".join(survivors)
    if bh_only:
        text += f"; under Benjamini–Hochberg only: {'; '.join(bh_only)}"
    return [text + "."]


#: Claim (b)'s sets of states (:data:`~sb3_pnf.study.report.collect.SPEARMAN_SETS`), as the sentences name them.
STATES = {
    "rollout": "on model-rollout transitions",
    "seen": "on seen states",
    "perturbed": "on perturbed states",
}


def no_true_error_sentence(task: str, supported: bool) -> str:
    """A task with finished runs but no true model error recorded: why claim (b) has no numbers there."""
    why = (
        "its observations do not determine the simulator's state, so the true one-step error cannot be computed "
        "(`sb3_pnf.envs.simulator`)"
        if not supported
        else "its runs' diagnostics recorded none"
    )
    return f"* {task}: claim (b) not measured: {why}."


def share_text(share: float) -> str:
    """
    A share as a percentage, with one decimal within 1 % of either end, so that a handful of perturbed states does
    not read "0%" nor the seen states beside them "100%".
    """
    return f"{share:.1%}" if 0 < share < 0.01 or 0.99 < share < 1 else f"{share:.0%}"


#: Below this many runs, claim (b)'s sentences list each run's own correlation beside the interval over them.
FEW_RUNS = 5


def uncertainty_error_sentence(
    task: str,
    variant: str,
    n: int,
    mean: float,
    low: float,
    high: float,
    states: str | None = None,
    adjusted: Adjusted | None = None,
    p: float | None = None,
    values: Sequence[float] | None = None,
) -> str:
    """
    Claim (b) for one task, variant and set of states, from :func:`~sb3_pnf.study.report.statistics.claim_b_table`:
    how strongly the ensemble's uncertainty ranks the true model error there, with its interval over runs.

    :param states: the set (a key of :data:`STATES`), named in the sentence; None names none
    :param adjusted: its Holm p and BH q among claim (b)'s intervals (:func:`claim_b_multiplicity_sentence`)
    :param p: its unadjusted t-test p-value, said before the adjusted ones
    :param values: the runs' own correlations, listed beside an interval over fewer than :data:`FEW_RUNS` runs (whose
        width says more about how alike the runs are than about the correlation)
    """
    where = f"* {task}, {variant}" + (f", {STATES[states]}" if states else "")
    return _spearman_sentence(
        where, "Spearman", n, mean, low, high, scale=" (taken on Fisher's z, transformed back)", adjusted=adjusted, p=p,
        values=values,
        above="the uncertainty ranks the true error: the interval excludes 0",
        below="the uncertainty ranks the true error backwards: the interval excludes 0 below",
        neither="its interval includes 0, so even its sign is not resolved at this number of runs (which does not say "
        "that it is near 0)",
    )  # fmt: skip


def perturbed_seen_sentence(
    task: str,
    variant: str,
    n: int,
    mean: float,
    low: float,
    high: float,
    adjusted: Adjusted | None = None,
    p: float | None = None,
) -> str:
    """
    Whether claim (b)'s ranking holds off the data, from
    :func:`~sb3_pnf.study.report.statistics.perturbed_seen_differences`: the mean over runs of each run's Spearman on
    its perturbed states minus its own on the seen states, with its interval over runs.
    """
    where = f"* {task}, {variant}, perturbed − seen states (paired: each run's own two sets)"
    return _spearman_sentence(
        where, "Spearman difference", n, mean, low, high, adjusted=adjusted, p=p,
        above="higher off the data than on it: the interval excludes 0; but a rank correlation grows with the spread "
        "of the set it is taken over, and the two sets' spreads are not compared here, so this is not by itself a "
        "better ranking",
        below="lower off the data than on it: the interval excludes 0 below; but a rank correlation shrinks with the "
        "spread of the set it is taken over, and the two sets' spreads are not compared here, so this is not by "
        "itself a worse ranking",
        neither="no difference between the two sets resolved at this number of runs",
    )  # fmt: skip


def in_band_sentence(task: str, variant: str, row: Any, min_kept: int, tail_quantile: float) -> str:
    """
    Claim (b) on the perturbed states the filter keeps, from one row of
    :func:`~sb3_pnf.study.report.statistics.in_band_table`: their share of the candidates and, over the runs with at
    least ``min_kept`` of them, their median true error against the in-band seen states', the share of them in the
    seen states' error tail and the rank correlation among them. Descriptive: numbers and intervals, no verdict (no
    adjusted p-values: outside claim (b)'s count).

    :param min_kept: the fewest kept states a run's numbers are taken on (:data:`~.collect.MIN_IN_BAND`)
    :param tail_quantile: the seen states' error quantile the tail share counts above (:data:`~.collect.TAIL_QUANTILE`)
    """
    n, n_kept = int(row.n), int(row.n_kept)
    runs = f"{n} run{'s' if n != 1 else ''}"

    def listed(values: Sequence[float], text: Any) -> str:  # each run's own values, beside a mean over few runs
        return f"; per run {', '.join(text(v) for v in values)}" if 1 < len(values) < FEW_RUNS else ""

    def times(value: float) -> str:  # a bound just off 1 keeps a third decimal, so "[1.00×" never reads as excluding 1
        return f"{value:.3f}×" if round(value, 2) == 1.0 and value != 1.0 else f"{value:.2f}×"

    where = f"* {task}, {variant}"
    if not any(v > 0 for v in row.shares):
        return f"{where}: none of the perturbation candidates lies inside the band, in any of {runs}."
    text = (
        f"{where}: {share_text(row.share)} of the perturbation candidates lie inside the band (mean over {runs}"
        f"{listed(row.shares, share_text)})"
    )
    if n_kept == 0:
        return text + f"; no run has {min_kept} or more of them, too few to compare their errors."
    interval = (
        f"; 95 % t interval on the log ratio [{times(row.ratio_low)}, {times(row.ratio_high)}]"
        if math.isfinite(row.ratio_low)
        else "; one run: no interval"
    )
    alike = f"{1 - tail_quantile:.0%} where the two err alike"
    text += (
        f". Over the {n_kept} of {runs} with {min_kept} or more: their median true one-step error is {times(row.ratio)} "
        f"that of the seen states inside the same band (geometric mean{listed(row.ratios, times)}{interval}); "
        f"{row.tail_share:.0%} of them err above the {tail_quantile:.0%} quantile of those seen states' errors ({alike}"
        f"{listed(row.tail_shares, lambda v: f'{v:.0%}')})"
    )
    if math.isfinite(row.rho):
        spread = (
            f", 95 % t interval on Fisher's z [{row.rho_low:+.2f}, {row.rho_high:+.2f}]"
            if math.isfinite(row.rho_low)
            else ""
        )
        text += f"; Spearman among them {row.rho:+.2f}{spread}{listed(row.rhos, lambda v: f'{v:+.2f}')}"
    return text + "."


def _spearman_sentence(
    where: str,
    what: str,
    n: int,
    mean: float,
    low: float,
    high: float,
    above: str,
    below: str,
    neither: str,
    scale: str = "",
    adjusted: Adjusted | None = None,
    p: float | None = None,
    values: Sequence[float] | None = None,
) -> str:
    """
    A mean over runs with its t interval, judged by the side of 0 the interval lies on (no interval from one run).
    Over fewer than :data:`FEW_RUNS` runs each run's own value (``values``) is listed after the number of runs.

    :param scale: where the mean and interval were taken, said after "t interval" (e.g. " on Fisher's z scale")
    :param adjusted: its Holm p and BH q among the section's intervals, said after the judgement (None: not counted)
    :param p: the interval's own t-test p-value, said before the adjusted ones (None: not said)
    """
    def shown(value: float) -> str:  # a value that rounds to 0 has no sign ("+0.00", not "-0.00")
        return f"{0.0 if round(value, 2) == 0 else value:+.2f}"

    if n < 2 or not math.isfinite(low):
        return f"{where}: {what} {shown(mean)} from one run: no interval."
    resolved = low > 0 or high < 0
    judged = above if low > 0 else below if high < 0 else neither
    raw = f"; t-test p {_p(p)}" if p is not None and math.isfinite(p) else ""
    once = f"; adjusted for the number of intervals, {adjusted_words(adjusted, resolved)}" if adjusted is not None else ""
    once = raw + once
    interval = f"[{shown(low)}, {shown(high)}]"
    each = f" (per run: {', '.join(shown(v) for v in values)})" if values is not None and len(values) < FEW_RUNS else ""
    return f"{where}: {what} {shown(mean)}, 95 % t interval{scale} {interval} over {n} runs{each}: {judged}{once}."


def claim_b_multiplicity_sentence(counts: Multiplicity, shared_fits: bool) -> str:
    """
    How many intervals claim (b) gives, how many exclude 0 unadjusted and how many once adjusted for their number;
    with ``shared_fits``, that its variants' rows of a task are not independent evidence.

    :param counts: :func:`~sb3_pnf.study.report.statistics.multiplicity` of the intervals' t-test p-values
    :param shared_fits: whether several variants of a task were measured on the same dynamics fits (each seed's runs
        share one)
    """
    level = f"{counts.alpha:g}"
    text = (
        f"Multiplicity: claim (b) gives {counts.n} intervals over two or more runs; {counts.unadjusted} exclude 0 "
        f"unadjusted (t-test p ≤ {level}), {counts.holm} once adjusted for their number under Holm's step-down and "
        f"{counts.bh} under Benjamini–Hochberg."
    )
    if shared_fits:
        text += (
            " The runs of one seed share one dynamics fit, so on a task the variants' rows measure the same few "
            "ensembles (under different policies, and for PnF on its own perturbed states): rows that agree across "
            "variants are one piece of evidence per fit, not one per variant."
        )
    return text


# ---------------------------------------------------------------------------------------------------- the pilot's gate
#: How a comparison the pilot does not back is marked: its sentence is descriptive, outside the verdicts.
NO_PILOT = "descriptive: no pilot verdict"


def unsettled(verdict: Mapping[str, Any] | None, steps: int | None = None) -> str | None:
    """
    Whether a convergence pilot backs comparing a final value at ``steps`` gradient steps: None where it does, else the
    mark of a descriptive comparison ("descriptive: the pilot's curve had not settled (its reason)", or
    :data:`NO_PILOT`).

    :param verdict: the pilot's verdict on the curve of that value (``by_metric`` of
        :func:`~sb3_pnf.study.convergence.pilot_verdicts`: ``converged``, ``budget``, ``reason``); None: no pilot ran
        the task
    :param steps: the gradient steps of the runs compared (None: unknown); a curve that settled only beyond them had
        not settled where the runs stopped
    """
    if verdict is None:
        return NO_PILOT
    reason = str(verdict.get("reason", "")).rstrip(".")
    budget = verdict.get("budget")
    if not verdict.get("converged"):
        return f"descriptive: the pilot's curve had not settled ({reason})"
    if steps is not None and budget is not None and int(budget) > steps:
        return (
            f"descriptive: the pilot's curve had not settled (at these runs' {steps:,} steps: the pilot's {reason}, "
            "beyond them)"
        )
    return None


def own_unsettled(moving: Mapping[str, str]) -> str:
    """
    The mark of a comparison whose variants' own curves in the study still moved at their end.

    :param moving: each such variant -> how its curve moved (the numbers of :class:`~.pilot.OwnCurve`)
    """
    said = "; ".join(f"{variant}'s moved {how}" for variant, how in moving.items())
    whose = "a compared variant's own curve" if len(moving) == 1 else "the compared variants' own curves"
    return f"descriptive: {whose} had not settled in this study ({said})"


def own_curve_cell(flat: bool | None, reason: str) -> str:
    """
    The pilot section's cell for a variant's own curve: whether it had settled at its end, with the numbers (None:
    not judged, the reason says why).
    """
    return reason if flat is None else f"{'settled' if flat else 'still moving'}: {reason}"


def pilot_cell(verdict: Mapping[str, Any] | None, steps: int | None = None) -> str:
    """The pilot section's cell for one task and curve: whether its comparisons count, and the pilot's reason."""
    if verdict is None:
        return "no pilot verdict: descriptive"
    reason = str(verdict.get("reason", "")).rstrip(".")
    return f"{'descriptive' if unsettled(verdict, steps) else 'counted'}: {reason}"


def left_out_note(left_out: Sequence[tuple[str, bool | str]]) -> str:
    """
    Below the short verdicts: the comparisons left out of them and of the multiplicity count, and why (the sentences
    below and the pilot section give each curve's reason).

    :param left_out: (the comparison, why: True, the pilot's curve had not settled; False, no pilot verdict; "own",
        a compared variant's own curve in the study had not)
    """
    unsettled_ones = [what for what, why in left_out if why is True]
    unpiloted = [what for what, why in left_out if why is False]
    own = [what for what, why in left_out if why == "own"]
    why = [
        *([f"The pilot's curve had not settled: {'; '.join(unsettled_ones)}."] if unsettled_ones else []),
        *([f"No pilot verdict: {'; '.join(unpiloted)}."] if unpiloted else []),
        *([f"A variant's own curve had not settled: {'; '.join(own)}."] if own else []),
    ]
    return (
        f"Left out of these verdicts and of the multiplicity count, shown below as descriptive only ({len(left_out)} "
        "comparisons, of any number of paired seeds; "
        f"a final value read before its curve settled compares learning speeds, not final policies). {' '.join(why)}"
    )


def final_draw_sentence(draw: FinalDraw, alpha: float = 0.05) -> str:
    """
    Beside the re-evaluated scores: whether the final evaluations' episodes lay above the rest of their re-evaluations
    more often than chance gives, judged over (task, seed) groups (:class:`~.statistics.FinalDraw`).
    """
    runs = f"{draw.runs_above} of {draw.runs} runs"
    said = (
        "Each final evaluation's episodes against the rest of the same run's re-evaluation (whose first episodes they "
        f"are): the final ones score higher in {runs} (mean difference {draw.mean_gap:+.1f} normalised). The runs of "
        "one task and seed are evaluated from the same seed, so their final evaluations start from the same states "
        f"and count as one draw: higher in {draw.groups_above} of {draw.groups} task-seed groups, two-sided sign test "
        f"p = {draw.p:.2f}"
    )
    if math.isnan(draw.p):  # every group tied
        return said + "."
    if draw.p > alpha:
        return said + (
            ": no sign that the final evaluations drew easier or harder episodes than chance gives; a difference "
            "between the two tables is that draw's noise."
        )
    side = "easier" if draw.groups_above * 2 > draw.groups else "harder"
    return said + (
        f": the final evaluations drew {side} episodes more often than chance gives, so the final scores lean "
        f"{'high' if side == 'easier' else 'low'}: read them beside these."
    )


def claim_a_sentence(counted: Sequence[str], descriptive: Mapping[str, bool | str], tuned: Sequence[str]) -> str:
    """
    Below the short verdicts: where claim (a), PnF-Qgrad's final dataset Q below COMBO's, is judged by a counted
    comparison, and whether any of those tasks is one PnF was not tuned on. On a tuning task the configuration was
    chosen for its lowest dataset Q there (on other seeds), so a lower dataset Q on its evaluation seeds is in part the
    selection carried over; only a transfer task is free of it.

    :param counted: the tasks whose comparison counts in the verdicts (paired seeds, curves settled)
    :param descriptive: the tasks whose comparison is descriptive, and why (as :func:`left_out_note` takes it)
    :param tuned: the tasks PnF was tuned on
    """
    if not counted and not descriptive:
        return ""
    why = {True: "the pilot's dataset-Q curve had not settled", False: "no pilot verdict",
           "own": "a compared variant's own dataset-Q curve had not settled"}  # fmt: skip
    on_tuned = [task for task in counted if task in tuned]
    transfer = [task for task in counted if task not in tuned]
    parts = []
    if on_tuned:
        parts.append(
            f"counted on {', '.join(on_tuned)}, the task PnF was tuned on (its configuration chosen there for the lowest "
            "dataset Q, on the tuning seeds: part of a lower value on its evaluation seeds is that selection carried over)"
        )
    if transfer:
        parts.append(f"counted on the transfer task{'s' if len(transfer) > 1 else ''} {', '.join(transfer)}")
    if descriptive:
        parts.append(
            "descriptive on "
            + "; ".join(f"{task} ({why.get(reason, str(reason))})" for task, reason in descriptive.items())
        )
    verdict_on_transfer = (
        "" if transfer else ": no counted comparison judges claim (a) on a task PnF was not tuned on"
    )
    return f"Claim (a), PnF-Qgrad's final average dataset Q-value below COMBO's: {'; '.join(parts)}{verdict_on_transfer}."


def move_note(
    variant: str, moves: Mapping[str, tuple[float, float, int]], seeds: Sequence[int] | None = None
) -> str:
    """
    Beside a distance answer: how far each PnF variant moved its start states at its runs' last rollout (mean ± s.e.
    over its runs). A variant that moves its states farther puts them farther from the data whatever its direction, so
    the distances of two variants say something about the direction only where their moves are alike.

    :param seeds: the seeds the moves are over (the comparison's), named; None: every finished run's
    """
    if not moves:
        return ""

    def said(mean: float, se: float, n: int) -> str:  # the s.e. at the mean's decimals: 1.02 ± 0.10, not ± 0.1
        if n == 1:
            return f"{mean:.3g} (1 run, no s.e.)"
        d = row_decimals([mean])
        return f"{mean:.{d}f} ± {se:.{d}f} ({n} runs)"

    listed = ", ".join(f"{name} {said(*move)}" for name, move in sorted(moves.items()))
    on = f" on the seed{'s' if len(seeds) > 1 else ''} compared ({', '.join(map(str, seeds))})" if seeds else ""
    return (
        f" Move of the start states at the runs' last rollout{on} (mean ± s.e.): {listed} (a distance that follows the "
        "move is the step's, not the direction's)."
    )
