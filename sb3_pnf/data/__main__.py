"""Command line for the datasets: ``python -m sb3_pnf.data {tasks,collect,info,refscores} ...``.

Examples::

    python -m sb3_pnf.data tasks
    python -m sb3_pnf.data collect pointmaze-umaze-v0                   # D4RL's 1 M steps
    python -m sb3_pnf.data collect pointmaze-umaze-v0 --steps 20000 --out umaze.hdf5
    python -m sb3_pnf.data collect walker2d-medium-replay-v0            # SAC to D4RL's medium level, then its replay
    python -m sb3_pnf.data collect walker2d-expert-v0 --expert Walker2d-v3.zip
    python -m sb3_pnf.data collect pen-expert-v0 --expert pen-v0.pickle
    python -m sb3_pnf.data info sb3_pnf/walker2d-medium-replay-v0       # the dataset card
    python -m sb3_pnf.data refscores walker2d-medium-v0 --expert Walker2d-v3.zip --write
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from sb3_pnf.common.errors import ConfigurationError, DatasetError
from sb3_pnf.common.io import quiet_when_output_closes, write_text_atomic
from sb3_pnf.data.card import DatasetCard
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.data.collectors.sac import LevelNotReachedError
from sb3_pnf.data.experts import ExpertError, load_expert
from sb3_pnf.data.loaders import load_minari, save_hdf5
from sb3_pnf.data.store import collect, dataset_id_for, local_dataset_exists, resolve_dataset_id
from sb3_pnf.envs import reference_scores
from sb3_pnf.envs.reference_table import REFERENCE_SCORES
from sb3_pnf.envs.tasks import TASKS, get_task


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
    collect.add_argument(
        "--sac-steps",
        type=_positive_int,
        help="cap on the SAC's steps for medium datasets (default 1e6; it stops at D4RL's level)",
    )
    collect.add_argument("--sac-eval-freq", type=_positive_int, default=10_000, help="SAC checkpoint period in steps")
    collect.add_argument("--expert", help="expert policy file for *-expert / *-medium-expert: an SB3 zip or a DAPG .pickle")
    collect.add_argument("--expert-sha256", help="the SHA-256 the expert file must have (refused before anything is made)")
    collect.add_argument("--demos", help="demonstration file to replay (pen: D4RL .hdf5 or DAPG .pickle)")
    collect.add_argument("--noise", type=float, help="maze action-noise σ (default 0.5)")
    collect.add_argument("--force", action="store_true", help="regenerate a dataset that already exists")
    collect.add_argument("--quiet", action="store_true", help="no messages or progress bars")

    info = sub.add_parser("info", help="show a generated dataset's card")
    info.add_argument("dataset", help="task name or local Minari dataset id")
    info.add_argument("--json", action="store_true", help="print the card as JSON")
    info.add_argument(
        "--export", metavar="DIR", help="also write the card as DIR/<name>.json and DIR/<name>.md, to commit (paths cut)"
    )
    info.add_argument(
        "--rescore", action="store_true", help="compute the card's behaviour score again from the data (current rule)"
    )

    ref = sub.add_parser("refscores", help="measure reference scores (random and expert policies) the D4RL way")
    ref.add_argument("tasks", nargs="*", help="tasks to measure (default: every env once)")
    ref.add_argument("--episodes", type=_positive_int, default=100, help="episodes per policy (default 100)")
    ref.add_argument("--seed", type=int, default=0, help="base seed: episode i is reset with seed + i")
    ref.add_argument("--expert", help="expert policy file (SB3 zip or DAPG .pickle) of non-maze tasks; mean actions")
    ref.add_argument("--write", action="store_true", help="merge the results into sb3_pnf/envs/reference_table.py")
    ref.add_argument("--check", action="store_true", help="re-measure the table's first episodes and compare")
    return parser


def _cmd_tasks() -> int:
    print(
        f"{'task':30s} {'env':18s} {'ref min':>10s} {'ref max':>10s}  {'local dataset':38s} {'behaviour score':24s} "
        "remote Minari id"
    )
    for spec in TASKS.values():
        lo_flag = "" if spec.ref_min_source == "measured" else "*"
        hi_flag = "" if spec.ref_max_source == "measured" else "*"
        local = dataset_id_for(spec)
        exists = local_dataset_exists(local)
        card = DatasetCard.read(Path(datasets_root(), local)) if exists else None
        behaviour = card.behaviour_line() if card else ("(no card)" if exists else "-")
        print(
            f"{spec.name:30s} {spec.env_id:18s} {spec.ref_min_score:10.2f}{lo_flag:1s}{spec.ref_max_score:10.2f}{hi_flag:1s} "
            f"{local + ('' if exists else ' (not generated)'):38s} {behaviour:24s} {spec.remote_minari_id or '-'}"
        )
    print("* D4RL's published reference (not measured for this env version). Behaviour score: the dataset card's mean")
    print("  normalised episode return ± s.e. (D4RL's references where D4RL published the dataset's figure, beside it).")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    dataset_id = dataset_id_for(args.dataset) if args.dataset in TASKS else args.dataset
    if not local_dataset_exists(dataset_id):
        dataset_id = resolve_dataset_id(dataset_id, verbose=0)  # explains how to get it
    folder = Path(datasets_root(), dataset_id)
    card = DatasetCard.read(folder)
    if card is None:
        print(f"{dataset_id}: no dataset card (made before cards, or not generated by sb3_pnf).")
        return 1
    if args.rescore:
        import minari

        rewards = [episode.rewards for episode in minari.load_dataset(dataset_id).iterate_episodes()]
        card = card.rescored(get_task(card.task), rewards)
        card.write(folder)
    print(card.to_json() if args.json else card.render())
    if args.export:
        Path(args.export).mkdir(parents=True, exist_ok=True)
        stem = Path(args.export, dataset_id.replace("/", "__"))
        committed = card.for_commit()
        write_text_atomic(stem.with_suffix(".json"), committed.to_json() + "\n")
        write_text_atomic(stem.with_suffix(".md"), committed.render() + "\n")
        print(f"sb3_pnf: wrote {stem}.json and {stem}.md")
    return 0


def _cmd_collect(args: argparse.Namespace, argv: Sequence[str]) -> int:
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
        sac_options={"eval_freq": args.sac_eval_freq},
        expert=args.expert,
        expert_sha256=args.expert_sha256,
        command="python -m sb3_pnf.data " + " ".join(shlex.quote(a) for a in argv),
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
    expert = None
    if args.expert is not None:
        from sb3_pnf.envs.factory import make_env

        names = args.tasks or []
        if len(names) != 1:
            raise ConfigurationError(
                "--expert needs exactly one task (the expert's env), e.g. `refscores walker2d-medium-v0`."
            )
        env = make_env(names[0])
        loaded = load_expert(args.expert, env)
        expert = (
            lambda obs: loaded.act(obs, False),
            f"{loaded.algorithm} expert {loaded.path.name} (sha256 {loaded.sha256[:12]}), mean actions",
        )
    table = reference_scores.measure(args.tasks, args.episodes, args.seed, expert)
    for name, entry in table.items():
        parts = [f"{name}:"]
        for which in ("random", "expert"):
            if which in entry:
                e = entry[which]
                parts.append(f"{which} {e['mean']:.2f} ± {e['std']:.2f} (n={e['n_episodes']})")
        print(" ".join(parts))
    if args.write:
        # absolute paths cut to their file names: the committed table names no machine's folders (the expert's
        # checksum in its entry says which file it was)
        words = [os.path.basename(a) if os.path.isabs(a) else a for a in argv]
        command = "python -m sb3_pnf.data " + " ".join(shlex.quote(a) for a in words)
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
            return _cmd_collect(args, argv)
        if args.command == "info":
            return _cmd_info(args)
        return _cmd_refscores(args, argv)
    except (DatasetError, ExpertError, ConfigurationError, LevelNotReachedError, KeyError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    with quiet_when_output_closes():
        sys.exit(main())
