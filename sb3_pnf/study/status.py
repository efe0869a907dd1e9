"""
What ``python -m sb3_pnf.study status DIR`` prints, read from the study's storage alone (any machine that reaches it):

* the runs per status, and the driver holding the folder (running, or none: the command that continues it);
* the input jobs: datasets and dynamics fits made, in progress (with their heartbeat), lost or failed;
* each tuning group: its tuning runs done per tuned variant, the recorded choice or how many evaluation runs wait;
* the pace: the wall time of the finished runs, and the run-hours and fit-hours left, priced like the finished ones;
* every run that is running, lost, failed or skipped, and with ``done=True`` every finished one with its final
  normalised score and average dataset Q-value.
"""

from __future__ import annotations

import socket
import statistics
import time
from typing import TYPE_CHECKING, Any

from sb3_pnf.common.io import process_alive
from sb3_pnf.study.folder import heartbeat_stopped
from sb3_pnf.study.lock import HOLDER_KEY, STALE_AFTER_S

if TYPE_CHECKING:
    from sb3_pnf.study.expand import RunSpec
    from sb3_pnf.study.folder import StudyFolder

INPUT_STATUSES = ("done", "running", "lost", "failed", "pending")


def status_lines(folder: StudyFolder, done: bool = False) -> list[str]:
    """
    The status of a study folder, one line per fact.

    :param folder: the study folder (with its tuning choices loaded, as :func:`~sb3_pnf.study.folder.open_folder` does)
    :param done: also list every finished run with its final values
    """
    counts = folder.counts()
    driver = running_driver(folder)
    lines = [", ".join(f"{n} {status}" for status, n in counts.items())]
    lines += driver_lines(folder, driver)
    lines += input_lines(folder, driver)
    lines += tuning_lines(folder)
    lines += pace_lines(folder, counts.get("waiting for tuning", 0), (driver or {}).get("slots"))
    lines += run_lines(folder, done, driver)
    return lines


def running_driver(folder: StudyFolder) -> dict[str, Any] | None:
    """
    The driver that holds the folder now (its ``driver.json``: host, pid, started), None where none does: no record
    (the last one ended cleanly), or one left by a driver that is gone (its process is not alive on this host, or,
    from another host, it has not renewed its record for :data:`~sb3_pnf.study.lock.STALE_AFTER_S`).
    """
    holder = folder.storage.read_json(HOLDER_KEY)
    if not isinstance(holder, dict):
        return None
    pid = holder.get("pid")
    if holder.get("host") == socket.gethostname() and isinstance(pid, int):
        return holder if process_alive(pid) else None
    updated = holder.get("updated", holder.get("started"))
    return holder if isinstance(updated, (int, float)) and time.time() - updated <= STALE_AFTER_S else None


def driver_lines(folder: StudyFolder, driver: dict[str, Any] | None) -> list[str]:
    """Whether a driver is running the study now, and where."""
    if driver is None:
        return ["driver: none running; `python -m sb3_pnf.study run STUDY.yml --out DIR` continues the study"]
    started = driver.get("started")
    since = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(started)) if isinstance(started, (int, float)) else "?"
    return [f"driver: running on {driver.get('host', '?')} (pid {driver.get('pid', '?')}) since {since}"]


def again_text(driver: dict[str, Any] | None, age: float | None, runs: list[RunSpec], otherwise: str) -> str:
    """
    What happens to a lost job: a driver that started after it went silent has queued it again where its scope
    (``--tasks`` / ``--variants``, in its record) takes one of the job's ``runs``; a record without a scope (a driver
    from before scopes were recorded) is said with that condition; else ``otherwise``.
    """
    started = driver.get("started") if driver is not None else None
    if not (isinstance(started, (int, float)) and age is not None and time.time() - age < started):
        return otherwise
    if "tasks" not in driver:
        return "the running driver, started after it went silent, queues it again unless its --tasks / --variants leave it out"
    from sb3_pnf.study.scheduler import RunFilter  # the driver's own filter (imported here: status needs it only now)

    wanted = RunFilter(tuple(driver.get("tasks") or ()), tuple(driver.get("variants") or ()))
    if any(wanted(run) for run in runs):
        return "the running driver has queued it again"
    return f"the running driver leaves it out (its --tasks / --variants); {otherwise}"


