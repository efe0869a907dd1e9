"""Perturb and Filter (Algorithm 2): properties of the augmentation and its ablations."""

from __future__ import annotations

import json
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY_KWARGS, collect_random_transitions
from gymnasium.wrappers import FlattenObservation
from hypothesis import given, settings
from hypothesis import strategies as st
from stable_baselines3.common.buffers import NStepReplayBuffer

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.envs import find_task, make_env
from sb3_pnf.pnf import PerturbationSpace, perturb_and_filter, perturbation_candidates, random_unit_directions
from sb3_pnf.pnf.augment import sample_step_sizes

OBS_DIM = 4
W = th.tensor([1.0, -2.0, 0.5, 3.0])


def linear_q(states: th.Tensor) -> th.Tensor:
    """Analytic critic Q(s, π(s)) = w·s: its state gradient is w everywhere."""
    return states @ W


def norm_uncertainty(states: th.Tensor) -> th.Tensor:
    return states.norm(dim=1)


@settings(max_examples=40, deadline=None)
@given(
    n_seen=st.integers(8, 200),
    aug_fraction=st.floats(0.0, 1.0),
    n_steps=st.integers(1, 4),
    delta_max=st.floats(1e-4, 1.0),
    perturbation=st.sampled_from(["qgrad", "random"]),
    sign=st.sampled_from(["both", "positive", "negative"]),
    quantiles=st.tuples(st.floats(0.0, 0.45), st.floats(0.55, 1.0)),
    seed=st.integers(0, 2**16),
)
def test_augmented_states_pass_the_filter_and_count_is_n_aug(
    n_seen, aug_fraction, n_steps, delta_max, perturbation, sign, quantiles, seed
):
    generator = th.Generator().manual_seed(seed)
    states = th.randn(n_seen, OBS_DIM, generator=generator)
    n_aug = int(aug_fraction * n_seen)
    result = perturb_and_filter(
        states,
        n_aug,
        uncertainty_fn=norm_uncertainty,
        q_value_fn=linear_q,
        n_steps=n_steps,
        delta_max=delta_max,
        perturbation=perturbation,
        sign=sign,
        filter_quantiles=quantiles,
        max_rounds=3,
        generator=generator,
    )
    assert result.states.shape == (n_aug, OBS_DIM)
    assert result.augmented.shape == (n_aug,)
    u = norm_uncertainty(result.states[result.augmented])
    assert ((u > result.stats.get("pnf/u_low", -1)) & (u < result.stats.get("pnf/u_high", 1e9))).all()
    if n_aug:
        seen_bounds = th.quantile(norm_uncertainty(states), th.tensor(quantiles))
        assert result.stats["pnf/u_low"] == pytest.approx(float(seen_bounds[0]), rel=1e-5)
        assert result.stats["pnf/u_high"] == pytest.approx(float(seen_bounds[1]), rel=1e-5)
        # The shortfall is filled with seen states, and reported.
        assert int((~result.augmented).sum()) == int(result.stats["pnf/shortfall"])
        assert result.stats["pnf/rounds"] <= 3


def _orthogonal_to_w(x: th.Tensor) -> th.Tensor:
    return x - ((x @ W) / (W @ W))[:, None] * W


def random_u(generator: th.Generator):
    """An uncertainty that ignores the state, so the filter keeps a random half whatever the move."""
    return lambda s: th.rand(len(s), generator=generator)


