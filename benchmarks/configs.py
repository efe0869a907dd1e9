"""Benchmark configurations (the reference, the study's sizes and their quick variants) and the models they build.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch as th


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    name: str
    env_id: str = "Walker2d-v5"
    net_arch: tuple[int, ...] = (256, 256, 256)
    n_critics: int = 2
    batch_size: int = 256
    cql_n_actions: int = 10
    real_ratio: float = 0.5
    # The reference figures were measured with the CQL push-down on model states only; kept so that they stay
    # comparable across versions (the library default is now "mix": see the `study` configuration for both).
    rho_s: str = "model"
    dynamics_members: int = 7
    dynamics_elites: int = 5
    dynamics_hidden: tuple[int, ...] = (200, 200, 200, 200)
    dynamics_weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    dataset_size: int = 50_000
    rollout_batch_size: int = 50_000
    rollout_length: int = 5
    model_retain_rollouts: int = 5
    pnf_n_steps: int = 4
    pnf_f_aug: float = 0.5
    # repetitions (medians are taken over the repeats; warm-up runs are not timed)
    step_warmup: int = 5
    step_chunk: int = 10
    step_repeats: int = 5
    rollout_warmup: int = 1
    rollout_repeats: int = 3
    dynamics_repeats: int = 2
    matmul_repeats: int = 7
    profile_steps: int = 3
    # memory check (its own subprocess)
    memory_dataset_size: int = 1_000_000
    memory_rollout_batch_size: int = 50_000
    memory_gradient_steps: int = 3


REFERENCE = BenchConfig(name="reference")
QUICK = BenchConfig(
    name="quick",
    net_arch=(32, 32),
    batch_size=32,
    cql_n_actions=2,
    dynamics_members=3,
    dynamics_elites=2,
    dynamics_hidden=(32, 32),
    dynamics_weight_decays=(2.5e-5, 5e-5, 1e-4),
    dataset_size=2_000,
    rollout_batch_size=500,
    step_warmup=2,
    step_chunk=3,
    step_repeats=3,
    rollout_repeats=2,
    dynamics_repeats=1,
    matmul_repeats=3,
    profile_steps=2,
    memory_dataset_size=20_000,
    memory_rollout_batch_size=500,
    memory_gradient_steps=2,
)


# ----------------------------------------------------------------------------------------------------- study configuration
@dataclasses.dataclass(frozen=True)
class StudyShape:
    """An env of the study, for its spaces: the dataset is synthetic random arrays of those shapes."""

    name: str
    env_id: str
    obs_dim: int
    act_dim: int


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """
    ``--config study``: the sizes of ``studies/cpu.yml`` (``tests/test_benchmark.py`` checks that they agree), one torch
    thread per run as the study runs them (``cpus_per_run: 1``), so every rate is a rate per core.
    """

    name: str = "study"
    shapes: tuple[StudyShape, ...] = (
        StudyShape("pointmaze", "pointmaze-umaze-v0", 8, 2),
        StudyShape("walker2d", "walker2d-medium-replay-v0", 17, 6),
    )
    rho_s: tuple[str, ...] = ("model", "mix")
    net_arch: tuple[int, ...] = (128, 128)
    batch_size: int = 128
    learning_rate: float = 1e-3
    actor_learning_rate: float = 3e-4
    cql_weight: float = 0.5
    cql_n_actions: int = 4
    real_ratio: float = 0.5
    rollout_batch_size: int = 5000
    rollout_length: int = 5
    rollout_freq: int = 1000
    dynamics_hidden: tuple[int, ...] = (200, 200, 200)
    dynamics_weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 1e-4)
    pnf_f_aug: float = 0.5
    pnf_n_steps: int = 4
    dataset_size: int = 20_000
    threads: int = 1
    # repetitions: the models of one shape are alternated round by round, the best round of each is reported
    step_warmup: int = 20
    step_chunk: int = 100
    step_rounds: int = 7
    rollout_repeats: int = 3
    matmul_repeats: int = 5
    profile_steps: int = 30


STUDY = StudyConfig()
QUICK_STUDY = StudyConfig(
    name="quick-study",
    dataset_size=2_000,
    rollout_batch_size=500,
    step_warmup=2,
    step_chunk=5,
    step_rounds=2,
    rollout_repeats=1,
    matmul_repeats=2,
    profile_steps=2,
)


def make_env(env_id: str):
    import gymnasium as gym

    return gym.make(env_id)


def synthetic_dataset(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    """
    Random D4RL-style arrays of ``n`` transitions (timing only: the values do not matter to the cost).

    Walker2d's termination function reads the torso height obs[0] and angle obs[1]: they are drawn inside the
    healthy range (and next states are close to the states) so that the fitted model's rollouts run their full
    horizon, as they mostly do on real data.
    """
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    if obs_dim >= 2:
        obs[:, 0] = rng.uniform(1.1, 1.5, n)
        obs[:, 1] = rng.uniform(-0.3, 0.3, n)
    next_obs = obs + np.float32(0.01) * rng.standard_normal((n, obs_dim), dtype=np.float32)
    return {
        "observations": obs,
        "actions": rng.uniform(-1.0, 1.0, (n, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(n, dtype=np.float32),
        "next_observations": next_obs,
        "terminals": np.zeros(n, dtype=np.float32),
    }


def build_model(
    cfg: BenchConfig,
    env: Any,
    dataset: Any,
    precision: str,
    device: th.device,
    pnf: bool = False,
    dynamics: Any = None,
    rollout_batch_size: int | None = None,
    seed: int = 0,
):
    """COMBO / COMBOPnF of the configuration through the public API (see :func:`_silent_model`)."""
    kwargs: dict[str, Any] = {
        "dataset": dataset,
        "batch_size": cfg.batch_size,
        "real_ratio": cfg.real_ratio,
        "rho_s": cfg.rho_s,
        "cql_n_actions": cfg.cql_n_actions,
        "rollout_batch_size": rollout_batch_size or cfg.rollout_batch_size,
        "rollout_length": cfg.rollout_length,
        "model_retain_rollouts": cfg.model_retain_rollouts,
        "precision": precision,
        "device": device,
        "seed": seed,
        "policy_kwargs": {"net_arch": list(cfg.net_arch), "n_critics": cfg.n_critics},
    }
    dynamics_kwargs = {
        "n_members": cfg.dynamics_members,
        "n_elites": cfg.dynamics_elites,
        "hidden_sizes": list(cfg.dynamics_hidden),
        "weight_decays": list(cfg.dynamics_weight_decays),
    }
    return _silent_model(cfg, env, kwargs, dynamics, dynamics_kwargs, pnf)


def fit_one_epoch(model: Any) -> dict[str, Any]:
    data = model.dataset
    return model.dynamics.fit(data.observations, data.actions, data.next_observations, data.rewards, max_epochs=1)


def build_study_model(
    cfg: StudyConfig, env: Any, dataset: Any, rho_s: str, precision: str, device: th.device, pnf: bool, dynamics: Any
) -> Any:
    """A COMBO / COMBOPnF of the study's sizes with a silent logger."""
    kwargs: dict[str, Any] = {
        "dataset": dataset,
        "batch_size": cfg.batch_size,
        "learning_rate": cfg.learning_rate,
        "actor_learning_rate": cfg.actor_learning_rate,
        "cql_weight": cfg.cql_weight,
        "cql_n_actions": cfg.cql_n_actions,
        "real_ratio": cfg.real_ratio,
        "rho_s": rho_s,
        "rollout_batch_size": cfg.rollout_batch_size,
        "rollout_length": cfg.rollout_length,
        "rollout_freq": cfg.rollout_freq,
        "precision": precision,
        "device": device,
        "seed": 0,
        "policy_kwargs": {"net_arch": list(cfg.net_arch)},
    }
    dynamics_kwargs = {"hidden_sizes": list(cfg.dynamics_hidden), "weight_decays": list(cfg.dynamics_weight_decays)}
    return _silent_model(cfg, env, kwargs, dynamics, dynamics_kwargs, pnf)


def _silent_model(
    cfg: BenchConfig | StudyConfig,
    env: Any,
    kwargs: dict[str, Any],
    dynamics: Any,
    dynamics_kwargs: dict[str, Any],
    pnf: bool,
) -> Any:
    """
    COMBO, or COMBOPnF with the configuration's PnF settings, on the given dynamics model (or a new one of
    ``dynamics_kwargs``), with a silent logger so that ``train()`` can be called directly.
    """
    from stable_baselines3.common.logger import configure

    from sb3_pnf import COMBO, COMBOPnF

    kwargs = {**kwargs, **({"dynamics": dynamics} if dynamics is not None else {"dynamics_kwargs": dynamics_kwargs})}
    if pnf:
        kwargs.update(f_aug=cfg.pnf_f_aug, n_steps=cfg.pnf_n_steps)
    model = (COMBOPnF if pnf else COMBO)("MlpPolicy", env, **kwargs)
    model.set_logger(configure(None, []))
    return model
