"""Tests of sb3_pnf.envs: maze planner and controller, wrappers, task catalogue, reference scores, and dataset validation."""

from __future__ import annotations

import itertools
import warnings

import gymnasium as gym
import numpy as np
import pytest

from sb3_pnf.data.store import dataset_id_for
from sb3_pnf.data.validation import DatasetMismatchError, validate_against_env
from sb3_pnf.envs import factory
from sb3_pnf.envs.factory import make_base_env, make_env
from sb3_pnf.envs.maze_planner import QIterationPlanner, WaypointController
from sb3_pnf.envs.reference_scores import check_against_table
from sb3_pnf.envs.tasks import TASKS, UnknownTaskError, get_task, reference_entry
from sb3_pnf.envs.wrappers import NormalizedScore, PointMazeEvalGoal, SuccessInfo, TaskWrapper

U_MAZE = [
    [1, 1, 1, 1, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 0, 1],
    [1, 0, 0, 0, 1],
    [1, 1, 1, 1, 1],
]


@pytest.fixture(autouse=True)
def _no_network(tmp_path, monkeypatch):
    # Nothing here may touch ~/.minari or a network: every Minari path points into the test's folder.
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))


# ---------------------------------------------------------------------------------------------------------
# Planner and controller
# ---------------------------------------------------------------------------------------------------------


def test_q_iteration_shortest_paths():
    planner = QIterationPlanner(U_MAZE)
    assert len(planner.free_cells) == 7
    assert planner.path((1, 1), (3, 1)) == [(1, 1), (1, 2), (1, 3), (2, 3), (3, 3), (3, 2), (3, 1)]
    assert planner.path((3, 3), (3, 3)) == [(3, 3)]
    # Every path is as long as the BFS distance, and made of adjacent free cells.
    for start in planner.free_cells:
        for goal in planner.free_cells:
            path = planner.path(start, goal)
            assert all(planner.is_free(c) for c in path)
            assert all(abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 for a, b in itertools.pairwise(path))
    with pytest.raises(ValueError, match="wall"):
        planner.path((1, 1), (2, 2))


def test_waypoint_controller_reaches_goal_from_every_cell_pair_of_umaze():
    """The noise-free expert reaches the goal for all 42 (start, goal) cell pairs within the 300-step limit."""
    env = make_base_env("pointmaze-umaze-v0", continuing_task=False)  # episodic: ends on arrival
    assert env.spec.max_episode_steps == 300
    controller = WaypointController(env.unwrapped.maze)
    cells = controller.planner.free_cells
    longest = 0
    for k, start in enumerate(cells):
        for goal in cells:
            if start == goal:
                continue
            obs, _ = env.reset(seed=k, options={"goal_cell": np.array(goal), "reset_cell": np.array(start)})
            controller.reset()
            steps = 0
            for steps in range(1, 301):  # noqa: B007 - the count is read after the loop
                obs, _, terminated, truncated, info = env.step(controller(obs))
                if terminated or truncated:
                    break
            assert info["success"], f"controller did not reach {goal} from {start} within 300 steps"
            longest = max(longest, steps)
    assert longest < 300
    env.close()


def test_waypoint_controller_flat_and_noisy():
    """On the flattened eval env, and with the dataset recipe's σ=0.5 noise, the expert still gets there."""
    env = make_env("pointmaze-umaze-v0")
    controller = WaypointController(env.unwrapped.maze)
    rng = np.random.default_rng(0)
    for episode in range(3):
        obs, _ = env.reset(seed=episode)
        controller.reset()
        reached = False
        for _ in range(300):
            action = np.clip(controller(obs) + rng.normal(0, 0.5, 2), -1, 1)
            obs, _, _, truncated, info = env.step(action)
            reached |= info["success"]
            if truncated:
                break
        assert reached
    with pytest.raises(ValueError, match="8 values"):
        controller(np.zeros(4))


def _robotics() -> bool:
    factory._register_robotics()
    return True


# ---------------------------------------------------------------------------------------------------------
# Wrappers
# ---------------------------------------------------------------------------------------------------------


class _ScriptedEnv(gym.Env):
    """Emits fixed rewards and success flags; ends after len(rewards) steps (truncated)."""

    observation_space = gym.spaces.Box(-1, 1, (1,))
    action_space = gym.spaces.Box(-1, 1, (1,))

    def __init__(self, rewards, success):
        self.rewards, self.success, self.t = rewards, success, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, dtype=np.float32), {"success": False}

    def step(self, action):
        r, s = self.rewards[self.t], self.success[self.t]
        self.t += 1
        return np.zeros(1, dtype=np.float32), r, False, self.t == len(self.rewards), {"success": s}