def input_state(folder: StudyFolder, state_key: str) -> tuple[str, dict[str, Any], float | None]:
    """``(status, state, seconds since its heartbeat)`` of a dataset or fit job; a silent running job is ``lost``."""
    state = folder.storage.read_json(state_key)
    state = state if isinstance(state, dict) else {}
    status = str(state.get("status", "pending"))
    if status != "running":
        return (status if status in INPUT_STATUSES else "pending"), state, None
    beat = folder.storage.read_json(state_key.removesuffix(".json") + ".progress.json")
    lost, age = heartbeat_stopped(state, beat if isinstance(beat, dict) else {})
    return ("lost" if lost else "running"), state, age


def input_lines(folder: StudyFolder, driver: dict[str, Any] | None = None) -> list[str]:
    """
    One line counting the datasets and one the fits per status, then a line per input job not done or pending.

    :param driver: the running driver (:func:`running_driver`): a job lost before it started is queued again by it
    """
    runs = folder.study.runs
    jobs = {
        "dataset": sorted({folder.dataset_state_key(r) for r in runs}),
        "dynamics fit": sorted({folder.fit_state_key(r) for r in runs}),
    }
    needed_by: dict[str, list[RunSpec]] = {}  # each input job's runs: a driver that takes one of them makes it
    for run in runs:
        for key in (folder.dataset_state_key(run), folder.fit_state_key(run)):
            needed_by.setdefault(key, []).append(run)
    lines, details = [], []
    for kind, keys in jobs.items():
        counts = dict.fromkeys(INPUT_STATUSES, 0)
        for key in keys:
            status, state, age = input_state(folder, key)
            counts[status] += 1
            name = key.removeprefix("state/").removesuffix(".json").split("-", 1)[1]
            where = f" on {state['host']}" if state.get("host") else ""
            if status == "running":
                since = f"for {age_text(time.time() - state['started'])}" if "started" in state else "since ?"
                details.append(f"  {kind} {name}: running {since}, last heartbeat {age_text(age)} ago{where}")
            elif status == "lost":
                again = again_text(driver, age, needed_by.get(key, []), "a re-run starts it again")
                details.append(f"  {kind} {name}: lost, no heartbeat for {age_text(age)}{where} ({again})")
            elif status == "failed":
                details.append(f"  {kind} {name}: failed: {state.get('error') or 'no cause recorded'}")
        made = f"{counts['done']} of {len(keys)} made"
        rest = ", ".join(f"{n} {status}" for status, n in counts.items() if n and status not in ("done", "pending"))
        lines.append(f"{kind}s: {made}" + (f", {rest}" if rest else ""))
    return ["inputs: " + "; ".join(lines), *details]


def tuning_lines(folder: StudyFolder) -> list[str]:
    """Per tuning group and tuned variant: tuning runs done, and the recorded choice or the evaluation runs waiting."""
    study, lines = folder.study, []
    choices = folder.selections()
    for group in study.tuning.values():
        for variant in group.variants.values():
            tuning = folder.distinct_runs([r for r in study.runs if r.stage == "tune" and r.group == group.name
                                           and r.base_variant == variant.name])  # fmt: skip
            finished = sum(folder.is_done(r) for r in tuning)
            head = f"tuning {group.name} · {variant.name}: {finished} of {len(tuning)} tuning runs done"
            record = choices.get(group.name, {}).get(variant.name)
            if record is not None:
                lines.append(f"{head}; chosen {record['chosen']} ({record['reason']}; recorded {record['made']})")
                continue
            waiting = sum(len(w.seeds) for w in study.waiting if w.group == group.name and w.tuned_variant == variant.name)
            lines.append(f"{head}; {waiting} evaluation runs wait for its choice")
    return lines


