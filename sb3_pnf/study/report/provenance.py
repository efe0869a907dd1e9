"""
What made the report's numbers, as the report says it: the machine (:func:`machine_description`), the study, seeds,
budget and command (:func:`provenance_line`), the inputs each finished run was trained on (:func:`inputs_section`) and
the code that trained it (:func:`code_section`), from the runs' state records.
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import re
import shlex
import time
from pathlib import Path
from typing import Any

import torch as th

from sb3_pnf.data.card import DatasetCard
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report.collect import OTHER_COPY_MARK
from sb3_pnf.study.spec import RunSpec, Study
from sb3_pnf.version import code_version


def machine_description() -> str:
    """CPU model and count, OS and torch version: what the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = f", GPU {th.cuda.get_device_name(0)}" if th.cuda.is_available() else ", no GPU"
    return f"{cpu}, {os.cpu_count()} cores{gpu}; {platform.system()} {platform.release()}; torch {th.__version__}"


def provenance_line(study: Study, command: str, machine: str, pilots: str = "") -> str:
    """
    The sentence under every table and figure: the study, its seeds and budget, the machine, command and date.

    :param pilots: the convergence pilots whose verdicts gate the questions (:func:`~.pilot.pilot_line`), "" for none
    """
    seeds = ", ".join(str(s) for s in study.seeds)
    tuning = sorted({seed for group in study.tuning.values() for seed in group.seeds})
    seeds = (f"evaluation seeds {seeds}, tuning seeds {', '.join(str(s) for s in tuning)}" if tuning
             else f"seeds {seeds}")  # fmt: skip
    return (
        f"Study `{study.name}` ({study.path.name}), {seeds}; {study.budget.n_timesteps:,} gradient steps per run, "
        f"final evaluation over {study.budget.eval_episodes} episodes. Machine: {machine}. Made by `{command}` on "
        f"{time.strftime('%Y-%m-%d')}." + (f" {pilots}" if pilots else "")
    )


def reproductions(folder: StudyFolder, spec: RunSpec) -> list[dict[str, Any]]:
    """Every ``python -m sb3_pnf.study reproduce`` of a run, oldest first (``reproduced.json`` beside its files)."""
    record = folder.storage.read_json(folder.reproduction_key(spec))
    if isinstance(record, dict):  # one attempt, as the first version wrote it
        record = [record]
    return [r for r in record or [] if isinstance(r, dict)]


