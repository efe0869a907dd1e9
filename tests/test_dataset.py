"""OfflineDataset and its loaders: formats, episode boundaries, action rescaling, bad input."""

from __future__ import annotations

import gymnasium as gym
import h5py
import numpy as np
import pytest
import torch as th
from conftest import TINY_KWARGS
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_pnf import COMBO, OfflineDataset
from sb3_pnf.common.errors import ConfigurationError, DatasetError
from sb3_pnf.data import load_hdf5, load_minari, load_npz, make_offline_dataset, save_hdf5
from sb3_pnf.data.loaders import flatten_observations, next_observations_within_episodes

PENDULUM = gym.make("Pendulum-v1")


def test_hdf5_and_npz_round_trip(pendulum_data, tmp_path):
    save_hdf5(pendulum_data, tmp_path / "data.hdf5")
    np.savez(tmp_path / "data.npz", **pendulum_data)
    for arrays in (load_hdf5(tmp_path / "data.hdf5"), load_npz(tmp_path / "data.npz")):
        for key in ("observations", "actions", "next_observations"):
            np.testing.assert_array_equal(arrays[key], pendulum_data[key])
        np.testing.assert_array_equal(arrays["timeouts"], pendulum_data["timeouts"])


def test_next_observations_never_cross_episodes():
    obs = np.arange(10, dtype=np.float32).reshape(10, 1)
    terminals = np.zeros(10, bool)
    timeouts = np.zeros(10, bool)
    terminals[3] = True  # episode 0..3 ends by termination
    timeouts[6] = True  # episode 4..6 ends by a timeout
    next_obs, keep = next_observations_within_episodes(obs, terminals, timeouts)
    # A timeout step has no successor in its episode: dropped; so is the file's last step (end of data).
    assert keep.tolist() == [True] * 6 + [False] + [True] * 2 + [False]
    assert next_obs[2, 0] == 3 and next_obs[4, 0] == 5 and next_obs[7, 0] == 8
    assert next_obs[3, 0] == 3  # terminal: placeholder, never the next episode's first state


def test_hdf5_without_next_observations(tmp_path, pendulum_data):
    arrays = {k: v for k, v in pendulum_data.items() if k != "next_observations"}
    save_hdf5(arrays, tmp_path / "d4rl.hdf5")
    loaded = load_hdf5(tmp_path / "d4rl.hdf5")
    ends = pendulum_data["timeouts"] | pendulum_data["terminals"]
    assert len(loaded["observations"]) == len(pendulum_data["observations"]) - int(pendulum_data["timeouts"].sum()) - (
        0 if ends[-1] else 1
    )
    np.testing.assert_array_equal(loaded["next_observations"][:100], pendulum_data["next_observations"][:100])


def test_minari_dict_observations_flatten_like_flatten_observation(tmp_path):
    import gymnasium_robotics
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    gym.register_envs(gymnasium_robotics)
    env = gym.make("PointMaze_UMaze-v3")
    flat_env = gym.wrappers.FlattenObservation(gym.make("PointMaze_UMaze-v3"))
    obs, _ = env.reset(seed=0)
    observations, actions, rewards = [obs], [], []
    for _ in range(20):
        action = env.action_space.sample()
        obs, reward, _terminated, _truncated, _info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
    buffer = EpisodeBuffer(
        id=0,
        observations={k: np.stack([o[k] for o in observations]) for k in observations[0]},
        actions=np.stack(actions),
        rewards=rewards,
        terminations=[False] * 20,
        truncations=[False] * 19 + [True],
    )
    dataset = minari.create_dataset_from_buffers("test/pointmaze-flatten-v0", [buffer], env=env)
    arrays = load_minari("test/pointmaze-flatten-v0")
    assert arrays["observations"].shape == (20, 8)
    expected = gym.spaces.flatten(env.observation_space, obs)
    np.testing.assert_allclose(arrays["next_observations"][-1], expected)
    assert flat_env.observation_space.shape == (8,)
    loaded = make_offline_dataset(dataset, flat_env.observation_space, flat_env.action_space)
    assert len(loaded) == 20
    assert flatten_observations({"b": np.ones((2, 1)), "a": np.zeros((2, 2))}).tolist() == [[0, 0, 1]] * 2


def test_replay_buffer_source():
    buffer = ReplayBuffer(100, PENDULUM.observation_space, PENDULUM.action_space, device="cpu")
    obs, _ = PENDULUM.reset(seed=0)
    for _ in range(30):
        action = PENDULUM.action_space.sample()
        next_obs, reward, terminated, truncated, _ = PENDULUM.step(action)
        buffer.add(obs, next_obs, action, reward, np.array([terminated or truncated]), [{"TimeLimit.truncated": truncated}])
        obs = next_obs
    dataset = make_offline_dataset(buffer, PENDULUM.observation_space, PENDULUM.action_space)
    assert len(dataset) == 30 and dataset.obs_dim == 3


def test_actions_rescaled_to_unit_range_and_fraction(pendulum_data):
    dataset = make_offline_dataset(pendulum_data, PENDULUM.observation_space, PENDULUM.action_space, dataset_fraction=0.25)
    assert len(dataset) == 500  # a contiguous prefix of 2000
    # Pendulum's actions live in [-2, 2]: stored in the policy's [-1, 1].
    np.testing.assert_allclose(dataset.actions.numpy(), pendulum_data["actions"][:500] / 2.0, atol=1e-6)
    batch = dataset.sample(32)
    assert batch.observations.shape == (32, 3) and batch.rewards.shape == (32, 1) and batch.dones.shape == (32, 1)


def _corrupt(data, key, fn):
    bad = {k: np.array(v, copy=True) for k, v in data.items()}
    bad[key] = fn(bad[key])
    return bad


