"""
What one study job does, in its own process (``python -m sb3_pnf.study.worker JOB.json``): generate a dataset, fit
a shared dynamics ensemble, or train one run through the zoo's ``train()``.

A job is a JSON file written by the driver (:mod:`sb3_pnf.study.runner`); running each job in a fresh process keeps
torch's thread setting, RNG state and memory of one run away from the next, and lets the driver's scheduler (Ray)
kill a run without killing itself.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any

import torch as th

from sb3_pnf.common.checkpoint import latest_checkpoint
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.data.store import resolve_dataset
from sb3_pnf.envs.factory import make_env, register_task_envs
from sb3_pnf.study.folder import CHECKPOINT_PREFIX
from sb3_pnf.zoo.cli import train
from sb3_pnf.zoo.hyperparams import ALGORITHMS, parse_hyperparameter


def dataset_options(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """``resolve_dataset``'s keyword arguments from a run's hyperparameters."""
    return {
        "steps": hyperparams.get("dataset_steps"),
        "seed": int(hyperparams.get("dataset_seed", 0)),
        "sac_steps": hyperparams.get("dataset_sac_steps"),
    }


def generate_dataset(job: dict[str, Any]) -> None:
    """Make sure the task's dataset is on disk (generated with its D4RL recipe when missing)."""
    resolve_dataset(job["hyperparams"]["dataset"], verbose=1, **dataset_options(job["hyperparams"]))


def fit_dynamics(job: dict[str, Any]) -> None:
    """Fit the dynamics ensemble of one (dataset, dynamics settings, seed) and save it where the runs look for it."""
    hp = job["hyperparams"]
    dataset = resolve_dataset(hp["dataset"], verbose=1, **dataset_options(hp))
    keys = ("dataset_fraction", "clip_actions", "dynamics_kwargs", "dynamics_max_epochs", "termination_fn")
    kwargs = {k: parse_hyperparameter(k, hp[k]) for k in keys if k in hp}
    env = make_env(job["task"])
    try:
        model = ALGORITHMS[job["algo"]](
            "MlpPolicy", env, dataset=dataset, seed=job["seed"], device=job["device"], verbose=1, **kwargs
        )
        start = time.perf_counter()
        history = model.fit_dynamics(progress_bar=False)
        model.dynamics.save(job["output"])
    finally:
        env.close()
    print(f"Dynamics for {job['task']} seed {job['seed']}: {history['epochs']} epochs in {time.perf_counter() - start:.0f} s")


def resume_argv(job: dict[str, Any]) -> tuple[list[str], Path | None]:
    """
    The run's command line, continuing from the newest checkpoint in its run folder when there is one; a run that
    stopped before its first checkpoint starts afresh (its partial files moved aside, never deleted).
    """
    argv = list(job["argv"])
    checkpoint = latest_checkpoint(job["run_folder"], CHECKPOINT_PREFIX) if os.path.isdir(job["run_folder"]) else None
    if checkpoint is not None:
        at = argv.index("-params") if "-params" in argv else len(argv)  # -params takes every argument after it
        argv[at:at] = ["-i", str(checkpoint), "--continue-run"]
    elif os.path.isdir(job["log_folder"]):
        aside = f"{job['log_folder']}.interrupted-{int(time.time())}"
        os.rename(job["log_folder"], aside)
        print(f"No checkpoint yet: starting afresh (the partial files are in {aside}).")
    return argv, checkpoint


def train_run(job: dict[str, Any]) -> None:
    """One zoo run (``train.py`` with the job's command line); the state file records its start and resume point."""
    argv, checkpoint = resume_argv(job)
    state_path = job["state_path"]
    state = json.loads(Path(state_path).read_text()) if os.path.isfile(state_path) else {}
    state.update(status="running", pid=os.getpid(), host=socket.gethostname(), started=time.time())
    state.update(attempts=int(state.get("attempts", 0)) + 1, resume_from=str(checkpoint or ""))
    write_text_atomic(state_path, json.dumps(state, indent=1))
    if checkpoint is not None:
        print(f"Continuing from {checkpoint}.")
    train(argv)


JOBS = {"dataset": generate_dataset, "fit": fit_dynamics, "train": train_run}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        raise SystemExit("usage: python -m sb3_pnf.study.worker JOB.json  (written by python -m sb3_pnf.study run)")
    with open(argv[0]) as handle:
        job = json.load(handle)
    th.set_num_threads(int(job.get("threads", 1)))
    register_task_envs()
    JOBS[job["kind"]](job)


if __name__ == "__main__":
    main()
