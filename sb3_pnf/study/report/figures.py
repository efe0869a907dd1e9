"""
The report's figures, each with the Markdown that shows it: the rliable aggregates (:func:`rliable_figures`, from
:func:`aggregates_figure`, :func:`improvement_figure` and :func:`profiles_figure`, which return the matplotlib figure),
the curves during training, uncertainty against true model error, the nearest-neighbour histograms, PnF's filter
against the step size and the sign-ablation bars. The per-run figures are drawn by :mod:`sb3_pnf.analysis.plots`; the
models they need are loaded by :mod:`.analyses`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pnf.analysis.plots import (
    MAX_LINES_PER_PANEL,
    chunks,
    plot_filter_response,
    plot_final_score_bars,
    plot_learning_curves,
    plot_nn_distances,
    plot_uncertainty_sets,
    plot_uncertainty_vs_error,
    pyplot,
    save_figure,
)
from sb3_pnf.envs.simulator import supports_true_dynamics
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report.analyses import (
    NN_HORIZONS,
    NO_MODEL,
    best_filter_response,
    filter_response_candidates,
    histogram_distances,
    horizon_for,
    nn_median_table,
)
from sb3_pnf.study.report.collect import (
    MIN_IN_BAND,
    SPEARMAN_SETS,
    TAIL_QUANTILE,
    RunResult,
    evaluation_stage,
    finished_runs,
    returns_range,
)
from sb3_pnf.study.report.conclusions import (
    claim_b_multiplicity_sentence,
    in_band_sentence,
    no_true_error_sentence,
    perturbed_seen_sentence,
    uncertainty_error_sentence,
)
from sb3_pnf.study.report.statistics import claim_b_table, in_band_table, multiplicity, perturbed_seen_differences
from sb3_pnf.study.spec import Study


# ---------------------------------------------------------------------------------------------------- rliable
def aggregates_figure(agg: dict[str, Any], caption: str) -> Any:
    """
    The IQM and mean of each variant with their 95 % CIs, as normalised scores.

    :param agg: from :func:`~.statistics.rliable_aggregates`
    :param caption: the figure's caption; the report writes it in the Markdown under the image (text drawn below the
        axes inside the image overlapped them)
    :return: the matplotlib figure (not saved)
    """
    from rliable import plot_utils  # the [study] extra: only reports need rliable

    pyplot()  # the headless backend, before rliable draws
    fig, axes = plot_utils.plot_interval_estimates(
        {k: v * 100 for k, v in agg["points"].items()},
        {k: v * 100 for k, v in agg["intervals"].items()},
        metric_names=["IQM", "Mean"],
        algorithms=list(agg["points"]),
        xlabel="",
        row_height=0.5,
    )
    # rliable draws its x label as figure text at a fixed height (y = -0.1 of the figure), which lands on the tick
    # labels of a figure as short as three rows; each axes' own label sits below its ticks at any height
    for ax in np.atleast_1d(axes):
        ax.set_xlabel("normalised score", fontsize="x-large")  # rliable's size for its tick labels
    return fig


def improvement_figure(agg: dict[str, Any], caption: str) -> Any | None:
    """
    The probability of improvement of each variant over the baseline with its 95 % CI.

    :return: the matplotlib figure (not saved), None where nothing was compared with a baseline
    """
    from rliable import plot_utils  # the [study] extra: only reports need rliable

    if not agg["poi"]:
        return None
    pyplot()
    # rliable colours the pairs by their order; the aggregates figure colours the variants by theirs. Each bar takes
    # its variant X's colour there, so one colour names one variant across the report's figures.
    colour_of = dict(zip(agg["points"], sns_palette()))
    colours = [colour_of.get(pair.split(",")[0]) for pair in agg["poi"]]
    ax = plot_utils.plot_probability_of_improvement(
        agg["poi"], agg["poi_ci"], figsize=(5, 1 + 0.5 * len(agg["poi"])), colors=None if None in colours else colours
    )
    return ax.figure


def sns_palette() -> list[Any]:
    """The colours rliable's figures give the variants, in their order (seaborn's ``colorblind`` palette)."""
    import seaborn as sns  # rliable's own dependency: present wherever rliable is

    return list(sns.color_palette("colorblind"))


def profiles_figure(agg: dict[str, Any], caption: str) -> Any:
    """
    The performance profiles: one line per variant (the share of runs above each threshold τ, with its CI band),
    over the thresholds of :func:`~.statistics.profile_thresholds` as normalised scores.

    :return: the matplotlib figure (not saved), with one axes
    """
    from rliable import plot_utils  # the [study] extra: only reports need rliable

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        agg["profiles"],
        agg["thresholds"] * 100,
        performance_profile_cis=agg["profile_cis"],
        ax=ax,
        xlabel="normalised score τ",
    )
    # The lines carry their variant's label; relabelling the first artists (``legend(names)``) named the CI bands
    # instead of the lines. Upper right: where the falling profiles leave the axes empty.
    ax.legend(handles=ax.get_lines(), fontsize=8, loc="upper right", frameon=False)
    return fig


def rliable_figures(agg: dict[str, Any], out: Path, caption: str) -> list[Path]:
    """The rliable figures saved in ``out`` (``aggregates.png``, ``probability_of_improvement.png`` where there is a
    baseline to improve on, ``performance_profiles.png``); each is drawn after the one before is saved and closed."""
    written = []
    save_figure(aggregates_figure(agg, caption), out / "aggregates.png", bbox_inches="tight")
    written.append(out / "aggregates.png")
    improvement = improvement_figure(agg, caption)
    if improvement is not None:
        save_figure(improvement, out / "probability_of_improvement.png", bbox_inches="tight")
        written.append(out / "probability_of_improvement.png")
    save_figure(profiles_figure(agg, caption), out / "performance_profiles.png", bbox_inches="tight")
    written.append(out / "performance_profiles.png")
    return written


# ---------------------------------------------------------------------------------------------------- per task
def curve_figures(
    frame: pd.DataFrame, results: Sequence[RunResult], out: Path, provenance: str, baseline: str | None = None
) -> list[str]:
    """
    Markdown of the score and dataset-Q curves per task (mean ± s.e. over the finished seeds of each variant): the
    evaluation variants in ``curves_TASK.png``, the tuning configurations in their own ``curves_TASK_tuning*.png``
    with the ``baseline``'s evaluation runs of the task as a reference curve (other seeds: a level to read them
    against), each figure with at most :data:`~sb3_pnf.analysis.plots.MAX_LINES_PER_PANEL` lines per panel.
    """
    lines = ["## Average dataset Q-value and score during training", ""]
    evaluation = evaluation_stage(frame)
    for task in frame["task"].unique():
        own = finished_runs(evaluation, results, task).get(baseline or "", []) if baseline else []
        for stage, suffix, what in (("evaluate", "", "evaluation"), ("tune", "_tuning", "tuning configurations")):
            rows = frame[frame["stage"] == stage] if stage in set(frame["stage"]) else frame.iloc[0:0]
            if stage == "evaluate" and not len(rows):  # a study without stages: every run is evaluation
                rows = frame
            found = finished_runs(rows, results, task)
            groups = {variant: [r.run for r in runs] for variant, runs in found.items()}
            reference = None
            if stage == "tune" and own:
                seeds = ", ".join(str(r.spec.seed) for r in own)
                reference = (f"{baseline}, evaluation seeds {seeds}", [r.run for r in own])
            room = MAX_LINES_PER_PANEL - (reference is not None)
            if stage == "tune":  # each tuned variant's configurations in their own figures, cut evenly (6 in 5s: 3, 3)
                parts = [part for same in _by_tuned_variant(groups) for part in even_chunks(same, room)]
            else:
                parts = [part for part in chunks(groups, room) if part]
            for i, part in enumerate(parts):
                name = f"curves_{task}{suffix}{'' if len(parts) == 1 else f'_{i + 1}'}.png"
                label = f"{task}, {what}" + (f" ({i + 1} of {len(parts)})" if len(parts) > 1 else "")
                levels, levels_text = return_levels([run for runs in part.values() for run in runs])
                path = plot_learning_curves(
                    part, out / name, title=f"{label} (one run per seed)", q_lines=levels, reference=reference
                )
                seeds = sorted({int(r.spec.seed) for variant in part for r in found[variant]})
                of_seeds = f"{'seed' if len(seeds) == 1 else 'seeds'} {', '.join(map(str, seeds))}"
                seeds_of = {variant: tuple(int(r.spec.seed) for r in found[variant]) for variant in part}
                sizes = {len(found[variant]) for variant in part}
                counts = (f"{sizes.pop()} each" if len(sizes) == 1 and len(part) > 1
                          else ", ".join(f"{variant} {len(found[variant])}" for variant in part))  # fmt: skip
                counts = f"{', '.join(part)}: {counts}" if counts.endswith(" each") else counts
                if len(set(seeds_of.values())) > 1:  # curves over different seeds: each one's named, not a pair
                    counts = "; ".join(f"{variant}: seed{'s' if len(s) > 1 else ''} {', '.join(map(str, s))}"
                                       for variant, s in seeds_of.items())  # fmt: skip
                    of_seeds = "different seeds, so the gap between two curves is not a paired comparison"
                single = " (a curve from one run has no band)" if any(len(found[v]) == 1 for v in part) else ""
                caption = (
                    f"{label}: mean ± s.e. over each variant's finished runs ({counts}) of {of_seeds}{single}. "
                    "A curve's points are the evaluations during training; its last point and the tables' final score "
                    "evaluate the same final model on different episodes (the final evaluation is a draw of its own), "
                    "so they differ by the evaluation noise."
                    + (f" {levels_text}" if levels_text else "")
                    + (f" Black dashed: {reference[0]}, its mean only (other seeds than the tuning runs': a level to "
                       "read them against, not a pair)." if reference is not None else "")
                )
                lines += [f"![{label}]({path.name})", "", f"*{caption} {provenance}*", ""]
    return lines


#: The ends of the range a discounted return can take on a run's data, as the curves' legends name them, with what a
#: critic whose average dataset Q-value lies beyond each does.
RETURN_LEVELS = {
    "max(0, r_max) / (1 − γ)": ("the most a discounted return can be on the data", "above it, a critic overestimates"),
    "min(0, r_min) / (1 − γ)": ("the least a discounted return can be on the data", "below it, a critic underestimates"),
}


def _by_tuned_variant(groups: dict[str, Any]) -> list[dict[str, Any]]:
    """Tuning configurations ("PnF-Qgrad [delta_max=0.1]") grouped by the variant they tune, in their order."""
    tuned: dict[str, dict[str, Any]] = {}
    for label, runs in groups.items():
        tuned.setdefault(label.split(" [", 1)[0], {})[label] = runs
    return list(tuned.values())


def even_chunks(groups: dict[str, Any], size: int) -> list[dict[str, Any]]:
    """``groups`` cut into as few consecutive parts of at most ``size`` as :func:`chunks` gives, of even sizes."""
    if not groups:
        return []
    parts = -(-len(groups) // size)
    return chunks(groups, -(-len(groups) // parts))


def return_levels(runs: Sequence[Any]) -> tuple[dict[str, float], str]:
    """
    The ends of the range a discounted return can take on the runs' data (:func:`~.collect.returns_range`, from the
    first run that recorded it), as bounds (``[min(0, r_min), max(0, r_max)] / (1 − γ)``), not returns observed: those
    that lie inside the range of the runs' dataset-Q curves, by their legend labels, for the figure (a level inside
    shows where a critic crosses it, without stretching the panel to one far from every curve), and the caption's
    sentence on them, which also names a range that every curve lies beyond. ``({}, "")`` where no run recorded its
    range or the curves lie within it.
    """
    bounds = next((b for b in (run.q_bounds() for run in runs) if b is not None), None)
    values = np.concatenate([run.q_curve()[1] for run in runs] or [np.zeros(0)])
    if bounds is None or not len(values):
        return {}, ""
    low, high = returns_range(*bounds)
    top, bottom = float(np.max(values)), float(np.min(values))
    (high_label, (high_what, above)), (low_label, (low_what, below)) = RETURN_LEVELS.items()
    levels = {label: float(v) for label, v in ((high_label, high), (low_label, low)) if bottom <= v <= top}
    every = "every return the data allows"
    parts = [
        f"{what}, {label} = {levels[label]:,.0f} ({side} {every})"
        for label, what, side in ((high_label, high_what, above), (low_label, low_what, below))
        if label in levels
    ]
    if parts:
        return levels, "Grey on the dataset-Q panel: " + "; ".join(parts) + "."
    if bottom > high:
        return levels, f"Every dataset-Q curve lies above {high_label} = {high:,.0f}: these critics overestimate {every}."
    if top < low:
        return levels, f"Every dataset-Q curve lies below {low_label} = {low:,.0f}: these critics underestimate {every}."
    return levels, ""


def _variants_share_fits(frame: pd.DataFrame) -> bool:
    """Whether two variants of a task's evaluation stage were trained on the same dynamics fit (column ``dynamics``)."""
    if "dynamics" not in frame.columns:
        return True  # a table from before fits were recorded: a study's runs of a seed share one
    done = evaluation_stage(frame)
    done = done[done["finished"].astype(bool) & done["dynamics"].notna()]
    return bool((done.groupby(["task", "dynamics"])["variant"].nunique() > 1).any())


