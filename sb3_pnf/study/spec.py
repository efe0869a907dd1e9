"""
Study files: tasks × variants × seeds and a budget, read and checked before anything runs.

A study file is YAML::

    name: cpu                       # names the study; a study folder remembers it
    description: free text
    tasks:                          # task names of sb3_pnf.envs, optionally with per-task hyperparameters
      pointmaze-umaze-v0: {dataset_steps: 200000}
      walker2d-medium-replay-v0: {}
    variants:                       # name -> zoo algorithm + hyperparameter overrides (+ optional task subset)
      COMBO: {algo: combo}
      PnF-Qgrad: {algo: combo_pnf}
      PnF-Rand: {algo: combo_pnf, hyperparams: {perturbation: random, n_steps: 1, delta_max: 0.1}}
      PnF +ve only: {algo: combo_pnf, hyperparams: {sign: positive}, tasks: [pointmaze-umaze-v0]}
    seeds: [0, 1, 2]                # or a count: 3 -> 0, 1, 2
    hyperparams: {precision: fp32}  # for every run
    budget: {n_timesteps: 50000, eval_freq: 5000, eval_episodes: 10, checkpoint_freq: 5000}
    resources: {cpus_per_run: 1, gpus_per_run: 0, max_attempts: 2}   # max_attempts: launches of a failing job

A run's hyperparameters are the task's entry of ``zoo_configs/ALGO.yml``, then the study's ``hyperparams``, the
task's, and the variant's (later ones win). Every mistake is reported with the file and the key, before anything
runs: first the file's shape (its keys and the types of their values, stated in :mod:`sb3_pnf.study.schema`), then
what the values mean.

This module reads and checks the file into a :class:`Study`; :mod:`sb3_pnf.study.expand` turns the study into its
runs (:class:`~sb3_pnf.study.expand.RunSpec`, importable from here too).

**Sweeps and the paper's tuning protocol.** A variant may declare grid axes, expanded into one named configuration
per point (``PnF-Qgrad [delta_max=0.01, n_steps=4]``); the configurations of a seed share its dynamics model. A
``tuning`` stage tunes on some tasks and transfers the choice to others, the way the paper tuned on Maze2D-Medium
for the mazes and on walker2d-medium-replay for MuJoCo::

    tuning:
      maze:                                   # a tuning group
        tasks: [pointmaze-medium-v0]          # tuned on
        transfer_to: [pointmaze-umaze-v0, pointmaze-large-v0]
        seeds: [0, 1]                         # default: the study's seeds
        select: offline                       # the selection rule (default: offline; see sb3_pnf.study.selection)
        variants:
          PnF-Qgrad: {grid: {delta_max: [0.001, 0.01, 0.1], n_steps: [1, 4]}}
    variants:                                 # the evaluation stage
      COMBO: {}
      PnF-Qgrad: {selected: PnF-Qgrad}        # the configuration the tuning group chose for the task
      PnF +ve only: {selected: PnF-Qgrad, tasks: [pointmaze-umaze-v0]}   # its own keys win over the chosen ones

An evaluation variant with ``selected: NAME`` takes, on each task, the configuration that the tuning group covering
the task (its ``tasks`` or ``transfer_to``) chose for its variant ``NAME``: its preset's hyperparameters, then the
chosen configuration's, then its own. Until the choice is made (every tuning run of that variant finished), those
runs wait; an evaluation run defined exactly like a tuning run is the same run (``RunSpec.same_as``) and is not run
twice.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from sb3_pnf.envs.tasks import TASKS
from sb3_pnf.study.errors import StudyError
from sb3_pnf.study.errors import where_in_file as _where
from sb3_pnf.study.expand import (
    DATASET_KEYS_FOR_GENERATION,
    DYNAMICS_KEYS,
    ZOO_KEYS,
    RunSpec,
    Waiting,
    check_dataset_cards,
    check_tuning_seeds,
    evaluation_tasks,
    expand_runs,
    first_choices,
    read_zoo_entry,
    slug,
)
from sb3_pnf.study.schema import PRECISIONS as PRECISIONS  # the shape states them; the package looks for them here
from sb3_pnf.study.schema import SELECTION_RULES as SELECTION_RULES
from sb3_pnf.study.schema import StudyFile, TuningEntry, VariantEntry, problems
from sb3_pnf.study.schema import did_you_mean as _close
from sb3_pnf.zoo.hyperparams import ALGORITHMS, constructor_parameters

#: Variants a study file may name without defining them (the paper's; hyperparameters as it reports them).
PRESET_VARIANTS: dict[str, dict[str, Any]] = {
    "COMBO": {"algo": "combo"},
    "PnF-Qgrad": {"algo": "combo_pnf", "hyperparams": {"perturbation": "qgrad", "n_steps": 4, "delta_max": 0.001}},
    "PnF-Rand": {"algo": "combo_pnf", "hyperparams": {"perturbation": "random", "n_steps": 1, "delta_max": 0.1}},
    "PnF +ve only": {"algo": "combo_pnf", "hyperparams": {"sign": "positive", "n_steps": 4, "delta_max": 0.001}},
    "PnF -ve only": {"algo": "combo_pnf", "hyperparams": {"sign": "negative", "n_steps": 4, "delta_max": 0.001}},
    # Controls that are not in the paper: the filter's re-selection of seen states without a perturbation, and
    # PnF-Qgrad's moves without the filter.
    "Filter only": {"algo": "combo_pnf", "hyperparams": {"perturbation": "none", "n_steps": 1}},
    "Perturb only": {
        "algo": "combo_pnf",
        "hyperparams": {"perturbation": "qgrad", "n_steps": 4, "delta_max": 0.001, "use_filter": False},
    },
}


@dataclass(frozen=True)
class Budget:
    """Per-run budget: gradient steps, evaluation interval and episodes, checkpoint interval (gradient steps)."""

    n_timesteps: int
    eval_freq: int
    eval_episodes: int
    checkpoint_freq: int


@dataclass(frozen=True)
class Resources:
    """What each run asks the scheduler for; torch threads follow ``cpus_per_run``."""

    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    device: str = "auto"
    #: launches of a job that fails by itself (an exception, a non-zero exit) before it counts as failed; a job whose
    #: node or worker died is retried by Ray besides
    max_attempts: int = 2

    @property
    def torch_threads(self) -> int:
        return max(1, int(self.cpus_per_run))


@dataclass(frozen=True)
class Variant:
    """
    A variant of a study file.

    :param name: its name (a preset's, or the file's own)
    :param algo: zoo algorithm
    :param hyperparams: its hyperparameters (the preset's, then the file's)
    :param tasks: the tasks it runs on (None: every evaluation task)
    :param grid: grid axes ``(name, values)``: one configuration per point
    :param selected: the tuned variant whose chosen configuration it takes
    :param explicit: the hyperparameters the file gave (they win over a chosen configuration)
    """

    name: str
    algo: str
    hyperparams: dict[str, Any]
    tasks: tuple[str, ...] | None = None
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    selected: str | None = None
    explicit: dict[str, Any] = field(default_factory=dict)

    @property
    def slug(self) -> str:
        return slug(self.name)

    def configurations(self) -> list[tuple[str, dict[str, Any]]]:
        """``(label, values)`` per grid point, in the file's order (one unnamed configuration without a grid)."""
        if not self.grid:
            return [("", {})]
        names = [name for name, _ in self.grid]
        points = itertools.product(*(values for _, values in self.grid))
        return [(config_label(dict(zip(names, point))), dict(zip(names, point))) for point in points]