def test_qgrad_moves_states_along_the_gradient_with_the_sampled_eta():
    generator = th.Generator().manual_seed(0)
    # Seen states orthogonal to w: a candidate s + k * eta * w then shows its origin and its step exactly.
    states = _orthogonal_to_w(th.randn(300, OBS_DIM, generator=generator))
    result = perturb_and_filter(
        states, 200, uncertainty_fn=random_u(generator), q_value_fn=linear_q, n_steps=3,
        delta_max=0.1, filter_quantiles=(0.0, 1.0), max_rounds=5, generator=generator,
    )
    moved = result.states[result.augmented]
    assert len(moved) == 200
    # The move is purely along w: the orthogonal part is exactly a seen state ...
    gap = th.cdist(_orthogonal_to_w(moved), states, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values
    assert gap.max() < 1e-4
    # ... and the step along w is k * eta with k in {1, 2, 3}, |eta| < delta_max, both signs present.
    scale = (moved @ W) / (W @ W)
    assert (scale.abs() < 3 * 0.1 + 1e-6).all() and (scale > 0).any() and (scale < 0).any()


def test_qgrad_eta_is_fixed_across_steps():
    """With eta fixed per state, the n-th iterate of a linear critic sits at n * eta * w: distances in ratio 1:2:3."""
    states = th.zeros(1, OBS_DIM)
    iterates = []

    def recording_u(s):
        iterates.append(s.clone())
        return th.arange(len(s), dtype=th.float32)

    # n_aug 3: the filter sees all three iterates (it is given only as many candidates as n_aug needs)
    perturb_and_filter(states, 3, uncertainty_fn=recording_u, q_value_fn=linear_q, n_steps=3, delta_max=0.1,
                       filter_quantiles=(0.0, 1.0), max_rounds=1)
    candidates = iterates[1]  # [0] is the seen batch
    steps = (candidates @ W) / (W @ W)
    assert th.allclose(steps / steps[0], th.tensor([1.0, 2.0, 3.0]), atol=1e-5)


@pytest.mark.parametrize(("sign", "expected"), [("positive", 1), ("negative", -1)])
def test_sign_ablations_only_increase_or_only_decrease_q(sign, expected):
    generator = th.Generator().manual_seed(1)
    states = th.randn(400, OBS_DIM, generator=generator)
    # Uncertainty independent of Q so the filter does not select on the sign.
    result = perturb_and_filter(
        states, 400, uncertainty_fn=lambda s: s[:, 0] * 0 + th.rand(len(s), generator=generator),
        q_value_fn=linear_q, n_steps=2, delta_max=0.2, sign=sign, filter_quantiles=(0.0, 1.0), max_rounds=5,
        generator=generator,
    )
    eta = sample_step_sizes(1000, 0.2, sign, th.device("cpu"))
    assert ((eta * expected) >= 0).all()
    # Each augmented state came from a seen one by moving along sign * w: its Q exceeds (or falls below) the
    # Q of its nearest seen state along w. Check on the projection orthogonal to w: the move is purely along w.
    moved = result.states[result.augmented]
    origin_q = linear_q(states)
    projection = moved - ((moved @ W) / (W @ W))[:, None] * W
    seen_projection = states - ((states @ W) / (W @ W))[:, None] * W
    nearest = th.cdist(projection, seen_projection).argmin(dim=1)
    delta_q = linear_q(moved) - origin_q[nearest]
    assert (delta_q * expected > 0).all()


def test_random_directions_have_unit_norm_and_one_step():
    d = random_unit_directions(1000, 7, th.device("cpu"))
    assert th.allclose(d.norm(dim=1), th.ones(1000), atol=1e-5)
    states = th.randn(200, OBS_DIM)
    calls = []

    def u(s):
        calls.append(len(s))
        return s.norm(dim=1)

    result = perturb_and_filter(states, 50, uncertainty_fn=u, n_steps=4, delta_max=0.3, perturbation="random", max_rounds=3)
    assert calls[0] == 200 and result.stats["pnf/candidates"] == sum(calls[1:])
    # One step of length |eta| <= delta_max along a unit direction (n_steps is ignored): never further than delta_max.
    moved = result.states[result.augmented]
    nearest = th.cdist(moved, states, compute_mode="donot_use_mm_for_euclid_dist").min(dim=1).values
    assert len(moved) == 50 and (nearest <= 0.3 + 1e-5).all()


def _quadratic_q(scale: float):
    """A critic whose state gradient changes with the state and grows with ``scale`` (as Q's grows with rewards)."""
    return lambda s: scale * ((s**2).sum(dim=1) + s @ W)


def test_normalized_gradient_steps_move_exactly_eta_whatever_the_q_scale():
    """
    ``normalize_gradient``: each step is eta * g / |g|, so the k-th iterate lies at most k * |eta| from its seen state
    (exactly |eta| after the first step) and the candidates do not change when Q is scaled; raw steps grow with Q.
    """
    states = th.randn(200, OBS_DIM, generator=th.Generator().manual_seed(3))

    def candidates(scale: float, normalize: bool) -> th.Tensor:
        return perturbation_candidates(states, _quadratic_q(scale), n_steps=3, delta_max=0.2,
                                       generator=th.Generator().manual_seed(4), normalize_gradient=normalize)  # fmt: skip

    eta = sample_step_sizes(200, 0.2, "both", th.device("cpu"), th.Generator().manual_seed(4)).squeeze(1)
    unit = candidates(1.0, True)
    first, second, third = unit.split(200)
    th.testing.assert_close((first - states).norm(dim=1), eta.abs())
    for k, iterate in ((2, second), (3, third)):
        steps_so_far = (iterate - states).norm(dim=1)
        assert (steps_so_far <= k * eta.abs() + 1e-5).all() and (steps_so_far > 0).all()
    th.testing.assert_close(candidates(1000.0, True), unit, rtol=1e-4, atol=1e-4)
    # the paper's raw step: 1000 times the critic, 1000 times the first move
    raw_small, raw_large = candidates(1.0, False).split(200)[0], candidates(1000.0, False).split(200)[0]
    th.testing.assert_close((raw_large - states), 1000.0 * (raw_small - states), rtol=1e-3, atol=1e-3)


def test_normalized_gradient_measures_the_step_on_the_movable_dimensions():
    """With a mask and a tie (a goal held, a dependent copying its source) the unit step is |eta| over the movable
    dims, as :meth:`PerturbationSpace.distance` measures a move and as PnF-Rand's unit directions step."""
    space = PerturbationSpace([True, True, False, False], ties=[(2, 0)])
    states = th.randn(100, OBS_DIM, generator=th.Generator().manual_seed(5))
    moved = perturbation_candidates(states, _quadratic_q(50.0), n_steps=1, delta_max=0.3, space=space,
                                    generator=th.Generator().manual_seed(6), normalize_gradient=True)  # fmt: skip
    eta = sample_step_sizes(100, 0.3, "both", th.device("cpu"), th.Generator().manual_seed(6)).squeeze(1)
    th.testing.assert_close(space.distance(moved, states), eta.abs())
    th.testing.assert_close(moved[:, 3], states[:, 3])  # the goal stays
    th.testing.assert_close(moved[:, 2] - states[:, 2], moved[:, 0] - states[:, 0])  # the dependent follows


def test_normalized_gradient_of_a_flat_critic_is_no_step():
    """Where the critic is flat (zero gradient) the unit step is zero, not a division by zero."""
    states = th.randn(50, OBS_DIM, generator=th.Generator().manual_seed(7))
    moved = perturbation_candidates(states, lambda s: 0.0 * s.sum(dim=1), n_steps=2, delta_max=0.5,
                                    normalize_gradient=True)  # fmt: skip
    assert th.isfinite(moved).all() and th.equal(moved, states.repeat(2, 1))


def test_combopnf_normalize_gradient_trains_saves_and_checks_its_value(pendulum_data, tmp_path, monkeypatch):
    from sb3_pnf.pnf import combo_pnf

    calls = []
    real = combo_pnf.perturb_and_filter
    monkeypatch.setattr(combo_pnf, "perturb_and_filter", lambda *a, **kw: calls.append(kw) or real(*a, **kw))
    model = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, normalize_gradient=True, delta_max=0.05,
                     n_steps=2, seed=0, **{**TINY_KWARGS, "rollout_freq": 1000})  # fmt: skip
    model.learn(5)
    assert calls and all(kw["normalize_gradient"] is True for kw in calls)  # the rollouts' PnF takes the setting
    # every accepted state moved at most n_steps * delta_max (a raw step would scale with the critic)
    assert 0 < model._pnf_stats["pnf/mean_l2_distance"] <= 2 * 0.05
    model.save(tmp_path / "unit.zip")
    assert COMBOPnF.load(tmp_path / "unit.zip").normalize_gradient is True
    assert COMBOPnF("MlpPolicy", "Pendulum-v1", seed=0, **TINY_KWARGS).normalize_gradient is False  # the paper's
    with pytest.raises(ConfigurationError, match="normalize_gradient"):
        COMBOPnF("MlpPolicy", "Pendulum-v1", normalize_gradient="yes", **TINY_KWARGS)
    with pytest.warns(UserWarning, match="normalize_gradient is ignored"):
        COMBOPnF("MlpPolicy", "Pendulum-v1", normalize_gradient=True, perturbation="random", **TINY_KWARGS)


