"""Evaluation envs, the task catalogue and reference scores for offline RL on D4RL-style tasks.

``make_env(task)`` builds a task's evaluation env with its wrappers (flat ``Box`` observations,
``info["is_success"]``, ``info["normalized_score"]``); ``get_task(name)`` describes a task (:mod:`.tasks`).
Importing sb3_pnf (``import sb3_pnf``, or any of its modules, this one included) registers every task name as a
gymnasium id (:func:`register_task_envs`), so ``gym.make("pointmaze-umaze-v0")`` builds the same env.
Datasets (finding, generating, validating them) are in :mod:`sb3_pnf.data`.
"""

from sb3_pnf.envs.factory import make_base_env, make_env, register_task_envs, resolve_env_id
from sb3_pnf.envs.tasks import TASKS, Recipe, TaskSpec, UnknownTaskError, find_task, get_task
from sb3_pnf.envs.wrappers import NormalizedScore, PointMazeEvalGoal, SuccessInfo, TaskWrapper, wrap_task_env

__all__ = [
    "TASKS",
    "NormalizedScore",
    "PointMazeEvalGoal",
    "Recipe",
    "SuccessInfo",
    "TaskSpec",
    "TaskWrapper",
    "UnknownTaskError",
    "find_task",
    "get_task",
    "make_base_env",
    "make_env",
    "register_task_envs",
    "resolve_env_id",
    "wrap_task_env",
]