def config_label(values: dict[str, Any]) -> str:
    """``delta_max=0.01, n_steps=4``: the name of a grid point."""
    return ", ".join(f"{k}={v!r}" if isinstance(v, str) else f"{k}={v}" for k, v in values.items())


@dataclass(frozen=True)
class TuningGroup:
    """
    A tuning group: its variants' configurations run on ``tasks`` with ``seeds``; ``rule`` chooses one per variant,
    used on ``transfer_to`` (and on ``tasks``).
    """

    name: str
    tasks: tuple[str, ...]
    transfer_to: tuple[str, ...]
    seeds: tuple[int, ...]
    rule: str
    variants: dict[str, Variant]

    def covers(self, task: str) -> bool:
        return task in self.tasks or task in self.transfer_to


@dataclass
class Study:
    """A checked study file."""

    path: Path
    name: str
    description: str
    tasks: dict[str, dict[str, Any]]
    variants: dict[str, Variant]
    seeds: tuple[int, ...]
    hyperparams: dict[str, Any]
    budget: Budget
    resources: Resources
    runs: list[RunSpec] = field(default_factory=list)
    text: str = ""
    tuning: dict[str, TuningGroup] = field(default_factory=dict)
    #: group -> tuned variant -> chosen configuration label, as given to :func:`load_study`
    selections: dict[str, dict[str, str]] = field(default_factory=dict)
    #: evaluation runs not expanded yet: their tuning group has not chosen
    waiting: list[Waiting] = field(default_factory=list)
    #: ``budget.max_wall_hours``: the estimate ``run`` must be within to start (kept out of :class:`Budget` and so out of
    #: the fingerprint: a cap does not change what a run is)
    max_wall_hours: float | None = None

    @property
    def fingerprint(self) -> str:
        """
        SHA-256 of what defines the runs (not the description, not a tuning choice): a study folder belongs to one
        fingerprint.
        """
        fixed = [r for r in self.runs if not self.variants.get(r.variant, _NO_VARIANT).selected]
        defining: dict[str, Any] = {
            "name": self.name,
            "runs": [(r.run_id, r.algo, r.overrides) for r in fixed],
            "budget": self.budget.__dict__,
        }
        if self.tuning:  # only then: folders made before tuning groups existed keep their fingerprint
            defining["selected"] = [
                (v.name, v.selected, v.hyperparams, v.tasks) for v in self.variants.values() if v.selected
            ]
        return hashlib.sha256(json.dumps(defining, sort_keys=True, default=str).encode()).hexdigest()

    @property
    def evaluation_tasks(self) -> list[str]:
        """Tasks of the evaluation stage (a task only tuned on is not one), in the file's order."""
        return evaluation_tasks(self)

    def runs_of(self, task: str | None = None, variant: str | None = None) -> list[RunSpec]:
        return [r for r in self.runs if (task is None or r.task == task) and (variant is None or r.variant == variant)]

    def tuning_runs(self, group: str, variant: str | None = None) -> list[RunSpec]:
        """The runs of a tuning group (of one of its variants)."""
        return [
            r
            for r in self.runs
            if r.stage == "tune" and r.group == group and (variant is None or r.base_variant == variant)
        ]


