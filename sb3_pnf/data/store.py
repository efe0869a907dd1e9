"""Where the datasets are, what they are called, and how to get one: find it on disk or generate it.

* :func:`dataset_id_for` — the local Minari id of a task's dataset for given recipe settings;
* :func:`collect` — generate a task's dataset with its D4RL recipe (``python -m sb3_pnf.data collect``);
* :func:`ensure_dataset` — a task's dataset, generated on first use;
* :func:`resolve_dataset_id` — a task name, local id, D4RL name or Minari remote id to a Minari id on disk (remote ids
  are never downloaded: :class:`DatasetNotAvailableError` says how to get them);
* :func:`resolve_dataset` — the ``dataset`` hyperparameter (a task name, an id or a path) to what ``COMBO`` loads;
* :func:`planned_dataset_id` — the Minari id it would load, without making anything (a study's checks).

Datasets live in Minari's folder: ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets`` (:func:`datasets_root`).
"""

from __future__ import annotations

import contextlib
import difflib
import os
import shutil
from pathlib import Path
from typing import Any

import minari

from sb3_pnf.common.errors import ConfigurationError, DatasetError
from sb3_pnf.common.io import temporary_path
from sb3_pnf.data.collectors import run_recipe
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.envs.tasks import ALIASES, EXPERT_SOURCES, TASKS, Recipe, TaskSpec, get_task

#: When set, :func:`ensure_dataset` never generates: a missing dataset is an error (the jobs of a study set it, so
#: that a dataset is made once, by its dataset job, and never silently regenerated on another node).
READ_ONLY_ENV = "SB3_PNF_DATASETS_READ_ONLY"


class DatasetNotAvailableError(DatasetError, FileNotFoundError):
    """A dataset that is neither on disk nor generable here; the message says how to get it."""


def local_dataset_exists(dataset_id: str) -> bool:
    """Whether a complete Minari dataset with this id is on disk (its ``data`` folder, as Minari checks)."""
    return os.path.isdir(os.path.join(datasets_root(), dataset_id, "data"))


def _short_count(n: int) -> str:
    for unit, size in (("m", 1_000_000), ("k", 1_000)):
        if n % size == 0 and n >= size:
            return f"{n // size}{unit}"
    return str(n)


def dataset_id_for(task: str | TaskSpec, steps: int | None = None, seed: int = 0, sac_steps: int | None = None) -> str:
    """
    Local Minari id of a task's dataset for given recipe settings.

    The defaults (D4RL's size, seed 0, the default SAC training length) give :attr:`TaskSpec.dataset_id`;
    other settings get their own id (e.g. ``sb3_pnf/pointmaze-umaze-n10k-v0``) so a small test dataset
    never shadows the full one.
    """
    spec = get_task(task)
    parts = []
    if steps is not None and steps != spec.default_steps:
        parts.append(f"n{_short_count(int(steps))}")
    if seed != 0:
        parts.append(f"s{seed}")
    if sac_steps is not None and sac_steps != spec.sac_steps and _uses_sac(spec):
        parts.append(f"sac{_short_count(int(sac_steps))}")
    if not parts:
        return spec.dataset_id
    stem = spec.dataset_id.rsplit("-v", 1)[0]
    return f"{stem}-{'-'.join(parts)}-v0"


def _uses_sac(spec: TaskSpec) -> bool:
    recipe = spec.recipe
    if recipe.collector == "concat":
        return any(_uses_sac(get_task(part)) for part in recipe.kwargs["parts"])
    return recipe.collector == "sac"


