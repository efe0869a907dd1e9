"""Generate the tasks' datasets here, with D4RL's recipes, as local Minari datasets: one module per recipe.

* :mod:`.maze` (``maze_waypoint``): Q-iteration waypoints + PD controller + Gaussian action noise σ = 0.5 in the
  continuing task with goal resampling, cut into episodes at each goal arrival;
* :mod:`.random` (``random``): uniform actions, episodes ended by the env (terminated) or its time limit (truncated);
* :mod:`.sac` (``sac``): an SB3 SAC trained online here, its checkpoints and replay buffer;
* :mod:`.replay` (``replay``): the env replays a demonstration file from each episode's recorded initial state.

:mod:`.episodes` records episodes (``T + 1`` observations each, terminations and truncations apart) and
:mod:`.minari_writer` writes them atomically. :func:`run_recipe` dispatches a recipe to its collector and writes the
dataset; :func:`sb3_pnf.data.store.collect` (``python -m sb3_pnf.data collect``) chooses the id and the recipe.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from sb3_pnf.data.collectors.maze import collect_maze
from sb3_pnf.data.collectors.minari_writer import datasets_root, write_minari_dataset
from sb3_pnf.data.collectors.random import collect_random
from sb3_pnf.data.collectors.replay import collect_replay
from sb3_pnf.data.collectors.sac import collect_sac, torch_threads_set_to
from sb3_pnf.envs.tasks import Recipe, TaskSpec


def run_recipe(
    spec: TaskSpec,
    recipe: Recipe,
    dataset_id: str,
    steps: int,
    seed: int = 0,
    *,
    sac_steps: int | None = None,
    noise: float | None = None,
    verbose: int = 1,
    sac_options: dict[str, Any] | None = None,
) -> str:
    """
    Collect a task's episodes with ``recipe`` and write them as the Minari dataset ``dataset_id``.

    :param spec: the task.
    :param recipe: the recipe to run (:func:`sb3_pnf.data.store.effective_recipe`: a replay recipe names its demos).
    :param dataset_id: Minari id to write (must not exist).
    :param steps: transitions.
    :param seed: collection seed (and SAC training seed).
    :param sac_steps: SAC training steps for SAC-based datasets (default: the task's).
    :param noise: action noise σ of the maze recipe (default: the recipe's, 0.5).
    :param verbose: 0 silent, 1 messages and progress bars.
    :param sac_options: extra arguments of :func:`~sb3_pnf.data.collectors.sac.train_sac` (``n_checkpoints``, ...).
    :return: the dataset id.
    """
    extra: dict[str, Any] = {}
    if recipe.collector == "maze_waypoint":
        sigma = float(noise if noise is not None else recipe.kwargs.get("noise", 0.5))
        episodes, env_spec = collect_maze(spec, steps, seed, sigma, verbose)
        extra["noise"] = sigma
    elif recipe.collector == "random":
        episodes, env_spec = collect_random(spec, steps, seed, verbose)
    elif recipe.collector == "replay":
        episodes, env_spec = collect_replay(spec, recipe.kwargs["demos"], seed, verbose)
        extra["demos"] = os.path.basename(recipe.kwargs["demos"])
    elif recipe.collector == "sac":
        with torch_threads_set_to(1):  # small MLPs: one thread is fastest (see train_sac)
            episodes, env_spec, extra = collect_sac(
                spec, recipe.kwargs["level"], steps, seed, sac_steps, verbose, sac_options=sac_options
            )
    else:  # pragma: no cover - the task catalogue only uses the collectors above
        raise ValueError(f"Unknown collector {recipe.collector!r}.")

    n_steps = sum(len(e) for e in episodes)
    provenance = json.dumps(
        {"task": spec.name, "recipe": recipe.collector, "steps": n_steps, "seed": seed, **extra}, default=str
    )
    description = (
        f"{spec.name}: generated here by sb3_pnf with the D4RL recipe ({recipe.describe()}); {n_steps:,} steps in "
        f"{len(episodes):,} episodes. Provenance: {provenance}"
    )
    write_minari_dataset(dataset_id, episodes, spec, env_spec, recipe.collector, description)
    if verbose >= 1:
        print(
            f"sb3_pnf: wrote {dataset_id!r} ({n_steps:,} steps, {len(episodes):,} episodes) "
            f"to {Path(datasets_root(), dataset_id)}."
        )
    return dataset_id
