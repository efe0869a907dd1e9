"""The paper's figures as PNG files (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pnf.analysis.runs import Run, aggregate_curves
from sb3_pnf.analysis.studies import CATEGORIES, categorize
from sb3_pnf.common.io import atomic_path
from sb3_pnf.common.stats import mean_stderr, spearman

_CATEGORY_COLORS = {"low": "tab:blue", "mid": "tab:green", "high": "tab:red"}


def pyplot() -> Any:
    """matplotlib's pyplot with a headless backend (Agg unless a file backend is set)."""
    # Imported on first plot: the headless backend must be chosen before pyplot is imported.
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg", "cairo"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> Path:
    """
    ``fig.savefig`` atomically (a Ctrl-C mid-write leaves the previous figure, not half a PNG), then close it.

    :param savefig_kwargs: passed to ``savefig`` (default ``dpi=120``)
    """
    path = Path(path)
    with atomic_path(path, suffix=path.suffix) as tmp:  # the suffix tells matplotlib the format
        fig.savefig(tmp, **{"dpi": 120, **savefig_kwargs})
    pyplot().close(fig)
    return path


def _save(fig: Any, path: str | os.PathLike) -> Path:
    fig.tight_layout()
    # "tight" keeps the legends placed below the axes (:func:`_legend_below`) inside the image
    return save_figure(fig, path, bbox_inches="tight")


def _legend_below(ax: Any, **kwargs: Any) -> None:
    """
    The panel's legend under its axes, outside them: it never covers a point, a line or a bar. It hangs a fixed
    distance in inches below the axes (room for the tick labels and the x label), not a fraction of the axes' height,
    which on a short panel would put it over the x label.
    """
    if not ax.get_legend_handles_labels()[0]:
        return
    from matplotlib.transforms import ScaledTranslation

    drop = 0.52 if ax.get_xlabel() else 0.34  # inches: tick labels (a log axis' 10^k are the tallest) + label
    below = ax.transAxes + ScaledTranslation(0.0, -drop, ax.figure.dpi_scale_trans)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), bbox_transform=below, frameon=False,
              **{"ncol": 2, "fontsize": 8, **kwargs})  # fmt: skip


def _mean_se(values: Sequence[float | None]) -> tuple[float, float]:
    """Mean ± standard error of the finite values (missing ones are None)."""
    return mean_stderr([x for x in values if x is not None and np.isfinite(x)])


#: The most lines a panel of the curves figures holds: more, and matplotlib's colour cycle repeats and the legend
#: covers the data (split them over several figures, :func:`chunks`).
MAX_LINES_PER_PANEL = 6


def chunks(groups: Mapping[str, Any], size: int = MAX_LINES_PER_PANEL) -> list[dict[str, Any]]:
    """``groups`` cut into consecutive mappings of at most ``size`` entries (one figure each)."""
    items = list(groups.items())
    return [dict(items[i : i + size]) for i in range(0, len(items), size)] or [{}]


def plot_learning_curves(
    groups: Mapping[str, list[Run]],
    path: str | os.PathLike,
    title: str | None = None,
    q_lines: Mapping[str, float] | None = None,
    reference: tuple[str, list[Run]] | None = None,
) -> Path:
    """
    Normalised score and average dataset Q-value over gradient steps, mean ± s.e. over the runs of each group
    (the paper's Figure 3), saved as a PNG (see :func:`learning_curves_figure`).

    :param groups: label -> runs (at most :data:`MAX_LINES_PER_PANEL`)
    :param path: the PNG to write
    :param title: figure title (default: the runs' env)
    :param q_lines: label -> value of reference levels drawn on the dataset-Q panel as grey dashed lines (e.g. the
        largest discounted return the data allows), each in the legend
    :param reference: (label, runs) of a curve to read the groups against (e.g. the baseline's evaluation runs beside
        tuning configurations), drawn black and dashed, its mean only, in both panels
    """
    return save_figure(learning_curves_figure(groups, title, q_lines, reference), path, bbox_inches="tight")