@pytest.mark.parametrize(("normalize", "hint"), [(False, "normalize_gradient=True"), (True, "Try another delta_max")])
def test_a_shortfall_says_what_to_change(pendulum_data, capsys, normalize, hint):
    """Steps far off the data fill PnF's start states with seen ones; verbose mode says so and what to try."""
    model = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, delta_max=1e4, normalize_gradient=normalize,
                     max_rounds=2, verbose=1, seed=0, **{**TINY_KWARGS, "rollout_freq": 1000})  # fmt: skip
    model.learn(5)
    assert model._pnf_stats["pnf/shortfall"] > 0
    assert hint in capsys.readouterr().out


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(delta_max=0.0), "delta_max"),
        (dict(delta_max=-1.0), "delta_max"),
        (dict(n_steps=0), "n_steps"),
        (dict(f_aug=1.5), "f_aug"),
        (dict(f_aug=-0.1), "f_aug"),
        (dict(filter_quantiles=(0.8, 0.2)), "filter_quantiles"),
        (dict(filter_quantiles=(0.0, 1.5)), "filter_quantiles"),
        (dict(perturbation="gradient"), "perturbation"),
        (dict(sign="up"), "sign"),
        (dict(uncertainty="variance"), "uncertainty"),
    ],
)
def test_bad_pnf_settings_are_rejected(pendulum_data, kwargs, message):
    with pytest.raises(ConfigurationError, match=message):
        COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, **{**TINY_KWARGS, **kwargs})


