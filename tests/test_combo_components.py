"""
COMBO's components, each on its own behaviour: ``persistence`` (what a zip holds, the training state's round trip,
the budget of a continued run, the checks before unpickling), ``precision`` (autocast around the networks' passes
only, float32 losses and weights), ``diagnostics`` (the statistics' sums, averages and log dump) and ``task`` (the
task lookup and its warning), and that ``COMBO`` is SAC's subclass with every override written in ``combo.py``.
"""

from __future__ import annotations

import inspect
import io
import json
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from conftest import TINY_KWARGS
from stable_baselines3 import SAC
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.combo import combo as combo_module
from sb3_pnf.combo import diagnostics, losses, persistence, precision, task
from sb3_pnf.common.errors import CheckpointError, DivergenceError
from sb3_pnf.common.layers import EnsembleLinear
from sb3_pnf.common.rng import get_rng_states
from sb3_pnf.data.dataset import OfflineDataset, make_offline_dataset


@pytest.fixture(scope="module")
def trained(pendulum_data) -> COMBO:
    """A model after 60 steps (its logs dumped at the end) and 3 gradient steps more, accumulated since that dump."""
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **TINY_KWARGS)
    model.learn(60, log_interval=50)
    model.train(gradient_steps=3)
    return model


def same(a, b) -> bool:
    """Deep equality of nested dicts / lists / tuples of tensors, arrays and plain values."""
    if isinstance(a, th.Tensor):
        return isinstance(b, th.Tensor) and a.dtype == b.dtype and th.equal(a, b)
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    return a == b


# ------------------------------------------------------------------------------------------ the class itself
def test_combo_subclasses_sac_alone_and_writes_each_override_itself():
    assert COMBO.__bases__ == (SAC,)
    overridden = [name for name, value in vars(COMBO).items() if callable(value) or isinstance(value, classmethod)]
    sb3 = {name for name in overridden if any(name in vars(base) for base in SAC.__mro__)}
    assert {"save", "load", "dump_logs", "_excluded_save_params", "_get_torch_save_params", "_setup_model"} <= sb3
    for name in sb3:  # each written in combo.py, none inherited from a component out of sight
        assert inspect.getmodule(inspect.unwrap(getattr(COMBO, name))) is combo_module, name


# ------------------------------------------------------------------------------------------ persistence
def test_a_zip_holds_the_dynamics_and_the_class_and_none_of_the_unsaved(trained, tmp_path):
    trained.save(tmp_path / "model")  # no suffix: SB3's .zip is added
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        names = archive.namelist()
        data = json.loads(archive.read("data"))
        class_entry = archive.read("sb3_pnf/class.json").decode()
    assert "dynamics.pth" in names and "sb3_pnf.combo.combo:COMBO" in class_entry
    assert not set(persistence.NOT_SAVED) & set(data)
    assert {"precision", "precision_reason", "rollout_tied_dims", "_stat_count", "num_timesteps"} <= set(data)


def test_a_model_written_to_a_file_object_loads_back(trained):
    buffer = io.BytesIO()
    trained.save(buffer)
    loaded = COMBO.load(io.BytesIO(buffer.getvalue()))
    obs = np.zeros((3, 3), dtype=np.float32)
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], trained.predict(obs, deterministic=True)[0])
    assert all(th.equal(a, b) for a, b in zip(trained.dynamics.state_dict().values(), loaded.dynamics.state_dict().values()))


def test_a_file_of_the_other_class_is_refused_before_unpickling(trained, tmp_path):
    trained.save(tmp_path / "model.zip")
    assert persistence.check_model_file(tmp_path / "model.zip", COMBO) is None  # a model zip, not a checkpoint
    with pytest.raises(CheckpointError, match="saved by COMBO, not COMBOPnF"):
        COMBOPnF.load(tmp_path / "model.zip")


def test_the_training_state_round_trips_through_the_model(trained, pendulum_data):
    state = trained.get_training_state()
    assert state["stat_count"] == 3 and len(state["stat_sums"]) == 10 and state["num_timesteps"] == 60
    assert state["rollout_buffer"]["size"] > 0
    assert all(v.device.type == "cpu" for v in state["stat_sums"].values())
    assert same(persistence.TrainingState.from_dict(state).to_dict(), state)

    fresh = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=1, **TINY_KWARGS)
    th.manual_seed(123)  # other RNG states: set_training_state puts the saved ones back
    fresh.set_training_state({"format": 1, "version": "x", "algorithm": "COMBO", **state})  # a checkpoint's entry
    assert same(fresh.get_training_state(), state)  # the RNG states included: nothing drew in between
    assert fresh.rollouts.stats == trained.rollouts.stats and len(fresh.model_buffer) == len(trained.model_buffer)
    fresh.learn(80)  # the checkpoint's budget: 20 more steps, not 80
    assert fresh.num_timesteps == 80


def test_the_training_state_of_older_files_and_of_other_data():
    old = persistence.TrainingState(1, 1, 2, 0.5, get_rng_states(), {}, 0, 0, {}, None).to_dict()
    del old["dataset"]  # written before the fingerprint
    assert persistence.TrainingState.from_dict(old).dataset is None
    seen = persistence.TrainingState.from_dict({**old, "dataset": {"n": 1}})
    with pytest.warns(UserWarning, match="differs from the one the checkpoint was trained on"):
        seen.warn_if_other_dataset(_dataset_of(n=4))


def _dataset_of(n: int) -> OfflineDataset:
    box = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    arrays = {
        "observations": np.zeros((n, 2), np.float32),
        "actions": np.zeros((n, 2), np.float32),
        "rewards": np.zeros(n, np.float32),
        "next_observations": np.zeros((n, 2), np.float32),
        "terminals": np.zeros(n, bool),
    }
    return make_offline_dataset(arrays, box, box, device="cpu")


