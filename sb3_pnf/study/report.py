"""
``python -m sb3_pnf.study report DIR``: the study's results as ``DIR/RESULTS.md``, ``DIR/RESULTS.csv`` and PNG figures.

A pipeline of small steps: :func:`collect_results` (every run and what it recorded) → :func:`results_frame` (a tidy
table, one row per run, also written as ``RESULTS.csv``) → statistics (:func:`score_table`,
:func:`paired_comparisons`, :func:`aggregate_gate` and :func:`rliable_aggregates`) → figures → Markdown. The report
holds

* the layout of the paper's Table 1: final normalised score, mean ± s.e. over seeds, per task × variant, and the
  final average dataset Q-value in the same layout;
* each variant against the baseline (``--baseline``, default COMBO, else the study's first variant) on the seeds
  both finished: the mean paired difference with a t interval on n − 1 degrees of freedom and a paired-bootstrap
  interval, and the exact sign-flip p-value;
* aggregates across tasks with rliable (IQM and mean with stratified-bootstrap 95 % CIs, probability of improvement
  over the baseline, performance profiles) only where every task × variant has at least
  :data:`MIN_RUNS_FOR_AGGREGATES` finished runs; otherwise the per-seed values and a note saying why. Degenerate
  bootstrap distributions (every resample equal) are named as such;
* average dataset Q-value (and score) curves per variant, per task;
* nearest-neighbour distance histograms of the unseen states visited by model rollouts at horizons 1 / 5 / 10;
* uncertainty against true model error with the low / mid / high categories (recorded during training);
* sign-ablation bars.

The figures are drawn by :mod:`sb3_pnf.analysis`; every table and figure says which seeds and steps it covers, the
machine and the command that made it. Runs that have not finished are left out and listed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch as th
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

# (the function under another name: write_report has a `filter_response` switch)
from sb3_pnf.analysis.filter_response import filter_response as measure_filter_response
from sb3_pnf.analysis.filter_response import response_json
from sb3_pnf.analysis.plots import (
    plot_filter_response,
    plot_final_score_bars,
    plot_learning_curves,
    plot_nn_distances,
    plot_uncertainty_vs_error,
    pyplot,
    save_figure,
)
from sb3_pnf.analysis.runs import Run
from sb3_pnf.analysis.studies import load_run_model, unseen_state_distances
from sb3_pnf.common.io import atomic_path, write_text_atomic
from sb3_pnf.common.stats import EXACT_MAX_N, is_degenerate, mean_stderr, paired_comparison
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.job import JobFailed, stage_dataset
from sb3_pnf.study.selection import read_selections, run_values, tuning_lines
from sb3_pnf.study.spec import RunSpec, Study, StudyError, load_study

#: The default variant every other one is compared with (``--baseline``).
BASELINE = "COMBO"

#: rliable's aggregates are reported only where every included task × variant has at least this many finished runs:
#: with fewer, the IQM is the mean of one or two values and the stratified bootstrap has almost nothing to resample.
MIN_RUNS_FOR_AGGREGATES = 5

#: Marks a seed of a paired comparison whose two runs were trained on different copies of the dataset.
OTHER_COPY_MARK = "†"

#: The columns of the tidy table (:func:`results_frame`) and of ``RESULTS.csv``, in order.
COLUMNS = (
    "task",
    "variant",
    "config",
    "stage",
    "seed",
    "finished",
    "final_score",
    "final_dataset_q",
    "steps",
    "pnf_mean_distance",
    "pnf_final_distance",
    "pnf_acceptance_rate",
    "dataset",
    "run_id",
    "run_folder",
)
#: The PnF statistics of a run that the report summarises (TensorBoard tags logged at every rollout).
PNF_TAGS = ("pnf/mean_l2_distance", "pnf/acceptance_rate")
#: Beside each finished run: its PnF statistics, read once from its TensorBoard events (which are not committed).
PNF_SUMMARY = "pnf_summary.json"


@dataclass
class RunResult:
    """One planned run of a study and what it recorded (None where it has not finished)."""

    spec: RunSpec
    run: Run | None
    final_score: float | None
    final_dataset_q: float | None
    steps: int | None = None
    #: PnF's augmented start states (see :func:`pnf_summary`); empty for a run without PnF statistics
    pnf: dict[str, float] = field(default_factory=dict)
    #: the copy of the dataset it was trained on (see :func:`dataset_copy`); "" where not recorded
    dataset: str = ""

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


# ---------------------------------------------------------------------------------------------------- 1. collect
def _final_steps(run: Run) -> int | None:
    """Gradient steps of the final evaluation (else of the last dataset-Q record)."""
    final = run.final_evaluation or {}
    if final.get("timesteps") is not None:
        return int(final["timesteps"])
    steps, _ = run.q_curve()
    return int(steps[-1]) if len(steps) else None


def pnf_summary(log_folder: Path) -> dict[str, float]:
    """
    How far a run's PnF moved its start states: the mean over its rollouts of the mean L2 distance of the accepted
    states from the seen states they came from (``mean_distance``), the last rollout's (``final_distance``; ∇Q grows
    with the Q scale, so the moves grow during training) and the mean acceptance rate of the filter.

    Read from the run's TensorBoard events (``LOG_FOLDER/tb``) and kept in ``LOG_FOLDER/pnf_summary.json``, so that a
    report from a copy of the folder without the events (they are not committed) still has them. Empty for a run that
    logged no PnF statistics (COMBO) or has neither file.
    """
    cached = log_folder / PNF_SUMMARY
    if cached.is_file():
        return {k: float(v) for k, v in json.loads(cached.read_text()).items()}
    events = sorted((log_folder / "tb").glob("**/events.out.tfevents.*"))
    if not events:
        return {}
    series: dict[str, list[float]] = {tag: [] for tag in PNF_TAGS}
    for path in events:  # a resumed run writes one file per launch, in time order
        accumulator = EventAccumulator(str(path), size_guidance={"scalars": 0})
        accumulator.Reload()
        for tag in PNF_TAGS:
            if tag in accumulator.Tags().get("scalars", []):
                series[tag] += [event.value for event in accumulator.Scalars(tag)]
    summary: dict[str, float] = {}
    if series["pnf/mean_l2_distance"]:
        distances = series["pnf/mean_l2_distance"]
        summary = {"mean_distance": float(np.mean(distances)), "final_distance": float(distances[-1])}
        if series["pnf/acceptance_rate"]:
            summary["acceptance_rate"] = float(np.mean(series["pnf/acceptance_rate"]))
    write_text_atomic(cached, json.dumps(summary, indent=1))
    return summary


def dataset_copy(state: dict[str, Any]) -> str:
    """
    Which copy of its dataset a run was trained on, from its state record: the first 12 characters of the dataset's
    fingerprint, the copies of its attempts joined by ``+`` when a resumed run met another copy; "" where the run
    recorded none.
    """
    attempts = [*state.get("inputs_history", []), state.get("inputs") or {}]
    copies = list(dict.fromkeys(str(i["dataset"])[:12] for i in attempts if i.get("dataset")))
    return "+".join(copies)


def collect_results(folder: StudyFolder) -> list[RunResult]:
    """Every run of the study with what it recorded (None where it has not finished)."""
    results = []
    for spec in folder.study.runs:
        path = folder.run_folder(spec)
        run = Run(path, label=spec.variant) if path.is_dir() else None
        if run is not None and folder.is_done(spec):
            pnf = pnf_summary(folder.log_folder(spec))
            copy = dataset_copy(folder.read_state(spec))
            results.append(RunResult(spec, run, run.final_score(), run.final_dataset_q(), _final_steps(run), pnf, copy))
        else:
            results.append(RunResult(spec, run, None, None))
    return results


# ---------------------------------------------------------------------------------------------------- 2. tidy table
def _label(value: Any) -> str:
    """A run's stage or configuration as text ("" for none): a mapping as ``key=value`` pairs."""
    if value is None:
        return ""
    if isinstance(value, dict):
        return ", ".join(f"{k}={v}" for k, v in sorted(value.items()))
    return str(getattr(value, "name", value))


def results_frame(results: Sequence[RunResult]) -> pd.DataFrame:
    """
    The tidy table of a study: one row per planned run, in the study's order (row ``i`` is ``results[i]``).

    ``stage`` and ``config`` come from the run specification where it has them (a tuning or evaluation stage, a
    grid configuration's label), "" otherwise. ``variant`` is what the statistics compare (a tuning run's variant
    names its configuration).

    :param results: from :func:`collect_results`
    :return: the columns of :data:`COLUMNS`; NaN scores for runs that have not finished
    """
    rows = []
    for result in results:
        spec = result.spec
        config = _label(getattr(spec, "config", None))
        rows.append(
            {
                "task": spec.task,
                "variant": spec.variant,
                "config": config,
                "stage": _label(getattr(spec, "stage", None)),
                "seed": int(spec.seed),
                "finished": result.finished,
                "final_score": result.final_score,
                "final_dataset_q": result.final_dataset_q,
                "steps": result.steps,
                "pnf_mean_distance": result.pnf.get("mean_distance", math.nan),
                "pnf_final_distance": result.pnf.get("final_distance", math.nan),
                "pnf_acceptance_rate": result.pnf.get("acceptance_rate", math.nan),
                "dataset": result.dataset,
                "run_id": spec.run_id,
                "run_folder": str(result.run.path) if result.run is not None else "",
            }
        )
    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    numbers = ["final_score", "final_dataset_q", "pnf_mean_distance", "pnf_final_distance", "pnf_acceptance_rate"]
    frame[numbers] = frame[numbers].astype(float)
    frame["steps"] = frame["steps"].astype("Int64")  # nullable: unfinished runs have no step count
    return frame