def _sets_figure(task: str, candidates: Sequence[RunResult], out: Path, provenance: str) -> list[str]:
    """
    Markdown of claim (b)'s seen and perturbed states drawn side by side (``uncertainty_TASK_sets.png``), from the first
    finished run of the task that recorded a true error on its perturbation candidates (a PnF run; none for COMBO and
    Filter only); nothing where none did.
    """
    for result in candidates:
        data = result.run.dynamics_diagnostics if result.run is not None else None
        if data is None or "model_error_perturbed" not in data or "model_error_seen" not in data:
            continue
        if not np.isfinite(data["model_error_perturbed"][-1]).any():
            continue
        spec = result.spec
        path = plot_uncertainty_sets(
            {"seen states": (data["uncertainty_seen"][-1], data["model_error_seen"][-1]),
             "perturbed states": (data["uncertainty_perturbed"][-1], data["model_error_perturbed"][-1])},
            float(data["u_low"][-1]), float(data["u_high"][-1]), out / f"uncertainty_{task}_sets.png",
            title=f"{task} ({spec.variant}, seed {spec.seed}), step {int(data['timesteps'][-1]):,}",
        )  # fmt: skip
        caption = (
            f"*{task}, {spec.variant} seed {spec.seed}: claim (b)'s seen states (dataset states at the policy's "
            "action) and its perturbation candidates of them before the filter, at its last diagnostics, on shared "
            "axes: each panel's ρ is this run's own, the numbers above are over runs, and a wider spread of the "
            f"perturbed states alone can raise their ρ. {provenance}*"
        )
        return [f"![uncertainty sets {task}]({path.name})", "", caption, ""]
    return []


