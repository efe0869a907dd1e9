"""
A checked study expanded into its runs: one :class:`RunSpec` per tuning configuration, task and seed, then per
evaluation variant, task and seed, each with its merged hyperparameters checked against its algorithm.

A run's hyperparameters are the task's entry of ``zoo_configs/ALGO.yml``, then the study's ``hyperparams``, the
task's, and the variant's (later ones win); a ``selected:`` variant takes its tuning group's chosen configuration in
between, and waits (:class:`Waiting`) until that choice is made. :func:`sb3_pnf.study.spec.load_study` reads the
file and calls :func:`expand_runs`; the names here are also importable from :mod:`sb3_pnf.study.spec`.
"""

from __future__ import annotations

import hashlib
import json
import re
import shlex
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.data.card import CARD_FILENAME, DatasetCard
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.data.store import check_dataset_options, dataset_id_for, local_dataset_exists, planned_dataset_id
from sb3_pnf.envs.tasks import ALIASES, LOCAL_NAMESPACE, TASKS, get_task
from sb3_pnf.study.errors import StudyError, where_in_file
from sb3_pnf.zoo.hyperparams import DATASET_KEYS, check_hyperparameters, config_dir

if TYPE_CHECKING:  # the parsed study's types: spec.py imports this module to expand what it read
    from sb3_pnf.study.spec import Study, TuningGroup, Variant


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


def slug(name: str) -> str:
    """A folder name for a variant name: ``PnF +ve only`` -> ``pnf-pos-only``."""
    text = name.strip().lower().replace("+ve", "pos").replace("-ve", "neg").replace("+", "plus")
    return re.sub(r"[^a-z0-9]+", "-", text).strip("-") or "variant"


@dataclass(frozen=True)
class Waiting:
    """Evaluation runs that wait for a tuning group's choice."""

    task: str
    variant: str
    seeds: tuple[int, ...]
    group: str
    tuned_variant: str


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
    stage: str = "evaluate"
    group: str = ""
    base_variant: str = ""
    config: str = ""
    same_as: str | None = None

    @property
    def run_id(self) -> str:
        return f"{self.task}/{self.variant_slug}/seed{self.seed}"

    @property
    def storage_id(self) -> str:
        """Where its files are: its own ``run_id``, or that of the identical tuning run it is (``same_as``)."""
        return self.same_as or self.run_id

    @property
    def definition(self) -> str:
        """What makes two runs the same run: task, algorithm, seed and every merged hyperparameter."""
        return json.dumps([self.task, self.algo, self.seed, self.hyperparams], sort_keys=True, default=str)

    @property
    def name(self) -> str:
        return f"{self.task} · {self.variant} · seed {self.seed}"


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


def _tuned_source(study: Study, task: str, variant: Variant) -> tuple[TuningGroup, Variant]:
    """The tuning group and tuned variant an evaluation variant with ``selected:`` takes its configuration from."""
    for group in study.tuning.values():
        if group.covers(task) and variant.selected in group.variants:
            return group, group.variants[variant.selected]
    tuned = sorted({name for g in study.tuning.values() for name in g.variants})
    raise StudyError(
        f"{where_in_file(study.path, f'variants.{variant.name}.selected')}: no tuning group tunes {variant.selected!r} for "
        f"{task} (tuned variants: {', '.join(tuned) or 'none'}; a group covers its `tasks` and `transfer_to`)."
    )


def _run_specs(
    study: Study, task: str, variant: Variant, name: str, algo: str, hyperparams: dict[str, Any], seeds: tuple[int, ...],
    where: str, **fields: Any,
) -> list[RunSpec]:
    """The runs of one configuration on one task, its merged hyperparameters checked against the algorithm."""
    base = read_zoo_entry(algo, task)
    overrides = {**study.hyperparams, **study.tasks[task], **hyperparams}
    merged = {**base, **overrides}
    constructor = {k: v for k, v in merged.items() if k not in ZOO_KEYS and k not in DATASET_KEYS}
    try:
        check_hyperparameters(algo, constructor, source=f"{study.path} ({where}, task {task})")
    except ConfigurationError as exc:
        raise StudyError(str(exc)) from exc
    try:
        options = (merged.get("dataset_steps"), int(merged.get("dataset_seed", 0)), merged.get("dataset_sac_steps"))
        check_dataset_options(merged.get("dataset", task), *options, expert=merged.get("dataset_expert"))
    except ConfigurationError as exc:
        raise StudyError(f"{study.path} ({where}, task {task}): {exc}") from exc
    prefix = "tune-" if fields.get("stage") == "tune" else ""
    return [
        RunSpec(
            task=task,
            variant=name,
            variant_slug=prefix + slug(name),
            seed=seed,
            algo=algo,
            hyperparams=merged,
            overrides=overrides,
            dynamics_key=_dynamics_key(task, seed, merged),
            base_variant=variant.name,
            **fields,
        )
        for seed in seeds
    ]


