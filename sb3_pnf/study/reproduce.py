"""
``python -m sb3_pnf.study reproduce DIR RUN``: train a finished run of a study again and compare it with what it recorded.

The run is trained from its recorded definition, with the study's stored copy of its dataset and its seed's dynamics
model, in a scratch folder, exactly as its train job did (the same ``train.py`` command line and threads). Then its
records are compared value by value with the run's own: the final evaluation (every episode's return), the evaluation
curve and the average dataset Q-value curve. Identical records say that the run, and the inputs it shares with the
other runs of its seed, came out the same here: what a study continued on another machine (where its datasets and
dynamics models were made again) needs to know. A reproduced run's model can be put back into the run's folder
(``--keep-model``): models are not committed with a study folder, and the report's analyses of a trained model need
one.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_pnf.common.io import atomic_path
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.job import JobFailed, stage_dataset, train_argv
from sb3_pnf.study.report import machine_description
from sb3_pnf.study.scheduler import input_jobs, train_base_argv
from sb3_pnf.study.spec import RunSpec, StudyError, load_study
from sb3_pnf.version import __version__, code_version

#: The records compared: file in the run folder -> the arrays (or JSON keys) in it.
COMPARED = {
    "final_evaluation.json": ("returns", "normalized_scores", "timesteps"),
    "evaluations.npz": ("timesteps", "results", "ep_lengths"),
    "dataset_q.npz": ("timesteps", "dataset_q", "dataset_q_min", "dataset_q_std", "dataset_q_pi"),
}


@dataclass
class Reproduction:
    """What :func:`reproduce_run` found."""

    run: RunSpec
    #: the reproduced run folder (``ALGO/TASK_1`` under the work folder)
    folder: Path
    #: record -> the largest absolute difference from the run's own (0.0: equal, NaN in the same places); NaN: missing on
    #: one side, another shape, or NaN in other places
    differences: dict[str, float] = field(default_factory=dict)
    #: the step the run had resumed from when it was recorded (0: trained in one go)
    resumed_from: int = 0
    #: for a resumed run: the evaluation records compared up to the resume step only (see :attr:`same_training`)
    before_resume: dict[str, float] = field(default_factory=dict)
    #: the run folder the reproduced model was put into (``keep_model``)
    kept_model: Path | None = None

    @property
    def identical(self) -> bool:
        return bool(self.differences) and all(d == 0.0 for d in self.differences.values())

    @property
    def same_training(self) -> bool:
        """
        The same training, so the same model: every record identical, or, for a run that had resumed from a
        checkpoint, every training record (the dataset-Q curve, the final evaluation) and the evaluations up to the
        resume. The evaluations the resumed process made were drawn by an evaluation env started afresh, so their
        episodes differ from those of a run trained in one go; they say nothing about the model.
        """
        if self.identical:
            return True
        if not self.resumed_from or not self.before_resume:
            return False
        training = {k: d for k, d in self.differences.items() if k not in EVALUATION_KEYS}
        return all(d == 0.0 for d in [*training.values(), *self.before_resume.values()])


def find_run(folder: StudyFolder, name: str) -> RunSpec:
    """The study's run named ``name``: its run id (``TASK/VARIANT/seedN``, the ``run_id`` column of RESULTS.csv) or name."""
    for run in folder.study.runs:
        if name in (run.run_id, run.storage_id, run.name):
            return run
    examples = ", ".join(r.run_id for r in folder.study.runs[:3])
    raise StudyError(
        f"{name!r} is not a run of study {folder.study.name!r}: give a run id as RESULTS.csv lists them ({examples}, ...)."
    )