def inputs_section(folder: StudyFolder, directory: str | os.PathLike = "DIR") -> list[str]:
    """
    Markdown of the inputs the finished runs were trained on, from their state records: one copy of each dataset and
    of each seed's dynamics model, or the runs that were trained on each copy (a dataset or dynamics model made again
    on another machine and accepted with ``--accept-new-inputs``). For runs trained before fits were fingerprinted, a
    fit made again after such a run started (a new machine) is all that can be told, unless ``reproduce`` checked it.

    :param directory: the study folder as the command to check a fit should name it
    """
    datasets: dict[str, dict[str, list[str]]] = {}  # dataset folder -> fingerprint -> runs
    models: dict[str, dict[str, list[str]]] = {}  # dynamics key -> fingerprint -> runs
    timing: dict[str, dict[str, list[str]]] = {}  # dynamics key -> "earlier" (unfingerprinted) / "current" -> runs
    refits: dict[str, float] = {}
    verified: dict[str, list[str]] = {}  # dynamics key -> earlier runs reproduced exactly with the fit made again
    differed: dict[str, list[str]] = {}  # dynamics key -> earlier runs whose reproduction with it did not match
    to_check: dict[str, list[tuple[bool, str]]] = {}  # dynamics key -> (resumed?, id) of the earlier runs
    runs = unfingerprinted = 0
    seen: set[str] = set()
    for spec in folder.study.runs:
        if spec.storage_id in seen or not folder.is_done(spec):
            continue
        seen.add(spec.storage_id)
        runs += 1
        state = folder.read_state(spec)
        # every attempt's inputs: a resumed run may have been trained on more than one copy
        attempts = [*state.get("inputs_history", []), state.get("inputs") or {}]
        for table, key, digest in [
            *((datasets, folder.dataset_key(spec), i.get("dataset")) for i in attempts),
            *((models, spec.dynamics_key, i.get("dynamics_fingerprint")) for i in attempts),
        ]:
            names = table.setdefault(key, {}).setdefault(digest, []) if digest else None
            if names is not None and spec.name not in names:
                names.append(spec.name)
        fingerprinted = any(i.get("dynamics_fingerprint") for i in attempts)
        unfingerprinted += not fingerprinted
        fit = folder.storage.read_json(folder.fit_state_key(spec)) or {}
        fitted_at, started = fit.get("started"), state.get("first_started") or state.get("started")
        before = bool(fitted_at and started and started < fitted_at)
        if before and not fingerprinted:
            timing.setdefault(spec.dynamics_key, {}).setdefault("earlier", []).append(spec.name)
            with_this_fit = [r for r in reproductions(folder, spec) if r.get("dynamics_fitted_at") == fitted_at]
            if any(r.get("identical") or r.get("same_training") for r in with_this_fit):
                verified.setdefault(spec.dynamics_key, []).append(spec.name)
            elif with_this_fit:
                differed.setdefault(spec.dynamics_key, []).append(spec.name)
            # a run trained in one go first: a resumed one need not match a reproduction bit for bit
            to_check.setdefault(spec.dynamics_key, []).append((bool(state.get("resume_step")), spec.run_id))
        elif not before:
            timing.setdefault(spec.dynamics_key, {}).setdefault("current", []).append(spec.name)
        if fitted_at:
            refits[spec.dynamics_key] = fitted_at
    if not runs:
        return []
    mixed = [(f"dataset `{key.split('/', 1)[-1]}`", copies) for key, copies in datasets.items() if len(copies) > 1]
    mixed += [(f"dynamics model `{key}`", copies) for key, copies in models.items() if len(copies) > 1]
    unknown = {key: groups for key, groups in timing.items() if len(groups) > 1}
    lines = ["## Inputs: the data and dynamics each run was trained on", ""]
    if mixed:
        lines += [
            "**Some runs were trained on another copy of the same input** (made again after the first copy was lost, "
            "e.g. on a new machine, and accepted with `--accept-new-inputs` or by a driver from before that check): "
            f"their comparisons with runs on the other copy compare the copies as well as the variants (seeds marked "
            f"{OTHER_COPY_MARK} in the paired tables).",
            "",
        ]
        for what, copies in mixed:
            described = "; ".join(f"`{digest[:12]}` ({len(names)}: {', '.join(sorted(names))})" for digest, names in
                                  copies.items())  # fmt: skip
            lines.append(f"* {what}: {len(copies)} copies: {described}")
        lines.append("")
    else:
        same_fit = ", and the runs of a seed whose fit was fingerprinted were trained on the same dynamics model"
        lines += [
            "Every finished run was trained on the same copy of its dataset"
            + (same_fit if models else "")
            + " (fingerprints in each run's `state/RUN.json`, `inputs`).",
            "",
        ]
    lines += copies_lines(folder, datasets, models)
    if unfingerprinted:
        lines += [
            f"{unfingerprinted} of {runs} runs were trained before fits were fingerprinted: their dynamics model is "
            "known by its file name only."
            + (
                " For the seeds below the fit was made again (a new machine) after some of them had started, so "
                "those runs and the later ones may have had different fits of the same seed, data and code (a fit is "
                "reproducible on one machine; whether it is on another was not recorded):"
                if unknown
                else ""
            ),
            "",
        ]
        for key, groups in unknown.items():
            when = time.strftime("%Y-%m-%d %H:%M", time.localtime(refits[key]))
            check = ""
            if key in verified:
                check += (
                    f". Checked: {', '.join(sorted(verified[key]))} trained again with the new fit "
                    "(`python -m sb3_pnf.study reproduce`) reproduced its training exactly, so the two fits are the same "
                    "model"
                )
            if key in differed:
                check += (
                    f". **Not confirmed**: {', '.join(sorted(differed[key]))} trained again with the new fit did not "
                    "reproduce its records (another fit, or another code version, CPU or a resumed run: each attempt's "
                    "`version`, `machine` and `resumed_from` are in `runs/.../reproduced.json`), so comparisons between "
                    "the runs before and after the fit may compare two fits as well as the variants"
                )
            if not check and key in to_check:
                command = f"python -m sb3_pnf.study reproduce {shlex.quote(str(directory))} {min(to_check[key])[1]}"
                check = f". Not checked yet: `{command}` trains one of the earlier runs again with the new fit and tells"
            lines.append(
                f"* `{key}`, fitted again {when}: before it {', '.join(sorted(groups['earlier']))}; after it "
                f"{', '.join(sorted(groups['current']))}{check}"
            )
        if unknown:
            lines.append("")
    return lines + dataset_cards_section(folder)


