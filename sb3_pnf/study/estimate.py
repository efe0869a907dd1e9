"""
``--dry-run``: the expanded runs and an estimate of the study's wall time from a short measured step rate.

For every distinct (task, algorithm, network and rollout settings) the estimate builds the run's model on a small
random dataset of the task's env, times a few gradient steps, one model rollout and one dynamics epoch at the run's
sizes, and combines them as a study spends them:

* each run: ``n_timesteps`` gradient steps plus one rollout every ``rollout_freq``, and its evaluations: one every
  ``eval_freq`` steps of ``eval_episodes`` episodes at the task's horizon, priced at the measured env step with the
  policy's action (an upper bound where episodes end early, as a fallen walker's do);
* each dynamics fit (one per dataset, dynamics settings and seed): ``dynamics_max_epochs`` epochs (an upper bound:
  early stopping may end sooner; without a cap, :data:`UNCAPPED_EPOCHS` are assumed and said) over the dataset's
  transitions, at the measured seconds per transition and epoch;
* each dataset not on disk: its transitions at the env's measured step time plus a policy's (:func:`generation_s`);
  a SAC medium recipe whose SAC has not reached its level is not estimated (hours; said).

The step rates are only as good as the machine is quiet: the load average is read before measuring, and a machine
busy with other work is named in the estimate (:func:`machine_load`), since its rates are then pessimistic.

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

import minari
import torch as th

from sb3_pnf.data.collectors.episodes import collect_transitions
from sb3_pnf.data.collectors.sac import SACRun, sac_run_dir
from sb3_pnf.data.store import dataset_id_for, local_dataset_exists
from sb3_pnf.envs.factory import make_env
from sb3_pnf.envs.tasks import get_task
from sb3_pnf.study.spec import DYNAMICS_KEYS, ZOO_KEYS, RunSpec, Study
from sb3_pnf.zoo.hyperparams import ALGORITHMS, DATASET_KEYS, parse_hyperparameter

#: Epochs assumed for a dynamics fit without ``dynamics_max_epochs`` (early stopping only).
UNCAPPED_EPOCHS = 100
#: Transitions of D4RL's medium-replay datasets, assumed for one not generated yet (the SAC decides its size).
D4RL_MEDIUM_REPLAY_SIZES = {"hopper": 402_000, "walker2d": 302_000, "halfcheetah": 202_000}
#: Seconds a policy adds per collected step (an SB3 / DAPG MLP forward on one CPU thread, measured here about 0.4 ms).
POLICY_STEP_S = 4e-4


@dataclass
class RateEstimate:
    """Measured cost of one configuration."""

    step_s: float
    rollout_s: float
    rollout_freq: int
    precision: str = "fp32"  # the precision the model ran in ("auto" resolved)
    #: one dynamics epoch, per transition
    fit_s_per_transition: float = 0.0
    #: one env step with random actions
    env_step_s: float = 0.0
    #: one evaluation step: the policy's deterministic action (``predict``) and the env step
    eval_step_s: float = 0.0
    #: the task's evaluation horizon (steps per evaluation episode at most)
    horizon: int = 0

    def run_seconds(self, n_timesteps: int, eval_freq: int = 0, eval_episodes: int = 0) -> float:
        """Gradient steps, rollouts and (with ``eval_freq`` > 0) the evaluations of a run of ``n_timesteps``."""
        seconds = n_timesteps * self.step_s + self.rollout_seconds(n_timesteps)
        return seconds + self.eval_seconds(n_timesteps, eval_freq, eval_episodes)

    def rollout_seconds(self, n_timesteps: int) -> float:
        """
        The model rollouts of a run of ``n_timesteps`` (with PnF's augmentation), each at the price of the one
        measured: on an untrained model, where PnF's filter needs a single round.
        """
        return math.ceil(n_timesteps / self.rollout_freq) * self.rollout_s

    def eval_seconds(self, n_timesteps: int, eval_freq: int, eval_episodes: int) -> float:
        """The run's evaluations: ``n_timesteps // eval_freq`` of ``eval_episodes`` full-horizon episodes."""
        if eval_freq <= 0 or eval_episodes <= 0:
            return 0.0
        return (n_timesteps // eval_freq) * eval_episodes * self.horizon * self.eval_step_s


#: Hyperparameters that do not change what a step costs: runs that differ only in these share one measurement.
COST_FREE_KEYS = ("sign", "cql_weight", "learning_rate", "actor_learning_rate", "gamma", "tau", "delta_max", "f_aug")


def _config_key(run: RunSpec) -> str:
    """Runs of one env (tasks of an env share its sizes) and of the same cost-relevant settings share a measurement."""
    skip = (*ZOO_KEYS, *DYNAMICS_KEYS, *COST_FREE_KEYS)
    kept = {k: v for k, v in run.hyperparams.items() if k not in skip}
    return json.dumps({"env": get_task(run.task).env_id, "algo": run.algo, **kept}, sort_keys=True, default=str)


def measure(
    run: RunSpec, threads: int, device: str = "auto", steps: int = 50, data_steps: int = 5000, eval_steps: int = 200
) -> RateEstimate:
    """
    Time ``steps`` gradient steps (after a warm-up), one rollout and one dynamics epoch of ``run``'s model on random
    data of its env, and ``eval_steps`` evaluation steps (the policy's action and the env step).
    """
    previous = th.get_num_threads()
    th.set_num_threads(threads)
    env = make_env(run.task)
    try:
        start = time.perf_counter()
        data = collect_transitions(env, data_steps, seed=run.seed)
        env_step_s = (time.perf_counter() - start) / data_steps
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
        start = time.perf_counter()
        model.fit_dynamics(progress_bar=False)
        fit_s_per_transition = (time.perf_counter() - start) / data_steps
        model.learn(2)  # warm-up: first rollout, allocations
        start = time.perf_counter()
        model.rollout()
        rollout_s = time.perf_counter() - start
        start = time.perf_counter()
        model.train(gradient_steps=steps, batch_size=model.batch_size)
        step_s = (time.perf_counter() - start) / steps
        eval_step_s = _eval_step_seconds(model, env, eval_steps)
    finally:
        env.close()
        th.set_num_threads(previous)
    return RateEstimate(
        step_s,
        rollout_s,
        int(model.rollout_freq),
        str(model.precision),
        fit_s_per_transition,
        env_step_s,
        eval_step_s,
        int(get_task(run.task).max_episode_steps),
    )


def _eval_step_seconds(model: Any, env: Any, steps: int) -> float:
    """Seconds of one evaluation step: the deterministic ``predict`` on one observation and the env step."""
    obs, _ = env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    return (time.perf_counter() - start) / steps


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
        seconds = _run_seconds(study, rates[_config_key(run)])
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
    load = machine_load()
    runs = list({r.storage_id: r for r in study.runs}.values())  # a run shared by both stages runs once
    rates = measure_runs(study, runs, {} if rates is None else rates, progress)
    per_run = {run.run_id: _run_seconds(study, rates[_config_key(run)]) for run in runs}
    per_run_rollouts = {run.run_id: rates[_config_key(run)].rollout_seconds(study.budget.n_timesteps) for run in runs}
    total = sum(per_run.values())
    evaluations = sum(
        rates[_config_key(run)].eval_seconds(study.budget.n_timesteps, study.budget.eval_freq, study.budget.eval_episodes)
        for run in runs
    )
    inputs = input_estimates(runs, rates)
    # Generation first (one job per dataset), then fits and runs, longest first, greedily onto the slots: close to
    # the schedule Ray makes (a fit before its runs; the bound ignores that order within a slot).
    generation = sum(s for s in inputs["generation_s"].values() if s is not None)
    loads = [generation / slots] * slots
    for seconds in sorted([*per_run.values(), *inputs["fit_s"].values()], reverse=True):
        loads[loads.index(min(loads))] += seconds
    used = {_config_key(run) for run in runs}
    return {
        "per_run_s": per_run,
        "per_run_rollout_s": per_run_rollouts,
        "total_run_s": total,
        "eval_s": evaluations,
        "slots": slots,
        "wall_s": max(loads),
        "configs": len(used),
        "precisions": sorted({rates[key].precision for key in used}),
        "fit_s": inputs["fit_s"],
        "fit_epochs": inputs["fit_epochs"],
        "generation_s": inputs["generation_s"],
        "notes": [*inputs["notes"], *_augmentation_notes(runs)],
        "load": load,
    }


def _augmentation_notes(runs: list[RunSpec]) -> list[str]:
    """What the price of PnF's rollouts leaves out, for a study with PnF runs that filter Q-gradient candidates."""
    def filters_qgrad(run: RunSpec) -> bool:
        params = run.hyperparams
        return run.algo == "combo_pnf" and params.get("perturbation", "qgrad") == "qgrad" and params.get("use_filter", True)

    if not any(map(filters_qgrad, runs)):
        return []
    return [
        "PnF's rollouts are priced as measured on an untrained model, where the filter keeps about half of the "
        "candidates in one round. A Q-gradient step grows with the Q scale as training goes on, the filter then keeps "
        "fewer and a rollout takes more rounds (up to max_rounds), so these runs can take longer than priced. "
        "`check-estimate` gives each finished run's measured rollout time beside its price."
    ]


def _run_seconds(study: Study, rate: RateEstimate) -> float:
    """One run of ``study``'s budget at ``rate``: its gradient steps, rollouts and evaluations."""
    budget = study.budget
    return rate.run_seconds(budget.n_timesteps, budget.eval_freq, budget.eval_episodes)


def machine_load() -> dict[str, float]:
    """The 1-minute load average and the CPU count: a load above half the CPUs means other work shares the machine."""
    try:
        load1 = os.getloadavg()[0]
    except OSError:  # pragma: no cover - not on Linux / macOS
        load1 = float("nan")
    cpus = float(os.cpu_count() or 1)
    return {"load1": load1, "cpus": cpus, "busy": bool(load1 > 0.5 * cpus)}


def dataset_transitions(task: str, hyperparams: dict[str, Any]) -> tuple[int, str]:
    """The transitions of a run's dataset: counted on disk where it is, else the recipe's size; and where from."""
    spec = get_task(task)
    dataset = hyperparams.get("dataset", task)
    steps = hyperparams.get("dataset_steps")
    if isinstance(dataset, str) and dataset == task:
        dataset_id = dataset_id_for(spec, steps, int(hyperparams.get("dataset_seed", 0)), hyperparams.get("dataset_sac_steps"))
        if local_dataset_exists(dataset_id):
            return int(minari.load_dataset(dataset_id).total_steps), f"{dataset_id} on disk"
        if spec.recipe.collector == "sac" and spec.recipe.kwargs.get("level") == "medium_replay":
            size = D4RL_MEDIUM_REPLAY_SIZES.get(spec.name.split("-", 1)[0], spec.default_steps)
            return size, "D4RL's size (the SAC decides it)"
        return int(steps or spec.default_steps), "the recipe's size"
    return int(steps or spec.default_steps), "assumed the recipe's size"


def generation_s(task: str, hyperparams: dict[str, Any], env_step_s: float) -> float | None:
    """Seconds to generate a run's dataset here (0 on disk); None where it cannot be estimated (a SAC still to train)."""
    transitions, where = dataset_transitions(task, hyperparams)
    if where.endswith("on disk"):
        return 0.0
    spec = get_task(task)
    if spec.recipe.collector == "sac":
        run = SACRun.load(sac_run_dir(spec, int(hyperparams.get("dataset_seed", 0))))
        if run.stopped_at is None:
            return None
    policy_s = 0.0 if spec.recipe.collector in ("random", "maze_waypoint") else POLICY_STEP_S
    return transitions * (env_step_s + policy_s)


def input_estimates(runs: list[RunSpec], rates: dict[str, RateEstimate]) -> dict[str, Any]:
    """Seconds of each dataset generation and each dynamics fit of ``runs``, and notes on what is assumed."""
    fit_s: dict[str, float] = {}
    fit_epochs: dict[str, int] = {}
    gen: dict[str, float | None] = {}
    notes: list[str] = []
    for run in runs:
        rate = rates[_config_key(run)]
        data_key = json.dumps([run.task, {k: run.hyperparams.get(k) for k in ("dataset", *DATASET_KEYS)}], default=str)
        transitions, where = dataset_transitions(run.task, run.hyperparams)
        if data_key not in gen:
            gen[data_key] = generation_s(run.task, run.hyperparams, rate.env_step_s)
            if gen[data_key] is None:
                notes.append(f"{run.task}: its SAC has not reached the medium level yet; generation not estimated (hours).")
            elif not where.endswith("on disk"):
                notes.append(f"{run.task}: {transitions:,} transitions to generate ({where}).")
        if run.dynamics_key not in fit_s:
            epochs = run.hyperparams.get("dynamics_max_epochs")
            if epochs is None:
                epochs = UNCAPPED_EPOCHS
                notes.append(f"{run.task}: no dynamics_max_epochs; {UNCAPPED_EPOCHS} epochs assumed for its fits.")
            fit_s[run.dynamics_key] = float(epochs) * transitions * rate.fit_s_per_transition
            fit_epochs[run.dynamics_key] = int(epochs)
    return {"fit_s": fit_s, "fit_epochs": fit_epochs, "generation_s": gen, "notes": list(dict.fromkeys(notes))}
