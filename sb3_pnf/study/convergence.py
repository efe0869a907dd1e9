"""The convergence pilot's rule: from a long learning curve, the budget at which a study's runs have finished learning.

A comparison made while the curves still move compares learning speeds, not final policies. The pilot runs COMBO,
one seed per task, far past any budget the study can afford (``studies/pilot-v3.yml``), evaluating every
``eval_freq`` steps on 20 or more episodes; this module reads its curves and says, per task, the smallest budget at
which both curves have flattened:

**The rule** (:func:`plateau_budget`). A budget ``B`` (an evaluation step) is *converged* when, over the last
``tail`` fraction of the curve up to it (the window ``[(1 − tail)·B, B]``, default the last 20 %):

* the **score** moves less than the evaluation noise: the least-squares line through the window's evaluations changes
  by at most ``noise_factor`` (default 2) standard errors of one evaluation (the median over the window of the
  evaluations' own standard errors, from their episodes), and
* the **average dataset Q-value** moves by at most ``q_tolerance`` (default 5 %) of its mean magnitude in the window,
  by the same least-squares line;

and every later budget up to the end of the curve is converged too (a curve that flattens, then rises or falls again,
is not converged at its first flat stretch). The chosen budget is the smallest converged ``B`` at or above
``min_budget``, capped by ``cap``: the cap bounds the budget chosen, not the curve read, so the windows past the cap
are judged too (a pilot run on to 200 000 steps whose curve moves again at 110 000 is not converged at a cap of
100 000). A curve with none is *not converged within the cap*, and a task whose curve is not converged stays out of
the study's score claims.

The same rule on one curve alone (``metrics=("score",)`` or ``("dataset_q",)``) says which claims a task may enter:
one whose average dataset Q has settled within the cap but whose score has not may be read for the paper's claim (a)
(lower dataset Q) and stays out of the score claims.

The window needs at least ``min_points`` evaluations (default 3): with evaluations every 10 000 steps and the last
20 %, the earliest budget that can be judged is 100 000 steps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

METRICS = ("score", "dataset_q")


@dataclass(frozen=True)
class Curve:
    """
    One run's learning curve.

    :param steps: gradient steps of the evaluations, increasing.
    :param score: mean normalised score of each evaluation.
    :param score_se: its standard error over the evaluation's episodes.
    :param dataset_q: the average dataset Q-value at each evaluation (same steps).
    """

    steps: np.ndarray
    score: np.ndarray
    score_se: np.ndarray
    dataset_q: np.ndarray


@dataclass(frozen=True)
class WindowCheck:
    """What the rule saw in the window ending at ``budget``."""

    budget: int
    score_change: float
    score_noise: float
    q_change: float
    q_scale: float

    @property
    def score_flat(self) -> bool:
        return abs(self.score_change) <= self.score_noise

    def q_flat(self, tolerance: float) -> bool:
        return abs(self.q_change) <= tolerance * self.q_scale


@dataclass(frozen=True)
class Verdict:
    """
    The rule's answer for one curve.

    :param budget: the chosen budget (gradient steps), None when the curve is not converged within the cap.
    :param converged: whether a budget was found.
    :param reason: one sentence, from the numbers.
    :param last: the check of the window at the end of the curve (or at the cap).
    :param rule: the rule's parameters.
    """

    budget: int | None
    converged: bool
    reason: str
    last: WindowCheck | None
    rule: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["last"] = asdict(self.last) if self.last is not None else None
        return out


def _line_change(x: np.ndarray, y: np.ndarray) -> float:
    """How much the least-squares line through ``(x, y)`` changes from the first ``x`` to the last."""
    slope = np.polyfit(x, y, 1)[0]
    return float(slope * (x[-1] - x[0]))


def flat_false_alarm(points: int = 3, noise_factor: float = 2.0) -> float:
    """
    The chance that the rule calls a flat score curve still moving: over ``points`` equally spaced evaluations whose
    scores differ only by independent Gaussian noise of one evaluation's standard error σ, the least-squares line's
    change from the first to the last has standard deviation σ·√(12(k − 1) / (k(k + 1))) (√2·σ at three), and it
    exceeds ``noise_factor``·σ with this probability (0.157 at three evaluations and the default factor 2).
    """
    from scipy.stats import norm

    k = int(points)
    if k < 2:
        raise ValueError(f"a line needs at least 2 evaluations, got {points}")
    spread = np.sqrt(12.0 * (k - 1) / (k * (k + 1)))
    return float(2.0 * norm.sf(noise_factor / spread))


def window_check(
    curve: Curve, budget: int, tail: float = 0.2, noise_factor: float = 2.0, min_points: int = 3
) -> WindowCheck | None:
    """The rule's measurements over ``[(1 − tail)·budget, budget]``, or None when the window has too few evaluations."""
    inside = (curve.steps >= (1.0 - tail) * budget - 1e-9) & (curve.steps <= budget)
    if int(inside.sum()) < min_points:
        return None
    x = curve.steps[inside].astype(np.float64)
    noise = noise_factor * float(np.median(curve.score_se[inside]))
    q = curve.dataset_q[inside]
    return WindowCheck(
        budget=int(budget),
        score_change=_line_change(x, curve.score[inside]),
        score_noise=noise,
        q_change=_line_change(x, q),
        q_scale=float(np.mean(np.abs(q))),
    )