def collect(
    task: str | TaskSpec,
    steps: int | None = None,
    seed: int = 0,
    *,
    sac_steps: int | None = None,
    demos: str | os.PathLike | None = None,
    noise: float | None = None,
    dataset_id: str | None = None,
    overwrite: bool = False,
    verbose: int = 1,
    sac_options: dict[str, Any] | None = None,
    expert: str | os.PathLike | None = None,
    expert_sha256: str | None = None,
    command: str | None = None,
) -> str:
    """
    Generate a task's dataset with its recipe and store it as a local Minari dataset, with its dataset card.

    :param task: task name (or alias).
    :param steps: transitions (default: D4RL's size for the task).
    :param seed: collection seed (and SAC training seed).
    :param sac_steps: cap on the SAC's training steps for the medium datasets (default 1 M; the SAC stops at D4RL's
        medium level).
    :param demos: demonstration file to replay (pen).
    :param noise: action noise σ of the maze recipe (default 0.5).
    :param dataset_id: Minari id to write (default :func:`dataset_id_for` of the settings).
    :param overwrite: replace an existing dataset with that id (kept until the new one is in place; a failed or
        interrupted regeneration gives it back).
    :param verbose: 0 silent, 1 messages and progress bars.
    :param sac_options: extra arguments of :func:`~sb3_pnf.data.collectors.sac.train_sac` for SAC-based datasets
        (``eval_freq``, ``screen_episodes``, ...).
    :param expert: expert file (SB3 zip or DAPG pickle) of the expert and medium-expert datasets.
    :param expert_sha256: the checksum the expert file must have.
    :param command: the command recorded in the dataset card.
    :return: the dataset id.
    """
    spec = get_task(task)
    steps = int(steps if steps is not None else spec.default_steps)
    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}.")
    recipe = effective_recipe(spec, demos, expert)  # raises before anything is made when the data cannot be made
    dataset_id = dataset_id or dataset_id_for(spec, None if steps == spec.default_steps else steps, seed, sac_steps)
    if local_dataset_exists(dataset_id):
        if not overwrite:
            if verbose >= 1:
                print(
                    f"sb3_pnf: dataset {dataset_id!r} already exists in {datasets_root()}; "
                    "pass overwrite=True / --force to regenerate it."
                )
            return dataset_id
        # Set aside, not deleted, until the new one is in place: a --force that fails or is interrupted (hours into a
        # SAC) gives the old dataset back instead of leaving none.
        final = Path(datasets_root(), dataset_id)
        aside = temporary_path(final)
        os.rename(final, aside)
        try:
            made = collect(spec, steps, seed, sac_steps=sac_steps, demos=demos, noise=noise, dataset_id=dataset_id,
                           verbose=verbose, sac_options=sac_options, expert=expert, expert_sha256=expert_sha256,
                           command=command)  # fmt: skip
        except BaseException:
            if not final.exists():
                os.rename(aside, final)
                if verbose >= 1:
                    print(f"sb3_pnf: regenerating {dataset_id!r} did not finish; the existing dataset is kept.")
            raise
        shutil.rmtree(aside, ignore_errors=True)
        return made

    def part_dataset(part: str, size: int) -> str:
        part_spec = get_task(part)
        return collect(
            part_spec,
            None if size == part_spec.default_steps else size,
            seed,
            sac_steps=sac_steps,
            expert=expert if part_spec.recipe.collector == "expert" else None,
            expert_sha256=expert_sha256,
            verbose=verbose,
            sac_options=sac_options,
            command=command,
        )

    return run_recipe(
        spec,
        recipe,
        dataset_id,
        steps,
        seed,
        sac_steps=sac_steps,
        noise=noise,
        verbose=verbose,
        sac_options=sac_options,
        expert=expert,
        expert_sha256=expert_sha256,
        part_dataset=part_dataset,
        command=command,
    )