def _inputs(folder: StudyFolder, run: RunSpec) -> tuple[dict[str, str], str | None]:
    """
    The environment and dataset file the run trains with: the study's stored dataset staged as its job staged it
    (copied into this machine's scratch, its fingerprint checked) and the seed's dynamics model, each checked against
    what the run recorded it was trained on.
    """
    inputs = folder.read_state(run).get("inputs") or {}
    key = folder.dataset_key(run)
    record = folder.storage.read_json(f"{key}/record.json")
    again = "`--make-inputs` makes it again first, as the study's job made it (its fingerprint checked)"
    if not isinstance(record, dict):
        raise StudyError(f"The study's stored dataset of {run.task} is not in {folder.storage.path(key)}: {again}.")
    if inputs.get("dataset") and inputs["dataset"] != record.get("fingerprint"):
        raise StudyError(
            f"The stored dataset of {run.task} (fingerprint {str(record.get('fingerprint'))[:16]}…) is not the copy "
            f"{run.name} was trained on ({inputs['dataset'][:16]}…): it cannot be reproduced from it."
        )
    try:
        env, dataset = stage_dataset({"kind": "reproduce", "name": run.name, "dataset_key": key}, folder.storage, record)
    except JobFailed as exc:
        raise StudyError(f"The study's stored dataset of {run.task} cannot be used: {exc.cause}") from None
    dynamics = folder.dynamics_path(run)
    if not dynamics.is_file():
        raise StudyError(f"The dynamics model of {run.name} is not in {dynamics}: {again}.")
    if inputs.get("dynamics_fingerprint"):
        from sb3_pnf.dynamics.ensemble import EnsembleDynamics

        if EnsembleDynamics.load(dynamics, device="cpu").fingerprint() != inputs["dynamics_fingerprint"]:
            raise StudyError(f"The dynamics model in {dynamics} is not the fit {run.name} was trained on (its "
                             "fingerprint differs): it cannot be reproduced from it.")  # fmt: skip
    return env, dataset


def _records(run_folder: Path) -> dict[str, np.ndarray]:
    values: dict[str, np.ndarray] = {}
    for name, keys in COMPARED.items():
        path = run_folder / name
        if not path.is_file():
            continue
        if name.endswith(".json"):
            loaded = json.loads(path.read_text())
            values.update({f"{name}:{k}": np.asarray(loaded[k], dtype=float) for k in keys if k in loaded})
        else:
            with np.load(path) as loaded:
                values.update({f"{name}:{k}": np.asarray(loaded[k], dtype=float) for k in keys if k in loaded.files})
    return values


#: The per-evaluation records of ``evaluations.npz`` (one row per evaluation, at ``evaluations.npz:timesteps``).
EVALUATION_KEYS = ("evaluations.npz:results", "evaluations.npz:ep_lengths")


def compare_evaluations_up_to(recorded: Path, again: Path, step: int) -> dict[str, float]:
    """:data:`EVALUATION_KEYS` -> the largest absolute difference over the evaluations at or before ``step``."""
    first, second = _records(recorded), _records(again)
    key_t = "evaluations.npz:timesteps"
    if key_t not in first or key_t not in second:
        return {}
    keep_a, keep_b = first[key_t] <= step, second[key_t] <= step
    if not np.array_equal(first[key_t][keep_a], second[key_t][keep_b]):
        return {key: float("nan") for key in EVALUATION_KEYS}
    differences = {}
    for key in EVALUATION_KEYS:
        if key in first and key in second:
            a, b = first[key][keep_a], second[key][keep_b]
            differences[key] = float(np.max(np.abs(a - b))) if a.size else 0.0
    return differences


def compare_records(recorded: Path, again: Path) -> dict[str, float]:
    """Record -> the largest absolute difference between two run folders' records (NaN where one lacks it or shapes differ)."""
    first, second = _records(recorded), _records(again)
    differences = {}
    for key in sorted(set(first) | set(second)):
        a, b = first.get(key), second.get(key)
        if a is None or b is None or a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
            differences[key] = float("nan")  # missing on one side, or NaN (no value) in other places
        else:
            finite = ~np.isnan(a)
            differences[key] = float(np.max(np.abs(a[finite] - b[finite]))) if finite.any() else 0.0
    return differences


#: A dataset or fit job whose heartbeat is younger than this is being made by another process (a study driver).
BUSY_BEAT_S = 120.0


