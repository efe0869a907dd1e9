"""
Which task a COMBO model trains on, and what follows from it: the observation dimensions that are the task (held
during model rollouts), the termination function of the dynamics and the task's known reward function. Functions
the algorithm calls by name: :func:`find_model_task` is ``COMBO.task_spec``, :func:`warn_no_task` its warning for a
setting left at "auto".
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Sequence

from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.dynamics import get_termination_fn
from sb3_pnf.envs.tasks import TaskSpec, find_task


def env_id(env: VecEnv | None) -> str | None:
    """The gymnasium id of a (vectorised) env, None without an env or a registered spec."""
    if env is None:
        return None
    spec = env.get_attr("spec")[0]
    return spec.id if spec is not None else None


def is_goal_conditioned(env: VecEnv | None) -> bool:
    """True when the env's unwrapped observations are a Dict (a goal-conditioned env flattened by its wrappers)."""
    with contextlib.suppress(Exception):  # an env whose unwrapped object cannot be reached: nothing to say
        return env is not None and isinstance(env.get_attr("unwrapped")[0].observation_space, spaces.Dict)
    return False


def find_model_task(env: VecEnv | None, dataset_name: str | None) -> TaskSpec | None:
    """
    The task of :mod:`sb3_pnf.envs` a model trains on, from its env's id (a task name, or a task's base env such as
    ``PointMaze_UMaze-v3``) and its dataset's name (see :func:`sb3_pnf.envs.find_task`); None when neither names one.
    """
    return find_task(env_id(env), dataset_name)


def warn_no_task(env: VecEnv | None, setting: str) -> bool:
    """
    For a setting left at "auto" that found no task: warn when the env is goal-conditioned, because then every
    dimension, the goal included, is treated as the agent's state.

    :return: whether it warned (the model warns once)
    """
    if not is_goal_conditioned(env):
        return False
    warnings.warn(
        f"{setting}='auto' found no task of sb3_pnf.envs for this goal-conditioned env (Dict "
        "observations): PnF will perturb the goal and model rollouts will not hold it. Build the env "
        "with sb3_pnf.envs.make_env(task) or pass a task's dataset name, or set perturb_mask / "
        "tied_dims / rollout_task_dims explicitly.",
        stacklevel=4,
    )
    return True


def resolve_rollout_task_dims(
    dims: str | Sequence[int] | None, obs_dim: int, auto_spec: Callable[[], TaskSpec | None]
) -> tuple[list[int], list[list[int]] | None]:
    """
    ``rollout_task_dims`` as a list of dimension indices.

    :param dims: "auto" (the task's goal dims), None (none) or dimension indices
    :param obs_dim: observation size
    :param auto_spec: the model's task, asked for only when ``dims`` is "auto"
    :return: the dims, and with "auto" the task's ties as lists (None otherwise: the model keeps its own)
    """
    tied = None
    if isinstance(dims, str):
        if dims != "auto":
            raise ConfigurationError(f"rollout_task_dims must be 'auto', None or dimension indices, got {dims!r}.")
        spec = auto_spec()
        dims = list(spec.fixed_dims) if spec is not None else []
        tied = [list(tie) for tie in spec.tied_dims] if spec is not None else []
    resolved = [int(d) for d in (dims or [])]
    if any(not 0 <= d < obs_dim for d in resolved):
        raise ConfigurationError(f"rollout_task_dims {resolved} are outside the {obs_dim} observation dimensions.")
    return resolved, tied


def resolve_termination_fn(termination_fn: str | Callable | None, env: VecEnv | None) -> str | Callable | None:
    """'auto' -> the family of the env id when a termination function is known for it, else none."""
    if termination_fn != "auto":
        return termination_fn
    name = env_id(env)
    if name is None:
        return None
    try:
        get_termination_fn(name)
    except ValueError:
        return None
    return name


def resolve_reward_fn(reward_fn: str | Callable | None, auto_spec: Callable[[], TaskSpec | None]) -> str | Callable | None:
    """
    ``reward_fn`` with ``"auto"`` resolved: the name of the task's known reward function (``TaskSpec.reward``), or
    None (the model's learned reward) for a task without one or no task. Other values are returned as they are.

    :param reward_fn: "auto", None, a name of :data:`sb3_pnf.dynamics.REWARD_FNS` or a callable
    :param auto_spec: the model's task, asked for only when ``reward_fn`` is "auto"
    """
    if not isinstance(reward_fn, str) or reward_fn != "auto":
        return reward_fn
    spec = auto_spec()
    return spec.reward if spec is not None else None