def ensure_dataset(
    name: str | TaskSpec,
    steps: int | None = None,
    verbose: int = 1,
    *,
    seed: int = 0,
    sac_steps: int | None = None,
    demos: str | None = None,
    expert: str | os.PathLike | None = None,
    expert_sha256: str | None = None,
) -> str:
    """
    A local Minari dataset id for the task, generating the dataset on first use.

    Generation follows the task's D4RL recipe (:func:`collect`), prints what it does and where
    the dataset goes, writes to a temporary folder and moves the finished dataset into place, so an
    interrupted run leaves nothing behind.

    :param name: task name (or alias).
    :param steps: dataset size; None for D4RL's (1 M steps for umaze, ...).
    :param verbose: 0 silent, 1 messages and progress bars.
    :param seed: collection seed.
    :param sac_steps: SAC training steps for the ``"sac"`` recipe (None: the task's default).
    :param demos: demonstration file for the ``"replay"`` recipe (pen).
    :param expert: expert file for the ``"expert"`` / ``"concat"`` recipes.
    :param expert_sha256: the checksum the expert file must have.
    :return: the Minari dataset id, loadable with ``minari.load_dataset``.
    :raises DatasetNotAvailableError: when the recipe needs data this machine does not have (pen human
        demonstrations); the message says how to download or provide it.
    """
    spec = get_task(name)
    dataset_id = dataset_id_for(spec, steps, seed, sac_steps)
    if local_dataset_exists(dataset_id):
        return dataset_id
    if os.environ.get(READ_ONLY_ENV):  # a study's fit / train job: only its dataset job generates
        raise DatasetNotAvailableError(
            f"Dataset {dataset_id!r} is not in {datasets_root()} and {READ_ONLY_ENV} forbids generating it here."
        )
    recipe = effective_recipe(spec, demos, expert)  # raises, before any message, when the data cannot be made here
    if verbose >= 1:
        size = steps if steps is not None else spec.default_steps
        print(
            f"sb3_pnf: dataset {dataset_id!r} for task {spec.name!r} is not on disk; generating it now "
            f"({recipe.describe()}, {size:,} steps, seed {seed}) into "
            f"{os.path.join(datasets_root(), dataset_id)} (set MINARI_DATASETS_PATH to store datasets elsewhere)."
        )
    return collect(
        spec,
        steps=steps,
        seed=seed,
        sac_steps=sac_steps,
        demos=demos,
        verbose=verbose,
        dataset_id=dataset_id,
        expert=expert,
        expert_sha256=expert_sha256,
    )


def effective_recipe(
    task: str | TaskSpec, demos: str | os.PathLike | None = None, expert: str | os.PathLike | None = None
) -> Recipe:
    """
    The recipe that will actually run: a pen task given ``demos`` replays them; an expert recipe needs ``expert``.

    :raises DatasetNotAvailableError: for a replay recipe without demonstrations (pen-human, pen-cloned) or an expert
        recipe without an expert file, explaining how to provide or download them.
    :raises ConfigurationError: an ``expert`` for a task whose recipe takes none (it would be ignored).
    """
    spec = get_task(task)
    recipe = spec.recipe
    uses_expert = recipe.collector == "expert" or (
        recipe.collector == "concat" and any(get_task(p).recipe.collector == "expert" for p in recipe.kwargs["parts"])
    )
    if expert is not None and not uses_expert:
        raise ConfigurationError(
            f"--expert / expert= was given for {spec.name!r}, whose recipe ({recipe.describe()}) takes no expert. "
            "Experts make the *-expert and *-medium-expert datasets; drop it, or pick one of those tasks."
        )
    if demos is not None and spec.family == "pen" and recipe.collector in ("replay", "expert"):
        return Recipe("replay", {"demos": str(demos)})
    if recipe.collector == "expert" and expert is None:
        where = EXPERT_SOURCES.get(spec.family, "a converged policy of this env").format(env=spec.env_id.split("-")[0])
        raise DatasetNotAvailableError(
            f"Task {spec.name!r} is sampled from an expert policy, and none was given.\n"
            f"  Pass its file: `python -m sb3_pnf.data collect {spec.name} --expert PATH` (or expert=PATH).\n"
            f"  The expert: {where}."
        )
    if recipe.collector != "replay":
        return recipe
    if demos is not None:
        return Recipe("replay", {"demos": str(demos)})
    raise DatasetNotAvailableError(
        f"Task {spec.name!r} replays recorded demonstrations, and none was given.\n"
        f"  Pass D4RL's {spec.d4rl_name}.hdf5 (or DAPG's demo .pickle): "
        f"`python -m sb3_pnf.data collect {spec.name} --demos FILE` (or ensure_dataset(..., demos=FILE)).\n"
        "  D4RL's pen demonstrations are not in any public copy this project can reach (hand_dapg's "
        "dapg/demonstrations/pen-v0_demos.pickle is absent from its repository): bring the file from a machine that has it.\n"
        + (remote_dataset_help(spec.remote_minari_id) if spec.remote_minari_id else "")
    )