def in_band_lines(frame: pd.DataFrame) -> list[str]:
    """
    Markdown: claim (b) on the perturbed states the filter keeps (:func:`~.statistics.in_band_table`), one sentence
    per task and variant with a perturbed set; descriptive. Empty where no run recorded the perturbed set.
    """
    table = in_band_table(frame)
    if table.empty:
        return []
    lines = [
        "On the perturbed states the filter keeps, descriptive and outside the count above: at each run's last "
        "diagnostics, the perturbation candidates whose uncertainty lies strictly inside the band (the filter's own "
        "test, on the diagnostics' band: the same estimator and quantiles over a fixed sample of dataset states rather "
        "than the filter's batch), set against the seen states inside the same band: at a like uncertainty, does the "
        "model err alike on the states PnF adds and on the data? Medians and a tail share rather than means, since the "
        "true errors are heavy-tailed (`perturbed_in_band_share`, `in_band_error_ratio`, `in_band_error_tail_share` "
        "and `uncertainty_error_spearman_in_band` in `RESULTS.csv`). The band cuts the uncertainty to a slice of its "
        "range (the seen states' middle half by default), which by itself lowers a rank correlation: the Spearman "
        "among kept states does not compare with the ones above. *Perturb only* keeps every candidate, so its in-band "
        "share says where its candidates would lie, not what it keeps.",
        "",
    ]
    lines += [in_band_sentence(r.task, r.variant, r, MIN_IN_BAND, TAIL_QUANTILE) for r in table.itertuples()]
    return [*lines, ""]


