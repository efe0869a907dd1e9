"""
``python -m sb3_pnf.study report DIR``: the study's results as ``DIR/RESULTS.md``, ``DIR/RESULTS.csv`` and PNG figures.

A pipeline of small steps, one module each:

* :mod:`.collect`: every run and what it recorded (:func:`collect_results`) → a tidy table, one row per run
  (:func:`results_frame`, also written as ``RESULTS.csv``);
* :mod:`.statistics`: computations on that table only (:func:`score_table`, :func:`paired_comparisons`,
  :func:`aggregate_gate`, :func:`rliable_aggregates`, :func:`profile_thresholds`, the tasks at the floor);
* :mod:`.analyses`: what needs a trained model (the nearest-neighbour distances, PnF's filter against the step size),
  recorded beside RESULTS.md so that a later report without the models reuses it;
* :mod:`.figures`: the figures, each with the Markdown that shows it;
* :mod:`.conclusions`: the judgements in prose (what a comparison resolves, the answers to the paper's questions, the
  tasks at the floor, the caveats of few runs), as pure functions of the computed numbers;
* :mod:`.markdown`, :mod:`.questions` and :mod:`.provenance`: the Markdown sections (tables, the questions, the
  inputs and code that trained the runs) laid out from the numbers;
* :mod:`.pilot`: with ``--pilot DIR``, a convergence pilot's verdicts per task and curve, which decide the questions'
  comparisons that count and those shown as descriptive only;
* here: :func:`write_report`, which runs them in order.

The report holds

* the layout of the paper's Table 1: final normalised score, mean ± s.e. over seeds, per task × variant, and the
  final average dataset Q-value in the same layout;
* each variant against the baseline (``--baseline``, default COMBO, else the study's first variant) on the seeds
  both finished: the mean paired difference with a t interval on n − 1 degrees of freedom and a paired-bootstrap
  interval, and the exact sign-flip p-value;
* aggregates across tasks with rliable (IQM and mean with stratified-bootstrap intervals, descriptive below 10 seeds
  per task; probability of improvement over the baseline, performance profiles) only where every task × variant has at least
  :data:`MIN_RUNS_FOR_AGGREGATES` finished runs; otherwise the per-seed values and a note saying why. Degenerate
  bootstrap distributions (every resample equal) are named as such;
* average dataset Q-value (and score) curves per variant, per task;
* nearest-neighbour distance histograms of the unseen states visited by model rollouts at horizons 1 / 5 / 10;
* claim (b): the uncertainty's rank correlation with the true model error on model-rollout transitions, on seen states
  and on PnF's perturbed states, with intervals over runs and the paired perturbed − seen difference; the uncertainty
  against true model error with the low / mid / high categories (recorded during training);
* sign-ablation bars.

The figures are drawn by :mod:`sb3_pnf.analysis`; every table and figure says which seeds and steps it covers, the
machine and the command that made it. Runs that have not finished are left out and listed.
"""

from __future__ import annotations

import os
import re
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from sb3_pnf.analysis.pnf_log import PNF_SUMMARY, PNF_TAGS, pnf_summary
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report.analyses import (
    NN_COMPARED,
    NN_HORIZONS,
    NO_MODEL,
    load_study_model,
    nn_median_table,
    nn_variants,
    read_nn_distances,
    read_nn_medians,
    write_nn_distances,
)
from sb3_pnf.study.report.collect import (
    BASELINE,
    COLUMNS,
    OTHER_COPY_MARK,
    SPEARMAN_SETS,
    RunResult,
    baseline_dataset_q,
    collect_results,
    dataset_copy,
    resolve_baseline,
    results_frame,
    write_results_csv,
)
from sb3_pnf.study.report.figures import curve_figures, filter_figures, nn_figures, sign_figures, uncertainty_figures
from sb3_pnf.study.report.markdown import (
    aggregates_section,
    closing_section,
    markdown_table,
    paired_section,
    perturbation_section,
    run_count_line,
    stage_tables,
    tables_section,
)
from sb3_pnf.study.report.pilot import (
    PilotGate,
    own_curve_checks,
    pilot_line,
    pilot_section,
    read_pilots,
    task_steps,
)
from sb3_pnf.study.report.provenance import (
    NOT_RECORDED,
    behaviour_scores,
    code_label,
    code_section,
    inputs_section,
    machine_description,
    provenance_line,
    reproductions,
)
from sb3_pnf.study.report.questions import QUESTIONS, questions_section
from sb3_pnf.study.report.statistics import (
    FLOOR_SCORE,
    MIN_RUNS_FOR_AGGREGATES,
    aggregate_gate,
    claim_b_table,
    degenerate_intervals,
    floor_tasks,
    paired_comparisons,
    perturbed_seen_differences,
    profile_thresholds,
    rliable_aggregates,
    score_matrices,
    score_table,
)
from sb3_pnf.study.selection import read_selections, run_values, tuning_lines
from sb3_pnf.study.spec import Study, StudyError, load_study

