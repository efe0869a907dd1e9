"""rl-baselines3-zoo integration: our algorithms, task envs, hyperparameter samplers and the offline experiment manager.

``python train.py ...`` is the zoo's own :func:`rl_zoo3.train.train` (its parser, its flow, its log layout
``logs/ALGO/ENV_N/``). This module plugs into it the documented way:

* :func:`register` adds ``combo`` / ``combo_pnf`` to ``rl_zoo3.ALGOS`` (the dict that ``train``, ``enjoy``,
  ``record_video`` and the experiment manager all read), their samplers to ``HYPERPARAMS_SAMPLER`` and
  converters to ``HYPERPARAMS_CONVERTER``, and registers every task name of :mod:`sb3_pnf.envs.registry`
  (``pointmaze-umaze-v0``, ``pen-human-v0``, ``hopper-medium-replay-v0``, ...) as a gymnasium id. Importing this
  module registers them, so ``--gym-packages sb3_pnf.zoo`` works with the zoo's own scripts too.
* :class:`OfflineExperimentManager` is the zoo's ``ExperimentManager`` with what offline training needs and
  nothing else changed: the ``dataset`` hyperparameter is resolved (generated on first use) before the model is
  built; hyperparameters are checked against the algorithm's signature; the evaluation callback also reports the
  normalised score; our yaml callbacks get the run folder and ``--eval-freq``; Ctrl-C and divergence are
  handled; the final normalised score is printed; Optuna gets a local storage by default, reachability checks,
  and an *offline* objective besides the zoo's online one.
* :func:`train` runs ``rl_zoo3.train.train()`` with that manager (``python -m sb3_pnf.zoo train ...`` or
  ``train.py``); :func:`main` also dispatches ``enjoy`` and ``record_video`` to the zoo's scripts.

Flags of ours, taken out of the command line before the zoo parses it:

* ``--objective {online,offline}``: what ``-optimize`` maximises (see :class:`OfflineTrialCallback`).
* ``--search-space {all,pnf,combo}``: which knobs the sampler tunes.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import inspect
import json
import os
import runpy
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, ClassVar

from sb3_pnf.combo.combo import COMBO
from sb3_pnf.common.errors import ConfigurationError, DatasetError, DivergenceError
from sb3_pnf.envs.registry import register_task_envs
from sb3_pnf.pnf.combo_pnf import COMBOPnF

#: Our algorithms, by zoo name.
ALGORITHMS: dict[str, type[COMBO]] = {"combo": COMBO, "combo_pnf": COMBOPnF}

#: The paper's PnF grid ("Experiments": n_steps, delta_max, f_aug).
PNF_N_STEPS = (1, 2, 4, 8)
PNF_DELTA_MAX = (1e-5, 5e-5, 1e-4, 5e-4, 1e-3, 5e-3, 1e-2, 5e-2, 1e-1, 0.5)
PNF_F_AUG = (0.5, 0.9, 1.0)
#: COMBO's grid (Yu et al. 2021, appendix): conservatism weight and rollout horizon.
COMBO_CQL_WEIGHT = (0.5, 1.0, 5.0)
COMBO_ROLLOUT_LENGTH = (1, 5)

SEARCH_SPACES = ("all", "pnf", "combo")
OBJECTIVES = ("online", "offline")

#: Task the no-argument ``train.py`` runs, and its quick configuration.
DEFAULT_TASK = "pointmaze-umaze-v0"
DEFAULT_ALGO = "combo_pnf"

#: Hyperparameters the zoo passes to the constructor itself (``seed`` comes from ``--seed`` ...).
_SET_BY_ZOO = {"env": "--env", "seed": "--seed", "verbose": "--verbose", "device": "--device", "tensorboard_log": "-tb"}
#: Hyperparameters of ours that the manager consumes (never passed to the constructor).
DATASET_KEYS = ("dataset_steps", "dataset_seed")


# ----------------------------------------------------------------------------------------------------------
# Registration
# ----------------------------------------------------------------------------------------------------------


def config_dir() -> Path:
    """Folder of the shipped ``zoo_configs`` (repository checkout, else ``./zoo_configs``)."""
    shipped = Path(__file__).resolve().parent.parent / "zoo_configs"
    return shipped if shipped.is_dir() else Path.cwd() / "zoo_configs"


def sample_combo_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """
    Zoo sampler for ``combo``: COMBO's grid, ``cql_weight`` in {0.5, 1, 5} and ``rollout_length`` in {1, 5}.

    :param trial: the Optuna trial
    :param n_actions: action size (unused)
    :param n_envs: number of envs (unused)
    :param additional_args: ``search_space`` ("all", "combo", "pnf") and ``hyperparams`` (the fixed ones)
    """
    if additional_args.get("search_space", "all") == "pnf":
        return {}
    return {
        "cql_weight": trial.suggest_categorical("cql_weight", list(COMBO_CQL_WEIGHT)),
        "rollout_length": trial.suggest_categorical("rollout_length", list(COMBO_ROLLOUT_LENGTH)),
    }


def sample_combo_pnf_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """
    Zoo sampler for ``combo_pnf``: the paper's grid (``n_steps``, ``delta_max``, ``f_aug``) and COMBO's.

    ``search_space="pnf"`` tunes only the PnF knobs on top of the config's COMBO settings (what the paper did),
    ``"combo"`` only COMBO's. With ``perturbation: random`` (PnF-Rand) ``n_steps`` is not sampled (one step).

    :param trial: the Optuna trial
    :param n_actions: action size (unused)
    :param n_envs: number of envs (unused)
    :param additional_args: ``search_space`` and ``hyperparams`` (the fixed ones)
    """
    space = additional_args.get("search_space", "all")
    params = sample_combo_params(trial, n_actions, n_envs, additional_args)
    if space == "combo":
        return params
    if additional_args.get("hyperparams", {}).get("perturbation", "qgrad") != "random":
        params["n_steps"] = trial.suggest_categorical("n_steps", list(PNF_N_STEPS))
    params["delta_max"] = trial.suggest_categorical("delta_max", list(PNF_DELTA_MAX))
    params["f_aug"] = trial.suggest_categorical("f_aug", list(PNF_F_AUG))
    return params


def convert_combo_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Sampled values are constructor arguments as they are (used by ``--trial-id`` to reload a trial)."""
    return dict(sampled_params)


