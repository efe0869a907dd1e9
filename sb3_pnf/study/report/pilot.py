"""
The convergence gate of ``report --pilot DIR``: which of the questions' comparisons rest on curves that a convergence
pilot saw settle. ``python -m sb3_pnf.study convergence DIR --cap N`` writes the pilot's verdicts into
``DIR/convergence.json`` (:func:`~sb3_pnf.study.convergence.pilot_verdicts`: per task, the rule on the score curve and on
the dataset-Q curve alone); :func:`read_pilots` reads them, several pilots at once, and :func:`pilot_section` lays them
out. A final value read while its curve still moves compares learning speeds, not final policies, so a comparison the
pilot does not back is shown as descriptive and left out of the verdicts and the multiplicity count
(:func:`~.questions.questions_section`).

The pilot ran COMBO only. A variant can settle later than COMBO (PnF-Qgrad's step grows with the Q scale), so the
gate also reads the study's own curves (:func:`own_curve_checks`): per task and variant, the mean over its finished
evaluation runs, judged by the pilot's rule on its last window; a comparison with a variant whose own curve of the
compared value still moved there is descriptive too.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pnf.study.convergence import Curve, flat_false_alarm, read_curve, window_check
from sb3_pnf.study.report.collect import RunResult, dataset_copy, evaluation_stage
from sb3_pnf.study.report.conclusions import own_curve_cell, own_unsettled, pilot_cell, unsettled
from sb3_pnf.study.spec import StudyError

#: What the convergence command writes into a pilot folder.
VERDICTS_FILE = "convergence.json"
#: The questions' compared quantities that a pilot curve stands for: column of the tidy table -> the pilot's metric.
GATED = {"final_score": "score", "final_dataset_q": "dataset_q"}
#: The pilot's metrics as the report names them.
METRIC_NAMES = {"score": "score", "dataset_q": "dataset Q"}


@dataclass(frozen=True)
class Pilot:
    """One pilot folder's verdicts."""

    folder: Path
    #: the first 12 characters of the SHA-256 of its ``convergence.json``: which verdicts the report used
    digest: str
    #: task -> ``{"run", "steps", "verdict", "by_metric": {"score": ..., "dataset_q": ...}}``
    verdicts: dict[str, dict[str, Any]]


@dataclass(frozen=True)
class OwnCurve:
    """
    The pilot's rule on the last window of a variant's own mean curve in the study (:func:`own_curve_checks`).

    :param runs: the finished evaluation runs averaged
    :param budget: the last step of the mean curve (the window ends there); None where it could not be judged
    :param flat: per metric (``score``, ``dataset_q``), whether the curve moved within the rule's tolerance there;
        empty where it could not be judged
    :param reason: per metric, the numbers, in words; or ``why`` it could not be judged
    :param why: why the curve could not be judged ("" where it was): its comparisons keep the pilot's verdict, and
        the section names it
    """

    runs: int
    budget: int | None
    flat: dict[str, bool]
    reason: dict[str, str]
    why: str = ""


@dataclass(frozen=True)
class PilotGate:
    """The verdicts of one or more pilots; a task in several takes the last one's (a later pilot ran it again)."""

    pilots: list[Pilot] = field(default_factory=list)
    #: (task, variant) -> the rule on that variant's own mean curve in the study; empty: not read
    own: dict[tuple[str, str], OwnCurve] = field(default_factory=dict)

    def source(self, task: str) -> Pilot | None:
        """The pilot whose verdict on ``task`` the report uses (the last that ran it), None where none did."""
        return next((p for p in reversed(self.pilots) if task in p.verdicts), None)

    def verdict(self, task: str, metric: str) -> dict[str, Any] | None:
        """The verdict on ``task``'s curve of ``metric`` (``score`` or ``dataset_q``); None where no pilot ran the task."""
        pilot = self.source(task)
        return None if pilot is None else pilot.verdicts[task]["by_metric"][metric]

    def mark(self, task: str, key: str, steps: int | None = None) -> str | None:
        """
        None where the pilot backs comparing ``key`` on ``task`` at ``steps`` gradient steps, else the mark of a
        descriptive comparison (:func:`~.conclusions.unsettled`); a quantity no pilot curve stands for (not in
        :data:`GATED`) is never marked.
        """
        return unsettled(self.verdict(task, GATED[key]), steps) if key in GATED else None

    def own_mark(self, task: str, variants: Sequence[str], key: str) -> str | None:
        """
        None where every one of ``variants`` has its own curve of ``key`` on ``task`` flat at its end (or none read),
        else the mark of a descriptive comparison naming the variants whose curve still moved
        (:func:`~.conclusions.own_unsettled`).
        """
        if key not in GATED:
            return None
        moving = {
            variant: self.own[(task, variant)].reason[GATED[key]]
            for variant in variants
            if (task, variant) in self.own and self.own[(task, variant)].flat.get(GATED[key]) is False
        }
        return own_unsettled(moving) if moving else None

    def with_own(self, own: dict[tuple[str, str], OwnCurve]) -> PilotGate:
        """This gate with the study's own curves read (:func:`own_curve_checks`)."""
        return PilotGate(self.pilots, own)

    def rule(self, task: str) -> dict[str, Any]:
        """The rule's parameters the pilot judged ``task`` with (the defaults where no pilot ran it)."""
        pilot = self.source(task)
        verdict = pilot.verdicts[task]["by_metric"]["score"] if pilot is not None else {}
        return dict(verdict.get("rule") or {})


