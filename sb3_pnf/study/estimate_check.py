"""
How good the ``--dry-run`` estimate was: its prices of each run and each dynamics fit beside the wall times the study
folder's state files measured.

``python -m sb3_pnf.study run STUDY --dry-run --save-estimate FILE`` keeps the estimate (seconds per run, per fit, the
machine's load while it measured); ``python -m sb3_pnf.study check-estimate DIR FILE`` compares it with what the study
then took:

* a finished fit or run: its wall time (``finished - started`` of its state file); a fit against its price for the
  epochs it ran (the estimate prices ``dynamics_max_epochs``; early stopping may end sooner), the epochs read from its
  state (or, for folders made before the state kept them, its log's last line);
* a run still in progress: its gradient steps per second so far (its heartbeat's step counter over the time since it
  started), against the estimate's ``n_timesteps / seconds`` for it;
* a finished run's model rollouts (with PnF's augmentation): the sum of the ``rollout/time_s`` it logged at every
  rollout, read from its TensorBoard events where they are (they are not committed), beside the estimate's price of
  them (estimates saved since it was kept): the part of a run whose cost grows as training goes on.

A job that ran more than once (``attempts`` > 1) and was resumed from a checkpoint (a run's, or a fit's epoch) is
listed but left out of the error: its state's start is its last attempt's. The error is ``measured / estimated - 1``,
with its median over the compared jobs.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pnf.analysis.events import scalar_series
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.data.card import cpu_description
from sb3_pnf.study.folder import StudyFolder, open_folder


@dataclass(frozen=True)
class TimingRow:
    """One fit or run: what the estimate said and what was measured (``None`` where nothing is measured yet)."""

    kind: str  # "fit" or "run"
    key: str  # the dynamics key of a fit, the run id of a run
    status: str
    estimated_s: float | None
    measured_s: float | None = None
    estimated_rate: float | None = None  # runs: gradient steps/s the estimate implies
    measured_rate: float | None = None  # runs in progress: gradient steps/s so far
    attempts: int = 1
    epochs: str = ""  # fits: "ran / priced" epochs
    estimated_rollout_s: float | None = None  # runs: the estimate's price of the run's rollouts
    measured_rollout_s: float | None = None  # finished runs: the rollout time the run logged
    machine: str = ""  # the CPU its last attempt ran on (:func:`machine_label`), "" where the state has none

    @property
    def error(self) -> float | None:
        """``measured / estimated - 1`` (wall time of a finished job, else the step rate's), None when not comparable."""
        if self.attempts > 1:
            return None
        if self.measured_s is not None and self.estimated_s:
            return self.measured_s / self.estimated_s - 1.0
        if self.measured_rate is not None and self.estimated_rate:
            return self.estimated_rate / self.measured_rate - 1.0  # a lower rate is a longer time
        return None


def save_estimate(path: str | Path, estimate: dict[str, Any], study_name: str, n_timesteps: int) -> Path:
    """Write the parts of an :func:`~sb3_pnf.study.estimate.estimate_study` result that a later check compares."""
    path = Path(path)
    keep = ("per_run_s", "per_run_rollout_s", "fit_s", "fit_epochs", "total_run_s", "eval_s", "wall_s", "slots", "load",
            "notes")  # fmt: skip
    record = {"study": study_name, "n_timesteps": int(n_timesteps), **{k: estimate[k] for k in keep if k in estimate}}
    record["machine"] = cpu_description()  # what the prices were measured on: a job on another CPU is not comparable
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1, default=str))
    return path


def timing_rows(folder: StudyFolder, estimate: dict[str, Any]) -> list[TimingRow]:
    """The estimate's fits and runs beside the folder's measured times (see the module's docstring)."""
    rows: list[TimingRow] = []
    seen_fits: set[str] = set()
    n_timesteps = int(estimate.get("n_timesteps") or folder.study.budget.n_timesteps)
    for run in {r.storage_id: r for r in folder.study.runs}.values():  # a run shared by both stages ran once
        if run.dynamics_key not in seen_fits:
            seen_fits.add(run.dynamics_key)
            rows.append(_fit_row(folder, run, estimate))
        state = folder.read_state(run)
        estimated = estimate.get("per_run_s", {}).get(run.run_id)
        row = _row("run", run.run_id, state, estimated)
        progress = folder.progress(run) or {}
        if row.measured_s is None and state.get("started") is not None and progress.get("num_timesteps"):
            elapsed = float(progress.get("time", 0.0)) - float(state["started"])
            if elapsed > 0:
                row = replace(row, measured_rate=int(progress["num_timesteps"]) / elapsed)
        if estimated:
            row = replace(row, estimated_rate=n_timesteps / float(estimated))
        rollouts = estimate.get("per_run_rollout_s", {}).get(run.run_id)
        row = replace(row, estimated_rollout_s=rollouts, measured_rollout_s=_rollout_seconds(folder, run, row))
        rows.append(row)
    return rows


