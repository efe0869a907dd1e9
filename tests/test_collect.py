"""Tests of the dataset collectors (sb3_pnf.data.collectors), ensure_dataset and the `python -m sb3_pnf.data` CLI.

Every test writes into its own MINARI_DATASETS_PATH under tmp_path; nothing reaches a network.
"""

from __future__ import annotations

import itertools
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.io import TMP_PATTERN
from sb3_pnf.data.__main__ import main as cli
from sb3_pnf.data.card import DatasetCard
from sb3_pnf.data.collectors.episodes import EpisodeRecorder
from sb3_pnf.data.collectors.sac import (
    LevelNotReachedError,
    SACRun,
    first_at_level,
    needs_confirmation,
    sac_run_dir,
    train_sac,
    training_summary,
)
from sb3_pnf.data.loaders import flatten_observations, load_hdf5, load_minari, save_hdf5
from sb3_pnf.data.store import DatasetNotAvailableError, collect, ensure_dataset, resolve_dataset, resolve_dataset_id
from sb3_pnf.data.validation import DatasetMismatchError, validate_minari_dataset
from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.snapshot import restore_snapshot, take_snapshot
from sb3_pnf.envs.tasks import TASKS, get_task, medium_level_return

# A short run of a small SAC: the pipeline's logic, not the policy's quality, is under test. Checkpoints every 50
# steps, judged on 1 + 1 episodes; the level is set by each test.
SAC_TINY = {
    "eval_freq": 50,
    "screen_episodes": 1,
    "confirm_episodes": 2,
    "batch_size": 32,
    "learning_starts": 20,
    "policy_kwargs": {"net_arch": [32, 32]},
}


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


@pytest.fixture
def maze_dataset(root) -> str:
    return ensure_dataset("pointmaze-umaze-v0", steps=3000, verbose=0)


def interrupt_recording(monkeypatch: pytest.MonkeyPatch, at_step: int) -> None:
    """Ctrl-C in the middle of a collection: the recorder's ``at_step``-th transition raises KeyboardInterrupt."""
    calls = {"n": 0}
    original = EpisodeRecorder.add

    def interrupt(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == at_step:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(EpisodeRecorder, "add", interrupt)


def _leftovers(root: Path) -> list[str]:
    """Staging folders or dataset folders without data: what an interrupted write could leave."""
    hidden = [p.name for p in root.rglob(".*") if TMP_PATTERN.match(p.name)] if root.exists() else []
    ns = root / "sb3_pnf"
    partial = [p.name for p in ns.iterdir() if p.is_dir() and not p.name.startswith(".")] if ns.exists() else []
    return hidden + partial


# ---------------------------------------------------------------------------------------------------------
# Maze
# ---------------------------------------------------------------------------------------------------------


def test_maze_dataset_round_trips_through_minari_and_hdf5(root, maze_dataset, tmp_path):
    assert maze_dataset == "sb3_pnf/pointmaze-umaze-n3k-v0"
    assert (root / maze_dataset / "data").is_dir()
    dataset = minari.load_dataset(maze_dataset)
    assert dataset.total_steps == 3000
    assert dataset.spec.env_spec.kwargs["reset_target"] is True  # goals were resampled while collecting

    arrays = load_minari(maze_dataset)
    path = save_hdf5(arrays, tmp_path / "umaze.hdf5")
    again = load_hdf5(path)
    assert set(again) == set(arrays)
    for key in arrays:
        np.testing.assert_array_equal(again[key], arrays[key], err_msg=key)

    # The loader's arrays are exactly Minari's episodes, flattened like the eval env.
    episodes = list(dataset.iterate_episodes())
    obs = np.concatenate([flatten_observations(e.observations, dataset.observation_space)[:-1] for e in episodes])
    np.testing.assert_array_equal(arrays["observations"], obs)
    np.testing.assert_array_equal(arrays["actions"], np.concatenate([e.actions for e in episodes]))
    validate_minari_dataset(dataset, "pointmaze-umaze-v0", arrays)


def test_maze_next_observations_never_cross_episodes(maze_dataset):
    dataset = minari.load_dataset(maze_dataset)
    space = dataset.observation_space
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) > 5
    for prev, ep in itertools.pairwise(episodes):
        # Continuing task: an episode starts where the previous one arrived, with a newly drawn goal.
        np.testing.assert_array_equal(ep.observations["observation"][0], prev.observations["observation"][-1])
        assert np.linalg.norm(ep.observations["desired_goal"][0] - prev.observations["desired_goal"][-1]) > 0.45
    for ep in episodes:
        # Episodes end on arrival (truncated: the task goes on), never terminated; the goal is fixed inside one.
        assert not ep.terminations.any()
        assert ep.truncations[-1] and not ep.truncations[:-1].any()
        assert np.ptp(ep.observations["desired_goal"], axis=0).max() == 0
        assert np.abs(ep.actions).max() <= 1.0
    assert all(ep.rewards[-1] == 1.0 for ep in episodes[:-1])  # sparse reward at each arrival

    arrays = load_minari(maze_dataset)
    flat = [flatten_observations(e.observations, space) for e in episodes]
    ends = np.cumsum([len(e.actions) for e in episodes]) - 1
    np.testing.assert_array_equal(np.flatnonzero(arrays["timeouts"]), ends)
    assert not arrays["terminals"].any()
    inside = np.setdiff1d(np.arange(len(arrays["observations"]) - 1), ends)
    np.testing.assert_array_equal(arrays["next_observations"][inside], arrays["observations"][inside + 1])
    # At a boundary next_obs is the episode's own last observation, not the next episode's first.
    np.testing.assert_array_equal(arrays["next_observations"][ends], np.stack([f[-1] for f in flat]))
    assert not np.array_equal(arrays["next_observations"][ends[:-1]], arrays["observations"][ends[:-1] + 1])


