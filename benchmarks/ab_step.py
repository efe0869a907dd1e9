#!/usr/bin/env python
"""
Before / after: the gradient-step rate of an earlier commit against this checkout, alternated in one process.

    python benchmarks/ab_step.py --baseline HEAD --out benchmarks/results/ab-step.json

The baseline's ``sb3_pnf`` is extracted with ``git archive`` into a temporary folder under another package name
(``sb3_pnf_baseline``) and imported next to this checkout's, so both run in the same process on the same data: the
models are trained round by round in turn (A, B, A, B, ...) and the best round of each is reported, so that a change of
the machine's load (other processes on the cores) hits both alike. Sizes: ``benchmarks/run.py``'s study configuration
(``studies/cpu.yml``: 2 x 128 networks, batch 128, ``cql_n_actions`` 4, one torch thread), both ``rho_s``, on
PointMaze- and Walker2d-shaped random data. The dynamics are left unfitted: the gradient step does not depend on them.

``--part pnf`` times PnF's start-state augmentation instead (``COMBOPnF._rollout_start_states``: perturb and filter on
the study's 5000 start states, n_steps 4, f_aug 0.5), alternated the same way; it reports seconds per call::

    python benchmarks/ab_step.py --part pnf --baseline HEAD --out benchmarks/results/ab-pnf.json
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

import torch as th  # noqa: E402

from benchmarks import run as bench  # noqa: E402

BASELINE_PACKAGE = "sb3_pnf_baseline"


def extract_baseline(ref: str, folder: Path) -> str:
    """``git archive`` the package at ``ref`` into ``folder`` as :data:`BASELINE_PACKAGE`; returns the commit."""
    commit = subprocess.run(
        ["git", "rev-parse", ref], cwd=REPO_ROOT, capture_output=True, text=True, check=True
    ).stdout.strip()
    archive = folder / "baseline.tar"
    subprocess.run(["git", "archive", "--output", str(archive), commit, "sb3_pnf"], cwd=REPO_ROOT, check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(folder, filter="data")
    (folder / "sb3_pnf").rename(folder / BASELINE_PACKAGE)
    pattern = re.compile(r"\bsb3_pnf\b")
    for path in (folder / BASELINE_PACKAGE).rglob("*.py"):
        path.write_text(pattern.sub(BASELINE_PACKAGE, path.read_text()))
    return commit


def build(
    package: str, cfg: bench.StudyConfig, shape: bench.StudyShape, data: dict, rho_s: str, pnf: bool = False
) -> Any:
    """A COMBO (COMBOPnF) of ``package`` at the study's sizes, its rollout buffer filled by one (unfitted) rollout."""
    from stable_baselines3.common.logger import configure

    from sb3_pnf.envs.factory import make_env

    module = importlib.import_module(package)
    pnf_kwargs = {"n_steps": cfg.pnf_n_steps, "f_aug": cfg.pnf_f_aug, "delta_max": 0.5} if pnf else {}
    model = (module.COMBOPnF if pnf else module.COMBO)(
        "MlpPolicy",
        make_env(shape.env_id),
        dataset=data,
        batch_size=cfg.batch_size,
        learning_rate=cfg.learning_rate,
        actor_learning_rate=cfg.actor_learning_rate,
        cql_weight=cfg.cql_weight,
        cql_n_actions=cfg.cql_n_actions,
        real_ratio=cfg.real_ratio,
        rho_s=rho_s,
        rollout_batch_size=cfg.rollout_batch_size,
        policy_kwargs={"net_arch": list(cfg.net_arch)},
        dynamics_kwargs={"hidden_sizes": list(cfg.dynamics_hidden), "weight_decays": list(cfg.dynamics_weight_decays)},
        device="cpu",
        seed=0,
        **pnf_kwargs,
    )
    model.set_logger(configure(None, []))
    model.rollout()
    return model