def register(envs: bool = True) -> None:
    """
    Register ``combo`` and ``combo_pnf`` with rl-baselines3-zoo (``ALGOS``, samplers, converters).

    Idempotent. ``rl_zoo3.ALGOS`` is the one dict that ``rl_zoo3.train``, ``enjoy``, ``record_video`` and the
    experiment manager import, so every zoo entry point sees the algorithms.

    :param envs: also register the task names as gymnasium ids (:func:`register_task_envs`)
    """
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
    from rl_zoo3.utils import ALGOS

    ALGOS.update(ALGORITHMS)
    HYPERPARAMS_SAMPLER.update({"combo": sample_combo_params, "combo_pnf": sample_combo_pnf_params})
    HYPERPARAMS_CONVERTER.update({"combo": convert_combo_params, "combo_pnf": convert_combo_params})
    if envs:
        register_task_envs()


# ----------------------------------------------------------------------------------------------------------
# Datasets, hyperparameters, storages
# ----------------------------------------------------------------------------------------------------------


def resolve_dataset(dataset: Any, steps: int | None = None, seed: int = 0, verbose: int = 1) -> Any:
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
    """
    if not isinstance(dataset, (str, os.PathLike)):
        return dataset
    text = os.fspath(dataset)
    if Path(text).suffix.lower() in (".hdf5", ".h5", ".npz") or Path(text).exists():
        return text
    from sb3_pnf.envs.registry import TASKS, ensure_dataset, resolve_dataset_id

    if text in TASKS:
        return ensure_dataset(text, steps=steps, verbose=verbose, seed=seed)
    if steps is not None or seed != 0:
        raise ConfigurationError(
            f"dataset_steps / dataset_seed only apply to generated datasets, i.e. when `dataset` is a task name; "
            f"got dataset={text!r}. Use a task name (e.g. {DEFAULT_TASK!r}) or drop dataset_steps / dataset_seed."
        )
    return resolve_dataset_id(text, verbose=verbose)


def constructor_parameters(cls: type) -> set[str]:
    """Keyword arguments an algorithm class accepts, following ``**kwargs`` up its MRO (COMBOPnF -> COMBO -> ...)."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        params = inspect.signature(klass.__init__).parameters.values()
        names.update(p.name for p in params if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and p.name != "self")
        if not any(p.kind == p.VAR_KEYWORD for p in params):
            break
    names.discard("_init_setup_model")
    return names


