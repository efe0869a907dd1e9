"""Evaluation and diagnostics callbacks for offline training (Python and the zoo's yaml ``callback:`` key).

* :class:`NormalizedScoreEvalCallback` — SB3's ``EvalCallback`` (``evaluations.npz``, ``best_model.zip``) that also
  reports D4RL's normalised score, mean ± standard error over the episodes, and saves it to
  ``normalized_scores.npz`` next to ``evaluations.npz``.
* :class:`DatasetQCallback` — the paper's main offline diagnostic: the average dataset Q-value
  ``E_{(s,a)~D} Q(s, a)`` on a fixed sample of dataset pairs (``dataset_q.npz``).
* :class:`DynamicsDiagnosticsCallback` — the dynamics ensemble on rollout states: uncertainty quantiles, the share
  of rollout states below / inside / above PnF's filter band (the paper's low / mid / high categories) and, where
  the simulator state can be set from an observation (mazes, hopper, walker2d, halfcheetah), the true one-step
  model error (``dynamics_diagnostics.npz``, raw samples for the uncertainty-vs-error plot).
* :class:`OfflineTrialCallback` — the offline Optuna objective (no environment interaction).

In yaml (``zoo_configs/*.yml``) the diagnostics take no required argument: run from ``train.py`` they save into the
run folder and follow ``--eval-freq`` unless ``log_path`` / ``eval_freq`` are given::

    callback:
      - sb3_pnf.training.callbacks.DatasetQCallback
      - sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback:
          n_states: 2000
"""

from __future__ import annotations

import contextlib
import math
import os
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_pnf.common.io import atomic_path
from sb3_pnf.common.stats import mean_stderr, spearman
from sb3_pnf.envs.simulator import SimulatorDynamics, supports_true_dynamics
from sb3_pnf.pnf.augment import perturbation_candidates
from sb3_pnf.training.evaluation import (
    ScoreCollector,
    env_id,
    make_eval_env,
    q_values,
    task_of,
    task_or_none,
    true_model_error,
)

#: Evaluation period of our callbacks when neither ``eval_freq`` nor the zoo's ``--eval-freq`` sets one.
DEFAULT_EVAL_FREQ = 10_000


def save_npz(folder: str | os.PathLike, filename: str, **arrays: Any) -> None:
    """Write ``folder/filename`` with ``numpy.savez`` atomically: a Ctrl-C mid-write never leaves a truncated file."""
    with atomic_path(os.path.join(folder, filename), suffix=".npz") as tmp:
        np.savez(tmp, **arrays)


def records_up_to(folder: str | os.PathLike | None, filename: str, step: int) -> dict[str, np.ndarray] | None:
    """
    The rows of ``folder/filename`` (a per-evaluation ``.npz`` with ``timesteps``) recorded at or before ``step``.

    A run resumed from a checkpoint in its own run folder (``train.py -i CHECKPOINT --continue-run``) continues its
    records from there: evaluations made after the checkpoint, by the interrupted process, are dropped because the
    resumed run makes them again. Arrays without one row per evaluation are returned as they are.

    :return: None when there is nothing to continue (no folder or file, or ``step`` is 0)
    """
    path = os.path.join(folder, filename) if folder is not None else None
    if path is None or step <= 0 or not os.path.isfile(path):
        return None
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    timesteps = np.asarray(arrays.get("timesteps", []))
    keep = timesteps <= step
    n = len(timesteps)
    return {k: v[keep] if v.ndim >= 1 and len(v) == n else v for k, v in arrays.items()}


def align_with_model_steps(callback: BaseCallback) -> None:
    """
    Count a callback's calls from the model's step counter, so that a resumed run (``num_timesteps`` > 0 at the
    start of ``learn``) evaluates at the same steps as an uninterrupted one: offline ``learn`` calls ``on_step``
    once per gradient step.
    """
    callback.n_calls = int(callback.model.num_timesteps)