__all__ = [
    "BASELINE",
    "COLUMNS",
    "FLOOR_SCORE",
    "MIN_RUNS_FOR_AGGREGATES",
    "NN_COMPARED",
    "NN_HORIZONS",
    "NOT_RECORDED",
    "NO_MODEL",
    "OTHER_COPY_MARK",
    "PNF_SUMMARY",
    "PNF_TAGS",
    "QUESTIONS",
    "SPEARMAN_SETS",
    "PilotGate",
    "RunResult",
    "aggregate_gate",
    "aggregates_section",
    "baseline_dataset_q",
    "claim_b_table",
    "code_label",
    "code_section",
    "collect_results",
    "contents_line",
    "curve_figures",
    "dataset_copy",
    "degenerate_intervals",
    "filter_figures",
    "floor_tasks",
    "github_anchor",
    "inputs_section",
    "load_study_model",
    "machine_description",
    "markdown_table",
    "nn_figures",
    "nn_median_table",
    "paired_comparisons",
    "paired_section",
    "perturbation_section",
    "perturbed_seen_differences",
    "pilot_section",
    "pnf_summary",
    "profile_thresholds",
    "questions_section",
    "read_nn_distances",
    "read_nn_medians",
    "read_pilots",
    "reproductions",
    "resolve_baseline",
    "results_frame",
    "rliable_aggregates",
    "score_matrices",
    "score_table",
    "sign_figures",
    "stage_tables",
    "uncertainty_figures",
    "write_nn_distances",
    "write_report",
    "write_results_csv",
]


def rollout_lengths(study: Study) -> dict[str, int]:
    """Per task, the rollout length its runs trained with (the longest, where variants differ; 5, COMBO's default)."""
    lengths: dict[str, int] = {}
    for spec in study.runs:
        length = int(spec.hyperparams.get("rollout_length", 5))
        lengths[spec.task] = max(lengths.get(spec.task, 0), length)
    return lengths


def github_anchor(heading: str) -> str:
    """The anchor GitHub (and most Markdown renderers) give a heading: lower case, punctuation dropped, spaces hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def contents_line(lines: Sequence[str]) -> str:
    """One line of links to the report's sections (its ``## `` headings), in their order."""
    headings = [line[3:].strip() for line in lines if line.startswith("## ")]
    return "Contents: " + " · ".join(f"[{h.split(':')[0].split(' (')[0]}](#{github_anchor(h)})" for h in headings)