def check_hyperparameters(algo: str, hyperparams: dict[str, Any], source: str = "the config") -> None:
    """
    Raise :class:`ConfigurationError` for hyperparameters the algorithm does not take, naming the closest ones.

    :param algo: zoo name (``combo``, ``combo_pnf``)
    :param hyperparams: what will be passed to the constructor
    :param source: where they come from, for the message
    """
    cls = ALGORITHMS[algo]
    valid = constructor_parameters(cls)
    problems = []
    for key in hyperparams:
        if key in _SET_BY_ZOO:
            problems.append(f"{key!r} is set by the zoo from {_SET_BY_ZOO[key]}: remove it from {source}")
        elif key not in valid:
            close = difflib.get_close_matches(key, sorted(valid), n=3)
            hint = f" (did you mean {', '.join(repr(c) for c in close)}?)" if close else ""
            if key in ("noise_type", "noise_std", "buffer_size", "learning_starts", "train_freq", "gradient_steps"):
                hint += " (COMBO is offline: it never steps the env, so online-exploration settings do not apply)"
            problems.append(f"{key!r} is not a parameter of {cls.__name__}{hint}")
    if problems:
        zoo_keys = "n_timesteps, policy, policy_kwargs, env_wrapper, callback, env_kwargs, monitor_kwargs"
        raise ConfigurationError(
            f"Bad hyperparameters for --algo {algo} ({source}):\n  - "
            + "\n  - ".join(problems)
            + f"\n{cls.__name__} takes: {', '.join(sorted(valid - set(_SET_BY_ZOO)))};"
            + f" the zoo also reads: {zoo_keys}; and the manager: dataset, {', '.join(DATASET_KEYS)}."
        )


def _redact(url: str) -> str:
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # a URL sqlalchemy cannot parse is reported as given, minus anything after '@'
        return url.split("@")[-1]


def check_rdb_storage(url: str, timeout: float = 10.0) -> None:
    """
    Connect once to an Optuna RDB storage URL (SQLite, PostgreSQL, MySQL) and raise a clear error if it fails.

    :param url: SQLAlchemy URL, e.g. ``postgresql://user:password@host:5432/optuna``
    :param timeout: connection timeout in seconds (PostgreSQL / MySQL)
    :raises ConfigurationError: saying what to change
    """
    import sqlalchemy

    local_hint = (
        "Or use a local storage: --storage logs/optuna.log (journal file, safe for several processes on one machine) "
        "or --storage logs/optuna.db (SQLite)."
    )
    connect_args: dict[str, Any] = {}
    if url.startswith(("postgresql", "mysql")):
        connect_args["connect_timeout"] = int(timeout)
    try:
        engine = sqlalchemy.create_engine(url, connect_args=connect_args)
    except ModuleNotFoundError as e:
        raise ConfigurationError(
            f"The database driver {e.name!r} for the Optuna storage {_redact(url)} is not installed: install it "
            "(PostgreSQL: `pip install 'psycopg[binary]'` for postgresql:// URLs, or psycopg2-binary with "
            "postgresql+psycopg2://; MySQL: `pip install pymysql` with mysql+pymysql://). "
            f"{local_hint}"
        ) from e
    except Exception as e:
        raise ConfigurationError(
            f"Invalid Optuna storage URL {_redact(url)}: {e}. Use dialect+driver://user:password@host:port/database "
            f"(e.g. postgresql://user:password@db-host:5432/optuna). {local_hint}"
        ) from e
    try:
        with engine.connect():
            pass
    except Exception as e:
        reason = str(getattr(e, "orig", e)).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        what = (
            "Check that its folder exists and is writable."
            if url.startswith("sqlite")
            else "Check the host, port, user, password, that the database exists and that this machine may connect to it."
        )
        raise ConfigurationError(f"Cannot reach the Optuna storage {_redact(url)}: {reason}. {what} {local_hint}") from e
    finally:
        engine.dispose()


