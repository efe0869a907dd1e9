"""
Choosing a tuning group's configuration: the paper's offline rule, and the online oracle beside it.

**The offline rule** (``select: offline``, the default). The paper says it tuned δmax, n_steps and f_aug "according
to the offline tuning guidelines from COMBO and Kumar et al. 2021" and that COMBO "advocates for lower average
dataset Q-values"; it states no rule beyond that. *This project reads it* as a rule on the *average dataset Q-value*
(the push-up term of the CQL objective, the signal of Kumar et al.'s "A Workflow for Offline Model-Free Robotic
Reinforcement Learning"): among runs that learn, prefer the configuration with the lowest value, the most
conservative one. The rule is this reading, not a quotation; on the tuning task its choice is the lowest dataset Q
by construction, so the paper's claim that PnF lowers the dataset Q is judged on evaluation seeds only. Here:

1. a configuration is *admissible* when every tuning run of it finished with a finite final average dataset
   Q-value inside the range a discounted return can take on its data, widened by 10 % of its width a side
   (:func:`sb3_pnf.training.callbacks.admissible_q_range`: outside it the critic diverged or collapsed);
2. on each tuning task, the admissible configurations are ranked by their mean final average dataset Q-value over
   the tuning seeds (lowest first); the chosen one has the lowest mean rank over the tuning tasks (with one tuning
   task: the lowest mean value), ties going to the configuration listed first.

No online evaluation enters it: it is what a user without a simulator can do.

**The oracle** (``select: oracle``, and always reported): the configuration with the highest mean final normalised
score. It uses online evaluations, which offline RL cannot: it says how much the offline rule leaves on the table,
it is not a result.
"""

from __future__ import annotations

import inspect
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pnf.analysis.runs import Run
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.pnf.combo_pnf import COMBOPnF
from sb3_pnf.study.spec import RunSpec, Study, StudyError, TuningGroup, Variant
from sb3_pnf.training.callbacks import ADMISSIBLE_Q_SLACK


@dataclass
class ConfigurationResult:
    """What the tuning runs of one configuration recorded, per task: final dataset Q, bounds, score."""

    label: str
    dataset_q: dict[str, list[float]] = field(default_factory=dict)
    scores: dict[str, list[float]] = field(default_factory=dict)
    inadmissible: list[str] = field(default_factory=list)
    mean_rank: float = math.nan

    @property
    def admissible(self) -> bool:
        return not self.inadmissible

    def mean_q(self, task: str) -> float:
        return float(np.mean(self.dataset_q[task])) if self.dataset_q.get(task) else math.nan

    @property
    def mean_score(self) -> float:
        values = [v for scores in self.scores.values() for v in scores]
        return float(np.mean(values)) if values else math.nan


@dataclass
class Selection:
    """The choice of one tuning group for one of its variants, with the table it was made from."""

    group: str
    variant: str
    rule: str
    chosen: str
    reason: str
    oracle: str
    table: list[ConfigurationResult]
    made: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def run_values(run: Run | None) -> tuple[float | None, tuple[float, float] | None, float | None]:
    """A finished run's final average dataset Q-value, its admissible range and its final normalised score."""
    if run is None:
        return None, None, None
    return run.final_dataset_q(), run.q_bounds(), run.final_score()


def configuration_results(
    study: Study,
    group: TuningGroup,
    variant: str,
    values: dict[str, tuple[float | None, Any, float | None]],
    only_given: bool = False,
) -> list[ConfigurationResult]:
    """
    The tuning table of one variant of a group.

    :param values: run id -> :func:`run_values` of every *finished* tuning run (missing: not finished)
    :param only_given: leave out the runs missing from ``values`` (a table so far, before every run finished) instead
        of counting them as runs without a final value
    """
    tuned = group.variants[variant]
    table = []
    for label, _ in tuned.configurations():
        result = ConfigurationResult(label)
        runs: list[RunSpec] = [r for r in study.tuning_runs(group.name, variant) if r.config == label]
        for run in runs:
            if only_given and run.run_id not in values:
                continue
            q, bounds, score = values.get(run.run_id, (None, None, None))
            if q is None or not math.isfinite(q):
                result.inadmissible.append(f"seed {run.seed} on {run.task}: no finite final dataset Q")
                continue
            if bounds is not None and not bounds[0] <= q <= bounds[1]:
                result.inadmissible.append(
                    f"seed {run.seed} on {run.task}: dataset Q {q:.3g} outside [{bounds[0]:.3g}, {bounds[1]:.3g}]"
                )
            result.dataset_q.setdefault(run.task, []).append(q)
            if score is not None:
                result.scores.setdefault(run.task, []).append(score)
        table.append(result)
    _rank(table, group.tasks)
    return table