def write_results_csv(frame: pd.DataFrame, path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """
    Write the tidy table (every run's final values, one row per run) as CSV.

    :param root: the study folder: run folders inside it are written relative to it, so that the CSV of a committed
        or copied folder names no machine's paths
    """
    path = Path(path)
    if root is not None:
        base = Path(root).resolve()

        def relative(folder: str) -> str:
            if not folder:
                return folder
            resolved = Path(folder).resolve()
            return str(resolved.relative_to(base)) if resolved.is_relative_to(base) else folder

        frame = frame.assign(run_folder=frame["run_folder"].map(relative))
    write_text_atomic(path, frame.to_csv(index=False))
    return path


# ---------------------------------------------------------------------------------------------------- 3. statistics
def _cell(values: Sequence[float]) -> str:
    if not values:
        return "—"
    if len(values) == 1:  # no standard error from one seed
        return f"{values[0]:.1f} (1)"
    mean, se = mean_stderr(values)
    return f"{mean:.1f} ± {se:.1f} ({len(values)})"


def score_table(
    frame: pd.DataFrame, key: str = "final_score", waiting: set[tuple[str, str]] | frozenset = frozenset()
) -> pd.DataFrame:
    """
    Table-1 layout: tasks as rows, variants as columns, cells "mean ± s.e. (finished seeds)"; "—" where the runs are
    planned but none has finished, "waits for tuning" where they wait for a tuning group's choice, "n/a" where the
    study does not run that variant on that task.

    :param frame: the tidy table (of one stage)
    :param key: ``final_score`` or ``final_dataset_q``
    :param waiting: (task, variant) pairs whose runs wait for a tuning choice (not in ``frame`` yet)
    """
    planned = set(zip(frame["task"], frame["variant"]))
    done = frame[frame["finished"].astype(bool)]
    cells = done.groupby(["task", "variant"], sort=False)[key].agg(lambda v: _cell(v.dropna().tolist()))
    table = cells.unstack("variant") if len(cells) else pd.DataFrame()
    table = table.reindex(index=frame["task"].unique(), columns=frame["variant"].unique()).astype(object)
    for task in table.index:
        for variant in table.columns:
            if pd.isna(table.at[task, variant]):
                table.at[task, variant] = (
                    "—" if (task, variant) in planned else "waits for tuning" if (task, variant) in waiting else "n/a"
                )
    return table.rename_axis(index="task", columns=None)


def stage_tables(
    frame: pd.DataFrame, key: str = "final_score", waiting: set[tuple[str, str]] | frozenset = frozenset()
) -> list[str]:
    """Markdown of :func:`score_table`, one table per stage of the study (tuning, evaluation) where it has several;
    ``waiting``: the (task, variant) pairs of evaluation runs that wait for a tuning choice."""
    stages = list(frame["stage"].unique())
    lines = []
    for stage in stages:
        if len(stages) > 1:
            lines += [f"Stage `{stage}`:", ""]
        stage_waiting = waiting if stage == "evaluate" else frozenset()
        lines += [markdown_table(score_table(frame[frame["stage"] == stage], key, stage_waiting)), ""]
    return lines


def paired_comparisons(
    frame: pd.DataFrame, baseline: str = BASELINE, key: str = "final_score", reps: int = 10_000, seed: int = 0
) -> pd.DataFrame:
    """
    Each variant against the baseline on the seeds both finished (same stage, task and seed: the same dynamics model).

    :param frame: the tidy table
    :param baseline: the variant compared with
    :param key: ``final_score`` or ``final_dataset_q``
    :param reps: paired-bootstrap resamples
    :param seed: seed of the bootstrap
    :return: one row per (stage, task, variant) with at least one pair: ``seeds``, ``other_copy_seeds`` (the seeds
        whose two runs were trained on different copies of the dataset, where the frame says) and the fields of
        :class:`~sb3_pnf.common.stats.PairedComparison`
    """
    done = frame[frame["finished"] & frame[key].notna()]
    on = ["stage", "task", "seed"]
    copies = ["dataset"] if "dataset" in done.columns else []
    base = done[done["variant"] == baseline].drop_duplicates(on)[[*on, key, *copies]]
    merged = done[done["variant"] != baseline].merge(base, on=on, suffixes=("", "_baseline"))
    rows = []
    for (stage, task, variant), group in merged.groupby(["stage", "task", "variant"], sort=False):
        group = group.sort_values("seed")
        comparison = paired_comparison(group[key], group[f"{key}_baseline"], reps=reps, seed=seed)
        other_copy = []
        if copies:  # a copy recorded on both sides and not the same one (a made-again dataset, e.g. a new machine)
            mine, theirs = group["dataset"], group["dataset_baseline"]
            differ = (mine != "") & (theirs != "") & (mine != theirs)
            other_copy = group.loc[differ, "seed"].tolist()
        rows.append(
            {"stage": stage, "task": task, "variant": variant, "seeds": group["seed"].tolist(),
             "other_copy_seeds": other_copy, **asdict(comparison)}
        )  # fmt: skip
    return pd.DataFrame(rows)


def _evaluation_stage(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows of the study's last stage (its evaluation stage; all rows when the study has no stages)."""
    return frame[frame["stage"] == frame["stage"].iloc[-1]] if len(frame) else frame


def aggregate_gate(
    frame: pd.DataFrame, min_runs: int = MIN_RUNS_FOR_AGGREGATES
) -> tuple[list[str], list[str], list[int], str | None]:
    """
    What rliable may aggregate: the variants that run every task (of the evaluation stage), and the seeds that finished
    every one of those task × variant pairs, provided every pair has at least ``min_runs`` finished runs.

    :param frame: the tidy table
    :param min_runs: finished runs needed per task × variant
    :return: (variants, tasks, seeds, note): ``note`` says why there are no aggregates (None when there are)
    """
    frame = _evaluation_stage(frame)
    tasks = list(frame["task"].unique())
    variants = [v for v in frame["variant"].unique() if set(frame.loc[frame["variant"] == v, "task"]) == set(tasks)]
    if not variants:
        return [], tasks, [], "No rliable aggregates: no variant runs on every task."
    done = frame[frame["finished"] & frame["variant"].isin(variants)]
    counts = done.groupby(["task", "variant"]).size().reindex(pd.MultiIndex.from_product([tasks, variants]), fill_value=0)
    short = counts[counts < min_runs]
    if len(short):
        listed = "; ".join(f"{task} × {variant}: {n}" for (task, variant), n in short.items())
        note = (
            f"No rliable aggregates: they are reported only where every task × variant has at least {min_runs} "
            f"finished runs (from fewer, the IQM is a mean of one or two values and the bootstrap has next to nothing "
            f"to resample). Finished runs below that: {listed}. The per-seed values are shown instead; the paired comparisons "
            "above are the statistics to read at this size."
        )
        return variants, tasks, [], note
    complete = done.groupby("seed")["run_id"].count()
    seeds = sorted(int(s) for s in complete[complete == len(tasks) * len(variants)].index)
    if len(seeds) < min_runs:
        note = (
            f"No rliable aggregates: only {len(seeds)} seeds finished every task for every variant (seeds "
            f"{', '.join(map(str, seeds)) or 'none'}); the paired, stratified bootstrap needs {min_runs}. The per-seed "
            "values are shown instead."
        )
        return variants, tasks, [], note
    return variants, tasks, seeds, None


def score_matrices(frame: pd.DataFrame, variants: Sequence[str], tasks: Sequence[str], seeds: Sequence[int]) -> dict[str, Any]:
    """``variant -> (n_seeds, n_tasks)`` final normalised scores / 100 (rliable's layout; paired across variants)."""
    done = _evaluation_stage(frame)
    done = done[done["finished"]]
    table = done.pivot_table(index="seed", columns=["variant", "task"], values="final_score", aggfunc="first")
    return {variant: np.array([[table.at[s, (variant, t)] / 100.0 for t in tasks] for s in seeds]) for variant in variants}


def profile_thresholds(matrices: dict[str, np.ndarray], n: int = 41) -> np.ndarray:
    """
    Performance-profile thresholds τ from 0 up to the highest score observed (normalised scores / 100 can exceed 1,
    so a fixed [0, 1] would cut the profile off).
    """
    highest = max(float(np.max(m)) for m in matrices.values())
    return np.linspace(0.0, highest if highest > 0 else 1.0, n)


def rliable_aggregates(matrices: dict[str, np.ndarray], baseline: str, reps: int = 2000, seed: int = 0) -> dict[str, Any]:
    """IQM and mean with stratified-bootstrap 95 % CIs; probability of improvement over ``baseline``; profiles."""
    from rliable import library as rly  # the [study] extra: only reports need rliable
    from rliable import metrics

    def aggregates(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    random_state = np.random.RandomState(seed)
    points, intervals = rly.get_interval_estimates(matrices, aggregates, reps=reps, random_state=random_state)
    pairs = {f"{v},{baseline}": (matrices[v], matrices[baseline]) for v in matrices if v != baseline and baseline in matrices}
    poi, poi_ci = (
        rly.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps, random_state=random_state)
        if pairs
        else ({}, {})
    )
    thresholds = profile_thresholds(matrices)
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


def degenerate_intervals(agg: dict[str, Any]) -> list[str]:
    """The rliable intervals of zero width (every bootstrap resample gave the same value), named."""
    found = []
    for variant, interval in agg["intervals"].items():
        for j, metric in enumerate(("IQM", "mean")):
            if is_degenerate(np.asarray(interval)[:, j]):
                found.append(f"{metric} of {variant}")
    for pair, interval in agg["poi_ci"].items():
        if is_degenerate(np.ravel(interval)):
            found.append(f"probability of improvement of {pair.split(',')[0]}")
    return found


# ---------------------------------------------------------------------------------------------------- 4. figures
def _plot_rliable(agg: dict[str, Any], out: Path, caption: str) -> list[Path]:
    from rliable import plot_utils  # the [study] extra: only reports need rliable

    plt = pyplot()
    written = []
    fig, _ = plot_utils.plot_interval_estimates(
        {k: v * 100 for k, v in agg["points"].items()},
        {k: v * 100 for k, v in agg["intervals"].items()},
        metric_names=["IQM", "Mean"],
        algorithms=list(agg["points"]),
        xlabel="normalised score",
    )
    fig.text(0.01, -0.25, caption, fontsize=7, wrap=True)
    save_figure(fig, out / "aggregates.png", bbox_inches="tight")
    written.append(out / "aggregates.png")
    if agg["poi"]:
        ax = plot_utils.plot_probability_of_improvement(agg["poi"], agg["poi_ci"], figsize=(5, 1 + 0.5 * len(agg["poi"])))
        ax.figure.text(0.01, -0.15, caption, fontsize=7, wrap=True)
        save_figure(ax.figure, out / "probability_of_improvement.png", bbox_inches="tight")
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
    save_figure(fig, out / "performance_profiles.png", bbox_inches="tight")
    written.append(out / "performance_profiles.png")
    return written


def _finished_runs(frame: pd.DataFrame, results: Sequence[RunResult], task: str) -> dict[str, list[RunResult]]:
    """variant -> the finished results of ``task``, lowest seed first."""
    rows = frame[frame["finished"] & (frame["task"] == task)].sort_values("seed", kind="stable")
    groups: dict[str, list[RunResult]] = {}
    for i, variant in zip(rows.index, rows["variant"]):
        if results[i].run is not None:
            groups.setdefault(variant, []).append(results[i])
    return groups


def curve_figures(frame: pd.DataFrame, results: Sequence[RunResult], out: Path, provenance: str) -> list[str]:
    """Markdown of the score and dataset-Q curves per task (mean ± s.e. over the finished seeds of each variant)."""
    lines = ["## Average dataset Q-value and score during training", ""]
    for task in frame["task"].unique():
        groups = {variant: [r.run for r in runs] for variant, runs in _finished_runs(frame, results, task).items()}
        if groups:
            path = plot_learning_curves(groups, out / f"curves_{task}.png", title=f"{task} (one run per seed)")
            lines += [f"![{task}]({path.name})", "", f"*{task}: {provenance}*", ""]
    return lines


def uncertainty_figures(
    frame: pd.DataFrame, results: Sequence[RunResult], out: Path, baseline: str, provenance: str
) -> list[str]:
    """Markdown of uncertainty against true model error, as recorded during training by a PnF run of each task."""
    lines = ["## Uncertainty against true model error", ""]
    for task in frame["task"].unique():
        candidates = [r for runs in _finished_runs(frame, results, task).values() for r in runs]
        for result in candidates:
            data = result.run.dynamics_diagnostics if result.run is not None else None
            if result.spec.variant == baseline or data is None or not np.isfinite(data["model_error"][-1]).any():
                continue
            path = plot_uncertainty_vs_error(
                data["uncertainty"][-1],
                data["model_error"][-1],
                float(data["u_low"][-1]),
                float(data["u_high"][-1]),
                out / f"uncertainty_{task}.png",
                title=f"{task} ({result.spec.variant}, seed {result.spec.seed}), step {int(data['timesteps'][-1]):,}",
            )
            caption = f"*{task}, {result.spec.variant} seed {result.spec.seed}. {provenance}*"
            lines += [f"![uncertainty {task}]({path.name})", "", caption, ""]
            break
    if len(lines) == 2:
        lines += ["No finished run other than the baseline has recorded true model errors yet.", ""]
    return lines


# ---------------------------------------------------------------------------------------------------- trained models
# The analyses below need a run's trained model, which a study folder does not commit (nor its stored datasets): on
# another machine only the runs finished there have one. So what they measure on a model is kept beside RESULTS.md
# (committed) and a later report reuses it for the same run instead of needing the model again.


@contextlib.contextmanager
def _stored_dataset(folder: StudyFolder, spec: RunSpec) -> Iterator[str | None]:
    """
    While a run's model loads: the study's stored copy of its dataset, staged as a study job stages it (copied into
    this machine's scratch once, its fingerprint checked, generation forbidden). A report never makes data (for
    walker2d an hour of SAC, and perhaps other data than the runs were trained on), and never writes into the stored
    copy (loading a Minari dataset leaves a cache of its arrays beside it, which would change its fingerprint).

    :return: (yields) the file to load instead of the one ``config.yml`` names (a file dataset), else None
    :raises FileNotFoundError: the stored copy is not here, or is not the copy the run was trained on
    """
    key = folder.dataset_key(spec)
    record = folder.storage.read_json(f"{key}/record.json")
    used = (folder.read_state(spec).get("inputs") or {}).get("dataset")
    if not isinstance(record, dict) or (used and used != record.get("fingerprint")):
        raise FileNotFoundError(f"The stored copy of the dataset {spec.name} was trained on is not in "
                                f"{folder.storage.path(key)}.")  # fmt: skip
    try:
        env, dataset = stage_dataset({"kind": "report", "name": spec.name, "dataset_key": key}, folder.storage, record)
    except JobFailed as exc:
        raise FileNotFoundError(exc.cause) from None
    saved = {name: os.environ.get(name) for name in env}
    try:
        os.environ.update(env)
        yield dataset
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def load_study_model(folder: StudyFolder, result: RunResult) -> Any | None:
    """A finished run's trained model with its dataset, or None where either is not on this machine."""
    if result.run is None:
        return None
    try:
        result.run.model_path()
        with _stored_dataset(folder, result.spec) as dataset:
            return load_run_model(result.run, dataset=dataset)
    except FileNotFoundError:  # the model, or its stored dataset (also DatasetNotAvailableError), is not here
        return None


def _finished_at(folder: StudyFolder, result: RunResult) -> float | None:
    """When the run finished: with its name, what says an analysis recorded for it is of this run's model."""
    return folder.read_state(result.spec).get("finished")


NO_MODEL = (
    "No finished run's model is on this machine and no earlier report recorded this for one (models are not committed "
    "with a study folder): a report made where the runs finished has it."
)
#: Rollout horizons of the nearest-neighbour histograms (the paper's Figure 6).
NN_HORIZONS = (1, 5, 10)


def read_nn_distances(path: Path) -> tuple[dict[str, Any], dict[str, dict[int, np.ndarray]]]:
    """The distances an earlier report measured (``nn_distances_TASK.npz``): its settings and variant -> horizon -> values."""
    if not path.is_file():
        return {}, {}
    with np.load(path) as recorded:
        meta = json.loads(str(recorded["meta"]))
        return meta, {v: {h: recorded[f"{v}|h{h}"] for h in meta["horizons"]} for v in meta["runs"]}


def write_nn_distances(path: Path, meta: dict[str, Any], distances: dict[str, dict[int, np.ndarray]]) -> None:
    arrays = {f"{v}|h{h}": np.asarray(d, dtype=np.float32) for v, per_h in distances.items() for h, d in per_h.items()}
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as handle:
        np.savez_compressed(handle, meta=np.array(json.dumps(meta)), **arrays)


def _nn_settings(n_starts: int) -> str:
    """The key of one measurement setting in ``nn_medians_TASK.json``: medians of other settings are not comparable."""
    return f"n_starts={n_starts}, horizons={','.join(map(str, NN_HORIZONS))}"


def read_nn_medians(path: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """
    The per-run medians earlier reports measured (``nn_medians_TASK.json``): setting (:func:`_nn_settings`) -> run
    name -> ``{"finished", "medians": {horizon: median or None}, "counts": {horizon: states}}``.
    """
    return dict(json.loads(path.read_text()).get("settings", {})) if path.is_file() else {}


def _medians_entry(distances: dict[int, np.ndarray], finished: float | None) -> dict[str, Any]:
    return {
        "finished": finished,
        "medians": {str(h): float(np.median(d)) if len(d) else None for h, d in distances.items()},
        "counts": {str(h): len(d) for h, d in distances.items()},
    }


def nn_median_table(
    folder: StudyFolder,
    frame: pd.DataFrame,
    results: Sequence[RunResult],
    out: Path,
    n_starts: int,
    measured: dict[str, dict[int, np.ndarray]] | None = None,
    load_models: bool = True,
) -> pd.DataFrame:
    """
    The median nearest-neighbour distance of every finished evaluation-stage run of COMBO, PnF-Qgrad and PnF-Rand
    whose model is on this machine or whose median an earlier report recorded (``nn_medians_TASK.json`` beside
    RESULTS.md, merged; medians of other settings are kept beside): one value per run, so question 4 compares the
    variants over seeds as the other questions do.

    :param measured: run name -> distances already measured by this report (the histograms' runs)
    :param load_models: measure the runs not recorded yet (False: the records only)
    :return: the tidy table's columns ``task, variant, stage, seed, finished`` and ``nn_median_hH`` per horizon
    """
    evaluation = _evaluation_stage(frame)
    measured = measured or {}
    setting = _nn_settings(n_starts)
    rows = []
    for task in evaluation["task"].unique():
        path = out / f"nn_medians_{task}.json"
        settings = read_nn_medians(path)
        recorded = dict(settings.get(setting, {}))
        changed = False
        groups = _finished_runs(evaluation, results, task)
        for variant in (BASELINE, *NN_COMPARED):
            for result in groups.get(variant, []):
                name, finished = result.spec.name, _finished_at(folder, result)
                entry = recorded.get(name)
                if entry is None or entry.get("finished") != finished:
                    distances = measured.get(name)
                    if distances is None:
                        model = load_study_model(folder, result) if load_models else None
                        if model is None:
                            continue
                        distances = unseen_state_distances(model, horizons=NN_HORIZONS, n_starts=n_starts, task=task)
                    entry = recorded[name] = _medians_entry(distances, finished)
                    changed = True
                medians = {f"nn_median_h{h}": entry["medians"].get(str(h)) for h in NN_HORIZONS}
                # the evaluation stage's label: a chosen tuning run is also a seed of the evaluation stage
                rows.append(dict(task=task, variant=variant, stage=evaluation["stage"].iloc[-1], seed=result.spec.seed,
                                 finished=True, **{k: math.nan if v is None else v for k, v in medians.items()}))  # fmt: skip
        if changed:
            text = json.dumps({"settings": {**settings, setting: recorded}}, indent=1, sort_keys=True)
            write_text_atomic(path, text)
    columns = ["task", "variant", "stage", "seed", "finished", *(f"nn_median_h{h}" for h in NN_HORIZONS)]
    return pd.DataFrame(rows, columns=columns)


def nn_figures(
    folder: StudyFolder,
    frame: pd.DataFrame,
    results: Sequence[RunResult],
    variants: Sequence[str],
    out: Path,
    n_starts: int,
    provenance: str,
) -> tuple[list[str], pd.DataFrame]:
    """
    Markdown of the nearest-neighbour histograms per task, one run per variant: its lowest finished seed whose distances
    an earlier report recorded (``nn_distances_TASK.npz`` beside RESULTS.md) or whose model is on this machine; and
    every run's medians (:func:`nn_median_table`), for question 4.
    """
    lines = ["## Distance of unseen rollout states from the data", ""]
    measured: dict[str, dict[int, np.ndarray]] = {}  # run name -> distances, for the medians
    for task in frame["task"].unique():
        groups = _finished_runs(frame, results, task)
        record = out / f"nn_distances_{task}.npz"
        meta, recorded = read_nn_distances(record)
        # measured with other settings: not comparable with what is measured now, and kept as it is
        same_settings = meta.get("n_starts") == n_starts and meta.get("horizons") == list(NN_HORIZONS)
        entries = {v: e if isinstance(e, dict) else {"run": e} for v, e in meta.get("runs", {}).items()}
        distances: dict[str, dict[int, np.ndarray]] = {}
        used: dict[str, dict[str, Any]] = {}
        for variant in variants:
            for result in groups.get(variant, []):
                entry = {"run": result.spec.name, "finished": _finished_at(folder, result)}
                earlier = entries.get(variant, {})
                same_run = earlier.get("run") == entry["run"] and earlier.get("finished") in (None, entry["finished"])
                if same_settings and same_run:
                    distances[variant] = recorded[variant]
                elif (model := load_study_model(folder, result)) is not None:
                    distances[variant] = unseen_state_distances(model, horizons=NN_HORIZONS, n_starts=n_starts, task=task)
                else:
                    continue
                used[variant] = entry
                measured[result.spec.name] = distances[variant]
                break
        if not distances:
            continue
        if not meta or (same_settings and any(entries.get(v) != e for v, e in used.items())):
            kept = {v: e for v, e in entries.items() if v not in used} if same_settings else {}  # other variants stay
            write_nn_distances(record, {"n_starts": n_starts, "horizons": list(NN_HORIZONS), "runs": {**kept, **used}},
                               {**{v: recorded[v] for v in kept}, **distances})  # fmt: skip
        path = plot_nn_distances(distances, out / f"nn_distances_{task}.png", title=f"{task}: nearest-neighbour distance")
        missing = [v for v in variants if v in groups and v not in used]
        caption = (
            f"{task}, one run per variant ({'; '.join(e['run'] for e in used.values())}: the lowest finished seed whose "
            "model or recorded "
            f"distances are here), {n_starts} rollout starts, f_aug = 1 for PnF. Counted, for every variant alike: the "
            "states the model predicted at rollout steps 1..H (the unseen states visited by model rollouts, as the "
            "paper's Figure 6), not the start states; states in the dataset (distance 0) left out. Distances: "
            f"`{record.name}`."
            + (
                f" Not shown: {', '.join(missing)} (no model of a finished run on this machine, none recorded: models "
                "are not committed)."
                if missing
                else ""
            )
        )
        medians = [f"| {variant} | {used[variant]['run']} | "
                   + " | ".join(f"{np.median(d[h]):.3g} ({len(d[h])})" if len(d[h]) else "—" for h in NN_HORIZONS) + " |"
                   for variant, d in distances.items()]  # fmt: skip
        lines += [
            f"![nn {task}]({path.name})",
            "",
            f"*{caption} {provenance}*",
            "",
            "| variant | run | " + " | ".join(f"median distance, horizon {h} (states)" for h in NN_HORIZONS) + " |",
            "| --- " * (2 + len(NN_HORIZONS)) + "|",
            *medians,
            "",
        ]
    if len(lines) == 2:
        lines += [NO_MODEL, ""]
    return lines, nn_median_table(folder, frame, results, out, n_starts, measured)


def _filter_response_candidates(frame: pd.DataFrame, results: Sequence[RunResult], task: str) -> list[RunResult]:
    """The runs whose model the filter may be probed on, best first: a finished PnF-Qgrad run (evaluation stage first,
    lowest seed), then any finished COMBOPnF run of ``task`` (its critic gives the Q-gradient direction all the same)."""
    runs = [r for group in _finished_runs(frame, results, task).values() for r in group if r.spec.algo == "combo_pnf"]

    def rank(result: RunResult) -> tuple[int, int, int]:
        qgrad = result.spec.hyperparams.get("perturbation", "qgrad") == "qgrad" and "sign" not in result.spec.hyperparams
        return (not qgrad, result.spec.stage != "evaluate", result.spec.seed)

    return sorted(runs, key=rank)


def _filter_response(folder: StudyFolder, candidates: Sequence[RunResult], record: Path) -> tuple[RunResult, dict] | None:
    """
    The filter's response on the best candidate whose response an earlier report recorded (``record``) or whose model
    is on this machine (measured now and recorded).
    """
    earlier = json.loads(record.read_text()) if record.is_file() else {}
    for result in candidates:
        finished = _finished_at(folder, result)
        if earlier.get("run") == result.spec.name and earlier.get("finished") in (None, finished):
            rows = [{k: math.nan if v is None else v for k, v in row.items()} for row in earlier["rows"]]
            return result, {**earlier, "rows": rows}
        model = load_study_model(folder, result)
        if model is not None:
            response = measure_filter_response(model, result.spec.task, perturbations=("qgrad",))
            write_text_atomic(record, response_json(response, run=result.spec.name, finished=finished))
            return result, response
    return None


def filter_figures(
    folder: StudyFolder, frame: pd.DataFrame, results: Sequence[RunResult], out: Path, provenance: str
) -> list[str]:
    """
    Markdown of PnF's filter against the step size per task (:func:`~sb3_pnf.analysis.filter_response.filter_response`
    on one trained COMBOPnF model): the share of Q-gradient candidates the band keeps, the true model error of all
    and of the kept ones, and on mazes the share inside a wall. JSON and PNG beside RESULTS.md; the JSON is what a
    later report shows for the same run when its model is no longer on the machine.
    """
    lines = ["## PnF's filter against the step size", ""]
    for task in frame["task"].unique():
        found = _filter_response(folder, _filter_response_candidates(frame, results, task),
                                 out / f"filter_response_{task}.json")  # fmt: skip
        if found is None:
            continue
        chosen, response = found
        path = plot_filter_response(response, out / f"filter_response_{task}.png", title=f"{task}: {chosen.spec.name}")
        walls = "wall_share" in response["rows"][0]
        unstable = any(r.get("share_unstable", 0.0) > 0 for r in response["rows"])
        header = (
            "| δmax | mean move | kept by the band | above it | true error, all / kept |"
            + (" in a wall, all / kept |" if walls else "")
            + (" the simulator cannot step |" if unstable else "")
        )
        table = [header, "| --- " * (5 + walls + unstable) + "|"]
        for r in response["rows"]:
            delta = "0 (seen states)" if r["perturbation"] == "seen" else f"{r['delta_max']:g}"
            row = (
                f"| {delta} | {r['mean_move']:.3g} | {r['share_mid']:.2f} | {r['share_high']:.2f} | "
                f"{r['mean_error']:.2g} / {r['mean_error_kept']:.2g} |"
            )
            row += f" {r['wall_share']:.2f} / {r['wall_share_kept']:.2f} |" if walls else ""
            table.append(row + (f" {r['share_unstable']:.2f} |" if unstable else ""))
        caption = (
            f"{task}: 1 000 dataset states moved by one Q-gradient step of each δmax of this model's critic "
            "(every candidate, no filter), their uncertainty against the band of the seen states (the filter keeps "
            "those inside it), and the true one-step model error from the simulator. If the kept share stays at the "
            "seen states' while the error grows, the filter cannot tell moved states from seen ones."
            + (
                " States the simulator cannot step (MuJoCo finds them unstable: they cannot occur) have no true error: "
                "the error columns are over the others."
                if unstable
                else ""
            )
        )
        lines += [f"### {task}: the model of {chosen.spec.name}", "", f"Recorded in `filter_response_{task}.json`.", "",
                  *table, ""]  # fmt: skip
        lines += [f"![filter {task}]({path.name})", "", f"*{caption} {provenance}*", ""]
    return lines if len(lines) > 2 else [*lines, NO_MODEL, ""]


def sign_figures(frame: pd.DataFrame, study: Study, out: Path, provenance: str) -> list[str]:
    """Markdown of the sign-ablation bars: every variant on the tasks where sign variants ran."""
    signed = {name for name, v in study.variants.items() if "sign" in v.hyperparams}
    sign_tasks = [t for t in frame["task"].unique() if ((frame["task"] == t) & frame["variant"].isin(signed)).any()]
    lines = ["## Sign of the perturbation", ""] if sign_tasks else []
    for task in sign_tasks:
        rows = frame[frame["task"] == task]
        values = {
            variant: rows.loc[(rows["variant"] == variant) & rows["finished"], "final_score"].tolist()
            for variant in rows["variant"].unique()
        }
        path = plot_final_score_bars(values, out / f"sign_ablation_{task}.png", title=f"{task}: final normalised score")
        lines += [f"![sign {task}]({path.name})", "", f"*{task}. {provenance}*", ""]
    return lines


# ---------------------------------------------------------------------------------------------------- 5. Markdown
def _markdown_value(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return "—" if not np.isfinite(value) else f"{value:.1f}"
    if value is None or value is pd.NA:
        return "—"
    return str(value).replace("|", "\\|")


def markdown_table(table: pd.DataFrame, index: bool = True) -> str:
    """A DataFrame as a Markdown table (the index as the first column unless ``index=False``)."""
    if index:
        table = table.reset_index()
    header = [str(c) for c in table.columns]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(_markdown_value(v) for v in row) + " |" for row in table.itertuples(index=False)]
    return "\n".join(lines)


def _interval_text(point: float, interval: np.ndarray) -> str:
    return f"{100 * point:.1f} [{100 * interval[0]:.1f}, {100 * interval[1]:.1f}]"


def _p_text(p: float, n: int) -> str:
    return "—" if n < 2 else f"{p:.3f}"


def _comparison_row(row: pd.Series, baseline: str, with_stage: bool) -> dict[str, str]:
    """One paired comparison as Markdown cells."""
    level = round(100 * row["confidence"])
    if row["n"] < 2:
        t_text = boot_text = "no interval from one seed"
    else:
        t_text = f"[{row['t_low']:+.1f}, {row['t_high']:+.1f}]"
        boot_text = (
            "degenerate (every resample equal)"
            if row["boot_degenerate"]
            else f"[{row['boot_low']:+.1f}, {row['boot_high']:+.1f}]"
        )
    cells = {"task": row["task"] + (f" ({row['stage']})" if with_stage else ""), "variant": row["variant"]}
    other_copy = set(row.get("other_copy_seeds") or [])
    cells.update(
        {
            "seeds": ", ".join(f"{seed}{OTHER_COPY_MARK if seed in other_copy else ''}" for seed in row["seeds"]),
            "mean difference": f"{row['mean']:+.2f}",
            f"{level} % t interval (n−1 df)": t_text,
            f"{level} % paired bootstrap": boot_text,
            "p two-sided": _p_text(row["p_two_sided"], row["n"]),
            f"p (> {baseline})": _p_text(row["p_greater"], row["n"]),
            f"p (< {baseline})": _p_text(row["p_less"], row["n"]),
        }
    )
    return cells


def paired_section(comparisons: pd.DataFrame, baseline: str, what: str) -> list[str]:
    """Markdown of the paired comparisons of one quantity, with what cannot be concluded from few seeds."""
    if comparisons.empty:
        return [f"{what}: no seed has finished both a variant and {baseline} yet.", ""]
    with_stage = comparisons["stage"].nunique() > 1
    table = pd.DataFrame([_comparison_row(row, baseline, with_stage) for _, row in comparisons.iterrows()])
    lines = [f"{what}, variant minus {baseline} on the same seeds:", "", markdown_table(table, index=False), ""]
    crossed = [(r.task, r.variant, r.other_copy_seeds) for r in comparisons.itertuples() if r.other_copy_seeds]
    if crossed:
        named = "; ".join(f"{variant} on {task}: seed {', '.join(map(str, seeds))}" for task, variant, seeds in crossed)
        lines += [
            f"{OTHER_COPY_MARK} The two runs of this seed were trained on different copies of the same dataset recipe "
            f"({named}; the copies are in the Inputs section and `RESULTS.csv`, column `dataset`): the difference "
            "compares the copies as well as the variants.",
            "",
        ]
    degenerate = comparisons[comparisons["boot_degenerate"]]
    if len(degenerate):
        named = ", ".join(f"{r.variant} on {r.task}" for r in degenerate.itertuples())
        lines += [
            f"Degenerate bootstrap ({named}): every paired difference is the same, so every resample gives the same mean "
            "and the interval has zero width; that is a property of the few values, not certainty.",
            "",
        ]
    n_max = int(comparisons["n"].max())
    exact = "exact (every one of the 2^n sign flips)" if n_max <= EXACT_MAX_N else "exact up to 16 seeds, else Monte Carlo"
    lines += [
        f"Sign-flip p-values: {exact}; one-sided, the share of sign flips whose mean difference is ≥ (p >) or ≤ (p <) "
        "the observed one, the observed included (so the two can add up to more than 1). With n seeds the smallest "
        f"possible p-value is 2^(1−n) two-sided, 2^(−n) one-sided: {2.0 ** (1 - n_max):.3f} and {2.0**-n_max:.3f} at "
        f"the {n_max} seed(s) of the longest comparison here.",
        "",
    ]
    if comparisons.loc[comparisons["n"] >= 2, "n"].lt(MIN_RUNS_FOR_AGGREGATES).any():
        lines += [
            "The percentile bootstrap never reaches beyond the observed differences (from 2 seeds it is their range), so "
            f"below {MIN_RUNS_FOR_AGGREGATES} seeds it is too narrow: read the t interval.",
            "",
        ]
    return lines


def _per_seed_lines(frame: pd.DataFrame, variants: Sequence[str]) -> list[str]:
    """Markdown of every finished run's final score (evaluation stage, tasks × seeds as rows, variants as columns)."""
    done = _evaluation_stage(frame)
    done = done[done["finished"] & done["variant"].isin(variants)]
    if not len(done):
        return []
    per_seed = done.pivot_table(index=["task", "seed"], columns="variant", values="final_score", aggfunc="first")
    per_seed = per_seed.reindex(columns=[v for v in variants if v in per_seed.columns]).rename_axis(columns=None)
    return ["Final normalised score of each finished run:", "", markdown_table(per_seed), ""]


def aggregates_section(
    frame: pd.DataFrame, baseline: str, out: Path, reps: int, steps: int, machine: str
) -> tuple[list[str], list[str]]:
    """Markdown of the rliable aggregates, or of the per-seed values and why there are no aggregates."""
    variants, tasks, seeds, note = aggregate_gate(frame)
    lines = ["## Aggregates across tasks and seeds (rliable)", ""]
    if note is not None:
        return [*lines, note, "", *_per_seed_lines(frame, variants)], variants
    agg = rliable_aggregates(score_matrices(frame, variants, tasks, seeds), baseline, reps=reps)
    caption = (
        f"{', '.join(variants)} on {', '.join(tasks)}; seeds {', '.join(map(str, seeds))}; {steps:,} steps; stratified "
        f"bootstrap ({reps} reps), 95 % CIs; profile thresholds 0 to the highest score. {machine}."
    )
    figures = _plot_rliable(agg, out, caption)
    lines += [
        f"Tasks: {', '.join(tasks)}. Seeds that finished every task for every variant: {', '.join(map(str, seeds))}. "
        f"Stratified bootstrap with {reps} repetitions, 95 % CIs.",
        "",
        "| variant | IQM [95 % CI] | mean [95 % CI] |",
        "| --- | --- | --- |",
    ]
    for variant, point in agg["points"].items():
        ci = agg["intervals"][variant]
        lines.append(f"| {variant} | {_interval_text(point[0], ci[:, 0])} | {_interval_text(point[1], ci[:, 1])} |")
    if agg["poi"]:
        lines += ["", f"Probability of improvement over {baseline} (P(X > {baseline}) [95 % CI]):", ""]
        for pair, value in agg["poi"].items():
            low, high = np.ravel(agg["poi_ci"][pair])
            lines.append(f"* {pair.split(',')[0]}: {float(np.ravel(value)[0]):.2f} [{low:.2f}, {high:.2f}]")
    degenerate = degenerate_intervals(agg)
    if degenerate:
        lines += [
            "",
            f"Degenerate bootstrap distributions ({'; '.join(degenerate)}): every resample gave the same value, so the "
            "interval has zero width. It reflects the few runs (e.g. all of one variant's runs below all of the "
            "other's in every resample), not certainty.",
        ]
    top = 100 * float(agg["thresholds"][-1])
    lines += ["", f"Performance profiles over thresholds τ from 0 to {top:.1f}, the highest score observed.", ""]
    return [*lines, *(f"![{p.stem}]({p.name})" for p in figures), ""], variants


def resolve_baseline(study: Study, baseline: str | None) -> str:
    """
    The variant every other one is compared with: ``baseline`` where given, else COMBO, else (a study without COMBO,
    e.g. one that only compares PnF variants) the first variant of the evaluation stage's runs that runs every task.
    A variant still waiting for its tuning choice is accepted by name (its runs come once tuning has chosen).

    :raises StudyError: ``baseline`` was given and is not a variant of the study
    """
    variants = list(dict.fromkeys([*(r.variant for r in study.runs), *(w.variant for w in study.waiting)]))
    if baseline is None:
        if BASELINE in variants:
            return BASELINE
        last = study.runs[-1].stage if study.runs else None
        evaluation = [r for r in study.runs if r.stage == last]
        tasks = {r.task for r in evaluation}
        everywhere = [v for v in dict.fromkeys(r.variant for r in evaluation) if {r.task for r in evaluation
                      if r.variant == v} == tasks]  # fmt: skip
        return (everywhere or variants or list(study.variants))[0]
    if baseline not in variants:
        raise StudyError(
            f"--baseline {baseline!r} is not a variant of the study {study.name!r} ({study.path}); its variants are: "
            f"{', '.join(variants)}."
        )
    return baseline


def _provenance(study: Study, command: str, machine: str) -> str:
    seeds = ", ".join(str(s) for s in study.seeds)
    return (
        f"Study `{study.name}` ({study.path.name}), seeds {seeds}, {study.budget.n_timesteps:,} gradient steps per run, "
        f"final evaluation over {study.budget.eval_episodes} episodes. Machine: {machine}. Made by `{command}` on "
        f"{time.strftime('%Y-%m-%d')}."
    )


def _tables_section(
    frame: pd.DataFrame, baseline: str, reps: int, waiting: set[tuple[str, str]] | frozenset = frozenset()
) -> list[str]:
    """Markdown of the Table-1 layouts and the paired comparisons against the baseline."""
    return [
        "## Final normalised score (mean ± s.e. over seeds; number of finished seeds)",
        "",
        "The layout of the paper's Table 1. Every run's final values: `RESULTS.csv`. — : planned, no seed finished yet; "
        "n/a: not planned on that task; waits for tuning: planned once its tuning group has chosen.",
        "",
        *stage_tables(frame, waiting=waiting),
        "## Final average dataset Q-value (mean ± s.e. over seeds; number of finished seeds)",
        "",
        "The paper's claim: PnF gives a lower average dataset Q-value than COMBO on the same data.",
        "",
        *stage_tables(frame, key="final_dataset_q", waiting=waiting),
        f"## Outcome: each variant against {baseline} on the same seeds (and the same dynamics model)",
        "",
        *paired_section(paired_comparisons(frame, baseline, reps=reps), baseline, "Final normalised score"),
        *paired_section(
            paired_comparisons(frame, baseline, key="final_dataset_q", reps=reps),
            baseline,
            "Final average dataset Q-value (the paper expects PnF below COMBO)",
        ),
    ]


#: The paper's four questions (its Experiments section) and the controls' question, each as the paired comparisons
#: that answer it: (variant, compared with, quantity).
QUESTIONS: tuple[tuple[str, tuple[tuple[str, str, str], ...]], ...] = (
    (
        "1. Does PnF improve offline RL over the baseline (COMBO)?",
        (("PnF-Qgrad", "COMBO", "final_score"), ("PnF-Qgrad", "COMBO", "final_dataset_q")),
    ),
    (
        "2. Does the Q-gradient direction matter (against random directions)?",
        (("PnF-Qgrad", "PnF-Rand", "final_score"), ("PnF-Qgrad", "PnF-Rand", "final_dataset_q")),
    ),
    (
        "3. Does the sign of the perturbation matter?",
        (("PnF-Qgrad", "PnF +ve only", "final_score"), ("PnF-Qgrad", "PnF -ve only", "final_score")),
    ),
    (
        "Controls: is it the filter or the perturbation?",
        (
            ("Filter only", "COMBO", "final_score"),
            ("Filter only", "COMBO", "final_dataset_q"),
            ("PnF-Qgrad", "Filter only", "final_score"),
            ("PnF-Qgrad", "Filter only", "final_dataset_q"),
            ("PnF-Qgrad", "Perturb only", "final_score"),
            ("PnF-Qgrad", "Perturb only", "final_dataset_q"),
        ),
    ),
)
_QUANTITY = {
    "final_score": "final normalised score",
    "final_dataset_q": "final average dataset Q-value",
    **{f"nn_median_h{h}": f"median nearest-neighbour distance of the unseen states at horizon {h}" for h in NN_HORIZONS},
}


def _verdict(row: pd.Series | None, variant: str) -> str:
    """What a paired comparison resolves, in a few words (the summary of :func:`questions_section`)."""
    if row is None:
        return "no paired seed yet"
    if row["n"] < 2:
        return "one seed only"
    if row["t_low"] > 0 or row["t_high"] < 0:
        return f"{variant} *{'higher' if row['t_low'] > 0 else 'lower'}*"
    return "not resolved"


def _answer(row: pd.Series | None, variant: str, other: str, key: str, task: str, fmt: str = "+.2f") -> str:
    """One sentence: the paired difference, its t interval, its p-value and what it resolves."""
    what = f"{variant} − {other}, {_QUANTITY[key]}, on {task}"
    f = fmt
    if row is None:
        return f"* {what}: no seed has finished both yet."
    if row["n"] < 2:
        return f"* {what}: {row['mean']:{f}} from one seed: no interval, no conclusion."
    if row["t_low"] > 0 or row["t_high"] < 0:
        verdict = f"{variant} is {'higher' if row['t_low'] > 0 else 'lower'} (the t interval excludes 0"
        # The sign-flip test makes no normality assumption; with few seeds it cannot reach small p-values at all.
        smallest = 2.0 ** (1 - row["n"])
        if row["p_two_sided"] <= 0.05:
            verdict += "; so does the sign-flip test)"
        elif row["p_two_sided"] <= smallest:
            verdict += (
                f"; every seed agrees in sign, which at {row['n']} seeds is the sign-flip test's smallest p-value, "
                f"{smallest:.3g}: it cannot reach 0.05 below 6 seeds)"
            )
        else:
            verdict += "; the seeds disagree in sign and the sign-flip test does not confirm it)"
    else:
        verdict = "no difference resolved at this number of seeds"
    level = round(100 * row["confidence"])
    crossed = list(row.get("other_copy_seeds") or [])
    copies = f" (seed {', '.join(map(str, crossed))}: the two runs on different copies of the dataset)" if crossed else ""
    return (
        f"* {what}: {row['mean']:{f}}, {level} % t interval [{row['t_low']:{f}}, {row['t_high']:{f}}] over "
        f"{row['n']} paired seeds{copies}, sign-flip p = {row['p_two_sided']:.3f} (two-sided): {verdict}."
    )


def perturbation_section(frame: pd.DataFrame) -> list[str]:
    """
    Markdown: how far each PnF variant (and tuning configuration) moved its start states and how many candidates the
    filter kept, mean ± s.e. over the finished seeds (:func:`pnf_summary`): whether a configuration perturbs at all.
    """
    rows = frame[frame["finished"] & frame["pnf_mean_distance"].notna()]
    if rows.empty:
        return []

    def cell(values: pd.Series, digits: str) -> str:
        values = values.dropna().tolist()
        if not values:  # a run that logged distances but no acceptance rate
            return "—"
        if len(values) == 1:
            return f"{values[0]:{digits}} (1)"
        mean, se = mean_stderr(values)
        return f"{mean:{digits}} ± {se:{digits}} ({len(values)})"

    table = (
        rows.groupby(["task", "variant"], sort=False)
        .agg(
            mean_distance=("pnf_mean_distance", lambda v: cell(v, ".3g")),
            final_distance=("pnf_final_distance", lambda v: cell(v, ".3g")),
            acceptance=("pnf_acceptance_rate", lambda v: cell(v, ".2f")),
        )
        .reset_index()
        .rename(
            columns={
                "mean_distance": "mean L2 move of the kept states, over the run's rollouts",
                "final_distance": "at the last rollout",
                "acceptance": "filter acceptance rate",
            }
        )
    )
    return [
        "## How far PnF moved the start states",
        "",
        "Per run: the mean L2 distance of the augmented start states from the seen states they were made from (the "
        "moves grow with the Q scale during training: the last rollout's is beside it), and the share of candidates "
        "the uncertainty filter kept; mean ± s.e. over the finished seeds (their number in brackets). Filter only "
        "moves nothing by construction; an acceptance rate equal to the band's width means the filter, not the "
        "perturbation, decides. From each run's TensorBoard events, kept in `pnf_summary.json` beside it.",
        "",
        markdown_table(table, index=False),
        "",
    ]


#: A task where no variant's mean final normalised score reaches this (0: a random policy, 100: an expert) is at the
#: floor: every policy fails there, and score differences say little about the methods.
FLOOR_SCORE = 10.0


def floor_lines(evaluation: pd.DataFrame) -> list[str]:
    """Sentences naming the tasks whose every variant scores near a random policy (with two or more seeds finished)."""
    done = evaluation[evaluation["finished"] & evaluation["final_score"].notna()]
    lines = []
    for task, rows in done.groupby("task", sort=False):
        means = rows.groupby("variant")["final_score"].agg(["mean", "count"])
        if (means["count"] >= 2).any() and (means["mean"] < FLOOR_SCORE).all():
            best = means["mean"].idxmax()
            lines.append(
                f"At the floor on {task}: no variant's mean final score reaches {FLOOR_SCORE:g} (0 is a random policy, "
                f"100 an expert; of the {len(means)} variants with finished runs the highest is {best}'s, "
                f"{means.loc[best, 'mean']:.1f}): every policy fails there at "
                "this scale, so its score comparisons say little about the methods; its dataset Q-value comparisons "
                "still say what PnF did to the critic."
            )
    return lines


def questions_section(
    frame: pd.DataFrame,
    reps: int,
    waiting: set[tuple[str, str]] | frozenset = frozenset(),
    nn_distances: bool = True,
    nn_medians: pd.DataFrame | None = None,
) -> list[str]:
    """
    Markdown: each of the paper's questions (and the controls') answered in sentences from the paired comparisons of
    the evaluation stage, with intervals and the scale they hold at; question 4 from each run's median distance of its
    unseen states (``nn_medians``, :func:`nn_median_table`), paired on seeds, and the histograms.

    :param waiting: the (task, variant) pairs that wait for a tuning choice (said as such)
    :param nn_distances: whether the report has the nearest-neighbour histograms
    :param nn_medians: the per-run medians (None: not measured)
    """
    evaluation = _evaluation_stage(frame)
    present = set(evaluation["variant"]) | {variant for _, variant in waiting}
    lines = ["## The paper's questions, answered by this study", ""]
    summary = []
    for question, pairs in QUESTIONS:
        sentences = []
        for variant, other, key in pairs:
            if variant not in present or other not in present:
                continue
            table = paired_comparisons(evaluation, other, key=key, reps=reps)
            rows = table[table["variant"] == variant] if len(table) else table
            tasks = [*evaluation["task"].unique(), *(task for task, _ in sorted(waiting))]
            verdicts: dict[str, list[str]] = {}  # verdict -> tasks
            for task in dict.fromkeys(tasks):
                planned = {v for t, v in waiting if t == task} | set(evaluation.loc[evaluation["task"] == task, "variant"])
                if variant not in planned or other not in planned:
                    continue
                if (task, variant) in waiting or (task, other) in waiting:
                    what = f"{variant} − {other}, {_QUANTITY[key]}, on {task}"
                    sentences.append(f"* {what}: waits for the tuning choice.")
                    verdicts.setdefault("waits for tuning", []).append(task)
                    continue
                match = rows[rows["task"] == task] if len(rows) else rows
                row = match.iloc[0] if len(match) else None
                sentences.append(_answer(row, variant, other, key, task))
                verdicts.setdefault(_verdict(row, variant), []).append(task if row is None else f"{task} ({row['n']})")
            if verdicts:
                said = "; ".join(f"{verdict} on {', '.join(where)}" for verdict, where in verdicts.items())
                label = f"Q{question.split('.')[0]}" if question[0].isdigit() else "Controls"
                summary.append(f"* {label} · {variant} vs {other}, {_QUANTITY[key]}: {said}.")
        if sentences:
            lines += [f"**{question}**", "", *sentences, ""]
    histograms = (
        "The nearest-neighbour histograms below show one run per variant (states predicted by model rollouts, every "
        "variant counted alike)."
        if nn_distances
        else "Histograms not in this report: it was made with `--no-nn`; the same command without it draws them and "
        "measures the runs not recorded yet (it loads the model of every finished run of COMBO, PnF-Qgrad and PnF-Rand)."
    )
    distance_lines, distance_summary = _distance_answers(nn_medians, reps)
    summary += distance_summary
    floor = floor_lines(evaluation)
    if summary:
        lines[2:2] = [
            "In short (each comparison per task, with its number of paired seeds; *higher* / *lower*: the 95 % t "
            "interval of the paired difference excludes 0; the sentences below give the intervals and p-values):",
            "",
            *summary,
            "",
            *floor,
            *([""] if floor else []),
        ]
    lines += [f"**4. How far from the data are the unseen states?** {histograms}", "", *distance_lines]
    lines += [
        f"Scale: these runs are {int(frame['steps'].max()) if frame['steps'].notna().any() else 0:,} gradient steps "
        "on this study's reduced datasets and networks; an answer holds at that scale, not at the paper's.",
        "",
    ]
    return lines if summary else [*lines, *floor, *([""] if floor else [])]


def _distance_answers(medians: pd.DataFrame | None, reps: int) -> tuple[list[str], list[str]]:
    """
    Question 4 over seeds: PnF's median distance of its unseen states at the longest horizon against COMBO's.

    :return: the Markdown, and its lines for the summary of :func:`questions_section`
    """
    if medians is None:
        return [], []
    key = f"nn_median_h{max(NN_HORIZONS)}"
    table = paired_comparisons(medians, BASELINE, key=key, reps=reps) if len(medians) else pd.DataFrame()
    sentences = []
    verdicts: dict[str, dict[str, list[str]]] = {}  # variant -> verdict -> tasks
    for task in medians["task"].unique():
        present = set(medians.loc[medians["task"] == task, "variant"])
        for variant in NN_COMPARED:
            match = table[(table["task"] == task) & (table["variant"] == variant)] if len(table) else table
            if len(match):
                sentences.append(_answer(match.iloc[0], variant, BASELINE, key, task, fmt="+.3g"))
                verdict = _verdict(match.iloc[0], variant)
                verdicts.setdefault(variant, {}).setdefault(verdict, []).append(f"{task} ({match.iloc[0]['n']})")
            elif variant in present or BASELINE in present:
                missing = [v for v in (variant, BASELINE) if v not in present]
                why = (f"{missing[0]}: no model of a finished run on this machine, none recorded" if missing
                       else "they are known for different seeds")  # fmt: skip
                what = f"{variant} − {BASELINE}, {_QUANTITY[key]}, on {task}"
                sentences.append(f"* {what}: no seed has the distances of both here ({why}).")
    if not sentences:
        return [], []
    summary = [
        f"* Q4 · {variant} vs {BASELINE}, {_QUANTITY[key]}: "
        + "; ".join(f"{verdict} on {', '.join(where)}" for verdict, where in by_verdict.items())
        + "."
        for variant, by_verdict in verdicts.items()
    ]
    return [
        "Per run, the median distance of the states its model predicted, one value per run, paired on the seeds where "
        "both runs have one (every finished run whose model was on the machine of a report, which recorded it in "
        "`nn_medians_TASK.json`):",
        "",
        *sentences,
        "",
    ], summary


def reproductions(folder: StudyFolder, spec: RunSpec) -> list[dict[str, Any]]:
    """Every ``python -m sb3_pnf.study reproduce`` of a run, oldest first (``reproduced.json`` beside its files)."""
    record = folder.storage.read_json(folder.reproduction_key(spec))
    if isinstance(record, dict):  # one attempt, as the first version wrote it
        record = [record]
    return [r for r in record or [] if isinstance(r, dict)]


def inputs_section(folder: StudyFolder, directory: str | os.PathLike = "DIR") -> list[str]:
    """
    Markdown of the inputs the finished runs were trained on, from their state records: one copy of each dataset and
    of each seed's dynamics model, or the runs that were trained on each copy (a dataset or dynamics model made again
    on another machine and accepted with ``--accept-new-inputs``). For runs trained before fits were fingerprinted, a
    fit made again after such a run started (a new machine) is all that can be told, unless ``reproduce`` checked it.

    :param directory: the study folder as the command to check a fit should name it
    """
    datasets: dict[str, dict[str, list[str]]] = {}  # dataset folder -> fingerprint -> runs
    models: dict[str, dict[str, list[str]]] = {}  # dynamics key -> fingerprint -> runs
    timing: dict[str, dict[str, list[str]]] = {}  # dynamics key -> "earlier" (unfingerprinted) / "current" -> runs
    refits: dict[str, float] = {}
    verified: dict[str, list[str]] = {}  # dynamics key -> earlier runs reproduced exactly with the fit made again
    differed: dict[str, list[str]] = {}  # dynamics key -> earlier runs whose reproduction with it did not match
    to_check: dict[str, list[tuple[bool, str]]] = {}  # dynamics key -> (resumed?, id) of the earlier runs
    runs = unfingerprinted = 0
    seen: set[str] = set()
    for spec in folder.study.runs:
        if spec.storage_id in seen or not folder.is_done(spec):
            continue
        seen.add(spec.storage_id)
        runs += 1
        state = folder.read_state(spec)
        # every attempt's inputs: a resumed run may have been trained on more than one copy
        attempts = [*state.get("inputs_history", []), state.get("inputs") or {}]
        for table, key, digest in [
            *((datasets, folder.dataset_key(spec), i.get("dataset")) for i in attempts),
            *((models, spec.dynamics_key, i.get("dynamics_fingerprint")) for i in attempts),
        ]:
            names = table.setdefault(key, {}).setdefault(digest, []) if digest else None
            if names is not None and spec.name not in names:
                names.append(spec.name)
        fingerprinted = any(i.get("dynamics_fingerprint") for i in attempts)
        unfingerprinted += not fingerprinted
        fit = folder.storage.read_json(folder.fit_state_key(spec)) or {}
        fitted_at, started = fit.get("started"), state.get("first_started") or state.get("started")
        before = bool(fitted_at and started and started < fitted_at)
        if before and not fingerprinted:
            timing.setdefault(spec.dynamics_key, {}).setdefault("earlier", []).append(spec.name)
            with_this_fit = [r for r in reproductions(folder, spec) if r.get("dynamics_fitted_at") == fitted_at]
            if any(r.get("identical") or r.get("same_training") for r in with_this_fit):
                verified.setdefault(spec.dynamics_key, []).append(spec.name)
            elif with_this_fit:
                differed.setdefault(spec.dynamics_key, []).append(spec.name)
            # a run trained in one go first: a resumed one need not match a reproduction bit for bit
            to_check.setdefault(spec.dynamics_key, []).append((bool(state.get("resume_step")), spec.run_id))
        elif not before:
            timing.setdefault(spec.dynamics_key, {}).setdefault("current", []).append(spec.name)
        if fitted_at:
            refits[spec.dynamics_key] = fitted_at
    if not runs:
        return []
    mixed = [(f"dataset `{key.split('/', 1)[-1]}`", copies) for key, copies in datasets.items() if len(copies) > 1]
    mixed += [(f"dynamics model `{key}`", copies) for key, copies in models.items() if len(copies) > 1]
    unknown = {key: groups for key, groups in timing.items() if len(groups) > 1}
    lines = ["## Inputs: the data and dynamics each run was trained on", ""]
    if mixed:
        lines += [
            "**Some runs were trained on another copy of the same input** (made again after the first copy was lost, "
            "e.g. on a new machine, and accepted with `--accept-new-inputs` or by a driver from before that check): "
            f"their comparisons with runs on the other copy compare the copies as well as the variants (seeds marked "
            f"{OTHER_COPY_MARK} in the paired tables).",
            "",
        ]
        for what, copies in mixed:
            described = "; ".join(f"`{digest[:12]}` ({len(names)}: {', '.join(sorted(names))})" for digest, names in
                                  copies.items())  # fmt: skip
            lines.append(f"* {what}: {len(copies)} copies: {described}")
        lines.append("")
    else:
        lines += [
            "Every finished run was trained on the same copy of its dataset"
            + (", and the runs of a seed whose fit was fingerprinted on the same dynamics model" if models else "")
            + " (fingerprints in each run's `state/RUN.json`, `inputs`).",
            "",
        ]
    if unfingerprinted:
        lines += [
            f"{unfingerprinted} of {runs} runs were trained before fits were fingerprinted: their dynamics model is "
            "known by its file name only."
            + (
                " For the seeds below the fit was made again (a new machine) after some of them had started, so "
                "those runs and the later ones may have had different fits of the same seed, data and code (a fit is "
                "reproducible on one machine; whether it is on another was not recorded):"
                if unknown
                else ""
            ),
            "",
        ]
        for key, groups in unknown.items():
            when = time.strftime("%Y-%m-%d %H:%M", time.localtime(refits[key]))
            check = ""
            if key in verified:
                check += (
                    f". Checked: {', '.join(sorted(verified[key]))} trained again with the new fit "
                    "(`python -m sb3_pnf.study reproduce`) reproduced its training exactly, so the two fits are the same "
                    "model"
                )
            if key in differed:
                check += (
                    f". **Not confirmed**: {', '.join(sorted(differed[key]))} trained again with the new fit did not "
                    "reproduce its records (another fit, or another code version, CPU or a resumed run: each attempt's "
                    "`version`, `machine` and `resumed_from` are in `runs/.../reproduced.json`), so comparisons between "
                    "the runs before and after the fit may compare two fits as well as the variants"
                )
            if not check and key in to_check:
                command = f"python -m sb3_pnf.study reproduce {shlex.quote(str(directory))} {min(to_check[key])[1]}"
                check = f". Not checked yet: `{command}` trains one of the earlier runs again with the new fit and tells"
            lines.append(
                f"* `{key}`, fitted again {when}: before it {', '.join(sorted(groups['earlier']))}; after it "
                f"{', '.join(sorted(groups['current']))}{check}"
            )
        if unknown:
            lines.append("")
    return lines


#: The label of an attempt (of a resumed run) trained before runs recorded their code.
NOT_RECORDED = "not recorded"


def code_label(code: dict[str, Any]) -> str:
    """``sb3_pnf 0.1.0 at commit 3c3dc3c`` (with uncommitted edits / outside a git checkout) for a recorded ``code``."""
    if code.get("recorded") is False:
        return NOT_RECORDED
    label = f"sb3_pnf {code.get('version')}"
    if not code.get("commit"):
        return f"{label} (no commit: not run from a git checkout, or git did not answer)"
    return f"{label} at commit `{str(code['commit'])[:7]}`" + (" with uncommitted edits" if code.get("dirty") else "")


def code_section(folder: StudyFolder) -> list[str]:
    """
    Markdown of the code that trained the finished runs (the ``code`` each run's job recorded: version, commit and
    uncommitted edits), grouped by version; a run resumed under other code counts under each. Runs trained before
    runs recorded it are counted as not recorded.
    """
    by_code: dict[str, list[str]] = {}
    unrecorded: list[str] = []
    mixed: list[str] = []
    seen: set[str] = set()
    for spec in folder.study.runs:
        if spec.storage_id in seen or not folder.is_done(spec):
            continue
        seen.add(spec.storage_id)
        state = folder.read_state(spec)
        codes = [c for c in [*state.get("code_history", []), state.get("code")] if isinstance(c, dict)]
        if not codes:
            unrecorded.append(spec.name)
            continue
        labels = list(dict.fromkeys(code_label(c) for c in codes))
        for label in labels:
            if label == NOT_RECORDED:
                unrecorded.append(spec.name)
            else:
                by_code.setdefault(label, []).append(spec.name)
        if len(labels) > 1:
            mixed.append(spec.name)
    if not seen:
        return []
    lines = ["## Code: what trained each run", ""]
    why = (
        "trained, or begun, before runs recorded their code: the commit is the one their driver ran from, if its "
        "worktree was kept at one commit"
    )
    if not by_code:
        lines.append(f"Not recorded for any of the {len(unrecorded)} finished runs ({why}).")
    elif len(by_code) == 1 and not unrecorded:
        lines.append(f"Every finished run was trained by {next(iter(by_code))}.")
    else:
        lines.append("The finished runs were trained by:")
        lines.append("")
        for label, names in by_code.items():
            lines.append(f"* {label}: {len(names)} runs" + (f" ({', '.join(names)})" if len(names) <= 6 else ""))
        if unrecorded:
            lines.append(f"* not recorded: {len(unrecorded)} runs ({why})")
    if mixed:
        lines += ["", f"Resumed under other code than they started with: {', '.join(mixed)}."]
    if any(" with uncommitted edits" in label for label in by_code):
        lines += ["", "Uncommitted edits: the commit alone does not say what trained those runs."]
    return [*lines, ""]


def _run_count_line(frame: pd.DataFrame, study: Study) -> str:
    """How many runs finished, of how many planned now and in all (the runs waiting for a tuning choice)."""
    finished, planned = int(frame["finished"].sum()), len(frame)
    waiting = sum(len(w.seeds) for w in study.waiting)
    if not waiting:
        return f"{finished} of {planned} runs finished."
    return (
        f"{finished} of {planned} planned runs finished; {waiting} more are planned once tuning has chosen "
        f"({planned + waiting} in all)."
    )


def _closing_section(folder: StudyFolder, frame: pd.DataFrame, directory: Path, command: str) -> list[str]:
    """Markdown of the runs not finished and the commands that reproduce the report."""
    source = json.loads(folder.record_path.read_text()).get("source", str(folder.study.path))
    pending = [folder.study.runs[i].name for i in frame.index[~frame["finished"]]]
    lines = ["## Runs not finished", "", *[f"* {name}" for name in pending], ""] if pending else []
    return [
        *lines,
        "## Reproduce",
        "",
        "```bash",
        f"python -m sb3_pnf.study run {source} --out {directory}",
        command,
        "```",
        "",
    ]


#: The variants the paper's Figure 6 compares with the baseline (the nearest-neighbour histograms).
NN_COMPARED = ("PnF-Qgrad", "PnF-Rand")


def _nn_variants(frame: pd.DataFrame, baseline: str, main_arms: Sequence[str]) -> list[str]:
    """The histograms' variants: the baseline, the paper's PnF variants, and those rliable aggregates, where they ran."""
    present = set(_evaluation_stage(frame)["variant"])
    return [v for v in dict.fromkeys([baseline, *NN_COMPARED, *main_arms]) if v in present]


def write_report(
    directory: str | os.PathLike,
    output: str | os.PathLike | None = None,
    nn_distances: bool = True,
    filter_response: bool = False,
    n_starts: int = 1000,
    reps: int = 2000,
    command: str | None = None,
    baseline: str | None = None,
) -> Path:
    """
    Write ``RESULTS.md``, ``RESULTS.csv`` and the figures for the study folder ``directory``.

    :param directory: a study folder (``python -m sb3_pnf.study run ... --out DIR``)
    :param output: where to write (default: ``directory``)
    :param nn_distances: compute the nearest-neighbour histograms and question 4's per-run medians (loads the model
        of every finished COMBO / PnF-Qgrad / PnF-Rand run not recorded yet; without it, only the records are read)
    :param filter_response: probe PnF's filter against the step size on one model per task (about a minute each)
    :param n_starts: rollout start states for the histograms
    :param reps: bootstrap repetitions for the rliable and paired-bootstrap intervals
    :param command: the command line to quote (default: this process's)
    :param baseline: the variant every other one is compared with (default: COMBO, or the study's first variant where
        it has no COMBO)
    :return: the path of RESULTS.md
    :raises StudyError: ``directory`` is not a study folder, or ``baseline`` is not one of its variants
    """
    directory = Path(directory)
    if not (directory / "study.yml").is_file():
        raise StudyError(f"{directory} is not a study folder (no study.yml): pass the --out folder of a study run.")
    folder = StudyFolder(directory, load_study(directory / "study.yml"))
    study = folder.reload()  # with the tuning choices made so far: their evaluation runs are in the report
    baseline = resolve_baseline(study, baseline)
    out = Path(output) if output is not None else directory
    out.mkdir(parents=True, exist_ok=True)
    results = collect_results(folder)
    frame = results_frame(results)
    write_results_csv(frame, out / "RESULTS.csv", root=directory)
    command = command or "python -m sb3_pnf.study " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    machine = machine_description()
    provenance = _provenance(study, command, machine)
    aggregates, main_arms = aggregates_section(frame, baseline, out, reps, study.budget.n_timesteps, machine)
    nn_variants = _nn_variants(frame, baseline, main_arms)
    selections = read_selections(folder.selection_path)
    done = {run.storage_id for run in study.runs if folder.is_done(run)}
    tuning_values = {r.spec.run_id: run_values(r.run) for r in results if r.spec.stage == "tune" and r.finished}
    tuning_section = (
        [
            "## Tuning: the configurations tried and the one chosen",
            "",
            *tuning_lines(study, selections, done, tuning_values),
        ]
        if study.tuning
        else []
    )
    nn_lines, nn_medians = (
        nn_figures(folder, frame, results, nn_variants, out, n_starts, provenance)
        if nn_distances
        else ([], nn_median_table(folder, frame, results, out, n_starts, load_models=False))  # the records only
    )
    lines = [
        f"# Results: study `{study.name}`",
        "",
        study.description.strip(),
        "",
        _run_count_line(frame, study) + f" {provenance}",
        "",
        *tuning_section,
        *inputs_section(folder, directory),
        *code_section(folder),
        *_tables_section(frame, baseline, reps, {(w.task, w.variant) for w in study.waiting}),
        *questions_section(frame, reps, {(w.task, w.variant) for w in study.waiting}, nn_distances, nn_medians),
        *perturbation_section(frame),
        *aggregates,
        *curve_figures(frame, results, out, provenance),
        *uncertainty_figures(frame, results, out, baseline, provenance),
        *nn_lines,
        *(filter_figures(folder, frame, results, out, provenance) if filter_response else []),
        *sign_figures(frame, study, out, provenance),
        *_closing_section(folder, frame, directory, command),
    ]
    report = out / "RESULTS.md"
    write_text_atomic(report, "\n".join(lines))
    return report
