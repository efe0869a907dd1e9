"""Evaluation envs, task registry and reference scores for offline RL on D4RL-style tasks.

``make_env(task)`` builds a task's evaluation env with its wrappers (flat ``Box`` observations,
``info["is_success"]``, ``info["normalized_score"]``); ``get_task(name)`` describes a task; ``ensure_dataset(name)``
returns a local Minari dataset id, generating the dataset with the D4RL recipe on first use.
Nothing is registered with gymnasium on import.
"""

from sb3_pnf.envs.registry import (
    TASKS,
    DatasetMismatchError,
    DatasetNotAvailableError,
    Recipe,
    TaskSpec,
    UnknownTaskError,
    ensure_dataset,
    get_task,
    make_base_env,
    make_env,
    resolve_dataset_id,
    validate_against_env,
    validate_minari_dataset,
)
from sb3_pnf.envs.wrappers import NormalizedScore, PointMazeEvalGoal, SuccessInfo, TaskWrapper, wrap_task_env

__all__ = [
    "TASKS",
    "DatasetMismatchError",
    "DatasetNotAvailableError",
    "NormalizedScore",
    "PointMazeEvalGoal",
    "Recipe",
    "SuccessInfo",
    "TaskSpec",
    "TaskWrapper",
    "UnknownTaskError",
    "ensure_dataset",
    "get_task",
    "make_base_env",
    "make_env",
    "resolve_dataset_id",
    "validate_against_env",
    "validate_minari_dataset",
    "wrap_task_env",
]
