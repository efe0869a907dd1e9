"""What a PointMaze policy does at the goal, and what its dataset shows there: why a score stops where it does.

    python benchmarks/goal_behaviour.py --task pointmaze-umaze-v0 --dataset DATASET MODEL.zip [MODEL.zip ...] \
        --out benchmarks/results/goal-behaviour.json

The normalised score of a maze counts the steps the ball spends inside the goal radius (D4RL's sparse reward), so
a policy that reaches the goal fast but swings through it scores far below one that stops there. For each model
(deterministic actions, ``--episodes`` episodes of the task's evaluation env, seeds 1000, 1001, ...) this reports
the step of the first arrival, the share of the later steps spent inside the goal and the ball's speed while inside;
then, with the ball put on the goal at rest (``--episodes`` goals): the share of 100 steps the policy keeps it
inside, the critic's Q(s, π(s)) there and the reward the model's elites predict there (mean, zero action) against
the env's 1 (sparse), all averaged over the goals.
For the dataset (any source COMBO takes: a task name, a Minari id, a path) it reports the share of rewarded
transitions and the ball's speed on them: D4RL's Maze2D recipe draws a new goal at each arrival, so its data
shows arrivals, never a ball held at the goal.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # `python benchmarks/goal_behaviour.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO))

from benchmarks.machine import cpu_model, git_commit  # noqa: E402
from sb3_pnf.analysis.studies import load_model  # noqa: E402
from sb3_pnf.data.dataset import read_dataset_arrays  # noqa: E402
from sb3_pnf.envs.factory import make_env  # noqa: E402


def ball_velocity(flat_obs: np.ndarray, dict_space: spaces.Dict) -> np.ndarray:
    """The ball's (vx, vy) of flattened PointMaze observations ``(n, obs_dim)``: the last two of ``observation``."""
    start = 0
    for key, space in dict_space.spaces.items():  # the flattening order of FlattenObservation
        size = spaces.flatdim(space)
        if key == "observation":
            return flat_obs[:, start + size - 2 : start + size]
        start += size
    raise ValueError("the observation space has no 'observation' key: not a PointMaze env")


def dataset_behaviour(source: str, dict_space: spaces.Dict) -> dict:
    arrays = read_dataset_arrays(source)
    rewarded = arrays["rewards"].reshape(-1) > 0
    speed = np.linalg.norm(ball_velocity(arrays["next_observations"], dict_space), axis=1)
    return {
        "source": source,
        "transitions": int(rewarded.size),
        "rewarded_share": float(rewarded.mean()),
        "speed_when_rewarded": float(speed[rewarded].mean()) if rewarded.any() else None,
        "speed_overall": float(speed.mean()),
    }


def policy_behaviour(path: str, task: str, episodes: int) -> dict:
    model = load_model(path, device="cpu")
    env = make_env(task)
    dict_space = env.unwrapped.observation_space
    firsts, shares, speeds, returns = [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        rewards, observations, done = [], [], False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            rewards.append(reward)
            observations.append(obs)
            done = terminated or truncated
        rewards = np.asarray(rewards) > 0
        speed = np.linalg.norm(ball_velocity(np.asarray(observations), dict_space), axis=1)
        returns.append(float(rewards.sum()))
        if rewards.any():
            first = int(np.argmax(rewards))
            firsts.append(first)
            shares.append(float(rewards[first:].mean()))
            speeds.append(float(speed[first:][rewards[first:]].mean()))
    at_rest = _on_the_goal_at_rest(model, env, episodes)
    return {
        "model": path,
        "reward_fn": getattr(model, "reward_fn", None),
        **at_rest,
        "episodes": episodes,
        "arrived": len(firsts),
        "return_mean": float(np.mean(returns)),
        "first_arrival_step_median": float(np.median(firsts)) if firsts else None,
        "share_in_goal_after_arrival": float(np.mean(shares)) if shares else None,
        "speed_in_goal": float(np.mean(speeds)) if speeds else None,
    }


def _on_the_goal_at_rest(model, env, episodes: int) -> dict:
    """
    The ball put on the goal at rest (the goal of the reset with seed 2000 + episode: PointMaze draws it within its
    cell): the share of 100 steps the policy keeps it inside, Q(s, pi(s)) there and the elites' learned reward there.
    """
    held, qs, learned = [], [], []
    for episode in range(episodes):
        env.reset(seed=2000 + episode)
        maze = env.unwrapped
        maze.point_env.set_state(np.asarray(maze.goal, dtype=np.float64), np.zeros(2))
        obs, *_ = env.step(np.zeros(2))  # the observation of the ball on the goal (one step of no force)
        state = th.as_tensor(obs[None], dtype=th.float32, device=model.device)
        with th.no_grad():
            qs.append(float(model.policy_q_value(state)[0]))
            mean, _ = model.dynamics.predict(state, th.zeros(1, 2, device=model.device))
            learned.append(float(mean[model.dynamics.elites, 0, -1].mean()))
        inside = []
        for _ in range(100):
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, *_ = env.step(action)
            inside.append(reward > 0)
        held.append(float(np.mean(inside)))
    return {
        "held_from_rest_share": float(np.mean(held)),
        "q_on_goal_at_rest": float(np.mean(qs)),
        "learned_reward_on_goal_at_rest": float(np.mean(learned)),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("models", nargs="+", help="saved COMBO / COMBOPnF models (.zip)")
    parser.add_argument("--task", default="pointmaze-umaze-v0", help="a PointMaze task of sb3_pnf.envs")
    parser.add_argument("--dataset", help="the models' dataset (task name, Minari id or path): its arrivals")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    missing = [m for m in args.models if not Path(m).is_file()]
    if missing:
        parser.error(f"no model file at {', '.join(missing)}: pass the .zip of a trained run")
    dict_space = make_env(args.task).unwrapped.observation_space
    if not isinstance(dict_space, spaces.Dict):
        parser.error(f"{args.task} is not a goal-conditioned maze (its observations are not a Dict)")
    result = {
        "task": args.task,
        "cpu": cpu_model(),
        "commit": git_commit(),
        "dataset": dataset_behaviour(args.dataset, dict_space) if args.dataset else None,
        "policies": [policy_behaviour(m, args.task, args.episodes) for m in args.models],
    }
    if result["dataset"]:
        d = result["dataset"]
        print(
            f"dataset {d['source']}: {d['rewarded_share']:.1%} of {d['transitions']} transitions rewarded; ball speed "
            f"{d['speed_when_rewarded']:.2f} on them, {d['speed_overall']:.2f} overall"
        )
    for p in result["policies"]:
        if not p["arrived"]:
            print(f"{p['model']}: never reached the goal in {p['episodes']} episodes")
            continue
        print(
            f"{p['model']}: arrived in {p['arrived']}/{p['episodes']} episodes (median step "
            f"{p['first_arrival_step_median']}), inside the goal for {p['share_in_goal_after_arrival']:.0%} of the "
            f"later steps at speed {p['speed_in_goal']:.2f}; return {p['return_mean']:.1f}"
        )
        print(
            f"  on the goal at rest: kept there {p['held_from_rest_share']:.0%} of 100 steps; Q(s, pi(s)) "
            f"{p['q_on_goal_at_rest']:.2f}; the model's learned reward there {p['learned_reward_on_goal_at_rest']:.3f} "
            f"(reward_fn: {p['reward_fn']})"
        )
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
