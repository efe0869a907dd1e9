"""``python -m sb3_pnf.analysis COMMAND ...``: the paper's analyses as PNG files, from recorded runs.

Runs are the zoo's run folders (``logs/ALGO/ENV_N/``); ``--runs`` takes ``LABEL=GLOB[,GLOB]`` (or ``GLOB``, labelled
by algorithm) and may be repeated::

    # learning curves: normalised score and average dataset Q-value, mean ± s.e. over seeds
    python -m sb3_pnf.analysis curves --runs "COMBO=logs/combo/walker2d-medium-replay-v0_*" \\
        --runs "PnF-Qgrad=logs/combo_pnf/walker2d-medium-replay-v0_*" -o curves.png
    # uncertainty vs true model error with the low / mid / high categories (recorded by DynamicsDiagnosticsCallback,
    # or --compute from the run's model: rollouts from PnF-perturbed dataset states)
    python -m sb3_pnf.analysis uncertainty --run logs/combo_pnf/pointmaze-umaze-v0_1 -o uncertainty.png
    # nearest-neighbour distance of unseen rollout states to the dataset, horizons 1, 5, 10
    python -m sb3_pnf.analysis nn-distance --runs COMBO=logs/combo/pen-human-v0_1 \\
        --runs PnF-Qgrad=logs/combo_pnf/pen-human-v0_1 --runs PnF-Rand=logs/pnf_rand/combo_pnf/pen-human-v0_1 -o nn.png
    # the uncertainty filter's response to the perturbation size: acceptance and true model error per delta_max
    python -m sb3_pnf.analysis filter-response --run logs/combo_pnf/pointmaze-medium-v0_1 --deltas 0.01 0.1 1 \\
        -o filter_response.png --save-json filter_response.json
    # final score and dataset Q against the dataset fraction (runs trained with -params dataset_fraction:0.25 ...)
    python -m sb3_pnf.analysis dataset-fraction --runs "COMBO=logs/combo/walker2d-medium-replay-v0_*" -o fraction.png
    # a run's model evaluated again on 200 episodes from its own evaluation seed, and per block of 20 (the spread of
    # its 20-episode final evaluation)
    python -m sb3_pnf.analysis evaluate --run logs/combo/pen-expert-v0_1 --episodes 200 --block 20
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sb3_pnf.analysis.filter_response import DEFAULT_DELTAS, RESPONSE_PERTURBATIONS, filter_response, response_json
from sb3_pnf.analysis.plots import (
    plot_dataset_fraction,
    plot_filter_response,
    plot_learning_curves,
    plot_nn_distances,
    plot_uncertainty_vs_error,
)
from sb3_pnf.analysis.reevaluate import check_blocks, reevaluate_run, reevaluation_lines
from sb3_pnf.analysis.runs import Run, parse_groups
from sb3_pnf.analysis.studies import load_model, load_run_model, uncertainty_vs_error, unseen_state_distances
from sb3_pnf.common.io import atomic_path, write_text_atomic


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m sb3_pnf.analysis", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def runs_arg(p: argparse.ArgumentParser, help_text: str) -> None:
        p.add_argument("--runs", action="append", required=True, metavar="[LABEL=]GLOB", help=help_text)

    curves = sub.add_parser("curves", help="score and average dataset Q over steps (mean ± s.e. over runs)")
    runs_arg(curves, "run folders of one group (repeat for several groups)")
    curves.add_argument("--title", default=None)
    curves.add_argument("-o", "--output", default="curves.png")

    unc = sub.add_parser("uncertainty", help="uncertainty vs true model error, low / mid / high categories")
    source = unc.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="a run folder (uses its dynamics_diagnostics.npz unless --compute)")
    source.add_argument("--model", help="a saved model .zip (needs --task and --dataset)")
    unc.add_argument("--task", help="task name (default: the run's env)")
    unc.add_argument("--dataset", help="dataset of --model (task name, Minari id or path)")
    unc.add_argument("--compute", action="store_true", help="compute from the run's model instead of the recording")
    unc.add_argument("--eval-index", type=int, default=-1, help="which recorded evaluation (default: the last)")
    unc.add_argument("--n-states", type=int, default=2000)
    unc.add_argument("--horizon", type=int, default=1, help="model steps after the perturbation")
    unc.add_argument("--no-perturb", action="store_true", help="start from dataset states (COMBO's rollouts)")
    unc.add_argument("--delta-max", type=float, default=None, help="perturbation size (default: the model's)")
    unc.add_argument("--n-steps", type=int, default=None, help="Q-gradient steps (default: the model's)")
    unc.add_argument("--perturbation", choices=("qgrad", "random"), default=None)
    unc.add_argument("--seed", type=int, default=0)
    unc.add_argument("-o", "--output", default="uncertainty.png")

    nn = sub.add_parser("nn-distance", help="nearest-neighbour L2 distance of unseen rollout states to the dataset")
    nn.add_argument("--runs", action="append", required=True, metavar="LABEL=RUN_OR_ZIP", help="one model per label")
    nn.add_argument("--dataset", help="dataset for .zip models (default: each run's own)")
    nn.add_argument("--task", help="task whose state dimensions are measured (default: the runs' env)")
    nn.add_argument("--horizons", type=int, nargs="+", default=[1, 5, 10])
    nn.add_argument("--n-starts", type=int, default=2000)
    nn.add_argument("--f-aug", type=float, default=1.0, help="PnF models' f_aug during the study (paper: 1.0)")
    nn.add_argument("--max-queries", type=int, default=20_000)
    nn.add_argument("--best", action="store_true", help="use best_model.zip instead of the final model")
    nn.add_argument("--bins", type=int, default=50)
    nn.add_argument("--seed", type=int, default=0)
    nn.add_argument("--save-npz", default=None, help="also write the distances to this .npz")
    nn.add_argument("-o", "--output", default="nn_distances.png")

    flt = sub.add_parser("filter-response", help="the uncertainty filter's acceptance and true model error per delta_max")
    flt.add_argument("--run", required=True, help="a run folder (its model and dataset)")
    flt.add_argument("--task", help="task of the true model error (default: the run's env)")
    flt.add_argument("--deltas", type=float, nargs="+", default=list(DEFAULT_DELTAS), help="the step sizes delta_max")
    flt.add_argument("--perturbations", nargs="+", choices=RESPONSE_PERTURBATIONS, default=["qgrad", "random"],
                     help="qgrad: the raw Q-gradient step (the paper's); qgrad-unit: its unit direction; random")  # fmt: skip
    flt.add_argument("--n-steps", type=int, default=1, help="Q-gradient steps (every iterate is a candidate)")
    flt.add_argument("--n-states", type=int, default=1000, help="dataset states perturbed")
    flt.add_argument("--best", action="store_true", help="use best_model.zip instead of the final model")
    flt.add_argument("--seed", type=int, default=0)
    flt.add_argument("--save-json", default=None, help="also write the table to this .json")
    flt.add_argument("-o", "--output", default="filter_response.png")

    ev = sub.add_parser("evaluate", help="evaluate a run's model again on more episodes (and per block of episodes)")
    ev.add_argument("--run", required=True, help="a run folder (logs/ALGO/ENV_N/)")
    ev.add_argument("--episodes", type=int, default=100)
    ev.add_argument("--block", type=int, default=None, help="also each block of this many episodes, in order")
    ev.add_argument("--seed", type=int, default=None, help="evaluation env seed (default: the run's, as its final one)")
    ev.add_argument("--best", action="store_true", help="use best_model.zip instead of the final model")
    ev.add_argument("--save-json", default=None, help="also write every episode's score to this .json")

    frac = sub.add_parser("dataset-fraction", help="final score and dataset Q vs dataset fraction")
    runs_arg(frac, "run folders of one group (repeat for several groups)")
    frac.add_argument("--title", default=None)
    frac.add_argument("-o", "--output", default="dataset_fraction.png")
    return parser


def _cmd_curves(args: argparse.Namespace) -> Path:
    return plot_learning_curves(parse_groups(args.runs), args.output, title=args.title)


def _cmd_uncertainty(args: argparse.Namespace) -> Path:
    run = Run(Path(args.run)) if args.run else None
    task = args.task or (run.env if run is not None else None)
    if run is not None and not args.compute:
        data = run.dynamics_diagnostics
        if data is None:
            raise SystemExit(
                f"{run.path} has no dynamics_diagnostics.npz: train with the DynamicsDiagnosticsCallback (the shipped "
                "zoo_configs do) or pass --compute."
            )
        i = args.eval_index
        error = data["model_error"][i]
        if not np.isfinite(error).any():
            raise SystemExit(
                f"{run.path}: no true model errors were recorded (task {task!r} cannot set its simulator state from an "
                "observation; supported: mazes, hopper, walker2d, halfcheetah)."
            )
        step = int(data["timesteps"][i])
        title = f"{run.env} ({run.algo}), rollout states at step {step}"
        return plot_uncertainty_vs_error(
            data["uncertainty"][i], error, float(data["u_low"][i]), float(data["u_high"][i]), args.output, title
        )
    if task is None:
        raise SystemExit("--model needs --task (the task whose simulator gives the true transitions).")
    if run is not None:
        model = load_run_model(run)
    else:
        if args.dataset is None:
            raise SystemExit("--model needs --dataset (the dataset the model was trained on).")
        model = load_model(args.model, dataset=args.dataset)
    overrides = {"delta_max": args.delta_max, "n_steps": args.n_steps, "perturbation": args.perturbation}
    data = uncertainty_vs_error(
        model,
        task,
        n_states=args.n_states,
        horizon=args.horizon,
        perturb=not args.no_perturb,
        seed=args.seed,
        **{k: v for k, v in overrides.items() if v is not None},
    )
    title = f"{task}: states of {args.horizon}-step model rollouts from {'perturbed ' if not args.no_perturb else ''}states"
    return plot_uncertainty_vs_error(
        data["uncertainty"], data["model_error"], float(data["u_low"]), float(data["u_high"]), args.output, title
    )


def _cmd_nn(args: argparse.Namespace) -> Path:
    distances: dict[str, dict[int, np.ndarray]] = {}
    trained_lengths: set[int | None] = set()  # the rollout length each model trained with
    env = ""
    for spec in args.runs:
        label, sep, target = spec.partition("=")
        if not sep:
            label, target = Path(spec).parent.name, spec
        path = Path(target)
        if path.suffix == ".zip":
            if args.dataset is None:
                raise SystemExit(f"{target}: a .zip model needs --dataset (or pass its run folder).")
            model = load_model(path, dataset=args.dataset)
        else:
            run = Run(path)
            env = env or run.env
            model = load_run_model(run, best=args.best)
        trained_lengths.add(getattr(model, "rollout_length", None))
        distances[label] = unseen_state_distances(
            model,
            horizons=args.horizons,
            n_starts=args.n_starts,
            f_aug=args.f_aug,
            max_queries=args.max_queries,
            seed=args.seed,
            task=args.task or env or None,
        )
    if args.save_npz:
        final = args.save_npz if str(args.save_npz).endswith(".npz") else f"{args.save_npz}.npz"  # as np.savez names it
        with atomic_path(final, suffix=".npz") as tmp:
            np.savez(tmp, **{f"{label}_h{h}": d for label, per_h in distances.items() for h, d in per_h.items()})
    title = f"{env + ': ' if env else ''}unseen rollout states, nearest-neighbour distance to the dataset"
    # one rollout length for every model: the panels of longer horizons say they reach beyond what training rolled out
    trained = next(iter(trained_lengths)) if len(trained_lengths) == 1 else None
    return plot_nn_distances(distances, args.output, bins=args.bins, title=title, trained_horizon=trained)


def _cmd_filter(args: argparse.Namespace) -> Path:
    run = Run(Path(args.run))
    task = args.task or run.env
    response = filter_response(
        load_run_model(run, best=args.best),
        task,
        delta_maxes=args.deltas,
        perturbations=args.perturbations,
        n_steps=args.n_steps,
        n_states=args.n_states,
        seed=args.seed,
    )
    response["run"] = str(run.path)
    response["command"] = args.command_line
    if args.save_json:
        write_text_atomic(args.save_json, response_json(response))
    for row in response["rows"]:
        print(
            f"{row['perturbation']:>10} delta_max={row['delta_max']:<7g} move {row['mean_move']:.3g}"
            f"  kept {row['share_mid']:.2f}  above {row['share_high']:.2f}"
            f"  error all {row['mean_error']:.3g} kept {row['mean_error_kept']:.3g}"
            + (f"  simulator cannot step {row['share_unstable']:.2f}" if row["share_unstable"] > 0 else "")
        )
    if all(row["mean_error"] != row["mean_error"] for row in response["rows"]):  # NaN everywhere
        print(f"No true model errors: {task}'s simulator state cannot be set from an observation (mazes and locomotion can).")
    return plot_filter_response(response, args.output, title=f"{task}: PnF's filter against the step size")


def _cmd_fraction(args: argparse.Namespace) -> Path:
    return plot_dataset_fraction(parse_groups(args.runs), args.output, title=args.title)


def _cmd_evaluate(args: argparse.Namespace) -> Path | None:
    check_blocks(args.episodes, args.block)  # before the model is loaded
    result = reevaluate_run(args.run, episodes=args.episodes, block=args.block, seed=args.seed, best=args.best)
    print("\n".join(reevaluation_lines(result)))
    if args.save_json is None:
        return None
    write_text_atomic(args.save_json, json.dumps(result, indent=1, default=float))
    return Path(args.save_json)


def main(argv: Sequence[str] | None = None) -> Path | None:
    """Run one analysis command and return the file written (None: ``evaluate`` without ``--save-json``)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    args.command_line = "python -m sb3_pnf.analysis " + shlex.join(argv)  # kept in the JSON it writes
    commands = {
        "curves": _cmd_curves,
        "uncertainty": _cmd_uncertainty,
        "nn-distance": _cmd_nn,
        "filter-response": _cmd_filter,
        "dataset-fraction": _cmd_fraction,
        "evaluate": _cmd_evaluate,
    }
    try:
        path = commands[args.command](args)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    if path is not None:
        print(f"Wrote {path}")
    return path


if __name__ == "__main__":
    main(sys.argv[1:])