def copies_lines(
    folder: StudyFolder, datasets: dict[str, dict[str, list[str]]], models: dict[str, dict[str, list[str]]]
) -> list[str]:
    """
    Markdown: per dataset, the copy (or copies) the finished runs trained on, when and where its job first made it (a
    copy made again identical keeps the first one's time), and the copies it replaced (a dataset made again and
    accepted with ``--accept-new-inputs``: the state records them); then how many fits of the dynamics the runs
    trained with, per task. Empty without finished runs.

    :param datasets: dataset key -> fingerprint -> the finished runs trained on it (from :func:`inputs_section`)
    :param models: dynamics key -> fingerprint -> the finished runs trained with it
    """
    def made(record: dict[str, Any]) -> str:
        when = record.get("made_at")
        at = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(float(when))) if when is not None else "at an unrecorded time"
        return f"first made {at}" + (f" on {record['made_on']}" if record.get("made_on") else "")

    lines = []
    for key, copies in datasets.items():
        spec = next((s for s in folder.study.runs if folder.dataset_key(s) == key), None)
        state = (folder.storage.read_json(folder.dataset_state_key(spec)) or {}) if spec is not None else {}
        used = "; ".join(
            f"`{digest[:12]}` ({len(names)} run{'s' if len(names) > 1 else ''}"
            + (f", {made(state)}" if digest == state.get("fingerprint") else "")
            + ")"
            for digest, names in copies.items()
        )
        replaced = [r for r in state.get("replaced", []) if isinstance(r, dict) and r.get("fingerprint")]
        earlier = (
            "; it replaced " + ", ".join(f"`{str(r['fingerprint'])[:12]}` ({made(r)})" for r in replaced)
            + ", which no finished run trained on" * all(str(r["fingerprint"]) not in copies for r in replaced)
            if replaced
            else ""
        )
        lines.append(f"* `{key.split('/', 1)[-1]}`: trained on {used}{earlier}.")
    tasks: dict[str, int] = {}
    for key, fits in models.items():
        task = next((s.task for s in folder.study.runs if s.dynamics_key == key), key)
        tasks[task] = tasks.get(task, 0) + len(fits)
    if tasks:
        per = ", ".join(f"{task} {n}" for task, n in tasks.items())
        one = ", one per task and seed" if all(len(fits) == 1 for fits in models.values()) else ""
        lines.append(f"* dynamics: {sum(tasks.values())} fingerprinted fits{one} ({per}; `dynamics` in `RESULTS.csv` "
                     "gives each run's).")  # fmt: skip
    return [*lines, ""] if lines else []


def dataset_cards_section(folder: StudyFolder) -> list[str]:
    """
    Markdown: the card of each dataset the study's runs used (``datasets/NAME-HASH/card.json``, stored by its dataset
    job from the card written beside the generated data), or that a dataset has none (made before cards existed, or
    not generated by sb3_pnf).
    """
    keys = list(dict.fromkeys(folder.dataset_key(spec) for spec in folder.study.runs))
    if not keys:
        return []
    lines = ["### The datasets' cards", ""]
    for key in keys:
        stored = folder.storage.read_json(f"{key}/card.json")
        if isinstance(stored, dict):
            # one level below the section's heading ("### The datasets' cards")
            lines += [re.sub(r"^### ", "#### ", DatasetCard(**stored).render(), flags=re.MULTILINE), ""]
            lines += _later_making_lines(folder, key, stored)
        else:
            lines += [f"* `{key.split('/', 1)[-1]}`: no dataset card (made before cards, or not generated by sb3_pnf).", ""]
    return lines


def _later_making_lines(folder: StudyFolder, key: str, card: dict[str, Any]) -> list[str]:
    """
    A note under a card written by a later making of the same bytes than the copy's first (a dataset made again
    identical, by a version that rewrote its card): the card's date and machine are that making's, the copy's first
    making is its job's state's.
    """
    spec = next((s for s in folder.study.runs if folder.dataset_key(s) == key), None)
    state = (folder.storage.read_json(folder.dataset_state_key(spec)) or {}) if spec is not None else {}
    first, created = state.get("made_at"), card.get("created")
    if first is None or not created:
        return []
    try:
        written = datetime.datetime.fromisoformat(str(created)).timestamp()
    except ValueError:
        return []
    if written <= float(first) + CARD_SLACK_S:  # the first making writes its card before its job records the copy
        return []
    at = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(float(first)))
    return [
        f"This card was written by a later making of the same data ({created}): the copy the runs trained on was first "
        f"made {at} (`state/{Path(folder.dataset_state_key(spec)).name}`), with the same fingerprint; its generation "
        "time and machine are that later making's.",
        "",
    ]


