"""
What a study's report needs from the runs' models and TensorBoard events, recorded in the study folder while they
are on this machine: ``python -m sb3_pnf.study keep DIR``.

Models (``ENV.zip``, a few MB each) and events are not committed with a study folder, and a folder continued on
another machine has lost them. The report's analyses that read them keep what they measured beside ``RESULTS.md``,
and a later report shows those records for the same runs; but only a report made while the models were here wrote
them. ``keep`` writes the same records without writing a report, so it can follow each finished run:

* ``pnf_summary.json`` beside every finished PnF run whose events are here (:func:`~sb3_pnf.analysis.pnf_log.pnf_summary`:
  the report's *How far PnF moved the start states*), read as the report reads it;
* ``nn_medians_TASK.json``: the median nearest-neighbour distance of every finished COMBO, PnF-Qgrad and PnF-Rand run
  of the evaluation stage whose model is here (question 4), and ``nn_distances_TASK.npz``, the histograms' runs
  (:func:`~.analyses.histogram_distances`, :func:`~.analyses.nn_median_table`);
* with ``filter_response``: ``filter_response_TASK.json``, PnF's filter against the step size on one model per task
  (:func:`~.analyses.best_filter_response`).

What is recorded already, for the same run and the same settings, is read and not measured again, so ``keep`` can run
after every finished run. The re-evaluation on more episodes needs the final models too: ``reevaluate`` keeps it.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report.analyses import (
    best_filter_response,
    filter_response_candidates,
    histogram_distances,
    nn_median_table,
    nn_variants,
)
from sb3_pnf.study.report.collect import BASELINE, collect_results, finished_runs, results_frame
from sb3_pnf.study.spec import StudyError, load_study


def keep_records(
    directory: str | os.PathLike,
    n_starts: int = 1000,
    filter_response: bool = False,
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """
    Record, in the study folder ``directory``, what the report measures on the models and events that are here.

    :param n_starts: rollout start states of the nearest-neighbour measurement (the report's default; medians of
        other settings are kept apart and are not comparable)
    :param filter_response: also probe PnF's filter on one model per task (a minute or three each)
    :param say: where the per-task lines go
    :return: ``pnf_summaries`` (finished PnF runs whose summary is kept), ``nn_medians`` (task -> runs recorded at
        this setting), ``histograms`` (task -> variant -> the run its histogram comes from), ``filter_response``
        (task -> the run probed)
    :raises StudyError: ``directory`` is not a study folder (checked before anything is written)
    """
    directory = Path(directory)
    if not (directory / "study.yml").is_file():
        raise StudyError(f"{directory} is not a study folder (no study.yml): pass the --out folder of a study run.")
    folder = StudyFolder(directory, load_study(directory / "study.yml"))
    folder.reload()  # with the tuning choices made so far: their evaluation runs are kept too
    results = collect_results(folder)  # writes each finished PnF run's pnf_summary.json where its events are here
    frame = results_frame(results)
    kept_pnf = [r.spec.run_id for r in results if r.finished and r.spec.algo == "combo_pnf" and r.pnf]
    outcome: dict[str, Any] = {"pnf_summaries": kept_pnf, "nn_medians": {}, "histograms": {}, "filter_response": {}}
    measured: dict[str, Any] = {}  # run name -> distances the histograms measured now, for the medians
    variants = nn_variants(frame, BASELINE, [])  # the report adds the rliable arms' where their models are here
    for task in frame["task"].unique():
        record = directory / f"nn_distances_{task}.npz"
        distances, used = histogram_distances(folder, finished_runs(frame, results, task), variants, record, n_starts, task)
        measured.update({used[variant]["run"]: d for variant, d in distances.items()})
        outcome["histograms"][task] = {variant: entry["run"] for variant, entry in used.items()}
    medians = nn_median_table(folder, frame, results, directory, n_starts, measured=measured)
    for task in frame["task"].unique():
        rows = medians[medians["task"] == task]
        outcome["nn_medians"][task] = [f"{v} seed {s}" for v, s in zip(rows["variant"], rows["seed"])]
        if filter_response:
            found = best_filter_response(folder, filter_response_candidates(frame, results, task),
                                         directory / f"filter_response_{task}.json")  # fmt: skip
            if found is not None:
                outcome["filter_response"][task] = found[0].spec.name
        probed = f"; filter response: {outcome['filter_response'][task]}" if task in outcome["filter_response"] else ""
        say(f"{task}: nearest-neighbour medians of {len(outcome['nn_medians'][task])} runs; histograms: "
            f"{', '.join(f'{v} ({r})' for v, r in outcome['histograms'][task].items()) or 'none'}{probed}")  # fmt: skip
    say(f"PnF statistics kept for {len(kept_pnf)} finished PnF runs (pnf_summary.json beside each).")
    return outcome


__all__ = ["keep_records"]
