"""
``python -m sb3_pnf.study``: the paper's experiments as one resumable command.

    python -m sb3_pnf.study run studies/cpu.yml --out results/cpu-v3         # run / continue every run
    python -m sb3_pnf.study run studies/paper.yml --dry-run                  # the runs and an estimated wall time
    python -m sb3_pnf.study run studies/paper.yml --address auto             # on a cluster started with `ray start`
    ray job submit -- python -m sb3_pnf.study run studies/paper.yml --address auto --storage s3://BUCKET/paper
    python -m sb3_pnf.study status results/cpu-v3                            # runs, input jobs, tuning, pace
    python -m sb3_pnf.study report results/cpu-v3 --pilot results/pilot-v3   # RESULTS.md + figures, pilot's gate
    python -m sb3_pnf.study reproduce results/cpu-v3 TASK/VARIANT/seed0      # train a finished run again, compare
    python -m sb3_pnf.study reevaluate results/cpu-v3 --episodes 200         # final models on more episodes
    python -m sb3_pnf.study keep results/cpu-v3                              # record what needs the models, events
    python -m sb3_pnf.study convergence results/pilot-v3 --cap 500000        # the pilot's budget per task
"""

from __future__ import annotations

import argparse
import shlex
import signal
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.io import quiet_when_output_closes
from sb3_pnf.study.convergence import write_verdicts
from sb3_pnf.study.estimate import RateEstimate, estimate_study, measure_runs, slowest_choices
from sb3_pnf.study.estimate_check import check_estimate, save_estimate
from sb3_pnf.study.folder import open_folder
from sb3_pnf.study.progress import duration_text
from sb3_pnf.study.reevaluation import reevaluate_study
from sb3_pnf.study.report import read_pilots, write_report
from sb3_pnf.study.report.keep import keep_records
from sb3_pnf.study.reproduce import describe, reproduce_run
from sb3_pnf.study.runner import StudyStopped, run_study
from sb3_pnf.study.spec import RunSpec, check_dataset_cards, check_tuning_seeds, first_choices, load_study
from sb3_pnf.study.status import status_lines
from sb3_pnf.study.storage import pull


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sb3_pnf.study", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run (or continue) a study")
    run.add_argument("study", help="the study file (e.g. studies/cpu.yml)")
    run.add_argument("--out", help="study folder (default: results/STUDY_NAME)")
    run.add_argument("--address", help="Ray cluster: auto or HOST:PORT (default: Ray on this machine)")
    run.add_argument("--num-cpus", type=int, help="CPUs of the local Ray (default: this machine's)")
    run.add_argument("--dry-run", action="store_true", help="print the runs and an estimated wall time; run nothing")
    run.add_argument(
        "--save-estimate",
        metavar="FILE",
        help="with --dry-run: keep the estimate (per run and fit) in FILE, for `check-estimate` once the study runs",
    )
    run.add_argument(
        "--storage",
        metavar="PATH_OR_URI",
        help="where the study folder lives: a folder every node reaches or an object-store URI (s3://BUCKET/PREFIX); "
        "default: --out, made absolute",
    )
    run.add_argument(
        "--sync-every", type=float, default=10.0, metavar="S", help="seconds between a job's uploads to the storage"
    )
    run.add_argument(
        "--force",
        action="store_true",
        help="reuse a folder made by a different study file; run again the runs whose definition changed; start a study "
        "whose estimated wall time exceeds its budget.max_wall_hours",
    )
    run.add_argument(
        "--accept-new-inputs",
        action="store_true",
        help="go on when a dataset or dynamics model made again (e.g. on a new machine) differs from the study's first "
        "one (default: its runs are skipped, naming both fingerprints)",
    )
    run.add_argument("--tasks", nargs="+", metavar="TASK", help="run only these tasks of the study (the rest stays pending)")
    run.add_argument("--variants", nargs="+", metavar="VARIANT", help="run only these variants of the study")
    status = sub.add_parser("status", help="what is done, running, lost, failed and left in a study folder")
    status.add_argument("dir", help="the study folder or its storage URI")
    status.add_argument("--done", action="store_true", help="also list every finished run with its final score and dataset Q")
    report = sub.add_parser("report", help="write DIR/RESULTS.md and its figures")
    report.add_argument("dir", help="the study folder, or its storage URI (s3://..., copied to --local first)")
    report.add_argument(
        "--local", metavar="DIR", help="with a storage URI: the local folder it is copied to and the report written in"
    )
    report.add_argument(
        "--no-nn",
        action="store_true",
        help="skip the nearest-neighbour histograms and measuring question 4's distances (they load models)",
    )
    report.add_argument(
        "--filter-response", action="store_true", help="probe PnF's filter against the step size (one model per task)"
    )
    report.add_argument("--reps", type=int, default=2000, help="bootstrap repetitions (default 2000)")
    report.add_argument(
        "--baseline",
        metavar="NAME",
        help="the variant every other one is compared with (default COMBO, or the study's first variant without one)",
    )
    report.add_argument(
        "--pilot",
        action="append",
        metavar="DIR",
        help="a convergence pilot folder (its convergence.json, from `convergence DIR --cap N`): the questions count a "
        "comparison of final scores / dataset Q only on tasks whose pilot curve of it had settled, and show the rest "
        "as descriptive; repeat for several pilots (a later one adds tasks, or replaces an earlier one's verdict)",
    )
    convergence = sub.add_parser(
        "convergence", help="the convergence rule's budget per task of a pilot folder: CONVERGENCE.md and its figure"
    )
    convergence.add_argument("dir", help="the pilot's study folder")
    convergence.add_argument("--cap", type=int, help="the most gradient steps the study can afford")
    convergence.add_argument("--tail", type=float, default=0.2, help="the window, as a fraction of the budget (0.2)")
    convergence.add_argument("--q-tolerance", type=float, default=0.05, help="relative dataset-Q move allowed (0.05)")
    check = sub.add_parser("check-estimate", help="a saved --dry-run estimate beside the wall times the study folder measured")
    check.add_argument("dir", help="the study folder")
    check.add_argument("estimate", help="the file written by `run STUDY --dry-run --save-estimate FILE`")
    reproduce = sub.add_parser(
        "reproduce",
        help="train a finished run again (its definition, the stored dataset and dynamics) and compare its records",
    )
    reproduce.add_argument("dir", help="the study folder (local)")
    reproduce.add_argument("run", help="the run: its id as RESULTS.csv lists it (TASK/VARIANT/seedN) or its name")
    reproduce.add_argument("--work", metavar="DIR", help="the folder to train in (default: a new temporary folder)")
    reproduce.add_argument(
        "--keep-model",
        action="store_true",
        help="when the training is the same, put the reproduced model into the run's folder (models are not "
        "committed; the report's filter-response and nearest-neighbour analyses need one)",
    )
    reproduce.add_argument(
        "--make-inputs",
        action="store_true",
        help="first make the run's dataset and dynamics fit where the folder lacks them (e.g. on a new machine), as the "
        "study's jobs make them; one that comes out different from the recorded one is refused",
    )
    reevaluate = sub.add_parser(
        "reevaluate",
        help="evaluate every finished evaluation run's final model again on more episodes (its own evaluation seed), "
        "for the report's comparison with less evaluation noise",
    )
    reevaluate.add_argument("dir", help="the study folder (local, with the runs' models)")
    reevaluate.add_argument("--episodes", type=int, required=True, help="episodes per run (e.g. 200)")
    reevaluate.add_argument("--block", type=int, help="also keep each block's score of this many episodes")
    reevaluate.add_argument("--tasks", nargs="+", metavar="TASK", help="only these tasks")
    keep = sub.add_parser(
        "keep",
        help="record beside the report what it measures on the runs' models and TensorBoard events (PnF statistics, "
        "nearest-neighbour distances, optionally the filter response), while they are on this machine: they are not "
        "committed",
    )
    keep.add_argument("dir", help="the study folder (local, with the runs' models and events)")
    keep.add_argument(
        "--filter-response", action="store_true", help="also probe PnF's filter on one model per task (minutes each)"
    )
    return parser


