"""Two one-thread runs at a time, or one two-thread run: which gives more gradient steps per second here?

    python benchmarks/parallel_runs.py --study studies/cpu.yml --out benchmarks/results/parallel-runs-cpu.json

For each task of the study, the run's model (its hyperparameters, on random data of the task's env, dynamics
fitted for one epoch) trains ``--steps`` gradient steps with its rollouts, (a) alone with ``2`` torch threads and
(b) as two processes at once with one thread each. The total gradient steps per second of each layout decide the
default ``resources.cpus_per_run`` of the study files.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import time
from typing import Any

import torch as th

from sb3_pnf.data.collectors.episodes import collect_transitions
from sb3_pnf.envs.factory import make_env, register_task_envs
from sb3_pnf.study.spec import ZOO_KEYS, load_study
from sb3_pnf.zoo.hyperparams import ALGORITHMS, DATASET_KEYS, parse_hyperparameter


def _train(args: tuple[str, str, dict[str, Any], int, int, Any]) -> float:
    """Steps per second of one run (in its own process): ``steps`` gradient steps after a warm-up."""
    task, algo, hyperparams, threads, steps, barrier = args
    th.set_num_threads(threads)
    register_task_envs()
    env = make_env(task)
    kwargs = {k: parse_hyperparameter(k, v) for k, v in hyperparams.items() if k not in ZOO_KEYS and k not in DATASET_KEYS}
    kwargs.pop("dataset", None)
    model = ALGORITHMS[algo](
        "MlpPolicy",
        env,
        dataset=collect_transitions(env, 5000, seed=0),
        seed=0,
        device="cpu",
        dynamics_max_epochs=1,
        **{k: v for k, v in kwargs.items() if k != "dynamics_max_epochs"},
    )
    model.learn(50)  # warm-up: dynamics fit, first rollout, allocations
    if barrier is not None:
        barrier.wait()  # both processes time the same stretch
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def measure(task: str, algo: str, hyperparams: dict[str, Any], steps: int) -> dict[str, float]:
    context = mp.get_context("spawn")
    with context.Pool(1) as pool:
        alone = pool.map(_train, [(task, algo, hyperparams, 2, steps, None)])[0]
    with context.Manager() as manager:
        barrier = manager.Barrier(2)
        with context.Pool(2) as pool:
            pair = pool.map(_train, [(task, algo, hyperparams, 1, steps, barrier)] * 2)
    return {"one_run_two_threads": alone, "two_runs_one_thread_each": sum(pair), "per_run_in_pair": pair}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", default="studies/cpu.yml")
    parser.add_argument("--variant", default="PnF-Qgrad")
    parser.add_argument("--steps", type=int, default=2000, help="timed gradient steps (rollouts included)")
    parser.add_argument("--tasks", nargs="+", default=None, help="tasks of the study to measure (default: all)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    study = load_study(args.study)
    results: dict[str, Any] = {"args": vars(args), "cpus": os.cpu_count(), "torch": th.__version__, "tasks": {}}
    for task in args.tasks or study.tasks:
        run = study.runs_of(task, args.variant)[0]
        results["tasks"][task] = measure(task, run.algo, run.hyperparams, args.steps)
        r = results["tasks"][task]
        print(
            f"{task}: one 2-thread run {r['one_run_two_threads']:.1f} steps/s; two 1-thread runs "
            f"{r['two_runs_one_thread_each']:.1f} steps/s in total",
            flush=True,
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