@pytest.mark.parametrize(
    ("make_bad", "message"),
    [
        (lambda d: _corrupt(d, "observations", lambda x: np.where(np.arange(len(x))[:, None] == 5, np.nan, x)), "NaN or inf"),
        (lambda d: _corrupt(d, "rewards", lambda x: np.where(np.arange(len(x)) == 7, np.inf, x)), "NaN or inf"),
        (lambda d: _corrupt(_corrupt(d, "observations", lambda x: x[:, :2]), "next_observations", lambda x: x[:, :2]),
         "2 features"),
        (lambda d: _corrupt(d, "next_observations", lambda x: x[:, :2]), "next_observations like observations"),
        (lambda d: _corrupt(d, "actions", lambda x: np.concatenate([x, x], axis=1)), "shape"),
        (lambda d: _corrupt(d, "actions", lambda x: x * 10), "outside the env's action space"),
        (lambda d: _corrupt(d, "rewards", lambda x: x[:-3]), "rows"),
        (lambda d: {k: v for k, v in d.items() if k != "rewards"}, "missing"),
        (lambda d: {k: v[:0] for k, v in d.items()}, "empty"),
    ],
)
def test_bad_datasets_are_rejected_before_training(pendulum_data, make_bad, message):
    with pytest.raises(DatasetError, match=message):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=make_bad(pendulum_data), **TINY_KWARGS)


def test_unknown_minari_id_explains_download_and_generation():
    with pytest.raises(DatasetError, match="minari download D4RL/pointmaze/umaze-v2") as info:
        make_offline_dataset("D4RL/pointmaze/umaze-v2", PENDULUM.observation_space, PENDULUM.action_space)
    assert "python -m sb3_pnf.data collect" in str(info.value)


def test_truncated_hdf5_is_a_clear_error(pendulum_data, tmp_path):
    save_hdf5(pendulum_data, tmp_path / "data.hdf5")
    raw = (tmp_path / "data.hdf5").read_bytes()
    (tmp_path / "cut.hdf5").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        load_hdf5(tmp_path / "cut.hdf5")
    with h5py.File(tmp_path / "partial.hdf5", "w") as f:
        f.create_dataset("observations", data=np.zeros((4, 3)))
    with pytest.raises(DatasetError, match="missing key"):
        load_hdf5(tmp_path / "partial.hdf5")


def test_dict_observation_env_is_rejected_with_the_fix(pendulum_data):
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    with pytest.raises(ConfigurationError, match="FlattenObservation"):
        COMBO("MlpPolicy", gym.make("PointMaze_UMaze-v3"), dataset=pendulum_data)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(batch_size=0), "batch_size"),
        (dict(real_ratio=1.5), "real_ratio"),
        (dict(real_ratio=-0.1), "real_ratio"),
        (dict(rollout_batch_size=0), "rollout_batch_size"),
        (dict(rollout_length=0), "rollout_length"),
        (dict(rho_s="everything"), "rho_s"),
        (dict(real_ratio=1.0, rho_s="model"), "rho_s='model'"),
        (dict(cql_temperature=0.0), "cql_temperature"),
        (dict(precision="fp8"), "precision"),
        (dict(dataset_fraction=0.0), "dataset_fraction"),
    ],
)
def test_bad_hyperparameters_are_rejected(pendulum_data, kwargs, message):
    merged = {**TINY_KWARGS, **kwargs}
    with pytest.raises(ConfigurationError, match=message):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, **merged)


def test_offline_dataset_direct_construction_and_device():
    dataset = OfflineDataset(np.zeros((5, 2)), np.zeros((5, 1)), np.ones(5), np.zeros((5, 2)), np.zeros(5))
    assert dataset.rewards.shape == (5, 1) and dataset.truncations.sum() == 0
    assert dataset.to("cpu") is dataset
    assert dataset.sample(3).observations.dtype == th.float32


def test_minari_loads_are_cached_and_invalidated_when_the_data_changes(tmp_path):
    import os

    import minari

    from sb3_pnf.data.loaders import CACHE_NAME
    from sb3_pnf.data.store import ensure_dataset

    dataset_id = ensure_dataset("pointmaze-umaze-v0", steps=600, verbose=0)
    first = load_minari(dataset_id)
    data_path = minari.load_dataset(dataset_id).storage.data_path
    cache = data_path / CACHE_NAME if hasattr(data_path, "__truediv__") else os.path.join(data_path, CACHE_NAME)
    assert os.path.isfile(cache)
    # A stale cache (the dataset's files changed) is ignored and rebuilt.
    main = os.path.join(data_path, "main_data.hdf5")
    np.savez(cache, signature=np.zeros((1, 2), dtype=np.int64), **{k: v[:1] for k, v in first.items()})
    rebuilt = load_minari(dataset_id)
    assert all(np.array_equal(first[k], rebuilt[k]) for k in first)
    stat = os.stat(main)
    os.utime(main, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert all(np.array_equal(first[k], v) for k, v in load_minari(dataset_id).items())
    assert minari.load_dataset(dataset_id).total_steps == len(first["observations"])  # Minari still reads it


def test_collect_transitions_keeps_episodes_apart(pendulum_data):
    # Pendulum episodes are 200 steps: 2000 random steps are 10 episodes, each cut by a timeout.
    ends = pendulum_data["timeouts"] | pendulum_data["terminals"]
    assert ends.sum() == 10 and ends[199] and ends[-1]
    inside = ~ends[:-1]
    np.testing.assert_array_equal(pendulum_data["next_observations"][:-1][inside], pendulum_data["observations"][1:][inside])
    assert not np.allclose(pendulum_data["next_observations"][199], pendulum_data["observations"][200])
