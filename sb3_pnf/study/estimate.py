"""
``--dry-run``: the expanded runs and an estimate of the study's wall time from a short measured step rate.

For every distinct (task, algorithm, network and rollout settings) the estimate builds the run's model on a small
random dataset of the task's env, times a few gradient steps and one model rollout at the run's sizes, and
combines them as a run spends them: ``n_timesteps`` gradient steps plus one rollout every ``rollout_freq``. Dataset
generation and dynamics fitting are not included (they depend on the dataset size and on early stopping).

The model is built as the run builds it, so the estimate measures the precision the run will train in: ``"auto"``
resolved on this machine (fp32 where bf16 is not native), an explicit ``"bf16"`` as asked (the model warns where the
hardware emulates it: such a run is several times slower, and so is its estimate). The precision measured for each
configuration is returned with the estimate.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch as th

from sb3_pnf.data.collectors.episodes import collect_transitions
from sb3_pnf.envs.factory import make_env
from sb3_pnf.envs.tasks import get_task
from sb3_pnf.study.spec import DYNAMICS_KEYS, ZOO_KEYS, RunSpec, Study
from sb3_pnf.zoo.hyperparams import ALGORITHMS, DATASET_KEYS, parse_hyperparameter


@dataclass
class RateEstimate:
    """Measured cost of one configuration."""

    step_s: float
    rollout_s: float
    rollout_freq: int
    precision: str = "fp32"  # the precision the model ran in ("auto" resolved)

    def run_seconds(self, n_timesteps: int) -> float:
        return n_timesteps * self.step_s + math.ceil(n_timesteps / self.rollout_freq) * self.rollout_s


#: Hyperparameters that do not change what a step costs: runs that differ only in these share one measurement.
COST_FREE_KEYS = ("sign", "cql_weight", "learning_rate", "actor_learning_rate", "gamma", "tau", "delta_max", "f_aug")


def _config_key(run: RunSpec) -> str:
    """Runs of one env (tasks of an env share its sizes) and of the same cost-relevant settings share a measurement."""
    skip = (*ZOO_KEYS, *DYNAMICS_KEYS, *COST_FREE_KEYS)
    kept = {k: v for k, v in run.hyperparams.items() if k not in skip}
    return json.dumps({"env": get_task(run.task).env_id, "algo": run.algo, **kept}, sort_keys=True, default=str)


def measure(run: RunSpec, threads: int, device: str = "auto", steps: int = 50, data_steps: int = 2000) -> RateEstimate:
    """Time ``steps`` gradient steps (after a warm-up) and one rollout of ``run``'s model on random data of its env."""
    previous = th.get_num_threads()
    th.set_num_threads(threads)
    env = make_env(run.task)
    try:
        data = collect_transitions(env, data_steps, seed=run.seed)
        # A copy: the algorithm's constructor may fill in nested settings (SB3 adds keys to policy_kwargs), which would
        # change the run's configuration key and measure the same configuration again.
        kwargs = {
            k: parse_hyperparameter(k, copy.deepcopy(v))
            for k, v in run.hyperparams.items()
            if k not in ZOO_KEYS and k not in DATASET_KEYS and k != "dataset"
        }
        kwargs["dynamics_max_epochs"] = 1
        model = ALGORITHMS[run.algo](
            run.hyperparams.get("policy", "MlpPolicy"), env, dataset=data, seed=0, device=device, **kwargs
        )
        model.fit_dynamics(progress_bar=False)
        model.learn(2)  # warm-up: first rollout, allocations
        start = time.perf_counter()
        model.rollout()
        rollout_s = time.perf_counter() - start
        start = time.perf_counter()
        model.train(gradient_steps=steps, batch_size=model.batch_size)
        step_s = (time.perf_counter() - start) / steps
    finally:
        env.close()
        th.set_num_threads(previous)
    return RateEstimate(step_s, rollout_s, int(model.rollout_freq), str(model.precision))


def measure_runs(
    study: Study,
    runs: list[RunSpec],
    rates: dict[str, RateEstimate],
    progress: Callable[[int, int, RunSpec, RateEstimate], None] | None = None,
) -> dict[str, RateEstimate]:
    """
    Measure each configuration of ``runs`` not yet in ``rates`` (keyed by configuration; filled in place).

    :param progress: called after each measurement with its number, the number of configurations, the first run of
        it and the measurement (a study of many configurations measures for minutes)
    """
    n_configs = len(set(rates) | {_config_key(run) for run in runs})
    for run in runs:
        key = _config_key(run)
        if key not in rates:
            rates[key] = measure(run, study.resources.torch_threads, study.resources.device)
            if progress is not None:
                progress(len(rates), n_configs, run, rates[key])
    return rates


def slowest_choices(study: Study, rates: dict[str, RateEstimate]) -> dict[str, dict[str, str]]:
    """
    Per tuning group and tuned variant, the configuration whose tuning runs measured slowest (``rates`` from
    :func:`measure_runs` of the tuning runs). Until tuning has chosen, evaluation runs priced with it bound the
    estimate from above: the choice can only make the study cheaper.
    """
    slowest: dict[tuple[str, str], tuple[float, str]] = {}
    for run in study.runs:
        if run.stage != "tune":
            continue
        seconds = rates[_config_key(run)].run_seconds(study.budget.n_timesteps)
        key = (run.group, run.base_variant)
        if key not in slowest or seconds > slowest[key][0]:
            slowest[key] = (seconds, run.config)
    choices: dict[str, dict[str, str]] = {}
    for (group, variant), (_, config) in slowest.items():
        choices.setdefault(group, {})[variant] = config
    return choices


def estimate_study(
    study: Study,
    slots: int | None = None,
    progress: Callable[[int, int, RunSpec, RateEstimate], None] | None = None,
    rates: dict[str, RateEstimate] | None = None,
) -> dict[str, Any]:
    """
    Measured seconds per run and the study's wall time on ``slots`` parallel runs.

    :param study: the study
    :param slots: runs at a time (default: this machine's CPUs / ``cpus_per_run``)
    :param progress: see :func:`measure_runs`
    :param rates: measurements already taken (by configuration), reused and added to
    """
    slots = slots or max(1, int((os.cpu_count() or 1) // study.resources.cpus_per_run))
    runs = list({r.storage_id: r for r in study.runs}.values())  # a run shared by both stages runs once
    rates = measure_runs(study, runs, {} if rates is None else rates, progress)
    per_run = {run.run_id: rates[_config_key(run)].run_seconds(study.budget.n_timesteps) for run in runs}
    total = sum(per_run.values())
    # Longest-first greedy packing onto the slots: close to the schedule Ray makes for independent runs.
    loads = [0.0] * slots
    for seconds in sorted(per_run.values(), reverse=True):
        loads[loads.index(min(loads))] += seconds
    used = {_config_key(run) for run in runs}
    return {
        "per_run_s": per_run,
        "total_run_s": total,
        "slots": slots,
        "wall_s": max(loads),
        "configs": len(used),
        "precisions": sorted({rates[key].precision for key in used}),
    }