def _rank(table: list[ConfigurationResult], tasks: tuple[str, ...]) -> None:
    """Mean rank (1 = lowest mean dataset Q) over the tasks, of the admissible configurations."""
    admissible = [c for c in table if c.admissible]
    ranks: dict[str, list[int]] = {c.label: [] for c in admissible}
    for task in tasks:
        ordered = sorted(admissible, key=lambda c: c.mean_q(task))
        for rank, config in enumerate(ordered, start=1):
            ranks[config.label].append(rank)
    for config in admissible:
        config.mean_rank = float(np.mean(ranks[config.label])) if ranks[config.label] else math.nan


def choose(table: list[ConfigurationResult], rule: str, tasks: tuple[str, ...]) -> tuple[str, str]:
    """
    ``(label, reason)`` of the configuration ``rule`` picks from ``table`` (see the module's docstring).

    :raises StudyError: no configuration is admissible (offline) or none has a score (oracle)
    """
    if rule == "oracle":
        scored = [c for c in table if math.isfinite(c.mean_score)]
        if not scored:
            raise StudyError("No tuning run recorded a final normalised score: the oracle has nothing to choose from.")
        best = max(scored, key=lambda c: c.mean_score)  # max keeps the first of equals
        return best.label, f"highest mean final normalised score ({best.mean_score:.1f}; an oracle: online evaluations)"
    if rule != "offline":
        raise StudyError(f"Unknown selection rule {rule!r}.")
    admissible = [c for c in table if c.admissible]
    if not admissible:
        causes = "; ".join(f"{c.label or 'default'}: {c.inadmissible[0]}" for c in table if c.inadmissible)
        raise StudyError(f"No configuration is admissible under the offline rule ({causes}).")
    best = min(admissible, key=lambda c: (c.mean_rank, c.mean_q(tasks[0])))
    values = ", ".join(f"{task} {best.mean_q(task):.3g}" for task in tasks)
    reason = (
        f"lowest average dataset Q-value (this project's reading of COMBO's guideline) among the {len(admissible)} "
        f"admissible of {len(table)} configurations "
        f"(mean final value over the tuning seeds: {values}"
        + (f"; mean rank {best.mean_rank:g} over {len(tasks)} tasks)" if len(tasks) > 1 else ")")
    )
    return best.label, reason


def select(
    study: Study, group: str, variant: str, values: dict[str, tuple[float | None, Any, float | None]]
) -> Selection:
    """The group's choice for ``variant`` from the finished tuning runs' ``values`` (run id -> :func:`run_values`)."""
    tuning = study.tuning[group]
    table = configuration_results(study, tuning, variant, values)
    chosen, reason = choose(table, tuning.rule, tuning.tasks)
    try:
        oracle, _ = choose(table, "oracle", tuning.tasks)
    except StudyError:
        oracle = ""
    return Selection(group, variant, tuning.rule, chosen, reason, oracle, table)


# ---------------------------------------------------------------------------------------------------- on disk
def read_selections(path: Path) -> dict[str, dict[str, dict[str, Any]]]:
    """``selection.json`` of a study folder: group -> variant -> the recorded :class:`Selection` (as a dict)."""
    if not path.is_file():
        return {}
    return parse_selections(path.read_text(), path)


def parse_selections(text: str, where: Any) -> dict[str, dict[str, dict[str, Any]]]:
    """The content of a ``selection.json`` (``where`` names it in the error)."""
    try:
        return json.loads(text)
    except ValueError as exc:
        raise StudyError(f"{where} is not valid JSON ({exc}): restore it, or delete it to select again.") from None


def chosen_labels(records: dict[str, dict[str, dict[str, Any]]]) -> dict[str, dict[str, str]]:
    """group -> variant -> chosen label, what :func:`sb3_pnf.study.spec.load_study` takes."""
    return {group: {variant: rec["chosen"] for variant, rec in variants.items()} for group, variants in records.items()}