class RunFolderMixin:
    """
    Callbacks that save into a run folder and evaluate periodically. The zoo integration
    (:class:`sb3_pnf.zoo.manager.OfflineExperimentManager`) fills in what the yaml left unset.
    """

    log_path: str | None
    eval_freq: int | None

    def configure_run(self, log_path: str | None, eval_freq: int | None) -> None:
        """Set ``log_path`` and ``eval_freq`` where the user did not."""
        if self.log_path is None and log_path is not None:
            self.log_path = log_path
        if self.eval_freq is None and eval_freq is not None:
            self.eval_freq = eval_freq

    def _period(self) -> int:
        return int(self.eval_freq) if self.eval_freq is not None else DEFAULT_EVAL_FREQ

    def _save(self, filename: str, **arrays: Any) -> None:
        if self.log_path is not None:
            save_npz(self.log_path, filename, **arrays)

    def _earlier_records(self, filename: str) -> dict[str, np.ndarray] | None:
        """What an earlier part of this run recorded up to the model's step (see :func:`records_up_to`)."""
        align_with_model_steps(self)  # type: ignore[arg-type]
        return records_up_to(self.log_path, filename, int(self.model.num_timesteps))  # type: ignore[attr-defined]


class NormalizedScoreEvalCallback(EvalCallback):
    """
    ``EvalCallback`` that also reports the D4RL normalised score (``100 · (R − ref_min) / (ref_max − ref_min)``).

    Everything of SB3's ``EvalCallback`` is kept (``evaluations.npz``, ``best_model.zip``, ``eval/mean_reward``,
    success rate). In addition, after each evaluation: ``eval/normalized_score`` and
    ``eval/normalized_score_stderr`` (standard error over the episodes) are logged with the same dump, printed with
    ``verbose >= 1``, and ``normalized_scores.npz`` (``timesteps``, ``scores`` (n_evals, n_episodes), ``mean``,
    ``stderr``) is written next to ``evaluations.npz``.

    Scores come from ``info["normalized_score"]`` of the task envs of :mod:`sb3_pnf.envs` (``make_env`` or the
    registered task ids), else from the task's reference scores.

    :param eval_env: the evaluation env (``gym.Env``, ``VecEnv``, or a task name / gymnasium id)
    :param task: task name for the reference scores (default: from the env)
    :param kwargs: everything ``EvalCallback`` takes (``eval_freq``, ``n_eval_episodes``, ``log_path``, ...)
    """

    def __init__(self, eval_env: Any, task: str | None = None, **kwargs: Any) -> None:
        eval_env = make_eval_env(eval_env)
        super().__init__(eval_env, **kwargs)
        self.task_name = task
        self._task = task_or_none(task) if task is not None else task_of(eval_env, None)
        self._collector = ScoreCollector(self._task)
        self.log_folder = kwargs.get("log_path")
        self.score_timesteps: list[int] = []
        self.scores: list[list[float]] = []
        self.last_normalized_score = float("nan")
        self.last_normalized_stderr = float("nan")
        # SB3 writes evaluations.npz with a plain np.savez, which an interrupt (Ctrl-C, SIGTERM) can cut in half
        # while the run's summary is about to read it: SB3 writes a scratch file instead and this callback publishes
        # evaluations.npz atomically from SB3's lists (see _publish_evaluations)
        self.evaluations_path: str | None = None
        if self.log_path is not None:
            self.evaluations_path = self.log_path + ".npz"
            self.log_path = os.path.join(os.path.dirname(self.log_path), ".evaluations.scratch")

    def _init_callback(self) -> None:
        super()._init_callback()
        align_with_model_steps(self)
        step = int(self.model.num_timesteps)
        # A run continued in its own folder: SB3's lists and ours go on from the checkpoint's step.
        earlier = records_up_to(self.log_folder, "evaluations.npz", step)
        if earlier is not None and len(earlier["timesteps"]):
            self.evaluations_timesteps = [int(t) for t in earlier["timesteps"]]
            self.evaluations_results = [list(r) for r in earlier["results"]]
            self.evaluations_length = [list(r) for r in earlier["ep_lengths"]]
            if "successes" in earlier:
                self.evaluations_successes = [list(r) for r in earlier["successes"]]
            self.best_mean_reward = float(max(np.mean(r) for r in self.evaluations_results))
        scores = records_up_to(self.log_folder, "normalized_scores.npz", step)
        if scores is not None and len(scores["timesteps"]):
            self.score_timesteps = [int(t) for t in scores["timesteps"]]
            self.scores = [[float(v) for v in row if np.isfinite(v)] for row in scores["scores"]]

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        self._collector(locals_, globals_)
        # Record with the evaluation's own dump (EvalCallback dumps right after evaluate_policy returns).
        if locals_.get("done") and len(self._collector.scores) == self.n_eval_episodes:
            mean, se = mean_stderr(self._collector.scores)
            self.last_normalized_score, self.last_normalized_stderr = mean, se
            self.logger.record("eval/normalized_score", mean)
            self.logger.record("eval/normalized_score_stderr", se)

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        if evaluating:
            self._collector.scores, self._collector.returns = [], []
        recorded = len(self.evaluations_timesteps)
        try:
            continue_training = super()._on_step()
        finally:  # also when interrupted after SB3 recorded the evaluation (its lists are complete by then)
            if len(self.evaluations_timesteps) > recorded:
                self._publish_evaluations()
        if evaluating and self._collector.scores:
            self.score_timesteps.append(self.num_timesteps)
            self.scores.append(list(self._collector.scores))
            if self.verbose >= 1:
                print(f"Normalized score: {self.last_normalized_score:.2f} +/- {self.last_normalized_stderr:.2f} (s.e.)")
            if self.log_folder is not None:
                width = max(len(s) for s in self.scores)
                table = np.full((len(self.scores), width), np.nan)
                for i, row in enumerate(self.scores):
                    table[i, : len(row)] = row
                stats = np.array([mean_stderr(row) for row in self.scores])
                save_npz(
                    self.log_folder,
                    "normalized_scores.npz",
                    timesteps=np.array(self.score_timesteps),
                    scores=table,
                    mean=stats[:, 0],
                    stderr=stats[:, 1],
                )
        return continue_training

    def _publish_evaluations(self) -> None:
        """Write ``evaluations.npz`` (SB3's layout) atomically from SB3's lists and drop SB3's scratch copy."""
        if self.evaluations_path is None:
            return
        successes = {"successes": self.evaluations_successes} if self.evaluations_successes else {}
        folder, name = os.path.split(self.evaluations_path)
        save_npz(
            folder,
            name,
            timesteps=self.evaluations_timesteps,
            results=self.evaluations_results,
            ep_lengths=self.evaluations_length,
            **successes,
        )
        if self.log_path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.log_path + ".npz")