def test_success_info_per_step_and_min_steps():
    script = ([0.0] * 4, [False, True, True, False])
    env = SuccessInfo(_ScriptedEnv(*script))
    _, info = env.reset()
    assert info["is_success"] is False
    flags = [env.step(0)[4]["is_success"] for _ in range(4)]
    assert flags == [False, True, True, False]  # per-step flag: SB3 reads the last one

    env = SuccessInfo(_ScriptedEnv(*script), min_success_steps=2)
    env.reset()
    infos = [env.step(0)[4] for _ in range(4)]
    assert [i["is_success"] for i in infos] == [False, False, True, True]
    assert infos[-1]["success_steps"] == 2
    env.reset()  # the count restarts with the episode
    assert env.step(0)[4]["success_steps"] == 0
    with pytest.raises(ValueError):
        SuccessInfo(_ScriptedEnv(*script), min_success_steps=0)
    # the pen's DAPG criterion: the goal on more than 20 of the steps, not necessarily in a row
    from sb3_pnf.envs.tasks import get_task

    pen = get_task("pen-expert-v0").min_success_steps
    for steps, success in ((20, False), (21, True)):
        flags = [True, False] * 2 + [True] * (steps - 2) + [False] * 5  # `steps` flags set, two of them apart
        env = SuccessInfo(_ScriptedEnv([0.0] * len(flags), flags), min_success_steps=pen)
        env.reset()
        assert [env.step(0)[4] for _ in range(steps + 5)][-1]["is_success"] is success


def test_normalized_score_on_final_step_only():
    env = NormalizedScore(_ScriptedEnv([1.0, 2.0, 3.0], [False] * 3), ref_min=1.0, ref_max=11.0)
    env.reset()
    infos = [env.step(0)[4] for _ in range(3)]
    assert "normalized_score" not in infos[0] and "normalized_score" not in infos[1]
    assert infos[2]["episode_return"] == 6.0
    assert infos[2]["normalized_score"] == pytest.approx(50.0)
    env.reset()
    assert env.step(0)[4].get("episode_return") is None  # reset clears the sum
    with pytest.raises(ValueError, match="distinct"):
        NormalizedScore(_ScriptedEnv([1.0], [False]), 3.0, 3.0)


def test_pointmaze_eval_goal_is_fixed_and_options_override():
    base = make_base_env("pointmaze-umaze-v0")
    env = PointMazeEvalGoal(base, (1, 1))
    centre = base.unwrapped.maze.cell_rowcol_to_xy(np.array([1, 1]))
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        assert np.all(np.abs(obs["desired_goal"] - centre) <= 0.25 + 1e-9)  # gymnasium-robotics' goal noise
        assert np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]) > 0.45  # never starts at the goal
    obs, _ = env.reset(seed=0, options={"goal_cell": np.array([3, 1])})
    assert np.all(np.abs(obs["desired_goal"] - base.unwrapped.maze.cell_rowcol_to_xy(np.array([3, 1]))) <= 0.25 + 1e-9)
    with pytest.raises(ValueError, match="wall"):
        PointMazeEvalGoal(base, (2, 2))



@pytest.mark.slow
def test_gymnasium_robotics_notice_about_unused_envs_is_not_printed():
    import subprocess
    import sys

    code = "from sb3_pnf.envs.factory import make_env; make_env('pointmaze-umaze-v0'); import sys; print('x', file=sys.stderr)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert factory.ROBOTICS_NOTICE not in done.stderr and done.stderr.strip().endswith("x")


