"""
The tuning stage's advance: once every tuning run of a variant has finished, its group's rule chooses a
configuration (:mod:`sb3_pnf.study.selection`), the choice is recorded in the folder's ``selection.json`` and the
study is expanded again with it, so that the evaluation runs that waited for it can run.
"""

from __future__ import annotations

import tempfile
from typing import Any

from sb3_pnf.analysis.runs import Run
from sb3_pnf.study.errors import StudyError
from sb3_pnf.study.expand import RunSpec
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.selection import run_values, select
from sb3_pnf.study.storage import download_tree


def final_values(folder: StudyFolder, run: RunSpec) -> tuple[float | None, Any, float | None]:
    """
    A finished run's final average dataset Q-value, admissible range and score, from the storage: what its job
    recorded, else (runs finished by an older version) read from its run folder.
    """
    final = folder.read_state(run).get("final")
    if isinstance(final, dict) and "dataset_q" in final:
        bounds = final.get("q_bounds")
        return final.get("dataset_q"), tuple(bounds) if bounds else None, final.get("score")
    if folder.storage.is_local:
        return run_values(Run(folder.run_folder(run), label=run.variant))
    with tempfile.TemporaryDirectory() as local:
        download_tree(folder.storage, folder.run_folder_key(run), local)
        return run_values(Run(local, label=run.variant))


def advance_tuning(folder: StudyFolder, said: set[str] | None = None) -> bool:
    """
    Make every choice whose tuning runs have all finished (recorded in ``selection.json`` in the storage) and
    re-expand the study. Reads the storage only.

    A choice that cannot be made (a failed tuning run, no admissible configuration) is printed; its evaluation runs
    keep waiting.

    :param said: messages already printed (each is printed once per call of the driver)
    :return: True when a choice was made
    """
    said = set() if said is None else said

    def say(message: str) -> None:
        if message not in said:
            said.add(message)
            print(message)

    made = False
    for group, variant in dict.fromkeys((w.group, w.tuned_variant) for w in folder.study.waiting):
        runs = folder.study.tuning_runs(group, variant)
        if not runs or not all(folder.is_done(run) for run in runs):
            failed = [run.name for run in runs if folder.read_state(run).get("status") in ("failed", "skipped")]
            if failed:
                say(f"Tuning group {group!r} cannot choose for {variant!r} yet: {len(failed)} failed tuning runs "
                    f"(e.g. {failed[0]}); re-run the same command to retry them.")  # fmt: skip
            continue
        values = {run.run_id: final_values(folder, run) for run in runs}
        try:
            selection = select(folder.study, group, variant, values)
        except StudyError as exc:
            say(f"Tuning group {group!r} cannot choose for {variant!r}: {exc}")
            continue
        folder.record_selection(selection)
        print(f"Tuning group {group!r} chose {selection.chosen!r} for {variant!r} ({selection.reason}).")
        made = True
    if made:
        folder.reload()
    return made