def resolve_storage(storage: str | None, log_folder: str, algo: str, check: bool = True) -> str:
    """
    The Optuna storage the zoo should use.

    * None: a journal file ``LOG_FOLDER/ALGO/optuna.log`` (local, resumable, several processes may share it);
    * ``*.log``: a journal file (the zoo's convention);
    * ``*.db`` / ``*.sqlite`` / ``*.sqlite3`` or ``sqlite:///...``: SQLite;
    * any other SQLAlchemy URL (``postgresql://...``, ``mysql+pymysql://...``): an RDB shared by several machines,
      checked to be reachable.

    :param storage: the ``--storage`` argument
    :param log_folder: the ``-f`` argument
    :param algo: the algorithm
    :param check: connect once to RDB storages to fail early with a clear message
    """
    if storage is None:
        path = Path(log_folder, algo, "optuna.log")
        path.parent.mkdir(parents=True, exist_ok=True)
        return str(path)
    if "://" not in storage:
        path = Path(storage)
        if path.suffix == ".log":
            path.parent.mkdir(parents=True, exist_ok=True)
            return storage
        if path.suffix in (".db", ".sqlite", ".sqlite3"):
            path.parent.mkdir(parents=True, exist_ok=True)
            url = f"sqlite:///{path.resolve()}"
            if check:
                check_rdb_storage(url)
            return url
        raise ConfigurationError(
            f"--storage {storage!r} is neither a file nor a URL Optuna knows: use a journal file (logs/optuna.log), an "
            "SQLite file (logs/optuna.db or sqlite:///logs/optuna.db) or an RDB URL (postgresql://user:password@host/db)."
        )
    if storage.startswith("sqlite:///"):
        db_path = storage[len("sqlite:///") :]
        if db_path and db_path != ":memory:":
            with contextlib.suppress(OSError):
                Path(db_path).parent.mkdir(parents=True, exist_ok=True)
    if check:
        check_rdb_storage(storage)
    return storage


# ----------------------------------------------------------------------------------------------------------
# The experiment manager
# ----------------------------------------------------------------------------------------------------------


def _base_manager() -> type:
    from rl_zoo3.exp_manager import ExperimentManager

    return ExperimentManager


