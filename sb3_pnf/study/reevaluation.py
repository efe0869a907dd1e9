"""
The study's evaluation runs evaluated again on more episodes: the final scores with less evaluation noise.

A run's final score is the mean over the study's ``eval_episodes`` episodes (20 in study v3), and on a task with
heavy-tailed returns that is noisy: one pen-expert policy's blocks of 20 episodes scored 11.8 to 50.1
(``results/cpu-v3/NOTES.md``). ``python -m sb3_pnf.study reevaluate DIR --episodes N`` evaluates each finished
evaluation run's final model again on ``N`` episodes from the run's own evaluation seed
(:func:`~sb3_pnf.analysis.reevaluate.reevaluate_run`: the first ``eval_episodes`` of them are its final evaluation) and
keeps the result beside the run as ``reevaluation.json``; the report then sets the same paired comparisons on these
scores beside the study's own (``report``: "re-evaluated").

The runs' models are not committed: a run without its model is named and left out (``reproduce DIR RUN --keep-model``
brings a finished run's model back). A run already re-evaluated on ``N`` episodes is skipped, so the command resumes.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_pnf.analysis.reevaluate import check_blocks, reevaluate_run
from sb3_pnf.analysis.runs import Run
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.study.folder import StudyFolder, open_folder

#: beside each re-evaluated run (in its zoo run folder)
REEVALUATION_FILE = "reevaluation.json"


def read_reevaluation(run_folder: str | Path) -> dict[str, Any] | None:
    """A run's re-evaluation (``episodes``, ``score`` mean and ``stderr``, ``seed``, ...), or None."""
    path = Path(run_folder) / REEVALUATION_FILE
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if isinstance(record, dict) and record.get("score") is not None else None


def reevaluate_study(
    directory: str | Path,
    episodes: int,
    block: int | None = None,
    tasks: list[str] | None = None,
    say: Callable[[str], None] = print,
) -> dict[str, list[str]]:
    """
    Re-evaluate every finished evaluation-stage run of the study in ``directory`` on ``episodes`` episodes.

    :param tasks: only these tasks (default: all)
    :param block: also keep each block's score of this many episodes (must divide ``episodes``)
    :return: run ids per outcome: ``done`` (re-evaluated now), ``kept`` (already on ``episodes``), ``no_model``
    """
    try:
        check_blocks(episodes, block)
    except ValueError as exc:
        raise ConfigurationError(str(exc)) from None
    folder = open_folder(directory)
    if not folder.storage.is_local:
        raise ConfigurationError(f"{directory}: re-evaluate a local copy of the study folder (`report DIR --local`).")
    unknown = sorted(set(tasks or ()) - set(folder.study.tasks))
    if unknown:
        known = ", ".join(folder.study.tasks)
        raise ConfigurationError(f"--tasks {', '.join(unknown)}: not a task of {folder.study.path} ({known}).")
    outcome: dict[str, list[str]] = {"done": [], "kept": [], "no_model": []}
    runs = _evaluation_runs(folder, tasks)
    for i, spec in enumerate(runs, start=1):
        run_folder = folder.run_folder(spec)
        earlier = read_reevaluation(run_folder)
        if earlier is not None and earlier.get("episodes") == episodes:
            outcome["kept"].append(spec.run_id)
            continue
        run = Run(run_folder, label=spec.variant)
        final = run.path / f"{run.env}.zip"  # the final model itself: a checkpoint is not what was evaluated
        if not final.is_file():
            outcome["no_model"].append(spec.run_id)
            say(f"[{i}/{len(runs)}] {spec.run_id}: no final model here ({final}): left out.")
            continue
        start = time.perf_counter()
        result = reevaluate_run(run, episodes=episodes, block=block)
        command = f"python -m sb3_pnf.study reevaluate DIR --episodes {episodes}" + (f" --block {block}" if block else "")
        record = {
            "episodes": int(result["n_episodes"]),
            "seed": int(result["seed"]),
            "score": result["normalized_score_mean"],
            "stderr": result["normalized_score_stderr"],
            "return_mean": result["return_mean"],
            "scores": result["normalized_scores"],
            **({"blocks": result["blocks"], "block_sd": result["block_sd"]} if block else {}),
            "model": Path(result["model"]).name,
            "seconds": round(time.perf_counter() - start, 1),
            "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": command,
        }
        write_text_atomic(run_folder / REEVALUATION_FILE, json.dumps(record, indent=1))
        outcome["done"].append(spec.run_id)
        replaced = f" (replacing its {earlier['episodes']}-episode one)" if earlier else ""
        say(f"[{i}/{len(runs)}] {spec.run_id}: {record['score']:.1f} ± {record['stderr']:.1f} over {episodes} episodes"
            f"{replaced}, {record['seconds']:.0f} s")  # fmt: skip
    return outcome


def _evaluation_runs(folder: StudyFolder, tasks: list[str] | None) -> list[Any]:
    """The finished runs of the study's evaluation stage (all runs when it has no stages), once each, in study order."""
    stages = [run.stage for run in folder.study.runs]
    last = stages[-1] if stages else None
    runs = [r for r in folder.study.runs if r.stage == last and (not tasks or r.task in tasks) and folder.is_done(r)]
    return list({r.run_id: r for r in runs}.values())


__all__ = ["REEVALUATION_FILE", "read_reevaluation", "reevaluate_study"]