_NO_VARIANT = Variant("", "", {})


# ---------------------------------------------------------------------------------------------------- reading
def _shape(path: Path, raw: Any) -> StudyFile:
    """
    The file's keys and the types of their values (:mod:`sb3_pnf.study.schema`), before what they mean is checked.

    :raises StudyError: one line per mistake, each naming the file and the key
    """
    try:
        return StudyFile.model_validate(raw)
    except ValidationError as exc:
        lines = [f"{_where(path, key)}{'' if text.startswith(':') else ' '}{text}" for key, text in problems(exc)]
        raise StudyError("\n".join(lines)) from None  # the lines say it all, in the file's terms


def _task_name(path: Path, key: str, name: Any) -> str:
    if name not in TASKS:
        raise StudyError(
            f"{_where(path, key)}: unknown task {name!r}{_close(name, TASKS)}. Tasks: `python -m sb3_pnf.data tasks`."
        )
    return str(name)


def _read_grid(path: Path, key: str, axes: dict[str, list[Any]], algo: str) -> tuple[tuple[str, tuple[Any, ...]], ...]:
    """Grid axes ``name -> [values]`` (non-empty lists, the shape says): each a constructor argument of ``algo``."""
    valid = constructor_parameters(ALGORITHMS[algo])
    grid = []
    for name, values in axes.items():
        where = f"{key}.{name}"
        if name not in valid:
            raise StudyError(
                f"{_where(path, where)}: {name!r} is not a hyperparameter of {algo}{_close(name, valid)}; a grid axis "
                "names a constructor argument."
            )
        if len({json.dumps(v, sort_keys=True, default=str) for v in values}) != len(values):
            raise StudyError(f"{_where(path, where)} lists a value twice: {values!r}.")
        grid.append((str(name), tuple(values)))
    return tuple(grid)