#: A card is the first making's unless written more than this many seconds after its job recorded the copy (the job
#: records it once the data and its card are stored; the card's time has whole seconds).
CARD_SLACK_S = 60.0


def behaviour_scores(folder: StudyFolder) -> dict[str, tuple[float, float]]:
    """
    Per task, the normalised return of the data's own behaviour (mean, s.e. over its episodes) as its dataset card
    gives it on this project's references (the ones Table 1 uses); a task whose card is missing, scored on other
    references, or scored over something else than episodes (a maze's stream, cut into windows whose goals are not
    the evaluation's) has none.
    """
    found: dict[str, tuple[float, float]] = {}
    for key in dict.fromkeys(folder.dataset_key(spec) for spec in folder.study.runs):
        stored = folder.storage.read_json(f"{key}/card.json")
        score = stored.get("score") if isinstance(stored, dict) else None
        episodes = isinstance(stored, dict) and stored.get("scored_over", "episodes") == "episodes"
        if isinstance(score, dict) and score.get("references") == "measured" and stored.get("task") and episodes:
            found[str(stored["task"])] = (float(score["mean"]), float(score.get("se", math.nan)))
    return found


#: The label of an attempt (of a resumed run) trained before runs recorded their code.
NOT_RECORDED = "not recorded"


def code_label(code: dict[str, Any]) -> str:
    """``sb3_pnf 0.1.0 at commit 3c3dc3c`` (with uncommitted edits / outside a git checkout) for a recorded ``code``."""
    if code.get("recorded") is False:
        return NOT_RECORDED
    label = f"sb3_pnf {code.get('version')}"
    if not code.get("commit"):
        return f"{label} (no commit: not run from a git checkout, or git did not answer)"
    return f"{label} at commit `{str(code['commit'])[:7]}`" + (" with uncommitted edits" if code.get("dirty") else "")


def code_section(folder: StudyFolder) -> list[str]:
    """
    Markdown of the code that trained the finished runs (the ``code`` each run's job recorded: version, commit and
    uncommitted edits), grouped by version; a run resumed under other code counts under each. Runs trained before
    runs recorded it are counted as not recorded.
    """
    by_code: dict[str, list[str]] = {}
    unrecorded: list[str] = []
    mixed: list[str] = []
    seen: set[str] = set()
    for spec in folder.study.runs:
        if spec.storage_id in seen or not folder.is_done(spec):
            continue
        seen.add(spec.storage_id)
        state = folder.read_state(spec)
        codes = [c for c in [*state.get("code_history", []), state.get("code")] if isinstance(c, dict)]
        if not codes:
            unrecorded.append(spec.name)
            continue
        labels = list(dict.fromkeys(code_label(c) for c in codes))
        for label in labels:
            if label == NOT_RECORDED:
                unrecorded.append(spec.name)
            else:
                by_code.setdefault(label, []).append(spec.name)
        if len(labels) > 1:
            mixed.append(spec.name)
    if not seen:
        return []
    lines = ["## Code: what trained each run", ""]
    why = (
        "trained, or begun, before runs recorded their code: the commit is the one their driver ran from, if its "
        "worktree was kept at one commit"
    )
    if not by_code:
        lines.append(f"Not recorded for any of the {len(unrecorded)} finished runs ({why}).")
    elif len(by_code) == 1 and not unrecorded:
        lines.append(f"Every finished run was trained by {next(iter(by_code))}.")
    else:
        lines.append("The finished runs were trained by:")
        lines.append("")
        for label, names in by_code.items():
            lines.append(f"* {label}: {len(names)} runs" + (f" ({', '.join(names)})" if len(names) <= 6 else ""))
        if unrecorded:
            lines.append(f"* not recorded: {len(unrecorded)} runs ({why})")
    if mixed:
        lines += ["", f"Resumed under other code than they started with: {', '.join(mixed)}."]
    if any(" with uncommitted edits" in label for label in by_code):
        lines += ["", "Uncommitted edits: the commit alone does not say what trained those runs."]
    lines += ["", f"This report was written by {code_label(code_version())} (its analysis code may be later than the "
                  "runs')."]  # fmt: skip
    return [*lines, ""]