@pytest.mark.parametrize("uncertainty", ["max_deviation", "max_aleatoric", "ensemble_std"])
@pytest.mark.parametrize(("perturbation", "sign"), [("qgrad", "both"), ("random", "both"), ("qgrad", "negative")])
def test_combopnf_variants_run(pendulum_data, uncertainty, perturbation, sign):
    model = COMBOPnF(
        "MlpPolicy", "Pendulum-v1", dataset=pendulum_data, uncertainty=uncertainty, perturbation=perturbation,
        sign=sign, delta_max=0.05, seed=0, **{**TINY_KWARGS, "rollout_freq": 1000},
    )
    model.learn(5)
    stats = model._pnf_stats
    assert stats["pnf/n_aug"] == 250 and stats["pnf/u_low"] < stats["pnf/u_high"]
    assert len(model.model_buffer) > 0


@pytest.fixture(scope="module")
def maze_data() -> dict:
    """Random-action transitions of the real PointMaze UMaze task env (flat goal-conditioned observations)."""
    return collect_random_transitions("pointmaze-umaze-v0", 600)


@pytest.mark.parametrize("perturbation", ["qgrad", "random"])
def test_perturbed_maze_state_keeps_its_goal_and_achieved_goal_equal_to_position(maze_data, perturbation):
    model = COMBOPnF("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, perturbation=perturbation, **TINY_KWARGS)
    space = model.perturbation_space
    # Flat PointMaze: [achieved_goal 0-1, desired_goal 2-3, position 4-5, velocity 6-7]
    assert space.movable.tolist() == [False, False, False, False, True, True, True, True]
    assert model.perturb_mask == space.movable.tolist() and model.tied_dims == [[0, 4], [1, 5]]
    origin = model.dataset.observations[:200]
    assert th.equal(origin[:, 0:2], origin[:, 4:6])  # the env's own invariant
    candidates = perturbation_candidates(
        origin, model.policy_q_value, n_steps=3, delta_max=0.5, perturbation=perturbation, space=space
    )
    repeats = candidates.shape[0] // origin.shape[0]
    base = origin.repeat(repeats, 1)
    assert th.equal(candidates[:, 2:4], base[:, 2:4])  # the goal never moves
    assert th.allclose(candidates[:, 0:2], candidates[:, 4:6], atol=1e-6)  # achieved_goal stays the position
    assert (candidates[:, 4:8] - base[:, 4:8]).abs().amax() > 1e-3  # the agent's state does move

    # The whole augmentation, as the rollouts get it
    states = model._rollout_start_states(400)
    assert th.allclose(states[:, 0:2], states[:, 4:6], atol=1e-6)
    goals = th.as_tensor(np.unique(maze_data["observations"][:, 2:4], axis=0), dtype=th.float32)
    assert th.cdist(states[:, 2:4], goals).amin(dim=1).max() < 1e-6  # every goal is one of the dataset's


def test_perturb_mask_for_own_data(pendulum_data):
    mask = [True, True, False]
    model = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, perturb_mask=mask, **TINY_KWARGS)
    origin = model.dataset.observations[:50]
    candidates = perturbation_candidates(origin, model.policy_q_value, delta_max=0.5, space=model.perturbation_space)
    assert th.equal(candidates[:, 2], origin[:, 2]) and not th.equal(candidates[:, :2], origin[:, :2])
    assert COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, **TINY_KWARGS).perturbation_space.is_full
    with pytest.raises(ConfigurationError, match="3 dimensions"):
        COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, perturb_mask=[True, False], **TINY_KWARGS)
    with pytest.raises(ConfigurationError, match="dependent 0 must be masked out"):
        COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, perturb_mask=None, tied_dims=[(0, 1)], **TINY_KWARGS)


