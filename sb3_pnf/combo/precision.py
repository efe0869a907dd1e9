"""
COMBO's precision handling, as functions the algorithm calls by name: the autocast context of its networks
(:func:`autocast`), the resolution of ``precision="auto"`` (:func:`resolve_precision`; the rule itself, from the
device's capability and timings, is :func:`sb3_pnf.common.precision.choose_precision`) and the timing it rests on
(:func:`critic_update_rows`, :func:`time_critic_pass`).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import torch as th

from sb3_pnf.combo.policies import EnsembleCritic
from sb3_pnf.common.precision import choose_precision, detect_capability, warn_emulated_bf16


def autocast(precision: str, device: th.device) -> contextlib.AbstractContextManager:
    """bfloat16 autocast for the networks' matmuls when ``precision == "bf16"`` (weights and losses stay float32)."""
    if precision == "bf16":
        return th.autocast(device_type=device.type, dtype=th.bfloat16)
    return contextlib.nullcontext()


def resolve_precision(
    requested: str, device: th.device, time_precisions: Callable[[], dict[str, float]], verbose: int = 0
) -> tuple[str, str]:
    """
    The precision a model runs in: "auto" becomes "fp32" or "bf16" (see
    :func:`~sb3_pnf.common.precision.choose_precision`, printed with ``verbose >= 1``); an explicit "bf16" on a device
    without native bf16 warns once.

    :param requested: "fp32", "bf16" or "auto"
    :param device: the training device
    :param time_precisions: seconds of the model's typical pass per precision; called only where the rule needs
        timings ("auto" on a device with native bf16)
    :param verbose: print the choice of "auto" when >= 1
    :return: the precision and the reason of the choice
    """
    capability = detect_capability(device)
    timings = time_precisions() if requested == "auto" and capability.native_bf16 else None
    precision, reason = choose_precision(requested, capability, timings)
    if requested != "auto" and precision == "bf16":
        warn_emulated_bf16(capability)
    if requested == "auto" and verbose >= 1:
        print(f"precision: {precision} ({reason})")
    return precision, reason


def critic_update_rows(batch_size: int, real_ratio: float, rho_s: str, cql_n_actions: int) -> int:
    """
    State-action rows of the critic update's fused pass (the bulk of a gradient step): the batch, and for each state
    the CQL term pushes down (the rollout part with ``rho_s="model"``, else all) three sets of ``cql_n_actions``.
    """
    n_real = round(batch_size * real_ratio)
    n_cql = batch_size - n_real if rho_s == "model" else batch_size
    return batch_size + 3 * cql_n_actions * n_cql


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
