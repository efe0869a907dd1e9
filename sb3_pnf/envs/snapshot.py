"""A gymnasium MuJoCo env's whole state between two steps, to stop a run mid-episode and go on exactly where it was.

An online run (the SAC that D4RL's medium recipes are cut from) that is checkpointed and resumed must find its env
as it left it, or the resumed run is another run: the episode under way would be cut and the next resets would draw
other initial states. A snapshot holds what decides the env's future given the same actions:

* the simulator's integration state (MuJoCo's ``mjSTATE_INTEGRATION``: time, positions, velocities, actuator
  activations, controls, applied forces, mocap poses and the constraint solver's warm start, so that the next
  step gives the same numbers to the last bit);
* the env's random generator (the initial-state noise of every later reset);
* the elapsed steps of each ``TimeLimit`` in the wrapper chain.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

_PHYSICS = mujoco.mjtState.mjSTATE_INTEGRATION


def supports_snapshot(env: gym.Env) -> bool:
    """Whether the env simulates with MuJoCo (its unwrapped env holds an ``MjModel`` and an ``MjData``)."""
    base = env.unwrapped
    return isinstance(getattr(base, "model", None), mujoco.MjModel) and isinstance(getattr(base, "data", None), mujoco.MjData)


def _time_limits(env: gym.Env) -> list[gym.wrappers.TimeLimit]:
    limits, layer = [], env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.TimeLimit):
            limits.append(layer)
        layer = layer.env
    return limits


def take_snapshot(env: gym.Env) -> dict[str, Any]:
    """
    The env's state now (between two steps of an episode, or right after a reset).

    :raises TypeError: the env does not simulate with MuJoCo.
    """
    if not supports_snapshot(env):
        raise TypeError(f"{env} does not simulate with MuJoCo: its state cannot be saved to resume it exactly.")
    base = env.unwrapped
    physics = np.empty(mujoco.mj_stateSize(base.model, _PHYSICS), dtype=np.float64)
    mujoco.mj_getState(base.model, base.data, physics, _PHYSICS)
    return {
        "physics": physics,
        "np_random": base.np_random.bit_generator.state,
        "elapsed_steps": [limit._elapsed_steps for limit in _time_limits(env)],
    }


def restore_snapshot(env: gym.Env, snapshot: dict[str, Any]) -> None:
    """
    Put an env of the same id in the state of ``snapshot`` (:func:`take_snapshot`). The env must have been reset
    once (gymnasium refuses a step before the first reset); the reset's own state is overwritten.

    :raises ValueError: the snapshot is of another model (a state of another size) or another wrapper chain.
    """
    if not supports_snapshot(env):
        raise TypeError(f"{env} does not simulate with MuJoCo: a snapshot cannot be restored into it.")
    base = env.unwrapped
    physics = np.asarray(snapshot["physics"], dtype=np.float64)
    expected = mujoco.mj_stateSize(base.model, _PHYSICS)
    limits = _time_limits(env)
    if physics.size != expected or len(snapshot["elapsed_steps"]) != len(limits):
        raise ValueError(
            f"The snapshot holds a state of {physics.size} numbers and {len(snapshot['elapsed_steps'])} time limits; "
            f"{env} has {expected} and {len(limits)}: it was taken from another env."
        )
    mujoco.mj_setState(base.model, base.data, physics, _PHYSICS)
    base.np_random.bit_generator.state = snapshot["np_random"]
    for limit, elapsed in zip(limits, snapshot["elapsed_steps"], strict=True):
        limit._elapsed_steps = elapsed