def record_selection(path: Path, selection: Selection) -> None:
    """Add a selection to ``selection.json`` (atomically; a recorded choice is never changed)."""
    records = merge_selection(read_selections(path), selection, path)
    write_text_atomic(path, json.dumps(records, indent=1, default=_json_number))


def merge_selection(
    records: dict[str, dict[str, dict[str, Any]]], selection: Selection, where: Any
) -> dict[str, dict[str, dict[str, Any]]]:
    """``records`` with ``selection`` added (as JSON-ready values); a recorded choice is never changed."""
    existing = records.get(selection.group, {}).get(selection.variant)
    if existing is not None and existing["chosen"] != selection.chosen:
        raise StudyError(
            f"{where} already records {existing['chosen']!r} for {selection.variant!r} of group {selection.group!r}; "
            f"the tuning runs now give {selection.chosen!r}. Delete the entry to select again."
        )
    records.setdefault(selection.group, {})[selection.variant] = json.loads(
        json.dumps(asdict(selection), default=_json_number)
    )
    return records


def _fmt(values: list[float], spec: str = ".3g") -> str:
    return ", ".join(f"{v:{spec}}" for v in values) if values else "—"


def _distinct_decimals(values: list[float], least: int = 3, most: int = 6) -> int:
    """The fewest decimals at which the distinct finite ``values`` print distinct, with at least ``least`` significant
    digits for the largest of them and at most ``most`` decimals: a tuning choice between dataset Q-values of 255.09
    and 255.13 must not read as 255 against 255, nor 253.4 beside 255.09."""
    finite = {v for v in values if math.isfinite(v)}
    if not finite:
        return 0
    largest = max(abs(v) for v in finite)
    start = max(0, least - (math.floor(math.log10(largest)) + 1)) if largest > 0 else least
    for decimals in range(min(start, most), most + 1):
        if len({f"{v:.{decimals}f}" for v in finite}) == len(finite):
            return decimals
    return most


#: The paper's words on how it tuned PnF (its appendix), quoted wherever the offline rule is reported.
PAPER_TUNING_WORDS = (
    "according to the offline tuning guidelines from",
    "advocates for lower average dataset Q-values as they prevent overestimation of Q-value for unseen states and "
    "actions",
)


#: The ranges the paper picked PnF's hyperparameters from, one per hyperparameter of :class:`~sb3_pnf.pnf.COMBOPnF`
#: (its Section 5.1, "Performance on D4RL Environments and Datasets"; it does not say which combinations it tried).
#: PnF-Rand takes one step (its Section 5.3: "for PnF-Rand, n_steps is always set to 1"), and of f_aug its Section 4
#: says "f_aug = 0.5 works well in practice".
PAPER_GRID: dict[str, tuple[float, ...]] = {
    "n_steps": (1, 2, 4, 8),
    "delta_max": (1e-5, 5e-5, 1e-4, 5e-4, 1e-3, 5e-3, 1e-2, 5e-2, 1e-1, 0.5),
    "f_aug": (0.5, 0.9, 1.0),
}
#: The values the paper names as tuned (its Section 5.3, "Distribution of Perturbation Distance", on Pen-v1 Human):
#: "For PnF, we set δmax = 0.001, n_steps = 4, which are the tuned values of these hyperparameters for this task",
#: and PnF-Rand δmax = 0.1, n_steps = 1.
PAPER_TUNED = {"qgrad": {"delta_max": 0.001, "n_steps": 4}, "random": {"delta_max": 0.1, "n_steps": 1}}