def _over_cap(study_path: str, out: str) -> None:
    """
    Refuse to start a new study whose estimate exceeds ``budget.max_wall_hours`` (a folder with finished runs resumes
    without measuring again).
    """
    study = load_study(study_path)
    if study.max_wall_hours is None or any(Path(out).glob("runs/*/*/seed*/**/final_evaluation.json")):
        return
    print(f"Checking the estimate against budget.max_wall_hours = {study.max_wall_hours:g} h ...", flush=True)
    if study.tuning:
        counted = load_study(study_path, selections=first_choices(study))
        rates: dict[str, RateEstimate] = {}
        measure_runs(counted, [r for r in counted.runs if r.stage == "tune"], rates)
        study = load_study(study_path, selections=slowest_choices(counted, rates))
        estimate = estimate_study(study, rates=rates)
    else:
        estimate = estimate_study(study)
    hours = estimate["wall_s"] / 3600.0
    if hours > study.max_wall_hours:
        raise ConfigurationError(
            f"{study_path}: key `budget.max_wall_hours`: the estimated wall time is {hours:.1f} h, over the cap of "
            f"{study.max_wall_hours:g} h (see `--dry-run`). Lower budget.n_timesteps or the runs, or pass --force to start "
            "anyway."
        )


def _dry_run(study_path: str, save: str | None = None) -> None:
    study = load_study(study_path)
    check_tuning_seeds(study)
    check_dataset_cards(study)  # before pricing: a refused study is refused at once
    rates: dict[str, RateEstimate] = {}
    slowest: dict[str, dict[str, str]] = {}
    if study.tuning:
        # Until tuning has chosen, the evaluation runs of a tuned variant are timed with its slowest configuration
        # (measured on the tuning runs): an upper bound, since any choice makes the study cheaper or as dear.
        counted = load_study(study_path, selections=first_choices(study))
        print("Measuring the step rate of the tuning configurations on random data (a few seconds each) ...", flush=True)
        measure_runs(counted, [r for r in counted.runs if r.stage == "tune"], rates, progress=_print_rate)
        slowest = slowest_choices(counted, rates)
        study = load_study(study_path, selections=slowest)
    distinct = {r.storage_id for r in study.runs}
    print(f"Study {study.name!r}: {len(distinct)} runs of {study.budget.n_timesteps:,} gradient steps")
    for group in study.tuning.values():
        print(
            f"Tuning group {group.name!r}: on {', '.join(group.tasks)}, seeds {', '.join(map(str, group.seeds))}, "
            f"rule {group.rule!r}, for {', '.join(group.transfer_to) or 'its own tasks'}; "
            + "; ".join(f"{v.name}: {len(v.configurations())} configurations" for v in group.variants.values())
        )
    print(f"{'stage':<9} {'task':<28} {'variant':<44} {'algo':<10} seeds  overrides")
    seen = set()
    for run in study.runs:
        key = (run.task, run.variant)
        if key in seen:
            continue
        seen.add(key)
        seeds = ",".join(str(r.seed) for r in study.runs_of(run.task, run.variant))
        tbd = run.stage == "evaluate" and run.group
        variant = run.variant + (" (chosen config: TBD)" if tbd else "")
        overrides = "timed as " + run.config if tbd else run.overrides
        print(f"{run.stage:<9} {run.task:<28} {variant:<44} {run.algo:<10} {seeds:<6} {overrides}")
    print("Measuring the step rate of each configuration on random data (a few seconds each) ...", flush=True)
    estimate = estimate_study(study, progress=_print_rate, rates=rates)
    fits = sum(estimate["fit_s"].values())
    generation = sum(s for s in estimate["generation_s"].values() if s is not None)
    print(
        f"Estimated: {duration_text(estimate['total_run_s'])} of run time (of which {duration_text(estimate['eval_s'])} "
        f"of evaluation episodes), {duration_text(fits)} of dynamics fitting "
        f"({len(estimate['fit_s'])} fits, at their epoch caps) and {duration_text(generation)} of dataset generation in all; "
        f"{duration_text(estimate['wall_s'])} wall time on {estimate['slots']} parallel run(s) of "
        f"{study.resources.cpus_per_run:g} CPU(s) here."
    )
    for note in estimate["notes"]:
        print(f"  {note}")
    if save:
        print(f"Estimate saved to {save_estimate(save, estimate, study.name, study.budget.n_timesteps)}")
    if study.max_wall_hours is not None:
        verdict = "within" if estimate["wall_s"] <= study.max_wall_hours * 3600 else "OVER"
        print(f"budget.max_wall_hours: {study.max_wall_hours:g} h; the estimate is {verdict} it.")
    load = estimate["load"]
    if load["busy"]:
        print(
            f"The machine was busy while measuring (load average {load['load1']:.1f} on {load['cpus']:.0f} CPUs): other "
            "work shared the CPUs, so the rates and the estimate are pessimistic. Measure again on a quiet machine."
        )
    for group, variants in slowest.items():
        for variant, config in variants.items():
            print(
                f"Until tuning group {group!r} chooses, {variant}'s evaluation runs are timed with its slowest "
                f"configuration ({config}): the estimate is an upper bound."
            )