def make_inputs(folder: StudyFolder, run: RunSpec) -> list[str]:
    """
    Make ``run``'s dataset and dynamics fit where the study folder lacks them (stored copies lost, e.g. on a new
    machine), as the study's own jobs make them: the same recipe and seed, the result's fingerprint checked against the
    one its job recorded (a dataset or fit that comes out different is refused, and nothing is stored). A study run
    makes inputs only for runs it still has to train; this makes them for a finished run, to reproduce it.

    :return: what was made (empty: both were here)
    :raises StudyError: an input is being made by another process right now, or came out different
    """
    from sb3_pnf.study.job import dataset_job, fit_job

    dataset, fit = input_jobs(folder, run)
    storage = folder.storage
    record = storage.read_json(f"{folder.dataset_key(run)}/record.json")
    needed = [job for job, missing in ((dataset, not isinstance(record, dict)),
                                       (fit, not storage.is_file(fit["dynamics_key"]))) if missing]  # fmt: skip
    for job in needed:
        state, beat = storage.read_json(job["state_key"]) or {}, (storage.read_json(job["progress_key"]) or {}).get("beat")
        if state.get("status") == "running" and beat and time.time() - beat < BUSY_BEAT_S:
            raise StudyError(f"The {job['kind']} job {job['name']} is running now (its heartbeat is "
                             f"{time.time() - beat:.0f} s old): a study driver is making it; wait for it.")  # fmt: skip
    made = []
    try:
        if dataset in needed:
            record = dataset_job(dataset)
            made.append(f"dataset {dataset['name']} (fingerprint {record['fingerprint'][:12]}…)")
        if fit in needed:
            fit_job(fit, record)
            made.append(f"dynamics fit {fit['name']}")
    except JobFailed as exc:
        raise StudyError(f"Making the inputs of {run.name} again failed: {exc.cause}") from None
    return made


def reproduce_run(
    directory: str | os.PathLike, name: str, work: str | os.PathLike | None = None, keep_model: bool = False,
    quiet: bool = False, make_missing_inputs: bool = False,
) -> Reproduction:  # fmt: skip
    """
    Train a finished run of a study folder again and compare its records with the run's own.

    :param directory: a local study folder (copy one from an object store with ``python -m sb3_pnf.study.storage pull``)
    :param name: the run: its id (``TASK/VARIANT/seedN``) or its name
    :param work: the folder to train in (default: a new temporary folder); the reproduced run stays there
    :param keep_model: when the training is the same (:attr:`Reproduction.same_training`), put the reproduced final
        model into the run's folder (where it is missing), for the analyses that need a trained model
    :param quiet: send the training's output to ``WORK/train.log`` instead of the console
    :param make_missing_inputs: make the run's dataset and dynamics fit first where they are not here
        (:func:`make_inputs`)
    :return: what was found
    :raises StudyError: not a study folder, an unknown or unfinished run, a definition changed since it ran, or inputs
        that are not here or not the ones it used; all before anything trains
    """
    directory = Path(directory)
    if not (directory / "study.yml").is_file():
        raise StudyError(f"{directory} is not a study folder (no study.yml): pass the --out folder of a study run.")
    folder = StudyFolder(directory, load_study(directory / "study.yml"))
    study = folder.reload()
    run = find_run(folder, name)
    if not folder.is_done(run):
        raise StudyError(f"{run.name} has not finished: there is nothing to compare a reproduction with.")
    state = folder.read_state(run)
    recorded = (state.get("definition") or {}).get("hash")
    if recorded and recorded != folder.definition(run)["hash"]:
        raise StudyError(f"{run.name}'s definition changed since it ran (the study file or zoo config was edited): a "
                         "reproduction would train another run.")  # fmt: skip
    if make_missing_inputs:
        for what in make_inputs(folder, run):
            print(f"Made again: {what}.", flush=True)
    env, dataset = _inputs(folder, run)
    fit = folder.storage.read_json(folder.fit_state_key(run)) or {}  # what it is reproduced from, read before it trains
    provenance = {
        "dataset": (folder.storage.read_json(f"{folder.dataset_key(run)}/record.json") or {}).get("fingerprint"),
        "dynamics": folder.dynamics_file_key(run),
        "dynamics_fitted_at": fit.get("started"),
        "dynamics_fingerprint": fit.get("fingerprint"),
    }
    work = Path(work) if work is not None else Path(tempfile.mkdtemp(prefix="sb3_pnf-reproduce-"))
    work.mkdir(parents=True, exist_ok=True)
    if any((work / "run").iterdir() if (work / "run").is_dir() else ()):
        raise StudyError(f"{work / 'run'} is not empty: give another --work folder.")
    conf = work / f"{run.algo}.yml"
    conf.write_text(yaml.safe_dump({run.task: run.hyperparams}, sort_keys=False))
    budget = study.budget
    job: dict[str, Any] = {"argv": train_base_argv(study, run), "hyperparams": run.hyperparams,
                           "n_timesteps": budget.n_timesteps, "checkpoint_freq": budget.checkpoint_freq}  # fmt: skip
    argv = train_argv(job, work / "run", folder.dynamics_path(run), conf, dataset)
    job_file = work / "worker-job.json"
    threads = str(study.resources.torch_threads)
    job_file.write_text(json.dumps({"kind": "train", "argv": argv, "threads": int(threads)}, indent=1))
    full_env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, **env}
    command = [sys.executable, "-m", "sb3_pnf.study.worker", str(job_file)]
    if quiet:
        with open(work / "train.log", "w") as log:
            subprocess.run(command, env=full_env, check=True, cwd=work, stdout=log, stderr=subprocess.STDOUT)
    else:
        subprocess.run(command, env=full_env, check=True, cwd=work)
    again = work / "run" / f"{run.algo}" / f"{run.task}_1"
    resumed_from = int(state.get("resume_step") or 0)
    result = Reproduction(run, again, compare_records(folder.run_folder(run), again), resumed_from)
    if resumed_from and not result.identical:
        result.before_resume = compare_evaluations_up_to(folder.run_folder(run), again, resumed_from)
    attempt = {
        "identical": result.identical,
        "same_training": result.same_training,
        "differences": {k: (None if v != v else v) for k, v in result.differences.items()},
        "host": socket.gethostname(),
        "machine": machine_description(),
        "at": time.time(),
        "version": __version__,
        "code": code_version(),  # the code that trained it again (the run's own is in its state record)
        "resumed_from": result.resumed_from,  # a resumed run need not match one trained in one go
        **provenance,  # the copies it was reproduced from (the report tells runs of a fit made again by these)
    }
    earlier = folder.storage.read_json(folder.reproduction_key(run))
    earlier = [earlier] if isinstance(earlier, dict) else list(earlier or [])
    folder.storage.write_json(folder.reproduction_key(run), [*earlier, attempt])  # every attempt stays
    if keep_model and result.same_training:
        target = folder.run_folder(run) / f"{run.task}.zip"
        if not target.is_file():
            with atomic_path(target) as tmp:
                shutil.copyfile(again / f"{run.task}.zip", tmp)
            result.kept_model = target
    return result