def paper_grid_lines(variant: Variant, chosen: str | None) -> list[str]:
    """
    The variant's grid set beside the paper's ranges (:data:`PAPER_GRID`), axis by axis: which of the paper's values it
    tried, where the chosen value lies in the paper's range, and the hyperparameters of the paper's ranges this study
    holds fixed, so that a grid-edge warning reads against the range the paper searched, not only the study's. A
    random-direction variant has no ``n_steps`` range (the paper sets it to 1).
    """
    random = variant.hyperparams.get("perturbation") == "random"
    paper_axes = {name: values for name, values in PAPER_GRID.items() if not (random and name == "n_steps")}
    point = next((values for label, values in variant.configurations() if label == chosen), {}) if chosen else {}
    axes = dict(variant.grid)
    parts = []
    for name, paper in paper_axes.items():
        listed = ", ".join(f"{v:g}" for v in paper)
        if name in axes:
            tried = [v for v in axes[name] if isinstance(v, (int, float)) and not isinstance(v, bool)]
            inside = sum(any(math.isclose(v, w) for w in paper) for v in tried)
            part = f"{name}: {inside} of the paper's {len(paper)} values ({listed})"
            value = point.get(name)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                where = "the smallest of" if value <= min(paper) else "the largest of" if value >= max(paper) else "inside"
                part += f", the chosen {value:g} {'lies ' if where == 'inside' else 'is '}{where} the paper's range"
            parts.append(part)
        else:  # held fixed: the variant's value, else COMBOPnF's default
            held = variant.hyperparams.get(name, inspect.signature(COMBOPnF).parameters[name].default)
            said = ', which the paper says "works well in practice"' if name == "f_aug" and held == 0.5 else ""
            parts.append(f"{name}: held at {held:g}{said} (the paper's range {listed})")
    if not parts:
        return []
    sizes = " × ".join(str(len(values)) for values in paper_axes.values())
    one_step = "; n_steps 1, as the paper sets it for PnF-Rand (its Section 5.3)" if random else ""
    tuned = PAPER_TUNED["random" if random else "qgrad"]
    tried = [f"{name} {value:g}" for name, value in tuned.items() if name in axes and not any(
        isinstance(v, (int, float)) and math.isclose(v, value) for v in axes[name])]  # fmt: skip
    named = ", ".join(f"{name} {value:g}" for name, value in tuned.items())
    own = (f" The paper's tuned values (its Section 5.3, on Pen-v1 Human): {named}"
           + (f"; not in this grid: {', '.join(tried)}." if tried else "."))  # fmt: skip
    return [
        f"Beside the paper's ranges (its Section 5.1, one per hyperparameter: {sizes} values; it does not say which "
        f"combinations it tried), against {len(variant.configurations())} configurations here: "
        + "; ".join(parts) + one_step + "." + own
    ]


def offline_rule_lines(group: TuningGroup, baseline: str = "COMBO") -> list[str]:
    """
    The offline rule named for what it is: the paper's words, this project's reading of them, and what follows.

    :param baseline: the variant the tuned ones are compared with (said untuned where the group does not tune it)
    """
    if group.rule != "offline":
        return []
    tasks = ", ".join(group.tasks)
    sizes = ", ".join(f"{len(variant.configurations())} for {name}" for name, variant in group.variants.items())
    evaluated = [task for task in group.tasks if task in group.transfer_to]  # tuning tasks with evaluation seeds too
    transfer = [task for task in group.transfer_to if task not in group.tasks]
    elsewhere = (
        f"; on {', '.join(transfer)} it was selected on another task, free of that selection"
        if transfer
        else ""
    )
    untuned = f", while {baseline} was not tuned" if baseline not in group.variants else ""
    carried = (
        f" Even on the evaluation seeds of {', '.join(evaluated)} the configuration taken is the one, among those "
        f"tried ({sizes}), with the lowest dataset Q on the same task{untuned}: part of a lower dataset Q there is the "
        f"selection carried over to fresh seeds{elsewhere}."
        if evaluated
        else ""
    )
    return [
        f'The paper tuned PnF "{PAPER_TUNING_WORDS[0]}" COMBO and Kumar et al. (2021), and notes that COMBO '
        f'"{PAPER_TUNING_WORDS[1]}". The `offline` rule takes, among the admissible configurations (a configuration is '
        "admissible when each of its tuning runs finished with a finite final average dataset Q-value inside the "
        "range a discounted return can take on "
        f"its data, `[min(0, r_min), max(0, r_max)] / (1 − γ)` widened by {ADMISSIBLE_Q_SLACK:.0%} of its width a "
        "side: outside it the critic diverged or collapsed) the one with the lowest mean final average dataset "
        "Q-value over the tuning seeds; the rule is this project's reading of those words, not one the paper "
        "states. On "
        f"{tasks} at seeds {', '.join(map(str, group.seeds))} the choice is the lowest dataset Q by construction, "
        f"so the claim that PnF lowers the dataset Q is judged on the evaluation seeds only.{carried}",
        "",
    ]


