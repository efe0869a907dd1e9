"""
PnF's statistics of one run, summarised from what it logged at every rollout (how far it moved its start states, how
many candidates its filter kept, what share of the augmented starts were perturbed states at all), and kept beside the
run in ``pnf_summary.json``: its TensorBoard events are not committed with a study folder, and a folder continued on
another machine has lost them, so the summary is what travels (a study's train job writes it when a run finishes).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from sb3_pnf.analysis.events import event_files, scalar_records
from sb3_pnf.common.io import write_text_atomic

#: The PnF statistics of a run that the report summarises (TensorBoard tags logged at every rollout).
PNF_TAGS = ("pnf/mean_l2_distance", "pnf/acceptance_rate", "pnf/shortfall", "pnf/n_aug")
#: The keys of a run's :func:`pnf_summary`; a cached summary without one of them is read again from the events.
PNF_SUMMARY_KEYS = (
    "mean_distance",
    "final_distance",
    "acceptance_rate",
    "perturbed_share",
    "final_perturbed_share",
    "kept_rollouts",
)
#: Beside each finished run: its PnF statistics, read once from its TensorBoard events (which are not committed).
PNF_SUMMARY = "pnf_summary.json"


def pnf_summary(log_folder: Path) -> dict[str, float]:
    """
    How far a run's PnF moved its start states: the mean over its rollouts that kept any perturbed state of the mean
    L2 distance of the accepted states from the seen states they came from (``mean_distance``; a rollout whose filter
    kept nothing logs 0, which is no move, and is left out), the last such rollout's (``final_distance``), the share
    of rollouts that kept any (``kept_rollouts``), the mean acceptance rate of the filter, and the share of the
    augmented start states that were perturbed states at all (``perturbed_share`` over the rollouts,
    ``final_perturbed_share`` at the last): where too few candidates pass the filter within its rounds, PnF fills
    the rest with seen states (:func:`~sb3_pnf.pnf.augment.perturb_and_filter`'s shortfall), so a configuration whose
    filter rejects nearly everything augments with seen states, as COMBO would. A step logged twice (a resumed run
    replays the rollouts after its checkpoint) counts once, with its later value.

    Read from the run's TensorBoard events (``LOG_FOLDER/tb``) and kept in ``LOG_FOLDER/pnf_summary.json``, so that a
    report from a copy of the folder without the events (they are not committed) still has them; a kept summary
    from before a statistic was summarised is read again where the events are there. Empty for a run that logged no
    PnF statistics (COMBO) or has neither file.
    """
    cached = log_folder / PNF_SUMMARY
    events = event_files(log_folder)
    summary: dict[str, float] = {}
    if cached.is_file():
        summary = {k: float(v) for k, v in json.loads(cached.read_text()).items()}
        if not events or not summary or set(PNF_SUMMARY_KEYS) <= set(summary):
            return summary
    if not events:
        return {}
    # step -> value: a resumed run replays the rollouts after its checkpoint, which count once
    records = scalar_records(log_folder, PNF_TAGS)
    summary = {}
    moves = records["pnf/mean_l2_distance"]
    if moves:
        steps = list(moves)
        shortfall, wanted = (np.array([records[tag].get(s, np.nan) for s in steps]) for tag in PNF_TAGS[2:])
        # a rollout whose filter kept nothing logs a move of 0 (no state moved): the mean move is over kept states
        kept = ~(np.isfinite(shortfall) & np.isfinite(wanted) & (shortfall >= wanted))
        distances = np.array([moves[s] for s in steps])
        if kept.any():
            summary = {"mean_distance": float(distances[kept].mean()), "final_distance": float(distances[kept][-1])}
        summary["kept_rollouts"] = float(kept.mean())
        if records["pnf/acceptance_rate"]:
            summary["acceptance_rate"] = float(np.mean(list(records["pnf/acceptance_rate"].values())))
        logged = np.isfinite(shortfall) & np.isfinite(wanted) & (wanted > 0)
        if logged.all():  # logged together at every rollout
            share = 1.0 - shortfall / wanted
            summary["perturbed_share"] = float(share.mean())
            summary["final_perturbed_share"] = float(share[-1])
    if summary:  # a run that logged no PnF statistics (COMBO) gets no file: there is nothing to keep
        write_text_atomic(cached, json.dumps(summary, indent=1))
    return summary