def uncertainty_figures(
    frame: pd.DataFrame, results: Sequence[RunResult], out: Path, baseline: str, provenance: str
) -> list[str]:
    """
    Markdown of uncertainty against true model error: claim (b) in numbers (every finished run's final rank
    correlation on each set of states the diagnostics probe, per task and variant, with an interval over runs, and on
    the runs with both, the paired difference between perturbed and seen states), then the figure recorded during
    training by a PnF run of each task.
    """
    lines = ["## Uncertainty against true model error", ""]
    table = claim_b_table(frame)
    differences = perturbed_seen_differences(frame)
    # runs that recorded the rollout set but not the seen one (diagnostics from before the seen set was added)
    done = frame[frame["finished"].astype(bool)]
    rollout_column, seen_column = SPEARMAN_SETS["rollout"][1], SPEARMAN_SETS["seen"][1]
    older = (
        int((done[rollout_column].notna() & done[seen_column].isna()).sum())
        if {rollout_column, seen_column} <= set(done.columns)
        else 0
    )
    plural = older > 1
    older_note = (
        f"{older} run{'s' if plural else ''} from before the seen and perturbed sets were recorded "
        f"{'have' if plural else 'has'} the first only. "
        if older
        else ""
    )
    if len(table):
        lines += [
            "Claim (b) in numbers: at each run's last diagnostics, the Spearman rank correlation between the ensemble's "
            "uncertainty and the true one-step model error, over runs, on up to three sets of states (up to 1 000 each "
            "per evaluation): *model-rollout transitions*, sampled from the model rollout buffer (states the model "
            "predicted, and for PnF its augmented start states too); *seen states*, dataset states at the policy's "
            "deterministic action; and *perturbed states*, a PnF model's own perturbation candidates of those seen "
            "states before the filter (none for COMBO and Filter only, which perturb nothing). "
            + older_note
            + "Where a run has both of the last two, their "
            "paired difference (perturbed − seen, the same run) says whether the ranking holds as well off the data as "
            "on it, with a caveat: a rank correlation grows with the spread of what it ranks, and a large step spreads "
            "the perturbed states' uncertainty and error far wider than the seen states' (the move of each variant is "
            "in *How far PnF moved the start states*), so a higher value there can be the step's spread rather than a "
            "better ranking. The "
            "correlations are averaged over runs on Fisher's z scale (arctanh), where the t interval is taken, and "
            "transformed back, so the interval stays within −1 and 1; the paired differences are averaged as they are.",
            "",
        ]
        # every interval over two or more runs is one comparison with 0: adjusted for their number, as the questions'
        counted = [("spearman", r.Index) for r in table.itertuples() if np.isfinite(r.p_t)]
        counted += [("difference", r.Index) for r in differences.itertuples() if np.isfinite(r.p_t)]
        pvalues = [float((table if kind == "spearman" else differences).at[i, "p_t"]) for kind, i in counted]
        counts = multiplicity(pvalues)
        adjusted = {key: (holm, bh) for key, (_, holm, bh) in zip(counted, counts.adjusted, strict=True)}
        for (task, variant), rows in table.groupby(["task", "variant"], sort=False):
            lines += [
                uncertainty_error_sentence(task, variant, int(r.n), r.mean, r.t_low, r.t_high, states=r.states,
                                           adjusted=adjusted.get(("spearman", r.Index)), p=r.p_t, values=r.values)
                for r in rows.itertuples()
            ]  # fmt: skip
            pair = differences[(differences["task"] == task) & (differences["variant"] == variant)]
            lines += [
                perturbed_seen_sentence(task, variant, int(r.n), r.mean, r.t_low, r.t_high,
                                        adjusted=adjusted.get(("difference", r.Index)), p=r.p_t)
                for r in pair.itertuples()
            ]  # fmt: skip
        lines += [""]
        if counts.n:
            lines += [claim_b_multiplicity_sentence(counts, shared_fits=_variants_share_fits(frame)), ""]
    lines += in_band_lines(frame)
    for task in frame["task"].unique():
        candidates = [r for runs in finished_runs(frame, results, task).values() for r in runs]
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
            caption = (
                f"*{task}, {result.spec.variant} seed {result.spec.seed}: model-rollout transitions at its last "
                "diagnostics; the ρ drawn is this run's own, the numbers above are over runs. "
                f"{provenance}*"
            )
            lines += [f"![uncertainty {task}]({path.name})", "", caption, ""]
            break
        lines += _sets_figure(task, candidates, out, provenance)
    if len(lines) == 2:
        lines += ["No finished run other than the baseline has recorded true model errors yet.", ""]
    # A task whose finished runs recorded no true error is named, not left out in silence.
    finished = evaluation_stage(frame)
    measured = set(table["task"]) if len(table) else set()
    silent = [task for task in finished.loc[finished["finished"].astype(bool), "task"].unique() if task not in measured]
    if silent:
        lines += [*(no_true_error_sentence(task, supports_true_dynamics(task)) for task in silent), ""]
    return lines