@pytest.mark.usefixtures("one_torch_thread")
def test_uncertainty_over_the_elites_by_default(pendulum_data):
    """
    By default PnF's filter takes u(s) over the elite members only: a non-elite member that predicts nonsense changes
    neither u(s) nor which perturbed start states are accepted, while an elite one changes both (and the same
    nonsense shows in u(s) over all members).
    """
    model = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **TINY_KWARGS)
    model.fit_dynamics()
    dynamics = model.dynamics
    elites = dynamics.elites.tolist()
    non_elite = next(i for i in range(dynamics.n_members) if i not in elites)
    states = model.dataset.observations[:500]

    def filtered() -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        th.manual_seed(7)  # the same draws of start states, step sizes and directions every time
        start_states = model._rollout_start_states(400).detach()
        with th.no_grad():
            u_filter = model._uncertainty(states)
            u_all = model.state_uncertainty(states, kind=model.uncertainty, members="all")
        return start_states, u_filter, u_all

    def predict_nonsense(member: int) -> None:
        with th.no_grad():  # its predicted next-state change far from every other member's
            dynamics.model.output_layer.bias[member, :, : dynamics.obs_dim] += 100.0

    starts, u, u_all = filtered()
    with th.no_grad():  # the estimator PnF filters on: the max deviation over the elites at π's deterministic action
        manual = dynamics.uncertainty(states, model.actor(states, deterministic=True), members="elites")
    assert th.equal(u, manual)
    unseen = th.cdist(starts, model.dataset.observations).amin(dim=1) > 0
    assert unseen.any()  # the filter accepted perturbed states
    predict_nonsense(non_elite)
    starts_after, u_after, u_all_after = filtered()
    assert th.equal(u_after, u) and th.equal(starts_after, starts)
    assert (u_all_after > u_all + 10.0).all()  # over all members the nonsense member dominates
    predict_nonsense(elites[0])
    starts_elite, u_elite, _ = filtered()
    assert (u_elite > u + 10.0).all() and not th.equal(starts_elite, starts)