def plateau_budget(
    curve: Curve,
    *,
    tail: float = 0.2,
    noise_factor: float = 2.0,
    q_tolerance: float = 0.05,
    min_points: int = 3,
    min_budget: int = 0,
    cap: int | None = None,
    metrics: tuple[str, ...] = METRICS,
) -> Verdict:
    """
    The smallest budget at which the curve has converged and stays so (the module's rule).

    :param curve: the pilot run's curve.
    :param tail: the window, as a fraction of the budget.
    :param noise_factor: how many evaluation standard errors the score's line may move over the window.
    :param q_tolerance: how much the dataset Q's line may move over the window, relative to its magnitude.
    :param min_points: evaluations a window needs.
    :param min_budget: no budget below this.
    :param cap: the most the study can afford (budgets above it are not considered).
    :param metrics: the curves that must be flat: both (the study's budget), or one of them alone, for the claims
        that rest on that curve only (a task whose dataset Q has settled but whose score has not may enter the claims
        about Q and stay out of those about the score).
    """
    unknown = set(metrics) - set(METRICS)
    if unknown or not metrics:
        raise ValueError(f"metrics must be a non-empty subset of {METRICS}, got {metrics!r}.")
    rule = {
        "tail": tail,
        "noise_factor": noise_factor,
        "q_tolerance": q_tolerance,
        "min_points": min_points,
        "cap": cap,
        "metrics": list(metrics),
    }
    use_score, use_q = "score" in metrics, "dataset_q" in metrics
    # Every window to the end of the curve is judged, past the cap too: the cap bounds the budget chosen, not the
    # curve read, so a curve flat at the cap that moves again after it is not converged there.
    budgets = [int(b) for b in curve.steps if b >= min_budget]
    checks = [c for c in (window_check(curve, b, tail, noise_factor, min_points) for b in budgets) if c is not None]
    within = [c for c in checks if cap is None or c.budget <= cap]
    if not within:
        return Verdict(
            None, False, f"too short to judge: fewer than {min_points} evaluations in the last {tail:.0%}.", None, rule
        )

    def flat(c: WindowCheck) -> bool:
        return (c.score_flat or not use_score) and (c.q_flat(q_tolerance) or not use_q)

    def moves_text(c: WindowCheck) -> str:
        parts = []
        if use_score and not c.score_flat:
            parts.append(
                f"the score still moves {c.score_change:+.1f} over the last {tail:.0%} (threshold "
                f"{c.score_noise:.1f}: {noise_factor:g} × an evaluation's s.e.)"
            )
        if use_q and not c.q_flat(q_tolerance):
            parts.append(f"the dataset Q still moves {c.q_change / max(c.q_scale, 1e-12):+.1%} (tolerance {q_tolerance:.0%})")
        return " and ".join(parts)

    last = within[-1]  # the window at the largest budget the study may take
    # the first budget within the cap from which every later window, to the end of the curve, is converged
    first = None
    for check in reversed(checks):
        if not flat(check):
            break
        if check.budget <= last.budget:
            first = check
    if first is None:
        if not flat(last):
            where = f"at {last.budget:,} steps" + (
                " (the cap)" if cap is not None and last.budget >= cap else " (the end of the curve)"
            )
            return Verdict(None, False, f"not converged {where}: {moves_text(last)}.", last, rule)
        after = next(c for c in checks if c.budget > last.budget and not flat(c))
        return Verdict(
            None,
            False,
            f"not converged at {last.budget:,} steps (the cap): flat there, but not after it: at {after.budget:,} steps "
            f"{moves_text(after)}.",
            last,
            rule,
        )
    later = checks[checks.index(first) :]
    end = int(curve.steps[-1])
    moves = []
    if use_score:
        moves.append(f"the score moves at most {max(abs(c.score_change) for c in later):.1f} (threshold "
                     f"{first.score_noise:.1f}: {noise_factor:g} × an evaluation's s.e.)")  # fmt: skip
    if use_q:
        moves.append(f"the dataset Q moves at most {max(abs(c.q_change) / max(c.q_scale, 1e-12) for c in later):.1%}")
    reason = (f"converged from {first.budget:,} steps: over each later window to the end of the curve "
              f"({end:,} steps) " + " and ".join(moves) + ".")  # fmt: skip
    return Verdict(first.budget, True, reason, last, rule)