def remote_dataset_help(dataset_id: str) -> str:
    """How to get a Minari remote dataset that is not on disk, and its locally generated equivalent."""
    task = TASKS.get(ALIASES.get(dataset_id, ""))
    lines = [
        f"Minari dataset {dataset_id!r} is not in {datasets_root()}.",
        f"  To use Minari's copy, download it on a machine with network access: `minari download {dataset_id}` "
        f"(or `minari.download_dataset({dataset_id!r})`), then copy the folder {os.path.join('<datasets root>', dataset_id)} "
        "into this machine's MINARI_DATASETS_PATH.",
    ]
    if task is not None:
        if task.recipe.collector == "replay":
            lines.append(
                f"  The local equivalent {task.dataset_id!r} replays D4RL's demonstrations: "
                f"`python -m sb3_pnf.data collect {task.name} --demos FILE.hdf5` with D4RL's {task.d4rl_name}.hdf5."
            )
        else:
            lines.append(
                f"  Or generate the local equivalent with the D4RL recipe ({task.recipe.describe()}): "
                f"`python -m sb3_pnf.data collect {task.name}"
                + (" --expert PATH" if task.recipe.collector in ("expert", "concat") else "")
                + f"` (or pass the task name {task.name!r} as the dataset)."
            )
    return "\n".join(lines)


def resolve_dataset_id(name_or_id: str, steps: int | None = None, verbose: int = 1) -> str:
    """
    Turn a task name, local dataset id or Minari remote id into a Minari id that is on disk.

    Task names and our local ids are generated on first use (:func:`ensure_dataset`). A Minari remote id that
    has not been downloaded raises :class:`DatasetNotAvailableError` explaining how to download it or how to
    generate the local equivalent (this machine has no network, so nothing is downloaded implicitly).

    :param name_or_id: e.g. ``"pointmaze-umaze-v0"``, ``"sb3_pnf/pointmaze-umaze-v0"``, ``"D4RL/pointmaze/umaze-v2"``.
    :param steps: dataset size when generating.
    :param verbose: 0 silent, 1 messages.
    """
    if local_dataset_exists(name_or_id):
        return name_or_id
    task_name = name_or_id if name_or_id in TASKS else ALIASES.get(name_or_id)
    if task_name is not None:
        spec = TASKS[task_name]
        if name_or_id == spec.remote_minari_id:
            raise DatasetNotAvailableError(remote_dataset_help(name_or_id))
        # a task name, its local dataset id or its D4RL name: the task's local dataset
        return ensure_dataset(spec, steps=steps, verbose=verbose)
    candidates = list(TASKS) + list(ALIASES)
    with contextlib.suppress(Exception):  # a broken local dataset must not hide the real error
        candidates += list(minari.list_local_datasets())
    close = difflib.get_close_matches(name_or_id, candidates, n=5, cutoff=0.5)
    hint = f" Close matches: {', '.join(close)}." if close else ""
    raise DatasetNotAvailableError(
        f"{name_or_id!r} is neither a task name nor a Minari dataset in {datasets_root()}.{hint} Tasks: {', '.join(TASKS)}."
    )