def test_maze_dataset_metadata_and_recovered_eval_env(maze_dataset):
    dataset = minari.load_dataset(maze_dataset)
    spec = get_task("pointmaze-umaze-v0")
    meta = dataset.storage.metadata
    assert meta["ref_min_score"] == pytest.approx(spec.ref_min_score)
    assert meta["ref_max_score"] == pytest.approx(spec.ref_max_score)
    assert "waypoint" in meta["description"] and '"steps": 3000' in meta["description"]
    eval_env = dataset.recover_environment(eval_env=True)
    assert eval_env.spec.kwargs["maze_map"][1][1] == "g" and eval_env.spec.kwargs["reset_target"] is False
    centre = eval_env.unwrapped.maze.cell_rowcol_to_xy(np.array([1, 1]))
    obs, _ = eval_env.reset(seed=0)
    assert np.all(np.abs(obs["desired_goal"] - centre) <= 0.25 + 1e-9)


def test_dataset_of_another_env_is_refused(maze_dataset):
    dataset = minari.load_dataset(maze_dataset)
    arrays = load_minari(maze_dataset)
    with pytest.raises(DatasetMismatchError, match="another env"):
        validate_minari_dataset(dataset, "pointmaze-medium-v0", arrays)
    with pytest.raises(DatasetMismatchError, match="another env"):
        validate_minari_dataset(dataset, "hopper-medium-v0", arrays)


def test_existing_dataset_is_reused_and_force_regenerates(root, maze_dataset, capsys):
    before = (root / maze_dataset / "data" / "main_data.hdf5").stat().st_mtime_ns
    assert ensure_dataset("pointmaze-umaze-v0", steps=3000, verbose=1) == maze_dataset
    assert "generating" not in capsys.readouterr().out
    collect("pointmaze-umaze-v0", steps=3000, overwrite=True, verbose=0)
    assert (root / maze_dataset / "data" / "main_data.hdf5").stat().st_mtime_ns != before
    assert _leftovers(root) == ["pointmaze-umaze-n3k-v0"]  # the old copy, set aside while the new one was made, is gone


def test_force_that_fails_keeps_the_existing_dataset(root, maze_dataset, monkeypatch, capsys):
    data = root / maze_dataset / "data" / "main_data.hdf5"
    before = data.read_bytes()
    interrupt_recording(monkeypatch, at_step=500)
    with pytest.raises(KeyboardInterrupt):
        collect("pointmaze-umaze-v0", steps=3000, overwrite=True, verbose=1)
    assert "the existing dataset is kept" in capsys.readouterr().out
    assert data.read_bytes() == before
    assert _leftovers(root) == ["pointmaze-umaze-n3k-v0"]  # the dataset itself, and no staging or set-aside copy
    assert minari.load_dataset(maze_dataset).total_steps == 3000