def _dataset_of(model: Any) -> Any:
    dataset = getattr(model, "dataset", None)
    if dataset is None:
        raise ValueError(
            f"{type(model).__name__} has no dataset: the offline diagnostics need an offline algorithm "
            "(sb3_pnf.COMBO / COMBOPnF) whose dataset is set (dataset=... or set_dataset())."
        )
    return dataset


#: Widening of the admissible dataset-Q range, as a fraction of its width (the offline objective's default).
ADMISSIBLE_Q_SLACK = 0.1


def admissible_q_range(
    reward_min: float, reward_max: float, gamma: float, slack: float = ADMISSIBLE_Q_SLACK
) -> tuple[float, float]:
    """
    The values a discounted return can take on data with rewards in ``[reward_min, reward_max]``:
    ``[min(0, r_min) / (1 − γ), max(0, r_max) / (1 − γ)]``, widened by ``slack`` of its width on each side. An
    average dataset Q-value outside it means divergence (over-estimation) or a collapsed critic (over-penalisation):
    the run does not learn, whatever its Q-value (Kumar et al. 2021's offline workflow). The width is at least 1, so
    that data whose rewards are all equal (all 0, say) still leaves a critic room for the CQL term's small shift.

    :param reward_min: smallest dataset reward
    :param reward_max: largest dataset reward
    :param gamma: discount factor
    :param slack: widening, as a fraction of the width
    """
    horizon = 1.0 / max(1.0 - gamma, 1e-6)
    low, high = min(0.0, reward_min) * horizon, max(0.0, reward_max) * horizon
    width = max(high - low, 1.0)
    return low - slack * width, high + slack * width