def read_curve(run_folder: str | Path) -> Curve:
    """
    A run's curve from its folder: ``normalized_scores.npz`` (the evaluations) and ``dataset_q.npz`` (the
    :class:`~sb3_pnf.training.callbacks.DatasetQCallback`), matched on their steps.
    """
    folder = Path(run_folder)
    scores_file = next(folder.rglob("normalized_scores.npz"), None)
    q_file = next(folder.rglob("dataset_q.npz"), None)
    if scores_file is None or q_file is None:
        raise FileNotFoundError(f"{folder} has no normalized_scores.npz and dataset_q.npz (no evaluation recorded yet).")
    with np.load(scores_file) as s, np.load(q_file) as q:
        steps = np.asarray(s["timesteps"], dtype=np.int64)
        q_by_step = dict(
            zip(np.asarray(q["timesteps"]).astype(np.int64).tolist(), np.asarray(q["dataset_q"]).tolist(), strict=True)
        )
        keep = np.array([int(t) in q_by_step for t in steps], dtype=bool)
        return Curve(
            steps=steps[keep],
            score=np.asarray(s["mean"], dtype=np.float64)[keep],
            score_se=np.asarray(s["stderr"], dtype=np.float64)[keep],
            dataset_q=np.array([q_by_step[int(t)] for t in steps[keep]], dtype=np.float64),
        )


def pilot_verdicts(pilot_folder: str | Path, cap: int | None = None, **rule: Any) -> dict[str, dict[str, Any]]:
    """
    The rule's verdict for every run of a pilot study folder (``runs/<task>/<variant>/seed<k>``): on both curves (the
    budget) and on each curve alone (which claims the task may enter).

    :return: task -> ``{"run", "steps", "verdict", "by_metric": {"score": ..., "dataset_q": ...}}``.
    """
    out: dict[str, dict[str, Any]] = {}
    for task_dir in sorted(Path(pilot_folder, "runs").iterdir()):
        for seed_dir in sorted(task_dir.glob("*/seed*")):
            try:
                curve = read_curve(seed_dir)
            except FileNotFoundError:
                continue
            out[task_dir.name] = {
                "run": str(seed_dir.relative_to(pilot_folder)),
                "steps": int(curve.steps[-1]) if len(curve.steps) else 0,
                "verdict": plateau_budget(curve, cap=cap, **rule).to_dict(),
                "by_metric": {m: plateau_budget(curve, cap=cap, metrics=(m,), **rule).to_dict() for m in METRICS},
            }
    return out


def _budget_text(verdict: dict[str, Any]) -> str:
    return f"{verdict['budget']:,}" if verdict["budget"] is not None else "-"


