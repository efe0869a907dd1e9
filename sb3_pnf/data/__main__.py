"""Command line for the datasets: ``python -m sb3_pnf.data {tasks,collect,refscores} ...``.

Examples::

    python -m sb3_pnf.data tasks
    python -m sb3_pnf.data collect pointmaze-umaze-v0                   # D4RL's 1 M steps
    python -m sb3_pnf.data collect pointmaze-umaze-v0 --steps 20000 --out umaze.hdf5
    python -m sb3_pnf.data collect hopper-medium-v0 --sac-steps 1000000
    python -m sb3_pnf.data collect pen-human-v0 --demos pen-human-v1.hdf5
    python -m sb3_pnf.data refscores --episodes 100 --seed 0 --write    # regenerate the reference table
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from sb3_pnf.common.errors import DatasetError
from sb3_pnf.data.loaders import load_minari, save_hdf5
from sb3_pnf.data.store import collect, dataset_id_for, local_dataset_exists
from sb3_pnf.envs import reference_scores
from sb3_pnf.envs.reference_table import REFERENCE_SCORES
from sb3_pnf.envs.tasks import TASKS


def _positive_int(text: str) -> int:
    value = int(float(text))  # accept 1e6
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (exposed for the docs and tests)."""
    parser = argparse.ArgumentParser(prog="python -m sb3_pnf.data", description="sb3_pnf datasets: generate and inspect.")
    parser.add_argument("--root", help="Minari datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("tasks", help="list the tasks, their datasets and reference scores")

    collect = sub.add_parser("collect", help="generate a task's dataset with its D4RL recipe (a local Minari dataset)")
    collect.add_argument("task", help="task name, e.g. pointmaze-umaze-v0 (see `tasks`)")
    collect.add_argument("--steps", type=_positive_int, help="transitions to collect (default: D4RL's size for the task)")
    collect.add_argument("--seed", type=int, default=0, help="collection (and SAC training) seed")
    collect.add_argument(
        "--out",
        help="Minari dataset id to write (default: sb3_pnf/<task>[-n<steps>][-s<seed>]-v0); a path ending in .hdf5 "
        "also exports the dataset in D4RL's HDF5 layout there",
    )
    collect.add_argument("--sac-steps", type=_positive_int, help="SAC training steps for medium/expert datasets (default 1e6)")
    collect.add_argument("--sac-checkpoints", type=_positive_int, default=20, help="evaluated SAC checkpoints per run")
    collect.add_argument("--demos", help="demonstration file to replay (pen: D4RL .hdf5 or DAPG .pickle)")
    collect.add_argument("--noise", type=float, help="maze action-noise σ (default 0.5)")
    collect.add_argument("--force", action="store_true", help="regenerate a dataset that already exists")
    collect.add_argument("--quiet", action="store_true", help="no messages or progress bars")

    ref = sub.add_parser("refscores", help="measure reference scores (random and expert policies) the D4RL way")
    ref.add_argument("tasks", nargs="*", help="tasks to measure (default: every env once)")
    ref.add_argument("--episodes", type=_positive_int, default=100, help="episodes per policy (default 100)")
    ref.add_argument("--seed", type=int, default=0, help="base seed: episode i is reset with seed + i")
    ref.add_argument("--expert-model", help="SB3 SAC model to use as the expert of non-maze tasks")
    ref.add_argument("--write", action="store_true", help="merge the results into sb3_pnf/envs/reference_table.py")
    ref.add_argument("--check", action="store_true", help="re-measure the table's first episodes and compare")
    return parser


def _cmd_tasks() -> int:
    print(f"{'task':30s} {'env':24s} {'ref min':>10s} {'ref max':>10s}  {'local dataset':36s} remote Minari id")
    for spec in TASKS.values():
        lo_flag = "" if spec.ref_min_source == "measured" else "*"
        hi_flag = "" if spec.ref_max_source == "measured" else "*"
        local = dataset_id_for(spec)
        status = "" if local_dataset_exists(local) else " (not generated)"
        print(
            f"{spec.name:30s} {spec.env_id:24s} {spec.ref_min_score:10.2f}{lo_flag:1s}{spec.ref_max_score:10.2f}{hi_flag:1s} "
            f"{local + status:36s} {spec.remote_minari_id or '-'}"
        )
    print("* D4RL's published reference (not measured for this env version).")
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    out = args.out
    export = None
    if out is not None and Path(out).suffix in (".hdf5", ".h5"):
        export, out = Path(out), None
    dataset_id = collect(
        args.task,
        steps=args.steps,
        seed=args.seed,
        sac_steps=args.sac_steps,
        demos=args.demos,
        noise=args.noise,
        dataset_id=out,
        overwrite=args.force,
        verbose=0 if args.quiet else 1,
        sac_options={"n_checkpoints": args.sac_checkpoints},
    )
    if export is not None:
        save_hdf5(load_minari(dataset_id), export)
        if not args.quiet:
            print(f"sb3_pnf: exported {dataset_id!r} in D4RL's HDF5 layout to {export}.")
    print(dataset_id)
    return 0


def _cmd_refscores(args: argparse.Namespace, argv: Sequence[str]) -> int:
    if args.check:
        for name in args.tasks or list(REFERENCE_SCORES):
            reference_scores.check_against_table(name, n_episodes=args.episodes)
            print(f"{name}: first {args.episodes} episodes reproduce the table.")
        return 0
    table = reference_scores.measure(args.tasks, args.episodes, args.seed, args.expert_model)
    for name, entry in table.items():
        parts = [f"{name}:"]
        for which in ("random", "expert"):
            if which in entry:
                e = entry[which]
                parts.append(f"{which} {e['mean']:.2f} ± {e['std']:.2f} (n={e['n_episodes']})")
        print(" ".join(parts))
    if args.write:
        command = "python -m sb3_pnf.data " + " ".join(shlex.quote(a) for a in argv)
        path = reference_scores.write_table(table, command=command)
        print(f"sb3_pnf: wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    if args.root:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(args.root)
    try:
        if args.command == "tasks":
            return _cmd_tasks()
        if args.command == "collect":
            return _cmd_collect(args)
        return _cmd_refscores(args, argv)
    except (DatasetError, KeyError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