class DatasetQCallback(RunFolderMixin, BaseCallback):
    """
    Average dataset Q-value ``E_{(s,a)~D} Q(s, a)`` on a fixed sample of dataset pairs.

    Every ``eval_freq`` gradient steps (and at the end of training) logs ``eval/dataset_q`` (mean over the sample
    and the critics — the quantity of the paper's Figure 3 and of COMBO's offline tuning workflow),
    ``eval/dataset_q_min`` (mean of the critics' minimum), ``eval/dataset_q_std`` (spread over the sample) and
    ``eval/dataset_q_pi`` (the mean of ``min_i Q_i(s, π(s))``, π deterministic), and saves them to ``dataset_q.npz``
    in ``log_path``, with ``q_bounds``: the range of values a discounted return can take on this data (see
    :func:`admissible_q_range`), which the offline selection rule of a study reads.

    :param eval_freq: gradient steps between evaluations (None: the zoo's ``--eval-freq``, else 10 000)
    :param n_samples: dataset pairs in the fixed sample (all of them if the dataset is smaller)
    :param seed: seed of the sample
    :param log_path: folder for ``dataset_q.npz`` (None: only logged, unless run from ``train.py``)
    :param verbose: 1 prints each value
    """

    def __init__(
        self,
        eval_freq: int | None = None,
        n_samples: int = 10_000,
        seed: int = 0,
        log_path: str | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if eval_freq is not None and eval_freq < 1:
            raise ValueError(f"eval_freq must be >= 1 or None, got {eval_freq}.")
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}.")
        self.eval_freq = eval_freq
        self.n_samples = n_samples
        self.seed = seed
        self.log_path = log_path
        self.history: dict[str, list[float]] = {
            k: [] for k in ("timesteps", "dataset_q", "dataset_q_min", "dataset_q_std", "dataset_q_pi")
        }

    def _init_callback(self) -> None:
        dataset = _dataset_of(self.model)
        n = len(dataset)
        generator = th.Generator(device="cpu").manual_seed(self.seed)
        if n <= self.n_samples:
            idx = th.arange(n)
        else:
            idx = th.randperm(n, generator=generator)[: self.n_samples]
        idx = idx.to(dataset.device)
        self._obs = dataset.observations[idx]
        self._actions = dataset.actions[idx]
        self.q_bounds = admissible_q_range(
            float(dataset.rewards.min()), float(dataset.rewards.max()), float(self.model.gamma), ADMISSIBLE_Q_SLACK
        )
        earlier = self._earlier_records("dataset_q.npz")
        if earlier is not None:
            self.history = {k: [float(v) for v in earlier[k]] if k in earlier else [] for k in self.history}

    def evaluate(self) -> dict[str, float]:
        """Compute (and log, and save) the statistics now."""
        q = q_values(self.model, self._obs, self._actions)
        with th.no_grad():
            pi = self.model.actor(self._obs, deterministic=True)
        q_pi = q_values(self.model, self._obs, pi).min(dim=0).values
        stats = {
            "dataset_q": float(q.mean()),
            "dataset_q_min": float(q.min(dim=0).values.mean()),
            "dataset_q_std": float(q.mean(dim=0).std()) if q.shape[1] > 1 else 0.0,
            "dataset_q_pi": float(q_pi.mean()),
        }
        for key, value in stats.items():
            self.logger.record(f"eval/{key}", value)
            self.history[key].append(value)
        self.history["timesteps"].append(float(self.num_timesteps))
        if self.verbose >= 1:
            print(f"Average dataset Q at step {self.num_timesteps}: {stats['dataset_q']:.3f}")
        arrays = {k: np.asarray(v) for k, v in self.history.items()}
        self._save("dataset_q.npz", **arrays, q_bounds=np.asarray(self.q_bounds))
        return stats

    def _on_step(self) -> bool:
        if self.n_calls % self._period() == 0:
            self.evaluate()
        return True

    def _on_training_end(self) -> None:
        # The final point (once: the zoo may call on_training_end twice).
        if not self.history["timesteps"] or self.history["timesteps"][-1] != self.num_timesteps:
            self.evaluate()