def _selected_runs(
    study: Study, task: str, variant: Variant, group: TuningGroup, tuned: Variant, chosen: str
) -> list[RunSpec]:
    """
    The evaluation runs of a ``selected:`` variant on one task with its tuning group's choice ``chosen``: the tuned
    variant's preset, then the chosen configuration's values, then the variant's own keys.
    """
    configs = dict(tuned.configurations())
    if chosen not in configs:
        raise StudyError(
            f"The recorded choice {chosen!r} of tuning group {group.name!r} for {tuned.name!r} is not one of its "
            f"configurations ({'; '.join(configs)}): the study file changed after tuning. Use another --out."
        )
    hyperparams = {**variant.hyperparams, **tuned.hyperparams, **configs[chosen], **variant.explicit}
    return _run_specs(
        study, task, variant, variant.name, variant.algo or tuned.algo, hyperparams, study.seeds,
        f"variant {variant.name!r}", group=group.name, config=chosen,
    )  # fmt: skip


def _configured(variant: Variant, label: str) -> str:
    return f"{variant.name} [{label}]" if label else variant.name


def expand_runs(study: Study) -> tuple[list[RunSpec], list[Waiting]]:
    """
    Every run with its merged hyperparameters, each checked against the algorithm: the tuning groups' (one per
    configuration, task and seed), then the evaluation stage's (a ``selected:`` variant only where its group chose).
    """
    runs: list[RunSpec] = []
    waiting: list[Waiting] = []
    for group in study.tuning.values():
        for task in group.tasks:
            for variant in group.variants.values():
                for label, values in variant.configurations():
                    where = f"tuning.{group.name}.variants.{variant.name}"
                    runs += _run_specs(
                        study, task, variant, _configured(variant, label), variant.algo,
                        {**variant.hyperparams, **values}, group.seeds, where,
                        stage="tune", group=group.name, config=label,
                    )  # fmt: skip
    for task in evaluation_tasks(study):
        for variant in study.variants.values():
            if variant.tasks is not None and task not in variant.tasks:
                continue
            if variant.selected is None:
                for label, values in variant.configurations():
                    runs += _run_specs(
                        study, task, variant, _configured(variant, label), variant.algo,
                        {**variant.hyperparams, **values}, study.seeds, f"variant {variant.name!r}", config=label,
                    )  # fmt: skip
                continue
            group, tuned = _tuned_source(study, task, variant)
            chosen = study.selections.get(group.name, {}).get(tuned.name)
            if chosen is None:
                waiting.append(Waiting(task, variant.name, study.seeds, group.name, tuned.name))
                continue
            runs += _selected_runs(study, task, variant, group, tuned, chosen)
    tuning_runs = {r.definition: r.run_id for r in runs if r.stage == "tune"}
    runs = [
        replace(r, same_as=tuning_runs.get(r.definition)) if r.stage == "evaluate" and r.definition in tuning_runs else r
        for r in runs
    ]
    return runs, waiting


def first_choices(study: Study) -> dict[str, dict[str, str]]:
    """Every tuned variant's first configuration: a stand-in choice to count runs before tuning (any choice counts alike)."""
    return {g.name: {v.name: v.configurations()[0][0] for v in g.variants.values()} for g in study.tuning.values()}


def evaluation_tasks(study: Study) -> list[str]:
    """The tasks of the evaluation stage: all but those only tuned on (a tuning task listed in ``transfer_to`` is one)."""
    tuned_on = {t for g in study.tuning.values() for t in g.tasks}
    targets = {t for g in study.tuning.values() for t in g.transfer_to}
    return [t for t in study.tasks if t not in tuned_on or t in targets]


