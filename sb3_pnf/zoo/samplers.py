"""Optuna samplers of the zoo's ``-optimize`` for ``combo`` / ``combo_pnf``, on the paper's and COMBO's grids."""

from __future__ import annotations

from typing import Any

#: The paper's PnF grid ("Experiments": n_steps, delta_max, f_aug).
PNF_N_STEPS = (1, 2, 4, 8)
PNF_DELTA_MAX = (1e-5, 5e-5, 1e-4, 5e-4, 1e-3, 5e-3, 1e-2, 5e-2, 1e-1, 0.5)
PNF_F_AUG = (0.5, 0.9, 1.0)
#: COMBO's grid (Yu et al. 2021, appendix): conservatism weight and rollout horizon.
COMBO_CQL_WEIGHT = (0.5, 1.0, 5.0)
COMBO_ROLLOUT_LENGTH = (1, 5)

#: Values of ``--search-space``: which knobs the samplers tune.
SEARCH_SPACES = ("all", "pnf", "combo")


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


#: The samplers and converters by zoo algorithm name (``rl_zoo3.hyperparams_opt``'s format).
SAMPLERS = {"combo": sample_combo_params, "combo_pnf": sample_combo_pnf_params}
CONVERTERS = {"combo": convert_combo_params, "combo_pnf": convert_combo_params}

__all__ = [
    "COMBO_CQL_WEIGHT",
    "COMBO_ROLLOUT_LENGTH",
    "CONVERTERS",
    "PNF_DELTA_MAX",
    "PNF_F_AUG",
    "PNF_N_STEPS",
    "SAMPLERS",
    "SEARCH_SPACES",
    "convert_combo_params",
    "sample_combo_params",
    "sample_combo_pnf_params",
]