def test_maze_rollouts_hold_the_goal_and_keep_achieved_goal_equal_to_position(maze_data):
    """The model is not asked for the goal: an evaluation episode keeps it, so the rollouts do too."""
    model = COMBO("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, **TINY_KWARGS)
    assert model.rollout_task_dims == [2, 3] and model.rollout_tied_dims == [[0, 4], [1, 5]]
    model.fit_dynamics()
    start = model.dataset.observations[:300]
    for step in model.model_rollout(start, horizon=3):
        assert th.equal(step.next_obs[:, 2:4], step.obs[:, 2:4])
        assert th.allclose(step.next_obs[:, 0:2], step.next_obs[:, 4:6], atol=1e-5)
    free = COMBO("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, rollout_task_dims=None, **TINY_KWARGS)
    assert free.rollout_task_dims == [] and free.rollout_tied_dims == []


def test_known_reward_for_maze_rollouts(maze_data, tmp_path):
    """reward_fn="auto" gives the maze's rollouts the env's sparse goal reward; None (default) the learned one."""
    model = COMBO("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, reward_fn="auto", **TINY_KWARGS)
    assert model.reward_fn == "pointmaze_sparse"
    model.fit_dynamics()
    start = model.dataset.observations[:300].clone()
    start[:100, 4:6] = start[:100, 2:4]  # a third of the balls on their goal: rewarded steps occur
    start[:100, 0:2] = start[:100, 2:4]
    steps = list(model.model_rollout(start, horizon=2))
    rewards = th.cat([step.rewards for step in steps])
    distance = th.cat([th.linalg.vector_norm(step.next_obs[:, 0:2] - step.next_obs[:, 2:4], dim=1) for step in steps])
    assert th.equal(rewards.squeeze(1), (distance <= 0.45).float()) and 0 < rewards.mean() < 1
    model.save(tmp_path / "model.zip")
    assert COMBO.load(tmp_path / "model.zip").reward_fn == "pointmaze_sparse"

    assert COMBO("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, **TINY_KWARGS).reward_fn is None
    # No task's reward is known for an env that is not a task: "auto" falls back to the learned reward
    pendulum = collect_random_transitions("Pendulum-v1", 200)
    assert COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum, reward_fn="auto", **TINY_KWARGS).reward_fn is None


def _raw_pointmaze() -> gym.Env:
    """gymnasium-robotics' own PointMaze, flattened as the docs show: its id names no task of sb3_pnf."""
    return FlattenObservation(gym.make("PointMaze_UMaze-v3", continuing_task=True, reset_target=False))


@pytest.mark.parametrize(
    "make", [lambda: make_env("pointmaze-umaze-v0"), _raw_pointmaze], ids=["make_env", "raw_PointMaze_UMaze-v3"]
)
def test_goal_handling_from_the_base_env_id(maze_data, make):
    """make_env's env reports the base id (PointMaze_UMaze-v3), a raw env too: both still keep the goal."""
    env = make()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the task is found: no warning
        model = COMBOPnF("MlpPolicy", env, dataset=maze_data, seed=0, perturbation="random", **TINY_KWARGS)
    assert model.task_spec() is not None and model.task_spec().family == "maze"
    assert model.perturb_mask == [False, False, False, False, True, True, True, True]
    assert model.tied_dims == [[0, 4], [1, 5]] and model.rollout_task_dims == [2, 3]
    states = model._rollout_start_states(300)
    goals = th.as_tensor(np.unique(maze_data["observations"][:, 2:4], axis=0), dtype=th.float32)
    assert th.cdist(states[:, 2:4], goals).amin(dim=1).max() < 1e-6
    assert th.allclose(states[:, 0:2], states[:, 4:6], atol=1e-6)
    env.close()


def test_task_from_the_dataset_name():
    assert find_task(None, "D4RL/pointmaze/umaze-v2").name == "pointmaze-umaze-v0"
    assert find_task("PointMaze_UMaze-v3", "pointmaze-umaze-v0").name == "pointmaze-umaze-v0"
    # a dataset of another env does not decide the task of this one
    assert find_task("Hopper-v5", "pointmaze-umaze-v0").family == "locomotion"
    assert find_task("Pendulum-v1", None) is None and find_task(None, None) is None


def test_goal_conditioned_env_without_a_task_warns(maze_data):
    """A Dict-observation env registered under an id no task knows: the goal would move, so say so."""
    env_id = "PointMazeNoTask-v0"
    if env_id not in gym.registry:
        gym.register(env_id, entry_point="gymnasium_robotics.envs.maze.point_maze:PointMazeEnv", max_episode_steps=300)
    env = FlattenObservation(gym.make(env_id, maze_map=[[1, 1, 1, 1], [1, 0, 0, 1], [1, 1, 1, 1]]))
    data = collect_random_transitions("pointmaze-umaze-v0", 200)
    with pytest.warns(UserWarning, match="goal-conditioned env"):
        model = COMBOPnF("MlpPolicy", env, dataset=data, seed=0, **TINY_KWARGS)
    assert all(model.perturb_mask)
    env.close()


def test_tied_dims_auto_keeps_the_tasks_ties_with_an_explicit_mask(maze_data):
    mask = [False, False, False, False, True, True, False, False]  # move the position only
    model = COMBOPnF("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, perturb_mask=mask, **TINY_KWARGS)
    assert model.perturb_mask == mask and model.tied_dims == [[0, 4], [1, 5]]
    # a mask that lets achieved_goal move on its own leaves that tie out (the user's explicit choice)
    free = [True, False, False, False, True, True, True, True]
    model = COMBOPnF("MlpPolicy", "pointmaze-umaze-v0", dataset=maze_data, seed=0, perturb_mask=free, **TINY_KWARGS)
    assert model.tied_dims == [[1, 5]]


@pytest.mark.usefixtures("one_torch_thread")
def test_diagnostics_use_the_same_members_for_every_algorithm():
    from sb3_pnf.training.callbacks import DynamicsDiagnosticsCallback

    # The band the diagnostics report is the quartiles of u(s) over the elites (max deviation, PnF's default filter)
    # at the dataset states, whatever the model's own filter: for COMBO (no filter) and for a COMBOPnF filtering on
    # another estimator, other members and other quantiles.
    other_filter = dict(uncertainty="ensemble_std", uncertainty_members="all", filter_quantiles=(0.1, 0.9))
    data = collect_random_transitions("Pendulum-v1", 1000)
    for cls, own in ((COMBO, {}), (COMBOPnF, other_filter)):
        model = cls("MlpPolicy", "Pendulum-v1", dataset=data, seed=0, **{**TINY_KWARGS, "rollout_freq": 10}, **own)
        callback = DynamicsDiagnosticsCallback(eval_freq=1, n_states=100, true_error=False)
        model.learn(1, callback=callback)
        states = model.dataset.observations  # fewer than the callback's n_reference: all of them
        with th.no_grad():
            actions = model.actor(states, deterministic=True)
            u = model.dynamics.uncertainty(states, actions, kind="max_deviation", members="elites")
        low, high = th.quantile(u, th.tensor([0.25, 0.75])).tolist()
        assert (callback.records["u_low"][-1], callback.records["u_high"][-1]) == pytest.approx((low, high), rel=1e-5)
    callback = DynamicsDiagnosticsCallback()
    with pytest.raises(ValueError, match="members"):
        DynamicsDiagnosticsCallback(members="best")


@pytest.mark.parametrize("use_filter", [False, True])
def test_several_steps_start_from_as_many_distinct_states_as_algorithm_2(use_filter):
    """
    With n_steps > 1, Algorithm 2 perturbs every seen state and subsamples the candidates that pass. The states kept
    must come from as many distinct seen states as that: perturbing only the few seen states that would yield n_aug
    candidates would bundle the iterates (4 per origin) and keep states of far fewer origins.
    """
    n, n_steps, n_aug = 4000, 4, 2000
    # Dimension 1 names each seen state and the Q-gradient (Q = s_0) moves dimension 0 only: a kept state's origin
    # is read off its dimension 1.
    states = th.stack([th.randn(n, generator=th.Generator().manual_seed(0)), th.arange(n, dtype=th.float32)], dim=1)
    uncertainty = lambda s: th.sin(7.0 * s[:, 0]) + s[:, 1] / n  # about half of the candidates pass
    result = perturb_and_filter(states, n_aug, uncertainty, lambda s: s[:, 0], n_steps=n_steps, delta_max=0.5,
                                use_filter=use_filter, generator=th.Generator().manual_seed(1))  # fmt: skip
    assert result.stats["pnf/shortfall"] == 0
    origins = result.states[:, 1].unique().numel()
    # Algorithm 2 keeps a uniform n_aug of the candidates that pass; whatever the acceptance rate, each of the
    # n * n_steps iterates is then kept with probability n_aug / (n * n_steps), and a seen state is the origin of a
    # kept state with probability 1 - (1 - 1/8)^4 = 0.414.
    # (This needs an origin's iterates to pass about independently: sin(7 s_0) with steps up to 0.5 decorrelates them.)
    expected = 1 - (1 - n_aug / (n * n_steps)) ** n_steps
    assert abs(origins / n - expected) < 0.02, (origins / n, expected)
    # the distance recorded is each kept state's from its own origin (only dimension 0 moves)
    moved = (result.states[:, 0] - states[result.states[:, 1].long(), 0]).abs()
    assert result.stats["pnf/mean_l2_distance"] == pytest.approx(float(moved.mean()), rel=1e-5)
    # the filter's cost stays what the missing states need: about 1.25 n_aug / rate candidates, not n * n_steps
    assert result.stats["pnf/candidates"] < 0.8 * n * n_steps
    assert result.stats["pnf/iterates"] == n * n_steps  # every seen state perturbed, every step


def test_later_rounds_filter_more_of_the_same_perturbations():
    """
    When the first round's candidates yield too few states, the next rounds filter more candidates of the same pass
    (each seen state perturbed once, with one step size) before any state is perturbed again: every kept state of
    one origin lies at k * eta of that origin, with a single eta, as in one iteration of Algorithm 2.
    """
    n, n_steps, n_aug = 2000, 4, 1000
    states = th.stack([th.randn(n, generator=th.Generator().manual_seed(2)), th.arange(n, dtype=th.float32)], dim=1)
    # The band (on the seen states' |s_0|) is narrow next to the moves: about a tenth of the candidates pass, far
    # below the first round's guess of one half, so several rounds are needed.
    result = perturb_and_filter(states, n_aug, lambda s: s[:, 0].abs(), lambda s: s[:, 0], n_steps=n_steps,
                                delta_max=3.0, generator=th.Generator().manual_seed(3))  # fmt: skip
    assert result.stats["pnf/rounds"] > 1 and result.stats["pnf/shortfall"] == 0
    assert result.stats["pnf/iterates"] == n * n_steps  # one pass: nothing perturbed twice
    offsets: dict[int, list[float]] = {}
    for kept in result.states:
        offsets.setdefault(int(kept[1]), []).append(float(kept[0] - states[int(kept[1]), 0]))
    ratios = {a / b for a in range(1, n_steps + 1) for b in range(1, n_steps + 1)}
    for moves in offsets.values():
        for move in moves[1:]:
            assert min(abs(move / moves[0] - r) for r in ratios) < 1e-3, moves


def test_filter_only_moves_no_state():
    """The Filter only control: every accepted state is a seen state from inside the band."""
    states = th.randn(300, OBS_DIM, generator=th.Generator().manual_seed(0))
    result = perturb_and_filter(states, 60, norm_uncertainty, perturbation="none", max_rounds=20)
    assert result.stats["pnf/mean_l2_distance"] == 0.0 and result.stats["pnf/shortfall"] == 0
    # each accepted state is one of the seen states, and inside the band
    assert (result.states[:, None] - states[None]).abs().sum(dim=2).amin(dim=1).max() == 0.0
    u = norm_uncertainty(result.states)
    assert bool(((u > result.stats["pnf/u_low"]) & (u < result.stats["pnf/u_high"])).all())


def test_perturb_only_rejects_none():
    """The Perturb only control: every candidate is kept, so one round of perturbations fills n_aug."""
    states = th.randn(300, OBS_DIM, generator=th.Generator().manual_seed(1))
    result = perturb_and_filter(states, 100, norm_uncertainty, linear_q, n_steps=2, delta_max=0.5, use_filter=False)
    assert result.stats["pnf/acceptance_rate"] == 1.0 and result.stats["pnf/rounds"] == 1
    assert result.stats["pnf/mean_l2_distance"] > 0 and bool(result.augmented.all())
    # with the filter, the same perturbations are rejected outside the band
    filtered = perturb_and_filter(states, 100, norm_uncertainty, linear_q, n_steps=2, delta_max=0.5)
    assert filtered.stats["pnf/acceptance_rate"] < 1.0


def test_controls_train(pendulum_data):
    for kwargs in (dict(perturbation="none"), dict(use_filter=False, n_steps=2)):
        model = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **kwargs, **TINY_KWARGS)
        model.learn(60)
        assert model._pnf_stats["pnf/n_aug"] > 0
    with pytest.raises(ConfigurationError, match="that is COMBO"):
        COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, perturbation="none", use_filter=False, **TINY_KWARGS)


def _rewrite_zip_data(source, target, edit) -> None:
    """Copy a model zip, its ``data`` JSON edited by ``edit(dict)``."""
    with zipfile.ZipFile(source) as old, zipfile.ZipFile(target, "w") as new:
        for item in old.infolist():
            content = old.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            new.writestr(item, content)


def test_n_steps_is_stored_as_n_steps_and_older_zips_load(tmp_path):
    """
    The perturbation steps are stored as ``n_steps``, the constructor's name, and SB3 sets up no n-step returns from
    it. A zip of the earlier layout (``perturb_steps`` for PnF's steps, ``n_steps`` SB3's 1) loads with its steps.
    """
    model = COMBOPnF("MlpPolicy", "Pendulum-v1", n_steps=3, seed=0, **TINY_KWARGS)
    assert model.n_steps == 3 and not issubclass(model.replay_buffer_class, NStepReplayBuffer)
    model.save(tmp_path / "new.zip")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*n_steps.*")  # SB3 warns when it ignores an n-step return
        loaded = COMBOPnF.load(tmp_path / "new.zip")
    assert loaded.n_steps == loaded.perturb_steps == 3 and "perturb_steps" not in vars(loaded)
    assert not issubclass(loaded.replay_buffer_class, NStepReplayBuffer)

    def to_earlier_layout(data: dict) -> None:
        assert data["n_steps"] == 3 and "perturb_steps" not in data
        data["perturb_steps"], data["n_steps"] = data["n_steps"], 1

    _rewrite_zip_data(tmp_path / "new.zip", tmp_path / "old.zip", to_earlier_layout)
    old = COMBOPnF.load(tmp_path / "old.zip")
    assert old.n_steps == 3 and "perturb_steps" not in vars(old)
    obs = np.zeros((4, 3), dtype=np.float32)
    assert (old.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]).all()
    assert COMBOPnF.load(tmp_path / "old.zip", n_steps=2).n_steps == 2  # a load keyword still wins
    old.save(tmp_path / "resaved.zip")  # saved again: the current layout
    with zipfile.ZipFile(tmp_path / "resaved.zip") as archive:
        data = json.loads(archive.read("data"))
    assert data["n_steps"] == 3 and "perturb_steps" not in data
