"""Learning curves of a short COMBO run in fp32 and in bf16 (the opt-in bfloat16 autocast), same seed and data.

    python benchmarks/precision_curves.py --out benchmarks/results/precision-curves.json

Reacher-v5 with 10 000 uniform-random transitions, small networks, evaluation every 500 gradient steps. Prints a
table of mean evaluation return and average dataset Q-value per precision.
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_pnf import COMBO
from sb3_pnf.data.collectors.episodes import collect_transitions


def run(precision: str, data: dict[str, np.ndarray], steps: int, eval_every: int, seed: int) -> dict[str, list[float]]:
    model = COMBO(
        "MlpPolicy", "Reacher-v5", dataset=data, precision=precision, gamma=0.9, learning_rate=1e-3,
        actor_learning_rate=1e-3, cql_weight=0.5, batch_size=128, rollout_batch_size=1000, rollout_freq=250,
        rollout_length=3, dynamics_kwargs=dict(hidden_sizes=(64, 64), weight_decays=(0.0, 0.0, 0.0), n_members=4, n_elites=3),
        dynamics_max_epochs=5, policy_kwargs=dict(net_arch=[64, 64]), seed=seed,
    )
    eval_env = gym.make("Reacher-v5")
    curve: dict[str, list[float]] = {"steps": [], "return": [], "dataset_q": []}
    start = time.perf_counter()
    while model.num_timesteps < steps:
        model.learn(eval_every, reset_num_timesteps=model.num_timesteps == 0)
        mean_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=10)
        with th.no_grad():
            q = model.critic.q_values(model.dataset.observations[:5000], model.dataset.actions[:5000]).mean()
        curve["steps"].append(model.num_timesteps)
        curve["return"].append(float(mean_return))
        curve["dataset_q"].append(float(q))
    curve["wall_s"] = [time.perf_counter() - start]
    return curve


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None, help="write the curves here (JSON)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--eval-every", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    data = collect_transitions("Reacher-v5", 10_000, seed=args.seed)
    curves = {p: run(p, data, args.steps, args.eval_every, args.seed) for p in ("fp32", "bf16")}
    print("| steps | fp32 return | bf16 return | fp32 dataset Q | bf16 dataset Q |")
    print("| --- | --- | --- | --- | --- |")
    for i, step in enumerate(curves["fp32"]["steps"]):
        f, b = curves["fp32"], curves["bf16"]
        print(f"| {step} | {f['return'][i]:.1f} | {b['return'][i]:.1f} | {f['dataset_q'][i]:.2f} | {b['dataset_q'][i]:.2f} |")
    print(f"wall time: fp32 {curves['fp32']['wall_s'][0]:.0f} s, bf16 {curves['bf16']['wall_s'][0]:.0f} s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"args": vars(args), "torch_version": th.__version__, "curves": curves}, f, indent=2)


if __name__ == "__main__":
    main()
