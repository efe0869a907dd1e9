"""COMBO's dynamics ensemble: built from a model, a saved file or constructor arguments, and fitted on the dataset."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.logger import HumanOutputFormat, Logger

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.data.dataset import OfflineDataset
from sb3_pnf.dynamics import EnsembleDynamics


def make_dynamics(
    source: EnsembleDynamics | str | None,
    obs_dim: int,
    act_dim: int,
    dynamics_kwargs: dict[str, Any],
    termination_fn: Callable[[], str | Callable | None],
    device: th.device,
) -> tuple[EnsembleDynamics, dict[str, Any]]:
    """
    The dynamics ensemble a COMBO model trains with.

    :param source: a (possibly fitted) ensemble, a path to one saved with ``EnsembleDynamics.save``, or None to build
        one from ``dynamics_kwargs``
    :param obs_dim: observation size of the env
    :param act_dim: action size of the env
    :param dynamics_kwargs: constructor arguments of :class:`EnsembleDynamics`
    :param termination_fn: the termination function to use when ``dynamics_kwargs`` names none (called only then)
    :param device: where the ensemble lives
    :return: the ensemble, and the constructor arguments to remember so that ``load`` rebuilds the same module before
        loading its weights
    """
    if isinstance(source, str):
        source = EnsembleDynamics.load(source, device=device)
    if isinstance(source, EnsembleDynamics):
        config = source.config
        if (config["obs_dim"], config["act_dim"]) != (obs_dim, act_dim):
            raise ConfigurationError(
                f"The given dynamics model predicts obs_dim={config['obs_dim']}, act_dim={config['act_dim']} but the env "
                f"has obs_dim={obs_dim}, act_dim={act_dim}. Fit a dynamics model on this env's dataset."
            )
        kwargs = {k: v for k, v in config.items() if k not in ("obs_dim", "act_dim", "device")}
        return source.to(device), kwargs
    kwargs = dict(dynamics_kwargs)
    if "termination_fn" not in kwargs:
        kwargs["termination_fn"] = termination_fn()
    try:
        return EnsembleDynamics(obs_dim, act_dim, device=device, **kwargs), kwargs
    except (TypeError, ValueError) as exc:  # unknown or out-of-range dynamics_kwargs / termination_fn
        raise ConfigurationError(f"Bad dynamics_kwargs or termination_fn: {exc}") from exc


def fit_on_dataset(
    dynamics: EnsembleDynamics,
    dataset: OfflineDataset,
    max_epochs: int | None,
    progress_bar: bool,
    logger: Logger | None,
    verbose: int,
    checkpoint: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """
    Fit the ensemble on the dataset (holdout early stopping, elites).

    :param logger: the model's logger, if any: the per-epoch curves go to its file outputs (csv, tensorboard, ...);
        the console gets the progress bar and one summary instead of a table per epoch
    :param checkpoint: see :meth:`EnsembleDynamics.fit <sb3_pnf.dynamics.ensemble.EnsembleDynamics.fit>`
    :return: the fitting history
    """
    if logger is not None:
        logger = Logger(logger.dir, [f for f in logger.output_formats if not isinstance(f, HumanOutputFormat)])
    history = dynamics.fit(
        dataset.observations,
        dataset.actions,
        dataset.next_observations,
        dataset.rewards,
        max_epochs=max_epochs,
        progress_bar=progress_bar,
        logger=logger,
        checkpoint=checkpoint,
    )
    if verbose >= 1:
        resumed = f", resumed at epoch {history['resumed_from_epoch']}" if history.get("resumed_from_epoch") else ""
        print(
            f"Dynamics fitted in {history['epochs']} epochs ({history['fit_time_s']:.1f} s{resumed}): holdout MSE "
            f"{history['holdout_mse'][-1]:.4g}, elites {history['elites']}"
        )
    return history