def run_minutes(state: dict[str, Any]) -> float | None:
    """A finished run's wall time in minutes, if it ran in one attempt (a resumed run's start is its last attempt's)."""
    if state.get("attempts", 1) != 1 or not isinstance(state.get("started"), (int, float)):
        return None
    if not isinstance(state.get("finished"), (int, float)):
        return None
    return (state["finished"] - state["started"]) / 60.0


def pace_lines(folder: StudyFolder, waiting: int, slots: int | None = None) -> list[str]:
    """
    The finished runs' wall time, and the hours left: each run's remaining steps priced at the median of the
    finished one-attempt runs most like it (same task and variant, else same task and base variant, else same task,
    else all: a pen-expert PnF run costs about three UMaze COMBO runs), the runs waiting for tuning at the overall
    median, and each dynamics fit not made at the median of its task's finished fits (where one has finished).

    :param slots: how many jobs the running driver runs at once (its record's ``slots``): the hours left are also said
        as wall time on them, as if every slot stayed busy
    """
    minutes, left = [], 0.0
    by_key: dict[tuple[str, ...], list[float]] = {}
    budget = folder.study.budget.n_timesteps
    todo: list[tuple[RunSpec, float]] = []
    for run in folder.distinct_runs():
        if folder.is_done(run):
            measured = run_minutes(folder.read_state(run))
            if measured is not None:
                minutes.append(measured)
                for key in price_keys(run):
                    by_key.setdefault(key, []).append(measured)
            continue
        steps = int((folder.progress(run) or {}).get("num_timesteps", 0))
        share = max(budget - steps, 0) / budget
        left += share
        todo.append((run, share))
    if not minutes:
        return ["pace: no run finished in one attempt yet"]
    median = statistics.median(minutes)
    took = (f"pace: {len(minutes)} runs finished in one attempt took {min(minutes):.1f}–{max(minutes):.1f} min (median "
            f"{median:.1f})")  # fmt: skip
    fits = fit_text(*fit_pace(folder, [run for run, _ in todo]))
    if left + waiting == 0:
        return [f"{took}; nothing is left to run{fits}"]
    priced = (share * statistics.median(next((by_key[k] for k in price_keys(run) if k in by_key), minutes))
              for run, share in todo)  # fmt: skip
    hours = (sum(priced) + waiting * median) / 60.0
    wall = ""
    if isinstance(slots, int) and slots > 0:
        fit_hours = fit_pace(folder, [run for run, _ in todo])[2]
        wall = f"; on the running driver's {slots} slot{'s' if slots > 1 else ''}, about {(hours + fit_hours) / slots:.1f} h"
    return [
        f"{took}; the {left + waiting:.1f} runs' worth of steps left"
        + (f" (with the {waiting} waiting for tuning)" if waiting else "")
        + f" are about {hours:.1f} run-hours at the median of each run's task and variant"
        f" ({(left + waiting) * median / 60.0:.1f} at the overall median){fits}{wall}"
    ]


def fit_text(left: int, priced: int, hours: float) -> str:
    """``; the 4 dynamics fits left about 1.6 h at their task's median fit`` (empty where none is left)."""
    if not left:
        return ""
    text = f"; the {left} dynamics fit{'s' if left > 1 else ''} left"
    if priced:
        text += f" about {hours:.1f} h at {'their' if priced > 1 else 'its'} task's median fit"
    if priced < left:
        text += f"{',' if priced else ':'} {left - priced} with no finished fit of its task to price it"
    return text


def price_keys(run: RunSpec) -> list[tuple[str, ...]]:
    """The groups a run's price is read from, the closest first: task and variant, task and base variant, task."""
    keys: list[tuple[str, ...]] = [(run.task, run.variant)]
    if run.base_variant and run.base_variant != run.variant:
        keys.append((run.task, "base", run.base_variant))
    keys.append((run.task,))
    return keys