class OfflineExperimentManager(_base_manager()):  # type: ignore[misc]
    """
    rl-baselines3-zoo's ``ExperimentManager`` for offline algorithms (and unchanged for the zoo's own ones).

    Differences, all for ``combo`` / ``combo_pnf`` unless said otherwise:

    * ``dataset`` (and ``dataset_steps``, ``dataset_seed``) are resolved with :func:`resolve_dataset` before the
      model is built, so the dataset is generated once (not once per Optuna trial);
    * unknown hyperparameters, ``normalize`` and ``frame_stack`` (the dataset is neither) raise a
      :class:`ConfigurationError` naming what to change; a missing config entry too;
    * the evaluation callback is :class:`sb3_pnf.callbacks.NormalizedScoreEvalCallback` (the zoo's
      ``EvalCallback`` plus the normalised score) for every algorithm;
    * our yaml ``callback:`` entries get the run folder (``log_path``) and ``--eval-freq`` when they leave them unset;
    * Ctrl-C at any point of ``learn`` (dataset fitting included) still saves the model; the final model is
      evaluated and its normalised score printed and written to ``final_evaluation.json``;
    * Optuna: local journal storage by default, RDB URLs checked, default study name ``ALGO-ENV``, the offline
      objective (``objective_kind = "offline"``), diverging trials pruned instead of ending the study.
    """

    objective_kind: ClassVar[str] = "online"
    search_space: ClassVar[str] = "all"

    def __init__(self, args: argparse.Namespace, algo: str, env_id: str, log_folder: str, *rest: Any, **kwargs: Any):
        super().__init__(args, algo, env_id, log_folder, *rest, **kwargs)
        self._interrupted = False
        self._is_ours = algo in ALGORITHMS
        if self._is_ours and self.config.endswith(f"hyperparams/{algo}.yml"):
            # The zoo looks in its own package folder; ours ship in zoo_configs/.
            self.config = str(config_dir() / f"{algo}.yml")
        if self.optimize_hyperparameters or self.trial_id is not None:
            self.storage = resolve_storage(self.storage, log_folder, algo)
            if self.study_name is None:
                self.study_name = f"{algo}-{env_id}"
            args.storage, args.study_name = self.storage, self.study_name

    # ----------------------------------------------------------------- hyperparameters
    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        if self.config.endswith((".yml", ".yaml")):
            if not os.path.isfile(self.config):
                raise ConfigurationError(
                    f"Config file {self.config!r} not found. Pass an existing yaml with -conf FILE "
                    f"(shipped: {', '.join(str(p) for p in sorted(config_dir().glob('*.yml')))})."
                )
            import yaml

            with open(self.config) as f:
                entries = yaml.safe_load(f) or {}
            env = self.env_name.gym_id
            if env not in entries and "default" not in entries:
                close = difflib.get_close_matches(env, list(entries), n=3)
                hint = f" Close entries: {', '.join(close)}." if close else ""
                raise ConfigurationError(
                    f"No hyperparameters for --env {env} in {self.config}.{hint} Add an entry `{env}:` to that file "
                    f"(copy the one of a similar task and set its `dataset:`), or pass another file with -conf FILE. "
                    f"Entries: {', '.join(k for k in entries if not str(k).startswith('x-'))}."
                )
        return super().read_hyperparameters()

    def _preprocess_hyperparams(self, hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any, list, Any]:
        if self._is_ours:
            source = self._source_of
            if hyperparams.get("normalize"):
                raise ConfigurationError(
                    f"normalize: {hyperparams['normalize']!r} ({source('normalize')}) would wrap the env in VecNormalize, "
                    "but the dataset is not normalised: offline policies must see observations as the dataset stores them. "
                    "Remove `normalize`."
                )
            if hyperparams.get("frame_stack"):
                raise ConfigurationError(
                    f"frame_stack ({source('frame_stack')}) stacks env observations, but the dataset's are not stacked. "
                    "Remove `frame_stack`."
                )
            if isinstance(hyperparams.get("dynamics_kwargs"), str):
                hyperparams["dynamics_kwargs"] = eval(hyperparams["dynamics_kwargs"])
        hyperparams, env_wrapper, callbacks, vec_env_wrapper = super()._preprocess_hyperparams(hyperparams)
        if self._is_ours:
            dataset_options = {key: hyperparams.pop(key) for key in DATASET_KEYS if key in hyperparams}
            check_hyperparameters(self.algo, hyperparams, source=self._describe_source(hyperparams))
            if "dataset" not in hyperparams:
                from sb3_pnf.envs.registry import TASKS

                if self.env_name.gym_id not in TASKS:
                    raise ConfigurationError(
                        f"No `dataset:` for --env {self.env_name.gym_id} in {self.config}. Add `dataset: TASK` (generated on "
                        "first use), a Minari dataset id or a .hdf5 / .npz path, or pass -params dataset:\"'...'\"."
                    )
                hyperparams["dataset"] = self.env_name.gym_id
                print(f"No `dataset:` given: using the task's dataset {self.env_name.gym_id!r}.")
            hyperparams["dataset"] = resolve_dataset(
                hyperparams["dataset"],
                steps=dataset_options.get("dataset_steps"),
                seed=int(dataset_options.get("dataset_seed", 0)),
                verbose=self.verbose,
            )
        self._configure_our_callbacks(callbacks)
        return hyperparams, env_wrapper, callbacks, vec_env_wrapper

    def _source_of(self, key: str) -> str:
        if self.custom_hyperparams and key in self.custom_hyperparams:
            return "-params"
        return f"{self.config} [{self.env_name.gym_id}]"

    def _describe_source(self, hyperparams: dict[str, Any]) -> str:
        sources = {self._source_of(k) for k in hyperparams}
        return " / ".join(sorted(sources)) or self.config

    def _configure_our_callbacks(self, callbacks: list) -> None:
        from sb3_pnf.callbacks import RunFolderMixin

        for callback in callbacks:
            if isinstance(callback, RunFolderMixin):
                callback.configure_run(
                    log_path=self.save_path if not self.optimize_hyperparameters else None,
                    eval_freq=self.eval_freq if self.eval_freq > 0 else None,
                )

    # ----------------------------------------------------------------- callbacks
    def create_callbacks(self) -> None:
        from stable_baselines3.common.callbacks import ProgressBarCallback

        from sb3_pnf.callbacks import NormalizedScoreEvalCallback
        from sb3_pnf.common.checkpoint import AtomicCheckpointCallback

        if self.show_progress:
            self.callbacks.append(ProgressBarCallback())
        if self.save_freq > 0:
            self.save_freq = max(self.save_freq // self.n_envs, 1)
            # The zoo's file names and keep-everything policy, but self-verifying checkpoints with RNG states and the
            # rollout buffer, so that `-i logs/.../rl_model_N_steps.zip` continues the run exactly.
            self.callbacks.append(
                AtomicCheckpointCallback(
                    save_freq=self.save_freq, save_path=self.save_path, name_prefix="rl_model", keep_last=None, verbose=1
                )
            )
        if self.eval_freq > 0 and not self.optimize_hyperparameters:
            from rl_zoo3.callbacks import SaveVecNormalizeCallback

            self.eval_freq = max(self.eval_freq // self.n_envs, 1)
            if self.verbose > 0:
                print("Creating test environment")
            self.callbacks.append(
                NormalizedScoreEvalCallback(
                    self.create_envs(self.n_eval_envs, eval_env=True),
                    callback_on_new_best=SaveVecNormalizeCallback(save_freq=1, save_path=self.params_path),
                    best_model_save_path=self.save_path,
                    n_eval_episodes=self.n_eval_episodes,
                    log_path=self.save_path,
                    eval_freq=self.eval_freq,
                    deterministic=self.deterministic_eval,
                    task=self.env_name.gym_id,
                )
            )

    # ----------------------------------------------------------------- training
    def learn(self, model: Any) -> None:
        kwargs: dict[str, Any] = {}
        if self.log_interval > -1:
            kwargs = {"log_interval": self.log_interval}
        elif self.log_interval < -1:
            kwargs = {"log_interval": None}
        if len(self.callbacks) > 0:
            kwargs["callback"] = self.callbacks
        try:
            model.learn(self.n_timesteps, **kwargs)
        except KeyboardInterrupt:
            self._interrupted = True
            print(f"\nInterrupted at step {model.num_timesteps}: saving what there is.")
        except DivergenceError:
            self._interrupted = True
            # Nothing is written: the weights may already hold NaN. Checkpoints saved before stay as they were.
            print(
                f"Training diverged at step {model.num_timesteps}; the checkpoints in {self.save_path} are the last good ones."
            )
            raise
        finally:
            for callback in self.callbacks:
                # Close progress bars even when training stopped before they started (Ctrl-C while fitting).
                if type(callback).__name__ == "ProgressBarCallback" and hasattr(callback, "pbar"):
                    with contextlib.suppress(Exception):
                        callback.pbar.refresh()
                        callback.pbar.close()
            with contextlib.suppress(EOFError, AttributeError):
                model.env.close()
        if not self._interrupted and model.num_timesteps < self.n_timesteps:
            self._interrupted = True  # a callback stopped training early

    def save_trained_model(self, model: Any) -> None:
        super().save_trained_model(model)
        if self._interrupted:
            print(
                f"Training stopped early at step {model.num_timesteps}; model and evaluations so far are in {self.save_path}."
            )
            return
        if self.n_eval_episodes > 0:
            self.final_evaluation(model)

    def final_evaluation(self, model: Any) -> dict[str, Any]:
        """Evaluate the final model, print its normalised score (mean ± s.e.) and write ``final_evaluation.json``."""
        from sb3_pnf.callbacks import evaluate_normalized

        env = self.create_envs(self.n_eval_envs, eval_env=True)
        try:
            result = evaluate_normalized(
                model,
                env,
                n_eval_episodes=self.n_eval_episodes,
                deterministic=self.deterministic_eval,
                task=self.env_name.gym_id,
            )
        finally:
            env.close()
        result["timesteps"] = int(model.num_timesteps)
        with open(os.path.join(self.save_path, "final_evaluation.json"), "w") as f:
            json.dump(result, f, indent=2)
        score = result.get("normalized_score_mean")
        if score is not None:
            print(
                f"Final normalised score of {self.env_name} after {model.num_timesteps} steps: {score:.1f} ± "
                f"{result['normalized_score_stderr']:.1f} (s.e., {result['n_episodes']} episodes; "
                f"return {result['return_mean']:.1f})"
            )
        else:
            print(f"Final mean return of {self.env_name}: {result['return_mean']:.2f} ({result['n_episodes']} episodes)")
        return result

    # ----------------------------------------------------------------- optimisation
    def objective(self, trial: Any) -> float:
        """
        One Optuna trial: sample, train, score. ``online`` maximises the evaluation return as the zoo does;
        ``offline`` needs no environment interaction (see :class:`sb3_pnf.callbacks.OfflineTrialCallback`).
        """
        import optuna
        from rl_zoo3.callbacks import TrialEvalCallback
        from rl_zoo3.hyperparams_opt import HYPERPARAMS_SAMPLER
        from rl_zoo3.utils import ALGOS, get_callback_list

        from sb3_pnf.callbacks import OfflineTrialCallback

        kwargs = self._hyperparams.copy()
        additional_args = {
            "using_her_replay_buffer": False,
            "her_kwargs": {},
            "search_space": self.search_space,
            "hyperparams": dict(kwargs),
        }
        sampled = HYPERPARAMS_SAMPLER[self.algo](trial, self.n_actions, self.n_envs, additional_args)
        kwargs.update(sampled)
        trial_verbosity = self.verbose if self.verbose >= 2 else 0
        env = self.create_envs(self.n_envs, no_log=True)
        model = ALGOS[self.algo](
            env=env, tensorboard_log=None, seed=None, verbose=trial_verbosity, device=self.device, **kwargs
        )
        eval_freq = max(int(self.n_timesteps / self.n_evaluations) // self.n_envs, 1)
        callbacks = get_callback_list({"callback": self.specified_callbacks})
        self._configure_our_callbacks(callbacks)
        eval_env = None
        if self.objective_kind == "offline":
            eval_callback: Any = OfflineTrialCallback(trial, eval_freq=eval_freq)
        else:
            eval_env = self.create_envs(n_envs=self.n_eval_envs, eval_env=True)
            path = None
            if self.optimization_log_path is not None:
                path = os.path.join(self.optimization_log_path, f"trial_{trial.number!s}")
            eval_callback = TrialEvalCallback(
                eval_env,
                trial,
                best_model_save_path=path,
                log_path=path,
                n_eval_episodes=self.n_eval_episodes,
                eval_freq=eval_freq,
                deterministic=self.deterministic_eval,
            )
        callbacks.append(eval_callback)
        try:
            model.learn(self.n_timesteps, callback=callbacks)
        except (AssertionError, ValueError, DivergenceError) as e:
            # Some sampled settings diverge (NaN) or are invalid: prune them, as the zoo does, and go on.
            print(f"Trial {trial.number} pruned: {e}\nSampled hyperparameters: {sampled}")
            raise optuna.exceptions.TrialPruned() from e
        finally:
            with contextlib.suppress(Exception):
                model.env.close()
            if eval_env is not None:
                eval_env.close()
        if eval_callback.is_pruned:
            raise optuna.exceptions.TrialPruned()
        if self.objective_kind == "offline":
            return eval_callback.objective_value()
        return eval_callback.last_mean_reward

    def hyperparameters_optimization(self) -> None:
        print(f"Optuna storage: {_redact(self.storage)} | study: {self.study_name} | objective: {self.objective_kind}")
        try:
            super().hyperparameters_optimization()
        except ImportError as e:  # the zoo's csv report needs pandas; the study itself is complete in the storage
            if "pandas" not in str(e):
                raise
            self._write_report_without_pandas()

    def _write_report_without_pandas(self) -> None:
        import csv
        import time

        import optuna

        storage: Any = self.storage
        if storage.endswith(".log"):
            storage = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
        study = optuna.load_study(study_name=self.study_name, storage=storage)
        name = (
            f"report_{self.env_name}_{self.n_trials}-trials-{self.n_timesteps}-{self.sampler}-{self.pruner}_{int(time.time())}"
        )
        path = os.path.join(self.log_folder, self.algo, f"{name}.csv")
        params = sorted({k for t in study.trials for k in t.params})
        with open(path, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["number", "value", "state", *params])
            for t in study.trials:
                writer.writerow([t.number, t.value, t.state.name, *(t.params.get(k) for k in params)])
        print(f"Report written to {path} (install pandas for the zoo's own report).")


# ----------------------------------------------------------------------------------------------------------
# Entry points
# ----------------------------------------------------------------------------------------------------------

_OUR_FLAGS = argparse.ArgumentParser(add_help=False)
_OUR_FLAGS.add_argument("--objective", choices=OBJECTIVES, default="online")
_OUR_FLAGS.add_argument("--search-space", choices=SEARCH_SPACES, default="all")


def quickstart_argv() -> list[str]:
    """Arguments of the no-argument run: a small PointMaze UMaze run, end to end in a few minutes on 2 CPU cores."""
    return [
        "--algo",
        DEFAULT_ALGO,
        "--env",
        DEFAULT_TASK,
        "-conf",
        str(config_dir() / "quickstart.yml"),
        "--eval-freq",
        "2500",
        "--eval-episodes",
        "5",
        "--num-threads",
        "1",
        "-P",
    ]


def _has_flag(argv: Sequence[str], *names: str) -> bool:
    return any(arg in names or any(arg.startswith(f"{n}=") for n in names) for arg in argv)


def prepare_argv(argv: Sequence[str]) -> list[str]:
    """
    The zoo's command line with our defaults: no arguments runs :func:`quickstart_argv`; otherwise ``--algo``
    defaults to ``combo_pnf``, ``--env`` to ``pointmaze-umaze-v0`` and ``-conf`` to ``zoo_configs/ALGO.yml``
    for our algorithms. Everything else is the zoo's.
    """
    argv = list(argv)
    if not argv:
        return quickstart_argv()
    if not _has_flag(argv, "--algo"):
        argv = ["--algo", DEFAULT_ALGO, *argv]
    if not _has_flag(argv, "--env"):
        argv = ["--env", DEFAULT_TASK, *argv]
    algo = (
        argv[argv.index("--algo") + 1]
        if "--algo" in argv
        else next(a.split("=", 1)[1] for a in argv if a.startswith("--algo="))
    )
    if algo in ALGORITHMS and not _has_flag(argv, "-conf", "--conf-file"):
        argv += ["-conf", str(config_dir() / f"{algo}.yml")]
    return argv


@contextlib.contextmanager
def _patched_argv(argv: Sequence[str]) -> Iterator[None]:
    saved = sys.argv
    sys.argv = [saved[0] if saved else "train.py", *argv]
    try:
        yield
    finally:
        sys.argv = saved


@contextlib.contextmanager
def _zoo_manager(manager: type) -> Iterator[None]:
    import rl_zoo3.train as zoo_train

    saved = zoo_train.ExperimentManager
    zoo_train.ExperimentManager = manager
    try:
        yield
    finally:
        zoo_train.ExperimentManager = saved


def train(argv: Sequence[str] | None = None) -> None:
    """
    ``rl_zoo3.train.train()`` with our algorithms, task envs and :class:`OfflineExperimentManager`.

    :param argv: the command line without the program name (default ``sys.argv[1:]``); see :func:`prepare_argv`
    """
    raw = list(sys.argv[1:] if argv is None else argv)
    ours, rest = _OUR_FLAGS.parse_known_args(raw)
    zoo_argv = prepare_argv(rest)
    if not raw:
        print("No arguments: running the quick start, i.e.\n  python train.py " + " ".join(zoo_argv))
    register()
    import rl_zoo3.train as zoo_train

    manager = type(
        "OfflineExperimentManager",
        (OfflineExperimentManager,),
        {"objective_kind": ours.objective, "search_space": ours.search_space},
    )
    with _patched_argv(zoo_argv), _zoo_manager(manager), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*reward functions were updated.*")
        zoo_train.train()


def _import_enjoy() -> Any:
    """``rl_zoo3.enjoy.enjoy``; without ``requests`` (only the Hugging Face download needs it) a stub stands in."""
    try:
        from rl_zoo3.enjoy import enjoy
    except ModuleNotFoundError as e:
        if e.name != "requests":
            raise
        import types

        stub = types.ModuleType("rl_zoo3.load_from_hub")

        def download_from_hub(*args: Any, **kwargs: Any) -> None:
            raise RuntimeError(
                "Downloading pretrained agents needs the `requests` package and network access; pass -f LOG_FOLDER "
                "with your own runs instead."
            )

        stub.download_from_hub = download_from_hub  # type: ignore[attr-defined]
        sys.modules["rl_zoo3.load_from_hub"] = stub
        from rl_zoo3.enjoy import enjoy
    return enjoy


def _run_zoo_script(module: str, argv: Sequence[str]) -> None:
    register()
    with _patched_argv(argv):
        if module == "rl_zoo3.enjoy":
            _import_enjoy()()
        else:
            runpy.run_module(module, run_name="__main__", alter_sys=True)


def cli(argv: Sequence[str] | None = None) -> None:
    """:func:`train` for the command line: configuration, dataset and divergence errors are printed without a traceback."""
    try:
        train(argv)
    except (ConfigurationError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except DivergenceError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_pnf.zoo {train,enjoy,record_video} ARGS``: the zoo's scripts with our algorithms registered.

    :param argv: the command line without the program name
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    scripts = {"train": None, "enjoy": "rl_zoo3.enjoy", "record_video": "rl_zoo3.record_video"}
    if not argv or argv[0] not in scripts:
        raise SystemExit(f"usage: python -m sb3_pnf.zoo {{{','.join(scripts)}}} [zoo arguments]")
    script, rest = argv[0], argv[1:]
    if script == "train":
        cli(rest)
    else:
        _run_zoo_script(scripts[script], rest)  # type: ignore[arg-type]


# Importing the module registers the algorithms and the task ids (``--gym-packages sb3_pnf.zoo``).
register()

__all__ = [
    "ALGORITHMS",
    "COMBO_CQL_WEIGHT",
    "COMBO_ROLLOUT_LENGTH",
    "PNF_DELTA_MAX",
    "PNF_F_AUG",
    "PNF_N_STEPS",
    "OfflineExperimentManager",
    "check_hyperparameters",
    "check_rdb_storage",
    "cli",
    "constructor_parameters",
    "main",
    "prepare_argv",
    "register",
    "register_task_envs",
    "resolve_dataset",
    "resolve_storage",
    "sample_combo_params",
    "sample_combo_pnf_params",
    "train",
]

if __name__ == "__main__":
    main()
