"""
COMBO's training statistics and divergence checks: per-step statistics summed on the device and averaged into the
logger at each dump, and NaN / inf checks of the statistics and the networks. Each read is one host synchronisation,
so that the checks can run before every rollout and every checkpoint.

Functions the algorithm calls by name: ``COMBO._accumulate`` is :func:`accumulate`, ``COMBO.dump_logs`` writes
:func:`averages` and its other records with :func:`dump`, ``COMBO.check_finite`` is :func:`check_statistics` and
:func:`check_networks`. The sums and their count stay attributes of the model, passed in (``_stat_count`` is pickled
with it, ``_stat_sums`` goes into the training state).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch as th
from stable_baselines3.common.logger import Logger

from sb3_pnf.common.errors import DivergenceError

# What to do about a divergence, said by every error below.
ADVICE = "Lower the learning rates, raise cql_weight or set rollout_obs_bound"


def non_finite(tensors: Mapping[str, th.Tensor]) -> list[str]:
    """The names of the tensors holding a NaN or inf, in order (one host sync; none for an empty mapping)."""
    if not tensors:
        return []
    finite = th.stack([th.isfinite(t.detach()).all() for t in tensors.values()])
    if bool(finite.all()):
        return []
    return [name for name, ok in zip(tensors, finite.cpu().tolist()) if not ok]


def check_statistics(stat_sums: Mapping[str, th.Tensor], first_step: int, last_step: int) -> None:
    """
    Raise :class:`DivergenceError` if an accumulated loss or Q-value statistic is NaN or inf.

    :param stat_sums: the sums accumulated since the last log dump, by ``train/`` key
    :param first_step: gradient step of the last log dump
    :param last_step: the current gradient step
    """
    bad = non_finite(stat_sums)
    if bad:
        raise DivergenceError(
            f"train/{bad[0]} became NaN or inf between gradient steps {first_step} and {last_step} (non-finite: {bad}). "
            f"{ADVICE}; resume from the last good checkpoint."
        )


def check_networks(owners: Mapping[str, object], log_ent_coef: th.Tensor | None, step: int) -> None:
    """
    Raise :class:`DivergenceError` if a parameter or floating-point buffer of the given modules, or the learnt
    entropy coefficient, is NaN or inf.

    :param owners: ``{name: module}`` (non-modules are skipped)
    :param log_ent_coef: log α when it is learnt, else None
    :param step: the current gradient step, for the message
    """
    named: dict[str, th.Tensor] = {}
    for owner, module in owners.items():
        if isinstance(module, th.nn.Module):
            named.update((f"{owner}.{n}", t) for n, t in module.named_parameters())
            named.update((f"{owner}.{n}", t) for n, t in module.named_buffers() if t.is_floating_point())
    if isinstance(log_ent_coef, th.Tensor):
        named["log_ent_coef"] = log_ent_coef
    bad = non_finite(named)
    if bad:
        raise DivergenceError(
            f"{bad[0]} contains NaN or inf at gradient step {step} (non-finite: {bad[:5]}"
            f"{' ...' if len(bad) > 5 else ''}). No checkpoint was written; the previous ones are kept. {ADVICE}, "
            "and resume from sb3_pnf.common.checkpoint.latest_checkpoint(folder)."
        )


def accumulate(stat_sums: dict[str, th.Tensor], stats: Mapping[str, th.Tensor]) -> None:
    """Add one step's statistics to ``stat_sums`` as float32 device tensors (no host sync: they are read at a dump)."""
    for key, value in stats.items():
        value = value.detach().float()
        stat_sums[key] = stat_sums[key] + value if key in stat_sums else value.clone()


def averages(stat_sums: Mapping[str, th.Tensor], stat_count: int, step: int) -> dict[str, float]:
    """
    The mean of each accumulated statistic, by ``train/`` key (one host sync; empty when nothing was accumulated).

    :param stat_sums: the sums since the last dump
    :param stat_count: the steps they sum over
    :param step: the current gradient step, for the message
    :raises DivergenceError: when a mean is NaN or inf
    """
    if stat_count == 0:
        return {}
    keys = list(stat_sums)
    values = (th.stack([stat_sums[k] for k in keys]) / stat_count).cpu().tolist()
    for key, value in zip(keys, values):
        if not math.isfinite(value):
            raise DivergenceError(
                f"train/{key} became {value} at gradient step {step}. {ADVICE}; resume from the last good checkpoint."
            )
    return {f"train/{key}": value for key, value in zip(keys, values)}


def dump(logger: Logger, records: Mapping[str, Any], step: int) -> None:
    """Record ``records`` in their order (a string to the text formats only: tensorboard takes numbers) and write them."""
    for key, value in records.items():
        logger.record(key, value, exclude="tensorboard" if isinstance(value, str) else None)
    logger.dump(step=step)
