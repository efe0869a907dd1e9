"""Evaluation of offline models: normalised scores of episodes, Q-values of dataset pairs, true one-step model errors.

* :func:`evaluate_normalized` — a policy's D4RL normalised score (mean ± standard error over episodes) and return.
* :func:`make_eval_env` — an evaluation ``VecEnv`` from an env, a ``VecEnv`` or a task name / gymnasium id.
* :func:`q_values` — every critic's Q-value of (s, a) pairs, without gradients.
* :func:`model_point_prediction` / :func:`true_model_error` — the dynamics ensemble's point prediction of (s', r)
  and its mean absolute difference from the simulator's (:class:`sb3_pnf.envs.simulator.SimulatorDynamics`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from sb3_pnf.common.stats import mean_stderr
from sb3_pnf.envs.factory import register_task_envs
from sb3_pnf.envs.simulator import SimulatorDynamics
from sb3_pnf.envs.tasks import TASKS, get_task


def env_id(env: Any) -> str | None:
    """The gymnasium id of an env or of a VecEnv's first env (None when it has no spec)."""
    try:
        spec = env.get_attr("spec")[0] if isinstance(env, VecEnv) else env.spec
    except Exception:
        return None
    return spec.id if spec is not None else None


def task_of(env: Any, task: str | None, by_base_env: bool = False) -> Any:
    """
    The task spec of an env: ``task`` if given, else the env's id if it is a task name (``gym.make(TASK)``), else
    (``by_base_env``) the first task built on the env's base id (``make_env(TASK)`` reports e.g. ``Hopper-v5``: right
    for anything that depends on the env only, like the simulator). None when the env is not one of ours.

    :raises ValueError: when ``task`` is given and is no task name
    """
    if task is not None:
        try:
            return get_task(task)
        except (KeyError, ValueError):
            raise ValueError(f"Unknown task {task!r}: pass a task name of sb3_pnf.envs.TASKS.") from None
    found = env_id(env) if env is not None else None
    if found is None:
        return None
    if found in TASKS:
        return TASKS[found]
    if by_base_env:
        return next((spec for spec in TASKS.values() if found in spec.env_id_aliases), None)
    return None


def task_or_none(task: str | None) -> Any:
    """The task spec of a task name, None for None or an unknown name."""
    if task is None:
        return None
    try:
        return get_task(task)
    except (KeyError, ValueError):
        return None


def make_eval_env(env: Any, seed: int | None = None) -> VecEnv:
    """
    An evaluation VecEnv from an env, a VecEnv, or a gymnasium id / task name (Monitor-wrapped).

    :param env: ``gym.Env``, ``VecEnv`` or id
    :param seed: seed of the env (ids only)
    """
    if isinstance(env, VecEnv):
        return env
    if isinstance(env, str):
        if env not in gym.registry:
            register_task_envs()  # task names as gymnasium ids (idempotent)
        env_id_ = env

        def make() -> gym.Env:
            return Monitor(gym.make(env_id_))

        vec = DummyVecEnv([make])
        if seed is not None:
            vec.seed(seed)
        return vec
    if isinstance(env, gym.Env):
        return DummyVecEnv([lambda: env if isinstance(env, Monitor) else Monitor(env)])
    raise TypeError(f"Expected a gym.Env, a VecEnv or an env id, got {type(env).__name__}.")


class ScoreCollector:
    """Collect each finished episode's normalised score from ``evaluate_policy``'s per-step callback."""

    def __init__(self, task: Any) -> None:
        self.task = task
        self.scores: list[float] = []
        self.returns: list[float] = []

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if not locals_.get("done"):
            return
        info = locals_.get("info", {})
        episode = info.get("episode")
        ret = float(episode["r"]) if episode is not None else float(locals_["current_rewards"][locals_["i"]])
        self.returns.append(ret)
        if "normalized_score" in info:
            self.scores.append(float(info["normalized_score"]))
        elif self.task is not None and self.task.ref_min_score is not None:
            self.scores.append(float(self.task.normalized_score(ret)))