def learning_curves_figure(
    groups: Mapping[str, list[Run]],
    title: str | None = None,
    q_lines: Mapping[str, float] | None = None,
    reference: tuple[str, list[Run]] | None = None,
) -> Any:
    """
    The figure of :func:`plot_learning_curves`: two panels, one line per group, one legend beside them (never over the
    data), the colours of matplotlib's default cycle, distinct up to :data:`MAX_LINES_PER_PANEL` groups; the
    ``q_lines`` as grey dashed (then dotted) horizontal lines on the dataset-Q panel, which do not count as groups; the
    ``reference`` curve black and dashed, which counts as one.

    :raises ValueError: more groups (with the reference) than :data:`MAX_LINES_PER_PANEL` (split them with
        :func:`chunks`), or no data
    """
    if len(groups) + (reference is not None) > MAX_LINES_PER_PANEL:
        raise ValueError(
            f"{len(groups) + (reference is not None)} lines in one panel: at most {MAX_LINES_PER_PANEL} (split them "
            "with chunks())."
        )
    plt = pyplot()
    fig, (ax_score, ax_q) = plt.subplots(1, 2, figsize=(11, 4))
    score_name = "normalised score"
    plotted = 0
    for label, runs in groups.items():
        curves = [run.score_curve() for run in runs]
        if any(name == "return" and len(steps) for steps, _, name in curves):
            score_name = "return"
        for ax, data in ((ax_score, [(t, v) for t, v, _ in curves]), (ax_q, [run.q_curve() for run in runs])):
            steps, mean, se, n = aggregate_curves(data)
            if n == 0:
                continue
            # A group evaluated at one step only is a single point: without a marker it would not show at all.
            (line,) = ax.plot(steps, mean, marker="o" if len(steps) == 1 else None, label=f"{label} (n={n})")
            ax.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.25)
            plotted += 1
    if plotted == 0:
        plt.close(fig)
        raise ValueError("None of the runs has evaluations or dataset Q-values recorded.")
    if reference is not None:
        label, runs = reference
        curves = [run.score_curve() for run in runs]
        for ax, data in ((ax_score, [(t, v) for t, v, _ in curves]), (ax_q, [run.q_curve() for run in runs])):
            steps, mean, _, n = aggregate_curves(data)
            if n:
                ax.plot(steps, mean, color="black", linestyle="--", linewidth=1.2, label=f"{label} (n={n})")
    for (label, value), style in zip((q_lines or {}).items(), ("--", ":", "-."), strict=False):
        ax_q.axhline(value, color="0.4", linestyle=style, linewidth=1.0, label=label)
    ax_score.set(xlabel="gradient steps", ylabel=score_name, title=f"Evaluation ({score_name})")
    ax_q.set(xlabel="gradient steps", ylabel="average dataset Q-value", title="Average dataset Q-value")
    for ax in (ax_score, ax_q):
        ax.grid(alpha=0.3)
    handles, labels = ax_score.get_legend_handles_labels()
    q_handles, q_labels = ax_q.get_legend_handles_labels()
    if not handles:
        handles, labels = q_handles, q_labels
    else:  # the reference levels, drawn on the dataset-Q panel only
        extra = [(h, label) for h, label in zip(q_handles, q_labels) if label in (q_lines or {})]
        handles, labels = [*handles, *(h for h, _ in extra)], [*labels, *(label for _, label in extra)]
    env = title or next((run.env for runs in groups.values() for run in runs), "")
    fig.suptitle(f"{env}: mean ± s.e. over runs")
    fig.tight_layout()
    # one legend for both panels, to their right: it never covers a curve
    fig.legend(handles, labels, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, frameon=False)
    return fig


