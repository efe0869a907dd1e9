"""
A study folder: the study file it was made from, the shared datasets and dynamics ensembles, one zoo run folder per
run and each run's recorded state, all in one storage (:mod:`sb3_pnf.study.storage`: a folder or an object-store
URI every node reaches). Everything a re-run needs to skip finished runs and continue interrupted ones is there::

    DIR/study.yml                       the study file as given (DIR/study.json: its name and fingerprint)
    DIR/driver.json                     the driver that holds the folder (sb3_pnf.study.lock)
    DIR/datasets/NAME-HASH/             one dataset per recipe: record.json (its fingerprint) and data/
    DIR/dynamics/TASK-seedS-HASH.pt     one fitted ensemble per (dataset, dynamics settings, seed)
    DIR/runs/TASK/VARIANT/seedS/ALGO/TASK_1/   the zoo's run folder (train.py's layout, checkpoints, tb/ events)
    DIR/state/TASK__VARIANT__seedS.json status, attempts, definition, final values or cause of failure
    DIR/state/TASK__VARIANT__seedS.progress.json   the heartbeat: step counter and time, renewed by the job
    DIR/logs/TASK__VARIANT__seedS.log   the run's console output, every attempt
    DIR/selection.json                  each tuning group's choice, with the table it was made from

Tuning runs live under ``runs/TASK/tune-CONFIGURATION/``; an evaluation run defined exactly like a tuning run shares
its folder and state (``RunSpec.same_as``).

Who writes what: the driver records a run as pending (with its definition) when it submits it, and as skipped when a
dataset or fit job it needs failed; the job itself records running, its heartbeat, and done (with its final values)
or failed (with the root cause and the tail of its log).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from sb3_pnf.common.checkpoint import checkpoint_step
from sb3_pnf.study.selection import chosen_labels, merge_selection, parse_selections
from sb3_pnf.study.spec import DATASET_KEYS_FOR_GENERATION, RunSpec, Study, StudyError, load_study, slug
from sb3_pnf.study.storage import Storage

STATUSES = ("pending", "running", "lost", "done", "failed", "skipped")
CHECKPOINT_PREFIX = "rl_model"
#: A running job renews its heartbeat every ``beat_every`` seconds; one silent for this many beats (and at least
#: :data:`LOST_AFTER_S`) is lost: its node or process died without a word.
LOST_AFTER_BEATS = 6
LOST_AFTER_S = 60.0


def heartbeat_stopped(state: dict[str, Any], beat: dict[str, Any]) -> tuple[bool, float | None]:
    """
    Whether a job recorded as running has gone silent, and the seconds since its last heartbeat.

    :param state: the job's state record (its ``started`` / ``updated`` time when no heartbeat came yet)
    :param beat: its heartbeat record (``beat`` and ``beat_every``; a run's also has ``time``), empty if none
    :return: ``(stopped, age)``: silent for :data:`LOST_AFTER_BEATS` beats (and at least :data:`LOST_AFTER_S`), or
        never beating at all
    """
    last = beat.get("beat", beat.get("time", state.get("started", state.get("updated"))))
    age = time.time() - last if isinstance(last, (int, float)) else None
    every = float(beat.get("beat_every", 10.0))
    return age is None or age > max(LOST_AFTER_BEATS * every, LOST_AFTER_S) or "beat" not in beat, age


#: The keys that name a dataset recipe before the expert recipes existed, and the keys those brought.
EXPERT_KEYS = ("dataset_expert", "dataset_expert_sha256")
DATASET_KEYS_BEFORE_EXPERTS = tuple(k for k in DATASET_KEYS_FOR_GENERATION if k not in EXPERT_KEYS)


def recipe_dataset_key(run: RunSpec, keys: tuple[str, ...]) -> str:
    """``datasets/NAME-DIGEST``: the dataset's name and a digest of the run's values of ``keys``."""
    relevant = {k: run.hyperparams.get(k) for k in keys}
    digest = hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()[:10]
    name = slug(Path(str(relevant.get("dataset") or run.task)).stem)
    return f"datasets/{name}-{digest}"


def storage_key(run: RunSpec) -> str:
    """The file name stem of a run's state and log: its storage id with ``/`` as ``__``."""
    return run.storage_id.replace("/", "__")


class StudyFolder:
    """
    The stored state of one study.

    :param root: the folder or storage URI
    :param study: the study it holds (checked against the folder's record by :meth:`prepare`)
    :param storage: the opened storage (default: opened from ``root``)
    """

    def __init__(self, root: str | os.PathLike, study: Study, storage: Storage | None = None) -> None:
        self.storage = storage or Storage(root)
        # Local paths of the keys: what the report, the analysis and the tests read (local storage only).
        self.root = Path(self.storage.base)
        self.study = study
        self._dataset_keys: dict[str, str] = {}  # present dataset key -> the one the folder uses (an older name)

    # ------------------------------------------------------------------ layout: keys in the storage
    def log_folder_key(self, run: RunSpec) -> str:
        """The zoo's ``--log-folder`` of a run (one per run, so the zoo's run folder is always ``TASK_1``)."""
        return f"runs/{run.storage_id}"

    def run_folder_key(self, run: RunSpec) -> str:
        return f"{self.log_folder_key(run)}/{run.algo}/{run.task}_1"

    def state_key(self, run: RunSpec) -> str:
        return f"state/{storage_key(run)}.json"

    def progress_key(self, run: RunSpec) -> str:
        return f"state/{storage_key(run)}.progress.json"

    def log_key(self, run: RunSpec) -> str:
        return f"logs/{storage_key(run)}.log"

    def dynamics_file_key(self, run: RunSpec) -> str:
        return f"dynamics/{run.dynamics_key}.pt"

    def fit_state_key(self, run: RunSpec) -> str:
        """The state of the fit job of the run's dynamics model."""
        return f"state/fit-{run.dynamics_key}.json"

    def dataset_state_key(self, run: RunSpec) -> str:
        """The state of the job that makes (or copies in) the run's dataset."""
        return f"state/dataset-{self.dataset_key(run).split('/', 1)[1]}.json"

    def inputs_running(self, runs: list[RunSpec] | None = None) -> dict[str, int]:
        """
        How many dataset and fit jobs of ``runs`` (default: the study's) are running now: recorded as running in their
        state files with a live heartbeat. A state left ``running`` by a driver or machine that died is not counted.
        """
        runs = self.study.runs if runs is None else runs
        keys = {"dataset": {self.dataset_state_key(r) for r in runs}, "fit": {self.fit_state_key(r) for r in runs}}
        return {kind: sum(1 for key in kind_keys if self._input_alive(key)) for kind, kind_keys in keys.items()}

    def _input_alive(self, state_key: str) -> bool:
        state = self.storage.read_json(state_key) or {}
        if state.get("status") != "running":
            return False
        beat = self.storage.read_json(state_key.removesuffix(".json") + ".progress.json")
        return not heartbeat_stopped(state, beat if isinstance(beat, dict) else {})[0]

    def reproduction_key(self, run: RunSpec) -> str:
        """The last ``python -m sb3_pnf.study reproduce`` of a finished run: beside its files, so it moves with them."""
        return f"{self.log_folder_key(run)}/reproduced.json"

    def dataset_key(self, run: RunSpec) -> str:
        """
        The folder of a run's dataset: one per distinct recipe (the hyperparameters that name the dataset).

        Folders made before the expert keys existed (study v2) named a recipe without them: a run that sets neither
        finds its dataset under that older name when the folder holds it there and not under the present one.
        """
        key = recipe_dataset_key(run, DATASET_KEYS_FOR_GENERATION)
        if key not in self._dataset_keys:
            older = recipe_dataset_key(run, DATASET_KEYS_BEFORE_EXPERTS)
            unset = all(run.hyperparams.get(k) is None for k in EXPERT_KEYS)
            self._dataset_keys[key] = older if unset and self._holds(older) and not self._holds(key) else key
        return self._dataset_keys[key]

    def _holds(self, dataset_key: str) -> bool:
        """Whether the storage has a dataset, or a dataset job's state, under ``dataset_key``."""
        state = f"state/dataset-{dataset_key.split('/', 1)[1]}.json"
        return self.storage.is_file(f"{dataset_key}/record.json") or self.storage.is_file(state)

    # local paths of the same keys (local storage)
    @property
    def record_path(self) -> Path:
        return self.root / "study.json"

    def dynamics_path(self, run: RunSpec) -> Path:
        return self.root / self.dynamics_file_key(run)

    @property
    def selection_path(self) -> Path:
        return self.root / "selection.json"

    def log_folder(self, run: RunSpec) -> Path:
        return self.root / self.log_folder_key(run)

    def run_folder(self, run: RunSpec) -> Path:
        """The zoo's run folder (``ALGO/TASK_1``), what ``python -m sb3_pnf.analysis`` reads."""
        return self.root / self.run_folder_key(run)

    def state_path(self, run: RunSpec) -> Path:
        return self.root / self.state_key(run)

    def log_path(self, run: RunSpec) -> Path:
        return self.root / self.log_key(run)

    def progress_path(self, run: RunSpec) -> Path:
        return self.root / self.progress_key(run)

    # ------------------------------------------------------------------ study record
    def check_record(self, force: bool = False) -> None:
        """
        Check that the folder belongs to this study file (nothing is written).

        :raises StudyError: the folder was made by another study file and ``force`` is False
        """
        record = self.storage.read_json("study.json")
        if isinstance(record, dict) and record.get("fingerprint") != self.study.fingerprint and not force:
            raise StudyError(
                f"{self.storage.location} holds the study {record.get('name')!r} made from {record.get('source')}, which "
                f"defines other runs than {self.study.path}. Use another --out folder, or pass --force to reuse this one "
                "(runs that the new file defines identically are kept, the others run again)."
            )

    def prepare(self, force: bool = False) -> None:
        """
        Create the folder, or check that it belongs to this study file, and record the study.

        :param force: take over a folder made by a different study file (its finished runs are kept only where
            the new file defines the same runs)
        :raises StudyError: the folder was made by another study file and ``force`` is False
        """
        self.check_record(force)
        self.storage.write_text("study.yml", self.study.text)
        record = {
            "name": self.study.name,
            "source": str(self.study.path),
            "fingerprint": self.study.fingerprint,
            "runs": len(self.study.runs),
            "updated": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }
        self.storage.write_json("study.json", record)

    def selections(self) -> dict[str, dict[str, dict[str, Any]]]:
        """``selection.json``: group -> variant -> the recorded choice."""
        text = self.storage.read_text("selection.json")
        return parse_selections(text, self.storage.path("selection.json")) if text is not None else {}

    def record_selection(self, selection: Any) -> None:
        """Add a tuning choice to ``selection.json`` (a recorded choice is never changed)."""
        records = merge_selection(self.selections(), selection, self.storage.path("selection.json"))
        self.storage.write_json("selection.json", records)

    def reload(self) -> Study:
        """The study again, with the tuning choices recorded in ``selection.json`` (their evaluation runs expanded)."""
        self.study = load_study(self.study.path, chosen_labels(self.selections()))
        return self.study

    # ------------------------------------------------------------------ run state
    def read_state(self, run: RunSpec) -> dict[str, Any]:
        state = self.storage.read_json(self.state_key(run))
        return state if isinstance(state, dict) else {"status": "pending", "attempts": 0}

    def write_state(self, run: RunSpec, **changes: Any) -> dict[str, Any]:
        state = {**self.read_state(run), **changes, "run": run.storage_id, "updated": time.time()}
        self.storage.write_json(self.state_key(run), state)
        return state

    def is_done(self, run: RunSpec) -> bool:
        """Finished: recorded as done and its final evaluation is in the storage."""
        return self.read_state(run).get("status") == "done" and self.storage.is_file(
            f"{self.run_folder_key(run)}/final_evaluation.json"
        )

    def progress(self, run: RunSpec) -> dict[str, Any] | None:
        """The run's heartbeat (its step counter and time), None before the first."""
        record = self.storage.read_json(self.progress_key(run))
        return record if isinstance(record, dict) else None

    def liveness(self, run: RunSpec, state: dict[str, Any] | None = None) -> tuple[str, float | None]:
        """
        ``(status, seconds since the last heartbeat)``: a run recorded as running whose heartbeat stopped is ``lost``.
        """
        state = self.read_state(run) if state is None else state
        status = str(state.get("status", "pending"))
        if status == "done" and not self.is_done(run):
            status = "pending"
        if status != "running":
            return (status if status in STATUSES else "pending"), None
        lost, age = heartbeat_stopped(state, self.progress(run) or {})
        return ("lost" if lost else "running"), age

    def distinct_runs(self, runs: list[RunSpec] | None = None) -> list[RunSpec]:
        """The runs with their own files: an evaluation run that is a tuning run counts once."""
        seen: dict[str, RunSpec] = {}
        for run in self.study.runs if runs is None else runs:
            seen.setdefault(run.storage_id, run)
        return list(seen.values())

    def counts(self, runs: list[RunSpec] | None = None) -> dict[str, int]:
        """Runs per status (of ``runs``, default all of the study's)."""
        counts = dict.fromkeys(STATUSES, 0)
        for run in self.distinct_runs(runs):
            counts[self.liveness(run)[0]] += 1
        if runs is None:
            counts["waiting for tuning"] = sum(len(w.seeds) for w in self.study.waiting)
        return counts

    # ------------------------------------------------------------------ identity of runs
    def definition(self, run: RunSpec) -> dict[str, Any]:
        """What defines a run's results (merged hyperparameters, algorithm, seed, budget) and its hash."""
        budget = self.study.budget.__dict__
        text = json.dumps([run.definition, budget], sort_keys=True, default=str)
        hyperparams = json.loads(json.dumps(run.hyperparams, default=str))
        return {"hash": hashlib.sha256(text.encode()).hexdigest(), "hyperparams": hyperparams, "budget": budget}

    def has_files(self, run: RunSpec) -> bool:
        return bool(self.storage.list_files(self.log_folder_key(run)))

    def has_checkpoint(self, run: RunSpec) -> bool:
        """An earlier attempt of the run left a checkpoint in the storage (its next attempt continues from it)."""
        return any(
            checkpoint_step(key, CHECKPOINT_PREFIX) is not None for key in self.storage.list_files(self.log_folder_key(run))
        )

    def changed_definitions(self) -> tuple[list[RunSpec], list[tuple[RunSpec, list[str]]]]:
        """
        Compare every run's recorded definition with the study's.

        :return: ``(unrecorded, changed)``: runs with files but no recorded definition (made by an older version), and
            runs with files whose definition differs, with what differs
        """
        unrecorded, changed = [], []
        for run in self.distinct_runs():
            state = self.storage.read_json(self.state_key(run))
            if not isinstance(state, dict):
                continue
            recorded = state.get("definition")
            if recorded is None:
                if state.get("status") in ("done", "running", "failed"):
                    unrecorded.append(run)
                continue
            current = self.definition(run)
            if recorded.get("hash") != current["hash"] and (state.get("status") == "done" or self.has_files(run)):
                changed.append((run, _differences(recorded, current)))
        return unrecorded, changed

    def supersede(self, run: RunSpec, stamp: str) -> None:
        """Move a run's files, state and log aside (``superseded/STAMP/``) so that it runs afresh."""
        for key in (self.log_folder_key(run),):
            self.storage.move_tree(key, f"superseded/{stamp}/{key}")
        for key in (self.state_key(run), self.log_key(run), self.progress_key(run)):
            data = self.storage.read_bytes(key)
            if data is not None:
                self.storage.write_bytes(f"superseded/{stamp}/{key}", data)
                self.storage.delete(key)


def _differences(recorded: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """``key: old -> new`` for every hyperparameter or budget entry that changed."""
    lines = []
    for part in ("hyperparams", "budget"):
        old, new = recorded.get(part) or {}, current.get(part) or {}
        for key in sorted(set(old) | set(new)):
            if json.dumps(old.get(key), sort_keys=True, default=str) != json.dumps(new.get(key), sort_keys=True, default=str):
                before = repr(old[key]) if key in old else "(unset)"
                after = repr(new[key]) if key in new else "(unset)"
                lines.append(f"{key}: {before} -> {after}")
    return lines or ["algorithm, task or seed"]


def open_folder(location: str | os.PathLike) -> StudyFolder:
    """
    A study folder from its storage alone (what ``status`` uses from any machine that reaches the storage): the study
    file is the one recorded in it, the tuning choices those of its ``selection.json``.
    """
    storage = Storage(location)
    text = storage.read_text("study.yml")
    if text is None:
        raise FileNotFoundError(f"No study folder at {storage.location} (no study.yml there).")
    if storage.is_local:
        path = storage.local_path("study.yml")
    else:  # load_study reads a file: a copy of the recorded study file
        with tempfile.NamedTemporaryFile("w", suffix=".yml", prefix="study-", delete=False) as handle:
            handle.write(text)
        path = Path(handle.name)
    folder = StudyFolder(location, load_study(path), storage)
    folder.reload()
    return folder
