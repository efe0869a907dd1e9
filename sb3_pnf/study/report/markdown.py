"""
The report's Markdown sections laid out from computed numbers: tables (Table 1, the paired comparisons, the per-seed
values, PnF's moves), the rliable aggregates, the run count and the closing commands. What the numbers resolve is
said by :mod:`.conclusions`; these sections only place its sentences.
"""

from __future__ import annotations

import inspect
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pnf.common.stats import EXACT_MAX_N, mean_stderr
from sb3_pnf.envs.tasks import TaskSpec, UnknownTaskError, get_task, normalized_score
from sb3_pnf.pnf.combo_pnf import COMBOPnF
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report.collect import (
    OTHER_COPY_MARK,
    TAIL_FRACTION,
    evaluation_stage,
    evaluations_below,
    lacks_filter,
    lacks_perturbation,
    returns_range,
)
from sb3_pnf.study.report.conclusions import (
    degenerate_aggregates_note,
    degenerate_pairs_note,
    descriptive_aggregates_note,
    difference_format,
    final_draw_sentence,
    narrow_bootstrap_note,
    no_aggregates_note,
    share_text,
    unsettled_aggregates_note,
)
from sb3_pnf.study.report.figures import rliable_figures
from sb3_pnf.study.report.paper import PAPER_Q_WORDS, TABLE1_COLUMNS, TABLE1_SETTING, TRANSFER_CAVEAT, paper_result
from sb3_pnf.study.report.pilot import PilotGate, task_steps
from sb3_pnf.study.report.questions import QUESTIONS
from sb3_pnf.study.report.statistics import (
    aggregate_gate,
    degenerate_intervals,
    final_draw,
    paired_comparisons,
    rliable_aggregates,
    score_cell,
    score_matrices,
    score_table,
)
from sb3_pnf.study.spec import Study
from sb3_pnf.training.callbacks import ADMISSIBLE_Q_SLACK