def alternate_pnf_times(models: dict[str, Any], cfg: bench.StudyConfig, rounds: int) -> dict[str, dict[str, Any]]:
    """Seconds per PnF augmentation of ``cfg.rollout_batch_size`` start states, round by round in turn (best round)."""
    for model in models.values():
        model._rollout_start_states(cfg.rollout_batch_size)  # warm-up
    wall: dict[str, list[float]] = {k: [] for k in models}
    cpu: dict[str, list[float]] = {k: [] for k in models}
    for _ in range(rounds):
        for key, model in models.items():
            start, start_cpu = time.perf_counter(), time.thread_time()
            model._rollout_start_states(cfg.rollout_batch_size)
            wall[key].append(time.perf_counter() - start)
            cpu[key].append(time.thread_time() - start_cpu)
    return {
        key: {
            "s_per_call": min(wall[key]),
            "cpu_s_per_call": min(cpu[key]),
            "s_per_call_rounds": [round(r, 4) for r in wall[key]],
            "candidates_filtered": models[key]._pnf_stats.get("pnf/candidates"),
        }
        for key in models
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", default="HEAD", help="git ref of the 'before' code (default HEAD)")
    parser.add_argument("--out", type=Path, help="write the results here (JSON)")
    parser.add_argument("--rounds", type=int, default=10, help="alternated rounds per model (default 10)")
    parser.add_argument("--steps", type=int, default=100, help="gradient steps per round (default 100)")
    parser.add_argument("--shapes", default="pointmaze,walker2d", help="comma-separated study shapes")
    parser.add_argument("--rho-s", default="model,mix", help="comma-separated rho_s values")
    parser.add_argument("--part", choices=("step", "pnf"), default="step",
                        help="step: gradient steps (default); pnf: PnF's start-state augmentation")  # fmt: skip
    args = parser.parse_args(argv)
    if args.part == "pnf":
        args.rho_s = "mix"  # the augmentation does not depend on it
    cfg = dataclasses.replace(bench.STUDY, step_rounds=args.rounds, step_chunk=args.steps)
    th.set_num_threads(cfg.threads)
    shapes = [s for s in cfg.shapes if s.name in args.shapes.split(",")]
    meta = bench.metadata(th.device("cpu"))
    meta["load_average_start"] = bench.load_average()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as folder:
        commit = extract_baseline(args.baseline, Path(folder))
        sys.path.insert(0, folder)
        for shape in shapes:
            data = bench.synthetic_dataset(cfg.dataset_size, shape.obs_dim, shape.act_dim)
            for rho_s in args.rho_s.split(","):
                what = "PnF augmentation" if args.part == "pnf" else f"{args.steps} steps"
                bench.log(f"{shape.name}, rho_s={rho_s}: {args.rounds} alternated rounds x {what}")
                pnf = args.part == "pnf"
                models = {
                    "before": build(BASELINE_PACKAGE, cfg, shape, data, rho_s, pnf),
                    "after": build("sb3_pnf", cfg, shape, data, rho_s, pnf),
                }
                if pnf:
                    rates = alternate_pnf_times(models, cfg, args.rounds)
                    rates["speedup"] = rates["before"]["s_per_call"] / rates["after"]["s_per_call"]
                    rates["speedup_cpu"] = rates["before"]["cpu_s_per_call"] / rates["after"]["cpu_s_per_call"]
                else:
                    rates = bench.alternate_step_rates(models, cfg, th.device("cpu"))
                    rates["speedup"] = rates["after"]["steps_per_s"] / rates["before"]["steps_per_s"]
                    rates["speedup_cpu"] = rates["after"]["steps_per_cpu_s"] / rates["before"]["steps_per_cpu_s"]
                results[f"{shape.name}/{rho_s}"] = rates
    meta["load_average_end"] = bench.load_average()
    unit, field = ("s per augmentation", "s_per_call") if args.part == "pnf" else ("steps/s", "steps_per_s")
    print(f"| shape / rho_s | before ({commit[:7]}) {unit} | after {unit} | speed-up | same, CPU time |")
    print("| --- | --- | --- | --- | --- |")
    for key, r in results.items():
        print(
            f"| {key} | {r['before'][field]:.3g} | {r['after'][field]:.3g} | {r['speedup']:.2f} | "
            f"{r['speedup_cpu']:.2f} |"
        )
    print(f"\n{meta['cpu']}, 1 torch thread, load average {meta['load_average_start']} -> {meta['load_average_end']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        payload = {"part": args.part, "baseline": commit, "after": bench.git_commit(), "results": results,
                   "metadata": meta}  # fmt: skip
        args.out.write_text(json.dumps(payload, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