def test_first_use_message_says_what_and_where(root, capsys):
    dataset_id = ensure_dataset("pointmaze-umaze-v0", steps=500, seed=1, verbose=1)
    out = capsys.readouterr().out
    assert dataset_id == "sb3_pnf/pointmaze-umaze-n500-s1-v0"
    assert "not on disk; generating it now" in out and str(root / dataset_id) in out


# ---------------------------------------------------------------------------------------------------------
# No partial dataset on failure
# ---------------------------------------------------------------------------------------------------------


def test_failure_while_writing_leaves_nothing(root, monkeypatch):
    from minari.dataset._storages.hdf5_storage import HDF5Storage

    original = HDF5Storage.update_episodes

    def write_some_then_fail(self, episodes):
        original(self, list(episodes)[:2])
        raise OSError("disk full")

    monkeypatch.setattr(HDF5Storage, "update_episodes", write_some_then_fail)
    with pytest.raises(OSError, match="disk full"):
        collect("pointmaze-umaze-v0", steps=2000, verbose=0)
    assert _leftovers(root) == []
    assert "sb3_pnf/pointmaze-umaze-n2k-v0" not in minari.list_local_datasets()


def test_interrupted_collection_leaves_nothing(root, monkeypatch):
    interrupt_recording(monkeypatch, at_step=500)
    with pytest.raises(KeyboardInterrupt):
        ensure_dataset("pointmaze-umaze-v0", steps=2000, verbose=0)
    assert _leftovers(root) == []


# ---------------------------------------------------------------------------------------------------------
# Locomotion: random and the SAC pipeline
# ---------------------------------------------------------------------------------------------------------


def test_random_hopper_dataset_keeps_terminations_and_truncations_apart(root):
    dataset_id = collect("hopper-random-v0", steps=600, verbose=0)
    dataset = minari.load_dataset(dataset_id)
    episodes = list(dataset.iterate_episodes())
    assert sum(len(e.actions) for e in episodes) == 600
    for ep in episodes[:-1]:
        assert ep.terminations[-1] and not ep.truncations.any()  # random hopper falls: terminated
    assert episodes[-1].truncations[-1] or episodes[-1].terminations[-1]  # the step budget cuts the last one
    arrays = load_minari(dataset_id)
    assert arrays["terminals"].sum() >= len(episodes) - 1
    assert not (arrays["terminals"] & arrays["timeouts"]).any()
    validate_minari_dataset(dataset, "hopper-random-v0", arrays)


def test_sac_stops_at_the_level_and_medium_replay_is_its_buffer(root):
    """The SAC stops at the first confirmed checkpoint at the level; medium-replay is its buffer up to there."""
    # A level every policy reaches: the run stops at its first checkpoint, after the confirmation episodes.
    options = {**SAC_TINY, "level_return": -1e9}
    medium_replay = collect("hopper-medium-replay-v0", sac_steps=400, verbose=0, sac_options=options)
    spec = get_task("hopper-medium-replay-v0")
    run = SACRun.load(sac_run_dir(spec))
    assert run.stopped_at == 50 and run.total_steps == 50 and len(run.checkpoints) == 1
    assert run.checkpoints[0]["n_episodes"] == 2  # screened, then confirmed
    assert run.warmup_steps == 20
    assert all((run.run_dir / c["path"]).is_file() for c in run.checkpoints)
    assert "sb3_pnf/.sac" in str(run.run_dir).replace("\\", "/")
    dataset = minari.load_dataset(medium_replay)
    # The checkpoint is taken between two steps: its buffer holds every step so far.
    assert dataset.total_steps == run.medium["transitions"] == 50
    card = DatasetCard.read(root / medium_replay)
    assert card.transitions == 50 and card.extra["medium_checkpoint"]["timesteps"] == 50
    assert card.extra["warmup_steps"] == 20 and card.d4rl_published == pytest.approx(14.98)
    # what the SAC behind it took, beside the card's own generation time (this call's)
    assert card.extra["behaviour_policy_training"].endswith(" min in 1 attempt of SAC")
    assert "| behaviour policy training | " in card.render()
    # ... but not in the dataset's metadata, whose fingerprint must be the same for two runs of the same data
    metadata = str(dataset.storage.metadata)
    assert "medium_checkpoint" in metadata and "train_seconds" not in metadata and "policy_training" not in metadata
    # The run is reused for the medium dataset, not retrained.
    medium = collect("hopper-medium-v0", steps=120, sac_steps=400, verbose=0, sac_options=options)
    assert minari.load_dataset(medium).total_steps == 120
    assert SACRun.load(sac_run_dir(spec)).checkpoints == run.checkpoints
    # Minari does not list the hidden SAC folder as a dataset.
    assert all(".sac" not in d for d in minari.list_local_datasets())