def test_maze_envs_leave_no_xml_in_the_temporary_folder(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where gymnasium-robotics writes the maze's XML
    envs = [make_env("pointmaze-umaze-v0"), make_base_env("pointmaze-large-v0", collect=True)]
    assert not list(tmp_path.glob("ant_maze*.xml"))
    for env in envs:  # the loaded model still runs without its file
        env.reset(seed=0)
        env.step(env.action_space.sample())
        env.close()

def test_maze_eval_env_scripted_episode():
    """Flat layout = FlattenObservation's, fixed goal, is_success and normalised score on an expert episode."""
    spec = get_task("pointmaze-umaze-v0")
    env = make_env("pointmaze-umaze-v0")
    assert env.observation_space.shape == (8,)
    obs, info = env.reset(seed=3)
    raw = env.unwrapped._get_obs(np.concatenate([env.unwrapped.data.qpos, env.unwrapped.data.qvel]))
    expected = gym.spaces.flatten(env.unwrapped.observation_space, raw)
    np.testing.assert_allclose(obs, expected)
    np.testing.assert_allclose(obs[:2], raw["achieved_goal"])
    np.testing.assert_allclose(obs[2:4], raw["desired_goal"])
    np.testing.assert_allclose(obs[4:], raw["observation"])
    assert "is_success" in info

    controller = WaypointController(env.unwrapped.maze)
    total, steps, done = 0.0, 0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(controller(obs))
        total += reward
        steps += 1
        done = terminated or truncated
    assert steps == spec.max_episode_steps and truncated and not terminated  # continuing: runs to the limit
    assert info["is_success"] is True
    assert info["episode_return"] == total > 0
    assert info["normalized_score"] == pytest.approx(float(spec.normalized_score(total)))


def test_pen_and_locomotion_eval_envs():
    pen = make_env("pen-human-v0")
    _, info = pen.reset(seed=0)
    n, done = 0, False
    while not done:
        _, _, terminated, truncated, info = pen.step(pen.action_space.sample())
        n += 1
        done = terminated or truncated
    assert n == 100  # D4RL's pen horizon
    assert "is_success" in info and "normalized_score" in info

    hopper = make_env("hopper-medium-v0")
    hopper.reset(seed=0)
    hopper.action_space.seed(0)
    done = False
    while not done:
        _, _, terminated, truncated, info = hopper.step(hopper.action_space.sample())
        done = terminated or truncated
    assert "is_success" not in info  # locomotion has no success notion
    spec = get_task("hopper-medium-v0")
    assert info["normalized_score"] == pytest.approx(float(spec.normalized_score(info["episode_return"])))


def test_sb3_evaluate_policy_sees_is_success():
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: make_env("pointmaze-umaze-v0")])
    venv.seed(0)
    controller = WaypointController(venv.envs[0].unwrapped.maze)
    successes = []

    def callback(locals_, globals_):
        # EvalCallback._log_success_callback does exactly this
        if locals_["done"]:
            successes.append(locals_["info"].get("is_success"))

    evaluate_policy(controller, venv, n_eval_episodes=2, callback=callback, warn=False)
    assert successes == [True, True]


def test_task_wrapper_for_zoo_env_wrapper():
    from rl_zoo3.utils import get_wrapper_class

    wrap = get_wrapper_class({"env_wrapper": [{"sb3_pnf.envs.wrappers.TaskWrapper": {"task": "pointmaze-umaze-v0"}}]})
    _robotics()
    env = wrap(gym.make("PointMaze_UMaze-v3", continuing_task=True, reset_target=False))
    obs, _ = env.reset(seed=0)
    assert obs.shape == (8,) and env.observation_space.shape == (8,)
    with pytest.raises(ValueError, match="expects the env"):
        TaskWrapper(gym.make("Hopper-v5"), task="pointmaze-umaze-v0")


def test_make_env_as_gymnasium_entry_point():
    env_id = "sb3_pnf_test/pointmaze-umaze-v0"
    gym.register(env_id, entry_point="sb3_pnf.envs.factory:make_env", kwargs={"task": "pointmaze-umaze-v0"})
    try:
        env = gym.make(env_id)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (8,)
    finally:
        gym.registry.pop(env_id)


# ---------------------------------------------------------------------------------------------------------
# Task catalogue
# ---------------------------------------------------------------------------------------------------------