def _rollout_seconds(folder: StudyFolder, run: Any, row: TimingRow) -> float | None:
    """A finished run's logged rollout time, from its TensorBoard events (None: not finished in one attempt, no events)."""
    if row.measured_s is None or row.attempts > 1 or not folder.storage.is_local:
        return None
    times = scalar_series(folder.log_folder(run), [ROLLOUT_TIME_TAG])[ROLLOUT_TIME_TAG]
    return float(sum(times)) if times else None


#: what COMBO logs at every rollout: its seconds, PnF's augmentation included (sb3_pnf.combo.combo)
ROLLOUT_TIME_TAG = "rollout/time_s"

#: the fit worker's last line (sb3_pnf.study.worker.fit_dynamics)
_FIT_LOG_LINE = re.compile(r"Dynamics for .* seed \d+: (\d+) epochs in")


def _fit_row(folder: StudyFolder, run: Any, estimate: dict[str, Any]) -> TimingRow:
    """A fit's row: its price scaled to the epochs it ran, where both the epochs and the priced cap are known."""
    key = run.dynamics_key
    state = folder.storage.read_json(folder.fit_state_key(run)) or {}
    row = _row("fit", key, state, estimate.get("fit_s", {}).get(key))
    if not state.get("resumed_from_epoch"):  # a fit started again from its first epoch ran whole in its last attempt
        row = replace(row, attempts=1)
    epochs = state.get("epochs")
    if epochs is None and row.measured_s is not None:
        found = _FIT_LOG_LINE.findall(folder.storage.read_text(f"logs/fit-{key}.log") or "")
        epochs = int(found[-1]) if found else None
    cap = estimate.get("fit_epochs", {}).get(key)
    if epochs is None or not cap or row.estimated_s is None:
        return row
    return replace(row, estimated_s=row.estimated_s * int(epochs) / int(cap), epochs=f"{epochs} / {cap}")


def _row(kind: str, key: str, state: dict[str, Any], estimated: float | None) -> TimingRow:
    measured = None
    if state.get("status") == "done" and state.get("started") is not None and state.get("finished") is not None:
        measured = float(state["finished"]) - float(state["started"])
    return TimingRow(
        kind, key, str(state.get("status", "pending")), estimated, measured, attempts=int(state.get("attempts", 1) or 1),
        machine=machine_label(state.get("machine")),
    )  # fmt: skip


def machine_label(machine: dict[str, Any] | None) -> str:
    """A recorded CPU in a few words (``AMD EPYC, 2 cores, native bf16``); "" where none was recorded."""
    if not isinstance(machine, dict) or not machine.get("cpu"):
        return ""
    bf16 = "native bf16" if machine.get("native_bf16") else ("AVX2, no native bf16" if machine.get("avx2") else "no AVX2")
    return f"{machine['cpu']}, {machine.get('cores')} cores, {bf16}"


def check_table(rows: list[TimingRow], estimate: dict[str, Any]) -> str:
    """The comparison in Markdown, with the median error over the compared jobs of each kind."""

    def minutes(seconds: float | None) -> str:
        return "" if seconds is None else f"{seconds / 60:.1f}"

    def rate(value: float | None) -> str:
        return "" if value is None else f"{value:.1f}"

    def rollouts(row: TimingRow) -> str:
        if row.estimated_rollout_s is None and row.measured_rollout_s is None:
            return ""
        return f"{minutes(row.estimated_rollout_s) or '—'} / {minutes(row.measured_rollout_s) or '—'}"

    with_machine = any(row.machine for row in rows)  # states from before jobs recorded their CPU have none
    lines = [
        "| kind | job | status | epochs (ran / priced) | estimated (min) | measured (min) | estimated steps/s | "
        "measured steps/s | of which rollouts, estimated / measured (min) | error |" + (" machine |" if with_machine else ""),
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if with_machine else ""),
    ]
    for row in rows:
        error = "" if row.error is None else f"{row.error:+.0%}"
        if row.attempts > 1:
            error = f"not compared ({row.attempts} attempts)"
        lines.append(
            f"| {row.kind} | `{row.key}` | {row.status} | {row.epochs} | {minutes(row.estimated_s)} | "
            f"{minutes(row.measured_s)} | "
            f"{rate(row.estimated_rate)} | {rate(row.measured_rate)} | {rollouts(row)} | {error} |"
            + (f" {row.machine or '—'} |" if with_machine else "")
        )
    lines.append("")
    for kind in ("fit", "run"):
        errors = [row.error for row in rows if row.kind == kind and row.error is not None]
        if errors:
            lines.append(
                f"* {kind}s: median error {np.median(errors):+.0%} over {len(errors)} compared "
                f"(range {min(errors):+.0%} to {max(errors):+.0%}); positive: took longer than estimated."
            )
        else:
            lines.append(f"* {kind}s: none measured yet.")
    lines += _total_lines(rows)
    lines += _machine_lines(rows, estimate)
    lines += _rollout_lines(rows)
    lines.append(
        "* A fit is priced at its `dynamics_max_epochs` cap; where the epochs it ran are known, it is compared with the "
        "price of those epochs."
    )
    load = estimate.get("load") or {}
    if load:
        busy = "busy" if load.get("busy") else "quiet"
        lines.append(f"* The estimate was measured on a {busy} machine (load average {load.get('load1', float('nan')):.1f}).")
    return "\n".join(lines) + "\n"


