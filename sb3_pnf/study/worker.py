"""
What one study job does, in its own process (``python -m sb3_pnf.study.worker JOB.json``): generate a dataset, fit
a shared dynamics ensemble, or train one run through the zoo's ``train()``.

A job is a JSON file written by the Ray task that runs it (:mod:`sb3_pnf.study.job`), with local paths only: that
task fetches the inputs from the study's storage into node-local scratch, and syncs the outputs back. Running each
job in a fresh process keeps torch's thread setting, RNG state and memory of one run away from the next, and lets
the scheduler (Ray) kill a run without killing itself.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from typing import Any

import torch as th

from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.data.store import resolve_dataset
from sb3_pnf.envs.factory import make_env, register_task_envs
from sb3_pnf.zoo.cli import train
from sb3_pnf.zoo.hyperparams import ALGORITHMS, parse_hyperparameter


def dataset_options(hyperparams: dict[str, Any]) -> dict[str, Any]:
    """``resolve_dataset``'s keyword arguments from a run's hyperparameters."""
    return {
        "steps": hyperparams.get("dataset_steps"),
        "seed": int(hyperparams.get("dataset_seed", 0)),
        "sac_steps": hyperparams.get("dataset_sac_steps"),
        "expert": hyperparams.get("dataset_expert"),
        "expert_sha256": hyperparams.get("dataset_expert_sha256"),
    }


def generate_dataset(job: dict[str, Any]) -> None:
    """
    Make sure the task's dataset is on this node (generated with its D4RL recipe when missing) and say where it is
    (``job["result"]``): a Minari id in this node's datasets folder, or a file.
    """
    resolved = resolve_dataset(job["hyperparams"]["dataset"], verbose=1, **dataset_options(job["hyperparams"]))
    if not isinstance(resolved, str):
        raise TypeError(f"A study dataset must be a task name, a Minari id or a file, got {type(resolved).__name__}.")
    if os.path.exists(resolved):
        result = {"kind": "file", "path": os.path.abspath(resolved)}
    elif resolved.lower().endswith((".npz", ".hdf5", ".h5")):
        raise FileNotFoundError(f"The dataset file {resolved} does not exist on {socket.gethostname()}.")
    else:
        result = {"kind": "minari", "id": resolved, "root": str(datasets_root())}
    write_text_atomic(job["result"], json.dumps(result))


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
        # the job's checkpoint: an attempt cut off (a lost node, the end of a sitting) continues where it stopped
        history = model.fit_dynamics(progress_bar=False, checkpoint=job.get("checkpoint"))
        model.dynamics.save(job["output"])
        if job.get("result"):  # the fitted model's fingerprint, so a fit made again elsewhere can be compared with it
            result = {"fingerprint": model.dynamics.fingerprint(), "epochs": int(history["epochs"]),
                      "resumed_from_epoch": int(history.get("resumed_from_epoch", 0))}  # fmt: skip
            write_text_atomic(job["result"], json.dumps(result))
    finally:
        env.close()
    print(f"Dynamics for {job['task']} seed {job['seed']}: {history['epochs']} epochs in {time.perf_counter() - start:.0f} s")


def train_run(job: dict[str, Any]) -> None:
    """One zoo run (``train.py`` with the job's command line, which continues from a checkpoint when it names one)."""
    train(job["argv"])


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
