"""
``python -m sb3_pnf.study report DIR``: the study's results as ``DIR/RESULTS.md`` and PNG figures.

* the layout of the paper's Table 1: final normalised score, mean ± s.e. over seeds, per task × variant;
* aggregates across tasks and seeds with rliable: IQM and mean with stratified-bootstrap 95 % CIs, the probability
  of improvement of each variant over the baseline (COMBO), performance profiles;
* average dataset Q-value (and score) curves per variant, per task;
* nearest-neighbour distance histograms of unseen rollout states at horizons 1 / 5 / 10;
* uncertainty against true model error with the low / mid / high categories (recorded during training);
* sign-ablation bars.

The figures are drawn by :mod:`sb3_pnf.analysis`; every table and figure says which seeds and steps it covers, the
machine and the command that made it. Runs that have not finished are left out and counted.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_pnf.analysis.plots import (
    plot_final_score_bars,
    plot_learning_curves,
    plot_nn_distances,
    plot_uncertainty_vs_error,
    pyplot,
)
from sb3_pnf.analysis.runs import Run
from sb3_pnf.analysis.studies import load_run_model, unseen_state_distances
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.common.stats import mean_stderr
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.spec import RunSpec, Study, StudyError, load_study

BASELINE = "COMBO"


@dataclass
class RunResult:
    spec: RunSpec
    run: Run | None
    final_score: float | None
    final_dataset_q: float | None

    @property
    def finished(self) -> bool:
        return self.final_score is not None


def machine_description() -> str:
    """CPU model and count, OS and torch version: what the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    gpu = f", GPU {th.cuda.get_device_name(0)}" if th.cuda.is_available() else ", no GPU"
    return f"{cpu}, {os.cpu_count()} cores{gpu}; {platform.system()} {platform.release()}; torch {th.__version__}"


def collect_results(folder: StudyFolder) -> list[RunResult]:
    """Every run of the study with what it recorded (None where it has not finished)."""
    results = []
    for spec in folder.study.runs:
        path = folder.run_folder(spec)
        run = Run(path, label=spec.variant) if path.is_dir() else None
        finished = run is not None and folder.is_done(spec)
        results.append(
            RunResult(
                spec,
                run,
                run.final_score() if finished else None,
                run.final_dataset_q() if finished else None,
            )
        )
    return results


def _cell(values: Sequence[float]) -> str:
    if not values:
        return "—"
    if len(values) == 1:  # no standard error from one seed
        return f"{values[0]:.1f} (1)"
    mean, se = mean_stderr(values)
    return f"{mean:.1f} ± {se:.1f} ({len(values)})"


def paired_differences(study: Study, results: list[RunResult], key: str = "final_score") -> list[str]:
    """Markdown lines: per task and variant, the mean ± s.e. of (variant − baseline) over the seeds both finished."""
    by_key = {(r.spec.task, r.spec.variant, r.spec.seed): getattr(r, key) for r in results if r.finished}
    lines = []
    for task in study.tasks:
        for variant in study.variants:
            if variant == BASELINE:
                continue
            diffs = [
                by_key[(task, variant, seed)] - by_key[(task, BASELINE, seed)]
                for seed in study.seeds
                if (task, variant, seed) in by_key and (task, BASELINE, seed) in by_key
            ]
            if not diffs:
                continue
            if len(diffs) == 1:
                text = f"{diffs[0]:+.1f} (one seed: no error estimate, no conclusion)"
            else:
                mean, se = mean_stderr(diffs)
                text = f"{mean:+.1f} ± {se:.1f} over {len(diffs)} paired seeds"
            lines.append(f"* {task}, {variant} − {BASELINE}: {text}")
    return lines