def mean_curve(curves: Sequence[Curve]) -> Curve:
    """
    The mean of several runs' curves on the steps they all evaluated: score and dataset Q averaged, the score's
    standard error that of the mean of independent evaluations (``sqrt(Σ se²) / n``).
    """
    common = sorted(set.intersection(*(set(c.steps.tolist()) for c in curves)))
    at = [np.searchsorted(c.steps, common) for c in curves]
    n = len(curves)
    return Curve(
        steps=np.asarray(common, dtype=np.int64),
        score=np.mean([c.score[i] for c, i in zip(curves, at, strict=True)], axis=0),
        score_se=np.sqrt(np.sum([c.score_se[i] ** 2 for c, i in zip(curves, at, strict=True)], axis=0)) / n,
        dataset_q=np.mean([c.dataset_q[i] for c, i in zip(curves, at, strict=True)], axis=0),
    )


def _not_judged(runs: int, why: str) -> OwnCurve:
    return OwnCurve(runs=runs, budget=None, flat={}, reason={m: f"not judged: {why}" for m in GATED.values()}, why=why)


def own_curve_checks(
    results: Sequence[RunResult], gate: PilotGate, steps: Mapping[str, int] | None = None
) -> dict[tuple[str, str], OwnCurve]:
    """
    The pilot's rule (its tail, noise factor, dataset-Q tolerance and window size for the task) on the last window of
    each variant's own mean curve over its finished evaluation runs: whether the compared final values were read
    where that variant had settled, not only COMBO in the pilot.

    :param steps: per task, the gradient steps its compared final values were read at (:func:`task_steps`): a mean
        curve that ends before them is not judged
    :return: (task, variant) -> :class:`OwnCurve`, one per task and variant with finished evaluation runs; one whose
        curves are not on this machine, share no evaluation steps, end early, hold too few evaluations for the window
        or non-finite values is *not judged* (``why``), which leaves its comparisons to the pilot's verdict
    """
    groups: dict[tuple[str, str], list[Curve]] = {}
    unread: dict[tuple[str, str], int] = {}
    for result in results:
        if result.spec.stage == "tune" or not result.finished:
            continue
        key = (result.spec.task, result.spec.variant)
        try:
            if result.run is None:
                raise FileNotFoundError
            groups.setdefault(key, []).append(read_curve(result.run.path))
        except (OSError, KeyError, ValueError, zipfile.BadZipFile):
            unread[key] = unread.get(key, 0) + 1  # its curves are not here (only its records), or not readable
    own = {}
    for key in dict.fromkeys([*groups, *unread]):
        task, variant = key
        curves = groups.get(key, [])
        if unread.get(key):
            own[key] = _not_judged(len(curves) + unread[key], f"the curves of {unread[key]} of its runs are not readable here")
            continue
        rule = gate.rule(task)
        tail, noise_factor = float(rule.get("tail", 0.2)), float(rule.get("noise_factor", 2.0))
        tolerance, min_points = float(rule.get("q_tolerance", 0.05)), int(rule.get("min_points", 3))
        curve = mean_curve(curves)
        if not len(curve.steps):
            own[key] = _not_judged(len(curves), "its runs share no evaluation step")
            continue
        read_at = (steps or {}).get(task)
        if read_at is not None and int(curve.steps[-1]) < read_at:
            own[key] = _not_judged(len(curves), f"its mean curve ends at {int(curve.steps[-1]):,} steps, before {read_at:,}")
            continue
        check = window_check(curve, int(curve.steps[-1]), tail, noise_factor, min_points)
        if check is None:
            own[key] = _not_judged(len(curves), f"fewer than {min_points} evaluations in the last {tail:.0%}")
            continue
        if not all(np.isfinite([check.score_change, check.score_noise, check.q_change, check.q_scale])):
            own[key] = _not_judged(len(curves), "non-finite values in its last window")
            continue
        # rounded first, so that a line flat to rounding reads +0.0, not -0.0
        score_move, q_move = round(check.score_change, 1) + 0.0, round(check.q_change / max(check.q_scale, 1e-12), 3) + 0.0
        own[(task, variant)] = OwnCurve(
            runs=len(curves),
            budget=check.budget,
            flat={"score": check.score_flat, "dataset_q": check.q_flat(tolerance)},
            reason={
                "score": f"{score_move:+.1f} over the last {tail:.0%}, against a threshold of {check.score_noise:.1f} "
                f"({noise_factor:g} × an evaluation's s.e.)",
                "dataset_q": f"{q_move:+.1%} over the last {tail:.0%}, against a tolerance of {tolerance:.0%}",
            },
        )
    return own


