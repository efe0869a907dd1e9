"""
The facts of the scale a study's answers hold at: its networks and datasets beside the defaults, the paper's budget.

Every difference is read from the study (its evaluation runs' hyperparameters) and from the code's defaults
(COMBO's, the dynamics ensemble's, the task recipes' dataset sizes), so the report's scale sentence
(:func:`~.conclusions.scale_sentence`) calls reduced only what is.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from sb3_pnf.combo.combo import COMBO
from sb3_pnf.combo.policies import DEFAULT_NET_ARCH
from sb3_pnf.dynamics.ensemble import EnsembleDynamics
from sb3_pnf.envs.tasks import UnknownTaskError, get_task

if TYPE_CHECKING:
    from sb3_pnf.study.spec import Study

#: The paper's training budget: 500 epochs of 1 000 gradient steps (OfflineRL-Kit trains 1 M).
PAPER_STEPS = 500 * 1_000


def _default(callable_: Any, name: str) -> Any:
    return inspect.signature(callable_).parameters[name].default


def _widths(sizes: Sequence[int]) -> str:
    return " × ".join(str(int(s)) for s in sizes)


def _settings(hyperparams: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """A run's settings that set its scale, each as (the run's value, the default)."""
    net_arch = tuple(DEFAULT_NET_ARCH)
    ensemble = tuple(_default(EnsembleDynamics, "hidden_sizes"))
    batch, starts = _default(COMBO, "batch_size"), _default(COMBO, "rollout_batch_size")
    policy_kwargs, dynamics_kwargs = hyperparams.get("policy_kwargs") or {}, hyperparams.get("dynamics_kwargs") or {}
    return {
        "actor and critic": (tuple(policy_kwargs.get("net_arch") or net_arch), net_arch),
        "dynamics ensemble members": (tuple(dynamics_kwargs.get("hidden_sizes") or ensemble), ensemble),
        "batch": (int(hyperparams.get("batch_size", batch)), batch),
        "rollout start states": (int(hyperparams.get("rollout_batch_size", starts)), starts),
        # the optimiser's steps and the CQL term's sampled actions: settings a critic's over- or underestimation
        # depends on, beside the sizes
        "critic learning rate": (_rate(hyperparams.get("learning_rate"), _default(COMBO, "learning_rate")),
                                 _default(COMBO, "learning_rate")),
        "actor learning rate": (_rate(hyperparams.get("actor_learning_rate"), _default(COMBO, "actor_learning_rate")),
                                _default(COMBO, "actor_learning_rate")),
        "CQL sampled actions": (int(hyperparams.get("cql_n_actions", _default(COMBO, "cql_n_actions"))),
                                _default(COMBO, "cql_n_actions")),
        # how conservative the critic is: what the dataset-Q claim measures
        "CQL weight": (float(hyperparams.get("cql_weight", _default(COMBO, "cql_weight"))), _default(COMBO, "cql_weight")),
        # a cap on the dynamics fit's epochs: a model fitted for fewer epochs than early stopping would take
        "dynamics fit epochs": (_epochs(hyperparams.get("dynamics_max_epochs", _default(COMBO, "dynamics_max_epochs"))),
                                _epochs(_default(COMBO, "dynamics_max_epochs"))),
    }  # fmt: skip


def _epochs(cap: int | None) -> str:
    return "early stopping only" if cap is None else f"at most {int(cap)}"


def _rate(value: Any, default: Any) -> Any:
    """A learning rate as set (a schedule given as a string or a callable is shown as it is, not compared)."""
    return default if value is None else float(value) if isinstance(value, (int, float)) else str(value)


def _show(value: Any) -> str:
    if isinstance(value, tuple):
        return _widths(value)
    if isinstance(value, float):
        return f"{value:g}"
    return f"{value:,}" if isinstance(value, int) else str(value)


def setting_differences(study: Study) -> list[str]:
    """
    The evaluation runs' settings that differ from the defaults (actor and critic widths, the dynamics ensemble's
    widths, the batch, the rollout start states, the critic's and actor's learning rates, the CQL term's sampled
    actions and weight, the dynamics fit's epoch cap), each as "the study's value against the default".
    """
    runs = [run for run in study.runs if run.stage == "evaluate"] or list(study.runs)
    found: dict[str, tuple[set[Any], Any]] = {}
    for run in runs:
        for name, (value, default) in _settings(run.hyperparams).items():
            found.setdefault(name, (set(), default))[0].add(value)
    differences = []
    for name, (values, default) in found.items():
        other = sorted((v for v in values if v != default), key=str)
        if other:
            differences.append(f"{name} {' / '.join(_show(v) for v in other)} against {_show(default)}")
    return differences


def dataset_differences(study: Study) -> list[str]:
    """
    The generated datasets the study made smaller than their recipe (``dataset_steps`` below the recipe's size). A
    SAC recipe's ``dataset_sac_steps`` is a cap, not a size: a run that reaches it before D4RL's medium level writes no
    dataset; medium-replay's size is the SAC's buffer at the level.
    """
    differences: dict[str, str] = {}
    for run in study.runs:
        hp = run.hyperparams
        try:
            spec = get_task(str(hp.get("dataset") or run.task))
        except UnknownTaskError:  # a file or a Minari id: not generated here, its size is its own
            continue
        steps = hp.get("dataset_steps")
        replay = spec.recipe.kwargs.get("level") == "medium_replay"
        if steps is not None and int(steps) < spec.default_steps and not replay:
            differences[run.task] = f"{run.task} {int(steps):,} of its recipe's {spec.default_steps:,} transitions"
    return list(differences.values())


def study_scale(study: Study) -> tuple[list[str], list[str]]:
    """The settings and the datasets of ``study`` that differ from the defaults (for :func:`~.conclusions.scale_sentence`)."""
    return setting_differences(study), dataset_differences(study)