def score_table(study: Study, results: list[RunResult], key: str = "final_score") -> str:
    """Markdown table: tasks as rows, variants as columns, mean ± s.e. over finished seeds (their count)."""
    variants = list(study.variants)
    lines = ["| task | " + " | ".join(variants) + " |", "| --- |" + " --- |" * len(variants)]
    for task in study.tasks:
        cells = []
        for variant in variants:
            values = [getattr(r, key) for r in results if r.spec.task == task and r.spec.variant == variant and r.finished]
            planned = study.runs_of(task, variant)
            cells.append(_cell([float(v) for v in values if v is not None]) if planned else "n/a")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def score_matrices(
    study: Study, results: list[RunResult], variants: Sequence[str]
) -> tuple[dict[str, np.ndarray], list[str], list[int]]:
    """
    ``variant -> (n_seeds, n_tasks)`` normalised scores / 100, over the tasks every given variant ran and the seeds
    that finished all of them for every variant (rliable's layout; paired across variants).
    """
    by_key = {(r.spec.task, r.spec.variant, r.spec.seed): r.final_score for r in results if r.finished}
    # Tasks every variant ran and where at least one seed finished for all of them (a study still running reports
    # over the tasks it has; the report names them).
    tasks = [
        t
        for t in study.tasks
        if all(study.runs_of(t, v) for v in variants)
        and any(all((t, v, s) in by_key for v in variants) for s in study.seeds)
    ]
    seeds = [s for s in study.seeds if all((t, v, s) in by_key for t in tasks for v in variants)]
    matrices = {v: np.array([[by_key[(t, v, s)] / 100.0 for t in tasks] for s in seeds]) for v in variants}
    return matrices, tasks, seeds