def test_sac_below_the_level_says_how_far_it_is_and_resumes(root):
    options = {**SAC_TINY, "level_return": 1e9}
    with pytest.raises(LevelNotReachedError, match=r"has trained 100 steps and has not reached the level yet"):
        collect("hopper-medium-replay-v0", sac_steps=100, verbose=0, sac_options=options)
    assert _leftovers(root) == []  # no dataset was written
    first = SACRun.load(sac_run_dir(get_task("hopper-medium-v0")))
    assert [c["timesteps"] for c in first.checkpoints] == [50, 100] and first.stopped_at is None
    # Resumed from the last checkpoint (model and replay buffer), not restarted: the old checkpoints are kept.
    longer = train_sac("hopper-medium-v0", 200, verbose=0, **options)
    assert [c["timesteps"] for c in longer.checkpoints] == [50, 100, 150, 200]
    assert longer.checkpoints[:2] == first.checkpoints
    # Nothing is lost at a resume.
    assert longer.checkpoints[-1]["transitions"] == 200
    # A different level for the same run is refused rather than mixed.
    with pytest.raises(ValueError, match="delete the folder"):
        train_sac("hopper-medium-v0", 300, verbose=0, **{**options, "level_return": 5.0})


def _sac_run_files(run: SACRun) -> tuple[dict[str, np.ndarray], dict]:
    with np.load(run.replay_buffer_path) as saved:
        buffer = {name: saved[name] for name in saved.files}
    last = run.checkpoints[-1]
    model = SAC.load(run.run_dir / last["path"], device="cpu")
    return buffer, {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_resumed_sac_run_is_the_uninterrupted_run(tmp_path, monkeypatch):
    """
    Stopped mid-episode and resumed, the SAC run gives the uninterrupted run's transitions, evaluations and weights
    to the last bit (the env's state, its random generators and the policy's are carried across the stop).
    """
    options = {**SAC_TINY, "level_return": 1e9}
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "whole"))
    whole = train_sac("walker2d-medium-replay-v0", 150, verbose=0, **options)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "parts"))
    train_sac("walker2d-medium-replay-v0", 100, verbose=0, **options)
    parts = train_sac("walker2d-medium-replay-v0", 150, verbose=0, **options)

    assert [c["timesteps"] for c in parts.checkpoints] == [50, 100, 150]
    assert all("resume" in c for c in parts.checkpoints)

    def records(run):
        timing = ("path", "resume", "train_seconds", "attempt")  # what differs between one attempt and two
        return [{k: v for k, v in c.items() if k not in timing} for c in run.checkpoints]

    assert records(parts) == records(whole)
    # the training time is carried across the stop, and the second attempt is counted
    assert [c["attempt"] for c in whole.checkpoints] == [1, 1, 1] and [c["attempt"] for c in parts.checkpoints] == [1, 1, 2]
    seconds = [c["train_seconds"] for c in parts.checkpoints]
    assert 0 < seconds[0] < seconds[1] < seconds[2]
    assert training_summary(parts.checkpoints).endswith(" min in 2 attempts (resumed at 100 steps) of SAC")
    (whole_buffer, whole_weights), (parts_buffer, parts_weights) = _sac_run_files(whole), _sac_run_files(parts)
    assert whole_buffer.keys() == parts_buffer.keys() and len(parts_buffer["rewards"]) == 150
    for name in whole_buffer:
        np.testing.assert_array_equal(parts_buffer[name], whole_buffer[name], err_msg=name)
    # The stop at 100 fell inside an episode, and no episode end was added there.
    assert not parts_buffer["dones"][99].any()
    for name, weight in whole_weights.items():
        assert th.equal(parts_weights[name], weight), name


