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
    hyperparams: {precision: bf16}  # for every run
    budget: {n_timesteps: 50000, eval_freq: 5000, eval_episodes: 10, checkpoint_freq: 5000}
    resources: {cpus_per_run: 1, gpus_per_run: 0}

A run's hyperparameters are the task's entry of ``zoo_configs/ALGO.yml``, then the study's ``hyperparams``, the
task's, and the variant's (later ones win). Every mistake is reported with the file and the key, before anything
runs.
"""

from __future__ import annotations

import difflib
import hashlib
import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.envs.tasks import TASKS
from sb3_pnf.zoo.hyperparams import ALGORITHMS, DATASET_KEYS, check_hyperparameters, config_dir

#: Keys of a zoo config entry that the zoo itself consumes (not constructor arguments).
ZOO_KEYS = ("n_timesteps", "policy", "callback", "env_wrapper", "env_kwargs", "monitor_kwargs", "n_envs", "normalize")
#: Hyperparameters that change the fitted dynamics ensemble: runs that agree on them (and on task and seed) share one.
DYNAMICS_KEYS = (
    "dataset",
    *DATASET_KEYS,
    "dataset_fraction",
    "clip_actions",
    "dynamics_kwargs",
    "dynamics_max_epochs",
    "termination_fn",
)
#: Hyperparameters that name a dataset to generate: runs that agree on them share one dataset job.
DATASET_KEYS_FOR_GENERATION = ("dataset", *DATASET_KEYS)
PRECISIONS = ("fp32", "bf16")
_TOP_KEYS = ("name", "description", "tasks", "variants", "seeds", "hyperparams", "budget", "resources")
_BUDGET_KEYS = ("n_timesteps", "eval_freq", "eval_episodes", "checkpoint_freq")
_RESOURCE_KEYS = ("cpus_per_run", "gpus_per_run", "device")
_VARIANT_KEYS = ("algo", "hyperparams", "tasks")
#: Variants a study file may name without defining them (the paper's; hyperparameters as it reports them).
PRESET_VARIANTS: dict[str, dict[str, Any]] = {
    "COMBO": {"algo": "combo"},
    "PnF-Qgrad": {"algo": "combo_pnf", "hyperparams": {"perturbation": "qgrad", "n_steps": 4, "delta_max": 0.001}},
    "PnF-Rand": {"algo": "combo_pnf", "hyperparams": {"perturbation": "random", "n_steps": 1, "delta_max": 0.1}},
    "PnF +ve only": {"algo": "combo_pnf", "hyperparams": {"sign": "positive", "n_steps": 4, "delta_max": 0.001}},
    "PnF -ve only": {"algo": "combo_pnf", "hyperparams": {"sign": "negative", "n_steps": 4, "delta_max": 0.001}},
}


class StudyError(ConfigurationError):
    """A study file or study folder that cannot be used; the message names the file and the key."""


def slug(name: str) -> str:
    """A folder name for a variant name: ``PnF +ve only`` -> ``pnf-pos-only``."""
    text = name.strip().lower().replace("+ve", "pos").replace("-ve", "neg").replace("+", "plus")
    return re.sub(r"[^a-z0-9]+", "-", text).strip("-") or "variant"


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

    @property
    def torch_threads(self) -> int:
        return max(1, int(self.cpus_per_run))


@dataclass(frozen=True)
class Variant:
    name: str
    algo: str
    hyperparams: dict[str, Any]
    tasks: tuple[str, ...] | None = None

    @property
    def slug(self) -> str:
        return slug(self.name)


@dataclass(frozen=True)
class RunSpec:
    """One run of a study: a task, a variant and a seed, with its full hyperparameters."""

    task: str
    variant: str
    variant_slug: str
    seed: int
    algo: str
    hyperparams: dict[str, Any]
    overrides: dict[str, Any]
    dynamics_key: str

    @property
    def run_id(self) -> str:
        return f"{self.task}/{self.variant_slug}/seed{self.seed}"

    @property
    def name(self) -> str:
        return f"{self.task} · {self.variant} · seed {self.seed}"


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

    @property
    def fingerprint(self) -> str:
        """SHA-256 of what defines the runs (not the description): a study folder belongs to one fingerprint."""
        defining = {
            "name": self.name,
            "runs": [(r.run_id, r.algo, r.overrides) for r in self.runs],
            "budget": self.budget.__dict__,
        }
        return hashlib.sha256(json.dumps(defining, sort_keys=True, default=str).encode()).hexdigest()

    def runs_of(self, task: str | None = None, variant: str | None = None) -> list[RunSpec]:
        return [r for r in self.runs if (task is None or r.task == task) and (variant is None or r.variant == variant)]


# ---------------------------------------------------------------------------------------------------- reading
def _where(path: Path, key: str) -> str:
    return f"{path}: key `{key}`"


def _close(word: str, options: Any) -> str:
    close = difflib.get_close_matches(str(word), [str(o) for o in options], n=3)
    return f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""


def _mapping(path: Path, key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise StudyError(f"{_where(path, key)} must be a mapping, got {type(value).__name__} ({value!r}).")
    return dict(value)


def _check_keys(path: Path, key: str, mapping: dict[str, Any], allowed: tuple[str, ...]) -> None:
    for name in mapping:
        if name not in allowed:
            where = f"{key}.{name}" if key else str(name)
            raise StudyError(f"{_where(path, where)} is unknown{_close(name, allowed)}. Allowed: {', '.join(allowed)}.")


def _positive_int(path: Path, key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value or value <= 0:
        raise StudyError(f"{_where(path, key)} must be a positive integer, got {value!r}.")
    return int(value)


def _nonnegative(path: Path, key: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0 or (positive and value == 0):
        kind = "a positive" if positive else "a non-negative"
        raise StudyError(f"{_where(path, key)} must be {kind} number, got {value!r}.")
    return float(value)


def _task_name(path: Path, key: str, name: Any) -> str:
    if name not in TASKS:
        raise StudyError(
            f"{_where(path, key)}: unknown task {name!r}{_close(name, TASKS)}. Tasks: `python -m sb3_pnf.data tasks`."
        )
    return str(name)


def read_zoo_entry(algo: str, task: str, folder: Path | None = None) -> dict[str, Any]:
    """The task's entry of ``zoo_configs/ALGO.yml`` (merge keys resolved), as the zoo reads it."""
    path = (folder or config_dir()) / f"{algo}.yml"
    with open(path) as handle:
        entries = yaml.safe_load(handle) or {}
    if task not in entries:
        raise StudyError(f"{path} has no entry for task {task!r}: add one (copy a similar task's) or drop the task.")
    return dict(entries[task])