def _markdown_value(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return "—" if not np.isfinite(value) else f"{value:.1f}"
    if value is None or value is pd.NA:
        return "—"
    return str(value).replace("|", "\\|")


def markdown_table(table: pd.DataFrame, index: bool = True) -> str:
    """A DataFrame as a Markdown table (the index as the first column unless ``index=False``)."""
    if index:
        table = table.reset_index()
    header = [str(c) for c in table.columns]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(_markdown_value(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def stage_tables(
    frame: pd.DataFrame, key: str = "final_score", waiting: set[tuple[str, str]] | frozenset = frozenset()
) -> list[str]:
    """Markdown of :func:`score_table`, one table per stage of the study (tuning, evaluation) where it has several;
    ``waiting``: the (task, variant) pairs of evaluation runs that wait for a tuning choice."""
    stages = list(frame["stage"].unique())
    lines = []
    for stage in stages:
        if len(stages) > 1:
            lines += [f"Stage `{stage}`:", ""]
        stage_waiting = waiting if stage == "evaluate" else frozenset()
        lines += [markdown_table(score_table(frame[frame["stage"] == stage], key, stage_waiting)), ""]
    return lines


def _interval_text(point: float, interval: np.ndarray) -> str:
    return f"{100 * point:.1f} [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def _p_text(p: float, n: int) -> str:
    return "—" if n < 2 or np.isnan(p) else "< 0.001" if p < 0.0005 else f"{p:.3f}"


#: Below this many paired seeds a percentile bootstrap of the mean difference undercovers (it is narrower than the t
#: interval and can exclude 0 where the t interval does not): its interval is shown as descriptive, not as a CI.
MIN_SEEDS_FOR_BOOTSTRAP_CI = 10


def _comparison_row(row: pd.Series, baseline: str, with_stage: bool, bootstrap_label: str) -> dict[str, str]:
    """One paired comparison as Markdown cells."""
    level = round(100 * row["confidence"])
    f = difference_format(row)  # the mean and both intervals alike, as the questions' sentences write them
    if row["n"] < 2:
        t_text = boot_text = "no interval from one seed"
    else:
        t_text = f"[{row['t_low']:{f}}, {row['t_high']:{f}}]"
        boot_text = (
            "degenerate (every resample equal)"
            if row["boot_degenerate"]
            else f"[{row['boot_low']:{f}}, {row['boot_high']:{f}}]"
        )
    cells = {"task": row["task"] + (f" ({row['stage']})" if with_stage else ""), "variant": row["variant"]}
    left_out = list(row.get("other_copy_seeds") or [])
    cells.update(
        {
            "seeds": ", ".join(map(str, row["seeds"])) + "".join(f", ({seed}{OTHER_COPY_MARK})" for seed in left_out),
            "mean difference": f"{row['mean']:{f}}",
            f"{level} % t interval (n−1 df)": t_text,
            bootstrap_label: boot_text,
            # the t-test's p is the interval's own test, the one the questions' verdicts and multiplicity take
            "t-test p two-sided": _p_text(row["p_t"], row["n"]) if "p_t" in row else "—",
            "sign-flip p two-sided": _p_text(row["p_two_sided"], row["n"]),
            f"sign-flip p (> {baseline})": _p_text(row["p_greater"], row["n"]),
            f"sign-flip p (< {baseline})": _p_text(row["p_less"], row["n"]),
        }
    )
    return cells


def paired_section(
    comparisons: pd.DataFrame,
    baseline: str,
    what: str,
    marks: Mapping[str, str | None] | None = None,
    descriptive: bool = False,
) -> list[str]:
    """
    Markdown of the paired comparisons of one quantity, with what cannot be concluded from few seeds.

    :param marks: per (task, variant), the convergence gate's mark of a descriptive comparison of this quantity (the
        pilot's, or a variant's own curve's; None: counted);
        None: no pilot, no column
    :param descriptive: a quantity no question judges: its p-values are said to be unadjusted and uncounted
    """
    unpaired = comparisons.attrs.get("unpaired", {})
    none_paired = "; ".join(
        f"{variant} on {task}: seed {', '.join(map(str, seeds))}" for (_, task, variant), seeds in unpaired.items()
    )
    if comparisons.empty:
        if unpaired:
            return [
                f"{what}: no pair: every seed that finished both was trained on different copies of the dataset or fits "
                f"of the dynamics ({none_paired}).",
                "",
            ]
        return [f"{what}: no seed has finished both a variant and {baseline} yet.", ""]
    with_stage = comparisons["stage"].nunique() > 1
    level = round(100 * float(comparisons["confidence"].iloc[0]))
    few = int(comparisons["n"].min()) < MIN_SEEDS_FOR_BOOTSTRAP_CI
    label = f"percentile bootstrap (descriptive: n < {MIN_SEEDS_FOR_BOOTSTRAP_CI})" if few else f"{level} % paired bootstrap"
    rows = []
    for _, row in comparisons.iterrows():
        cells = _comparison_row(row, baseline, with_stage, label)
        if marks is not None:  # the tuning stage is not a question's comparison: the pilot does not judge it
            cells["in the questions"] = (
                "—" if row["stage"] != "evaluate" else marks.get((row["task"], row["variant"])) or "counted"
            )
        rows.append(cells)
    table = pd.DataFrame(rows)
    lines = [
        f"{what}, variant minus {baseline} on the same seeds, dataset copy and dynamics fit:",
        "",
        markdown_table(table, index=False),
        "",
    ]
    if unpaired:
        lines += [
            f"No pair at all (every seed that finished both was trained on different copies of the dataset or fits of "
            f"the dynamics): {none_paired}.",
            "",
        ]
    crossed = [(r.task, r.variant, r.other_copy_seeds) for r in comparisons.itertuples() if r.other_copy_seeds]
    if crossed:
        named = "; ".join(f"{variant} on {task}: seed {', '.join(map(str, seeds))}" for task, variant, seeds in crossed)
        lines += [
            f"(seed{OTHER_COPY_MARK}) Left out of the pair: the two runs of this seed were trained on different copies "
            f"of the same dataset recipe or different fits of its dynamics model ({named}; the copies and fits are in "
            "the Inputs section and `RESULTS.csv`, columns `dataset` and `dynamics`): their difference would compare the "
            "inputs as well as the variants.",
            "",
        ]
    if few:
        lines += [narrow_bootstrap_note(MIN_SEEDS_FOR_BOOTSTRAP_CI), ""]
    degenerate = comparisons[comparisons["boot_degenerate"]]
    if len(degenerate):
        lines += [degenerate_pairs_note([f"{r.variant} on {r.task}" for r in degenerate.itertuples()]), ""]
    n_max = int(comparisons["n"].max())
    exact = "exact (every one of the 2^n sign flips)" if n_max <= EXACT_MAX_N else "exact up to 16 seeds, else Monte Carlo"
    lines += [
        f"Sign-flip p-values: {exact}; one-sided, the share of sign flips whose mean difference is ≥ (p >) or ≤ (p <) "
        "the observed one, the observed included (so the two can add up to more than 1). With n seeds the smallest "
        f"possible p-value is 2^(1−n) two-sided, 2^(−n) one-sided: {2.0 ** (1 - n_max):.3f} and {2.0**-n_max:.3f} at "
        f"the {n_max} seed(s) of the longest comparison here. The t-test p is the t interval's own test (p ≤ 0.05 "
        "exactly where the 95 % interval excludes 0): "
        + _judged_text(rows, descriptive),
        "",
    ]
    return lines


def _judged_text(rows: Sequence[Mapping[str, str]], descriptive: bool) -> str:
    """How many of a comparison table's rows the questions judge by their t-test p (the column "in the questions")."""
    if descriptive:
        return ("this table is descriptive, so no question judges by it and its p-values are not adjusted for the number "
                "of comparisons the report makes.")  # fmt: skip
    if not rows or "in the questions" not in rows[0]:
        return "the questions below judge by it, and adjust it for their number of comparisons."
    counted = sum(row["in the questions"] == "counted" for row in rows)
    if not counted:
        return ("no row here is one the questions count, so this table is descriptive and its p-values are not "
                "adjusted for the number of comparisons the report makes.")  # fmt: skip
    return (f"the questions below judge the {counted} row{'s' if counted > 1 else ''} marked counted by it, and adjust "
            "it for their number of comparisons; the others are descriptive here.")  # fmt: skip


def _per_seed_lines(frame: pd.DataFrame) -> list[str]:
    """
    Markdown of every finished run's final score (evaluation stage, tasks × seeds as rows, every evaluation variant
    as a column, the controls too: their paired comparisons are checked against these values); "n/a" where the study
    does not run the variant on the task, "—" where that run has not finished.
    """
    evaluation = evaluation_stage(frame)
    done = evaluation[evaluation["finished"].astype(bool)]
    if not len(done):
        return []
    variants = list(evaluation["variant"].unique())
    per_seed = done.pivot_table(index=["task", "seed"], columns="variant", values="final_score", aggfunc="first")
    per_seed = per_seed.reindex(columns=variants).astype(object).rename_axis(columns=None)
    planned = set(zip(evaluation["task"], evaluation["variant"]))
    for task, seed in per_seed.index:
        for variant in variants:
            if pd.isna(per_seed.at[(task, seed), variant]) and (task, variant) not in planned:
                per_seed.at[(task, seed), variant] = "n/a"
    return ["Final normalised score of each finished run:", "", markdown_table(per_seed), ""]


def aggregates_section(
    frame: pd.DataFrame, baseline: str, out: Path, reps: int, steps: int, machine: str, pilot: PilotGate | None = None
) -> tuple[list[str], list[str]]:
    """
    Markdown of the rliable aggregates, or of the per-seed values and why there are no aggregates.

    :param pilot: a convergence pilot's verdicts: the tasks whose score comparisons it makes descriptive are named
    """
    gate = aggregate_gate(frame)
    variants, tasks, seeds = gate.variants, gate.tasks, gate.seeds
    lines = ["## Aggregates across tasks and seeds (rliable)", ""]
    if not gate.open:
        return [*lines, no_aggregates_note(gate), "", *_per_seed_lines(frame)], variants
    agg = rliable_aggregates(score_matrices(frame, variants, tasks, seeds), baseline, reps=reps)
    # Below MIN_SEEDS_FOR_BOOTSTRAP_CI seeds per task a percentile bootstrap covers less than its nominal level: it is
    # labelled as what it is rather than as a 95 % CI.
    descriptive = len(seeds) < MIN_SEEDS_FOR_BOOTSTRAP_CI
    task_steps_ = task_steps(frame) if pilot is not None else {}
    unsettled_tasks = [t for t in tasks if pilot is not None and pilot.mark(t, "final_score", task_steps_.get(t)) is not None]
    interval = "95 % percentile bootstrap, descriptive" if descriptive else "95 % CI"
    caption = (
        f"{', '.join(variants)} on {', '.join(tasks)}; seeds {', '.join(map(str, seeds))}; {steps:,} steps; stratified "
        f"bootstrap ({reps} reps), {interval}; profile thresholds 0 to the highest score. {machine}."
    )
    figures = rliable_figures(agg, out, caption)
    lines += [
        f"Tasks: {', '.join(tasks)}. Seeds that finished every task for every variant: {', '.join(map(str, seeds))}. "
        f"Stratified bootstrap with {reps} repetitions, {interval} intervals.",
        "",
        *([descriptive_aggregates_note(len(seeds), MIN_SEEDS_FOR_BOOTSTRAP_CI), ""] if descriptive else []),
        *([unsettled_aggregates_note(unsettled_tasks), ""] if unsettled_tasks else []),
        f"| variant | IQM [{interval}] | mean [{interval}] |",
        "| --- | --- | --- |",
    ]
    for variant, point in agg["points"].items():
        ci = agg["intervals"][variant]
        lines.append(f"| {variant} | {_interval_text(point[0], ci[:, 0])} | {_interval_text(point[1], ci[:, 1])} |")
    if agg["poi"]:
        lines += ["", f"Probability of improvement over {baseline} (P(X > {baseline}) [{interval}]):", ""]
        for pair, value in agg["poi"].items():
            low, high = np.ravel(agg["poi_ci"][pair])
            lines.append(f"* {pair.split(',')[0]}: {float(np.ravel(value)[0]):.2f} [{low:.2f}, {high:.2f}]")
    degenerate = degenerate_intervals(agg)
    if degenerate:
        lines += ["", degenerate_aggregates_note(degenerate)]
    top = 100 * float(agg["thresholds"][-1])
    lines += ["", f"Performance profiles over thresholds τ from 0 to {top:.1f}, the highest score observed.", ""]
    return [*lines, *(f"![{p.stem}]({p.name})" for p in figures), "", f"*{caption}*", ""], variants


#: The mark of an Outcome row that none of the questions makes (:data:`~.questions.QUESTIONS`).
NOT_ASKED = "not a question's comparison"


def tables_section(
    frame: pd.DataFrame,
    baseline: str,
    reps: int,
    waiting: set[tuple[str, str]] | frozenset = frozenset(),
    pilot: PilotGate | None = None,
    behaviour: Mapping[str, tuple[float, float]] | None = None,
) -> list[str]:
    """
    Markdown of the Table-1 layouts and the paired comparisons against the baseline.

    :param pilot: a convergence pilot's verdicts: each comparison says whether the questions count it or show it as
        descriptive (:meth:`~.pilot.PilotGate.mark`)
    :param behaviour: per task, the data's own behaviour score on the same references (its dataset card:
        :func:`~.provenance.behaviour_scores`), set beside the baseline's (:func:`behaviour_lines`)
    """
    steps = task_steps(frame) if pilot is not None else {}
    asked = {(variant, other, key) for _, pairs in QUESTIONS for variant, other, key in pairs}

    def marks(key: str) -> dict[tuple[str, str], str | None]:
        """Per (task, variant): not a question's comparison, or the convergence gate's mark (None: counted)."""
        pairs = evaluation_stage(frame)[["task", "variant"]].drop_duplicates().itertuples(index=False)
        return {
            (str(task), str(variant)): NOT_ASKED
            if (str(variant), baseline, key) not in asked
            else None
            if pilot is None
            else pilot.mark(str(task), key, steps.get(str(task)))
            or pilot.own_mark(str(task), (str(variant), baseline), key)
            for task, variant in pairs
        }

    return [
        "## Final normalised score (mean ± s.e. over seeds; number of finished seeds)",
        "",
        "The layout of the paper's Table 1, normalised with this project's references (random and expert returns "
        "measured on the environment versions here, `python -m sb3_pnf.data refscores`; not D4RL's published ones). "
        "Every run's final values: `RESULTS.csv`. — : planned, no seed finished yet; n/a: not planned on that task; "
        "waits for tuning: planned once its tuning group has chosen.",
        "",
        *stage_tables(frame, waiting=waiting),
        *seed_set_lines(frame),
        *shared_seed_lines(frame),
        *behaviour_lines(frame, baseline, behaviour or {}),
        *paper_lines(frame, baseline),
        "## Final average dataset Q-value (mean ± s.e. over seeds; number of finished seeds)",
        "",
        "The paper's claim: PnF gives a lower average dataset Q-value than COMBO on the same data. It is judged on the "
        "evaluation stage only: on the tuning seeds the chosen configuration has the lowest dataset Q by construction.",
        "",
        *stage_tables(frame, key="final_dataset_q", waiting=waiting),
        *shared_seed_lines(frame, key="final_dataset_q"),
        *q_range_lines(frame),
        f"## Outcome: each variant against {baseline} on the same seeds, dataset copy and dynamics fit",
        "",
        *paired_section(
            paired_comparisons(frame, baseline, reps=reps), baseline, "Final normalised score", marks("final_score")
        ),
        *paired_section(
            paired_comparisons(frame, baseline, key="final_dataset_q", reps=reps),
            baseline,
            "Final average dataset Q-value (the paper expects PnF-Qgrad, its COMBO PnF, below COMBO; PnF-Rand and the "
            "controls are there to read it by)",
            marks("final_dataset_q"),
        ),
        *reevaluated_section(frame, baseline, reps, marks("final_score")),
        *tail_section(frame, baseline, reps),
        *training_q_section(frame, baseline, reps),
    ]


def seed_set_lines(frame: pd.DataFrame) -> list[str]:
    """
    While a study is partly done: the tasks of the evaluation stage whose variants' finished seeds differ, so that a
    row's means are not read as a comparison (they differ in seeds as well as variants); the paired comparisons use the
    common seeds. Nothing where every variant of a task finished the same seeds.
    """
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done["final_score"].notna()]
    lines = []
    for task, rows in done.groupby("task", sort=False):
        seeds = {
            variant: tuple(sorted(int(s) for s in group["seed"])) for variant, group in rows.groupby("variant", sort=False)
        }
        if len(set(seeds.values())) > 1:
            named = "; ".join(f"{variant} {', '.join(map(str, s))}" for variant, s in seeds.items())
            lines.append(f"* {task}: {named}.")
    if not lines:
        return []
    return [
        "Cells over different seeds (the study is not finished): their means differ in seeds as well as variants, so a "
        "row is not a comparison; the paired comparisons below use the seeds both sides finished. Finished seeds:",
        "",
        *lines,
        "",
    ]


def shared_seed_lines(frame: pd.DataFrame, key: str = "final_score") -> list[str]:
    """
    While a study is partly done: the evaluation stage's table again, over the seeds that every variant with finished
    runs on a task has finished, for each task whose variants' finished seeds differ, so that a row's cells are over
    the same seeds and the row compares variants. Nothing where no task's seeds differ, or where a task's share none.
    """
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done[key].notna()]
    kept, shared = [], {}
    for task, rows in done.groupby("task", sort=False):
        seeds = [set(group["seed"].astype(int)) for _, group in rows.groupby("variant", sort=False)]
        common = set.intersection(*seeds)
        if all(s == seeds[0] for s in seeds) or not common:
            continue
        shared[task] = sorted(common)
        kept.append(rows[rows["seed"].astype(int).isin(common)])
    if not kept:
        return []
    table = score_table(pd.concat(kept, ignore_index=True), key)
    table.insert(0, "shared seeds", [", ".join(map(str, shared[task])) for task in table.index])
    return [
        "The same rows over the seeds every variant of the task has finished (the same seeds in every cell, so a row "
        "compares variants; a cell's s.e. is still each variant's own over seeds, not the paired difference's, which "
        "the paired comparisons give):",
        "",
        markdown_table(table),
        "",
    ]


def behaviour_lines(frame: pd.DataFrame, baseline: str, behaviour: Mapping[str, tuple[float, float]]) -> list[str]:
    """
    The data's own behaviour score per task beside the baseline's mean final score, and the tasks where the baseline
    ends at or below it: there the base algorithm has not yet exceeded the policy that made its data, so "improves over
    the baseline" is a question about a baseline that has not left its data's level.
    """
    evaluation = evaluation_stage(frame)
    done = evaluation[evaluation["finished"].astype(bool) & (evaluation["variant"] == baseline)]
    tasks = [task for task in evaluation["task"].unique() if task in behaviour]
    if not tasks:
        return []
    parts, below = [], []
    for task in tasks:
        mean, se = behaviour[task]
        parts.append(f"{task} {mean:.1f} ± {se:.1f}")
        scores = done.loc[done["task"] == task, "final_score"].dropna()
        if len(scores) and scores.mean() <= mean:
            below.append(f"{task} ({baseline} {scores.mean():.1f} over {len(scores)} seed{'s' if len(scores) > 1 else ''})")
    lines = [f"The data's own behaviour on the same references (its dataset card, mean ± s.e. over its episodes): "
             f"{'; '.join(parts)}."]  # fmt: skip
    if below:
        lines[0] += (f" {baseline} ends at or below its data's behaviour on {', '.join(below)}: there the baseline has "
                     "not exceeded the policy that made its data at this scale.")  # fmt: skip
    return [*lines, ""]


def paper_lines(frame: pd.DataFrame, baseline: str) -> list[str]:
    """
    What the paper reports on each task of the study that recreates one of its D4RL datasets (:mod:`.paper`): its
    Table 1 numbers, or its words where it shows the task as a figure only, beside this study's final scores of the
    baseline and the paper's two variants. A level to read the study against, never a paired comparison: other data,
    budget and network sizes. Nothing where no task has a counterpart in the paper.
    """
    evaluation = evaluation_stage(frame)
    done = evaluation[evaluation["finished"].astype(bool)]
    ours = [v for v in (baseline, "PnF-Qgrad", "PnF-Rand") if v in set(evaluation["variant"])]

    def study_cell(task: str, variant: str) -> str:
        runs = done[(done["task"] == task) & (done["variant"] == variant)]
        scores = runs["final_score"].dropna()
        cell = score_cell(on_d4rl_references(spec, scores.to_numpy(dtype=float)).tolist())
        # the same policies evaluated again on more episodes (`reevaluate`), where they were: less evaluation noise
        again = runs[runs["reevaluated_score"].notna()] if "reevaluated_score" in runs else runs.iloc[:0]
        if len(again) and cell != "—":
            episodes = sorted({int(e) for e in again["reevaluated_episodes"].dropna()})
            on = f"{'/'.join(map(str, episodes))} episodes" if episodes else "more episodes"
            values = on_d4rl_references(spec, again["reevaluated_score"].to_numpy(dtype=float)).tolist()
            cell += f"; re-evaluated on {on}: {score_cell(values)}"
        return cell

    rows, words = [], []
    for task in evaluation["task"].unique():
        try:
            spec = get_task(str(task))
        except UnknownTaskError:
            continue
        result = paper_result(spec.d4rl_name)
        if result is None or spec.d4rl_ref_min is None or spec.d4rl_ref_max is None:
            continue
        if result.scores is not None:
            rows.append({"task": task, "the paper's dataset": result.dataset}
                        | {name: f"{mean:.1f} ± {se:.1f}" for name, (mean, se) in zip(TABLE1_COLUMNS, result.scores)}
                        | {f"this study: {v} (D4RL's references)": study_cell(task, v) for v in ours})  # fmt: skip
        else:
            cells = {v: study_cell(task, v) for v in ours}
            mine = " | ".join(f"{v} {cell}" if cell != "—" else f"{v} none finished yet" for v, cell in cells.items())
            words.append(f'* {task} ({result.dataset}, a figure in the paper, no numbers; the paper tuned PnF for it on '
                         f'{result.tuned_on}): "{result.words}"; this study on D4RL\'s references: {mine}.')  # fmt: skip
    if not rows and not words:
        return []
    lines = [
        "What the paper reports on these tasks, a level to read the table against and not a comparison: its data are "
        "D4RL's, this study's the recipes recreated here, and it trains 500 epochs on the COMBO implementation of Qin "
        "et al. (NeoRL), whose network sizes it does not give (this study's settings: the *Scale* line under the "
        "questions). Beside the paper's D4RL scores, this study's final scores (mean ± s.e. over the finished seeds of the "
        "evaluation stage, and where `reevaluate` ran, the same policies' scores on more episodes) are put on D4RL's "
        "published references: the tables above use this project's references, "
        "measured on the environment versions here (`python -m sb3_pnf.data refscores`), so the two differ where the "
        "references do.",
        "",
    ]
    if rows:
        lines += [f"From {TABLE1_SETTING}:", "", markdown_table(pd.DataFrame(rows), index=False), "",
                  f'On transferring its tuned configuration the paper says: "{TRANSFER_CAVEAT}".', ""]  # fmt: skip
    if words:
        lines += [*words, ""]
    return lines


def on_d4rl_references(task: TaskSpec, scores: np.ndarray) -> np.ndarray:
    """Normalised scores on the task's own references put on D4RL's published ones (the returns they stand for)."""
    returns = task.ref_min_score + scores / 100.0 * (task.ref_max_score - task.ref_min_score)
    return normalized_score(returns, task.d4rl_ref_min, task.d4rl_ref_max)


def _number(value: float) -> str:
    """A Q-value or bound as the range lines write it: thousands grouped, small values with 3 significant digits."""
    return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"


def _span(values: pd.Series) -> str:
    return _number(values.iloc[0]) if values.round(3).nunique() == 1 else f"{_number(values.min())}–{_number(values.max())}"


def q_range_lines(frame: pd.DataFrame) -> list[str]:
    """
    Per task, the finished runs whose final average dataset Q-value lies outside the range a discounted return can
    take on their data, ``[min(0, r_min), max(0, r_max)] / (1 − γ)``: above it a critic overestimates every return its
    data allows, so a lower value there is less overestimation rather than more conservatism; below it the critic
    underestimates every return, so a lower value there is more underestimation. Each line says too whether the runs
    lie outside the range the tuning rule admits (``q_bound_low``, ``q_bound_high`` of the tidy table: the returns'
    range widened by :data:`~sb3_pnf.training.callbacks.ADMISSIBLE_Q_SLACK` of its width a side). Nothing where every
    run is inside (or no run recorded its range).
    """
    if "q_bound_high" not in frame:
        return []
    done = frame[frame["finished"].astype(bool) & frame["final_dataset_q"].notna() & frame["q_bound_high"].notna()]
    returns_low, returns_high = returns_range(done["q_bound_low"], done["q_bound_high"])
    lines = []
    for task, rows in done.groupby("task", sort=False):
        high, low = returns_high[rows.index], returns_low[rows.index]
        for side in ("above", "below"):
            outside = rows[rows["final_dataset_q"] > high] if side == "above" else rows[rows["final_dataset_q"] < low]
            if outside.empty:
                continue
            per_variant = ", ".join(
                f"{variant} {len(group)} of {int((rows['variant'] == variant).sum())}"
                for variant, group in outside.groupby("variant", sort=False)
            )
            bound = (high if side == "above" else low)[outside.index]
            admitted = outside["q_bound_high"] if side == "above" else outside["q_bound_low"]
            beyond = (outside["final_dataset_q"] > admitted) if side == "above" else (outside["final_dataset_q"] < admitted)
            diverged = "where the tuning rule's test would count their critics as diverged"
            admitted_text = (f"all beyond the admitted {_span(admitted)} too, {diverged}" if beyond.all() else
                             f"{int(beyond.sum())} of them beyond the admitted {_span(admitted)} too, {diverged}"
                             if beyond.any() else
                             f"inside the admitted {_span(admitted)}, which the tuning rule allows")  # fmt: skip
            values = outside["final_dataset_q"]
            times = ""
            if side == "above" and (bound > 0).all():
                ratio = values / bound
                times = f", {ratio.min():.1f}–{ratio.max():.1f} times the largest return" if len(values) > 1 else (
                    f", {ratio.iloc[0]:.1f} times the largest return")
            lines.append(
                f"* {task}: {len(outside)} of {len(rows)} finished runs end {side} the range of returns ({side} "
                f"{_span(bound)}; their final average dataset Q-values {_number(values.min())} to "
                f"{_number(values.max())}{times}; {admitted_text}): {per_variant}. "
                + ("Their critics overestimate every return the data allows, so a lower value there is less "
                   "overestimation, not more conservatism." if side == "above" else
                   "Their critics underestimate every return the data allows, so a lower value there is more "
                   "underestimation, not less overestimation.")
            )  # fmt: skip
    if not lines:
        return []
    return [
        "Outside the range of returns: the values a discounted return can take on each run's data, `[min(0, r_min), "
        "max(0, r_max)] / (1 − γ)`; the tuning rule admits that range widened by "
        f"{ADMISSIBLE_Q_SLACK:.0%} of its width on each side:",
        "",
        *lines,
        "",
    ]


def reevaluated_section(
    frame: pd.DataFrame, baseline: str, reps: int, marks: Mapping[tuple[str, str], str | None] | None = None
) -> list[str]:
    """
    Markdown: the score comparison again on the final models re-evaluated on more episodes
    (:mod:`sb3_pnf.study.reevaluation`), where some were: whether a difference holds once most of the evaluation
    noise is gone. The questions keep judging the study's own final evaluation.
    """
    if "reevaluated_score" not in frame.columns:
        return []
    rows = frame[frame["reevaluated_score"].notna()]
    if rows.empty:
        return []
    episodes = sorted({int(n) for n in rows["reevaluated_episodes"].dropna()})
    over = f"{episodes[0]:,}" if len(episodes) == 1 else f"{episodes[0]:,} to {episodes[-1]:,}"
    comparisons = paired_comparisons(frame, baseline, key="reevaluated_score", reps=reps)
    draw = final_draw(frame)
    return [
        f"The final normalised score again, each final model re-evaluated over {over} episodes from its run's own "
        "evaluation seed (so its first episodes are those of its final evaluation; `python -m sb3_pnf.study reevaluate "
        f"DIR --episodes N`, kept beside each run in `reevaluation.json`): {len(rows)} runs. The comparison is the "
        "same, on the same final models, with less evaluation noise in each run's score: where the two tables "
        "disagree, the disagreement is the evaluations' noise, not the policies' (the longer evaluation includes the "
        "shorter one's episodes, so the two are not independent). The questions below judge a score, where they count "
        "one, on the study's own final evaluation. A run without its model where it was re-evaluated is left out of "
        "this table only.",
        "",
        *([final_draw_sentence(draw), ""] if draw is not None else []),
        *paired_section(
            comparisons, baseline, f"Final normalised score re-evaluated over {over} episodes", marks, descriptive=True
        ),
    ]


def tail_section(frame: pd.DataFrame, baseline: str, reps: int) -> list[str]:
    """
    Markdown: the score comparison on each run's mean score over the last :data:`~.collect.TAIL_FRACTION` of
    training (:func:`~.collect.tail_score`), descriptive: a steadier reading of the late policies where the score swings
    between evaluations, outside the questions and their multiplicity count.
    """
    if "tail_score" not in frame.columns or not frame["tail_score"].notna().any():
        return []
    share = f"{TAIL_FRACTION:.0%}"
    return [
        f"The score over the last {share} of training, each run's mean normalised score of its evaluations during "
        f"training from {1 - TAIL_FRACTION:.0%} of its steps on (several late policies, the last of them the final "
        "model, each on its own evaluation episodes; "
        "`tail_score` in `RESULTS.csv`). Descriptive, outside the questions and their multiplicity count: where a "
        "policy's score swings between evaluations, it shows whether a difference in final scores is one of the late "
        "policies or of the last one.",
        "",
        *paired_section(
            paired_comparisons(frame, baseline, key="tail_score", reps=reps),
            baseline,
            f"Mean normalised score over the last {share} of training",
            descriptive=True,
        ),
    ]


def training_q_section(frame: pd.DataFrame, baseline: str, reps: int) -> list[str]:
    """
    Markdown: the dataset-Q comparison on each run's mean average dataset Q-value over all its evaluations
    (:func:`~.collect.training_dataset_q`), descriptive: whether a difference (or its absence) at the final value held
    during training, outside the questions and their multiplicity count.
    """
    if "training_dataset_q" not in frame.columns or not frame["training_dataset_q"].notna().any():
        return []
    comparisons = paired_comparisons(frame, baseline, key="training_dataset_q", reps=reps)
    return [
        "The average dataset Q-value over training, each run's mean of its dataset-Q records at every evaluation "
        "(equally spaced, so the curve's time average; `training_dataset_q` in `RESULTS.csv`). The paper reads its "
        f'claim over training ("{PAPER_Q_WORDS}"); the questions judge this project\'s reading of it, the final value. '
        "Descriptive, outside the questions and their multiplicity count: a lower mean says a variant's dataset Q was "
        "lower on average over training, early values weighing as much as late ones, not that it lay below the "
        "baseline at most evaluations.",
        "",
        *paired_section(comparisons, baseline, "Average dataset Q-value over training", descriptive=True),
        *below_lines(evaluations_below(frame, comparisons, baseline), baseline),
    ]


def below_lines(counts: Mapping[tuple[str, str, str], Sequence[tuple[int, int, int]]], baseline: str) -> list[str]:
    """
    Markdown: at how many evaluations each variant's dataset Q lay below the baseline's on the same seed and step
    (:func:`~.collect.evaluations_below`), the paper's "throughout" read evaluation by evaluation.
    """
    if not counts:
        return []
    lines = [
        f"At each evaluation, the variant's average dataset Q-value below {baseline}'s on the same seed, at the same "
        f"step (the paper's \"throughout\" would have it below at nearly every one; a tie counts as not below):",
        "",
    ]
    for (stage, task, variant), per_seed in counts.items():
        below, total = sum(b for _, b, _ in per_seed), sum(t for _, _, t in per_seed)
        seeds = ", ".join(f"seed {seed}: {b} of {t}" for seed, b, t in per_seed)
        where = task if stage == "evaluate" else f"{task} ({stage})"
        share = share_text(below / total)
        lines.append(f"* {variant} on {where}: below at {below} of {total} evaluations ({share}; {seeds}).")
    return [*lines, ""]


def perturbation_section(frame: pd.DataFrame, study: Study | None = None) -> list[str]:
    """
    Markdown: how far each PnF variant (and tuning configuration) moved its start states, how many candidates the
    filter kept and what share of the augmented start states were perturbed states at all, mean ± s.e. over the
    finished seeds (:func:`~sb3_pnf.analysis.pnf_log.pnf_summary`): whether a configuration perturbs at all.

    :param study: the study: a control that perturbs nothing (``perturbation: none``, Filter only) has no perturbed
        share and one without the filter (``use_filter: false``, Perturb only) no acceptance rate; their cells read
        "n/a", not the 1.00 the logs hold by construction
    """
    rows = frame[frame["finished"] & frame["pnf_mean_distance"].notna()]
    specs = study.runs if study is not None else ()
    unrecorded = _unrecorded_pnf_lines(frame, specs)
    if rows.empty:
        return ["## How far PnF moved the start states", "", *unrecorded] if unrecorded else []
    perturbs_none = {spec.variant for spec in specs if lacks_perturbation(spec.hyperparams)}
    unfiltered = {spec.variant for spec in specs if lacks_filter(spec.hyperparams)}

    def cell(values: pd.Series, digits: str) -> str:
        values = values.dropna().tolist()
        if not values:  # a run that logged distances but not this statistic (an older run)
            return "—"
        if digits == "share":
            digits = share_format(float(np.mean(values)))
        if digits == ".3g":  # three significant digits of the mean, and its s.e. to the same decimal ("0.43 ± 0.00")
            largest = max(abs(v) for v in values)
            if math.isfinite(largest):  # (an infinite move keeps the general format)
                digits = f".{max(0, 3 - (math.floor(math.log10(largest)) + 1)) if largest > 0 else 0}f"
        if len(values) == 1:
            return f"{values[0]:{digits}} (1)"
        mean, se = mean_stderr(values)
        return f"{mean:{digits}} ± {se:{digits}} ({len(values)})"

    groups = rows.groupby(["task", "variant"], sort=False)
    table = (
        groups.agg(
            mean_distance=("pnf_mean_distance", lambda v: cell(v, ".3g")),
            final_distance=("pnf_final_distance", lambda v: cell(v, ".3g")),
            acceptance=("pnf_acceptance_rate", lambda v: cell(v, "share")),
            perturbed=("pnf_perturbed_share", lambda v: cell(v, "share")),
            final_perturbed=("pnf_final_perturbed_share", lambda v: cell(v, "share")),
        )
        .reset_index()
    )
    for variants, columns, why in ((perturbs_none, ("perturbed", "final_perturbed"), "n/a (perturbs nothing)"),
                                   (unfiltered, ("acceptance",), "n/a (no filter)")):  # fmt: skip
        table.loc[table["variant"].isin(variants), list(columns)] = why
    # the augmented share of each rollout's start states: the perturbed share of all the starts is f_aug times the
    # perturbed share of the augmented ones
    default = inspect.signature(COMBOPnF).parameters["f_aug"].default  # a PnF run that does not set it
    f_aug = {
        (getattr(spec, "task", None), spec.variant): spec.hyperparams.get("f_aug", default if spec.hyperparams else None)
        for spec in specs
    }
    table["f_aug"] = [
        "—" if f_aug.get((t, v)) is None else f"{float(f_aug[(t, v)]):g}" for t, v in zip(table["task"], table["variant"])
    ]
    table = table.rename(
        columns={
            "f_aug": "f_aug: the augmented share of the rollout starts",
            "mean_distance": "mean L2 move of the kept states, over the rollouts that kept any",
            "final_distance": "move at the last rollout that kept any",
            "acceptance": "filter acceptance rate",
            "perturbed": "share of the augmented starts that were perturbed, over the rollouts",
            "final_perturbed": "perturbed share at the last rollout",
        }
    )
    return [
        "## How far PnF moved the start states",
        "",
        "Per run: the mean L2 distance of the augmented start states from the seen states they were made from, over "
        "the rollouts whose filter kept any (a rollout that kept none moved nothing; a step a resumed run replayed "
        "counts once). A Q-gradient step is the step size times the gradient, so PnF-Qgrad's candidate moves grow "
        "with the Q scale during training, while the filter may keep only the smaller ones; PnF-Rand steps along "
        "unit directions, at most δmax; the last such rollout's move is beside the mean. Then "
        "and the share of candidates "
        "the uncertainty filter kept; mean ± s.e. over the finished seeds (their number in brackets). Filter only "
        "moves nothing by construction; the band is the (0.25, 0.75) quantiles of the seen states' uncertainty by "
        "default, so its width is 0.50 and Filter only, whose candidates are the seen states, keeps 0.50 by "
        "construction: a PnF rate near 0.50 means the filter keeps as large a share of its candidates as of unperturbed "
        "states, not the same states (*Uncertainty against true model error* sets the kept states' errors beside the "
        "seen states'). Where fewer candidates than "
        "wanted pass the filter "
        "within its rounds, the rest of the augmented start states are seen states (the shortfall): the last two "
        "columns give the share that were perturbed states. The paper says of its loop that it \"typically runs for just "
        "one iteration in most of our hyperparameter choices\": an iteration perturbs every seen state of the batch "
        "into n_steps candidates, of which a share f_aug of the batch must pass, so one suffices at an acceptance rate "
        "of at least f_aug / n_steps (0.5 with one step at f_aug 0.5, 0.125 with four); below it PnF needs more, and "
        "past its round limit leaves a shortfall. From each run's TensorBoard events, kept in `pnf_summary.json` "
        "beside it.",
        "",
        markdown_table(table, index=False),
        "",
        *unrecorded,
        *_shortfall_lines(groups),
    ]


def _unrecorded_pnf_lines(frame: pd.DataFrame, specs: Sequence[Any]) -> list[str]:
    """
    The finished PnF runs without PnF statistics: their TensorBoard events are not in the folder (they are not
    committed; a folder continued on another machine lost them) and no ``pnf_summary.json`` was kept beside them, so
    the table above leaves them out and a statistic it gives is over the other seeds only.
    """
    pnf_runs = {spec.run_id for spec in specs if getattr(spec, "algo", None) == "combo_pnf"}
    if not pnf_runs or "run_id" not in frame.columns:
        return []
    finished = frame[frame["finished"] & frame["run_id"].isin(pnf_runs)]
    missing = finished[finished["pnf_mean_distance"].isna()]
    if missing.empty:
        return []
    named = "; ".join(
        f"{variant} on {task}: seed{'s' if len(group) > 1 else ''} {', '.join(map(str, sorted(group['seed'])))}"
        for (task, variant), group in missing.groupby(["task", "variant"], sort=False)
    )
    return [
        f"No PnF statistics for {len(missing)} finished PnF run{'s' if len(missing) > 1 else ''}: their TensorBoard "
        "events are not in this folder (they are not committed, and a folder continued on another machine has lost "
        "them) and no `pnf_summary.json` was kept beside them, so they are not in this section"
        + (" (each statistic above is over the other seeds)" if len(missing) < len(finished) else "")
        + f": {named}.",
        "",
    ]


def share_format(share: float) -> str:
    """A share's format: two decimals, three below 0.01 (0.003 of the starts does not read 0.00, as if none)."""
    return ".3f" if 0 < abs(share) < 0.01 else ".2f"


def _shortfall_lines(groups: Any) -> list[str]:
    """
    The variants whose augmented start states were mostly seen states at their runs' last rollout (mean share of
    perturbed states below one half): such a variant augments, by then, much as COMBO does, and a difference it
    makes is not its perturbation's alone.
    """
    mostly_seen = []
    for (task, variant), group in groups:
        shares = group["pnf_final_perturbed_share"].dropna()
        if len(shares) and shares.mean() < 0.5:
            runs = f"{len(shares)} run" + ("s" if len(shares) > 1 else "")
            mostly_seen.append(f"{variant} on {task} ({shares.mean():{share_format(shares.mean())}}, {runs})")
    if not mostly_seen:
        return []
    return [
        "At the last rollout, fewer than half of the augmented start states were perturbed states, the rest seen "
        "states filling the filter's shortfall (mean share of perturbed states): " + "; ".join(mostly_seen) + ". "
        "By then these configurations start their rollouts mostly from seen states, as COMBO does, so what they do "
        "late in training is not their perturbation's effect alone.",
        "",
    ]


def run_count_line(frame: pd.DataFrame, study: Study) -> str:
    """How many runs finished, of how many planned now and in all (the runs waiting for a tuning choice)."""
    finished, planned = int(frame["finished"].sum()), len(frame)
    waiting = sum(len(w.seeds) for w in study.waiting)
    if not waiting:
        return f"{finished} of {planned} runs finished."
    return (
        f"{finished} of {planned} planned runs finished; {waiting} more are planned once tuning has chosen "
        f"({planned + waiting} in all)."
    )


def closing_section(
    folder: StudyFolder, frame: pd.DataFrame, directory: Path, command: str, pilot: PilotGate | None = None
) -> list[str]:
    """
    Markdown of the runs not finished and the commands that reproduce the report, in order: each convergence pilot
    and its verdict (at the cap its verdicts were written with), the study (the same command resumes it), the
    re-evaluation where runs were re-evaluated (at their number of episodes), and the report.
    """
    source = json.loads(folder.record_path.read_text()).get("source", str(folder.study.path))
    pending = [folder.study.runs[i].name for i in frame.index[~frame["finished"]]]
    lines = ["## Runs not finished", "", *[f"* {name}" for name in pending], ""] if pending else []
    steps = []
    for gate in pilot.pilots if pilot is not None else ():
        record = gate.folder / "study.json"
        pilot_source = json.loads(record.read_text()).get("source") if record.is_file() else None
        caps = {v.get("verdict", {}).get("rule", {}).get("cap") for v in gate.verdicts.values()}
        cap = next(iter(caps)) if len(caps) == 1 else None
        if pilot_source:
            steps.append(f"python -m sb3_pnf.study run {pilot_source} --out {gate.folder}   # the convergence pilot")
        steps.append(f"python -m sb3_pnf.study convergence {gate.folder}" + (f" --cap {cap}" if cap else ""))
    accepted = _replaced_inputs(folder)
    flag = " --accept-new-inputs" if accepted else ""
    steps.append(f"python -m sb3_pnf.study run {source} --out {directory}{flag}   # the study; the same command resumes it")
    episodes = frame["reevaluated_episodes"].dropna() if "reevaluated_episodes" in frame else pd.Series(dtype=float)
    if len(episodes):
        steps.append(f"python -m sb3_pnf.study reevaluate {directory} --episodes {int(episodes.mode().iloc[0])}")
    commits = _training_commits(folder)
    setup = [
        "export MINARI_DATASETS_PATH=DIR   # where the datasets are made and read",
        *(["export SB3_PNF_EXPERTS=DIR      # the folder holding DAPG's pen-v0.pickle (the pen data's policy)"]
          if any(task.startswith("pen-") for task in folder.study.tasks) else []),
    ]  # fmt: skip
    notes = []
    if len(commits) == 1:
        (commit,) = commits
        setup.insert(0, f"git worktree add ../at-{commit[:7]} {commit} && cd ../at-{commit[:7]}   # the code that "
                        "trained the runs (the report's own code may be later)")  # fmt: skip
    elif commits:
        notes.append(f"The finished runs were trained by {len(commits)} commits ({', '.join(c[:7] for c in commits)}; "
                     "the Code section says which run by which).")  # fmt: skip
    if accepted:
        stored, made_again = _stored_datasets(folder)
        where = (f"stored in the folder's `datasets/`: {', '.join(stored)}" if stored else "") + (
            ("; " if stored else "") + f"made again from their recipes, their fingerprints checked against the first "
            f"copies' (`state/dataset-*.json`): {', '.join(made_again)}" if made_again else ""
        )  # fmt: skip
        notes.append(
            f"`--accept-new-inputs`: the study accepted new copies of {', '.join(accepted)} (made again after a first "
            "copy; each run records the copy it trained on, in the Inputs section). A dataset made again elsewhere "
            "can be another copy (a SAC behaviour policy differs between machines and resumes), which pairs with none "
            f"of these runs; the copies these runs trained on: {where}."
        )
    return [*lines, "## Reproduce", "", *notes, *([""] if notes else []), "```bash", *setup, *steps, command, "```", ""]


def _stored_datasets(folder: StudyFolder) -> tuple[list[str], list[str]]:
    """
    The study's tasks whose dataset the folder stores (its ``record.json`` kept, as walker2d medium-replay's is
    committed), and those a new machine makes again from their recipe: ``(stored, made again)``.
    """
    stored, made_again = [], []
    for task in folder.study.tasks:
        for spec in folder.study.runs_of(task)[:1]:
            has = folder.storage.is_file(f"{folder.dataset_key(spec)}/record.json")
            (stored if has else made_again).append(task)
    return stored, made_again


def _replaced_inputs(folder: StudyFolder) -> list[str]:
    """The datasets whose copy the study replaced by a new one (their state records a ``replaced`` copy)."""
    names = []
    for task in folder.study.tasks:
        for spec in folder.study.runs_of(task)[:1]:
            state = folder.storage.read_text(folder.dataset_state_key(spec))
            if state is not None and json.loads(state).get("replaced"):
                names.append(task)
    return names


def _training_commits(folder: StudyFolder) -> list[str]:
    """The commits that trained the study's finished runs (each run's recorded ``code``), in first-seen order."""
    commits: dict[str, None] = {}
    for spec in folder.study.runs:
        if not folder.is_done(spec):
            continue
        state = folder.read_state(spec)
        for code in [*state.get("code_history", []), state.get("code")]:
            if isinstance(code, dict) and code.get("commit"):
                commits[str(code["commit"])] = None
    return list(commits)