def _spans_decades(values: Any) -> bool:
    """Whether values read better on a log axis: all positive, spread over more than two orders of magnitude."""
    values = np.asarray(values, dtype=float)
    positive = values[values > 0]
    return bool(positive.size == values.size and positive.size > 1 and positive.max() > 100 * positive.min())


def plot_uncertainty_vs_error(
    uncertainty: Any,
    model_error: Any,
    u_low: float,
    u_high: float,
    path: str | os.PathLike,
    title: str = "",
) -> Path:
    """
    Uncertainty vs true model error, coloured by category, with each category's median error (left) and a box plot
    of the error per category (right): the paper's Figure 1.

    :param uncertainty: (n,) estimated uncertainty
    :param model_error: (n,) true one-step model error
    :param u_low: lower category bound (0.25 quantile of the seen states' uncertainty)
    :param u_high: upper category bound (0.75 quantile)
    :param path: the PNG to write
    :param title: figure title
    """
    u = np.asarray(uncertainty, dtype=float)
    err = np.asarray(model_error, dtype=float)
    keep = np.isfinite(u) & np.isfinite(err)
    # a finite uncertainty without a true error: a state the simulator cannot step (it cannot occur)
    unstable = int((np.isfinite(u) & ~np.isfinite(err)).sum()) if np.isfinite(err).any() else 0
    u, err = u[keep], err[keep]
    if u.size == 0:
        raise ValueError("No finite (uncertainty, model error) pairs to plot (was the true error recorded?).")
    category = categorize(u, u_low, u_high)
    plt = pyplot()
    fig, (ax, ax_box) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]})
    boxes, labels = [], []
    for code, name in enumerate(CATEGORIES):
        mask = category == code
        label = f"{name} uncertainty ({int(mask.sum())})"
        ax.scatter(u[mask], err[mask], s=6, alpha=0.5, color=_CATEGORY_COLORS[name], label=label)
        if mask.any():
            ax.axhline(np.median(err[mask]), color=_CATEGORY_COLORS[name], linestyle="--", linewidth=1)
            boxes.append(err[mask])
            labels.append(name)
    for bound in (u_low, u_high):
        ax.axvline(bound, color="grey", linestyle=":", linewidth=1)
    # errors spread over orders of magnitude (a maze's near 0, a few far off) read on a log scale, in both panels
    log_scale = _spans_decades(err)
    rho = spearman(u, err) if u.size > 2 else float("nan")
    ax.set(xlabel="estimated epistemic uncertainty", ylabel="true model error (mean |Δ|)",
           title="Uncertainty vs true error" + (f" (Spearman ρ = {rho:+.2f})" if np.isfinite(rho) else ""))  # fmt: skip
    # the lines explained in the legend: empty lines carry their labels (nothing drawn)
    ax.plot([], [], color="grey", linestyle=":", linewidth=1, label="filter band (u_low, u_high)")
    ax.plot([], [], color="grey", linestyle="--", linewidth=1, label="category median error")
    _legend_below(ax, markerscale=3, ncol=3)
    ax.grid(alpha=0.3)
    # every point shown: the few large errors are what a box plot without its outliers would hide
    box = ax_box.boxplot(boxes, patch_artist=True, showfliers=True, flierprops={"markersize": 2, "alpha": 0.4})
    if log_scale:
        ax.set_yscale("log")
        ax_box.set_yscale("log")
    ax_box.set_xticks(range(1, len(labels) + 1), labels)
    for patch, name in zip(box["boxes"], labels):
        patch.set_facecolor(_CATEGORY_COLORS[name])
        patch.set_alpha(0.5)
    ax_box.set(xlabel="uncertainty category", ylabel="true model error", title="Error per category")
    ax_box.grid(alpha=0.3)
    if unstable:
        left_out = f"{unstable} of {u.size + unstable} states left out: the simulator cannot step them"
        title = f"{title} ({left_out})" if title else left_out
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_uncertainty_sets(
    sets: Mapping[str, tuple[Any, Any]], u_low: float, u_high: float, path: str | os.PathLike, title: str = ""
) -> Path:
    """
    Claim (b) on each set of states one run's diagnostics probed (seen states, a PnF model's perturbation candidates
    of them): uncertainty against the true model error, one panel per set on shared axes, each with its Spearman ρ, so
    the two rankings and the two sets' spreads are read side by side.

    :param sets: name -> ((n,) uncertainty, (n,) true model error); pairs with a non-finite value are left out
    :param u_low: the filter band's lower bound (0.25 quantile of the seen states' uncertainty)
    :param u_high: its upper bound (0.75 quantile)
    :param path: the PNG to write
    :param title: figure title
    """
    cleaned = {}
    for name, (uncertainty, model_error) in sets.items():
        u, err = np.asarray(uncertainty, dtype=float), np.asarray(model_error, dtype=float)
        keep = np.isfinite(u) & np.isfinite(err)
        if keep.any():
            cleaned[name] = (u[keep], err[keep])
    if not cleaned:
        raise ValueError("No finite (uncertainty, model error) pairs in any set (was the true error recorded?).")
    # the perturbed states' uncertainty and error can lie orders of magnitude above the seen states' on shared axes
    log_y = _spans_decades(np.concatenate([err for _, err in cleaned.values()]))
    log_x = _spans_decades(np.concatenate([u for u, _ in cleaned.values()]))
    plt = pyplot()
    fig, axes = plt.subplots(1, len(cleaned), figsize=(5 * len(cleaned), 4), sharex=True, sharey=True, squeeze=False)
    for ax, (name, (u, err)) in zip(axes[0], cleaned.items(), strict=True):
        for code, category in enumerate(CATEGORIES):
            mask = categorize(u, u_low, u_high) == code
            ax.scatter(u[mask], err[mask], s=6, alpha=0.5, color=_CATEGORY_COLORS[category],
                       label=f"{category} uncertainty ({int(mask.sum())})")  # fmt: skip
        for bound in (u_low, u_high):
            ax.axvline(bound, color="grey", linestyle=":", linewidth=1)
        rho = spearman(u, err) if u.size > 2 else float("nan")
        ax.set(xlabel="estimated epistemic uncertainty", title=f"{name} ({u.size})"
               + (f": Spearman ρ = {rho:+.2f}" if np.isfinite(rho) else ""))  # fmt: skip
        ax.plot([], [], color="grey", linestyle=":", linewidth=1, label="filter band (u_low, u_high)")
        _legend_below(ax, markerscale=3, ncol=2)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("true model error (mean |Δ|)")
    if log_y:
        axes[0][0].set_yscale("log")
    if log_x:
        axes[0][0].set_xscale("log")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_filter_response(response: Mapping[str, Any], path: str | os.PathLike, title: str = "") -> Path:
    """
    The filter's response to the perturbation size (:func:`~sb3_pnf.analysis.filter_response.filter_response`):
    the share of candidates inside the band (the acceptance rate) and above it, against the mean move (left); the
    true one-step model error of all candidates and of the kept ones (right). Dashed: the seen states.

    :param response: the dict :func:`filter_response` returns
    :param path: the PNG to write
    :param title: figure title
    """
    rows = list(response["rows"])
    seen = next((r for r in rows if r["perturbation"] == "seen"), None)
    kinds = [k for k in dict.fromkeys(r["perturbation"] for r in rows) if k != "seen"]
    if not kinds:
        raise ValueError("No perturbed rows to plot.")
    plt = pyplot()
    fig, (ax_share, ax_error) = plt.subplots(1, 2, figsize=(11, 4))
    for kind, color in zip(kinds, ("tab:purple", "tab:orange", "tab:cyan")):
        part = [r for r in rows if r["perturbation"] == kind]
        move = [r["mean_move"] for r in part]
        ax_share.plot(move, [r["share_mid"] for r in part], "o-", color=color, label=f"{kind}: kept (inside the band)")
        ax_share.plot(move, [r["share_high"] for r in part], "s--", color=color, label=f"{kind}: above the band")
        ax_error.plot(move, [r["mean_error"] for r in part], "o-", color=color, label=f"{kind}: all candidates")
        ax_error.plot(move, [r["mean_error_kept"] for r in part], "s--", color=color, label=f"{kind}: kept")
    errors = np.array([r["mean_error"] for r in rows], dtype=float)
    has_errors = bool(np.isfinite(errors).any())
    if seen is not None:
        ax_share.axhline(seen["share_mid"], color="grey", linestyle=":", label="seen states: inside the band")
        if np.isfinite(seen["mean_error"]):
            ax_error.axhline(seen["mean_error"], color="grey", linestyle=":", label="seen states")
    ax_share.set(xscale="log", ylim=(0, 1), xlabel="mean L2 move of the candidates", ylabel="share of candidates")
    ax_share.set_title("Where the candidates' uncertainty falls")
    ax_error.set(xscale="log", xlabel="mean L2 move of the candidates", ylabel="true model error (mean |Δ|)")
    if has_errors:
        ax_error.set_yscale("log")
        # A raw Q-gradient step far off the data has errors of 1e10 and more (MuJoCo integrates an impossible state):
        # on an axis reaching them every other curve is flat. Cap it at 100x the largest error of a kept candidate
        # (or of the seen states) and say how far the rest went.
        finite = errors[np.isfinite(errors) & (errors > 0)]
        kept = np.array([r["mean_error_kept"] for r in rows], dtype=float)
        references = [*kept[np.isfinite(kept)], *(finite.min(keepdims=True) if finite.size else [])]
        top = 100.0 * max(references, default=np.inf)
        if finite.size and finite.max() > top:
            ax_error.set_ylim(top=top)
            ax_error.text(0.02, 0.97, f"off the axis: errors up to {finite.max():.2g}", transform=ax_error.transAxes,
                          ha="left", va="top", fontsize=8)  # fmt: skip
    else:  # the task's simulator cannot be set from an observation (e.g. Pen): no true errors
        # an empty panel with ticks and a legend of undrawn lines reads as data; only the sentence stays
        ax_error.clear()
        ax_error.set_axis_off()
        ax_error.text(0.5, 0.5, "no true model error for this task\n(its simulator cannot be set to a state)",
                      ha="center", va="center", transform=ax_error.transAxes)  # fmt: skip
    ax_error.set_title("True one-step model error")
    for ax in (ax_share, ax_error) if has_errors else (ax_share,):
        ax.grid(alpha=0.3)
        _legend_below(ax, fontsize=7)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_nn_distances(
    distances: Mapping[str, Mapping[int, np.ndarray]],
    path: str | os.PathLike,
    bins: int = 50,
    title: str = "",
    trained_horizon: int | None = None,
) -> Path:
    """
    Histograms of the nearest-neighbour L2 distance from unseen rollout states to the dataset, one panel per horizon,
    one colour per method, medians as vertical lines (the paper's Figure 6).

    :param distances: label -> horizon -> distances
    :param path: the PNG to write
    :param bins: histogram bins (shared by the methods of a panel)
    :param title: figure title
    :param trained_horizon: the rollout length the runs trained with, if known: a panel of a longer horizon says it
        rolls the model out beyond training, so its distances are not read as what training saw
    """
    horizons = sorted({h for per_h in distances.values() for h in per_h})
    if not horizons:
        raise ValueError("No distances to plot.")
    plt = pyplot()
    fig, axes = plt.subplots(1, len(horizons), figsize=(4.5 * len(horizons), 3.8), squeeze=False)
    for ax, horizon in zip(axes[0], horizons):
        values = [np.asarray(per_h.get(horizon, []), dtype=float) for per_h in distances.values()]
        pooled = np.concatenate([v for v in values if v.size]) if any(v.size for v in values) else np.zeros(1)
        edges = np.histogram_bin_edges(pooled, bins=bins)
        for label, v in zip(distances, values):
            if not v.size:
                continue
            _, _, patches = ax.hist(v, bins=edges, alpha=0.45, label=f"{label} ({v.size})")
            ax.axvline(np.median(v), color=patches[0].get_facecolor(), alpha=1.0, linewidth=2)
        beyond = trained_horizon is not None and horizon > trained_horizon
        panel = f"horizon {horizon}" + (f"\n(beyond the {trained_horizon}-step rollouts trained with)" if beyond else "")
        ax.set(xlabel="L2 distance to nearest dataset state", ylabel="states", title=panel)
        ax.grid(alpha=0.3)
        _legend_below(ax, ncol=1)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_dataset_fraction(groups: Mapping[str, list[Run]], path: str | os.PathLike, title: str | None = None) -> Path:
    """
    Final normalised score and final average dataset Q-value against the dataset fraction each run trained on,
    mean ± s.e. over the runs of each (group, fraction) (the paper's Figure 4).

    :param groups: label -> runs (their ``dataset_fraction`` hyperparameter, default 1.0)
    :param path: the PNG to write
    :param title: figure title
    """
    plt = pyplot()
    fig, (ax_score, ax_q) = plt.subplots(1, 2, figsize=(11, 4))
    plotted = 0
    for label, runs in groups.items():
        by_fraction: dict[float, list[Run]] = {}
        for run in runs:
            by_fraction.setdefault(run.dataset_fraction, []).append(run)
        fractions = sorted(by_fraction)
        for ax, value in ((ax_score, Run.final_score), (ax_q, Run.final_dataset_q)):
            stats = np.array([_mean_se([value(r) for r in by_fraction[f]]) for f in fractions])
            ok = np.isfinite(stats[:, 0])
            if not ok.any():
                continue
            ax.errorbar(np.array(fractions)[ok], stats[ok, 0], yerr=stats[ok, 1], marker="o", capsize=3, label=label)
            plotted += 1
    if plotted == 0:
        plt.close(fig)
        raise ValueError("None of the runs has a final score or dataset Q-value recorded.")
    ax_score.set(xlabel="dataset fraction", ylabel="normalised score", title="Score vs dataset fraction")
    ax_q.set(xlabel="dataset fraction", ylabel="average dataset Q-value", title="Average dataset Q vs dataset fraction")
    for ax in (ax_score, ax_q):
        ax.grid(alpha=0.3)
        _legend_below(ax)
    env = title or next((run.env for runs in groups.values() for run in runs), "")
    fig.suptitle(f"{env}: mean ± s.e. over runs")
    return _save(fig, path)


def plot_final_score_bars(
    scores: Mapping[str, Sequence[float | None]], path: str | os.PathLike, title: str = "", ylabel: str = "normalised score"
) -> Path:
    """
    Bars of the final score per method, mean ± s.e. over its runs, each run a dot (the paper's sign-ablation figure).

    :param scores: label -> final scores of its runs (None for runs without one)
    :param path: the PNG to write
    :param title: figure title
    :param ylabel: y-axis label
    """
    labels = list(scores)
    if not labels:
        raise ValueError("No scores to plot.")
    stats = np.array([_mean_se(scores[label]) for label in labels])
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(1.6 * len(labels) + 2, 3.8))
    x = np.arange(len(labels))
    ax.bar(x, np.nan_to_num(stats[:, 0]), yerr=np.nan_to_num(stats[:, 1]), capsize=4, alpha=0.6)
    for i, label in enumerate(labels):
        values = [v for v in scores[label] if v is not None and np.isfinite(v)]
        ax.scatter(np.full(len(values), i), values, color="black", s=12, zorder=3)
    ax.set_xticks(x, [f"{label}\n({sum(v is not None for v in scores[label])} runs)" for label in labels])
    ax.set(ylabel=ylabel, title=title)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)