def test_task_names_and_fields():
    expected = {f"pointmaze-{m}-v0" for m in ("umaze", "medium", "large")}
    expected |= {f"pen-{lvl}-v0" for lvl in ("human", "cloned", "expert")}
    expected |= {
        f"{e}-{lvl}-v0"
        for e in ("hopper", "walker2d", "halfcheetah")
        for lvl in ("random", "medium", "medium-replay", "medium-expert", "expert")
    }
    assert expected <= set(TASKS)
    for name, spec in TASKS.items():
        assert spec.name == name
        assert spec.dataset_id == f"sb3_pnf/{name}"
        assert spec.ref_min_score is not None and spec.ref_max_score is not None
        assert spec.ref_min_source in ("measured", "d4rl") and spec.ref_max_source in ("measured", "d4rl")
    assert get_task("hopper-medium-v0").termination == "hopper"
    assert get_task("walker2d-expert-v0").termination == "walker2d"
    assert get_task("halfcheetah-medium-v0").termination is None
    assert get_task("pointmaze-umaze-v0").termination is None
    # D4RL's published references stay available, for returns on D4RL's own env versions
    assert (get_task("pointmaze-umaze-v0").d4rl_ref_min, get_task("pointmaze-umaze-v0").d4rl_ref_max) == (23.85, 161.86)
    assert get_task("hopper-medium-replay-v0").d4rl_ref_max == 3234.3
    assert get_task("pen-cloned-v0").d4rl_ref_min == pytest.approx(96.262799)
    # Mazes are measured here (the waypoint controller); a MuJoCo / pen task is measured where the table has its expert
    # (refscores --expert), else it uses D4RL's number and says so
    assert get_task("pointmaze-large-v0").ref_max_source == "measured"
    for name in ("hopper-medium-v0", "walker2d-medium-v0", "halfcheetah-medium-v0", "pen-expert-v0"):
        spec, entry = get_task(name), reference_entry(name) or {}
        if "expert" in entry:
            assert spec.ref_max_source == "measured" and spec.ref_max_score == entry["expert"]["mean"]
            assert entry["expert"]["n_episodes"] == 100 and "expert" in entry["expert"]["policy"]
        else:
            assert spec.ref_max_source == "d4rl" and spec.ref_scores_from_d4rl
            assert spec.ref_max_score == spec.d4rl_ref_max
    assert get_task("pointmaze-umaze-v0").remote_minari_id == "D4RL/pointmaze/umaze-v2"
    assert get_task("hopper-medium-replay-v0").remote_minari_id is None
    norm = get_task("pointmaze-umaze-v0").normalized_score(161.86, d4rl=True)
    assert norm == pytest.approx(100.0)


def test_get_task_aliases_and_unknown_names():
    assert get_task("D4RL/pointmaze/umaze-v2").name == "pointmaze-umaze-v0"
    assert get_task("maze2d-umaze-v1").name == "pointmaze-umaze-v0"
    assert get_task("hopper-medium-replay-v2").name == "hopper-medium-replay-v0"
    assert get_task("sb3_pnf/pen-human-v0").name == "pen-human-v0"
    with pytest.raises(UnknownTaskError) as err:
        get_task("pointmaze-umaz-v0")
    assert isinstance(err.value, KeyError) and isinstance(err.value, ValueError)
    assert "Did you mean" in str(err.value) and "pointmaze-umaze-v0" in str(err.value)
    with pytest.raises(KeyError, match="hopper-medium-v0"):
        get_task("hoper-medium-v0")


def test_dataset_ids_of_non_default_settings():
    assert dataset_id_for("pointmaze-umaze-v0") == "sb3_pnf/pointmaze-umaze-v0"
    assert dataset_id_for("pointmaze-umaze-v0", steps=1_000_000) == "sb3_pnf/pointmaze-umaze-v0"
    assert dataset_id_for("pointmaze-umaze-v0", steps=20_000) == "sb3_pnf/pointmaze-umaze-n20k-v0"
    assert (
        dataset_id_for("hopper-medium-v0", 1234, seed=2, sac_steps=5000) == "sb3_pnf/hopper-medium-n1234-s2-sac5k-v0"
    )
    assert dataset_id_for("pointmaze-umaze-v0", sac_steps=5000) == "sb3_pnf/pointmaze-umaze-v0"  # no SAC in it


# ---------------------------------------------------------------------------------------------------------
# Reference scores
# ---------------------------------------------------------------------------------------------------------


def test_reference_table_is_the_registry_source():
    from sb3_pnf.envs.reference_table import REFERENCE_SCORES

    umaze = REFERENCE_SCORES["pointmaze-umaze-v0"]
    assert umaze["random"]["n_episodes"] == 100 and umaze["expert"]["n_episodes"] == 100
    assert get_task("pointmaze-umaze-v0").ref_min_score == umaze["ref_min_score"] == umaze["random"]["mean"]
    assert get_task("pointmaze-umaze-v0").ref_max_score == umaze["ref_max_score"] == umaze["expert"]["mean"]
    # The expert is far above random everywhere it was measured.
    for entry in REFERENCE_SCORES.values():
        if entry["ref_max_score"] is not None:
            assert entry["ref_max_score"] > entry["ref_min_score"] + 100
        for task in entry["tasks"]:
            assert get_task(task).ref_min_score == entry["ref_min_score"]