def _read_variant(path: Path, key: str, name: str, entry: VariantEntry | None, tasks: dict[str, Any]) -> Variant:
    """One variant: a preset (possibly with changes) or the file's own, with its grid and ``selected`` reference."""
    entry = entry or VariantEntry()  # a name alone: the preset as it is
    preset = PRESET_VARIANTS.get(name) if entry.algo is None else None
    if entry.algo is None and preset is None and entry.selected is None:
        raise StudyError(
            f"{_where(path, key)}: unknown variant {name!r}{_close(name, PRESET_VARIANTS)}. Name a preset "
            f"({', '.join(PRESET_VARIANTS)}), define it with `algo:` and `hyperparams:`, or take a tuned "
            "configuration with `selected:`."
        )
    explicit = dict(entry.hyperparams)
    defaults = dict((preset or {}).get("hyperparams", {}))
    algo = entry.algo if entry.algo is not None else (preset or {}).get("algo")
    selected = entry.selected
    if algo is None:  # `selected:` alone: the algorithm of the tuned variant, filled in by the caller
        algo = ""
    elif algo not in ALGORITHMS:
        raise StudyError(
            f"{_where(path, key + '.algo')}: unknown algorithm {algo!r}{_close(algo, ALGORITHMS)}. "
            f"Use one of: {', '.join(ALGORITHMS)}."
        )
    subset = entry.tasks
    if subset is not None:
        for task in subset:
            if task not in tasks:
                raise StudyError(
                    f"{_where(path, key + '.tasks')}: {task!r} is not one of the study's tasks{_close(task, tasks)}."
                )
        subset = tuple(subset)
    grid = _read_grid(path, key + ".grid", entry.grid, algo) if entry.grid is not None and algo else ()
    if entry.grid is not None and not algo:
        raise StudyError(f"{_where(path, key + '.grid')}: a variant with `selected:` takes a configuration, not a grid.")
    return Variant(str(name), algo, {**defaults, **explicit}, subset, grid, selected, explicit)


def _read_variants(path: Path, key: str, entries: dict[str, VariantEntry | None], tasks: dict[str, Any]) -> dict[str, Variant]:
    variants = {name: _read_variant(path, f"{key}.{name}", name, entry, tasks) for name, entry in entries.items()}
    slugs = [v.slug for v in variants.values()]
    if len(set(slugs)) != len(slugs):
        raise StudyError(f"{_where(path, key)}: two variant names give the same folder name ({slugs}).")
    return variants


