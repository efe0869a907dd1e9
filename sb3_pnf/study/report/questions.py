"""
The Markdown of the paper's questions: which paired comparisons answer each (:data:`QUESTIONS`), computed on the
evaluation stage (:func:`~.statistics.paired_comparisons`) and said in sentences by :mod:`.conclusions`; question 4
from the per-run nearest-neighbour medians (:func:`~.analyses.nn_median_table`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from functools import partial
from typing import TYPE_CHECKING, Any

import pandas as pd

from sb3_pnf.common.stats import mean_stderr
from sb3_pnf.study.report.analyses import NN_COMPARED, NN_HORIZONS, horizon_for
from sb3_pnf.study.report.collect import BASELINE, evaluation_stage, evaluations_below
from sb3_pnf.study.report.conclusions import (
    WAITS,
    Adjusted,
    claim_a_sentence,
    difference_format,
    distance_answer,
    floor_sentence,
    interval_format,
    left_out_note,
    missing_distances_answer,
    move_note,
    multiplicity_sentences,
    paired_answer,
    scale_sentence,
    share_text,
    summary_line,
    verdict,
    waiting_answer,
    where_text,
)
from sb3_pnf.study.report.paper import PAPER_Q_WORDS
from sb3_pnf.study.report.pilot import PilotGate, task_steps
from sb3_pnf.study.report.scale import PAPER_STEPS, study_scale
from sb3_pnf.study.report.statistics import FLOOR_SCORE, floor_tasks, multiplicity, paired_comparisons

if TYPE_CHECKING:
    from sb3_pnf.study.spec import Study

#: The paper's four questions (its Experiments section) and the controls' question, each as the paired comparisons
#: that answer it: (variant, compared with, quantity).
QUESTIONS: tuple[tuple[str, tuple[tuple[str, str, str], ...]], ...] = (
    (
        "1. Does PnF improve offline RL over the baseline (COMBO)?",
        (("PnF-Qgrad", "COMBO", "final_score"), ("PnF-Qgrad", "COMBO", "final_dataset_q")),
    ),
    (
        "2. Does the Q-gradient direction matter (against random directions)?",
        (("PnF-Qgrad", "PnF-Rand", "final_score"), ("PnF-Qgrad", "PnF-Rand", "final_dataset_q")),
    ),
    (
        "3. Does the sign of the perturbation matter?",
        (("PnF-Qgrad", "PnF +ve only", "final_score"), ("PnF-Qgrad", "PnF -ve only", "final_score")),
    ),
    (
        "Controls: is it the filter or the perturbation?",
        (
            ("Filter only", "COMBO", "final_score"),
            ("Filter only", "COMBO", "final_dataset_q"),
            ("PnF-Qgrad", "Filter only", "final_score"),
            ("PnF-Qgrad", "Filter only", "final_dataset_q"),
            ("PnF-Qgrad", "Perturb only", "final_score"),
            ("PnF-Qgrad", "Perturb only", "final_dataset_q"),
        ),
    ),
)
#: Claim (a): PnF-Qgrad's final average dataset Q-value below COMBO's (the paper's "lower average dataset Q-value").
CLAIM_A = ("PnF-Qgrad", "COMBO", "final_dataset_q")
#: A comparison's adjusted p-values by its name in the multiplicity count (None: not counted).
AdjustedOf = Callable[[str], "Adjusted | None"]
#: A sentence (or summary line) written once the section's multiplicity is known: whether a comparison holds once
#: adjusted for the number the section makes depends on every other comparison of the section.
Render = Callable[[AdjustedOf], str]


def _fixed(text: str) -> Render:
    """A sentence that says nothing of the multiplicity."""
    return lambda adjusted_of: text


def _later(render: Callable[..., str], name: str | None, after: str = "") -> Render:
    """
    ``render(adjusted=...)`` with comparison ``name``'s adjusted p-values (None: not counted, nothing adjusted), then
    ``after``.
    """
    return lambda adjusted_of: render(adjusted=adjusted_of(name) if name is not None else None) + after


#: A task of a summary line: its verdict and its place (:func:`~.conclusions.where_text`), both written once the
#: multiplicity is known (a difference resolved unadjusted is emphasised only where an adjustment holds it).
SummaryTask = tuple[Render, Render]


def _summary(label: str, variant: str, other: str, quantity: str, tasks: list[SummaryTask]) -> Render:
    """A summary line whose tasks are grouped by verdict once the multiplicity is known."""
    def render(adjusted_of: AdjustedOf) -> str:
        written: dict[str, list[str]] = {}
        for judged, where in tasks:
            written.setdefault(judged(adjusted_of), []).append(where(adjusted_of))
        return summary_line(label, variant, other, quantity, written)

    return render


#: What each compared quantity is called in the sentences.
QUANTITY = {
    "final_score": "final normalised score",
    "final_dataset_q": "final average dataset Q-value",
    **{f"nn_median_h{h}": f"median nearest-neighbour distance of the unseen states at horizon {h}" for h in NN_HORIZONS},
}


def questions_section(
    frame: pd.DataFrame,
    reps: int,
    waiting: set[tuple[str, str]] | frozenset = frozenset(),
    nn_distances: bool = True,
    nn_medians: pd.DataFrame | None = None,
    horizons: dict[str, int] | None = None,
    pilot: PilotGate | None = None,
    study: Study | None = None,
) -> list[str]:
    """
    Markdown: each of the paper's questions (and the controls') answered in sentences from the paired comparisons of
    the evaluation stage, with intervals and the scale they hold at; question 4 from each run's median distance of its
    unseen states (``nn_medians``, :func:`~.analyses.nn_median_table`), paired on seeds, and the histograms.

    :param waiting: the (task, variant) pairs that wait for a tuning choice (said as such)
    :param nn_distances: whether the report has the nearest-neighbour histograms
    :param nn_medians: the per-run medians (None: not measured)
    :param horizons: per task, the rollout length its runs trained with: question 4 is read at that horizon (the
        nearest measured one at or below it), not beyond what the runs' rollouts reached
    :param pilot: a convergence pilot's verdicts (``--pilot``): a comparison of final scores on a task whose score curve
        had not settled there within the runs' steps, or of final dataset Q-values on one whose dataset Q had not, or
        on a task no pilot ran, is shown marked descriptive and left out of the short verdicts and the multiplicity
        count (the summary names them); None: every comparison counts
    :param study: the study, for the scale its answers hold at (its settings and datasets beside the defaults)
    """
    evaluation = evaluation_stage(frame)
    steps = task_steps(evaluation) if pilot is not None else {}
    settings = step_settings(study) if study is not None else None
    present = set(evaluation["variant"]) | {variant for _, variant in waiting}
    lines = ["## The paper's questions, answered by this study", ""]
    summary: list[Render] = []
    blocks: list[tuple[str, list[Render]]] = []  # each question with its sentences
    made: list[tuple[str, float]] = []  # every comparison the section makes: (what, its t-test p-value)
    left_out: list[tuple[str, bool | str]] = []  # the descriptive ones: (what, why: see left_out_note)
    uncounted = 0  # of those, the ones with two or more paired seeds: what the multiplicity count would have had
    claim_a: dict[str, bool | str] = {}  # claim (a)'s comparison per task: "counted", or why it is descriptive
    for question, pairs in QUESTIONS:
        sentences: list[Render] = []
        for variant, other, key in pairs:
            if variant not in present or other not in present:
                continue
            table = paired_comparisons(evaluation, other, key=key, reps=reps)
            rows = table[table["variant"] == variant] if len(table) else table
            tasks = [*evaluation["task"].unique(), *(task for task, _ in sorted(waiting))]
            verdicts: list[SummaryTask] = []  # each task's verdict and place
            for task in dict.fromkeys(tasks):
                planned = {v for t, v in waiting if t == task} | set(evaluation.loc[evaluation["task"] == task, "variant"])
                if variant not in planned or other not in planned:
                    continue
                if (task, variant) in waiting or (task, other) in waiting:
                    sentences.append(_fixed(waiting_answer(variant, other, QUANTITY[key], task)))
                    verdicts.append((_fixed(WAITS), _fixed(task)))
                    continue
                match = rows[rows["task"] == task] if len(rows) else rows
                row = match.iloc[0] if len(match) else None
                # a comparison with no paired seed yet has nothing to describe: said as not compared yet, not
                # counted among the descriptive ones
                gated = pilot is not None and row is not None
                mark = pilot.mark(task, key, steps.get(task)) if gated else None
                own = pilot.own_mark(task, (variant, other), key) if gated and mark is None else None
                unpaired = [seed for (_, t, v), seeds in table.attrs.get("unpaired", {}).items() if (t, v) == (task, variant)
                            for seed in seeds] if row is None else []  # fmt: skip
                answer = partial(paired_answer, row, variant, other, QUANTITY[key], task, descriptive=mark or own,
                                 unpaired=unpaired)  # fmt: skip
                steps_apart = step_note(evaluation, task, variant, other, settings) if row is not None else ""
                is_claim_a = (variant, other, key) == CLAIM_A and row is not None and row["n"] >= 2
                if mark is not None or own is not None:  # outside the verdicts and the multiplicity count
                    sentences.append(_later(answer, None, after=steps_apart))
                    why = "own" if own is not None else pilot.source(task) is not None
                    if is_claim_a:
                        claim_a[task] = why
                    left_out.append((f"{variant} − {other}, {QUANTITY[key]}, on {task}", why))
                    uncounted += int(row is not None and row["n"] >= 2)
                    continue
                name = f"{variant} − {other}, {QUANTITY[key]}, {task}" if row is not None and row["n"] >= 2 else None
                if name is not None:
                    made.append((name, float(row["p_t"])))
                if is_claim_a:
                    claim_a[task] = "counted"
                sentences.append(_later(answer, name, after=steps_apart))
                judged = _later(partial(verdict, row, variant), name)
                verdicts.append((judged, _later(partial(where_text, task, row), name)))
            if verdicts:
                label = f"Q{question.split('.')[0]}" if question[0].isdigit() else "Controls"
                summary.append(_summary(label, variant, other, QUANTITY[key], verdicts))
        if sentences:
            blocks.append((question, sentences))
        elif question[0].isdigit():  # the paper asks it, this study does not: said, so the numbering has no gap
            missing = sorted({name for pair in pairs for name in pair[:2]} - present)
            blocks.append((question, [_fixed(f"Not asked by this study: it runs no {' / '.join(missing)}.")]))
    histograms = (
        "The nearest-neighbour histograms below show one run per variant (states predicted by model rollouts, every "
        "variant counted alike)."
        if nn_distances
        else "Histograms not in this report: it was made with `--no-nn`; the same command without it draws them and "
        "measures the runs not recorded yet (it loads the model of every finished run of COMBO, PnF-Qgrad and PnF-Rand)."
    )
    distance_lines, distance_summary, distance_made = distance_answers(nn_medians, reps, horizons or {}, evaluation)
    summary += distance_summary
    made += distance_made  # question 4's comparisons count in the multiplicity too
    adjusted = multiplicity([p for _, p in made])
    multiple = multiplicity_sentences(adjusted, [what for what, _ in made], descriptive=uncounted)
    by_name = {what: (holm, bh) for (what, _), (p, holm, bh) in zip(made, adjusted.adjusted, strict=True) if p == p}
    for question, sentences in blocks:
        lines += [f"**{question}**", "", *(render(by_name.get) for render in sentences), ""]
    summary_text = [render(by_name.get) for render in summary]
    def q_unsettled(task: str) -> bool:  # the pilot marks the task's dataset-Q comparisons descriptive
        return pilot is not None and pilot.mark(task, "final_dataset_q", steps.get(task)) is not None

    floor = [
        floor_sentence(**found, floor=FLOOR_SCORE, q_unsettled=q_unsettled(found["task"])) for found in floor_tasks(evaluation)
    ]
    # the tasks of the stages before the evaluation stage (the tuning runs')
    tuned = sorted(set(frame.loc[~frame.index.isin(evaluation.index), "task"]))
    claim_a_text = claim_a_sentence(
        [task for task, why in claim_a.items() if why == "counted"],
        {task: why for task, why in claim_a.items() if why != "counted"},
        tuned,
    )
    if summary or left_out:
        lines[2:2] = [
            "In short (each comparison per task, with its number of paired seeds and, from two on, the mean paired "
            "difference and its 95 % t interval; *higher* / *lower*: that interval excludes 0 and at least one "
            "adjustment for the number of comparisons below holds it (Holm's adjusted p, Benjamini–Hochberg's q, named "
            "beside it); \"higher only unadjusted\" / \"lower only unadjusted\", without emphasis: the interval excludes 0 "
            "but neither adjustment holds it; the sentences below give the p-values):",
            "",
            *summary_text,
            *([""] if summary_text else []),
            *throughout_lines(evaluation, present),
            *([claim_a_text, ""] if claim_a_text else []),
            *([left_out_note(left_out), ""] if left_out else []),
            *multiple,
            *([""] if multiple else []),
            *floor,
            *([""] if floor else []),
        ]
    if not distance_lines:  # said, so a reader does not take the missing figures for the only thing missing
        histograms += (
            " Not answered in this report: no run's median distance from the data is measured or recorded yet "
            "(`nn_medians_TASK.json` beside the report; the report made without `--no-nn` measures them)."
        )
    lines += [f"**4. How far from the data are the unseen states?** {histograms}", "",
              *(render(by_name.get) for render in distance_lines)]  # fmt: skip
    ran = int(frame["steps"].max()) if frame["steps"].notna().any() else 0
    lines += [scale_sentence(ran, PAPER_STEPS, *(study_scale(study) if study is not None else (None, None))), ""]
    return lines if summary or left_out else [*lines, *floor, *([""] if floor else [])]


#: The variants whose dataset Q the paper says lies below COMBO's throughout training.
THROUGHOUT_VARIANTS = ("PnF-Qgrad", "PnF-Rand")


def throughout_lines(evaluation: pd.DataFrame, present: set[str], baseline: str = BASELINE) -> list[str]:
    """
    The paper's dataset-Q claim as it words it, "throughout" training, beside the short verdicts (which judge the
    final value): per PnF variant, at how many evaluations its average dataset Q-value lay below the baseline's on the
    same seed and step (:func:`~.collect.evaluations_below`), per task. Descriptive: outside the verdicts and the
    multiplicity count.
    """
    if baseline not in present or "run_folder" not in evaluation.columns:
        return []
    table = paired_comparisons(evaluation, baseline, key="final_dataset_q", reps=10)  # its pairs; no interval read
    counts = evaluations_below(evaluation, table, baseline)
    # beside each count, the mean over training's paired difference and its t interval (the t interval does not
    # depend on the bootstrap's resamples), so a count is read with the size and sign of the gap
    over_training = (
        paired_comparisons(evaluation, baseline, key="training_dataset_q", reps=10)
        if "training_dataset_q" in evaluation.columns
        else pd.DataFrame()
    )

    def gap(task: str, variant: str) -> str:
        match = (over_training[(over_training["task"] == task) & (over_training["variant"] == variant)]
                 if len(over_training) else over_training)  # fmt: skip
        if not len(match) or match.iloc[0]["n"] < 2:
            return ""
        row = match.iloc[0]
        f = difference_format(row)
        return f"; mean over training {row['mean']:{f}} [{row['t_low']:{f}}, {row['t_high']:{f}}]"

    lines = []
    for variant in THROUGHOUT_VARIANTS:
        per_task = [(task, per_seed) for (_, task, v), per_seed in counts.items() if v == variant]
        if not per_task:
            continue
        said = "; ".join(
            f"{sum(b for _, b, _ in per_seed)} of {sum(t for _, _, t in per_seed)} on {task} ({len(per_seed)} seed"
            f"{'s' if len(per_seed) > 1 else ''}{gap(task, variant)})"
            for task, per_seed in per_task
        )
        lines.append(
            f"* Q1 over training (descriptive, outside the verdicts and the multiplicity count) · {variant} vs "
            f"{baseline}, average dataset Q-value below {baseline}'s at each evaluation of the same seed (and the "
            f"paired difference of the mean over training, {variant} − {baseline}, with its 95 % t interval): {said}."
        )
    if not lines:
        return []
    return [
        *lines,
        "",
        f'The paper words its dataset-Q claim over training ("{PAPER_Q_WORDS}"); the Q1 verdict above judges this '
        "project's reading of it, the final value, and the lines above count the evaluations.",
        "",
    ]


def mean_moves(
    frame: pd.DataFrame | None, task: str, variants: Sequence[str] | None = None, seeds: Sequence[int] | None = None
) -> dict[str, tuple[float, float, int]]:
    """
    Per variant, how far PnF moved its start states at its runs' last rollout (``pnf_final_distance``: the move of the
    final model, whose rollouts question 4 measures; a Q-gradient step grows with the Q scale during training, so the
    mean over the run's rollouts would understate it), as (mean, s.e., runs) over its finished runs.

    :param variants: only these (default: every variant with a move)
    :param seeds: only these seeds (a comparison's: its moves then belong to the runs it compares)
    """
    column = "pnf_final_distance"
    if frame is None or column not in frame.columns:
        return {}
    rows = frame[(frame["task"] == task) & frame["finished"].astype(bool) & frame[column].notna()]
    if variants is not None:
        rows = rows[rows["variant"].isin(list(variants))]
    if seeds is not None:
        rows = rows[rows["seed"].astype(int).isin([int(seed) for seed in seeds])]
    by_variant = rows.groupby("variant")[column]
    return {variant: (*mean_stderr(values.to_numpy(dtype=float)), len(values)) for variant, values in by_variant}


#: Steps of two perturbing variants that differ by this factor or more are flagged beside their comparison: the
#: difference may then be the step size's (PnF-Qgrad's raw gradient step grows with the Q scale; PnF-Rand moves at
#: most δmax), not the direction's or the filter's.
STEP_RATIO_FLAG = 1.5


#: Below this share of perturbed states among a variant's augmented starts over training, a difference from COMBO is
#: said to be hardly the perturbation's: the rest are seen states drawn as COMBO draws its rollout starts.
ALMOST_NONE = 0.05
#: The hyperparameters that set a perturbation's step (:class:`~sb3_pnf.pnf.COMBOPnF`): two variants alike in all of
#: them take the same steps, so a difference in their moves is what the filter kept, not the step size.
STEP_SETTINGS = ("perturbation", "delta_max", "n_steps", "sign", "normalize_gradient", "perturbation_space")


def step_settings(study: Study | None) -> dict[tuple[str, str], tuple[Any, ...]]:
    """(task, variant) -> the :data:`STEP_SETTINGS` of its evaluation runs (a tuned variant's chosen values); empty
    without a study."""
    if study is None:
        return {}
    return {
        (run.task, run.variant): tuple((run.hyperparams or {}).get(key) for key in STEP_SETTINGS)
        for run in study.runs
        if getattr(run, "stage", "evaluate") != "tune"
    }


def step_note(
    frame: pd.DataFrame, task: str, variant: str, other: str, settings: dict[tuple[str, str], tuple[Any, ...]] | None = None
) -> str:
    """
    Beside a comparison with a variant that perturbs: how far each perturbing side moved its kept perturbed start
    states at its runs' last rollout and what share of its augmented starts were perturbed states at all (at the last
    rollout and over training), so that a difference is not read as the direction's (or the filter's) alone when two
    steps differ in size (their ratio, and a flag from :data:`STEP_RATIO_FLAG`, unless both sides take the same step
    settings, where the gap is the filter's selection), nor as the perturbation's alone when a variant mostly fell
    back on seen states, which is what COMBO's augmentation starts from (below :data:`ALMOST_NONE` over training:
    hardly the perturbation's). Empty where neither side moved anything (COMBO against Filter only) or no move was
    recorded.

    :param settings: :func:`step_settings` of the study (None: not known, the ratio is flagged by size alone)
    """
    moves = {name: move for name, move in mean_moves(frame, task).items() if move[0] > 0}
    sides = [name for name in (variant, other) if name in moves]
    if not sides:
        return ""
    rows = frame[(frame["task"] == task) & frame["finished"].astype(bool)]

    def mean_share(column: str) -> Any:
        return rows.groupby("variant")[column].mean() if column in rows else None

    final, overall = mean_share("pnf_final_perturbed_share"), mean_share("pnf_perturbed_share")
    parts, fallbacks, hardly = [], [], []
    for name in sides:
        mean, _, n = moves[name]
        fraction = float(final.get(name, math.nan)) if final is not None else math.nan
        during = float(overall.get(name, math.nan)) if overall is not None else math.nan
        # (of its augmented starts: the f_aug share of each rollout's starts; the others are seen states anyway)
        of = ""
        if fraction == fraction:
            of = f", {share_text(fraction)} of its augmented starts perturbed at the last rollout"
        of += f", {share_text(during)} over training" if of and during == during else ""
        parts.append(f"{name} {mean:.3g}{of} ({n} run{'s' if n > 1 else ''})")
        if during < ALMOST_NONE:
            hardly.append(f"{name} {share_text(during)}")
        elif fraction < 0.5:
            fallbacks.append(f"{name} {share_text(1 - fraction)}")
    text = f" Mean move of the kept perturbed start states at the runs' last rollout: {'; '.join(parts)}"
    if len(sides) == 2:
        ratio = max(moves[variant][0], moves[other][0]) / min(moves[variant][0], moves[other][0])
        same = settings is not None and (task, variant) in settings and settings.get((task, variant)) == settings.get(
            (task, other)
        )
        if same:
            text += (f"; the kept moves differ {ratio:.1f}-fold at the same step settings (δmax, n_steps, direction): "
                     "the filter's selection, part of what this comparison measures")  # fmt: skip
        else:
            text += f"; the steps differ {ratio:.1f}-fold"
            if ratio >= STEP_RATIO_FLAG:
                text += (", so a difference between them may be the step size's rather than what the comparison sets "
                         "out to compare")  # fmt: skip
    if fallbacks:
        text += (f"; most augmented starts at the last rollout were seen states ({', '.join(fallbacks)}; beside the "
                 "f_aug share of the starts that are augmented at all, in *How far PnF moved the start states*), as "
                 "all of COMBO's are, so a late difference is only in part the perturbation's")  # fmt: skip
    if hardly:
        text += (f"; almost none of the augmented starts were perturbed states over training ({', '.join(hardly)} "
                 "perturbed): the rest are seen states, drawn as COMBO draws its rollout starts, so a difference is "
                 "hardly the perturbation's")  # fmt: skip
    return text + "."


def distance_answers(
    medians: pd.DataFrame | None, reps: int, horizons: dict[str, int] | None = None, frame: pd.DataFrame | None = None
) -> tuple[list[Render], list[Render], list[tuple[str, float]]]:
    """
    Question 4 over seeds: PnF's median distance of its unseen states against COMBO's, at the horizon its runs'
    rollouts reached (:func:`horizon_for`), with how far each variant moved its start states beside it, so a distance
    that follows the step size is not read as the direction's effect.

    :return: the Markdown, its lines for the summary of :func:`questions_section` (each written once the section's
        multiplicity is known), and the comparisons with two or more paired seeds as (what, t-test p-value), for the
        multiplicity count
    """
    if medians is None:
        return [], [], []
    sentences: list[Render] = []
    made: list[tuple[str, float]] = []
    verdicts: dict[tuple[str, str], list[SummaryTask]] = {}  # (variant, quantity) -> each task's verdict and place
    for task in medians["task"].unique():
        key = f"nn_median_h{horizon_for(task, horizons or {})}"
        rows = medians[medians["task"] == task]
        table = paired_comparisons(rows, BASELINE, key=key, reps=reps) if len(rows) and key in rows else pd.DataFrame()
        present = set(rows["variant"])
        for variant in NN_COMPARED:
            match = table[table["variant"] == variant] if len(table) else table
            if len(match):
                row = match.iloc[0]
                name = f"{variant} − {BASELINE}, {QUANTITY[key]}, {task}" if row["n"] >= 2 else None
                if name is not None:
                    made.append((name, float(row["p_t"])))
                # the moves of the variants it compares (a control's says nothing of them), on the seeds it compares
                moves = mean_moves(frame, task, NN_COMPARED, seeds=row["seeds"])
                note = move_note(variant, moves, seeds=row["seeds"]) if moves else ""
                answer = partial(distance_answer, row, variant, BASELINE, QUANTITY[key], task)
                sentences.append(_later(answer, name, after=note))
                where = _later(partial(where_text, task, row, interval_format(row)), name)
                judged = _later(partial(verdict, row, variant), name)
                verdicts.setdefault((variant, key), []).append((judged, where))
            elif variant in present or BASELINE in present:
                missing = [v for v in (variant, BASELINE) if v not in present]
                sentences.append(_fixed(missing_distances_answer(variant, BASELINE, QUANTITY[key], task, missing)))
    if not sentences:
        return [], [], []
    summary = [_summary("Q4", variant, BASELINE, QUANTITY[key], tasks) for (variant, key), tasks in verdicts.items()]
    intro = (
        "Per run, the median distance of the states its model predicted, one value per run, paired on the seeds where "
        "both runs have one (every finished run whose model was on the machine of a report, which recorded it in "
        "`nn_medians_TASK.json`):"
    )
    return [_fixed(intro), _fixed(""), *sentences, _fixed("")], summary, made