def check_tuning_seeds(study: Study) -> None:
    """
    Refuse a study whose tuning runs share a seed with an evaluation run on the same task.

    A tuning run reused as an evaluation run makes the tuned variant look better on exactly the metric it was chosen
    by (the configuration with the lowest dataset Q is, on those seeds, the lowest by construction), so the paper's
    claims are judged on evaluation seeds that no tuning run used. Checked by ``run`` (and ``--dry-run``) before
    anything starts; a finished folder of an older study still reports.

    :raises StudyError: naming the file, the tuning group's ``seeds`` key, the task and the shared seeds
    """
    evaluated = set(study.evaluation_tasks)
    for group in study.tuning.values():
        shared = sorted(set(group.seeds) & set(study.seeds))
        tasks = [t for t in group.tasks if t in evaluated]
        if shared and tasks:
            raise StudyError(
                f"{where_in_file(study.path, f'tuning.{group.name}.seeds')}: seeds {shared} tune on "
                f"{', '.join(tasks)}, which is "
                f"also evaluated with the study's seeds {list(study.seeds)}: a tuning run would be reused as an evaluation "
                "run, chosen on the very runs it is judged on. Give the group seeds no evaluation run uses "
                f"(e.g. seeds: [{100 + max(study.seeds)}, {101 + max(study.seeds)}])."
            )


def _evaluation_runs_for_inputs(study: Study) -> list[RunSpec]:
    """
    The evaluation stage's runs, those that wait for a tuning choice included, once with every configuration their
    tuning group may choose (a choice could change their dataset: ``dataset`` is a constructor argument a grid may
    sweep).
    """
    runs = [r for r in study.runs if r.stage == "evaluate"]
    for waiting in study.waiting:
        group = study.tuning[waiting.group]
        tuned = group.variants[waiting.tuned_variant]
        variant = study.variants[waiting.variant]
        for label, _ in tuned.configurations():
            runs += _selected_runs(study, waiting.task, variant, group, tuned, label)[:1]  # the seed names no dataset
    return runs


def _collect_command(task: str, dataset_id: str, hyperparams: dict[str, Any]) -> str:
    """
    The ``python -m sb3_pnf.data collect`` command that makes ``dataset_id`` again with the run's recipe settings,
    with its card (``--force``: it replaces the data on disk).
    """
    spec = get_task(task)
    steps, sac_steps = hyperparams.get("dataset_steps"), hyperparams.get("dataset_sac_steps")
    seed = int(hyperparams.get("dataset_seed", 0))
    steps = None if steps is None or int(steps) == spec.default_steps else int(steps)
    words = ["python", "-m", "sb3_pnf.data", "--root", datasets_root(), "collect", spec.name]
    if steps is not None:
        words += ["--steps", str(steps)]
    if seed:
        words += ["--seed", str(seed)]
    if sac_steps is not None:
        words += ["--sac-steps", str(int(sac_steps))]
    recipe = spec.recipe
    parts = [get_task(p).recipe.collector for p in recipe.kwargs.get("parts", ())] if recipe.collector == "concat" else []
    if hyperparams.get("dataset_expert"):
        words += ["--expert", str(hyperparams["dataset_expert"])]
        if hyperparams.get("dataset_expert_sha256"):
            words += ["--expert-sha256", str(hyperparams["dataset_expert_sha256"])]
    elif recipe.collector == "expert" or "expert" in parts:
        words += ["--expert", "PATH"]  # the expert file: the study does not name it, the user has it
    if recipe.collector == "replay":
        words += ["--demos", "FILE"]  # D4RL's demonstrations, which a study never names either
    if dataset_id_for(spec, steps, seed, sac_steps) != dataset_id:  # an id given as it is, not the settings' own
        words += ["--out", dataset_id]
    return shlex.join([*words, "--force"])


def _minari_origin(folder: Path) -> dict[str, Any]:
    """The ``author`` and ``code_permalink`` of a local Minari dataset's metadata (empty where it has none)."""
    try:
        metadata = json.loads((folder / "data" / "metadata.json").read_text())
    except (OSError, ValueError):
        return {}
    authors = metadata.get("author") or []
    return {
        "author": [authors] if isinstance(authors, str) else [str(a) for a in authors if a],
        "code_permalink": str(metadata.get("code_permalink") or "").strip(),
    }