def _print_rate(i: int, n: int, run: RunSpec, rate: RateEstimate) -> None:
    print(
        f"  [{i}/{n}] {run.task} · {run.variant}: {rate.step_s * 1e3:.1f} ms per gradient step, "
        f"{rate.rollout_s:.2f} s per rollout, {rate.eval_step_s * 1e3:.2f} ms per evaluation step ({rate.precision})",
        flush=True,
    )


def main(argv: Sequence[str] | None = None) -> None:
    argv_used = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv_used)
    try:
        if args.command == "run":
            if args.save_estimate and not args.dry_run:
                raise SystemExit("error: --save-estimate keeps a dry run's estimate: pass it with --dry-run.")
            if args.dry_run:
                _dry_run(args.study, args.save_estimate)
                return
            study = load_study(args.study)
            check_tuning_seeds(study)
            check_dataset_cards(study)  # not the cap: --force does not skip it
            out = args.out or str(Path("results") / study.name)
            if not args.force:
                _over_cap(args.study, out)
            try:
                outcome = run_study(
                    study,
                    out,
                    address=args.address,
                    force=args.force,
                    num_cpus=args.num_cpus,
                    only_tasks=args.tasks,
                    only_variants=args.variants,
                    storage=args.storage,
                    sync_s=args.sync_every,
                    accept_new_inputs=args.accept_new_inputs,
                )
            except KeyboardInterrupt as exc:  # Ctrl-C, or SIGTERM (StudyStopped)
                signum = getattr(exc, "signum", None) or StudyStopped.received or signal.SIGINT
                print(
                    f"Stopped ({signal.Signals(signum).name}): the driver lock is released. Finished runs are kept; the "
                    f"runs in progress continue from their last checkpoint (every {study.budget.checkpoint_freq:,} "
                    f"steps) when the same command runs again:\n  python -m sb3_pnf.study {shlex.join(argv_used)}",
                    flush=True,
                )
                raise SystemExit(128 + signum) from None
            if outcome["failed"] or outcome["dependency_failed"]:
                raise SystemExit(1)
        elif args.command == "status":
            print("\n".join(status_lines(open_folder(args.dir), done=args.done)))
        elif args.command == "report":
            if args.pilot:  # refused before any work, the copy from a storage URI included
                read_pilots(args.pilot)
            directory = args.dir
            if "://" in directory:  # an object store: the report reads a local copy (the figures load files)
                if not args.local:
                    raise SystemExit(f"error: {directory} is a storage URI: pass --local DIR to copy it to and report in.")
                pull(directory, args.local)
                directory = args.local
            path = write_report(
                directory,
                nn_distances=not args.no_nn,
                filter_response=args.filter_response,
                reps=args.reps,
                baseline=args.baseline,
                pilots=args.pilot,
            )
            print(f"Wrote {path}")
        elif args.command == "reevaluate":
            outcome = reevaluate_study(args.dir, args.episodes, block=args.block, tasks=args.tasks)
            print(
                f"Re-evaluated {len(outcome['done'])} runs on {args.episodes} episodes; {len(outcome['kept'])} were "
                f"already; {len(outcome['no_model'])} have no model here"
                + (" (`reproduce DIR RUN --keep-model` brings one back)." if outcome["no_model"] else ".")
            )
        elif args.command == "keep":
            keep_records(args.dir, filter_response=args.filter_response)
        elif args.command == "convergence":
            path = write_verdicts(
                args.dir,
                cap=args.cap,
                command="python -m sb3_pnf.study " + shlex.join(argv_used),
                tail=args.tail,
                q_tolerance=args.q_tolerance,
            )
            print(path.read_text())
        elif args.command == "check-estimate":
            print(check_estimate(args.dir, args.estimate), end="")
        elif args.command == "reproduce":
            try:
                result = reproduce_run(
                    args.dir, args.run, work=args.work, keep_model=args.keep_model, make_missing_inputs=args.make_inputs
                )
            except subprocess.CalledProcessError as exc:
                raise SystemExit(f"error: training the run again failed (exit code {exc.returncode}): see above.") from None
            print(describe(result))
            if not result.same_training:  # a resumed run's later evaluations may differ: its model is still the same
                raise SystemExit(1)
    except (ConfigurationError, FileNotFoundError) as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    with quiet_when_output_closes():
        main(sys.argv[1:])