def rliable_aggregates(matrices: dict[str, np.ndarray], baseline: str, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95 % CIs; probability of improvement over ``baseline``; profiles."""
    from rliable import library as rly  # the [study] extra: only reports need rliable
    from rliable import metrics

    def aggregates(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    random_state = np.random.RandomState(seed)
    points, intervals = rly.get_interval_estimates(matrices, aggregates, reps=reps, random_state=random_state)
    pairs = {f"{v},{baseline}": (matrices[v], matrices[baseline]) for v in matrices if v != baseline}
    poi, poi_ci = (
        rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps, random_state=random_state)
        if pairs and baseline in matrices
        else ({}, {})
    )
    thresholds = np.linspace(0.0, 1.0, 41)
    profiles, profile_cis = rly.create_performance_profile(matrices, thresholds, reps=reps)
    return {
        "points": points,
        "intervals": intervals,
        "poi": poi,
        "poi_ci": poi_ci,
        "thresholds": thresholds,
        "profiles": profiles,
        "profile_cis": profile_cis,
    }


def _plot_rliable(agg: dict[str, Any], out: Path, caption: str) -> list[Path]:
    from rliable import plot_utils  # the [study] extra: only reports need rliable

    plt = pyplot()
    written = []
    algorithms = list(agg["points"])
    fig, _ = plot_utils.plot_interval_estimates(
        {k: v * 100 for k, v in agg["points"].items()},
        {k: v * 100 for k, v in agg["intervals"].items()},
        metric_names=["IQM", "Mean"],
        algorithms=algorithms,
        xlabel="normalised score",
    )
    fig.text(0.01, -0.25, caption, fontsize=7, wrap=True)
    fig.savefig(out / "aggregates.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    written.append(out / "aggregates.png")
    if agg["poi"]:
        ax = plot_utils.plot_probability_of_improvement(agg["poi"], agg["poi_ci"], figsize=(5, 1 + 0.5 * len(agg["poi"])))
        ax.figure.text(0.01, -0.15, caption, fontsize=7, wrap=True)
        ax.figure.savefig(out / "probability_of_improvement.png", dpi=120, bbox_inches="tight")
        plt.close(ax.figure)
        written.append(out / "probability_of_improvement.png")
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        agg["profiles"],
        agg["thresholds"] * 100,
        performance_profile_cis=agg["profile_cis"],
        ax=ax,
        xlabel="normalised score τ",
    )
    ax.legend(list(agg["profiles"]), fontsize=8)
    fig.text(0.01, -0.08, caption, fontsize=7, wrap=True)
    fig.savefig(out / "performance_profiles.png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    written.append(out / "performance_profiles.png")
    return written


def _interval_text(point: float, interval: np.ndarray) -> str:
    return f"{100 * point:.1f} [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def write_report(
    directory: str | os.PathLike,
    output: str | os.PathLike | None = None,
    nn_distances: bool = True,
    n_starts: int = 1000,
    reps: int = 2000,
    command: str | None = None,
) -> Path:
    """
    Write ``RESULTS.md`` and its figures for the study folder ``directory``.

    :param directory: a study folder (``python -m sb3_pnf.study run ... --out DIR``)
    :param output: where to write (default: ``directory``)
    :param nn_distances: compute the nearest-neighbour histograms (loads one model per task and variant)
    :param n_starts: rollout start states for the histograms
    :param reps: bootstrap repetitions for the rliable intervals
    :param command: the command line to quote (default: this process's)
    :return: the path of RESULTS.md
    """
    directory = Path(directory)
    if not (directory / "study.yml").is_file():
        raise StudyError(f"{directory} is not a study folder (no study.yml): pass the --out folder of a study run.")
    study = load_study(directory / "study.yml")
    folder = StudyFolder(directory, study)
    out = Path(output) if output is not None else directory
    out.mkdir(parents=True, exist_ok=True)
    results = collect_results(folder)
    finished = [r for r in results if r.finished]
    command = command or "python -m sb3_pnf.study " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    steps = study.budget.n_timesteps
    machine = machine_description()
    seeds = ", ".join(str(s) for s in study.seeds)
    provenance = (
        f"Study `{study.name}` ({study.path.name}), seeds {seeds}, {steps:,} gradient steps per run, final "
        f"evaluation over {study.budget.eval_episodes} episodes. Machine: {machine}. Made by `{command}` on "
        f"{time.strftime('%Y-%m-%d')}."
    )
    lines = [
        f"# Results: study `{study.name}`",
        "",
        study.description.strip(),
        "",
        f"{len(finished)} of {len(results)} runs finished. {provenance}",
        "",
        "## Final normalised score (mean ± s.e. over seeds; number of finished seeds)",
        "",
        "The layout of the paper's Table 1.",
        "",
        score_table(study, results),
        "",
        "## Final average dataset Q-value (mean ± s.e. over seeds)",
        "",
        "The paper's claim: PnF gives a lower average dataset Q-value than COMBO on the same data.",
        "",
        score_table(study, results, key="final_dataset_q"),
        "",
    ]

    differences = paired_differences(study, results)
    q_differences = paired_differences(study, results, key="final_dataset_q")
    lines += [
        "## Outcome: each variant against COMBO on the same seeds (and the same dynamics model)",
        "",
        "Final normalised score, variant minus COMBO:",
        "",
        *(differences or ["* no seed has finished both a variant and COMBO yet"]),
        "",
        "Final average dataset Q-value, variant minus COMBO (the paper expects PnF below COMBO):",
        "",
        *(q_differences or ["* no seed has finished both a variant and COMBO yet"]),
        "",
    ]

    # rliable aggregates over the variants that ran on every task (the main comparison)
    main_variants = [v for v in study.variants if all(study.runs_of(t, v) for t in study.tasks)]
    matrices, tasks, agg_seeds = score_matrices(study, results, main_variants)
    lines += ["## Aggregates across tasks and seeds (rliable)", ""]
    if len(agg_seeds) >= 2 and tasks:
        agg = rliable_aggregates(matrices, BASELINE, reps=reps)
        caption = (
            f"{', '.join(main_variants)} on {', '.join(tasks)}; seeds {', '.join(map(str, agg_seeds))}; {steps:,} "
            f"steps; stratified bootstrap ({reps} reps), 95 % CIs. {machine}."
        )
        figures = _plot_rliable(agg, out, caption)
        lines += [
            f"Tasks: {', '.join(tasks)}. Seeds that finished every task for every variant: "
            f"{', '.join(map(str, agg_seeds))}. Stratified bootstrap with {reps} repetitions, 95 % CIs.",
            "",
            "| variant | IQM [95 % CI] | mean [95 % CI] |",
            "| --- | --- | --- |",
        ]
        for variant, point in agg["points"].items():
            ci = agg["intervals"][variant]
            lines.append(f"| {variant} | {_interval_text(point[0], ci[:, 0])} | {_interval_text(point[1], ci[:, 1])} |")
        if agg["poi"]:
            lines += ["", f"Probability of improvement over {BASELINE} (P(X > {BASELINE}) [95 % CI]):", ""]
            for pair, value in agg["poi"].items():
                low, high = np.ravel(agg["poi_ci"][pair])
                lines.append(f"* {pair.split(',')[0]}: {float(np.ravel(value)[0]):.2f} [{low:.2f}, {high:.2f}]")
        lines += [""] + [f"![{p.stem}]({p.name})" for p in figures] + [""]
    else:
        lines += ["Not enough finished seeds yet (rliable's intervals need at least two seeds on every task).", ""]

    # learning curves (score and dataset Q) per task
    lines += ["## Average dataset Q-value and score during training", ""]
    for task in study.tasks:
        groups = {
            v: [r.run for r in finished if r.spec.task == task and r.spec.variant == v and r.run is not None]
            for v in study.variants
        }
        groups = {k: v for k, v in groups.items() if v}
        if not groups:
            continue
        path = plot_learning_curves(groups, out / f"curves_{task}.png", title=f"{task}: mean ± s.e. over seeds")
        lines += [f"![{task}]({path.name})", "", f"*{task}: {provenance}*", ""]

    # uncertainty vs true model error, recorded by the DynamicsDiagnosticsCallback of a PnF run
    lines += ["## Uncertainty against true model error", ""]
    for task in study.tasks:
        for result in finished:
            data = result.run.dynamics_diagnostics if result.spec.task == task and result.run is not None else None
            if result.spec.variant == BASELINE or data is None or not np.isfinite(data["model_error"][-1]).any():
                continue
            path = plot_uncertainty_vs_error(
                data["uncertainty"][-1],
                data["model_error"][-1],
                float(data["u_low"][-1]),
                float(data["u_high"][-1]),
                out / f"uncertainty_{task}.png",
                title=f"{task} ({result.spec.variant}, seed {result.spec.seed}), step {int(data['timesteps'][-1]):,}",
            )
            lines += [
                f"![uncertainty {task}]({path.name})",
                "",
                f"*{task}, {result.spec.variant} seed {result.spec.seed}. {provenance}*",
                "",
            ]
            break

    # nearest-neighbour distances of unseen rollout states (one model per variant: the lowest finished seed)
    if nn_distances:
        lines += ["## Distance of unseen rollout states from the data", ""]
        for task in study.tasks:
            distances = {}
            for variant in main_variants:
                candidates = sorted(
                    (r for r in finished if r.spec.task == task and r.spec.variant == variant), key=lambda r: r.spec.seed
                )
                if candidates and candidates[0].run is not None:
                    model = load_run_model(candidates[0].run)
                    distances[variant] = unseen_state_distances(model, horizons=(1, 5, 10), n_starts=n_starts, task=task)
            if distances:
                path = plot_nn_distances(
                    distances, out / f"nn_distances_{task}.png", title=f"{task}: nearest-neighbour distance"
                )
                lines += [
                    f"![nn {task}]({path.name})",
                    "",
                    f"*{task}, lowest finished seed per variant, {n_starts} rollout starts, f_aug = 1 for PnF. {provenance}*",
                    "",
                ]

    # sign ablations: every variant on the tasks where sign variants ran
    sign_tasks = [
        t for t in study.tasks if any("sign" in v.hyperparams and study.runs_of(t, v.name) for v in study.variants.values())
    ]
    if sign_tasks:
        lines += ["## Sign of the perturbation", ""]
        for task in sign_tasks:
            values = {
                v: [r.final_score for r in finished if r.spec.task == task and r.spec.variant == v]
                for v in study.variants
                if study.runs_of(task, v)
            }
            path = plot_final_score_bars(values, out / f"sign_ablation_{task}.png", title=f"{task}: final normalised score")
            lines += [f"![sign {task}]({path.name})", "", f"*{task}. {provenance}*", ""]

    source = json.loads(folder.record_path.read_text()).get("source", str(study.path))
    pending = [r.spec for r in results if not r.finished]
    if pending:
        lines += ["## Runs not finished", "", *[f"* {spec.name}" for spec in pending], ""]
    lines += [
        "## Reproduce",
        "",
        "```bash",
        f"python -m sb3_pnf.study run {source} --out {directory}",
        f"python -m sb3_pnf.study report {directory}",
        "```",
        "",
    ]
    report = out / "RESULTS.md"
    write_text_atomic(report, "\n".join(lines))
    return report