def _unreadable(path: Path, folder: Path, why: str) -> StudyError:
    return StudyError(
        f"--pilot {folder}: {path} {why}. It holds the convergence pilot's verdicts: write it with "
        f"`python -m sb3_pnf.study convergence {folder} --cap N` (N: the most gradient steps the study can afford)."
    )


def _checked(path: Path, folder: Path, verdicts: Any) -> dict[str, dict[str, Any]]:
    """The verdicts of ``path`` where they have the layout of :func:`~sb3_pnf.study.convergence.pilot_verdicts`."""
    if not isinstance(verdicts, dict):
        raise _unreadable(path, folder, f"is not a mapping of task to verdict (it holds a {type(verdicts).__name__})")
    for task, entry in verdicts.items():
        by_metric = entry.get("by_metric") if isinstance(entry, dict) else None
        for metric in GATED.values():
            verdict = by_metric.get(metric) if isinstance(by_metric, dict) else None
            if (
                not isinstance(verdict, dict)
                or not isinstance(verdict.get("converged"), bool)
                or not isinstance(verdict.get("reason"), str)
            ):
                why = (
                    f"has no verdict on the {METRIC_NAMES[metric]} curve of {task!r} (by_metric.{metric} with "
                    "converged and reason; a file from before the verdicts per curve)"
                )
                raise _unreadable(path, folder, why)
    return verdicts


def read_pilots(folders: Sequence[str | os.PathLike]) -> PilotGate:
    """
    The verdicts of the pilot folders, in the order given.

    :param folders: pilot study folders, each with its ``convergence.json``; a later one's verdict on a task replaces
        an earlier one's
    :raises StudyError: a folder without a readable ``convergence.json`` (the message names the file and the command
        that writes it)
    """
    pilots = []
    for given in folders:
        folder = Path(given)
        path = folder / VERDICTS_FILE
        if not path.is_file():
            raise _unreadable(path, folder, "does not exist")
        try:
            raw = path.read_bytes()
            verdicts = json.loads(raw)
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _unreadable(path, folder, f"cannot be read ({exc})") from None
        digest = hashlib.sha256(raw).hexdigest()[:12]
        pilots.append(Pilot(folder, digest, _checked(path, folder, verdicts)))
    return PilotGate(pilots)


def task_steps(frame: pd.DataFrame) -> dict[str, int]:
    """Per task, the fewest gradient steps of its finished evaluation runs: where its compared final values were read."""
    if "steps" not in frame.columns:
        return {}
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done["steps"].notna()]
    return {str(task): int(steps.min()) for task, steps in done.groupby("task", sort=False)["steps"]}


def pilot_dataset_copy(pilot: Pilot, task: str) -> str:
    """
    Which copy of the task's dataset the pilot's run trained on (:func:`~.collect.dataset_copy` of its state record,
    ``state/TASK__VARIANT__SEEDn.json`` for its run ``runs/TASK/VARIANT/seedN``); "" where it recorded none.
    """
    run = str(pilot.verdicts.get(task, {}).get("run", ""))
    parts = run.split("/")
    if len(parts) != 4 or parts[0] != "runs":
        return ""
    path = pilot.folder / "state" / f"{parts[1]}__{parts[2]}__{parts[3]}.json"
    try:
        return dataset_copy(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return ""


def copy_lines(gate: PilotGate, frame: pd.DataFrame) -> list[str]:
    """
    The tasks whose pilot run trained on another copy of the dataset than this study's runs (the same recipe made
    again, e.g. on another machine or after a fix): the verdict then speaks for the recipe's curve, not for the study's
    copy, and a reader must know it.
    """
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool)] if "dataset" in done.columns else done.iloc[0:0]
    lines = []
    for task in done["task"].unique():
        pilot = gate.source(task)
        mine = pilot_dataset_copy(pilot, task) if pilot is not None else ""
        ours = sorted({str(c) for c in done.loc[done["task"] == task, "dataset"] if isinstance(c, str) and c})
        if mine and ours and ours != [mine]:
            lines.append(
                f"* {task}: the pilot's run trained on copy `{mine}` of the dataset, this study's runs on "
                f"{' / '.join(f'`{c}`' for c in ours)} (the task's recipe run again): the pilot's verdict is read for "
                "the recipe's learning curve, not measured on this study's copy."
            )
    return [*lines, ""] if lines else []