def describe(result: Reproduction) -> str:
    """The reproduction in a few lines, for the console."""
    files: dict[str, list[str]] = {}
    for key in result.differences:
        name, value = key.split(":", 1)
        files.setdefault(name, []).append(value)
    values = ", ".join(f"{name} ({', '.join(keys)})" for name, keys in files.items())
    if result.identical:
        text = f"Reproduced {result.run.name} exactly: {values} are identical."
    elif result.same_training:
        after = max(result.differences[k] for k in EVALUATION_KEYS if k in result.differences)
        text = (
            f"Reproduced {result.run.name}'s training exactly: every dataset-Q value, the final evaluation and the "
            f"evaluations up to step {result.resumed_from:,} are identical. The run had resumed from its checkpoint "
            f"there; the evaluations after it differ (by up to {after:.3g}) because the resumed process evaluated with "
            "an evaluation env started afresh, whose episodes a run trained in one go does not draw."
        )
    else:
        differing = {k: v for k, v in result.differences.items() if v != 0.0}
        text = f"{result.run.name} did not reproduce: " + "; ".join(
            f"{k}: {'missing, or NaN, on one side' if v != v else f'differs by up to {v:.3g}'}" for k, v in differing.items()
        )
        if result.resumed_from:
            text += (f"\nThe run had resumed from its checkpoint at step {result.resumed_from:,}; trained in one go, a "
                     "run need not match a resumed one bit for bit.")  # fmt: skip
    text += f"\nThe reproduced run: {result.folder}"
    if result.kept_model is not None:
        text += f"\nIts model is now the run's: {result.kept_model}"
    return text
