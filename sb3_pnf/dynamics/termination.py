"""
Static termination functions for model rollouts (torch ports of MOPO's ``static_fns``).

Every function has the signature ``fn(obs, act, next_obs) -> terminated`` with tensors of shape
``(N, obs_dim)``, ``(N, act_dim)``, ``(N, obs_dim)`` and returns a boolean tensor of shape ``(N, 1)`` on the
same device as ``next_obs``. Everything stays in torch so rollouts never leave the device.

Observation layout: gymnasium's ``Hopper-v5`` / ``Walker2d-v5`` with the default
``exclude_current_positions_from_observation=True`` (the same layout as D4RL's ``-v2`` datasets):
``obs[0]`` is the torso height ``z`` and ``obs[1]`` the torso angle.
"""

import re
from collections.abc import Callable

import torch as th

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]


def no_termination_fn(obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    Never terminates (HalfCheetah, PointMaze / maze2d, AdroitHandPen).

    :param obs: current observations ``(N, obs_dim)``
    :param act: actions ``(N, act_dim)``
    :param next_obs: predicted next observations ``(N, obs_dim)``
    :return: all-``False`` boolean tensor ``(N, 1)``
    """
    return th.zeros((next_obs.shape[0], 1), dtype=th.bool, device=next_obs.device)


def hopper_termination_fn(obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    Hopper: alive iff every entry is finite, ``|next_obs[1:]| < 100``, height ``> 0.7`` and ``|angle| < 0.2``.

    MOPO writes ``np.abs(next_obs[:, 1:] < 100)`` (the abs of a boolean, so large negative values never terminate);
    the intended ``|x| < 100`` is used here, matching gymnasium's ``healthy_state_range``.

    :param obs: current observations ``(N, obs_dim)``
    :param act: actions ``(N, act_dim)``
    :param next_obs: predicted next observations ``(N, obs_dim)``
    :return: boolean tensor ``(N, 1)``, ``True`` where the episode terminates
    """
    height = next_obs[:, 0]
    angle = next_obs[:, 1]
    not_done = (
        th.isfinite(next_obs).all(dim=-1) & (next_obs[:, 1:].abs() < 100).all(dim=-1) & (height > 0.7) & (angle.abs() < 0.2)
    )
    return (~not_done).unsqueeze(-1)


def walker2d_termination_fn(obs: th.Tensor, act: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """
    Walker2d: alive iff ``0.8 < height < 2.0`` and ``-1 < angle < 1`` (NaN compares false, so it terminates).

    :param obs: current observations ``(N, obs_dim)``
    :param act: actions ``(N, act_dim)``
    :param next_obs: predicted next observations ``(N, obs_dim)``
    :return: boolean tensor ``(N, 1)``, ``True`` where the episode terminates
    """
    height = next_obs[:, 0]
    angle = next_obs[:, 1]
    not_done = (height > 0.8) & (height < 2.0) & (angle > -1.0) & (angle < 1.0)
    return (~not_done).unsqueeze(-1)


# Keys are env *families*; a name is resolved to its family by tokenising, never by substring search
# (OfflineRL-Kit picks by substring, so 'pen' in 'maze2d-open' selects the pen function).
TERMINATION_FNS: dict[str, TerminationFn] = {
    "hopper": hopper_termination_fn,
    "walker2d": walker2d_termination_fn,
    "halfcheetah": no_termination_fn,
    "pointmaze": no_termination_fn,
    "maze2d": no_termination_fn,
    "pen": no_termination_fn,
    "adroithandpen": no_termination_fn,
}

_FAMILY_TOKEN = re.compile(r"[a-z][a-z0-9]*")


def termination_family(name: str) -> str:
    """
    Env family of an env / dataset name: the leading alphanumeric token, lower-cased.

    ``"Hopper-v5"`` -> ``"hopper"``, ``"walker2d-medium-v2"`` -> ``"walker2d"``, ``"maze2d-open-v0"`` -> ``"maze2d"``,
    ``"PointMaze_UMaze-v3"`` -> ``"pointmaze"``. Minari ids (``"mujoco/hopper/medium-v0"``, ``"D4RL/pen/human-v2"``)
    use their second-to-last path component, since the first one is a namespace.
    Digits are kept in the token because ``walker2d`` and ``maze2d`` contain them.

    :param name: env id, D4RL dataset name or Minari dataset id
    :return: the family key (possibly not a known one)
    """
    parts = [part for part in name.strip().split("/") if part]
    candidate = parts[-2] if len(parts) >= 2 else (parts[0] if parts else "")
    match = _FAMILY_TOKEN.match(candidate.lower())
    return match.group(0) if match else ""


def get_termination_fn(name: str | TerminationFn | None) -> TerminationFn:
    """
    Resolve a termination function.

    :param name: ``None`` (never terminates), a callable ``fn(obs, act, next_obs) -> (N, 1) bool`` (returned as is),
        or an env / dataset name whose family (see :func:`termination_family`) is a key of ``TERMINATION_FNS``.
    :return: the termination function
    """
    if name is None:
        return no_termination_fn
    if callable(name):
        return name
    if not isinstance(name, str):
        raise TypeError(f"termination_fn must be a name, a callable or None, got {type(name).__name__}")
    family = termination_family(name)
    if family not in TERMINATION_FNS:
        raise ValueError(
            f"No termination function for {name!r} (family {family!r}). Known families: {sorted(TERMINATION_FNS)}. "
            "Pass one of these names, None (never terminate) or a callable fn(obs, act, next_obs) -> (N, 1) bool tensor."
        )
    return TERMINATION_FNS[family]