def _total_lines(rows: list[TimingRow]) -> list[str]:
    """
    The compared finished jobs' summed wall time against their summed price: what a study's total takes, where the
    median weighs a short job as much as a long one.
    """
    finished = [row for row in rows if row.error is not None and row.measured_s is not None and row.estimated_s]
    if not finished:
        return []
    parts = []
    for kind in ("fit", "run", None):
        jobs = [row for row in finished if kind is None or row.kind == kind]
        if not jobs:
            continue
        measured = sum(float(row.measured_s or 0.0) for row in jobs) / 3600
        priced = sum(float(row.estimated_s or 0.0) for row in jobs) / 3600
        what = f"{kind}s" if kind else "together"
        parts.append(f"{what} {measured:.1f} h against {priced:.1f} h priced ({measured / priced - 1:+.0%}, {len(jobs)})")
    return [f"* in total, the compared finished jobs' wall times summed against their prices summed: {'; '.join(parts)}."]


def _machine_lines(rows: list[TimingRow], estimate: dict[str, Any]) -> list[str]:
    """
    Where the compared jobs ran on more than one CPU, or on another than the estimate's: the median error per CPU, so
    that a machine's speed is not read as the estimate's error.
    """
    priced_on = machine_label(estimate.get("machine"))
    machines = {row.machine for row in rows if row.error is not None}
    if not any(machines) or (machines == {priced_on} and priced_on):
        return []
    lines = [f"* The estimate was measured on {priced_on or 'a CPU it did not record'}; the compared jobs ran on "
             f"{len(machines)} CPU{'s' if len(machines) > 1 else ''} (per CPU, the median error):"]  # fmt: skip
    for machine in sorted(machines, key=lambda m: (m == "", m)):
        for kind in ("fit", "run"):
            errors = [row.error for row in rows if row.kind == kind and row.machine == machine and row.error is not None]
            if errors:
                where = machine or "not recorded (jobs from before states kept their CPU)"
                lines.append(f"  * {where}: {kind}s {np.median(errors):+.0%} over {len(errors)}")
    return lines


def _rollout_lines(rows: list[TimingRow]) -> list[str]:
    """The finished runs' rollouts against their price, and the run whose rollouts took the largest share."""
    measured = [row for row in rows if row.kind == "run" and row.measured_rollout_s is not None and row.measured_s]
    if not measured:
        return []
    total = sum(row.measured_rollout_s or 0.0 for row in measured)
    runs = f"{len(measured)} finished run" + ("s" if len(measured) > 1 else "")
    line = f"* rollouts: {total / 60:.1f} min measured over {runs}"
    priced = [row for row in measured if row.estimated_rollout_s is not None]
    if priced:
        price = sum(row.estimated_rollout_s or 0.0 for row in priced) / 60
        took = sum(row.measured_rollout_s or 0.0 for row in priced) / 60
        line += f"; the estimate priced those of {len(priced)} of them at {price:.1f} min, against {took:.1f} measured"
    else:
        line += " (the saved estimate has no price of the rollouts: it was saved before that was kept)"
    top = max(measured, key=lambda row: (row.measured_rollout_s or 0.0) / float(row.measured_s or 1.0))
    share = (top.measured_rollout_s or 0.0) / float(top.measured_s or 1.0)
    return [
        f"{line}; the largest share of a run's wall time: {share:.0%} ({(top.measured_rollout_s or 0.0) / 60:.1f} of "
        f"{float(top.measured_s or 0.0) / 60:.1f} min, `{top.key}`). From each run's `rollout/time_s` in its "
        "TensorBoard events."
    ]


def check_estimate(directory: str | Path, estimate_path: str | Path) -> str:
    """Read the folder and the saved estimate; the comparison in Markdown (see :func:`check_table`)."""
    estimate_path = Path(estimate_path)
    if not estimate_path.is_file():
        raise FileNotFoundError(
            f"{estimate_path}: no saved estimate. Make one with `python -m sb3_pnf.study run STUDY --dry-run "
            f"--save-estimate {estimate_path}`."
        )
    estimate = json.loads(estimate_path.read_text())
    if not isinstance(estimate, dict) or "per_run_s" not in estimate:
        raise ConfigurationError(f"{estimate_path}: not an estimate saved by `--dry-run --save-estimate` (no per_run_s).")
    folder = open_folder(directory)
    if estimate.get("study") not in (None, folder.study.name):
        raise ConfigurationError(
            f"{estimate_path} is an estimate of the study {estimate['study']!r}, and {directory} holds "
            f"{folder.study.name!r}: save the estimate of this folder's study file with `--dry-run --save-estimate`."
        )
    return check_table(timing_rows(folder, estimate), estimate)