def _dynamics_key(task: str, seed: int, hyperparams: dict[str, Any]) -> str:
    relevant = {k: hyperparams.get(k) for k in DYNAMICS_KEYS if k in hyperparams}
    digest = hashlib.sha256(json.dumps(relevant, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{task}-seed{seed}-{digest}"


def load_study(path: str | os.PathLike) -> Study:
    """
    Read and check a study file.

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
    raw = _mapping(path, "(top level)", raw)
    _check_keys(path, "", raw, _TOP_KEYS)
    for required in ("tasks", "variants", "budget"):
        if required not in raw:
            raise StudyError(f"{_where(path, required)} is missing (see the format in sb3_pnf/study/spec.py).")

    # tasks: a list of names, or name -> per-task hyperparameters
    tasks_raw = raw["tasks"]
    if isinstance(tasks_raw, list):
        tasks_raw = {name: {} for name in tasks_raw}
    tasks = {}
    for name, overrides in _mapping(path, "tasks", tasks_raw).items():
        tasks[_task_name(path, f"tasks.{name}", name)] = _mapping(path, f"tasks.{name}", overrides)
    if not tasks:
        raise StudyError(f"{_where(path, 'tasks')} is empty: name at least one task.")

    variants_raw = raw["variants"]
    if isinstance(variants_raw, list):  # names of preset variants
        variants_raw = dict.fromkeys(variants_raw)
    variants = {}
    for name, spec in _mapping(path, "variants", variants_raw).items():
        key = f"variants.{name}"
        if spec is None or "algo" not in (spec or {}):
            if name not in PRESET_VARIANTS:
                raise StudyError(
                    f"{_where(path, key)}: unknown variant {name!r}{_close(name, PRESET_VARIANTS)}. Name a preset "
                    f"({', '.join(PRESET_VARIANTS)}) or define it with `algo:` and `hyperparams:`."
                )
            preset = PRESET_VARIANTS[name]
            spec = {
                **preset,
                **(spec or {}),
                "hyperparams": {**preset.get("hyperparams", {}), **((spec or {}).get("hyperparams") or {})},
            }
        spec = _mapping(path, key, spec)
        _check_keys(path, key, spec, _VARIANT_KEYS)
        algo = spec.get("algo")
        if algo not in ALGORITHMS:
            raise StudyError(
                f"{_where(path, key + '.algo')}: unknown algorithm {algo!r}{_close(algo, ALGORITHMS)}. "
                f"Use one of: {', '.join(ALGORITHMS)}."
            )
        subset = spec.get("tasks")
        if subset is not None:
            if not isinstance(subset, list) or not subset:
                raise StudyError(f"{_where(path, key + '.tasks')} must be a non-empty list of task names.")
            for task in subset:
                if task not in tasks:
                    raise StudyError(
                        f"{_where(path, key + '.tasks')}: {task!r} is not one of the study's tasks{_close(task, tasks)}."
                    )
            subset = tuple(subset)
        variants[str(name)] = Variant(str(name), algo, _mapping(path, key + ".hyperparams", spec.get("hyperparams")), subset)
    if not variants:
        raise StudyError(f"{_where(path, 'variants')} is empty: name at least one variant.")
    slugs = [v.slug for v in variants.values()]
    if len(set(slugs)) != len(slugs):
        raise StudyError(f"{_where(path, 'variants')}: two variant names give the same folder name ({slugs}).")

    seeds_raw = raw.get("seeds", 3)
    if isinstance(seeds_raw, list):
        if not seeds_raw or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in seeds_raw):
            raise StudyError(f"{_where(path, 'seeds')} must be a count or a list of non-negative integers, got {seeds_raw!r}.")
        seeds = tuple(seeds_raw)
    else:
        seeds = tuple(range(_positive_int(path, "seeds", seeds_raw)))

    budget_raw = _mapping(path, "budget", raw["budget"])
    _check_keys(path, "budget", budget_raw, _BUDGET_KEYS)
    for required in ("n_timesteps", "eval_freq", "eval_episodes"):
        if required not in budget_raw:
            raise StudyError(f"{_where(path, 'budget.' + required)} is missing.")
    n_timesteps = _positive_int(path, "budget.n_timesteps", budget_raw["n_timesteps"])
    eval_freq = _positive_int(path, "budget.eval_freq", budget_raw["eval_freq"])
    checkpoint_freq = _positive_int(path, "budget.checkpoint_freq", budget_raw.get("checkpoint_freq", eval_freq))
    if checkpoint_freq % eval_freq and eval_freq % checkpoint_freq:
        raise StudyError(
            f"{_where(path, 'budget.checkpoint_freq')} ({checkpoint_freq}) and budget.eval_freq ({eval_freq}) must divide "
            "one another, so that a resumed run evaluates at the same steps as an uninterrupted one."
        )
    budget = Budget(
        n_timesteps, eval_freq, _positive_int(path, "budget.eval_episodes", budget_raw["eval_episodes"]), checkpoint_freq
    )

    resources_raw = _mapping(path, "resources", raw.get("resources"))
    _check_keys(path, "resources", resources_raw, _RESOURCE_KEYS)
    resources = Resources(
        cpus_per_run=_nonnegative(path, "resources.cpus_per_run", resources_raw.get("cpus_per_run", 1), positive=True),
        gpus_per_run=_nonnegative(path, "resources.gpus_per_run", resources_raw.get("gpus_per_run", 0)),
        device=str(resources_raw.get("device", "auto")),
    )

    common = _mapping(path, "hyperparams", raw.get("hyperparams"))
    if "precision" in common and common["precision"] not in PRECISIONS:
        raise StudyError(f"{_where(path, 'hyperparams.precision')} must be one of {PRECISIONS}, got {common['precision']!r}.")
    study = Study(
        path=path,
        name=str(raw.get("name") or path.stem),
        description=str(raw.get("description") or ""),
        tasks=tasks,
        variants=variants,
        seeds=seeds,
        hyperparams=common,
        budget=budget,
        resources=resources,
        text=text,
    )
    study.runs = _expand(study)
    return study


def _expand(study: Study) -> list[RunSpec]:
    """Every (task, variant, seed) with its merged hyperparameters, each checked against the algorithm."""
    runs = []
    for task, task_overrides in study.tasks.items():
        for variant in study.variants.values():
            if variant.tasks is not None and task not in variant.tasks:
                continue
            base = read_zoo_entry(variant.algo, task)
            overrides = {**study.hyperparams, **task_overrides, **variant.hyperparams}
            merged = {**base, **overrides}
            constructor = {k: v for k, v in merged.items() if k not in ZOO_KEYS and k not in DATASET_KEYS}
            try:
                check_hyperparameters(
                    variant.algo, constructor, source=f"{study.path} (variant {variant.name!r}, task {task})"
                )
            except ConfigurationError as exc:
                raise StudyError(str(exc)) from exc
            for seed in study.seeds:
                runs.append(
                    RunSpec(
                        task=task,
                        variant=variant.name,
                        variant_slug=variant.slug,
                        seed=seed,
                        algo=variant.algo,
                        hyperparams=merged,
                        overrides=overrides,
                        dynamics_key=_dynamics_key(task, seed, merged),
                    )
                )
    return runs
