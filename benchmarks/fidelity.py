"""The effect of the paper-code defaults on one maze dataset: bootstrap per member, uncertainty over the elites.

    python benchmarks/fidelity.py --out benchmarks/results/fidelity-cpu.json

1. Dynamics: the same ensemble fitted with ``bootstrap=True`` (each member on its own resample, the default) and
   ``bootstrap=False`` (every member on a shuffle of the same rows): holdout MSE / NLL and the members' spread
   (``max_deviation`` and ``ensemble_std`` over dataset states).
2. PnF's filter: a COMBOPnF model trained for ``--train-steps`` on the bootstrap ensemble, then
   ``perturb_and_filter`` on ``--batches`` start batches with ``uncertainty_members="all"`` and ``"elites"``:
   the band (``u_low``, ``u_high``), the acceptance rate and the mean distance moved, for PnF-Qgrad and PnF-Rand.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np
import torch as th

from sb3_pnf import COMBOPnF, EnsembleDynamics
from sb3_pnf.data.store import ensure_dataset
from sb3_pnf.envs.factory import make_env
from sb3_pnf.pnf import perturb_and_filter


def fit(dataset, bootstrap: bool, seed: int, max_epochs: int) -> tuple[EnsembleDynamics, dict]:
    th.manual_seed(seed)
    dynamics = EnsembleDynamics(dataset.obs_dim, dataset.act_dim, bootstrap=bootstrap, max_epochs=max_epochs, device="cpu")
    history = dynamics.fit(
        dataset.observations,
        dataset.actions,
        dataset.next_observations,
        dataset.rewards,
        generator=th.Generator().manual_seed(seed),
    )
    sample = dataset.observations[:5000], dataset.actions[:5000]
    with th.no_grad():
        spread = {kind: float(dynamics.uncertainty(*sample, kind=kind).mean()) for kind in ("max_deviation", "ensemble_std")}
    elites = dynamics.elites.tolist()
    final = history["final_holdout_mse"]
    return dynamics, {
        "epochs": history["epochs"],
        "holdout_mse_all": float(np.mean(final)),
        "holdout_mse_elites": float(np.mean([final[i] for i in elites])),
        "holdout_nll_last_epoch": float(history["holdout_nll"][-1]),
        "spread_on_data": spread,
        "fit_time_s": history["fit_time_s"],
    }


def filter_stats(model: COMBOPnF, members: str, perturbation: str, batches: int, n: int, seed: int) -> dict[str, float]:
    model.uncertainty_members = members
    generator = th.Generator().manual_seed(seed)
    rows = []
    for _ in range(batches):
        states = model.dataset.sample_observations(n)
        result = perturb_and_filter(
            states,
            n // 2,
            uncertainty_fn=model._uncertainty,
            q_value_fn=model.policy_q_value,
            n_steps=4 if perturbation == "qgrad" else 1,
            delta_max=0.001 if perturbation == "qgrad" else 0.1,
            perturbation=perturbation,
            space=model.perturbation_space,
            generator=generator,
        )
        rows.append(result.stats)
    keys = ("pnf/u_low", "pnf/u_high", "pnf/acceptance_rate", "pnf/mean_l2_distance", "pnf/shortfall")
    return {k.split("/")[1]: float(np.mean([r[k] for r in rows])) for k in keys}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="pointmaze-umaze-v0")
    parser.add_argument("--dataset-steps", type=int, default=100_000)
    parser.add_argument("--max-epochs", type=int, default=40)
    parser.add_argument("--train-steps", type=int, default=3000)
    parser.add_argument("--batches", type=int, default=5)
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(2)
    start = time.perf_counter()
    dataset_id = ensure_dataset(args.task, steps=args.dataset_steps, seed=0)
    env = make_env(args.task)
    model = COMBOPnF(
        "MlpPolicy",
        env,
        dataset=dataset_id,
        seed=args.seed,
        device="cpu",
        rollout_batch_size=10_000,
        policy_kwargs=dict(net_arch=[256, 256]),
        cql_n_actions=4,
        n_steps=4,
        delta_max=0.001,
    )
    results: dict = {"args": vars(args), "machine": f"{platform.processor()} {th.__version__}", "dynamics": {}}
    fitted = {}
    for bootstrap in (True, False):
        fitted[bootstrap], results["dynamics"][f"bootstrap={bootstrap}"] = fit(
            model.dataset, bootstrap, args.seed, args.max_epochs
        )
        print(f"bootstrap={bootstrap}: {results['dynamics'][f'bootstrap={bootstrap}']}")
    model.dynamics = fitted[True]
    model.learn(args.train_steps)
    results["filter"] = {
        f"{perturbation}/{members}": filter_stats(model, members, perturbation, args.batches, args.batch, args.seed)
        for perturbation in ("qgrad", "random")
        for members in ("all", "elites")
    }
    results["wall_s"] = time.perf_counter() - start
    print("| setting | u_low | u_high | acceptance rate | mean distance moved |")
    print("| --- | --- | --- | --- | --- |")
    for key, stats in results["filter"].items():
        print(
            f"| {key} | {stats['u_low']:.4f} | {stats['u_high']:.4f} | {stats['acceptance_rate']:.3f} | "
            f"{stats['mean_l2_distance']:.5f} |"
        )
    print("| bootstrap | epochs | holdout MSE (all / elites) | holdout NLL | spread: max_deviation / ensemble_std |")
    print("| --- | --- | --- | --- | --- |")
    for key, stats in results["dynamics"].items():
        spread = stats["spread_on_data"]
        print(
            f"| {key} | {stats['epochs']} | {stats['holdout_mse_all']:.5f} / {stats['holdout_mse_elites']:.5f} | "
            f"{stats['holdout_nll_last_epoch']:.3f} | {spread['max_deviation']:.5f} / {spread['ensemble_std']:.5f} |"
        )
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
