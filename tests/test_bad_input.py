"""
Bad input, in one module: NaN/inf, wrong shapes, wrong dtypes, inconsistent lengths, empty datasets, truncated
or foreign files, a Minari dataset of another env, bad hyperparameters, model zips of other algorithms.

Each raises a documented exception (:class:`DatasetError`, :class:`ConfigurationError`, :class:`CheckpointError`,
``FileNotFoundError``; see docs/reliability.md) whose message says what to do, and leaves every file as it was.
A hypothesis fuzz test drives the dataset loader (arrays and files) with arbitrary input.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY_KWARGS
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from stable_baselines3 import PPO, SAC

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.common.errors import CheckpointError, ConfigurationError, DatasetError
from sb3_pnf.data import loaders, make_offline_dataset, save_hdf5
from sb3_pnf.training.checkpoints import AtomicCheckpointCallback, load_checkpoint, save_checkpoint

FAST = {**TINY_KWARGS, "rollout_freq": 10, "cql_n_actions": 2}
PENDULUM = gym.make("Pendulum-v1")
OBS_SPACE, ACT_SPACE = PENDULUM.observation_space, PENDULUM.action_space


@pytest.fixture(autouse=True)
def _one_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


# The Minari loader may cache a valid Minari dataset's flat arrays next to its files: a derived file, not user data.
DERIVED_CACHE = getattr(loaders, "CACHE_NAME", None)


def _snapshot(*folders: Path) -> dict[str, tuple[int, str]]:
    state = {}
    for folder in folders:
        for path in sorted(Path(folder).rglob("*")):
            if path.name == DERIVED_CACHE:
                continue
            if path.is_file():
                state[str(path)] = (path.stat().st_mtime_ns, hashlib.sha256(path.read_bytes()).hexdigest())
            else:
                state[str(path)] = (0, "dir")
    return state


@contextlib.contextmanager
def disk_unchanged(*folders: Path) -> Iterator[None]:
    """Nothing under ``folders`` (the inputs, the Minari root) is created, removed or modified."""
    roots = [*folders, Path(os.environ["MINARI_DATASETS_PATH"])]
    before = _snapshot(*roots)
    yield
    after = _snapshot(*roots)
    assert after == before, f"files changed: {sorted(set(after) ^ set(before)) or 'contents'}"


def _with(data: dict[str, np.ndarray], key: str, value) -> dict:
    bad = {k: np.array(v, copy=True) for k, v in data.items()}
    bad[key] = value(bad[key]) if callable(value) else value
    return bad


def _poke(value: float, key: str, row: int = 5) -> Callable[[dict], dict]:
    def make(data: dict) -> dict:
        array = np.array(data[key], dtype=np.float64, copy=True)
        array[row] = value
        return _with(data, key, array)

    return make


# ---------------------------------------------------------------------------------------------------- datasets
BAD_DATASETS = {
    # NaN / inf
    "nan_observation": (_poke(np.nan, "observations"), "NaN or inf.*Clean or drop"),
    "inf_next_observation": (_poke(np.inf, "next_observations"), "NaN or inf.*Clean or drop"),
    "nan_action": (_poke(np.nan, "actions"), "NaN or inf"),
    "inf_reward": (_poke(-np.inf, "rewards"), "NaN or inf"),
    # wrong shapes
    "fewer_features": (
        lambda d: _with(_with(d, "observations", lambda x: x[:, :2]), "next_observations", lambda x: x[:, :2]),
        "2 features.*Use the dataset recorded for this env",
    ),
    "wide_actions": (lambda d: _with(d, "actions", lambda x: np.concatenate([x, x], 1)), "shape.*action space"),
    "image_observations": (lambda d: _with(d, "observations", lambda x: x[:, :, None]), "flat vectors.*Flatten"),
    "next_observations_shape": (lambda d: _with(d, "next_observations", lambda x: x[:, :2]), "next_observations"),
    "actions_outside_space": (lambda d: _with(d, "actions", lambda x: x * 10), "clip_actions=True"),
    # wrong dtypes
    "text_observations": (lambda d: _with(d, "observations", lambda x: np.full(x.shape, "n/a")), "dtype"),
    "numeric_strings": (lambda d: _with(d, "observations", lambda x: x.astype(str)), "dtype"),
    "complex_rewards": (lambda d: _with(d, "rewards", lambda x: x.astype(np.complex64)), "dtype"),
    "object_actions": (lambda d: _with(d, "actions", lambda x: x.astype(object)), "dtype"),
    "ragged_observations": (
        lambda d: {**d, "observations": [np.zeros(3)] * 10 + [np.zeros(2)] * (len(d["observations"]) - 10)},
        "same shape",
    ),
    "none_observations": (lambda d: {**d, "observations": None}, "missing"),
    "scalar_rewards": (lambda d: {**d, "rewards": np.float32(1.0)}, "one row per transition"),
    # inconsistent lengths
    "short_rewards": (lambda d: _with(d, "rewards", lambda x: x[:-3]), "rows"),
    "short_terminals": (lambda d: _with(d, "terminals", lambda x: x[:-1]), "rows"),
    "long_next_observations": (lambda d: _with(d, "next_observations", lambda x: np.concatenate([x, x[:4]])), "rows"),
    # empty / missing
    "empty": (lambda d: {k: v[:0] for k, v in d.items()}, "empty.*at least one transition"),
    "no_arrays": (lambda d: {}, "empty|missing"),
    "missing_actions": (lambda d: {k: v for k, v in d.items() if k != "actions"}, "missing.*actions"),
}


@pytest.mark.parametrize("case", sorted(BAD_DATASETS))
def test_bad_dataset_arrays(case, pendulum_data, tmp_path):
    make_bad, message = BAD_DATASETS[case]
    bad = make_bad(pendulum_data)
    with disk_unchanged(tmp_path), pytest.raises(DatasetError, match=message):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=bad, tensorboard_log=str(tmp_path / "tb"), **FAST)


def _truncate(path: Path, fraction: float = 0.5) -> Path:
    raw = path.read_bytes()
    cut = path.with_name("cut_" + path.name)
    cut.write_bytes(raw[: int(len(raw) * fraction)])
    return cut


def _bad_files(folder: Path, data: dict[str, np.ndarray]) -> dict[str, tuple[Path | str, str]]:
    hdf5 = save_hdf5(data, folder / "data.hdf5")
    npz = folder / "data.npz"
    np.savez(npz, **data)
    (folder / "garbage.hdf5").write_bytes(b"not an hdf5 file at all")
    (folder / "data.csv").write_text("observations,actions\n1,2\n")
    np.savez(folder / "pickled.npz", **{**data, "observations": np.array([object()] * len(data["rewards"]))})
    return {
        "truncated_hdf5": (_truncate(hdf5), "truncated or corrupt"),
        "garbage_hdf5": (folder / "garbage.hdf5", "truncated or corrupt"),
        "truncated_npz": (_truncate(npz, 0.6), "truncated or corrupt"),
        "pickled_npz": (folder / "pickled.npz", "Could not read npz"),
        "unknown_suffix": (folder / "data.csv", r"unknown type.*\.hdf5"),
        "missing_file": (folder / "nowhere.hdf5", "does not exist"),
        "unknown_minari_id": ("nobody/nothing-v0", "minari download"),
    }


@pytest.mark.parametrize(
    "case",
    ["truncated_hdf5", "garbage_hdf5", "truncated_npz", "pickled_npz", "unknown_suffix", "missing_file", "unknown_minari_id"],
)
def test_bad_dataset_files(case, pendulum_data, tmp_path):
    source, message = _bad_files(tmp_path, pendulum_data)[case]
    with disk_unchanged(tmp_path), pytest.raises(DatasetError, match=message):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=source, **FAST)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_minari_dataset_of_another_env(tmp_path):
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    env = gym.make("MountainCarContinuous-v0")
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    observations, actions, rewards = [obs], [], []
    for _ in range(30):
        action = env.action_space.sample()
        obs, reward, *_ = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
    episode = EpisodeBuffer(
        id=0,
        observations=np.stack(observations),
        actions=np.stack(actions),
        rewards=rewards,
        terminations=[False] * 30,
        truncations=[False] * 29 + [True],
    )
    minari.create_dataset_from_buffers("test/mountaincar-random-v0", [episode], env=env)
    with disk_unchanged(tmp_path), pytest.raises(DatasetError, match=r"2 features.*Use the dataset recorded for this env"):
        COMBO("MlpPolicy", "Pendulum-v1", dataset="test/mountaincar-random-v0", **FAST)


# ---------------------------------------------------------------------------------------------------- hyperparameters
BAD_HYPERPARAMETERS = [
    ("batch_size", 0),
    ("batch_size", 64.5),
    ("tau", "soft"),
    ("tau", 0.0),
    ("gamma", float("nan")),
    ("gamma", 1.5),
    ("real_ratio", 1.5),
    ("cql_weight", None),
    ("cql_weight", float("inf")),
    ("cql_n_actions", 0),
    ("cql_temperature", 0.0),
    ("rho_s", "everything"),
    ("precision", "fp8"),
    ("rollout_freq", True),
    ("rollout_batch_size", 0),
    ("rollout_length", 2.5),
    ("model_retain_rollouts", -1),
    ("rollout_obs_bound", 0.0),
    ("dataset_fraction", 0.0),
    ("learning_rate", "fast"),
    ("actor_learning_rate", -1e-4),
    ("ent_coef", "sometimes"),
    ("ent_coef", -0.1),
    ("target_entropy", "high"),
    ("target_update_interval", 0),
    ("termination_fn", "no-such-env"),
    ("reward_fn", "no-such-reward"),
    ("dynamics_kwargs", {"n_members": 2, "n_elites": 3}),
    ("dynamics_kwargs", {"hidden": 3}),
]


@pytest.mark.parametrize(("name", "value"), BAD_HYPERPARAMETERS, ids=[f"{n}={v!r}" for n, v in BAD_HYPERPARAMETERS])
def test_bad_hyperparameters(name, value, pendulum_data, tmp_path):
    kwargs = {**FAST, name: value}
    with (
        disk_unchanged(tmp_path),
        pytest.raises(ConfigurationError, match=name if name != "termination_fn" else "termination"),
    ):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, tensorboard_log=str(tmp_path), **kwargs)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(f_aug=1.5), "f_aug"),
        (dict(n_steps=0), "n_steps"),
        (dict(delta_max=-0.1), "delta_max"),
        (dict(perturbation="gaussian"), "perturbation"),
        (dict(sign="sideways"), "sign"),
        (dict(filter_quantiles=(0.9, 0.1)), "filter_quantiles"),
        (dict(uncertainty="vibes"), "uncertainty"),
    ],
)
def test_bad_pnf_hyperparameters(kwargs, message, pendulum_data):
    with pytest.raises(ConfigurationError, match=message):
        COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, **{**FAST, **kwargs})


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(save_freq=0), "save_freq"),
        (dict(save_freq=10, keep_last=0), "keep_last"),
        (dict(save_freq=5, max_failures=0), "max"),
    ],
)
def test_bad_checkpoint_settings(kwargs, message, tmp_path):
    with disk_unchanged(tmp_path), pytest.raises(ConfigurationError, match=message):
        AtomicCheckpointCallback(save_path=tmp_path / "ckpt", **kwargs)


@pytest.mark.parametrize("total", [-1, 2.5, "100"])
def test_bad_total_timesteps(total, pendulum_data):
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, **FAST)
    with pytest.raises(ConfigurationError, match="total_timesteps"):
        model.learn(total)


# ---------------------------------------------------------------------------------------------------- model files
@pytest.fixture(scope="module")
def model_files(pendulum_data, tmp_path_factory) -> Iterator[dict[str, Path]]:
    threads = th.get_num_threads()
    th.set_num_threads(1)  # tiny networks; restored for the worker's later tests
    folder = tmp_path_factory.mktemp("models")
    SAC("MlpPolicy", PENDULUM, buffer_size=10, policy_kwargs=dict(net_arch=[8])).save(folder / "sac.zip")
    PPO("MlpPolicy", PENDULUM, n_steps=8, batch_size=8, policy_kwargs=dict(net_arch=[8])).save(folder / "ppo.zip")
    combo = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **FAST)
    combo.learn(10)
    combo.save(folder / "combo.zip")
    save_checkpoint(combo, folder / "combo_checkpoint.zip")
    pnf = COMBOPnF("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **FAST)
    pnf.learn(10)
    save_checkpoint(pnf, folder / "pnf_checkpoint.zip")
    _truncate(folder / "combo.zip", 0.7)
    (folder / "notes.zip").write_text("this is a text file")
    with zipfile.ZipFile(folder / "other.zip", "w") as archive:
        archive.writestr("readme.txt", "a zip, but not a model")
    EnsembleDynamics = type(combo.dynamics)
    EnsembleDynamics(5, 1, hidden_sizes=(8,), weight_decays=(0.0, 0.0)).save(folder / "dynamics_5d.pt")
    (folder / "garbage.pt").write_bytes(b"\x00" * 64)
    yield {p.name: p for p in folder.iterdir()}
    th.set_num_threads(threads)


BAD_MODEL_FILES = [
    ("sac.zip", COMBO, CheckpointError, r"another algorithm.*stable_baselines3\.sac.*SAC\.load"),
    ("ppo.zip", COMBOPnF, CheckpointError, "another algorithm"),
    ("combo.zip", COMBOPnF, CheckpointError, "saved by COMBO, not COMBOPnF: load it with COMBO.load"),
    ("pnf_checkpoint.zip", COMBO, CheckpointError, "saved by COMBOPnF"),
    ("cut_combo.zip", COMBO, CheckpointError, "truncated or corrupt"),
    ("notes.zip", COMBO, CheckpointError, "truncated or corrupt"),
    ("other.zip", COMBO, CheckpointError, "not a Stable-Baselines3 model"),
    ("missing.zip", COMBO, FileNotFoundError, "Check the path"),
]


@pytest.mark.parametrize(
    ("name", "cls", "error", "message"), BAD_MODEL_FILES, ids=[f"{c[1].__name__}.load({c[0]})" for c in BAD_MODEL_FILES]
)
def test_model_zip_of_another_algorithm_or_broken(name, cls, error, message, model_files, pendulum_data):
    path = model_files.get(name, next(iter(model_files.values())).with_name(name))
    with disk_unchanged(path.parent), pytest.raises(error, match=message):
        cls.load(path, dataset=pendulum_data)


def test_load_checkpoint_refuses_plain_zips_and_foreign_checkpoints(model_files, pendulum_data):
    folder = model_files["combo_checkpoint.zip"].parent
    with disk_unchanged(folder):
        with pytest.raises(CheckpointError, match=r"no checkpoint manifest.*COMBO\.load"):
            load_checkpoint(model_files["sac.zip"])
        with pytest.raises(CheckpointError, match="saved by COMBOPnF"):
            load_checkpoint(model_files["pnf_checkpoint.zip"], algorithm_class=COMBO)
        assert type(load_checkpoint(model_files["pnf_checkpoint.zip"], dataset=pendulum_data)) is COMBOPnF


@pytest.mark.parametrize(
    ("name", "error", "message"),
    [("dynamics_5d.pt", ConfigurationError, "obs_dim=5"), ("garbage.pt", ValueError, "not a saved EnsembleDynamics model")],
)
def test_dynamics_file_of_another_env_or_broken(name, error, message, model_files, pendulum_data):
    with disk_unchanged(model_files[name].parent), pytest.raises(error, match=message):
        COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, dynamics=str(model_files[name]), **FAST)


# ---------------------------------------------------------------------------------------------------- fuzz
ALL_DTYPES = ["float32", "float64", "float16", "int64", "uint8", "bool", "complex64", "str", "object"]


@st.composite
def dataset_arrays(draw) -> dict:
    n = draw(st.integers(0, 12))
    obs_dim = draw(st.sampled_from([3, 3, 3, 2, 4]))
    act_dim = draw(st.sampled_from([1, 1, 1, 2]))
    floats = st.floats(-3.0, 3.0, width=32) | st.sampled_from([np.nan, np.inf, -np.inf, 1e39, 0.0])

    def array(shape: tuple[int, ...]) -> np.ndarray:
        return draw(hnp.arrays(np.float64, shape, elements=floats))

    arrays = {
        "observations": array((n, obs_dim)),
        "actions": array((n, act_dim)),
        "rewards": array((n,)),
        "next_observations": array((n, obs_dim)),
        "terminals": draw(hnp.arrays(np.bool_, (n,))),
    }
    if draw(st.booleans()):
        arrays["timeouts"] = draw(hnp.arrays(np.bool_, (n,)))
    for key in draw(st.lists(st.sampled_from(sorted(arrays)), max_size=3, unique=True)):
        change = draw(st.sampled_from(["dtype", "length", "ndim", "drop", "none", "list"]))
        value = arrays[key]
        if change == "dtype":
            arrays[key] = value.astype(draw(st.sampled_from(ALL_DTYPES)))
        elif change == "length":
            arrays[key] = (
                value[: draw(st.integers(0, max(n - 1, 0)))] if draw(st.booleans()) else np.concatenate([value, value])
            )
        elif change == "ndim":
            arrays[key] = value[..., None] if draw(st.booleans()) else value.reshape(-1)
        elif change == "drop":
            del arrays[key]
        elif change == "none":
            arrays[key] = None
        else:
            arrays[key] = [list(row) if np.ndim(row) else row for row in value]
    return arrays


def _check_valid(dataset) -> None:
    assert len(dataset) >= 1
    assert dataset.observations.shape == dataset.next_observations.shape == (len(dataset), 3)
    assert dataset.actions.shape == (len(dataset), 1) and dataset.rewards.shape == (len(dataset), 1)
    for tensor in (dataset.observations, dataset.actions, dataset.rewards, dataset.next_observations):
        assert tensor.dtype == th.float32 and bool(th.isfinite(tensor).all())
    assert bool((dataset.actions.abs() <= 1.0).all())


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(arrays=dataset_arrays(), clip=st.booleans())
def test_fuzz_dataset_arrays_loader(arrays, clip):
    """Any input: either a valid dataset (finite float32, right shapes, actions in [-1, 1]) or a DatasetError."""
    try:
        dataset = make_offline_dataset(arrays, OBS_SPACE, ACT_SPACE, clip_actions=clip)
    except DatasetError as error:
        assert len(str(error)) > 20
        return
    _check_valid(dataset)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 40),
    fmt=st.sampled_from(["hdf5", "npz"]),
    cut=st.one_of(st.none(), st.floats(0.0, 0.999)),
    flip=st.one_of(st.none(), st.integers(0, 1 << 20)),
    drop=st.sampled_from([None, "next_observations", "terminals", "actions"]),
)
def test_fuzz_dataset_files(n, fmt, cut, flip, drop):
    """D4RL HDF5 / npz files, possibly cut short, bit-flipped or missing keys: a valid dataset or a DatasetError."""
    rng = np.random.default_rng(n)
    arrays = {
        "observations": rng.normal(size=(n, 3)),
        "actions": rng.uniform(-2, 2, size=(n, 1)),
        "rewards": rng.normal(size=n),
        "next_observations": rng.normal(size=(n, 3)),
        "terminals": rng.random(n) < 0.1,
        "timeouts": rng.random(n) < 0.1,
    }
    if drop is not None:
        del arrays[drop]
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder, f"data.{fmt}")
        if fmt == "hdf5":
            save_hdf5(arrays, path)
        else:
            np.savez(path, **arrays)
        raw = bytearray(path.read_bytes())
        if flip is not None:
            raw[flip % len(raw)] ^= 0x5A
        if cut is not None:
            raw = raw[: int(len(raw) * cut)]
        path.write_bytes(bytes(raw))
        try:
            dataset = make_offline_dataset(str(path), OBS_SPACE, ACT_SPACE)
        except DatasetError as error:
            assert len(str(error)) > 20
            return
        _check_valid(dataset)