class OfflineTrialCallback(DatasetQCallback):
    """
    The offline Optuna objective: COMBO's workflow of preferring the lowest average dataset Q-value among runs that
    learn. No environment interaction.

    Definition (Yu et al. 2021, following Kumar et al. 2021's offline workflow): every ``eval_freq`` steps the
    average dataset Q-value ``Q̄`` is measured on a fixed dataset sample. A run *learns* while ``Q̄`` is finite and
    inside the range of values a discounted return can take on this data,
    ``[min(0, r_min) / (1 − γ), max(0, r_max) / (1 − γ)]`` widened by ``slack`` of its width (``r`` the dataset
    rewards). Leaving it means divergence (over-estimation) or a collapsed critic (over-penalisation): the trial is
    pruned. The objective (maximised) is ``−Q̄`` at the last evaluation; intermediate values are reported to the
    pruner.

    Limits: a lower ``Q̄`` is a proxy (conservatism), not a return: it ranks runs on the same dataset and ``γ`` only,
    it cannot tell which of two equally conservative runs acts better, and it favours over-conservative settings
    until they fall outside the bounds. Settings that change the scale of Q (``gamma``, reward scaling) are not
    comparable with it. Use the online objective (evaluation return) when interaction is allowed.

    :param trial: the Optuna trial
    :param eval_freq: gradient steps between evaluations
    :param n_samples: dataset pairs in the fixed sample
    :param slack: widening of the admissible Q range, as a fraction of its width
    :param seed: seed of the sample
    :param verbose: 1 prints each value
    """

    def __init__(
        self,
        trial: Any,
        eval_freq: int,
        n_samples: int = 10_000,
        slack: float = ADMISSIBLE_Q_SLACK,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(eval_freq=eval_freq, n_samples=n_samples, seed=seed, verbose=verbose)
        self.trial = trial
        self.slack = slack
        self.is_pruned = False
        self.eval_idx = 0
        self.reason = ""

    def _init_callback(self) -> None:
        super()._init_callback()
        rewards = _dataset_of(self.model).rewards
        self.q_bounds = admissible_q_range(float(rewards.min()), float(rewards.max()), float(self.model.gamma), self.slack)

    def evaluate(self) -> dict[str, float]:
        stats = super().evaluate()
        q = stats["dataset_q"]
        low, high = self.q_bounds
        if not math.isfinite(q) or not low <= q <= high:
            self.is_pruned = True
            self.reason = f"average dataset Q {q:.3g} left the admissible range [{low:.3g}, {high:.3g}]"
            return stats
        self.eval_idx += 1
        self.trial.report(-q, self.eval_idx)
        if self.trial.should_prune():
            self.is_pruned = True
            self.reason = "pruned by the pruner"
        return stats

    def _on_step(self) -> bool:
        if self.n_calls % self._period() == 0:
            self.evaluate()
        return not self.is_pruned

    def _on_training_end(self) -> None:
        if not self.is_pruned:
            super()._on_training_end()

    def objective_value(self) -> float:
        """``−Q̄`` at the last evaluation (Optuna maximises)."""
        if not self.history["dataset_q"]:
            self.evaluate()
        return -self.history["dataset_q"][-1]


#: The probe sets of :class:`DynamicsDiagnosticsCallback`: seen (dataset) states and a PnF model's perturbed ones.
PROBE_SETS = ("seen", "perturbed")


class DynamicsDiagnosticsCallback(RunFolderMixin, BaseCallback):
    """
    The dynamics ensemble's uncertainty, and where possible its true error, on rollout states.

    Every ``eval_freq`` gradient steps:

    * ``u_low`` / ``u_high``: the ``filter_quantiles`` of the uncertainty over a fixed sample of dataset states
      (at π's deterministic action) — PnF's filter band, the category boundaries of the paper's Figure 1;
    * ``n_states`` transitions of the model rollout buffer: their uncertainty at the rollout's own (s, a), its
      quantiles (``dynamics/u_rollout_q{10,25,50,75,90}``) and the share below / inside / above the band
      (``dynamics/frac_low|mid|high``);
    * for tasks whose simulator state can be set from an observation (mazes, hopper, walker2d, halfcheetah; see
      :mod:`sb3_pnf.envs.simulator`): the true one-step model error of those transitions (mean absolute
      difference of the model's point prediction of (s', r) from the simulator's), its mean, its median per
      category and its rank correlation with the uncertainty (``dynamics/error_uncertainty_spearman``); a rollout
      state the simulator cannot step (MuJoCo finds it unstable: it cannot occur) has no true error and is counted
      in ``dynamics/frac_unstable`` instead;
    * on the same tasks, the paper's claim (b) on the two kinds of state PnF works with:
      ``dynamics/error_uncertainty_spearman_seen`` and ``dynamics/model_error_seen_mean`` on ``n_states`` dataset states
      at π's deterministic action, and ``..._perturbed`` on a PnF model's own perturbation candidates of those states
      before the filter (NaN for COMBO and the *Filter only* control, which perturb nothing).

    ``dynamics_diagnostics.npz`` in ``log_path`` holds all of it per evaluation, with the raw samples
    (``uncertainty``, ``model_error``, and ``uncertainty_seen`` / ``model_error_seen`` / ``..._perturbed`` for the
    probe sets; NaN where unsupported or unstable), for ``python -m sb3_pnf.analysis uncertainty``.

    :param eval_freq: gradient steps between evaluations (None: the zoo's ``--eval-freq``, else 10 000)
    :param n_states: rollout transitions examined per evaluation
    :param n_reference: dataset states used for the band
    :param uncertainty: estimator; the same for every algorithm (not the model's own), so that the bands and the
        low / mid / high shares of COMBO and PnF runs compare
    :param filter_quantiles: band quantiles, the same for every algorithm
    :param members: ensemble members the uncertainty is taken over, the same for every algorithm: ``"elites"``
        (PnF's default filter) or ``"all"``
    :param true_error: ``"auto"`` (where supported), True (raise if unsupported) or False
    :param task: task name (default: from the env's id)
    :param seed: seed of the samples
    :param log_path: folder for ``dynamics_diagnostics.npz``
    :param verbose: 1 prints a summary per evaluation
    """

    QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)

    def __init__(
        self,
        eval_freq: int | None = None,
        n_states: int = 1000,
        n_reference: int = 5000,
        uncertainty: str = "max_deviation",
        filter_quantiles: tuple[float, float] = (0.25, 0.75),
        members: str = "elites",
        true_error: bool | str = "auto",
        task: str | None = None,
        seed: int = 0,
        log_path: str | None = None,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if true_error not in (True, False, "auto"):
            raise ValueError(f"true_error must be True, False or 'auto', got {true_error!r}.")
        self.eval_freq = eval_freq
        self.n_states = n_states
        self.n_reference = n_reference
        if members not in ("elites", "all"):
            raise ValueError(f"members must be 'elites' or 'all', got {members!r}.")
        self.uncertainty_kind = uncertainty
        self.filter_quantiles = filter_quantiles
        self.members = members
        self.true_error = true_error
        self.task = task
        self.seed = seed
        self.log_path = log_path
        self.simulator: Any = None
        self.records: dict[str, list[Any]] = {}

    def _init_callback(self) -> None:
        dataset = _dataset_of(self.model)
        if getattr(self.model, "dynamics", None) is None:
            raise ValueError("DynamicsDiagnosticsCallback needs a model-based algorithm with a `dynamics` ensemble.")
        # The callback's own settings, never the model's: COMBO has no filter of its own, and diagnostics taken over
        # different members or estimators would make the bands of two algorithms incomparable.
        self.kind = self.uncertainty_kind
        self.band = tuple(self.filter_quantiles)
        self._generator = th.Generator(device="cpu").manual_seed(self.seed)
        n = len(dataset)
        idx = th.randperm(n, generator=self._generator)[: min(n, self.n_reference)].to(dataset.device)
        self._reference = dataset.observations[idx]
        spec = task_of(self.training_env, self.task, by_base_env=True)
        # The name saved with the diagnostics: the task when known by name, else the env's id (e.g. Hopper-v5).
        training_env_id = env_id(self.training_env)
        self.task_name = self.task or (spec.name if spec is not None and training_env_id == spec.name else training_env_id)
        earlier = self._earlier_records("dynamics_diagnostics.npz")
        if earlier is not None and len(earlier.get("timesteps", [])):
            n = len(earlier["timesteps"])
            self.records = {k: list(v) for k, v in earlier.items() if v.ndim >= 1 and len(v) == n}
        if self.true_error and spec is not None and supports_true_dynamics(spec):
            self.simulator = SimulatorDynamics(spec, seed=self.seed)
        elif self.true_error is True:
            raise ValueError(
                f"True model errors need a task whose simulator state can be set from an observation (mazes, hopper, "
                f"walker2d, halfcheetah); got {self.task_name or 'an unknown env'}. Use true_error='auto' or False."
            )

    def _uncertainty(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        with th.no_grad():
            return self.model.dynamics.uncertainty(obs, actions, kind=self.kind, members=self.members).float()

    def evaluate(self) -> dict[str, float]:
        """Compute (and log, and save) the diagnostics now."""
        buffer = self.model.model_buffer
        if buffer is None or len(buffer) == 0:
            return {}
        with th.no_grad():
            ref_actions = self.model.actor(self._reference, deterministic=True)
        u_seen = self._uncertainty(self._reference, ref_actions)
        u_low, u_high = (float(v) for v in th.quantile(u_seen, th.tensor(self.band, device=u_seen.device)))
        n = min(self.n_states, len(buffer))
        idx = th.randperm(len(buffer), generator=self._generator)[:n].to(buffer.observations.device)
        obs, actions = buffer.observations[idx], buffer.actions[idx]
        u = self._uncertainty(obs, actions)
        u_np = u.cpu().numpy()
        category = np.digitize(u_np, [u_low, u_high])  # 0 low, 1 mid, 2 high (the band is open at both ends)
        stats: dict[str, float] = {"u_low": u_low, "u_high": u_high}
        for q, v in zip(self.QUANTILES, np.quantile(u_np, self.QUANTILES)):
            stats[f"u_rollout_q{round(q * 100)}"] = float(v)
        for c, name in enumerate(("low", "mid", "high")):
            stats[f"frac_{name}"] = float(np.mean(category == c))
        error = np.full(n, np.nan)
        if self.simulator is not None:
            error = true_model_error(self.model.dynamics, self.simulator, obs.cpu().numpy(), actions.cpu().numpy())
            # NaN: a state the simulator cannot step (it cannot occur); counted, and left out of the error statistics
            simulated = np.isfinite(error)
            stats["frac_unstable"] = float(1.0 - simulated.mean())
            stats["model_error_mean"] = float(np.mean(error[simulated])) if simulated.any() else float("nan")
            for c, name in enumerate(("low", "mid", "high")):
                errors = error[(category == c) & simulated]
                stats[f"model_error_{name}"] = float(np.median(errors)) if errors.size else float("nan")
            stats["error_uncertainty_spearman"] = spearman(u_np, error)
        probes = self._seen_and_perturbed() if self.simulator is not None else {}
        for name in PROBE_SETS:
            u_probe, error_probe = probes.get(name, (np.zeros(0), np.zeros(0)))
            finite = np.isfinite(error_probe)
            stats[f"model_error_{name}_mean"] = float(np.mean(error_probe[finite])) if finite.any() else float("nan")
            stats[f"error_uncertainty_spearman_{name}"] = spearman(u_probe, error_probe)
        for key, value in stats.items():
            self.logger.record(f"dynamics/{key}", value)
        if self.verbose >= 1:
            summary = ", ".join(f"{k}={v:.3g}" for k, v in stats.items())
            print(f"Dynamics diagnostics at step {self.num_timesteps}: {summary}")
        self._append(stats, {"": (u_np, error), **{f"_{name}": pair for name, pair in probes.items()}})
        return stats

    def _seen_and_perturbed(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """
        The uncertainty and true one-step error at (s, π(s)) on ``n_states`` seen states (dataset states) and, for a
        PnF model that perturbs, on its own perturbation candidates of those states before the filter (the states the
        filter judges): the paper's claim (b) on each. COMBO and the *Filter only* control have no perturbed set.

        The global torch RNG is restored afterwards (π's reparameterised action in the Q-gradient draws from it), so
        the diagnostics never change the training that follows.
        """
        seen = self._reference[: min(self.n_states, len(self._reference))]
        sets = {"seen": seen}
        model = self.model
        perturbation = getattr(model, "perturbation", None)
        with th.random.fork_rng(devices=[]):
            if perturbation not in (None, "none"):
                candidates = perturbation_candidates(
                    seen,
                    model.policy_q_value if perturbation == "qgrad" else None,
                    n_steps=model.n_steps,
                    delta_max=model.delta_max,
                    perturbation=perturbation,
                    sign=model.sign,
                    generator=self._generator,
                    space=model.perturbation_space,
                    normalize_gradient=getattr(model, "normalize_gradient", False),
                ).detach()
                if len(candidates) > len(seen):  # PnF-Qgrad's n_steps iterates per state: a uniform subsample
                    candidates = candidates[th.randperm(len(candidates), generator=self._generator)[: len(seen)]]
                sets["perturbed"] = candidates
            out = {}
            for name, states in sets.items():
                with th.no_grad():
                    actions = self.model.actor(states, deterministic=True)
                u = self._uncertainty(states, actions).cpu().numpy()
                error = true_model_error(self.model.dynamics, self.simulator, states.cpu().numpy(), actions.cpu().numpy())
                out[name] = (u, error)
        return out

    def _append(self, stats: dict[str, float], samples: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
        self.records.setdefault("timesteps", []).append(self.num_timesteps)
        for key, value in stats.items():
            self.records.setdefault(key, []).append(value)
        width = self.n_states
        for suffix, (u, error) in samples.items():
            self.records.setdefault(f"uncertainty{suffix}", []).append(
                np.pad(u.astype(np.float64), (0, width - len(u)), constant_values=np.nan)
            )
            self.records.setdefault(f"model_error{suffix}", []).append(
                np.pad(error.astype(np.float64), (0, width - len(error)), constant_values=np.nan)
            )
        length = len(self.records["timesteps"])
        arrays = {k: np.asarray(v, dtype=np.float64) for k, v in self.records.items() if len(v) == length}
        arrays["filter_quantiles"] = np.asarray(self.band)
        arrays["task"] = np.asarray(self.task_name or "")
        arrays["uncertainty_kind"] = np.asarray(self.kind)
        self._save("dynamics_diagnostics.npz", **arrays)

    def _on_step(self) -> bool:
        if self.n_calls % self._period() == 0:
            self.evaluate()
        return True

    def _on_training_end(self) -> None:
        if self.simulator is not None:
            self.simulator.close()
            self.simulator = None


__all__ = [
    "DEFAULT_EVAL_FREQ",
    "DatasetQCallback",
    "DynamicsDiagnosticsCallback",
    "NormalizedScoreEvalCallback",
    "OfflineTrialCallback",
    "RunFolderMixin",
    "save_npz",
]