def check_dataset_cards(study: Study) -> None:
    """
    Refuse a study whose evaluation stage would use a dataset that cannot say what it is.

    The paper's claims are judged on the evaluation runs, and the report describes their data by each dataset's card
    (recipe, source policy, behaviour score against D4RL's; :mod:`sb3_pnf.data.card`), copied into the study folder
    by the dataset job. So each dataset of an evaluation-stage run (a ``selected:`` variant's with every configuration
    its group may choose) is looked for where that job will find it, in this machine's Minari folder
    (``$MINARI_DATASETS_PATH``), before anything runs:

    * not there yet: accepted; the study's dataset job makes it, with its card;
    * there with its card (``card.json``): accepted;
    * made by sb3_pnf (an id in its ``sb3_pnf/`` namespace, or ``sb3_pnf`` among its Minari authors) without a card,
      or with one that cannot be read (made before cards existed, or the card was removed): refused. No command adds
      a card to data already made: the message gives the ``python -m sb3_pnf.data collect ... --force`` command that
      makes the dataset again with its card;
    * another Minari dataset (one downloaded from Minari's remote: ``D4RL/pointmaze/umaze-v2``, ``mujoco/...``)
      carries Minari's metadata instead of a card: accepted when its ``data/metadata.json`` names where it came from
      (a non-empty ``author`` or ``code_permalink``, as Minari's remote datasets have), refused when it names neither;
    * a dataset file (``.hdf5`` / ``.npz``): not checked, a file has no folder for a card (the study records its
      fingerprint).

    Tasks only tuned on are not checked: no claim is judged on their runs. Checked by ``run`` (``--force`` does not
    skip it) and ``--dry-run``, with the tuning seeds and before the wall-time estimate; one line per refused task.

    :raises StudyError: naming the file, the task's key ``tasks.TASK``, the dataset's path and what to do
    """
    problems: dict[tuple[str, str], str] = {}
    for run in _evaluation_runs_for_inputs(study):
        hp = run.hyperparams
        given = hp.get("dataset", run.task)
        dataset_id = planned_dataset_id(
            given, hp.get("dataset_steps"), int(hp.get("dataset_seed", 0)), hp.get("dataset_sac_steps")
        )
        if dataset_id is None or (run.task, dataset_id) in problems or not local_dataset_exists(dataset_id):
            continue
        folder = Path(datasets_root(), dataset_id)
        where = f"{where_in_file(study.path, f'tasks.{run.task}')}: its dataset {dataset_id!r} ({folder})"
        try:
            card = DatasetCard.read(folder)
        except (ValueError, TypeError) as exc:  # broken JSON or other fields: the report could not show it either
            card, unreadable = None, f"has a dataset card that cannot be read ({type(exc).__name__}: {exc})"
        else:
            unreadable = f"has no dataset card ({CARD_FILENAME})"
        if card is not None:
            continue
        origin = _minari_origin(folder)
        ours = dataset_id.startswith(f"{LOCAL_NAMESPACE}/") or LOCAL_NAMESPACE in origin.get("author", [])
        if ours:
            task = given if given in TASKS else ALIASES.get(str(given), run.task)
            problems[(run.task, dataset_id)] = (
                f"{where} {unreadable}: it was made before cards existed or its card was removed, and the report could "
                "not say what the task is evaluated on (recipe, source policy, behaviour score). Make it again with "
                f"the project's generator, which writes the card: `{_collect_command(task, dataset_id, hp)}` (no "
                "command adds a card to data already made)."
            )
        elif not origin.get("author") and not origin.get("code_permalink"):
            problems[(run.task, dataset_id)] = (
                f"{where} {unreadable}, and its Minari metadata ({folder / 'data' / 'metadata.json'}) names no origin "
                "(no `author` or `code_permalink`): nothing says where the data came from. Use Minari's own copy "
                "(`minari download ID`, whose metadata names its authors and code), or the project's dataset with its "
                f"card: `dataset: {run.task}` (made by the study, or `python -m sb3_pnf.data collect {run.task}`)."
            )
    if problems:
        raise StudyError("\n".join(problems.values()))