def nn_figures(
    folder: StudyFolder,
    frame: pd.DataFrame,
    results: Sequence[RunResult],
    variants: Sequence[str],
    out: Path,
    n_starts: int,
    provenance: str,
    horizons: dict[str, int] | None = None,
) -> tuple[list[str], pd.DataFrame]:
    """
    Markdown of the nearest-neighbour histograms per task, one run per variant, of one seed where one has them all: the
    runs whose distances an earlier report recorded (``nn_distances_TASK.npz`` beside RESULTS.md) or whose model is on
    this machine (:func:`~.analyses.histogram_distances`); and every run's medians (:func:`~.analyses.nn_median_table`), for
    question 4. ``horizons``: per task, the rollout length its runs trained with; a longer horizon is marked as
    beyond training.
    """
    lines = ["## Distance of unseen rollout states from the data", ""]
    measured: dict[str, dict[int, np.ndarray]] = {}  # run name -> distances, for the medians
    for task in frame["task"].unique():
        groups = finished_runs(frame, results, task)
        record = out / f"nn_distances_{task}.npz"
        distances, used = histogram_distances(folder, groups, variants, record, n_starts, task)
        measured.update({used[variant]["run"]: d for variant, d in distances.items()})
        if not distances:
            continue
        trained = (horizons or {}).get(task)
        path = plot_nn_distances(
            distances, out / f"nn_distances_{task}.png", title=f"{task}: nearest-neighbour distance", trained_horizon=trained
        )
        missing = [v for v in variants if v in groups and v not in used]
        caption = (
            f"{task}, one run per variant ({'; '.join(e['run'] for e in used.values())}: the lowest seed at which every "
            "variant's model or recorded distances are here, else each variant's lowest such seed), "
            f"{n_starts} rollout starts, f_aug = 1 for PnF. Counted, for every variant alike: the "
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
        beyond = [h for h in NN_HORIZONS if trained is not None and h > trained]
        if beyond:
            caption += (
                f" The runs trained with model rollouts of {trained} step{'s' if trained > 1 else ''}: horizon "
                f"{', '.join(map(str, beyond))} rolls the model out further than training did (question 4 reads "
                f"horizon {horizon_for(task, horizons or {})})."
            )
        header = [f"median distance, horizon {h}{' (beyond training)' if h in beyond else ''} (states)" for h in NN_HORIZONS]
        medians = [f"| {variant} | {used[variant]['run']} | "
                   + " | ".join(f"{np.median(d[h]):.3g} ({len(d[h])})" if len(d[h]) else "—" for h in NN_HORIZONS) + " |"
                   for variant, d in distances.items()]  # fmt: skip
        lines += [
            f"![nn {task}]({path.name})",
            "",
            f"*{caption} {provenance}*",
            "",
            "| variant | run | " + " | ".join(header) + " |",
            "| --- " * (2 + len(NN_HORIZONS)) + "|",
            *medians,
            "",
        ]
    if len(lines) == 2:
        lines += [NO_MODEL, ""]
    return lines, nn_median_table(folder, frame, results, out, n_starts, measured)


#: How the filter table names each probed step (:data:`~.analyses.REPORT_PERTURBATIONS`).
FILTER_STEP_NAMES = {"seen": "seen states", "qgrad": "raw ∇Q", "qgrad-unit": "unit ∇Q", "random": "random"}


def filter_figures(
    folder: StudyFolder, frame: pd.DataFrame, results: Sequence[RunResult], out: Path, provenance: str
) -> list[str]:
    """
    Markdown of PnF's filter against the step size per task (:func:`~sb3_pnf.analysis.filter_response.filter_response`
    on one trained COMBOPnF model, :func:`~.analyses.best_filter_response`): the share of Q-gradient candidates the
    band keeps, the true model error of all and of the kept ones, and on mazes the share inside a wall. JSON and PNG
    beside RESULTS.md; the JSON is what a later report shows for the same run when its model is no longer on the
    machine.
    """
    lines = ["## PnF's filter against the step size", ""]
    for task in frame["task"].unique():
        found = best_filter_response(folder, filter_response_candidates(frame, results, task),
                                     out / f"filter_response_{task}.json")  # fmt: skip
        if found is None:
            continue
        chosen, response = found
        path = plot_filter_response(response, out / f"filter_response_{task}.png", title=chosen.spec.name)  # names the task
        walls = "wall_share" in response["rows"][0]
        unstable = any(r.get("share_unstable", 0.0) > 0 for r in response["rows"])
        header = (
            "| step | δmax | mean move | kept by the band | above it | true error, all / kept |"
            + (" in a wall, all / kept |" if walls else "")
            + (" the simulator cannot step |" if unstable else "")
        )
        table = [header, "| --- " * (6 + walls + unstable) + "|"]
        for r in response["rows"]:
            seen = r["perturbation"] == "seen"
            delta = "0" if seen else f"{r['delta_max']:g}"
            row = (
                f"| {FILTER_STEP_NAMES.get(r['perturbation'], r['perturbation'])} | {delta} | {r['mean_move']:.3g} | "
                f"{r['share_mid']:.2f} | {r['share_high']:.2f} | {r['mean_error']:.2g} / {r['mean_error_kept']:.2g} |"
            )
            row += f" {r['wall_share']:.2f} / {r['wall_share_kept']:.2f} |" if walls else ""
            table.append(row + (f" {r['share_unstable']:.2f} |" if unstable else ""))
        has_errors = any(np.isfinite(r["mean_error"]) for r in response["rows"])
        error_words = (
            "and the true one-step model error from the simulator. If the kept share stays at the seen states' while "
            "the error grows, the filter cannot tell moved states from seen ones."
            if has_errors
            else "with no true model error: the task's observations do not set its simulator's state, so only the "
            "shares are measured."
        )
        probed = {r["perturbation"] for r in response["rows"]} - {"seen"}
        steps_words = (
            "by one step of each δmax: the raw Q-gradient step of this model's critic (Algorithm 2's, a move of "
            "|η|·|∇Q|), the unit Q-gradient step (`normalize_gradient`: a move of |η|) and PnF-Rand's random unit "
            "direction; the last two move a state equally far at a δmax, so their rows set the Q-gradient's direction "
            "against a random one at equal moves"
            if probed >= {"qgrad-unit", "random"}
            else "by one Q-gradient step of each δmax of this model's critic"
        )
        caption = (
            f"{task}: 1 000 dataset states moved {steps_words} (every candidate, no filter), their uncertainty against "
            f"the band of the seen states (the filter keeps those inside it), {error_words}"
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
