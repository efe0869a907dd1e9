"""
A study folder: the study file it was made from, the shared dynamics ensembles, one zoo run folder per run and each
run's recorded state. Everything a re-run needs to skip finished runs and continue interrupted ones is on disk::

    DIR/study.yml                       the study file as given (DIR/study.json: its name and fingerprint)
    DIR/dynamics/TASK-seedS-HASH.pt     one fitted ensemble per (dataset, dynamics settings, seed)
    DIR/runs/TASK/VARIANT/seedS/ALGO/TASK_1/   the zoo's run folder (train.py's layout)
    DIR/state/TASK__VARIANT__seedS.json status (pending / running / done / failed), attempts, log, progress
    DIR/logs/TASK__VARIANT__seedS.log   the run's console output
    DIR/selection.json                  each tuning group's choice, with the table it was made from

Tuning runs live under ``runs/TASK/tune-CONFIGURATION/``; an evaluation run defined exactly like a tuning run shares
its folder and state (``RunSpec.same_as``).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path
from typing import Any

from sb3_pnf.common.io import process_alive, write_text_atomic
from sb3_pnf.study.selection import chosen_labels, read_selections
from sb3_pnf.study.spec import RunSpec, Study, StudyError, load_study

STATUSES = ("pending", "running", "done", "failed")
CHECKPOINT_PREFIX = "rl_model"


class StudyFolder:
    """
    The on-disk state of one study.

    :param root: the folder
    :param study: the study it holds (checked against the folder's record by :meth:`prepare`)
    """

    def __init__(self, root: str | os.PathLike, study: Study) -> None:
        self.root = Path(root)
        self.study = study

    # ------------------------------------------------------------------ layout
    @property
    def record_path(self) -> Path:
        return self.root / "study.json"

    def dynamics_path(self, run: RunSpec) -> Path:
        return self.root / "dynamics" / f"{run.dynamics_key}.pt"

    @property
    def selection_path(self) -> Path:
        return self.root / "selection.json"

    def log_folder(self, run: RunSpec) -> Path:
        """The zoo's ``--log-folder`` of a run (one per run, so the zoo's run folder is always ``TASK_1``)."""
        return self.root / "runs" / run.storage_id

    def run_folder(self, run: RunSpec) -> Path:
        """The zoo's run folder (``ALGO/TASK_1``), what ``python -m sb3_pnf.analysis`` reads."""
        return self.log_folder(run) / run.algo / f"{run.task}_1"

    def _key(self, run: RunSpec) -> str:
        return run.storage_id.replace("/", "__")

    def state_path(self, run: RunSpec) -> Path:
        return self.root / "state" / f"{self._key(run)}.json"

    def log_path(self, run: RunSpec) -> Path:
        return self.root / "logs" / f"{self._key(run)}.log"

    def progress_path(self, run: RunSpec) -> Path:
        return self.root / "state" / f"{self._key(run)}.progress.json"

    # ------------------------------------------------------------------ study record
    def prepare(self, force: bool = False) -> None:
        """
        Create the folder, or check that it belongs to this study file.

        :param force: take over a folder made by a different study file (its finished runs are kept only where
            the new file defines the same runs)
        :raises StudyError: the folder was made by another study file and ``force`` is False
        """
        if self.record_path.is_file():
            record = json.loads(self.record_path.read_text())
            if record.get("fingerprint") != self.study.fingerprint and not force:
                raise StudyError(
                    f"{self.root} holds the study {record.get('name')!r} made from {record.get('source')}, which defines "
                    f"other runs than {self.study.path}. Use another --out folder, or pass --force to reuse this one "
                    "(runs that the new file defines identically are kept)."
                )
        for sub in ("dynamics", "runs", "state", "logs"):
            (self.root / sub).mkdir(parents=True, exist_ok=True)
        write_text_atomic(self.root / "study.yml", self.study.text)
        record = {
            "name": self.study.name,
            "source": str(self.study.path),
            "fingerprint": self.study.fingerprint,
            "runs": len(self.study.runs),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        write_text_atomic(self.record_path, json.dumps(record, indent=1))

    def reload(self) -> Study:
        """The study again, with the tuning choices recorded in ``selection.json`` (their evaluation runs expanded)."""
        self.study = load_study(self.study.path, chosen_labels(read_selections(self.selection_path)))
        return self.study

    # ------------------------------------------------------------------ run state
    def read_state(self, run: RunSpec) -> dict[str, Any]:
        path = self.state_path(run)
        if not path.is_file():
            return {"status": "pending", "attempts": 0}
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return {"status": "pending", "attempts": 0}

    def write_state(self, run: RunSpec, **changes: Any) -> dict[str, Any]:
        state = {**self.read_state(run), **changes, "run": run.storage_id, "updated": time.time()}
        write_text_atomic(self.state_path(run), json.dumps(state, indent=1, default=str))
        return state

    def is_done(self, run: RunSpec) -> bool:
        """Finished: recorded as done and its final evaluation is on disk."""
        return self.read_state(run).get("status") == "done" and (self.run_folder(run) / "final_evaluation.json").is_file()

    def is_running_elsewhere(self, run: RunSpec) -> bool:
        """Recorded as running by a process that is still alive on this host (another driver owns it)."""
        state = self.read_state(run)
        if state.get("status") != "running" or state.get("host") != socket.gethostname():
            return False
        pid = state.get("pid")
        return isinstance(pid, int) and pid != os.getpid() and process_alive(pid)

    def progress(self, run: RunSpec) -> dict[str, Any] | None:
        path = self.progress_path(run)
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None

    def counts(self, runs: list[RunSpec] | None = None) -> dict[str, int]:
        """Runs per status (of ``runs``, default all of the study's)."""
        counts = dict.fromkeys(STATUSES, 0)
        seen = set()
        for run in self.study.runs if runs is None else runs:
            if run.storage_id in seen:  # an evaluation run that is a tuning run counts once
                continue
            seen.add(run.storage_id)
            status = "done" if self.is_done(run) else self.read_state(run).get("status", "pending")
            counts[status if status in counts else "pending"] += 1
        if runs is None:
            counts["waiting for tuning"] = sum(len(w.seeds) for w in self.study.waiting)
        return counts