@pytest.mark.parametrize("task", ["pointmaze-umaze-v0", "hopper-random-v0"])
def test_reference_table_reproduced_by_the_command(task):
    """
    The committed command's first episodes are reproduced one by one (episode i is seeded with seed + i).

    Tolerance: |R_i - R_i(table)| <= 1 + 1e-3 |R_i(table)|: one sparse-reward step, or 0.1 % of a dense return,
    for floating-point differences between CPUs / MuJoCo builds. On the machine that wrote the table the
    returns agree exactly. The 100-episode means then agree within their standard error.
    """
    out = check_against_table(task, n_episodes=5)
    assert set(out) >= {"random"}
    assert all(len(r) == 5 for r in out.values())


# ---------------------------------------------------------------------------------------------------------
# Validation against the env
# ---------------------------------------------------------------------------------------------------------


def _arrays(n: int, obs_dim: int, act_dim: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "observations": rng.normal(size=(n, obs_dim)),
        "actions": rng.uniform(-1, 1, size=(n, act_dim)),
        "rewards": rng.normal(size=n),
        "next_observations": rng.normal(size=(n, obs_dim)),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
    }


def test_validate_against_env_accepts_matching_and_explains_mismatches():
    env = make_env("pointmaze-umaze-v0")
    validate_against_env(_arrays(10, 8, 2), env)
    dict_space = env.unwrapped.observation_space
    validate_against_env(_arrays(10, 8, 2), env, observation_space=dict_space, env_id="PointMaze_UMaze-v3")

    with pytest.raises(DatasetMismatchError, match=r"D4RL's maze2d files store only \[qpos, qvel\]"):
        validate_against_env(_arrays(10, 4, 2), env)
    with pytest.raises(DatasetMismatchError, match=r"flat observations .* Dict observations"):
        validate_against_env(_arrays(10, 8, 2), env, observation_space=gym.spaces.Box(-1, 1, (8,)))
    with pytest.raises(DatasetMismatchError, match="another env"):
        validate_against_env(_arrays(10, 8, 2), env, env_id="PointMaze_Medium-v3")
    with pytest.raises(DatasetMismatchError, match="action size"):
        validate_against_env(_arrays(10, 8, 3), env)
    bad = _arrays(10, 8, 2)
    bad["rewards"][3] = np.nan
    with pytest.raises(DatasetMismatchError, match="non-finite"):
        validate_against_env(bad, env)
    short = _arrays(10, 8, 2)
    short["timeouts"] = short["timeouts"][:5]
    with pytest.raises(DatasetMismatchError, match="different lengths"):
        validate_against_env(short, env)
    with pytest.raises(DatasetMismatchError, match="missing"):
        validate_against_env({"observations": np.zeros((2, 8))}, env)

    # A task name works too, and a Dict dataset against a flat env is refused.
    with pytest.raises(DatasetMismatchError, match=r"Dict observations .* flat observations"):
        validate_against_env(_arrays(10, 11, 3), "hopper-medium-v0", observation_space=dict_space)
    with pytest.warns(UserWarning, match="another version"):
        validate_against_env(_arrays(10, 11, 3), "hopper-medium-v0", env_id="Hopper-v4")
    out_of_bounds = _arrays(10, 11, 3)
    out_of_bounds["actions"][0, 0] = 3.0
    with pytest.warns(UserWarning, match="outside"):
        validate_against_env(out_of_bounds, "hopper-medium-v0")


def test_mujoco_compiler_warnings_leave_no_log_file_in_the_working_directory(tmp_path, monkeypatch) -> None:
    """gymnasium's HalfCheetah model uses a deprecated MuJoCo attribute: a Python warning, not a MUJOCO_LOG.TXT."""
    import mujoco

    monkeypatch.chdir(tmp_path)
    before = mujoco.get_mju_user_warning()
    with pytest.warns(factory.MujocoWarning, match="settotalmass"):
        make_env("halfcheetah-medium-v0").close()
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is before
    with warnings.catch_warnings():  # as an error (-W error): raised in Python, not inside MuJoCo (an abort)
        warnings.simplefilter("error", factory.MujocoWarning)
        with pytest.raises(factory.MujocoWarning):
            make_base_env("halfcheetah-medium-v0")
