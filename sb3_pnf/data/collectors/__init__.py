"""Generate the tasks' datasets here, with D4RL's recipes, as local Minari datasets: one module per recipe.

* :mod:`.maze` (``maze_waypoint``): Q-iteration waypoints + PD controller + Gaussian action noise σ = 0.5 in the
  continuing task with goal resampling, cut into episodes at each goal arrival;
* :mod:`.random` (``random``): uniform actions, episodes ended by the env (terminated) or its time limit (truncated);
* :mod:`.sac` (``sac``): an SB3 SAC trained online here to D4RL's medium level, its checkpoints and replay buffer;
* :mod:`.expert` (``expert``): an expert file's stochastic policy (the zoo's TQC agents, DAPG's pen policy);
* ``concat``: D4RL's medium-expert, the medium and expert datasets of the same env concatenated;
* :mod:`.replay` (``replay``): the env replays a demonstration file from each episode's recorded initial state.

:mod:`.episodes` records episodes (``T + 1`` observations each, terminations and truncations apart) and
:mod:`.minari_writer` writes them atomically, with their :class:`~sb3_pnf.data.card.DatasetCard`. :func:`run_recipe`
dispatches a recipe to its collector and writes the dataset; :func:`sb3_pnf.data.store.collect`
(``python -m sb3_pnf.data collect``) chooses the id and the recipe.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import minari
import numpy as np
from minari.data_collector.episode_buffer import EpisodeBuffer

from sb3_pnf.data.card import DatasetCard, behaviour_returns
from sb3_pnf.data.collectors.expert import collect_expert
from sb3_pnf.data.collectors.maze import collect_maze
from sb3_pnf.data.collectors.minari_writer import datasets_root, write_minari_dataset
from sb3_pnf.data.collectors.random import collect_random
from sb3_pnf.data.collectors.replay import collect_replay
from sb3_pnf.data.collectors.sac import TRAINING_KEY, collect_sac, torch_threads_set_to
from sb3_pnf.data.experts import file_sha256
from sb3_pnf.envs.tasks import Recipe, TaskSpec
from sb3_pnf.version import code_version


def episodes_of(dataset_id: str) -> list[EpisodeBuffer]:
    """A local Minari dataset's episodes as ``EpisodeBuffer`` s (to concatenate datasets)."""
    dataset = minari.load_dataset(dataset_id)
    episodes = []
    for episode in dataset.iterate_episodes():
        success = episode.infos.get("success") if isinstance(episode.infos, dict) else None
        episodes.append(
            EpisodeBuffer(
                id=len(episodes),
                observations=episode.observations,
                actions=np.asarray(episode.actions),
                rewards=list(np.asarray(episode.rewards, dtype=np.float64)),
                terminations=list(np.asarray(episode.terminations, dtype=bool)),
                truncations=list(np.asarray(episode.truncations, dtype=bool)),
                infos={"success": np.asarray(success, dtype=bool)} if success is not None else None,
            )
        )
    return episodes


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
    expert: str | os.PathLike | None = None,
    expert_sha256: str | None = None,
    part_dataset: Callable[[str, int], str] | None = None,
    command: str | None = None,
) -> str:
    """
    Collect a task's episodes with ``recipe`` and write them, with their dataset card, as the Minari dataset ``dataset_id``.

    :param spec: the task.
    :param recipe: the recipe to run (:func:`sb3_pnf.data.store.effective_recipe`: a replay recipe names its demos).
    :param dataset_id: Minari id to write (must not exist).
    :param steps: transitions.
    :param seed: collection seed (and SAC training seed).
    :param sac_steps: cap on the SAC's training steps for the medium datasets (default: the task's).
    :param noise: action noise σ of the maze recipe (default: the recipe's, 0.5).
    :param verbose: 0 silent, 1 messages and progress bars.
    :param sac_options: extra arguments of :func:`~sb3_pnf.data.collectors.sac.train_sac` (``eval_freq``, ...).
    :param expert: the expert file of the ``expert`` recipe.
    :param expert_sha256: the checksum the expert file must have.
    :param part_dataset: ``(task name, steps) -> dataset id`` of a part of a ``concat`` recipe, made if needed
        (:func:`sb3_pnf.data.store.collect`).
    :param command: the command recorded in the card.
    :return: the dataset id.
    """
    started = time.perf_counter()
    extra: dict[str, Any] = {}
    source: dict[str, Any]
    if recipe.collector == "maze_waypoint":
        sigma = float(noise if noise is not None else recipe.kwargs.get("noise", 0.5))
        episodes, env_spec = collect_maze(spec, steps, seed, sigma, verbose)
        source = {
            "kind": "controller",
            "algorithm": "Q-iteration waypoints + PD controller",
            "actions": f"+ N(0, {sigma}²) noise",
        }
        extra["noise"] = sigma
    elif recipe.collector == "random":
        episodes, env_spec = collect_random(spec, steps, seed, verbose)
        source = {"kind": "random", "algorithm": "uniformly random actions"}
    elif recipe.collector == "replay":
        episodes, env_spec = collect_replay(spec, recipe.kwargs["demos"], seed, verbose)
        demos = Path(recipe.kwargs["demos"])
        source = {"kind": "demonstrations", "algorithm": "replay", "file": demos.name, "sha256": file_sha256(demos)}
    elif recipe.collector == "sac":
        with torch_threads_set_to(1):  # small MLPs: one thread is fastest (see train_sac)
            episodes, env_spec, extra = collect_sac(
                spec, recipe.kwargs["level"], steps, seed, sac_steps, verbose, sac_options=sac_options
            )
        ckpt = extra["medium_checkpoint"]
        source = {
            "kind": "sac",
            "algorithm": f"SB3 SAC trained here, stopped at {ckpt['timesteps']:,} steps",
            "file": ckpt["path"],
            "actions": "the stochastic policy" if recipe.kwargs["level"] == "medium" else "the replay buffer",
        }
    elif recipe.collector == "expert":
        if expert is None:
            raise ValueError(f"The expert recipe of {spec.name!r} needs an expert file.")
        with torch_threads_set_to(1):
            episodes, env_spec, source = collect_expert(spec, expert, steps, seed, verbose, expert_sha256)
    elif recipe.collector == "concat":
        if part_dataset is None:
            raise ValueError("The concat recipe needs part_dataset.")
        parts = list(recipe.kwargs["parts"])
        sizes = [steps // len(parts)] * len(parts)
        sizes[-1] += steps - sum(sizes)
        episodes, part_ids = [], []
        for part, size in zip(parts, sizes, strict=True):
            part_ids.append(part_dataset(part, size))
            episodes += episodes_of(part_ids[-1])
        episodes = [dataclasses.replace(episode, id=i) for i, episode in enumerate(episodes)]
        env_spec = minari.load_dataset(part_ids[0]).spec.env_spec
        source = {"kind": "concatenation", "algorithm": " + ".join(part_ids)}
        extra["parts"] = part_ids
    else:  # pragma: no cover - the task catalogue only uses the collectors above
        raise ValueError(f"Unknown collector {recipe.collector!r}.")

    n_steps = sum(len(e.actions) for e in episodes)
    data_extra = {k: v for k, v in extra.items() if k != TRAINING_KEY}  # the same for every copy of the same data
    provenance = json.dumps(
        {"task": spec.name, "recipe": recipe.collector, "steps": n_steps, "seed": seed, **data_extra}, default=str
    )
    description = (
        f"{spec.name}: generated here by sb3_pnf with the D4RL recipe ({recipe.describe()}); {n_steps:,} steps in "
        f"{len(episodes):,} episodes. Provenance: {provenance}"
    )
    returns, scored_over = behaviour_returns(spec, [e.rewards for e in episodes])
    card = DatasetCard.from_episodes(
        dataset_id,
        spec,
        recipe.describe(),
        source,
        returns,
        n_steps,
        time.perf_counter() - started,
        command or f"sb3_pnf.data.store.collect({spec.name!r}, steps={steps}, seed={seed})",
        code_version(),
        {"seed": seed, **{k: v for k, v in extra.items() if k != "sac_run"}},
        scored_over,
    )
    write_minari_dataset(dataset_id, episodes, spec, env_spec, recipe.collector, description, card=card)
    if verbose >= 1:
        print(
            f"sb3_pnf: wrote {dataset_id!r} ({n_steps:,} steps, {len(episodes):,} episodes; behaviour score "
            f"{card.behaviour_line()}) to {Path(datasets_root(), dataset_id)}."
        )
    return dataset_id