def test_checkpoint_without_resume_state_resumes_with_its_episode_cut(root):
    """A run checkpointed by an earlier version (no resume state) still resumes: a new episode starts there."""
    options = {**SAC_TINY, "level_return": 1e9}
    run = train_sac("walker2d-medium-replay-v0", 100, verbose=0, **options)
    for ckpt in run.checkpoints:
        del ckpt["resume"]
    run.save()
    resumed = train_sac("walker2d-medium-replay-v0", 150, verbose=0, **options)
    assert [c["timesteps"] for c in resumed.checkpoints] == [50, 100, 150] and "resume" in resumed.checkpoints[-1]
    with np.load(resumed.replay_buffer_path) as saved:
        assert saved["dones"][99] == 1 and saved["timeouts"][99] == 1  # the cut: a truncation, not a fall
        assert len(saved["rewards"]) == 150
    # a resume file lost from the folder: the same fallback, not a crash
    (resumed.run_dir / resumed.checkpoints[-1]["resume"]).unlink()
    assert [c["timesteps"] for c in train_sac("walker2d-medium-replay-v0", 200, verbose=0, **options).checkpoints][-1] == 200


def test_env_snapshot_restores_the_episode_under_way():
    env, twin = make_base_env("hopper-medium-v0"), make_base_env("hopper-medium-v0")
    env.reset(seed=3)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(12)]
    for action in actions[:5]:
        env.step(action)
    snapshot = take_snapshot(env)
    twin.reset(seed=99)  # another episode: the snapshot overwrites it
    restore_snapshot(twin, snapshot)
    for action in actions[5:]:
        expected, got = env.step(action), twin.step(action)
        np.testing.assert_array_equal(got[0], expected[0])
        assert got[1:4] == expected[1:4]
    # The generator goes on too: the next reset draws the same initial state.
    np.testing.assert_array_equal(twin.reset()[0], env.reset()[0])
    with pytest.raises(ValueError, match="taken from another env"):
        restore_snapshot(make_base_env("walker2d-medium-v0"), snapshot)
    with pytest.raises(TypeError, match="does not simulate with MuJoCo"):
        take_snapshot(gym.make("CartPole-v1"))


def test_stopping_rule_on_a_stub_learning_curve():
    level = 100.0
    curve = [
        {"timesteps": 10, "mean_return": 20.0, "n_episodes": 20},
        {"timesteps": 20, "mean_return": 120.0, "n_episodes": 20},  # screen only: never stops the run
        {"timesteps": 30, "mean_return": 95.0, "n_episodes": 100},  # confirmed, below
        {"timesteps": 40, "mean_return": 101.0, "n_episodes": 100},  # confirmed, at the level: the stop
        {"timesteps": 50, "mean_return": 150.0, "n_episodes": 100},
    ]
    assert first_at_level(curve, level, min_episodes=100)["timesteps"] == 40
    assert first_at_level(curve[:3], level, min_episodes=100) is None
    # A screen is confirmed when its mean is within two standard errors of the level.
    assert needs_confirmation(np.array([90.0, 100.0, 110.0]), level)  # mean 100
    assert needs_confirmation(np.array([80.0, 100.0]), level)  # 90, s.e. 10: within 2 s.e.
    assert not needs_confirmation(np.array([10.0, 12.0, 14.0]), level)
    # The level is D4RL's medium figure as a return, with D4RL's references.
    walker = get_task("walker2d-medium-replay-v0")
    assert medium_level_return(walker) == pytest.approx(1.629008 + 0.6209 * (4592.3 - 1.629008))
    with pytest.raises(ValueError, match="only the locomotion tasks"):
        medium_level_return("pointmaze-umaze-v0")


# ---------------------------------------------------------------------------------------------------------
# Pen
# ---------------------------------------------------------------------------------------------------------


def _record_pen_demos(n_episodes: int = 2, length: int = 15) -> list[dict]:
    env = make_base_env("pen-human-v0", max_episode_steps=length)
    env.action_space.seed(0)
    demos = []
    for i in range(n_episodes):
        obs, _ = env.reset(seed=10 + i)
        state = env.unwrapped.get_env_state()
        observations, actions, states = [obs], [], [state]
        for _ in range(length):
            action = env.action_space.sample()
            obs, *_ = env.step(action)
            observations.append(obs)
            actions.append(action)
            states.append(env.unwrapped.get_env_state())
        demos.append({"observations": np.array(observations), "actions": np.array(actions), "states": states})
    env.close()
    return demos


