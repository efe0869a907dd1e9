"""COMBO's hyperparameter checks: bad settings are refused before any work starts, with what to change."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.precision import PRECISIONS
from sb3_pnf.dynamics import REWARD_FNS

RHO_S_CHOICES = ("model", "mix")

# Settings counted in steps or states: positive ints.
_POSITIVE_INTS = ("rollout_freq", "rollout_batch_size", "rollout_length", "model_retain_rollouts")


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigurationError(message)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def _is_number_like(value: Any) -> bool:
    """A number as SB3 takes a learning rate (numpy scalars included, bools not)."""
    return isinstance(value, (int, float, np.number)) and not isinstance(value, bool)


def check_hyperparameters(settings: dict[str, Any]) -> None:
    """
    Check COMBO's own settings (those its constructor stores before SB3's).

    :param settings: ``batch_size``, ``tau``, ``gamma``, ``real_ratio``, ``cql_weight``, ``cql_n_actions``,
        ``cql_temperature``, ``rho_s``, ``precision``, ``dataset_fraction``, ``rollout_obs_bound``, ``reward_fn`` and
        the rollout counts (``rollout_freq``, ``rollout_batch_size``, ``rollout_length``, ``model_retain_rollouts``)
    :raises ConfigurationError: naming the first bad setting
    """
    s = settings
    # Types first, so that a string or None is a ConfigurationError and never a TypeError of a comparison below.
    numbers = ["tau", "gamma", "real_ratio", "cql_weight", "cql_temperature", "dataset_fraction"]
    if s["rollout_obs_bound"] is not None:
        numbers.append("rollout_obs_bound")
    for name in numbers:
        value = s[name]
        _require(_is_number(value) and math.isfinite(value), f"{name} must be a finite number, got {value!r}.")
    for name in ("cql_n_actions", *_POSITIVE_INTS):
        value = s[name]
        _require(_is_number(value) and float(value).is_integer(), f"{name} must be a positive int, got {value!r}.")
    batch_size = s["batch_size"]
    _require(
        isinstance(batch_size, (int, np.integer)) and batch_size > 0,
        f"batch_size must be a positive int, got {batch_size}.",
    )
    _require(0.0 <= s["real_ratio"] <= 1.0, f"real_ratio must be in [0, 1], got {s['real_ratio']}.")
    _require(0.0 < s["tau"] <= 1.0, f"tau must be in (0, 1], got {s['tau']}.")
    _require(0.0 <= s["gamma"] <= 1.0, f"gamma must be in [0, 1], got {s['gamma']}.")
    _require(s["cql_weight"] >= 0.0, f"cql_weight must be >= 0, got {s['cql_weight']}.")
    _require(s["cql_n_actions"] >= 1, f"cql_n_actions must be >= 1, got {s['cql_n_actions']}.")
    _require(s["cql_temperature"] > 0.0, f"cql_temperature must be > 0, got {s['cql_temperature']}.")
    _require(s["rho_s"] in RHO_S_CHOICES, f"rho_s must be one of {RHO_S_CHOICES}, got {s['rho_s']!r}.")
    _require(s["precision"] in PRECISIONS, f"precision must be one of {PRECISIONS}, got {s['precision']!r}.")
    for name in _POSITIVE_INTS:
        value = s[name]
        _require(isinstance(value, (int, np.integer)) and value >= 1, f"{name} must be a positive int, got {value}.")
    _require(
        not (s["rho_s"] == "model" and s["real_ratio"] >= 1.0),
        "rho_s='model' pushes Q down on model states, but real_ratio=1 leaves none in the batch: "
        "use real_ratio < 1 or rho_s='mix'.",
    )
    fraction = s["dataset_fraction"]
    _require(0.0 < fraction <= 1.0, f"dataset_fraction must be in (0, 1], got {fraction}.")
    bound = s["rollout_obs_bound"]
    _require(bound is None or bound > 0, f"rollout_obs_bound must be positive or None, got {bound}.")
    reward_fn = s.get("reward_fn")
    _require(
        reward_fn is None or callable(reward_fn) or reward_fn == "auto" or reward_fn in REWARD_FNS,
        f"reward_fn must be None (the model's learned reward), 'auto' (the task's known reward), one of "
        f"{sorted(REWARD_FNS)} or a callable fn(obs, act, next_obs) -> (N, 1) rewards, got {reward_fn!r}.",
    )


def check_flat_observations(env: Any) -> None:
    """Refuse an env with Dict observations (before SB3 builds anything for it): COMBO's MlpPolicy needs a flat Box."""
    if isinstance(getattr(env, "observation_space", None), spaces.Dict):
        raise ConfigurationError(
            "The env has Dict observations; COMBO's MlpPolicy needs a flat Box. Wrap the env with "
            "gymnasium.wrappers.FlattenObservation (datasets are flattened the same way) or build it with "
            "sb3_pnf.envs.make_env(task)."
        )


def check_sb3_hyperparameters(settings: dict[str, Any]) -> None:
    """
    Check the settings SB3's constructor stores before they are used.

    :param settings: the learning rates (``learning_rate``, ``actor_learning_rate``, ``ent_coef_learning_rate``: a
        number or a schedule), ``ent_coef`` ("auto", "auto_<init>" or a float), ``target_entropy`` ("auto" or a float)
        and ``target_update_interval``
    :raises ConfigurationError: naming the first bad setting
    """
    learning_rates = {name: settings[name] for name in ("learning_rate", "actor_learning_rate", "ent_coef_learning_rate")}
    ent_coef, target_entropy = settings["ent_coef"], settings["target_entropy"]
    for name, value in learning_rates.items():
        if not callable(value) and not (_is_number_like(value) and 0.0 <= value < math.inf):
            raise ConfigurationError(f"{name} must be a number >= 0 or a schedule (callable), got {value!r}.")
    value = ent_coef
    if isinstance(ent_coef, str):
        text = ent_coef[len("auto_") :] if ent_coef.startswith("auto_") else ("1.0" if ent_coef == "auto" else "")
        try:
            value = float(text)
        except ValueError:
            value = math.nan
    if not (isinstance(value, (int, float, np.number)) and 0.0 < value < math.inf):
        raise ConfigurationError(f"ent_coef must be 'auto', 'auto_<init>' or a float > 0, got {ent_coef!r}.")
    if target_entropy != "auto" and not (
        isinstance(target_entropy, (int, float, np.number)) and math.isfinite(target_entropy)
    ):
        raise ConfigurationError(f"target_entropy must be 'auto' or a finite float, got {target_entropy!r}.")
    interval = settings["target_update_interval"]
    if not (isinstance(interval, (int, np.integer)) and not isinstance(interval, bool) and interval >= 1):
        raise ConfigurationError(f"target_update_interval must be a positive int, got {interval!r}.")
