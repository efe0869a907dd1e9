"""Learning-rate schedules named in zoo yaml: ``lin_<initial>`` (the zoo's own) and ``cos_<initial>`` (cosine).

SB3 calls a schedule with ``progress_remaining``, 1 at the start of training and 0 at the end. The zoo turns
``learning_rate: lin_0.001`` into a linear schedule, but only for ``learning_rate``; COMBO has two more learning
rates, and OfflineRL-Kit anneals COMBO's actor with a cosine schedule (``CosineAnnealingLR`` over the whole run), so
both forms are read here for all three.
"""

from __future__ import annotations

import math
from typing import Any

from stable_baselines3.common.utils import LinearSchedule

from sb3_pnf.common.errors import ConfigurationError

#: COMBO's learning rates that take a ``lin_`` / ``cos_`` schedule in zoo yaml.
SCHEDULE_KEYS = ("learning_rate", "actor_learning_rate", "ent_coef_learning_rate")


class CosineSchedule:
    """
    ``final + (initial - final) * (1 + cos(π t)) / 2`` at training progress ``t = 1 - progress_remaining``: torch's
    ``CosineAnnealingLR`` with ``T_max`` = the whole run. A class, not a closure, so a saved model unpickles it.

    :param initial_value: the learning rate at the start
    :param final_value: the learning rate at the end
    """

    def __init__(self, initial_value: float, final_value: float = 0.0) -> None:
        self.initial_value = float(initial_value)
        self.final_value = float(final_value)

    def __call__(self, progress_remaining: float) -> float:
        progress = 1.0 - min(max(float(progress_remaining), 0.0), 1.0)
        return self.final_value + (self.initial_value - self.final_value) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def __repr__(self) -> str:
        return f"CosineSchedule({self.initial_value:g} -> {self.final_value:g})"


def parse_schedule(key: str, value: Any) -> Any:
    """
    ``"lin_<x>"`` -> linear from x to 0, ``"cos_<x>"`` -> cosine from x to 0; numbers and callables unchanged.

    :param key: the hyperparameter's name, for the message
    :param value: its yaml value
    :return: the schedule (a callable of ``progress_remaining``), or ``value`` itself when it is not a string
    :raises ConfigurationError: a string of another form
    """
    if not isinstance(value, str):
        return value
    kind, _, initial = value.partition("_")
    try:
        initial_value = float(initial)
    except ValueError:
        initial_value = math.nan
    if kind not in ("lin", "cos") or not (0.0 <= initial_value < math.inf):
        raise ConfigurationError(
            f"{key}: {value!r} is not a learning rate: give a number, 'lin_<initial>' (linear to 0) or 'cos_<initial>' "
            "(cosine to 0), e.g. 'cos_0.0003'."
        )
    if kind == "lin":
        return LinearSchedule(initial_value, 0.0, 1.0)
    return CosineSchedule(initial_value)


__all__ = ["SCHEDULE_KEYS", "CosineSchedule", "parse_schedule"]
