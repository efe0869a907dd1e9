"""
A recorded run's model evaluated again, on as many episodes as asked: how noisy its final evaluation was.

The env is the one the zoo evaluates a task of ours on (``n_eval_envs`` copies, ``eval_env_kwargs`` else
``env_kwargs``, seeded from the run's seed) and the model runs on the run's device, so the first episodes are those
of the final evaluation; a run whose config wraps or normalises its envs is refused.

A run's final score (``final_evaluation.json``) is the mean over its ``--eval-episodes`` episodes, from an evaluation
env seeded with the run's seed, so it always sees the same first episodes (goals, start states). On a task with
heavy-tailed returns (the Adroit pen: a success scores tens of times a miss) 20 episodes can put one policy anywhere
from 6 to 50 normalised. :func:`reevaluate_run` evaluates the same model on more episodes from the same seed (its
first ``n`` episodes are those of the final evaluation) and, with ``block``, gives each consecutive block's score,
the spread an evaluation of that size has.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_pnf.analysis.runs import Run
from sb3_pnf.analysis.studies import load_model
from sb3_pnf.common.stats import mean_stderr
from sb3_pnf.envs.factory import register_task_envs
from sb3_pnf.training.evaluation import evaluate_normalized


def check_blocks(episodes: int, block: int | None) -> None:
    """Refuse an evaluation size the blocks cannot split, before any model is loaded."""
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}.")
    if block is not None and (block < 1 or episodes % block):
        raise ValueError(
            f"block must split the episodes into whole blocks, got episodes {episodes} and block {block}: pass a "
            f"block of at least 1 that divides {episodes} (e.g. --episodes 200 --block 20)."
        )


#: Zoo settings under which an evaluation env is not the plain one this module makes (its episodes would differ).
UNSUPPORTED_SETTINGS = ("normalize", "env_wrapper", "frame_stack", "vec_env_wrapper")


def _eval_env(run: Run, seed: int) -> DummyVecEnv:
    """
    The run's evaluation env as the zoo makes it for a task of ours: its ``n_eval_envs`` Monitor-wrapped copies with
    its ``eval_env_kwargs`` (else ``env_kwargs``, as the zoo picks), seeded ``seed``, ``seed + 1``, ...

    :raises ValueError: the run's config wraps or normalises its envs (:data:`UNSUPPORTED_SETTINGS`)
    """
    wrapped = [key for key in UNSUPPORTED_SETTINGS if run.hyperparams.get(key)]
    if wrapped:
        raise ValueError(
            f"{run.path} was trained with {', '.join(wrapped)} in its config: its evaluation env is not the plain task "
            "env this command makes, so its episodes would differ. Evaluate it with the zoo's enjoy script instead."
        )
    register_task_envs()
    args = run.args
    kwargs = dict(args.get("eval_env_kwargs") or args.get("env_kwargs") or {})  # the zoo's choice: eval's, if any
    env_id = run.env
    vec = DummyVecEnv([lambda: Monitor(gym.make(env_id, **kwargs))] * max(1, int(args.get("n_eval_envs") or 1)))
    vec.seed(seed)
    return vec


def reevaluate_run(
    run: Run | str, episodes: int = 100, block: int | None = None, seed: int | None = None, best: bool = False
) -> dict[str, Any]:
    """
    Evaluate a run's model (deterministic actions, as its evaluations) on ``episodes`` episodes.

    :param run: a run folder (``logs/ALGO/ENV_N/``) or its :class:`~sb3_pnf.analysis.runs.Run`
    :param episodes: how many episodes
    :param block: also the score of each consecutive block of this many episodes (must divide ``episodes``)
    :param seed: the evaluation env's seed (default: the run's, so the first episodes are its final evaluation's)
    :param best: the best model (``best_model.zip``) instead of the final one
    :return: what :func:`~sb3_pnf.training.evaluation.evaluate_normalized` returns, with ``run``, ``model``, ``seed``
        and, with ``block``, ``blocks`` (each block's mean normalised score, else mean return), ``block_sd`` (their
        standard deviation) and ``block_se`` (the mean of the blocks' own standard errors)
    """
    check_blocks(episodes, block)
    run = run if isinstance(run, Run) else Run(run)
    seed = int(run.args.get("seed", 0)) if seed is None else int(seed)
    path = run.model_path(best=best)
    model = load_model(path, device=str(run.args.get("device") or "auto"))  # its device: the same actions
    env = _eval_env(run, seed)
    try:
        result = evaluate_normalized(model, env, n_eval_episodes=episodes, deterministic=True, task=run.env)
    finally:
        env.close()
    result.update(run=str(run.path), model=str(path), seed=seed)
    if block is not None:
        values = np.asarray(result["normalized_scores"] or result["returns"], dtype=np.float64).reshape(-1, block)
        stats = [mean_stderr(b) for b in values]
        result["blocks"] = [m for m, _ in stats]
        # one block has no spread to measure
        result["block_sd"] = float(np.std(result["blocks"], ddof=1)) if len(stats) > 1 else float("nan")
        result["block_se"] = float(np.mean([se for _, se in stats]))
    return result


def reevaluation_lines(result: dict[str, Any]) -> list[str]:
    """The result of :func:`reevaluate_run` in words: the score over every episode, then each block's."""
    scored = result["normalized_score_mean"] is not None
    mean = result["normalized_score_mean"] if scored else result["return_mean"]
    se = result["normalized_score_stderr"] if scored else result["return_stderr"]
    what = "normalised score" if scored else "mean return"
    lines = [
        f"{result['model']}: {what} {mean:.1f} ± {se:.1f} (s.e.) over {result['n_episodes']} episodes from evaluation "
        f"seed {result['seed']} (mean return {result['return_mean']:.1f})."
    ]
    if "blocks" in result and len(result["blocks"]) > 1:
        n = result["n_episodes"] // len(result["blocks"])
        listed = ", ".join(f"{b:.1f}" for b in result["blocks"])
        lines.append(
            f"Blocks of {n} episodes, in order: {listed}. Their standard deviation, {result['block_sd']:.1f}, is the "
            f"spread of a {n}-episode evaluation of this policy (the blocks' own standard errors average "
            f"{result['block_se']:.1f})."
        )
    return lines