def baseline_lines(group: TuningGroup, baseline: str, values: dict[str, dict[int, float]] | None) -> list[str]:
    """
    The baseline's final average dataset Q-value on the tuning tasks, beside the tuning table (from its evaluation
    runs, whose seeds no tuning run uses).

    :param values: task -> {seed: final average dataset Q-value} of the baseline's finished evaluation runs
    """
    if values is None:
        return []
    lines = []
    for task in group.tasks:
        seeds = sorted((values or {}).get(task, {}))
        if not seeds:
            lines.append(f"{baseline} on {task}, beside it: no evaluation run finished yet.")
            continue
        q = [values[task][seed] for seed in seeds]
        d = max(1, _distinct_decimals([float(np.mean(q))]))  # as the unresolved-choice line's means
        spread = f" ± {np.std(q, ddof=1) / math.sqrt(len(q)):.{d}f} s.e." if len(q) > 1 else ""
        lines.append(
            f"{baseline} on {task}, beside it: final average dataset Q-value {np.mean(q):.{d}f}{spread} over its "
            f"evaluation {'seed' if len(seeds) == 1 else 'seeds'} {', '.join(map(str, seeds))} (other seeds than the "
            "tuning runs': a level to read the table against, not a paired comparison)."
        )
    return [*lines, ""]


def tuning_lines(
    study: Study,
    records: dict[str, dict[str, dict[str, Any]]],
    finished: set[str],
    values: dict[str, tuple[float | None, Any, float | None]] | None = None,
    baseline: str = "COMBO",
    baseline_q: dict[str, dict[int, float]] | None = None,
    perturbed: dict[str, float] | None = None,
) -> list[str]:
    """
    Markdown: for every tuning group, the offline rule with the paper's words; for every variant, the tuning table
    (final average dataset Q-value and normalised score per seed of every configuration, admissible or why not), the
    baseline's dataset Q on the tuning task beside it, the choice with its rule and reason, and the online oracle
    labelled as such. Before a choice, the table of the runs finished so far (from ``values``).

    :param records: ``selection.json``'s content (:func:`read_selections`)
    :param finished: storage ids of the finished runs
    :param values: run id -> :func:`run_values` of finished tuning runs, for the table before a choice
    :param baseline: the variant the study compares with
    :param baseline_q: task -> {seed: final average dataset Q-value} of the baseline's finished evaluation runs (None:
        not shown)
    :param perturbed: run id -> the share of a finished tuning run's augmented start states that were perturbed states
        (:func:`~sb3_pnf.analysis.pnf_log.pnf_summary`'s ``perturbed_share``), a column of the table and the
        choice's :func:`perturbed_share_lines` (None: neither)
    """
    lines: list[str] = []
    # The recorded tables of this study print with the most decimals any one of them needs, so that PnF-Rand's 268.76
    # does not read "269" in the section where PnF-Qgrad's 255.09 needs two (each table's own values decide its need).
    tables = [records.get(group.name, {}).get(variant, {}).get("table", [])
              for group in study.tuning.values() for variant in group.variants]  # fmt: skip
    shared_decimals = max(
        (_distinct_decimals([v for config in table for vs in config["dataset_q"].values() for v in vs]) for table in tables),
        default=0,
    )
    for group in study.tuning.values():
        for index, variant in enumerate(group.variants):
            record = records.get(group.name, {}).get(variant)
            runs = study.tuning_runs(group.name, variant)
            done = sum(r.storage_id in finished for r in runs)
            lines += [
                f"### Tuning group `{group.name}`: {variant} on {', '.join(group.tasks)} "
                f"(for {', '.join(group.transfer_to) or 'its own tasks'})",
                "",
                f"Seeds {', '.join(map(str, group.seeds))}; rule `{group.rule}`; {done} of {len(runs)} tuning runs finished.",
                "",
                *(offline_rule_lines(group, baseline) if index == 0 else []),
            ]
            if record is None:
                so_far = {r.run_id: values[r.run_id] for r in runs if values and r.run_id in values}
                lines += ["No choice yet: the evaluation runs of this variant wait for every tuning run to finish.", ""]
                if so_far:
                    table = [
                        asdict(c)
                        for c in configuration_results(study, group, variant, so_far, only_given=True)
                        if c.dataset_q or c.inadmissible
                    ]
                    lines += [
                        "The runs finished so far (no choice is made from them):",
                        "",
                        *_tuning_table(table, chosen=None, oracle=None),
                        "",
                        *baseline_lines(group, baseline, baseline_q),
                    ]
                continue
            shares = _shares_by_configuration(study, group.name, variant, perturbed)
            lines += _tuning_table(record["table"], record["chosen"], record.get("oracle"), shared_decimals, shares)
            lines += [
                "",
                *baseline_lines(group, baseline, baseline_q),
                f"Chosen ({record['rule']} rule): **{record['chosen'] or '(default)'}** — {record['reason']}.",
                f"Oracle (best mean online score, which offline RL cannot use): {record.get('oracle') or '—'}"
                + (" — the same configuration." if record.get("oracle") == record["chosen"] else "."),
                *grid_edge_lines(group.variants[variant], record["chosen"]),
                *paper_grid_lines(group.variants[variant], record["chosen"]),
                *perturbed_share_lines(record["chosen"], shares),
                *resolution_lines(record),
                "",
            ]
    return lines


