"""sb3_pnf.training.callbacks on a tiny COMBOPnF run (tiny PointMaze dataset generated offline)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch as th
from stable_baselines3.common.callbacks import CallbackList

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.common.stats import mean_stderr, spearman
from sb3_pnf.data.store import ensure_dataset
from sb3_pnf.envs import get_task, make_env
from sb3_pnf.envs.simulator import SimulatorDynamics, supports_true_dynamics
from sb3_pnf.training.callbacks import (
    DatasetQCallback,
    DynamicsDiagnosticsCallback,
    NormalizedScoreEvalCallback,
    OfflineTrialCallback,
)
from sb3_pnf.training.evaluation import evaluate_normalized, q_values

TASK = "pointmaze-umaze-v0"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def dataset_id(tmp_path_factory: pytest.TempPathFactory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))
        yield ensure_dataset(TASK, steps=2000, verbose=0)


def tiny_model(dataset_id: str, **kwargs) -> COMBOPnF:
    return COMBOPnF(
        "MlpPolicy",
        make_env(TASK),
        dataset=dataset_id,
        policy_kwargs={"net_arch": [32, 32]},
        dynamics_kwargs={"hidden_sizes": (32, 32), "weight_decays": (0, 0, 0), "n_members": 3, "n_elites": 2},
        dynamics_max_epochs=2,
        rollout_batch_size=500,
        batch_size=64,
        cql_n_actions=2,
        seed=0,
        **kwargs,
    )


@pytest.fixture(scope="module")
def trained(dataset_id: str, tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("run")
    model = tiny_model(dataset_id)
    callbacks = {
        "score": NormalizedScoreEvalCallback(make_env(TASK), eval_freq=30, n_eval_episodes=2, log_path=str(folder), verbose=0),
        "q": DatasetQCallback(eval_freq=30, n_samples=500, log_path=str(folder)),
        "dynamics": DynamicsDiagnosticsCallback(eval_freq=30, n_states=200, n_reference=500, log_path=str(folder)),
    }
    model.learn(60, callback=CallbackList(list(callbacks.values())))
    return model, callbacks, folder


def test_normalized_score_eval_callback(trained) -> None:
    _, callbacks, folder = trained
    evaluations = np.load(folder / "evaluations.npz")
    scores = np.load(folder / "normalized_scores.npz")
    assert list(scores["timesteps"]) == list(evaluations["timesteps"]) == [30, 60]
    assert scores["scores"].shape == (2, 2)
    expected = get_task(TASK).normalized_score(evaluations["results"])
    np.testing.assert_allclose(scores["scores"], expected, rtol=1e-6)
    mean, se = mean_stderr(expected[-1])
    assert scores["mean"][-1] == pytest.approx(mean) and scores["stderr"][-1] == pytest.approx(se)
    assert callbacks["score"].last_normalized_score == pytest.approx(mean)
    assert set(evaluations.files) == {"timesteps", "results", "ep_lengths", "successes"}  # SB3's layout
    assert not list(folder.glob(".*"))  # no scratch or temporary file left


def test_an_interrupt_while_sb3_writes_evaluations_leaves_a_complete_file(dataset_id: str, tmp_path: Path, monkeypatch):
    """Ctrl-C / SIGTERM landing in SB3's plain ``np.savez`` of the evaluations (the run's summary reads the file right
    after): ``evaluations.npz`` still holds every evaluation made, complete."""
    real_savez = np.savez

    def cut_short(path, **arrays):  # what an interrupt mid-write leaves: a truncated file, then the interrupt
        sb3_writes = isinstance(path, str) and Path(path).name in ("evaluations", ".evaluations.scratch")
        if sb3_writes and len(arrays["timesteps"]) == 2:  # SB3's own write (its path without .npz), second time
            real_savez(path, **arrays)
            written = Path(path if str(path).endswith(".npz") else f"{path}.npz")
            written.write_bytes(written.read_bytes()[:100])
            raise KeyboardInterrupt
        return real_savez(path, **arrays)

    monkeypatch.setattr(np, "savez", cut_short)
    score = NormalizedScoreEvalCallback(make_env(TASK), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path))
    with pytest.raises(KeyboardInterrupt):
        tiny_model(dataset_id).learn(30, callback=score)
    monkeypatch.undo()
    with np.load(tmp_path / "evaluations.npz") as evaluations:
        assert list(evaluations["timesteps"]) == [10, 20] and evaluations["results"].shape == (2, 1)


def test_dataset_q_callback(trained) -> None:
    model, callbacks, folder = trained
    data = np.load(folder / "dataset_q.npz")
    assert list(data["timesteps"]) == [30, 60]  # the final point is not repeated
    cb = callbacks["q"]
    expected = q_values(model, cb._obs, cb._actions).mean()
    assert data["dataset_q"][-1] == pytest.approx(float(expected), rel=1e-5)
    assert data["dataset_q_min"][-1] <= data["dataset_q"][-1]


def test_dynamics_diagnostics_callback(trained) -> None:
    _, _, folder = trained
    data = np.load(folder / "dynamics_diagnostics.npz")
    assert list(data["timesteps"]) == [30, 60]
    assert data["uncertainty"].shape == data["model_error"].shape == (2, 200)
    assert np.isfinite(data["model_error"]).all() and (data["model_error"] >= 0).all()
    assert (data["u_low"] < data["u_high"]).all()
    np.testing.assert_allclose(data["frac_low"] + data["frac_mid"] + data["frac_high"], 1.0)
    assert str(data["task"]) == "PointMaze_UMaze-v3"  # make_env(TASK) reports its base env id
    assert np.isfinite(data["error_uncertainty_spearman"]).all()
    # claim (b) on seen states and on the model's own perturbation candidates (a COMBOPnF: PnF-Qgrad's defaults)
    for name in ("seen", "perturbed"):
        u, error = data[f"uncertainty_{name}"], data[f"model_error_{name}"]
        assert u.shape == error.shape == (2, 200) and np.isfinite(u).all() and np.isfinite(error).all()
        recomputed = [spearman(u[i], error[i]) for i in range(2)]
        np.testing.assert_allclose(data[f"error_uncertainty_spearman_{name}"], recomputed)
        np.testing.assert_allclose(data[f"model_error_{name}_mean"], error.mean(axis=1))
    assert not np.array_equal(data["uncertainty_seen"], data["uncertainty_perturbed"])  # the states were moved


def test_dynamics_diagnostics_leave_training_unchanged_and_combo_has_no_perturbed_set(dataset_id: str, tmp_path: Path):
    """The probe's Q-gradient draws π's noise from the global RNG; it is restored, so the same seed trains the same
    weights with or without the diagnostics. COMBO perturbs nothing: its perturbed set is NaN."""
    plain = tiny_model(dataset_id)  # each model seeds the global RNG when built: build, then train, in turn
    plain.learn(40)
    watched = tiny_model(dataset_id)
    watched.learn(40, callback=DynamicsDiagnosticsCallback(eval_freq=10, n_states=50, n_reference=100, log_path=str(tmp_path)))
    for a, b in zip(plain.critic.parameters(), watched.critic.parameters(), strict=True):
        assert th.equal(a, b)
    combo = COMBO(
        "MlpPolicy",
        make_env(TASK),
        dataset=dataset_id,
        policy_kwargs={"net_arch": [32, 32]},
        dynamics=watched.dynamics,
        rollout_batch_size=100,
        batch_size=32,
        cql_n_actions=2,
        seed=0,
    )
    callback = DynamicsDiagnosticsCallback(eval_freq=10, n_states=50, n_reference=100)
    combo.learn(20, callback=callback)
    records = callback.records  # what the evaluations during training recorded (the simulator closes at the end)
    assert len(records["timesteps"]) == 2 and "uncertainty_perturbed" not in records
    assert all(math.isnan(v) for v in records["error_uncertainty_spearman_perturbed"])
    assert all(math.isfinite(v) for v in records["error_uncertainty_spearman_seen"])


def test_callbacks_from_yaml_spec(dataset_id: str, tmp_path: Path) -> None:
    from rl_zoo3.utils import get_callback_list

    callbacks = get_callback_list(
        {
            "callback": [
                {"sb3_pnf.training.callbacks.DatasetQCallback": {"eval_freq": 10, "n_samples": 100}},
                "sb3_pnf.training.callbacks.DynamicsDiagnosticsCallback",
                {
                    "sb3_pnf.training.callbacks.NormalizedScoreEvalCallback": {
                        "eval_env": TASK,
                        "eval_freq": 20,
                        "n_eval_episodes": 1,
                    }
                },
            ]
        }
    )
    q_cb, dyn_cb, score_cb = callbacks
    dyn_cb.configure_run(log_path=str(tmp_path), eval_freq=10)  # what train.py does for yaml callbacks
    q_cb.configure_run(log_path=str(tmp_path), eval_freq=99)  # an explicit eval_freq is kept
    assert q_cb.eval_freq == 10 and dyn_cb.log_path == str(tmp_path)
    tiny_model(dataset_id).learn(20, callback=callbacks)
    assert list(np.load(tmp_path / "dataset_q.npz")["timesteps"]) == [10, 20]
    assert list(np.load(tmp_path / "dynamics_diagnostics.npz")["timesteps"]) == [10, 20]
    assert np.isfinite(score_cb.last_normalized_score)


def test_evaluate_normalized(trained) -> None:
    model, _, _ = trained
    result = evaluate_normalized(model, make_env(TASK), n_eval_episodes=2)
    assert result["n_episodes"] == 2
    np.testing.assert_allclose(result["normalized_scores"], get_task(TASK).normalized_score(np.array(result["returns"])))


def test_offline_trial_callback(dataset_id: str) -> None:
    study = optuna.create_study(direction="maximize")
    trial = study.ask()
    cb = OfflineTrialCallback(trial, eval_freq=10, n_samples=200)
    model = tiny_model(dataset_id)
    model.learn(20, callback=cb)
    assert not cb.is_pruned
    assert cb.objective_value() == pytest.approx(-cb.history["dataset_q"][-1])
    low, high = cb.q_bounds  # sparse 0/1 rewards, gamma 0.99: Q in [0, 100] widened by 10 %
    assert low == pytest.approx(-10.0) and high == pytest.approx(110.0)

    # A run whose dataset Q leaves the admissible range does not "learn": pruned, training stopped.
    class Tight(OfflineTrialCallback):
        def _init_callback(self) -> None:
            super()._init_callback()
            self.q_bounds = (1e6, 2e6)

    cb2 = Tight(study.ask(), eval_freq=5, n_samples=200)
    model2 = tiny_model(dataset_id)
    model2.learn(50, callback=cb2)
    assert cb2.is_pruned and "admissible range" in cb2.reason and model2.num_timesteps < 50


def test_simulator_dynamics_reproduces_dataset_transitions(dataset_id: str) -> None:
    from sb3_pnf.data.dataset import read_dataset_arrays

    arrays = read_dataset_arrays(dataset_id)
    sim = SimulatorDynamics(TASK)
    idx = np.arange(0, 200, 5)
    next_obs, rewards = sim.step(arrays["observations"][idx], arrays["actions"][idx])
    # goal resampling on arrival (collection only) changes desired_goal: compare where the goal did not move
    same_goal = np.all(arrays["observations"][idx, 2:4] == arrays["next_observations"][idx, 2:4], axis=1)
    np.testing.assert_allclose(next_obs[same_goal], arrays["next_observations"][idx][same_goal], atol=1e-5)
    np.testing.assert_allclose(rewards[same_goal], arrays["rewards"][idx][same_goal], atol=1e-6)
    sim.close()
    assert supports_true_dynamics("hopper-medium-v0") and not supports_true_dynamics("pen-human-v0")
    with pytest.raises(ValueError, match="does not determine the simulator state"):
        SimulatorDynamics("pen-human-v0")


def test_locomotion_state_from_observation() -> None:
    for task in ("hopper-random-v0", "walker2d-random-v0", "halfcheetah-random-v0"):
        env = make_env(task)
        obs, _ = env.reset(seed=1)
        action = env.action_space.sample()
        true_next, true_reward, *_ = env.step(action)
        sim = SimulatorDynamics(task)
        next_obs, reward = sim.step(obs[None], action[None])
        np.testing.assert_allclose(next_obs[0], true_next, atol=1e-5)
        assert reward[0] == pytest.approx(true_reward, abs=1e-5)
        sim.close()
        env.close()


def test_states_the_simulator_cannot_step_are_nan_and_silent(tmp_path: Path, monkeypatch, capfd) -> None:
    """A walker with absurd velocities (what a large perturbation can make): MuJoCo calls it unstable and resets; its
    true transition is NaN, not the reset state's, and MuJoCo neither prints nor writes MUJOCO_LOG.TXT here."""
    import mujoco

    monkeypatch.chdir(tmp_path)
    task = "walker2d-random-v0"
    env = make_env(task)
    obs, _ = env.reset(seed=1)
    action = env.action_space.sample()
    true_next, *_ = env.step(action)
    env.close()
    absurd = np.random.default_rng(0).choice([-1e8, 1e8], size=(8, obs.shape[0]))
    sim = SimulatorDynamics(task)
    capfd.readouterr()
    next_obs, rewards = sim.step(np.vstack([obs, absurd, obs]), np.tile(action, (10, 1)))
    sim.close()
    unstable = np.isnan(rewards)
    assert unstable.tolist() == [False] + [True] * 8 + [False]
    assert np.isnan(next_obs[unstable]).all() and np.isfinite(next_obs[~unstable]).all()
    np.testing.assert_allclose(next_obs[[0, 9]], np.vstack([true_next, true_next]), atol=1e-5)  # the state after
    printed = capfd.readouterr()
    assert "unstable" not in printed.out + printed.err and not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own handler is back for everything else


def test_statistics_helpers() -> None:
    assert mean_stderr([1.0, 3.0]) == pytest.approx((2.0, 1.0))
    assert mean_stderr([5.0]) == (5.0, 0.0)
    assert spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)


def test_diagnostics_need_an_offline_model() -> None:
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", "Pendulum-v1", buffer_size=10, learning_starts=0)
    with pytest.raises(ValueError, match="has no dataset"):
        model.learn(1, callback=DatasetQCallback(eval_freq=1))


def test_dynamics_diagnostics_perturb_with_the_models_own_step(dataset_id: str, monkeypatch) -> None:
    """Claim (b)'s perturbed set is the model's own candidates: a unit-step model is probed with unit steps."""
    from sb3_pnf.training import callbacks

    calls = []
    real = callbacks.perturbation_candidates
    monkeypatch.setattr(callbacks, "perturbation_candidates", lambda *a, **kw: calls.append(kw) or real(*a, **kw))
    model = tiny_model(dataset_id, normalize_gradient=True, delta_max=0.05)
    model.learn(10, callback=DynamicsDiagnosticsCallback(eval_freq=10, n_states=50, n_reference=100))
    assert calls and all(kw["normalize_gradient"] is True and kw["delta_max"] == 0.05 for kw in calls)