def verdict_table(verdicts: dict[str, dict[str, Any]]) -> str:
    """The verdicts as Markdown: the budget (both curves flat), each curve's own, and the rule's sentence."""
    lines = [
        "| task | steps run | budget (both flat) | score flat from | dataset Q flat from | verdict |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for task, entry in verdicts.items():
        v, by = entry["verdict"], entry.get("by_metric", {})
        score = _budget_text(by["score"]) if "score" in by else "?"
        q = _budget_text(by["dataset_q"]) if "dataset_q" in by else "?"
        lines.append(f"| {task} | {entry['steps']:,} | {_budget_text(v)} | {score} | {q} | {v['reason']} |")
    return "\n".join(lines)


def claims_lines(verdicts: dict[str, dict[str, Any]], cap: int | None) -> list[str]:
    """
    Which claims each task may enter at the cap: score claims need the score flat within it, claims about the average
    dataset Q-value (the paper's claim (a)) the dataset Q flat within it.
    """
    within = f"within {cap:,} steps" if cap else "within the curve"
    lines = []
    for metric, what in (("score", "score claims"), ("dataset_q", "dataset-Q claims")):
        keep = [t for t, e in verdicts.items() if e.get("by_metric", {}).get(metric, {}).get("converged")]
        out = [t for t in verdicts if t not in keep]
        lines.append(
            f"* **{what}**: "
            + (", ".join(f"`{t}`" for t in keep) + f" (curve flat {within})" if keep else f"no task (none flat {within})")
            + ("; out: " + ", ".join(f"`{t}`" for t in out) if out else "")
            + "."
        )
    return lines


RULE_TEXT = (
    "A budget B is converged when, over the last 20 % of the curve up to it, the least-squares line of the score "
    "moves by at most 2 standard errors of one evaluation (the window's median) and that of the average dataset "
    "Q-value by at most 5 % of its magnitude, and every later budget is converged too, to the end of the pilot's "
    "curve (past the cap as well: the cap bounds the budget chosen, not the curve read); the chosen budget is the "
    "smallest such B within the cap (sb3_pnf/study/convergence.py). With an evaluation every 10,000 steps a window "
    "holds 3 evaluations at B = 100,000, and its line's change is then the last minus the first: a swing inside it "
    "is seen only by the windows after it."
)


def plot_curves(pilot_folder: str | Path, verdicts: dict[str, dict[str, Any]]) -> Path:
    """
    ``pilot_curves.png``: per task, the score (with its standard error) and the dataset Q, each panel marking where
    its own curve is flat (dashed) and the cap (dotted, where the curve runs past it).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    folder = Path(pilot_folder)
    tasks = list(verdicts)
    thousands = FuncFormatter(lambda x, _: f"{x / 1000:.0f}k")
    fig, axes = plt.subplots(2, max(len(tasks), 1), figsize=(4.2 * max(len(tasks), 1), 6.0), squeeze=False)
    for col, task in enumerate(tasks):
        curve = read_curve(folder / verdicts[task]["run"])
        entry = verdicts[task]
        cap = entry["verdict"]["rule"].get("cap")
        top, bottom = axes[0][col], axes[1][col]
        top.plot(curve.steps, curve.score, color="tab:blue", label="score")
        top.fill_between(curve.steps, curve.score - curve.score_se, curve.score + curve.score_se, color="tab:blue", alpha=0.2)
        bottom.plot(curve.steps, curve.dataset_q, color="tab:red", label="dataset Q")
        # each panel marks where its own curve is flat (the rule on that curve alone) and the cap it was judged under
        for ax, metric in ((top, "score"), (bottom, "dataset_q")):
            budget = entry.get("by_metric", {}).get(metric, entry["verdict"])["budget"]
            if budget is not None:
                ax.axvline(budget, color="black", linestyle="--", linewidth=1, label=f"flat from {budget / 1000:.0f}k")
            if cap is not None and cap != budget and cap < curve.steps[-1]:
                ax.axvline(cap, color="grey", linestyle=":", linewidth=1, label=f"cap {cap / 1000:.0f}k")
            ax.set_xlabel("gradient steps")
            ax.xaxis.set_major_formatter(thousands)
            ax.legend(loc="best", fontsize=8, frameon=False)
        top.set_title(task, fontsize=10)
        top.set_ylabel("normalised score")
        bottom.set_ylabel("average dataset Q")
    fig.tight_layout()
    path = folder / "pilot_curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_verdicts(pilot_folder: str | Path, cap: int | None = None, command: str = "", **rule: Any) -> Path:
    """Write ``CONVERGENCE.md``, ``convergence.json`` and ``pilot_curves.png`` into the pilot folder."""
    from sb3_pnf.common.io import write_text_atomic

    verdicts = pilot_verdicts(pilot_folder, cap=cap, **rule)
    folder = Path(pilot_folder)
    write_text_atomic(folder / "convergence.json", json.dumps(verdicts, indent=1) + "\n")
    if verdicts:
        plot_curves(folder, verdicts)
    lines = [
        "# Convergence pilot: the rule's verdict",
        "",
        RULE_TEXT + (f" Cap: {cap:,} steps." if cap else ""),
        "",
        verdict_table(verdicts),
        "",
        "What each task may enter, by the same rule on each curve alone:",
        "",
        *claims_lines(verdicts, cap),
        "",
        "![pilot curves](pilot_curves.png)" if verdicts else "No run has an evaluation yet.",
    ]
    if command:
        lines += ["", f"Written by `{command}`."]
    return write_text_atomic(folder / "CONVERGENCE.md", "\n".join(lines) + "\n")
