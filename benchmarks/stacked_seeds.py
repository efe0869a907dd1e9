"""What stacking the seeds of a study cell into one model would buy: the critic update per seed, S seeds at once.

    python benchmarks/stacked_seeds.py --out benchmarks/results/stacked-seeds.json

The critic update is the bulk of a COMBO gradient step at the study's sizes (BENCHMARKS.md, "The study's sizes"). Here
it is timed as it would run with S seeds stacked: one :class:`~sb3_pnf.common.layers.EnsembleLinear` stack of
2 S members (two critics per seed, 2 × 128 hidden, ReLU), each member its own batch of ``rows`` state-action pairs
(the ``rho_s="mix"`` critic batch: 128 + 3 × 4 × 128 = 1664 rows), forward, a squared loss, backward and one fused
Adam step over the stacked weights. The figure is milliseconds per seed; S = 1 is today's layout. One torch thread,
best of ``--rounds`` rounds of ``--steps`` updates each, S values alternated round by round so that load changes hit
all of them alike. Random data from a private generator; nothing is trained.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # `python benchmarks/stacked_seeds.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO_ROOT))

import torch as th  # noqa: E402
from torch import nn  # noqa: E402

from benchmarks.machine import cpu_model, git_commit, load_average  # noqa: E402
from sb3_pnf.common.layers import EnsembleLinear  # noqa: E402


def critic_stack(n_members: int, in_features: int, width: int) -> nn.Sequential:
    return nn.Sequential(
        EnsembleLinear(in_features, width, n_members),
        nn.ReLU(inplace=True),
        EnsembleLinear(width, width, n_members),
        nn.ReLU(inplace=True),
        EnsembleLinear(width, 1, n_members),
    )


def time_updates(n_seeds: int, rows: int, in_features: int, width: int, steps: int, generator: th.Generator) -> float:
    """Seconds per critic update of ``n_seeds`` stacked seeds (forward, loss, backward, Adam)."""
    net = critic_stack(2 * n_seeds, in_features, width)
    optimizer = th.optim.Adam(net.parameters(), lr=1e-3, fused=True)
    x = th.randn(2 * n_seeds, rows, in_features, generator=generator)
    target = th.randn(2 * n_seeds, rows, 1, generator=generator)
    for _ in range(3):  # warm-up: allocations, Adam's state
        loss = (net(x) - target).square().mean(dim=(1, 2)).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    start = time.perf_counter()
    for _ in range(steps):
        loss = (net(x) - target).square().mean(dim=(1, 2)).sum()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 5])
    parser.add_argument("--rows", type=int, default=1664, help="critic rows per seed (rho_s='mix' at the study's sizes)")
    parser.add_argument("--in-features", type=int, default=10, help="obs + action size (PointMaze: 8 + 2)")
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    th.set_num_threads(1)
    generator = th.Generator().manual_seed(0)
    samples: dict[int, list[float]] = {s: [] for s in args.seeds}
    load_before = load_average()
    for _ in range(args.rounds):
        for s in args.seeds:
            samples[s].append(time_updates(s, args.rows, args.in_features, args.width, args.steps, generator))
    best = {s: min(v) for s, v in samples.items()}
    base = best[min(args.seeds)] / min(args.seeds)
    print("| seeds stacked | ms per update (all seeds) | ms per seed | per-seed speed-up over one seed |")
    print("| --- | --- | --- | --- |")
    for s in args.seeds:
        print(f"| {s} | {best[s] * 1e3:.2f} | {best[s] * 1e3 / s:.2f} | {base / (best[s] / s):.2f} × |")
    meta = {"cpu": cpu_model(), "torch": th.__version__, "threads": 1, "commit": git_commit(),
            "load_average": [load_before, load_average()]}  # fmt: skip
    print(f"{meta['cpu']}; torch {th.__version__}, 1 thread; load average {meta['load_average']}")
    if args.out:
        result = {"args": vars(args), "best_s": best, "samples_s": samples, "machine": meta}
        Path(args.out).write_text(json.dumps(result, indent=1, default=str))


if __name__ == "__main__":
    main()