def resolution_lines(record: dict[str, Any]) -> list[str]:
    """
    A warning when an offline choice on one tuning task is not resolved by its seeds: another configuration's mean
    final dataset Q-value lies within one standard error (over the tuning seeds, the larger of the two) of the chosen
    one's. Every such configuration is named, the runner-up first.
    """
    tasks = {task for config in record["table"] for task in config["dataset_q"]}
    if record["rule"] != "offline" or len(tasks) != 1 or not record["chosen"]:
        return []
    (task,) = tasks
    values = {c["label"]: c["dataset_q"][task] for c in record["table"] if not c["inadmissible"] and c["dataset_q"].get(task)}
    if record["chosen"] not in values or len(values) < 2 or min(len(v) for v in values.values()) < 2:
        return []
    chosen = record["chosen"]
    mean = {label: float(np.mean(v)) for label, v in values.items()}
    se = {label: float(np.std(values[label], ddof=1) / math.sqrt(len(values[label]))) for label in values}
    others = sorted((label for label in values if label != chosen), key=mean.get)
    # every configuration whose gap to the chosen mean is within the larger of the two standard errors
    close = [label for label in others if mean[label] - mean[chosen] < max(se[chosen], se[label])]
    if not close:
        return []
    lead, gap = close[0], mean[close[0]] - mean[chosen]
    # (a configuration behind a resolved runner-up can still be close: its own standard error is wide)
    name = f"the runner-up, {lead}" if lead == others[0] else lead
    # means, gaps and standard errors at one number of decimals (three significant digits of the largest mean, at
    # least one decimal), so that a gap reads as the difference of the two means beside it
    d = max(1, _distinct_decimals([mean[label] for label in (chosen, *close)]))
    line = (
        f"Not resolved at these seeds: {name} (mean {mean[lead]:.{d}f}) lies within one standard "
        f"error (the larger of the two configurations', each over {len(values[chosen])} seeds) of the chosen "
        f"configuration's mean {mean[chosen]:.{d}f} (gap {gap:.{d}f}; s.e. {se[chosen]:.{d}f} and {se[lead]:.{d}f})"
    )
    further = [f"{label} (mean {mean[label]:.{d}f}, gap {mean[label] - mean[chosen]:.{d}f}, s.e. {se[label]:.{d}f})"
               for label in close[1:]]  # fmt: skip
    if further:
        line += f"; so {'does' if len(further) == 1 else 'do'} {'; '.join(further)}"
    return [line + f": another draw of tuning seeds could choose {'any of them' if further else 'it'}."]


def grid_edge_lines(variant: Variant, chosen: str | None) -> list[str]:
    """
    A warning for every numeric grid axis on which the chosen configuration takes the smallest or the largest value:
    the rule's optimum may lie outside the grid, so a wider axis could choose differently. On an axis of two values
    every choice is an end, which the warning says: the grid cannot tell an optimum inside from one beyond.
    """
    point = next((values for label, values in variant.configurations() if label == chosen), None)
    if point is None:
        return []
    lines = []
    for name, values in variant.grid:
        numeric = [v for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]
        if len(numeric) < 2 or len(numeric) != len(values) or point.get(name) not in (min(numeric), max(numeric)):
            continue
        end = "largest" if point[name] == max(numeric) else "smallest"
        if len(numeric) == 2:
            lines.append(
                f"At the edge of a two-value axis: {name}={point[name]} is the {end} of the two values tried "
                f"({', '.join(map(str, values))}); with two values every choice is an end, so the grid cannot say "
                "whether the rule's optimum lies beyond it."
            )
            continue
        lines.append(
            f"At the edge of the grid: {name}={point[name]} is the {end} value tried "
            f"({', '.join(map(str, values))}); the rule's optimum may lie beyond it, so a wider axis could choose otherwise."
        )
    return lines