def evaluate_normalized(
    model: Any, env: Any, n_eval_episodes: int = 10, deterministic: bool = True, task: str | None = None
) -> dict[str, Any]:
    """
    Evaluate a policy and return its normalised score (mean ± s.e. over episodes) and return.

    :param model: anything with ``predict``
    :param env: ``gym.Env``, ``VecEnv`` or id (see :func:`make_eval_env`)
    :param n_eval_episodes: episodes
    :param deterministic: deterministic actions
    :param task: task name for the reference scores when the env does not report ``info["normalized_score"]``
    :return: ``normalized_score_mean``, ``normalized_score_stderr``, ``normalized_scores``, ``return_mean``,
        ``return_stderr``, ``returns``, ``n_episodes`` (scores are None when the env is no task of ours)
    """
    vec = make_eval_env(env)
    collector = ScoreCollector(task_or_none(task) if task is not None else task_of(vec, None))
    returns, _ = evaluate_policy(
        model,
        vec,
        n_eval_episodes=n_eval_episodes,
        deterministic=deterministic,
        return_episode_rewards=True,
        callback=collector,
        warn=False,
    )
    ret_mean, ret_se = mean_stderr(returns)
    result: dict[str, Any] = {
        "n_episodes": len(returns),
        "returns": [float(r) for r in returns],
        "return_mean": ret_mean,
        "return_stderr": ret_se,
        "normalized_scores": None,
        "normalized_score_mean": None,
        "normalized_score_stderr": None,
    }
    if len(collector.scores) == len(returns) and returns:
        mean, se = mean_stderr(collector.scores)
        result.update(normalized_scores=collector.scores, normalized_score_mean=mean, normalized_score_stderr=se)
    return result


def q_values(model: Any, observations: th.Tensor, actions: th.Tensor, chunk: int = 8192) -> th.Tensor:
    """
    Q-values of every critic, (n_critics, N), without gradients, in chunks.

    :param model: a COMBO / SAC-like model (``model.critic``)
    :param observations: (N, obs_dim)
    :param actions: (N, act_dim) in the policy's [-1, 1] range
    :param chunk: rows per forward pass
    """
    critic = model.critic
    outputs = []
    with th.no_grad():
        for start in range(0, observations.shape[0], chunk):
            obs, act = observations[start : start + chunk], actions[start : start + chunk]
            q = critic.q_values(obs, act) if hasattr(critic, "q_values") else th.stack(critic(obs, act))
            outputs.append(q.float().squeeze(-1))
    return th.cat(outputs, dim=1)


def model_point_prediction(dynamics: Any, observations: Any, actions: Any) -> tuple[np.ndarray, np.ndarray]:
    """
    The dynamics ensemble's point prediction: the mean over the elites of their Gaussian means.

    :param dynamics: an :class:`~sb3_pnf.dynamics.EnsembleDynamics`
    :param observations: (N, obs_dim)
    :param actions: (N, act_dim)
    :return: next observations (N, obs_dim) and rewards (N,)
    """
    with th.no_grad():
        obs = th.as_tensor(np.asarray(observations), dtype=th.float32, device=dynamics.device)
        act = th.as_tensor(np.asarray(actions), dtype=th.float32, device=dynamics.device)
        mean, _ = dynamics.predict(obs, act)
        mean = mean[dynamics.elites].mean(dim=0)
        next_obs = obs + mean[:, : obs.shape[1]]
        reward = mean[:, obs.shape[1]]
    return next_obs.cpu().numpy(), reward.cpu().numpy()


def true_model_error(dynamics: Any, simulator: SimulatorDynamics, observations: Any, actions: Any) -> np.ndarray:
    """
    The paper's true model error: mean absolute difference between the model's (s', r) and the simulator's.

    :param dynamics: an :class:`~sb3_pnf.dynamics.EnsembleDynamics`
    :param simulator: the task's :class:`~sb3_pnf.envs.simulator.SimulatorDynamics`
    :param observations: (N, obs_dim)
    :param actions: (N, act_dim) in [-1, 1]
    :return: (N,) errors; NaN for a state the simulator cannot step (MuJoCo finds it unstable: it cannot occur)
    """
    observations = np.asarray(observations, dtype=np.float32)
    actions = np.asarray(actions, dtype=np.float32)
    pred_obs, pred_rew = model_point_prediction(dynamics, observations, actions)
    true_obs, true_rew = simulator.step(observations, actions)
    diff = np.concatenate([np.abs(pred_obs - true_obs), np.abs(pred_rew - true_rew)[:, None]], axis=1)
    return diff.mean(axis=1)


__all__ = [
    "ScoreCollector",
    "env_id",
    "evaluate_normalized",
    "make_eval_env",
    "model_point_prediction",
    "q_values",
    "task_of",
    "task_or_none",
    "true_model_error",
]
