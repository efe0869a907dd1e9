"""
COMBO's precision handling: the autocast context of its networks and the resolution of ``precision="auto"``
(the rule itself, from the device's capability and timings, is :func:`sb3_pnf.common.precision.choose_precision`).
:class:`PrecisionMixin` gives the algorithm class these as methods.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

from sb3_pnf.combo.policies import EnsembleCritic
from sb3_pnf.common.precision import choose_precision, detect_capability, warn_emulated_bf16


def autocast(precision: str, device: th.device) -> contextlib.AbstractContextManager:
    """bfloat16 autocast for the networks' matmuls when ``precision == "bf16"`` (weights and losses stay float32)."""
    if precision == "bf16":
        return th.autocast(device_type=device.type, dtype=th.bfloat16)
    return contextlib.nullcontext()


def resolve_precision(
    requested: str, device: th.device, time_precisions: Callable[[], dict[str, float]]
) -> tuple[str, str]:
    """
    The precision a model runs in: "auto" becomes "fp32" or "bf16" (see
    :func:`~sb3_pnf.common.precision.choose_precision`); an explicit "bf16" on a device without native bf16 warns once.

    :param requested: "fp32", "bf16" or "auto"
    :param device: the training device
    :param time_precisions: seconds of the model's typical pass per precision; called only where the rule needs
        timings ("auto" on a device with native bf16)
    :return: the precision and the reason of the choice
    """
    capability = detect_capability(device)
    timings = time_precisions() if requested == "auto" and capability.native_bf16 else None
    precision, reason = choose_precision(requested, capability, timings)
    if requested != "auto" and precision == "bf16":
        warn_emulated_bf16(capability)
    return precision, reason


def time_critic_pass(
    critic: EnsembleCritic, rows: int, obs_dim: int, act_dim: int, device: th.device, repeats: int = 3
) -> dict[str, float]:
    """
    Seconds of one critic forward and backward over ``rows`` state-action pairs, in fp32 and under bf16 autocast,
    alternated; the best of ``repeats`` each after a warm-up. Random inputs from a private generator (the global RNG
    streams, hence seeded runs, are untouched); no gradient is stored.
    """
    generator = th.Generator(device=device).manual_seed(0)
    obs = th.randn(rows, obs_dim, device=device, generator=generator)
    actions = th.rand(rows, act_dim, device=device, generator=generator) * 2.0 - 1.0
    params = list(critic.parameters())

    def critic_pass(dtype: th.dtype | None) -> float:
        start = time.perf_counter()
        context = th.autocast(device.type, dtype=dtype) if dtype is not None else contextlib.nullcontext()
        with context:
            q = critic.q_values(obs, actions).float()
        th.autograd.grad(q.square().mean(), params)
        if device.type == "cuda":
            th.cuda.synchronize(device)
        return time.perf_counter() - start

    samples: dict[str, list[float]] = {"fp32": [], "bf16": []}
    for i in range(repeats + 1):
        for name, dtype in (("fp32", None), ("bf16", th.bfloat16)):
            seconds = critic_pass(dtype)
            if i > 0:  # the first round warms both up
                samples[name].append(seconds)
    return {name: min(values) for name, values in samples.items()}


class PrecisionMixin:
    """The algorithm's precision methods; needs ``precision``, ``device``, ``critic`` and the batch settings."""

    precision: str
    precision_reason: str
    device: th.device
    verbose: int

    def _autocast(self) -> contextlib.AbstractContextManager:
        """bfloat16 autocast for the networks' matmuls when precision='bf16' (weights and losses stay float32)."""
        return autocast(self.precision, self.device)

    def _resolve_precision(self) -> None:
        """
        Turn ``precision`` into the one the model runs in ("auto": fp32 or bf16, see :func:`resolve_precision`).
        A loaded model comes back with the precision it chose.
        """
        requested = self.precision
        self.precision, reason = resolve_precision(requested, self.device, self._time_precisions)
        if requested == "auto":
            self.precision_reason = reason
            if self.verbose >= 1:
                print(f"precision: {self.precision} ({reason})")

    def _time_precisions(self, repeats: int = 3) -> dict[str, float]:
        """fp32 and bf16 seconds of a critic pass at the critic update's shape (the bulk of a gradient step)."""
        model: Any = self
        n_real = round(model.batch_size * model.real_ratio)
        n_cql = model.batch_size - n_real if model.rho_s == "model" else model.batch_size
        rows = model.batch_size + 3 * model.cql_n_actions * n_cql
        obs_dim, act_dim = int(np.prod(model.observation_space.shape)), int(np.prod(model.action_space.shape))
        return time_critic_pass(model.critic, rows, obs_dim, act_dim, self.device, repeats)