def pilot_line(gate: PilotGate) -> str:
    """The pilot folders the report's gate read, for the report's provenance."""
    return "Convergence gate: " + ", ".join(f"`{p.folder}` ({VERDICTS_FILE} `{p.digest}`)" for p in gate.pilots) + "."


def pilot_section(gate: PilotGate, frame: pd.DataFrame, steps: Mapping[str, int] | None = None) -> list[str]:
    """
    Markdown: the pilot folders, and per task of the study the pilot's reason on each curve, with whether the
    questions count its comparisons of that quantity or show them as descriptive.

    :param steps: per task, the gradient steps its compared values were read at (default: :func:`task_steps`)
    """
    steps = task_steps(frame) if steps is None else steps
    folders = ", ".join(f"`{p.folder}` ({VERDICTS_FILE} `{p.digest}`)" for p in gate.pilots)
    lines = [
        "## Convergence gate: what the pilot says of each curve",
        "",
        f"From the convergence pilot{'s' if len(gate.pilots) > 1 else ''} {folders}"
        + ("; a task in several takes the last one's verdict" if len(gate.pilots) > 1 else "")
        + ". The questions below count a comparison of final normalised scores only on a task whose score curve had "
        "settled in the pilot within these runs' steps, and one of final dataset Q-values only where the dataset-Q "
        "curve had; the others are shown as descriptive, as are those on a task no pilot ran. A score verdict's "
        "noise (or threshold) is the most its least-squares line may move over the window: the rule's noise factor "
        "(2 by default) times the median standard error of one evaluation there, not one standard error. A curve "
        "settles at a budget only if every later window of the pilot, to the end of its curve, is flat too (\"flat "
        "there, but not after it\": the pilot ran on past these runs' steps and moved again). A window is the part of "
        "the curve up to its budget that the pilot's rule names (its last 20 % by default: at 100,000 steps with an "
        "evaluation every 10,000, three evaluations, so its least-squares line moves about as much as its last "
        "evaluation minus its first). On a flat curve whose evaluations differ only by independent noise of one "
        "evaluation's standard error, that move has standard deviation √2 s.e., so it passes 2 s.e. by chance with "
        f"probability {flat_false_alarm(3, 2.0):.2f}: about one flat score curve in {round(1 / flat_false_alarm(3, 2.0))} "
        "reads as still moving from evaluation noise alone.",
        "",
        f"| task | pilot run | {METRIC_NAMES['score']} | {METRIC_NAMES['dataset_q']} |",
        "| --- | --- | --- | --- |",
    ]
    for task in evaluation_stage(frame)["task"].unique():
        pilot = gate.source(task)
        run = f"`{pilot.folder}/{pilot.verdicts[task].get('run', '')}`" if pilot is not None else "—"
        cells = [pilot_cell(gate.verdict(task, metric), steps.get(task)) for metric in GATED.values()]
        lines.append(f"| {task} | {run} | {' | '.join(cells)} |")
    lines.append("")
    lines += copy_lines(gate, frame)
    if gate.own:
        lines += [
            "The pilot ran COMBO only, and a variant may settle later (PnF-Qgrad's step grows with the Q scale). Each "
            "variant's own curves in this study, the mean over its finished evaluation runs, judged by the pilot's "
            "rule on the last window (the score's least-squares line moving at most its threshold, the rule's noise "
            "factor times the median standard error of one evaluation in the window; the dataset Q's within the "
            "tolerance of its magnitude): a comparison with a variant whose own "
            "curve of the compared value still moved there is descriptive too. A curve that could not be judged "
            "leaves its comparisons to the pilot's verdict, and is named here.",
            "",
            f"| task | variant | runs | {METRIC_NAMES['score']} | {METRIC_NAMES['dataset_q']} |",
            "| --- | --- | --- | --- | --- |",
            *(
                f"| {task} | {variant} | {own.runs} | "
                + " | ".join(own_curve_cell(own.flat.get(m), own.reason[m]) for m in GATED.values())
                + " |"
                for (task, variant), own in gate.own.items()
            ),
            "",
        ]
    return lines