def resolve_dataset(
    dataset: Any,
    steps: int | None = None,
    seed: int = 0,
    verbose: int = 1,
    sac_steps: int | None = None,
    expert: str | os.PathLike | None = None,
    expert_sha256: str | None = None,
) -> Any:
    """
    Turn the ``dataset`` hyperparameter into something :class:`~sb3_pnf.COMBO` loads, generating it if needed.

    * a task name (``pointmaze-umaze-v0``): the task's local Minari dataset, generated on first use with the
      D4RL recipe (``steps`` transitions, default D4RL's size; ``seed``), with a progress bar;
    * a local Minari id, a D4RL name or a Minari remote id: checked to be on disk (remote ids are never
      downloaded: the error says how to get them);
    * a path (``.hdf5`` / ``.npz``) or any other object: returned as it is.

    :param dataset: the hyperparameter's value
    :param steps: dataset size when generating (task names only)
    :param seed: collection seed when generating (task names only)
    :param verbose: 0 silent, 1 messages and progress bars
    :param sac_steps: cap on the SAC's steps of the locomotion medium recipes (task names only; default the task's, 1 M)
    :param expert: expert file of the expert / medium-expert recipes (task names only; ``dataset_expert``)
    :param expert_sha256: the checksum the expert file must have (``dataset_expert_sha256``)
    :raises ConfigurationError: a generation option for a dataset that is not generated (not a task name)
    """
    check_dataset_options(dataset, steps, seed, sac_steps, expert)
    if not isinstance(dataset, (str, os.PathLike)):
        return dataset
    text = os.fspath(dataset)
    if Path(text).suffix.lower() in (".hdf5", ".h5", ".npz") or Path(text).exists():
        return text
    if text in TASKS:
        return ensure_dataset(
            text, steps=steps, verbose=verbose, seed=seed, sac_steps=sac_steps, expert=expert, expert_sha256=expert_sha256
        )
    return resolve_dataset_id(text, verbose=verbose)


def planned_dataset_id(dataset: Any, steps: int | None = None, seed: int = 0, sac_steps: int | None = None) -> str | None:
    """
    The Minari id :func:`resolve_dataset` would load for the ``dataset`` hyperparameter, found without generating,
    downloading or opening anything (the dataset need not exist yet), so that a study can look at its datasets before
    it runs.

    :param dataset: the hyperparameter's value
    :param steps: ``dataset_steps`` (task names only)
    :param seed: ``dataset_seed`` (task names only)
    :param sac_steps: ``dataset_sac_steps`` (task names only)
    :return: the id, or None for a file (``.hdf5`` / ``.npz``, an existing path) or a value that is not a name
    """
    if not isinstance(dataset, (str, os.PathLike)):
        return None
    text = os.fspath(dataset)
    if Path(text).suffix.lower() in (".hdf5", ".h5", ".npz") or Path(text).exists():
        return None
    if text in TASKS:
        return dataset_id_for(text, steps, seed, sac_steps)
    if local_dataset_exists(text):
        return text
    task_name = ALIASES.get(text)
    if task_name is not None and text != TASKS[task_name].remote_minari_id:
        return TASKS[task_name].dataset_id  # a D4RL name or a local id: the task's default dataset
    return text  # another Minari id (a remote one, never downloaded: resolve_dataset says how to get it)


def check_dataset_options(
    dataset: Any,
    steps: int | None = None,
    seed: int = 0,
    sac_steps: int | None = None,
    expert: str | os.PathLike | None = None,
) -> None:
    """
    Refuse the generation options (``dataset_steps`` / ``dataset_seed`` / ``dataset_sac_steps``) for a dataset that is
    not generated: a file, a Minari id or arrays are used as they are, and the option would be ignored without a word.

    :raises ConfigurationError: an option is set and ``dataset`` is not a task name
    """
    if steps is None and not seed and sac_steps is None and expert is None:
        return
    if isinstance(dataset, (str, os.PathLike)) and os.fspath(dataset) in TASKS:
        return
    given = ", ".join(
        f"{name}={value!r}"
        for name, value in (
            ("dataset_steps", steps),
            ("dataset_seed", seed),
            ("dataset_sac_steps", sac_steps),
            ("dataset_expert", expert),
        )
        if value is not None and not (name == "dataset_seed" and not value)
    )
    shown = os.fspath(dataset) if isinstance(dataset, (str, os.PathLike)) else f"a {type(dataset).__name__}"
    raise ConfigurationError(
        f"{given} only apply to generated datasets, i.e. when `dataset` is a task name; got dataset={shown!r}, which is "
        "used as it is. Use a task name (e.g. 'pointmaze-umaze-v0') or drop them."
    )