@pytest.mark.parametrize(
    ("total", "reset", "done", "expected"),
    [(100, True, 40, (60, False)), (100, False, 40, (100, False)), (30, True, 40, (0, False))],
)
def test_a_continued_run_counts_the_checkpoints_steps(total, reset, done, expected):
    assert persistence.continued_budget(total, reset, done) == expected


# ------------------------------------------------------------------------------------------ precision
def test_the_autocast_context_is_bf16_for_bf16_only():
    layer = th.nn.Linear(4, 3)
    x = th.randn(2, 4)
    with precision.autocast("fp32", th.device("cpu")):
        assert layer(x).dtype == th.float32
    with precision.autocast("bf16", th.device("cpu")):
        assert layer(x).dtype == th.bfloat16
    assert layer(x).dtype == th.float32 and not th.is_autocast_enabled("cpu")


@pytest.mark.parametrize("name, network_dtype", [("fp32", th.float32), ("bf16", th.bfloat16)])
def test_a_gradient_step_autocasts_the_network_passes_only(name, network_dtype, pendulum_data, monkeypatch):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # bf16 on a CPU without native bf16: slow, and said so
        model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, precision=name, seed=0, **TINY_KWARGS)
    model.rollout()
    seen: dict[str, set] = {"layers": set(), "losses": set()}
    for module in (*model.policy.modules(), *model.dynamics.modules()):
        # The matmul layers; the critics' last one, a one-unit dot product, is float32 in any context.
        if isinstance(module, th.nn.Linear) or (isinstance(module, EnsembleLinear) and module.out_features > 1):
            module.register_forward_hook(lambda m, args, out: seen["layers"].add(out.dtype))
    for loss in ("td_target", "td_loss", "cql_push_down", "cql_push_up", "cql_loss", "actor_loss", "ent_coef_loss"):
        original = getattr(losses, loss)

        def recorded(*args, _original=original, **kwargs):
            seen["losses"].update(a.dtype for a in args if isinstance(a, th.Tensor))
            return _original(*args, **kwargs)

        monkeypatch.setattr(losses, loss, recorded)
    model.train(gradient_steps=1)
    model.rollout()  # the dynamics' steps run under the same context
    assert seen["layers"] == {network_dtype}  # every network pass: actor, critics, targets, dynamics
    assert seen["losses"] == {th.float32}  # the losses' inputs are cast back
    assert {p.dtype for p in model.policy.parameters()} == {th.float32}
    assert {v.dtype for v in model._stat_sums.values()} == {th.float32}
    assert model.model_buffer.observations.dtype == th.float32
    assert not th.is_autocast_enabled("cpu")


def test_the_critic_update_rows_follow_rho_s():
    assert precision.critic_update_rows(256, 0.5, "mix", 10) == 256 + 3 * 10 * 256
    assert precision.critic_update_rows(256, 0.5, "model", 10) == 256 + 3 * 10 * 128


# ------------------------------------------------------------------------------------------ diagnostics
def test_statistics_are_summed_averaged_and_dumped(tmp_path):
    sums: dict[str, th.Tensor] = {}
    for value in (1.0, 2.0, 6.0):
        diagnostics.accumulate(sums, {"loss": th.tensor(value, dtype=th.float64, requires_grad=True)})
    assert sums["loss"].dtype == th.float32 and not sums["loss"].requires_grad
    assert diagnostics.averages(sums, 3, step=3) == {"train/loss": 3.0}
    assert diagnostics.averages({}, 0, step=3) == {}
    with pytest.raises(DivergenceError, match="train/loss became nan at gradient step 9"):
        diagnostics.averages({"loss": th.tensor(float("nan"))}, 1, step=9)

    recorded = []

    class Recorder(Logger):
        def record(self, key, value, exclude=None):
            recorded.append((key, value, exclude))

        def dump(self, step=0):
            recorded.append(("dump", step, None))

    diagnostics.dump(Recorder(None, []), {"train/loss": 3.0, "train/precision": "bf16"}, step=3)
    assert recorded == [("train/loss", 3.0, None), ("train/precision", "bf16", "tensorboard"), ("dump", 3, None)]


def test_a_dump_resets_the_sums_and_a_diverged_network_is_named(pendulum_data):
    model = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **TINY_KWARGS)
    model.learn(5, log_interval=0)
    model.train(gradient_steps=2)
    assert model._stat_count == 2
    model.check_finite()
    model.dump_logs()
    assert model._stat_count == 0 and model._stat_sums == {} and model._last_dump_step == 5
    with th.no_grad():
        next(model.dynamics.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(DivergenceError, match=r"dynamics\..* contains NaN or inf at gradient step 5"):
        model.check_finite()


# ------------------------------------------------------------------------------------------ task
def test_the_task_lookup_names_a_task_from_the_env_or_the_dataset():
    assert task.find_model_task(None, None) is None
    assert task.find_model_task(None, "pointmaze-umaze-v0").family == "maze"
    assert task.find_model_task(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), None) is None


def test_no_task_warns_for_goal_conditioned_envs_only():
    plain = DummyVecEnv([lambda: gym.make("Pendulum-v1")])
    assert task.warn_no_task(plain, "perturb_mask") is False

    class Goal(gym.Env):
        observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(-1, 1, (2,)), "goal": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Box(-1, 1, (1,))

    goal = DummyVecEnv([lambda: gym.wrappers.FlattenObservation(Goal())])
    with pytest.warns(UserWarning, match="perturb_mask='auto' found no task"):
        assert task.warn_no_task(goal, "perturb_mask") is True