def write_report(
    directory: str | os.PathLike,
    output: str | os.PathLike | None = None,
    nn_distances: bool = True,
    filter_response: bool = False,
    n_starts: int = 1000,
    reps: int = 2000,
    command: str | None = None,
    baseline: str | None = None,
    pilots: Sequence[str | os.PathLike] | None = None,
) -> Path:
    """
    Write ``RESULTS.md``, ``RESULTS.csv`` and the figures for the study folder ``directory``.

    :param directory: a study folder (``python -m sb3_pnf.study run ... --out DIR``)
    :param output: where to write (default: ``directory``)
    :param nn_distances: compute the nearest-neighbour histograms and question 4's per-run medians (loads the model
        of every finished COMBO / PnF-Qgrad / PnF-Rand run not recorded yet; without it, only the records are read)
    :param filter_response: probe PnF's filter against the step size on one model per task (about a minute each)
    :param n_starts: rollout start states for the histograms
    :param reps: bootstrap repetitions for the rliable and paired-bootstrap intervals
    :param command: the command line to quote (default: this process's)
    :param baseline: the variant every other one is compared with (default: COMBO, or the study's first variant where
        it has no COMBO)
    :param pilots: convergence pilot folders (``--pilot``), each with the ``convergence.json`` that ``python -m
        sb3_pnf.study convergence`` writes, later ones adding tasks (or replacing an earlier one's verdict on a task):
        the questions count a comparison of a final value only where the pilot's curve of it had settled, and show the
        others as descriptive (:func:`~.questions.questions_section`); None or empty: every comparison counts
    :return: the path of RESULTS.md
    :raises StudyError: ``directory`` is not a study folder, ``baseline`` is not one of its variants, or a pilot folder
        has no readable ``convergence.json`` (all checked before anything is written)
    """
    directory = Path(directory)
    if not (directory / "study.yml").is_file():
        raise StudyError(f"{directory} is not a study folder (no study.yml): pass the --out folder of a study run.")
    pilot: PilotGate | None = read_pilots(pilots) if pilots else None
    folder = StudyFolder(directory, load_study(directory / "study.yml"))
    study = folder.reload()  # with the tuning choices made so far: their evaluation runs are in the report
    baseline = resolve_baseline(study, baseline)
    out = Path(output) if output is not None else directory
    out.mkdir(parents=True, exist_ok=True)
    results = collect_results(folder)
    frame = results_frame(results)
    if pilot is not None:  # the pilot ran COMBO: each variant's own curves in the study are read by its rule too
        pilot = pilot.with_own(own_curve_checks(results, pilot, task_steps(frame)))
    write_results_csv(frame, out / "RESULTS.csv", root=directory)
    command = command or "python -m sb3_pnf.study " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    machine = machine_description()
    provenance = provenance_line(study, command, machine, pilot_line(pilot) if pilot is not None else "")
    aggregates, main_arms = aggregates_section(frame, baseline, out, reps, study.budget.n_timesteps, machine, pilot)
    histogram_variants = nn_variants(frame, baseline, main_arms)
    selections = read_selections(folder.selection_path)
    done = {run.storage_id for run in study.runs if folder.is_done(run)}
    tuning_values = {r.spec.run_id: run_values(r.run) for r in results if r.spec.stage == "tune" and r.finished}
    tuning_shares = {
        r.spec.run_id: r.pnf["perturbed_share"]
        for r in results
        if r.spec.stage == "tune" and r.finished and "perturbed_share" in r.pnf
    }
    tuning_section = (
        [
            "## Tuning: the configurations tried and the one chosen",
            "",
            *tuning_lines(study, selections, done, tuning_values, baseline, baseline_dataset_q(frame, baseline),
                          perturbed=tuning_shares),
        ]
        if study.tuning
        else []
    )
    nn_lines, nn_medians = (
        nn_figures(folder, frame, results, histogram_variants, out, n_starts, provenance, rollout_lengths(study))
        if nn_distances
        else ([], nn_median_table(folder, frame, results, out, n_starts, load_models=False))  # the records only
    )
    lines = [
        f"# Results: study `{study.name}`",
        "",
        # the study file's own words, not a finding: the sections below say what the runs measured
        *([f"The study file's description: {study.description.strip()}", ""] if study.description.strip() else []),
        run_count_line(frame, study) + f" {provenance}",
        "",
        *tuning_section,
        *inputs_section(folder, directory),
        *code_section(folder),
        *tables_section(frame, baseline, reps, {(w.task, w.variant) for w in study.waiting}, pilot, behaviour_scores(folder)),
        *(pilot_section(pilot, frame) if pilot is not None else []),
        *questions_section(
            frame,
            reps,
            {(w.task, w.variant) for w in study.waiting},
            nn_distances,
            nn_medians,
            rollout_lengths(study),
            pilot=pilot,
            study=study,
        ),
        *perturbation_section(frame, study),
        *aggregates,
        *curve_figures(frame, results, out, provenance, baseline),
        *uncertainty_figures(frame, results, out, baseline, provenance),
        *nn_lines,
        *(filter_figures(folder, frame, results, out, provenance) if filter_response else []),
        *sign_figures(frame, study, out, provenance),
        *closing_section(folder, frame, directory, command, pilot),
    ]
    lines[6:6] = [contents_line(lines), ""]  # after the run count: a reader finds the questions without scrolling
    report = out / "RESULTS.md"
    write_text_atomic(report, "\n".join(lines))
    return report