def _read_tuning(
    path: Path, entries: dict[str, TuningEntry], tasks: dict[str, Any], seeds: tuple[int, ...]
) -> dict[str, TuningGroup]:
    """The ``tuning`` groups: what each tunes on, transfers to, with which seeds, rule and variants."""
    groups = {}
    covered: dict[str, str] = {}
    for name, entry in entries.items():
        key = f"tuning.{name}"
        lists = {}
        for field_name, values in (("tasks", entry.tasks), ("transfer_to", entry.transfer_to)):
            for task in values:
                if task not in tasks:
                    raise StudyError(
                        f"{_where(path, key + '.' + field_name)}: {task!r} is not one of the study's tasks"
                        f"{_close(task, tasks)}: list it under `tasks:` too."
                    )
            lists[field_name] = tuple(values)
        variants = _read_variants(path, key + ".variants", entry.variants, tasks)
        for variant in variants.values():
            if variant.selected:
                where = _where(path, f"{key}.variants.{variant.name}.selected")
                raise StudyError(f"{where}: a tuning variant is tuned, it selects nothing.")
        group = TuningGroup(
            name, lists["tasks"], lists["transfer_to"], seeds if entry.seeds is None else entry.seeds, entry.select, variants
        )
        for task in (*group.tasks, *group.transfer_to):
            for variant in variants:
                if (task, variant) in covered and covered[(task, variant)] != group.name:
                    raise StudyError(
                        f"{_where(path, key)}: {variant!r} on {task} is already tuned by group {covered[(task, variant)]!r}; "
                        "one group per task and variant."
                    )
                covered[(task, variant)] = group.name
        groups[group.name] = group
    return groups


def load_study(path: str | os.PathLike, selections: dict[str, dict[str, str]] | None = None) -> Study:
    """
    Read and check a study file.

    :param path: the study file
    :param selections: group -> tuned variant -> the chosen configuration's label (a study folder's
        ``selection.json``); evaluation runs of a variant with ``selected:`` wait until theirs is given
    :raises FileNotFoundError: no such file
    :raises StudyError: an unknown key, task, variant or hyperparameter, or a bad budget; the message names the key
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"No study file at {path}. The shipped ones are in studies/ (e.g. studies/cpu.yml).")
    text = path.read_text()
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StudyError(f"{path} is not valid YAML: {exc}") from exc
    shape = _shape(path, raw)  # the keys and their types; from here on, what they mean

    tasks = {_task_name(path, f"tasks.{name}", name): dict(overrides) for name, overrides in shape.tasks.items()}
    variants = _read_variants(path, "variants", shape.variants, tasks)
    seeds = shape.seeds
    tuning = _read_tuning(path, shape.tuning, tasks, seeds)

    n_timesteps, eval_freq = shape.budget.n_timesteps, shape.budget.eval_freq
    checkpoint_freq = shape.budget.checkpoint_freq or eval_freq
    if checkpoint_freq % eval_freq and eval_freq % checkpoint_freq:
        raise StudyError(
            f"{_where(path, 'budget.checkpoint_freq')} ({checkpoint_freq}) and budget.eval_freq ({eval_freq}) must divide "
            "one another, so that a resumed run evaluates at the same steps as an uninterrupted one."
        )
    budget = Budget(n_timesteps, eval_freq, shape.budget.eval_episodes, checkpoint_freq)

    study = Study(
        path=path,
        name=shape.name or path.stem,
        description=shape.description or "",
        tasks=tasks,
        variants=variants,
        seeds=seeds,
        hyperparams=dict(shape.hyperparams),
        budget=budget,
        resources=Resources(**shape.resources.model_dump()),
        text=text,
        tuning=tuning,
        selections={g: dict(v) for g, v in (selections or {}).items()},
        max_wall_hours=shape.budget.max_wall_hours,
    )
    study.runs, study.waiting = expand_runs(study)
    return study


__all__ = [
    "DATASET_KEYS_FOR_GENERATION",
    "DYNAMICS_KEYS",
    "PRECISIONS",
    "PRESET_VARIANTS",
    "SELECTION_RULES",
    "ZOO_KEYS",
    "Budget",
    "Resources",
    "RunSpec",
    "Study",
    "StudyError",
    "TuningGroup",
    "Variant",
    "Waiting",
    "check_dataset_cards",
    "check_tuning_seeds",
    "config_label",
    "first_choices",
    "load_study",
    "read_zoo_entry",
    "slug",
]
