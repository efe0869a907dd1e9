"""
The report's first step: every planned run of a study folder and what it recorded (:func:`collect_results`), as a
tidy table, one row per run (:func:`results_frame`, written as ``RESULTS.csv``), and the variant the others are
compared with (:func:`resolve_baseline`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from sb3_pnf.analysis.pnf_log import pnf_summary
from sb3_pnf.analysis.runs import Run
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.common.stats import spearman
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.reevaluation import read_reevaluation
from sb3_pnf.study.spec import RunSpec, Study, StudyError
from sb3_pnf.training.callbacks import ADMISSIBLE_Q_SLACK

#: The default variant every other one is compared with (``--baseline``).
BASELINE = "COMBO"

#: Marks a seed left out of a paired comparison: its two runs were trained on different copies of the dataset or
#: different fits of the dynamics model.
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
    "q_bound_low",
    "q_bound_high",
    "steps",
    "pnf_mean_distance",
    "pnf_final_distance",
    "pnf_acceptance_rate",
    "pnf_perturbed_share",
    "pnf_final_perturbed_share",
    "reevaluated_score",
    "reevaluated_episodes",
    "final_episodes_gap",
    "tail_score",
    "training_dataset_q",
    "attempts",
    "dataset",
    "dynamics",
    "uncertainty_error_spearman",
    "uncertainty_error_spearman_seen",
    "uncertainty_error_spearman_perturbed",
    "perturbed_in_band_share",
    "in_band_error_ratio",
    "in_band_error_tail_share",
    "uncertainty_error_spearman_in_band",
    "run_id",
    "run_folder",
)
#: Claim (b)'s three sets of states, each as the diagnostics' record of the Spearman correlation on it
#: (:class:`~sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback`) and the column of the tidy table that holds a run's
#: final one: transitions sampled from the model rollout buffer (states the model predicted; for PnF also its augmented
#: start states), dataset states at the policy's deterministic action, and a PnF model's own perturbation candidates of
#: those states before the filter (none for COMBO and the *Filter only* control).
SPEARMAN_SETS = {
    "rollout": ("error_uncertainty_spearman", "uncertainty_error_spearman"),
    "seen": ("error_uncertainty_spearman_seen", "uncertainty_error_spearman_seen"),
    "perturbed": ("error_uncertainty_spearman_perturbed", "uncertainty_error_spearman_perturbed"),
}


@dataclass
class RunResult:
    """One planned run of a study and what it recorded (None where it has not finished)."""

    spec: RunSpec
    run: Run | None
    final_score: float | None
    final_dataset_q: float | None
    steps: int | None = None
    #: PnF's augmented start states (see :func:`~sb3_pnf.analysis.pnf_log.pnf_summary`); empty for a run without PnF statistics
    pnf: dict[str, float] = field(default_factory=dict)
    #: the copy of the dataset it was trained on (see :func:`dataset_copy`); "" where not recorded
    dataset: str = ""
    #: the fit of the dynamics model it was trained with (see :func:`dynamics_fit`); "" where not recorded
    dynamics: str = ""
    #: at its last diagnostics, the rank correlation of the ensemble's uncertainty with the true model error on
    #: model-rollout transitions (:func:`final_uncertainty_spearman`); NaN where not recorded
    uncertainty_error_spearman: float = math.nan
    #: the same on seen states (dataset states at the policy's deterministic action); NaN where not recorded
    uncertainty_error_spearman_seen: float = math.nan
    #: the same on a PnF model's perturbation candidates of those states, before the filter; NaN where not recorded
    uncertainty_error_spearman_perturbed: float = math.nan
    #: its final model's normalised score re-evaluated on more episodes (``python -m sb3_pnf.study reevaluate``), and
    #: on how many; NaN / None where it was not
    reevaluated_score: float = math.nan
    reevaluated_episodes: int | None = None
    #: the re-evaluation's first episodes (those of the final evaluation, from the same seed) minus its others, in mean
    #: normalised score (:func:`final_episodes_gap`); NaN where not re-evaluated on more episodes than the final one
    final_episodes_gap: float = math.nan
    #: the range a discounted return can take on its data, ``[min(0, r_min), max(0, r_max)] / (1 - γ)`` widened by
    #: :data:`~sb3_pnf.training.callbacks.ADMISSIBLE_Q_SLACK` of its width a side, which its average dataset Q-value
    #: should stay inside (:meth:`~sb3_pnf.analysis.runs.Run.q_bounds`); None where not recorded
    q_bounds: tuple[float, float] | None = None
    #: the mean normalised score of its evaluations during the last :data:`TAIL_FRACTION` of training
    #: (:func:`tail_score`); NaN where not recorded
    tail_score: float = math.nan
    #: the mean of its average dataset Q-values over all its evaluations during training (:func:`training_dataset_q`);
    #: NaN where not recorded
    training_dataset_q: float = math.nan
    #: how many times the study started it (more than 1: resumed from a checkpoint); None where not recorded
    attempts: int | None = None
    #: its perturbation candidates inside the filter's band at its last diagnostics (:func:`in_band_summary`): their
    #: share, their mean true error over the seen states', and the rank correlation among them; NaN where not recorded
    in_band: dict[str, float] = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.final_score is not None


#: The part of training whose evaluations :func:`tail_score` averages: the window the convergence rule judges.
TAIL_FRACTION = 0.2


def tail_score(run: Run, fraction: float = TAIL_FRACTION) -> float:
    """
    The mean normalised score of a run's evaluations during training from ``1 - fraction`` of its steps on (at the
    study's 100 000 steps with an evaluation every 10 000: those at 80 000, 90 000 and 100 000). Where a policy's
    score swings from one evaluation to the next (walker2d's did, by tens of points), it is a steadier reading of the
    late policies than one final evaluation; several policies, not the final one. NaN without a normalised score curve.
    """
    steps, values, name = run.score_curve()
    if name != "normalised score" or not len(steps):
        return math.nan
    late = steps >= (1.0 - fraction) * float(steps.max()) - 1e-9
    return float(np.mean(values[late]))


def training_dataset_q(run: Run) -> float:
    """
    The mean of a run's average dataset Q-values over all its evaluations during training (at the study's 100 000
    steps with a record every 10 000: ten of them, equally spaced, so the mean is the curve's time average): lower on
    average over training, early values weighing as much as late ones, which the final value alone does not show. NaN
    without a dataset-Q curve.
    """
    _, values = run.q_curve()
    return float(np.mean(values)) if len(values) else math.nan


def evaluations_below(
    frame: pd.DataFrame, comparisons: pd.DataFrame, baseline: str
) -> dict[tuple[str, str, str], list[tuple[int, int, int]]]:
    """
    At how many of its evaluations each compared variant's average dataset Q-value lay below the baseline's, on the
    same seed and at the same step: the paper's "throughout the 500 epochs" read evaluation by evaluation, which a mean
    over training (:func:`training_dataset_q`) does not give (one large gap can outweigh many small ones of the other
    sign).

    :param frame: the tidy table (its ``run_folder`` column names each run's folder)
    :param comparisons: the paired comparisons (:func:`~.statistics.paired_comparisons`): their ``seeds`` are the pairs
        counted, so the same dataset copy and dynamics fit
    :param baseline: the variant compared with
    :return: (stage, task, variant) -> per paired seed ``(seed, evaluations below, evaluations at a common step)``;
        a seed whose runs have no curve on disk is left out
    """
    if comparisons.empty:
        return {}
    folders = {
        (row.stage, row.task, row.variant, int(row.seed)): row.run_folder
        for row in frame[frame["finished"]].itertuples()
        if row.run_folder
    }

    def curve(key: tuple[str, str, str, int]) -> tuple[np.ndarray, np.ndarray]:
        folder = folders.get(key)
        return Run(folder).q_curve() if folder and Path(folder).is_dir() else (np.zeros(0), np.zeros(0))

    counts: dict[tuple[str, str, str], list[tuple[int, int, int]]] = {}
    for row in comparisons.itertuples():
        per_seed = []
        for seed in row.seeds:
            steps, values = curve((row.stage, row.task, row.variant, int(seed)))
            base_steps, base_values = curve((row.stage, row.task, baseline, int(seed)))
            common, mine, theirs = np.intersect1d(steps, base_steps, return_indices=True)
            if len(common):
                per_seed.append((int(seed), int(np.sum(values[mine] < base_values[theirs])), len(common)))
        if per_seed:
            counts[(row.stage, row.task, row.variant)] = per_seed
    return counts


#: Below this many perturbation candidates inside the filter's band (or seen states inside it), :func:`in_band_summary`
#: gives neither their error ratio nor a correlation among them: a handful of states says nothing.
MIN_IN_BAND = 20
#: The keys of :func:`in_band_summary`, each a column of the tidy table.
IN_BAND_KEYS = (
    "perturbed_in_band_share",
    "in_band_error_ratio",
    "in_band_error_tail_share",
    "uncertainty_error_spearman_in_band",
)
#: The seen states' error quantile :func:`in_band_summary` counts the kept perturbed states above: a share of
#: ``1 - TAIL_QUANTILE`` where the two sets err alike.
TAIL_QUANTILE = 0.9


def in_band_summary(run: Run) -> dict[str, float]:
    """
    Claim (b) on the perturbed states the filter would keep: at a run's last diagnostics, its perturbation candidates
    whose uncertainty lies strictly inside the band (``u_low < u < u_high``, the filter's own test, the band's
    quantiles of the same estimator over the diagnostics' fixed sample of dataset states rather than the filter's
    batch) and whose true error the simulator gave, set against the seen states inside the same band: at a like
    uncertainty, does the model err alike on the states PnF adds and on the data? Medians and quantiles, not means: the
    true errors are heavy-tailed, and a few large ones would carry a mean.

    :return: ``perturbed_in_band_share`` (the kept candidates' share of those with a true error),
        ``in_band_error_ratio`` (their median true one-step error over the in-band seen states' median: above 1, the
        model errs more on the kept states than on data at the same uncertainty), ``in_band_error_tail_share`` (the
        share of them above the in-band seen states' :data:`TAIL_QUANTILE` quantile of error: ``1 - TAIL_QUANTILE``
        where the two err alike) and ``uncertainty_error_spearman_in_band`` (Spearman among them); the last three NaN
        below :data:`MIN_IN_BAND` kept or in-band seen states; empty for a run without a perturbed set (COMBO,
        *Filter only*, diagnostics from before the set was recorded)
    """
    data = run.dynamics_diagnostics
    needed = ("uncertainty_perturbed", "model_error_perturbed", "uncertainty_seen", "model_error_seen")
    if data is None or any(key not in data or not len(data[key]) for key in needed):
        return {}
    u, error = np.asarray(data["uncertainty_perturbed"][-1]), np.asarray(data["model_error_perturbed"][-1])
    u_seen, error_seen = np.asarray(data["uncertainty_seen"][-1]), np.asarray(data["model_error_seen"][-1])
    measured = np.isfinite(u) & np.isfinite(error)
    if not measured.any():
        return {}
    low, high = float(data["u_low"][-1]), float(data["u_high"][-1])
    kept = measured & (u > low) & (u < high)
    seen = np.isfinite(u_seen) & np.isfinite(error_seen) & (u_seen > low) & (u_seen < high)
    summary = {"perturbed_in_band_share": float(kept.sum() / measured.sum())}
    enough = kept.sum() >= MIN_IN_BAND and seen.sum() >= MIN_IN_BAND
    reference = float(np.median(error_seen[seen])) if enough else math.nan
    ratio = float(np.median(error[kept])) / reference if enough and reference > 0 else math.nan
    summary["in_band_error_ratio"] = ratio
    tail = float(np.quantile(error_seen[seen], TAIL_QUANTILE)) if enough else math.nan
    summary["in_band_error_tail_share"] = float(np.mean(error[kept] > tail)) if enough else math.nan
    rho = spearman(u[kept], error[kept]) if enough else math.nan
    summary["uncertainty_error_spearman_in_band"] = float(rho) if math.isfinite(rho) else math.nan
    return summary


def returns_range(low: Any, high: Any) -> tuple[Any, Any]:
    """
    The range a discounted return can take on a run's data, ``[min(0, r_min), max(0, r_max)] / (1 − γ)``, from the
    admitted range it records (``q_bound_low``, ``q_bound_high``: that range widened by
    :data:`~sb3_pnf.training.callbacks.ADMISSIBLE_Q_SLACK` of its width a side). Numbers or pandas Series alike.
    """
    width = (high - low) / (1.0 + 2.0 * ADMISSIBLE_Q_SLACK)
    return low + ADMISSIBLE_Q_SLACK * width, high - ADMISSIBLE_Q_SLACK * width


def _final_steps(run: Run) -> int | None:
    """Gradient steps of the final evaluation (else of the last dataset-Q record)."""
    final = run.final_evaluation or {}
    if final.get("timesteps") is not None:
        return int(final["timesteps"])
    steps, _ = run.q_curve()
    return int(steps[-1]) if len(steps) else None


def dataset_copy(state: dict[str, Any]) -> str:
    """
    Which copy of its dataset a run was trained on, from its state record: the first 12 characters of the dataset's
    fingerprint, the copies of its attempts joined by ``+`` when a resumed run met another copy; "" where the run
    recorded none.
    """
    attempts = [*state.get("inputs_history", []), state.get("inputs") or {}]
    copies = list(dict.fromkeys(str(i["dataset"])[:12] for i in attempts if i.get("dataset")))
    return "+".join(copies)


def dynamics_fit(state: dict[str, Any]) -> str:
    """
    Which fit of its dynamics model a run was trained with, from its state record: the first 12 characters of the
    fit's fingerprint, the fits of its attempts joined by ``+``; "" where the run recorded none.
    """
    attempts = [*state.get("inputs_history", []), state.get("inputs") or {}]
    fits = list(dict.fromkeys(str(i["dynamics_fingerprint"])[:12] for i in attempts if i.get("dynamics_fingerprint")))
    return "+".join(fits)


def final_uncertainty_spearman(run: Run, states: str = "rollout") -> float:
    """
    The run's last recorded Spearman correlation between the ensemble's uncertainty and the true one-step model error,
    as the :class:`~sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback` measures it on one of claim (b)'s sets of
    states (:data:`SPEARMAN_SETS`).

    :param run: a finished run
    :param states: ``"rollout"`` (transitions sampled from the model rollout buffer: states the model predicted, and for
        PnF its augmented start states), ``"seen"`` (dataset states at the policy's deterministic action) or
        ``"perturbed"`` (a PnF model's perturbation candidates of those states, before the filter)
    :return: NaN where the run recorded none: no diagnostics, a task whose simulator cannot be set from an observation,
        a run from before the callback recorded that set, or a variant that perturbs nothing (``"perturbed"``)
    """
    key = SPEARMAN_SETS[states][0]
    data = run.dynamics_diagnostics
    if data is None or key not in data or not len(data[key]):
        return math.nan
    # the last evaluation's: a resumed run from before the set was recorded has it for its later evaluations only
    value = float(np.asarray(data[key], dtype=np.float64)[-1])
    return value if math.isfinite(value) else math.nan


def final_episodes_gap(reevaluation: Mapping[str, Any], final_episodes: int) -> float:
    """
    A re-evaluation's mean normalised score over its first ``final_episodes`` episodes minus that over the rest. Its
    first episodes are the final evaluation's (the same model from the same seed), so the gap says whether the final
    evaluation drew easier or harder episodes than the longer one goes on to: NaN without per-episode scores or with
    no episode beyond the final evaluation's.
    """
    scores = np.asarray(reevaluation.get("scores") or [], dtype=np.float64)
    if final_episodes < 1 or scores.size <= final_episodes:
        return math.nan
    return float(scores[:final_episodes].mean() - scores[final_episodes:].mean())


def collect_results(folder: StudyFolder) -> list[RunResult]:
    """Every run of the study with what it recorded (None where it has not finished)."""
    results = []
    for spec in folder.study.runs:
        path = folder.run_folder(spec)
        run = Run(path, label=spec.variant) if path.is_dir() else None
        if run is not None and folder.is_done(spec):
            pnf = pnf_summary(folder.log_folder(spec))
            state = folder.read_state(spec)
            again = read_reevaluation(path) or {}
            results.append(
                RunResult(
                    spec, run, run.final_score(), run.final_dataset_q(), _final_steps(run), pnf, dataset_copy(state),
                    dynamics_fit(state), *(final_uncertainty_spearman(run, states) for states in SPEARMAN_SETS),
                    float(again.get("score", math.nan)), again.get("episodes"),
                    final_episodes_gap(again, folder.study.budget.eval_episodes), run.q_bounds(), tail_score(run),
                    training_dataset_q(run), state.get("attempts"), in_band_summary(run),
                )
            )  # fmt: skip
        else:
            results.append(RunResult(spec, run, None, None))
    return results


# ---------------------------------------------------------------------------------------------------- the tidy table
def _label(value: Any) -> str:
    """A run's stage or configuration as text ("" for none): a mapping as ``key=value`` pairs."""
    if value is None:
        return ""
    if isinstance(value, dict):
        return ", ".join(f"{k}={v}" for k, v in sorted(value.items()))
    return str(getattr(value, "name", value))


def lacks_perturbation(hyperparams: Mapping[str, Any] | None) -> bool:
    """
    Whether a run's hyperparameters turn PnF's perturbation off (``perturbation: none``, the *Filter only* control).

    Such a run logs a perturbed share of 1.00 by construction (its candidates *are* the seen states), not a
    measurement: the tidy table holds NaN for it and the report's tables "n/a".

    :param hyperparams: a run specification's ``hyperparams`` (None or empty for COMBO)
    """
    return (hyperparams or {}).get("perturbation") == "none"


def lacks_filter(hyperparams: Mapping[str, Any] | None) -> bool:
    """
    Whether a run's hyperparameters turn PnF's uncertainty filter off (``use_filter: false``, the *Perturb only*
    control), whose acceptance rate of 1.00 is by construction as well.

    :param hyperparams: a run specification's ``hyperparams`` (None or empty for COMBO)
    """
    return (hyperparams or {}).get("use_filter", True) is False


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
        # a control without a perturbation (Filter only) or without the filter (Perturb only) logs 1.0 for what it
        # lacks, by construction: not a measurement, so NaN here
        hyperparams = getattr(spec, "hyperparams", None)
        perturbs, filters = not lacks_perturbation(hyperparams), not lacks_filter(hyperparams)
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
                "q_bound_low": result.q_bounds[0] if result.q_bounds else math.nan,
                "q_bound_high": result.q_bounds[1] if result.q_bounds else math.nan,
                "steps": result.steps,
                "pnf_mean_distance": result.pnf.get("mean_distance", math.nan),
                "pnf_final_distance": result.pnf.get("final_distance", math.nan),
                "pnf_acceptance_rate": result.pnf.get("acceptance_rate", math.nan) if filters else math.nan,
                "pnf_perturbed_share": result.pnf.get("perturbed_share", math.nan) if perturbs else math.nan,
                "pnf_final_perturbed_share": result.pnf.get("final_perturbed_share", math.nan) if perturbs else math.nan,
                "reevaluated_score": result.reevaluated_score,
                "reevaluated_episodes": result.reevaluated_episodes,
                "final_episodes_gap": result.final_episodes_gap,
                "tail_score": result.tail_score,
                "training_dataset_q": result.training_dataset_q,
                "attempts": result.attempts,
                "dataset": result.dataset,
                "dynamics": result.dynamics,
                **{column: getattr(result, column) for _, column in SPEARMAN_SETS.values()},
                **{key: result.in_band.get(key, math.nan) for key in IN_BAND_KEYS},
                "run_id": spec.run_id,
                "run_folder": str(result.run.path) if result.run is not None else "",
            }
        )
    frame = pd.DataFrame(rows, columns=list(COLUMNS))
    numbers = [
        "final_score", "final_dataset_q", "q_bound_low", "q_bound_high", "pnf_mean_distance", "pnf_final_distance",
        "pnf_acceptance_rate",
        "pnf_perturbed_share", "pnf_final_perturbed_share", "reevaluated_score", "final_episodes_gap", "tail_score",
        "training_dataset_q", *(column for _, column in SPEARMAN_SETS.values()), *IN_BAND_KEYS,
    ]  # fmt: skip
    frame[numbers] = frame[numbers].astype(float)
    frame["steps"] = frame["steps"].astype("Int64")  # nullable: unfinished runs have no step count
    frame["reevaluated_episodes"] = frame["reevaluated_episodes"].astype("Int64")
    frame["attempts"] = frame["attempts"].astype("Int64")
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


def evaluation_stage(frame: pd.DataFrame) -> pd.DataFrame:
    """The rows of the study's last stage (its evaluation stage; all rows when the study has no stages)."""
    return frame[frame["stage"] == frame["stage"].iloc[-1]] if len(frame) else frame


def finished_runs(frame: pd.DataFrame, results: Sequence[RunResult], task: str) -> dict[str, list[RunResult]]:
    """
    variant -> the finished results of ``task``, lowest seed first.

    :param frame: the tidy table of ``results`` (row ``i`` is ``results[i]``), or rows of it
    """
    rows = frame[frame["finished"] & (frame["task"] == task)].sort_values("seed", kind="stable")
    groups: dict[str, list[RunResult]] = {}
    for i, variant in zip(rows.index, rows["variant"]):
        if results[i].run is not None:
            groups.setdefault(variant, []).append(results[i])
    return groups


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


def baseline_dataset_q(frame: pd.DataFrame, baseline: str) -> dict[str, dict[int, float]]:
    """Per task, the baseline's final average dataset Q-value per seed of its finished evaluation runs."""
    rows = evaluation_stage(frame)
    rows = rows[(rows["variant"] == baseline) & rows["finished"].astype(bool) & rows["final_dataset_q"].notna()]
    return {
        task: dict(zip(group["seed"].astype(int), group["final_dataset_q"].astype(float), strict=True))
        for task, group in rows.groupby("task")
    }