def fit_pace(folder: StudyFolder, unfinished: list[RunSpec]) -> tuple[int, int, float]:
    """
    ``(fits left, fits priced, hours of the priced)``: the fits the unfinished runs still need, each priced at the
    median wall time of its task's finished fits (unpriced where none of its task has finished).
    """
    durations: dict[str, list[float]] = {}
    missing: dict[str, int] = {}
    needed = {folder.fit_state_key(r) for r in unfinished}
    for key, task in {folder.fit_state_key(r): r.task for r in folder.study.runs}.items():
        status, state, _ = input_state(folder, key)
        started, finished = state.get("started"), state.get("finished")
        if status == "done" and isinstance(started, (int, float)) and isinstance(finished, (int, float)):
            durations.setdefault(task, []).append((finished - started) / 3600.0)
        elif status != "done" and key in needed:
            missing[task] = missing.get(task, 0) + 1
    priced = {task: n for task, n in missing.items() if task in durations}
    hours = sum(n * statistics.median(durations[task]) for task, n in priced.items())
    return sum(missing.values()), sum(priced.values()), hours


def run_lines(folder: StudyFolder, done: bool, driver: dict[str, Any] | None = None) -> list[str]:
    """
    A line per run running, lost, failed or skipped (and finished, with ``done``).

    :param driver: the running driver (:func:`running_driver`): a run lost before it started is queued again by it
    """
    lines = []
    for run in folder.distinct_runs():
        state = folder.read_state(run)
        status, age = folder.liveness(run, state)
        beat = folder.progress(run) or {}
        step = f"step {beat['num_timesteps']}/{beat.get('total_timesteps', '?')}, " if "num_timesteps" in beat else ""
        where = f" on {state.get('host')}" if state.get("host") else ""
        if status == "running":
            lines.append(f"running  {run.name}: {step}last heartbeat {age_text(age)} ago{where}")
        elif status == "lost":
            since = f"no heartbeat for {age_text(age)}" if age is not None else "no heartbeat"
            again = again_text(driver, age, [run], "a re-run continues it")
            lines.append(f"lost     {run.name}: {since}{where} (its job died; {again})")
        elif status in ("failed", "skipped"):
            lines.append(f"{status:<8} {run.name}: {state.get('error') or state.get('cause') or 'no cause recorded'}")
        elif status == "done" and done:
            lines.append(f"done     {run.name}: {final_text(run, state)}")
    return lines


def final_text(run: RunSpec, state: dict[str, Any]) -> str:
    """``score 101.2, dataset Q -3.18, 58.1 min, finished 2026-12-24 03:02 UTC``."""
    final = state.get("final") or {}
    parts = [f"score {number(final.get('score'), 1)}", f"dataset Q {number(final.get('dataset_q'), 2)}"]
    minutes = run_minutes(state)
    parts.append(f"{minutes:.1f} min" if minutes is not None else f"{state.get('attempts', '?')} attempts")
    if isinstance(state.get("finished"), (int, float)):
        parts.append("finished " + time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(state["finished"])))
    return ", ".join(parts)


def number(value: Any, decimals: int) -> str:
    """A final value: ``decimals`` places below 1 000, whole numbers with separators above (pen's Q is ~15 000)."""
    if not isinstance(value, (int, float)):
        return "?"
    return f"{value:,.0f}" if abs(value) >= 1000 else f"{value:.{decimals}f}"


def age_text(seconds: float | None) -> str:
    """``45 s``, ``12 min`` or ``2 h 05 min``."""
    if seconds is None:
        return "?"
    seconds = max(int(seconds), 0)
    if seconds < 120:
        return f"{seconds} s"
    hours, rest = divmod(seconds, 3600)
    return f"{hours} h {rest // 60:02d} min" if hours else f"{rest // 60} min"