def _shares_by_configuration(
    study: Study, group: str, variant: str, perturbed: dict[str, float] | None
) -> dict[str, list[float]] | None:
    """Configuration label -> the perturbed shares of its finished tuning runs, in seed order (None: not given)."""
    if perturbed is None:
        return None
    shares: dict[str, list[float]] = {}
    for run in sorted(study.tuning_runs(group, variant), key=lambda r: r.seed):
        value = perturbed.get(run.run_id)
        if value is not None and math.isfinite(value):
            shares.setdefault(run.config, []).append(float(value))
    return shares


def perturbed_share_lines(chosen: str | None, shares: dict[str, list[float]] | None) -> list[str]:
    """
    Where the chosen configuration augmented mostly with seen states: fewer than half of its tuning runs' augmented
    start states were perturbed states (too few candidates passed the filter, and PnF filled the rest with seen
    states), said beside the configuration that perturbed most, so that a grid-edge warning is not read as "a larger
    value would perturb more".
    """
    if not chosen or not shares or not shares.get(chosen):
        return []
    mean = {label: float(np.mean(values)) for label, values in shares.items() if values}
    if mean[chosen] >= 0.5:
        return []
    top = max(mean.values())
    most = [label for label, value in mean.items() if value == top and label != chosen]
    text = (
        f"At the chosen configuration {mean[chosen]:.1%} of the augmented start states were perturbed states (mean "
        f"over its {len(shares[chosen])} tuning runs and their rollouts; the rest are seen states, where too few "
        "candidates passed the filter): the choice augments mostly with seen states"
    )
    if most:
        which = f"the configuration that perturbed most, {most[0]}," if len(most) == 1 else (
            f"the configurations that perturbed most, {' and '.join(most)},")
        text += f"; {which} reached {top:.1%}"
    return [text + "."]


def _tuning_table(
    table: list[dict[str, Any]],
    chosen: str | None,
    oracle: str | None,
    least_decimals: int = 0,
    shares: dict[str, list[float]] | None = None,
) -> list[str]:
    """
    The rows of a tuning table (configurations as :class:`ConfigurationResult` dicts), the choice marked; dataset Q
    with the decimals that tell its values apart, and at least ``least_decimals`` (those of the report's other tables);
    with ``shares`` (label -> its runs' perturbed shares), a column of them.
    """
    extra = " perturbed share of the augmented starts per seed (mean over training) |" if shares is not None else ""
    lines = [
        "| configuration | final average dataset Q per seed | final normalised score per seed | admissible |" + extra,
        "| --- | --- | --- | --- |" + (" --- |" if extra else ""),
    ]
    own = _distinct_decimals([v for config in table for vs in config["dataset_q"].values() for v in vs])
    q_decimals = max(own, least_decimals)
    for config in table:
        label = config["label"] or "(default)"
        mark = " **← chosen**" if chosen is not None and config["label"] == chosen else ""
        mark += " (oracle)" if oracle is not None and config["label"] == oracle else ""
        q = "; ".join(f"{task}: {_fmt(v, f'.{q_decimals}f')}" for task, v in config["dataset_q"].items())
        # one decimal, as every score table of the report: "15" beside "19.5" read as a rounder number
        score = "; ".join(f"{task}: {_fmt(v, '.1f')}" for task, v in config["scores"].items())
        admissible = "yes" if not config["inadmissible"] else "no: " + "; ".join(config["inadmissible"])
        row = f"| {label}{mark} | {q or '—'} | {score or '—'} | {admissible} |"
        if shares is not None:
            row += f" {', '.join(f'{v:.1%}' for v in shares.get(config['label'], [])) or '—'} |"
        lines.append(row)
    return lines


def _json_number(value: Any) -> Any:
    return float(value) if isinstance(value, (np.floating, np.integer)) else str(value)


__all__ = [
    "PAPER_TUNING_WORDS",
    "ConfigurationResult",
    "Selection",
    "baseline_lines",
    "choose",
    "chosen_labels",
    "configuration_results",
    "merge_selection",
    "offline_rule_lines",
    "parse_selections",
    "read_selections",
    "record_selection",
    "resolution_lines",
    "run_values",
    "select",
    "tuning_lines",
]