def test_pen_replay_of_d4rl_hdf5_and_dapg_pickle(root, tmp_path):
    demos = _record_pen_demos()
    # D4RL's hand_dapg layout: flat arrays, timeouts at episode ends, simulator state in infos/.
    path = tmp_path / "pen-human-demo.hdf5"
    with h5py.File(path, "w") as f:
        f["observations"] = np.concatenate([d["observations"][:-1] for d in demos])
        f["actions"] = np.concatenate([d["actions"] for d in demos])
        f["timeouts"] = np.concatenate([np.eye(1, len(d["actions"]), len(d["actions"]) - 1)[0] for d in demos]).astype(bool)
        for key in ("qpos", "qvel", "desired_orien"):
            f[f"infos/{key}"] = np.concatenate([np.stack([s[key] for s in d["states"][:-1]]) for d in demos])
    dataset_id = collect("pen-human-v0", demos=path, verbose=0)
    dataset = minari.load_dataset(dataset_id)
    episodes = list(dataset.iterate_episodes())
    assert len(episodes) == 2
    for ep, demo in zip(episodes, demos, strict=True):
        np.testing.assert_allclose(ep.observations, demo["observations"], atol=1e-8)  # the env reproduces the demo
        assert ep.truncations[-1] and not ep.terminations.any()

    # DAPG's demo pickle: a list of paths with the initial simulator state.
    pkl = tmp_path / "pen-demos.pickle"
    with open(pkl, "wb") as f:
        pickle.dump([{"actions": d["actions"], "init_state_dict": d["states"][0]} for d in demos], f)
    dataset_id = collect("pen-human-v0", demos=pkl, dataset_id="sb3_pnf/pen-human-pickle-v0", verbose=0)
    first = next(minari.load_dataset(dataset_id).iterate_episodes())
    np.testing.assert_allclose(first.observations, demos[0]["observations"], atol=1e-8)


def test_corrupt_or_unreplayable_demos_are_refused(root, tmp_path):
    from sb3_pnf.common.errors import DatasetError

    corrupt = tmp_path / "pen-human-v1.hdf5"
    corrupt.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\x00" * 64)  # HDF5 signature, truncated body
    with pytest.raises(DatasetError, match="truncated or corrupt"):
        collect("pen-human-v0", demos=corrupt, verbose=0)
    no_state = tmp_path / "no-state.hdf5"
    with h5py.File(no_state, "w") as f:
        f["actions"] = np.zeros((5, 24))
        f["observations"] = np.zeros((5, 45))
    with pytest.raises(DatasetError, match="infos/qpos"):
        collect("pen-human-v0", demos=no_state, verbose=0)
    assert _leftovers(root) == []


def test_pen_human_without_demos_explains_how_to_get_it(root):
    with pytest.raises(DatasetNotAvailableError) as err:
        ensure_dataset("pen-human-v0", verbose=0)
    message = str(err.value)
    assert "--demos" in message and "minari download D4RL/pen/human-v2" in message
    assert _leftovers(root) == []


def test_pen_random_dataset(root):
    dataset_id = collect("pen-random-v0", steps=150, verbose=0)
    episodes = list(minari.load_dataset(dataset_id).iterate_episodes())
    assert [len(e.actions) for e in episodes] == [100, 50]  # D4RL's 100-step pen horizon
    assert "success" in episodes[0].infos


# ---------------------------------------------------------------------------------------------------------
# Remote ids, unknown names, CLI
# ---------------------------------------------------------------------------------------------------------


def test_remote_minari_id_is_explained_not_downloaded(root):
    with pytest.raises(DatasetNotAvailableError) as err:
        resolve_dataset_id("D4RL/pointmaze/umaze-v2")
    message = str(err.value)
    assert "minari download D4RL/pointmaze/umaze-v2" in message
    assert "python -m sb3_pnf.data collect pointmaze-umaze-v0" in message
    with pytest.raises(DatasetNotAvailableError, match="Close matches"):
        resolve_dataset_id("pointmaze-umaz-v0")


def test_downloaded_remote_id_is_used_as_is(root):
    """A Minari dataset under its remote id (as `minari download` leaves it) is found and validated."""
    collect("pointmaze-umaze-v0", steps=300, dataset_id="D4RL/pointmaze/umaze-v2", verbose=0)
    assert resolve_dataset_id("D4RL/pointmaze/umaze-v2") == "D4RL/pointmaze/umaze-v2"
    dataset = minari.load_dataset("D4RL/pointmaze/umaze-v2")
    validate_minari_dataset(dataset, get_task("D4RL/pointmaze/umaze-v2"))
    with pytest.raises(DatasetMismatchError):
        validate_minari_dataset(dataset, "pen-human-v0")


def test_resolve_dataset_id_generates_task_datasets(root, maze_dataset):
    assert resolve_dataset_id(maze_dataset) == maze_dataset  # any local Minari id
    assert resolve_dataset_id("pointmaze-umaze-v0", steps=3000, verbose=0) == maze_dataset
    # generation options where nothing is generated: refused, never ignored (a file, a Minari id, arrays)
    for dataset in ("/data/maze.hdf5", maze_dataset, {"observations": np.zeros((2, 4))}):
        with pytest.raises(ConfigurationError, match=r"dataset_steps=3000 only apply to generated datasets"):
            resolve_dataset(dataset, steps=3000)
    with pytest.raises(ConfigurationError, match=r"dataset_seed=2 only apply"):
        resolve_dataset("/data/maze.npz", seed=2)


def test_cli_collect_with_hdf5_export_and_errors(root, tmp_path, capsys):
    out = tmp_path / "umaze.hdf5"
    assert cli(["collect", "pointmaze-umaze-v0", "--steps", "400", "--out", str(out), "--quiet"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == "sb3_pnf/pointmaze-umaze-n400-v0"
    exported = load_hdf5(out)
    for key, value in load_minari("sb3_pnf/pointmaze-umaze-n400-v0").items():
        np.testing.assert_array_equal(exported[key], value)

    assert cli(["collect", "pointmaze-umaz-v0", "--steps", "10"]) == 2
    assert "Did you mean: pointmaze-umaze-v0" in capsys.readouterr().err
    assert cli(["collect", "pen-human-v0", "--quiet"]) == 2
    assert "--demos" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli(["collect", "pointmaze-umaze-v0", "--steps", "0"])


def test_a_command_piped_into_one_that_stops_reading_ends_quietly(root):
    # `python -m sb3_pnf.data tasks | head -1`: head exits after its line, before the command's last write
    command = [sys.executable, "-m", "sb3_pnf.data", "tasks"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()
    stderr = process.stderr.read().decode()
    assert process.wait(timeout=120) == 141 and "Traceback" not in stderr and "BrokenPipe" not in stderr, stderr


def test_cli_tasks_and_refscores(root, capsys):
    assert cli(["tasks"]) == 0
    listing = capsys.readouterr().out
    # every task listed; a reference taken from D4RL (not measured for this env version) is starred, a measured one not
    assert "* D4RL's published reference" in listing
    rows = {line.split()[0]: line.split() for line in listing.splitlines()[1:] if line.strip()}
    for name, spec in TASKS.items():
        assert rows[name][2].endswith("*") == (spec.ref_min_source == "d4rl"), name
        assert rows[name][3].endswith("*") == (spec.ref_max_source == "d4rl"), name
    assert cli(["refscores", "pointmaze-umaze-v0", "--check", "--episodes", "2"]) == 0
    assert "reproduce the table" in capsys.readouterr().out
    assert cli(["refscores", "pointmaze-umaze-v0", "--episodes", "2"]) == 0  # measure without writing
    assert "pointmaze-umaze-v0: random" in capsys.readouterr().out


def test_the_sac_training_summary_counts_attempts_and_names_the_resumes():
    attempts = [1, 1, 2, 3, 3]
    ckpt = [{"timesteps": 10_000 * (i + 1), "train_seconds": 600.0 * (i + 1), "attempt": a} for i, a in enumerate(attempts)]
    assert training_summary(ckpt) == "50.0 min in 3 attempts (resumed at 20,000 and 30,000 steps) of SAC"
    assert training_summary(ckpt[:2]) == "20.0 min in 1 attempt of SAC"
    # checkpoints from before the record: nothing is claimed
    assert training_summary([{"timesteps": 10}]) == "" and training_summary([]) == ""
    # a run resumed from one of them: its time is not known, so no time is claimed (the card says "not recorded")
    assert training_summary([{"timesteps": 10}, {"timesteps": 20, "attempt": 2}]) == ""
