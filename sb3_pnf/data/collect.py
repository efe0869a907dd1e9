"""Generate the tasks' datasets here, with D4RL's recipes, as local Minari datasets.

* maze (``maze_waypoint``): Q-iteration waypoints + PD controller + Gaussian action noise σ = 0.5 in the
  continuing task with goal resampling (``continuing_task=True, reset_target=True``); the stream is cut into
  episodes at each goal arrival (truncated, as Minari's D4RL/pointmaze datasets do), the next episode
  starting where the last ended with the new goal.
* ``random``: uniform actions, episodes ended by the env (terminated) or its time limit (truncated).
* ``sac``: an SB3 SAC trained online here (:func:`train_sac`), checkpointed and evaluated along the way and
  kept under ``<datasets root>/sb3_pnf/.sac/`` so datasets can be extended or regenerated; *expert* is the
  best checkpoint, *medium* the checkpoint closest to a third of the expert's return above random,
  *medium-replay* the replay buffer up to the medium checkpoint, *medium-expert* half medium, half expert.
* ``replay``: the env replays a demonstration file (D4RL's pen ``.hdf5`` with ``infos/qpos``, ``infos/qvel``,
  ``infos/desired_orien``, or DAPG's demo ``.pickle``) from each episode's recorded initial state.

Terminations and truncations are kept apart, and every episode stores its ``T + 1`` observations, so
``next_observations`` never cross an episode boundary. Datasets are written into a hidden temporary folder of
the datasets root and moved into place once complete: an interrupted run leaves no partial dataset.
"""

from __future__ import annotations

import contextlib
import json
import os
import pickle
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_pnf.envs.registry import (
    LOCAL_NAMESPACE,
    TaskSpec,
    dataset_id_for,
    datasets_root,
    effective_recipe,
    get_task,
    local_dataset_exists,
    make_base_env,
    make_env,
    resolve_env_id,
)

Policy = Callable[[Any], np.ndarray]


# ----------------------------------------------------------------------------------------------------------
# Episodes
# ----------------------------------------------------------------------------------------------------------


class EpisodeRecorder:
    """
    Accumulate one episode (``T + 1`` observations, ``T`` actions / rewards / flags) for a Minari ``EpisodeBuffer``.

    :param first_obs: the episode's first observation (array or Dict of arrays).
    :param first_info: the info that came with it; only the ``success`` flag is kept.
    """

    def __init__(self, first_obs: Any, first_info: dict[str, Any] | None = None) -> None:
        self.observations = [first_obs]
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminations: list[bool] = []
        self.truncations: list[bool] = []
        # Envs that report success (PointMaze, Adroit) get it stored per step; Adroit reports it from the first step
        # only, so the reset state then counts as not successful.
        self.success: list[bool] | None = [bool(first_info["success"])] if first_info and "success" in first_info else None
        self._success_known = self.success is not None

    def __len__(self) -> int:
        return len(self.actions)

    def add(
        self, action: np.ndarray, obs: Any, reward: float, terminated: bool, truncated: bool, info: dict[str, Any]
    ) -> None:
        """Record one step."""
        self.actions.append(np.asarray(action, dtype=np.float32))
        self.observations.append(obs)
        self.rewards.append(float(reward))
        self.terminations.append(bool(terminated))
        self.truncations.append(bool(truncated))
        if self.success is None and not self._success_known and "success" in info:
            self.success = [False]
        self._success_known = True
        if self.success is not None:
            self.success.append(bool(info.get("success", False)))

    def to_buffer(self, episode_id: int, seed: int | None = None) -> Any:
        """The episode as a ``minari.data_collector.EpisodeBuffer`` (numpy arrays, no jax needed)."""
        from minari.data_collector.episode_buffer import EpisodeBuffer

        if isinstance(self.observations[0], dict):
            observations: Any = {k: np.stack([np.asarray(o[k]) for o in self.observations]) for k in self.observations[0]}
        else:
            observations = np.stack([np.asarray(o) for o in self.observations])
        infos = {"success": np.asarray(self.success, dtype=bool)} if self.success is not None else None
        return EpisodeBuffer(
            id=episode_id,
            seed=seed,
            observations=observations,
            actions=np.stack(self.actions),
            rewards=list(self.rewards),
            terminations=list(self.terminations),
            truncations=list(self.truncations),
            infos=infos,
        )


def _progress(total: int, desc: str, verbose: int) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="step", disable=verbose < 1, mininterval=0.5, smoothing=0.05)


def rollout_episodes(
    env: Any,
    policy: Policy | None,
    steps: int,
    seed: int,
    verbose: int = 1,
    desc: str = "collect",
    first_episode_id: int = 0,
) -> list[Any]:
    """
    Run ``policy`` (None: uniform random actions) for exactly ``steps`` transitions, resetting on episode end.

    The last episode, cut by the step budget, is marked truncated.

    :return: Minari ``EpisodeBuffer`` s.
    """
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    recorder = EpisodeRecorder(obs, info)
    episodes = []
    with _progress(steps, desc, verbose) as bar:
        for t in range(steps):
            action = env.action_space.sample() if policy is None else policy(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            last = t == steps - 1
            recorder.add(action, obs, reward, terminated, truncated or (last and not terminated), info)
            if terminated or truncated or last:
                episodes.append(recorder.to_buffer(first_episode_id + len(episodes)))
                if not last:
                    obs, info = env.reset()
                    recorder = EpisodeRecorder(obs, info)
            bar.update(1)
    return episodes


def collect_transitions(
    env: Any, steps: int, policy: Policy | None = None, seed: int = 0, verbose: int = 0
) -> dict[str, np.ndarray]:
    """
    Run ``policy`` (None: uniform random actions) on a flat-observation env and return D4RL arrays
    (``observations, actions, rewards, next_observations, terminals, timeouts``), next states within episodes.

    :param env: a gymnasium env or an env id
    :param steps: number of transitions
    :param policy: ``obs -> action`` in the env's units, or None for uniform random actions
    :param seed: seed of the first reset and of the action space
    :param verbose: 1 shows a progress bar
    """
    import gymnasium as gym

    env = gym.make(env) if isinstance(env, str) else env
    episodes = rollout_episodes(env, policy, steps, seed, verbose=verbose)
    parts: dict[str, list[np.ndarray]] = {
        k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")
    }
    for episode in episodes:
        obs = np.asarray(episode.observations)
        parts["observations"].append(obs[:-1])
        parts["next_observations"].append(obs[1:])
        parts["actions"].append(np.asarray(episode.actions))
        parts["rewards"].append(np.asarray(episode.rewards, dtype=np.float64))
        parts["terminals"].append(np.asarray(episode.terminations, dtype=bool))
        parts["timeouts"].append(np.asarray(episode.truncations, dtype=bool))
    return {k: np.concatenate(v) for k, v in parts.items()}


# ----------------------------------------------------------------------------------------------------------
# Recipes
# ----------------------------------------------------------------------------------------------------------


def collect_maze(spec: TaskSpec, steps: int, seed: int = 0, noise: float = 0.5, verbose: int = 1) -> tuple[list[Any], Any]:
    """
    D4RL's Maze2D recipe: waypoint controller + N(0, noise²) action noise, continuing task with new goals.

    :return: (episodes, EnvSpec of the collection env).
    """
    from sb3_pnf.envs.maze_planner import WaypointController

    # The time limit is the whole stream: the env never resets, goals are resampled on arrival.
    env = make_base_env(spec, collect=True, max_episode_steps=steps)
    controller = WaypointController(env.unwrapped.maze)
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    obs, info = env.reset(seed=seed)
    recorder = EpisodeRecorder(obs, info)
    episodes = []
    try:
        with _progress(steps, f"{spec.name} (waypoint controller, σ={noise})", verbose) as bar:
            for t in range(steps):
                action = np.clip(controller(obs) + rng.normal(0.0, noise, size=2), -1.0, 1.0).astype(np.float32)
                next_obs, reward, terminated, truncated, info = env.step(action)
                last = t == steps - 1
                arrived = bool(info["success"])
                end = terminated or truncated or arrived or last
                recorder.add(action, next_obs, reward, terminated, end and not terminated, info)
                if end:
                    episodes.append(recorder.to_buffer(len(episodes)))
                    if last:
                        break
                    if terminated or truncated:  # pragma: no cover - the continuing task does neither before `last`
                        obs, info = env.reset()
                    else:
                        # The env has already drawn the next goal; the agent's next observation carries it.
                        obs = {**next_obs, "desired_goal": np.array(env.unwrapped.goal, dtype=np.float64)}
                    recorder = EpisodeRecorder(obs, info)
                else:
                    obs = next_obs
                bar.update(1)
            bar.update(bar.total - bar.n)
    finally:
        env.close()
    return episodes, env.spec


def collect_random(spec: TaskSpec, steps: int, seed: int = 0, verbose: int = 1) -> tuple[list[Any], Any]:
    """Uniformly random actions (D4RL's ``*-random``). :return: (episodes, EnvSpec of the collection env)."""
    env = make_base_env(spec, collect=True)
    try:
        episodes = rollout_episodes(env, None, steps, seed, verbose, desc=f"{spec.name} (random)")
    finally:
        env.close()
    return episodes, env.spec


def _state_at(group: Any, key: str, index: int) -> np.ndarray:
    return np.asarray(group[key][index])


def read_demonstrations(path: str | os.PathLike) -> list[dict[str, Any]]:
    """
    Read pen demonstrations as ``[{"actions": (T, 24), "init_state": {qpos, qvel, desired_orien}, "observations": ...}]``.

    Accepted: D4RL's hand ``.hdf5`` (``actions``, ``timeouts`` / ``terminals``, ``infos/qpos``, ``infos/qvel``,
    ``infos/desired_orien``) and DAPG's demo ``.pickle`` (a list of paths with ``actions`` and ``init_state_dict``).
    """
    from sb3_pnf.common.errors import DatasetError

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"Demonstration file '{path}' does not exist.")
    if path.suffix in (".pkl", ".pickle"):
        with open(path, "rb") as f:
            paths = pickle.load(f)
        try:
            return [
                {
                    "actions": np.asarray(p["actions"], dtype=np.float32),
                    "init_state": p["init_state_dict"],
                    "observations": p.get("observations"),
                }
                for p in paths
            ]
        except (TypeError, KeyError) as exc:
            raise DatasetError(
                f"{path}: expected DAPG's demo format (list of dicts with 'actions', 'init_state_dict')."
            ) from exc
    import h5py

    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in ("actions", "infos/qpos", "infos/qvel", "infos/desired_orien") if k not in f]
            if missing:
                raise DatasetError(
                    f"{path}: a replayable demonstration file needs {missing} (D4RL's hand_dapg layout stores the simulator "
                    "state in infos/)."
                )
            actions = f["actions"][()]
            n = len(actions)
            ends = np.zeros(n, dtype=bool)
            for key in ("timeouts", "terminals"):
                if key in f:
                    ends |= np.asarray(f[key][()], dtype=bool).reshape(-1)
            ends[-1] = True
            observations = f["observations"][()] if "observations" in f else None
            starts = np.concatenate([[0], np.flatnonzero(ends[:-1]) + 1])
            stops = np.flatnonzero(ends) + 1
            demos = []
            for a, b in zip(starts, stops, strict=True):
                init = {k: _state_at(f["infos"], k, a) for k in ("qpos", "qvel", "desired_orien")}
                demos.append(
                    {
                        "actions": actions[a:b],
                        "init_state": init,
                        "observations": None if observations is None else observations[a:b],
                    }
                )
    except OSError as exc:
        raise DatasetError(f"Could not read demonstration file '{path}': {exc} (truncated or corrupt?).") from exc
    return demos


def collect_replay(spec: TaskSpec, demos_path: str | os.PathLike, seed: int = 0, verbose: int = 1) -> tuple[list[Any], Any]:
    """
    Replay demonstrations in the env from their initial states (as Minari re-created D4RL's pen datasets).

    Observations are the env's, so the dataset is consistent with the simulator version installed here.

    :return: (episodes, EnvSpec of the collection env).
    """
    demos = read_demonstrations(demos_path)
    horizon = max(len(d["actions"]) for d in demos)
    env = make_base_env(spec, collect=True, max_episode_steps=horizon)
    episodes = []
    max_drift = 0.0
    try:
        with _progress(sum(len(d["actions"]) for d in demos), f"{spec.name} (replay {Path(demos_path).name})", verbose) as bar:
            for i, demo in enumerate(demos):
                obs, info = env.reset(
                    seed=seed + i, options={"initial_state_dict": {k: np.asarray(v) for k, v in demo["init_state"].items()}}
                )
                if demo.get("observations") is not None:
                    max_drift = max(max_drift, float(np.max(np.abs(obs - demo["observations"][0]))))
                recorder = EpisodeRecorder(obs, info)
                for t, action in enumerate(demo["actions"]):
                    obs, reward, terminated, truncated, info = env.step(action)
                    last = t == len(demo["actions"]) - 1
                    recorder.add(action, obs, reward, terminated, (truncated or last) and not terminated, info)
                    bar.update(1)
                    if terminated:
                        break
                episodes.append(recorder.to_buffer(i, seed=seed + i))
    finally:
        env.close()
    if max_drift > 1e-3:
        warnings.warn(f"Replayed initial observations differ from the file's by up to {max_drift:.3g}: another env version?")
    return episodes, env.spec


# ----------------------------------------------------------------------------------------------------------
# SAC pipeline (medium / medium-replay / expert / medium-expert)
# ----------------------------------------------------------------------------------------------------------


@dataclass
class SACRun:
    """
    A SAC training run kept on disk: checkpoints with their evaluation returns, and the replay buffer.

    :param run_dir: the run's folder (``<datasets root>/sb3_pnf/.sac/<env id>-s<seed>``).
    :param total_steps: environment steps trained so far.
    :param checkpoints: ``{"timesteps", "path", "mean_return", "std_return"}`` in training order.
    """

    run_dir: Path
    total_steps: int = 0
    checkpoints: list[dict[str, Any]] = field(default_factory=list)

    @property
    def replay_buffer_path(self) -> Path:
        return self.run_dir / "replay_buffer.pkl"

    @property
    def info_path(self) -> Path:
        return self.run_dir / "run.json"

    def save(self) -> None:
        """Write ``run.json`` atomically."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        tmp = self.info_path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps({"total_steps": self.total_steps, "checkpoints": self.checkpoints}, indent=1))
        os.replace(tmp, self.info_path)

    @classmethod
    def load(cls, run_dir: Path) -> SACRun:
        """The run in ``run_dir`` (empty if none was started)."""
        info = run_dir / "run.json"
        if not info.is_file():
            return cls(run_dir)
        data = json.loads(info.read_text())
        return cls(run_dir, data["total_steps"], data["checkpoints"])

    def up_to(self, steps: int) -> list[dict[str, Any]]:
        """Checkpoints taken within the first ``steps`` steps."""
        return [c for c in self.checkpoints if c["timesteps"] <= steps]

    def expert(self, steps: int) -> dict[str, Any]:
        """The best checkpoint within ``steps`` (latest on ties)."""
        ckpts = self.up_to(steps)
        if not ckpts:
            raise RuntimeError(f"No SAC checkpoint within {steps} steps in {self.run_dir}.")
        best = max(c["mean_return"] for c in ckpts)
        return [c for c in ckpts if c["mean_return"] == best][-1]

    def medium(self, steps: int, random_return: float, fraction: float = 1.0 / 3.0) -> dict[str, Any]:
        """
        The checkpoint (before the expert) whose return is closest to ``random + fraction · (expert − random)``:
        D4RL's "policy trained to about a third of the expert's performance".
        """
        expert = self.expert(steps)
        target = random_return + fraction * (expert["mean_return"] - random_return)
        ckpts = [c for c in self.up_to(steps) if c["timesteps"] <= expert["timesteps"]]
        return min(ckpts, key=lambda c: abs(c["mean_return"] - target))


def sac_run_dir(spec: TaskSpec, seed: int = 0) -> Path:
    """Where the SAC run of a task's env lives; hidden, so Minari does not list it as a dataset."""
    return Path(datasets_root(), LOCAL_NAMESPACE, ".sac", f"{resolve_env_id(spec)}-s{seed}")


class CheckpointEvalCallback(BaseCallback):
    """
    Every ``freq`` steps: save the model, evaluate it and record both in the run (which is saved, so an
    interrupted training keeps its checkpoints).

    :param run: the run to record into.
    :param eval_env: evaluation env (the task's :func:`~sb3_pnf.envs.registry.make_env`, in a ``Monitor``).
    :param freq: checkpoint period in environment steps.
    :param n_eval_episodes: evaluation episodes per checkpoint.
    :param verbose: 1 prints each checkpoint's return.
    """

    def __init__(self, run: SACRun, eval_env: Any, freq: int, n_eval_episodes: int, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.run, self.eval_env, self.freq, self.n_eval_episodes = run, eval_env, freq, n_eval_episodes

    def checkpoint(self) -> None:
        """Save, evaluate and record the current model."""
        timesteps = self.model.num_timesteps
        path = self.run.run_dir / "checkpoints" / f"sac_{timesteps}_steps.zip"
        self.model.save(path)
        mean, std = evaluate_policy(self.model, self.eval_env, self.n_eval_episodes, deterministic=True, warn=False)
        self.run.checkpoints.append(
            {
                "timesteps": timesteps,
                "path": str(path.relative_to(self.run.run_dir)),
                "mean_return": float(mean),
                "std_return": float(std),
            }
        )
        self.run.total_steps = timesteps
        self.run.save()
        if self.verbose >= 1:
            print(f"SAC {timesteps:,} steps: evaluation return {mean:.1f} ± {std:.1f}")

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.freq == 0:
            self.checkpoint()
        return True


def train_sac(
    task: str | TaskSpec,
    sac_steps: int | None = None,
    seed: int = 0,
    n_checkpoints: int = 20,
    n_eval_episodes: int = 5,
    verbose: int = 1,
    torch_threads: int | None = 1,
    **sac_kwargs: Any,
) -> SACRun:
    """
    Train (or extend) the SB3 SAC run of a task's env, keeping checkpoints and the replay buffer.

    A run that already has ``sac_steps`` steps is reused as is; a shorter one is resumed from its last
    checkpoint and replay buffer. The replay buffer holds every transition (its size is the run length), which
    is what *medium-replay* is cut from.

    :param task: task name or spec (tasks of one env share the run).
    :param sac_steps: total environment steps (default: the task's, 1 M).
    :param seed: training seed.
    :param n_checkpoints: checkpoints (each evaluated) over the run.
    :param n_eval_episodes: evaluation episodes per checkpoint.
    :param verbose: 0 silent, 1 progress bar and checkpoint returns.
    :param torch_threads: torch CPU threads while training (None: leave torch's setting). SAC's 256-unit
        MLPs at batch 256 gain nothing from intra-op threads; on the 2-core machines here 2 threads ran
        about 4x slower than 1.
    :param sac_kwargs: passed to ``stable_baselines3.SAC`` (defaults: SB3's, ``learning_starts`` 10 000 or a
        tenth of a short run).
    :return: the run.
    """
    from stable_baselines3 import SAC
    from stable_baselines3.common.monitor import Monitor

    spec = get_task(task)
    sac_steps = int(sac_steps or spec.sac_steps)
    run = SACRun.load(sac_run_dir(spec, seed))
    if run.total_steps >= sac_steps and run.replay_buffer_path.is_file():
        return run
    (run.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    freq = max(sac_steps // n_checkpoints, 1)
    env = make_base_env(spec, collect=True)
    eval_env = Monitor(make_env(spec))
    try:
        if run.checkpoints and run.replay_buffer_path.is_file():
            last = run.checkpoints[-1]
            if verbose >= 1:
                print(f"sb3_pnf: extending the SAC run in {run.run_dir} from {last['timesteps']:,} to {sac_steps:,} steps.")
            model = SAC.load(run.run_dir / last["path"], env=env, device="cpu")
            model.load_replay_buffer(run.replay_buffer_path)
            _grow_replay_buffer(model, sac_steps)
            run.checkpoints = [c for c in run.checkpoints if c["timesteps"] <= last["timesteps"]]
            remaining, reset = sac_steps - model.num_timesteps, False
        else:
            if verbose >= 1:
                print(
                    f"sb3_pnf: training SAC on {resolve_env_id(spec)} for {sac_steps:,} steps (checkpoints in {run.run_dir})."
                )
            kwargs = {
                "learning_starts": min(10_000, max(sac_steps // 10, 1)),
                "buffer_size": sac_steps + 1,
                "seed": seed,
                "device": "cpu",
            }
            kwargs.update(sac_kwargs)
            model = SAC("MlpPolicy", env, verbose=0, **kwargs)
            run.checkpoints, remaining, reset = [], sac_steps, True
        callback = CheckpointEvalCallback(run, eval_env, freq, n_eval_episodes, verbose=verbose)
        with _torch_threads(torch_threads):
            model.learn(remaining, callback=callback, progress_bar=verbose >= 1, reset_num_timesteps=reset)
            if not run.checkpoints or run.checkpoints[-1]["timesteps"] != model.num_timesteps:
                callback.checkpoint()  # the run's last step, when freq does not divide it
        tmp = run.run_dir / "replay_buffer.tmp.pkl"
        model.save_replay_buffer(tmp)
        os.replace(tmp, run.replay_buffer_path)
        run.total_steps = model.num_timesteps
        run.save()
    finally:
        env.close()
        eval_env.close()
    return run


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    """Temporarily set torch's intra-op thread count."""
    import torch as th

    old = th.get_num_threads()
    if n is not None:
        th.set_num_threads(n)
    try:
        yield
    finally:
        th.set_num_threads(old)


def _grow_replay_buffer(model: Any, size: int) -> None:
    """Give a loaded replay buffer room for ``size`` transitions, keeping its content in order."""
    old = model.replay_buffer
    if old.buffer_size > size:
        return
    if old.full:
        raise RuntimeError("The saved replay buffer wrapped around: medium-replay can no longer be cut from it.")
    new = type(old)(size + 1, old.observation_space, old.action_space, device=old.device, n_envs=old.n_envs)
    for name in ("observations", "next_observations", "actions", "rewards", "dones", "timeouts"):
        getattr(new, name)[: old.pos] = getattr(old, name)[: old.pos]
    new.pos = old.pos
    model.replay_buffer = new


def episodes_from_replay_buffer(buffer: Any, n_transitions: int, policy: Any = None) -> list[Any]:
    """
    The first ``n_transitions`` of an SB3 replay buffer as Minari episodes (episode ends from SB3's
    ``dones`` / ``timeouts``; the cut at ``n_transitions`` is a truncation).
    """
    n = min(n_transitions, buffer.pos if not buffer.full else buffer.buffer_size)
    obs = buffer.observations[:n, 0]
    next_obs = buffer.next_observations[:n, 0]
    actions = buffer.actions[:n, 0]
    if policy is not None:  # SB3 stores squashed actions in [-1, 1]: back to the env's units
        actions = policy.unscale_action(actions)
    rewards = buffer.rewards[:n, 0]
    dones = buffer.dones[:n, 0].astype(bool)
    timeouts = buffer.timeouts[:n, 0].astype(bool)
    terminated = dones & ~timeouts
    ends = dones.copy()
    ends[-1] = True
    episodes = []
    start = 0
    for stop in np.flatnonzero(ends) + 1:
        recorder = EpisodeRecorder(obs[start])
        for i in range(start, stop):
            recorder.add(
                actions[i], next_obs[i], rewards[i], terminated[i], not terminated[i] and (timeouts[i] or i == stop - 1), {}
            )
        episodes.append(recorder.to_buffer(len(episodes)))
        start = stop
    return episodes


def collect_sac(
    spec: TaskSpec,
    level: str,
    steps: int,
    seed: int = 0,
    sac_steps: int | None = None,
    verbose: int = 1,
    deterministic: bool = False,
    sac_options: dict[str, Any] | None = None,
) -> tuple[list[Any], Any, dict[str, Any]]:
    """
    D4RL's locomotion recipes from the task env's SAC run (trained or extended as needed).

    :param level: ``"medium"``, ``"medium_replay"``, ``"expert"`` or ``"medium_expert"``.
    :param steps: transitions to roll out (medium-expert: half each; medium-replay: ignored, it is the replay
        buffer up to the medium checkpoint).
    :param deterministic: roll out the policies' mean actions (D4RL sampled from the stochastic policy).
    :param sac_options: extra arguments of :func:`train_sac` (``n_checkpoints``, ``n_eval_episodes``, SAC kwargs).
    :return: (episodes, EnvSpec of the collection env, provenance for the dataset description).
    """
    from stable_baselines3 import SAC

    sac_steps = int(sac_steps or spec.sac_steps)
    run = train_sac(spec, sac_steps, seed=seed, verbose=verbose, **(sac_options or {}))
    random_return = spec.ref_min_score if spec.ref_min_score is not None else 0.0
    expert, medium = run.expert(sac_steps), run.medium(sac_steps, random_return)
    env = make_base_env(spec, collect=True)
    info = {"sac_steps": sac_steps, "expert_checkpoint": expert, "medium_checkpoint": medium}

    def policy_of(ckpt: dict[str, Any]) -> Policy:
        model = SAC.load(run.run_dir / ckpt["path"], device="cpu")
        return lambda obs: model.predict(obs, deterministic=deterministic)[0]

    try:
        if level == "medium_replay":
            model = SAC.load(run.run_dir / medium["path"], device="cpu")
            model.load_replay_buffer(run.replay_buffer_path)
            episodes = episodes_from_replay_buffer(model.replay_buffer, medium["timesteps"], model.policy)
        elif level in ("medium", "expert"):
            ckpt = medium if level == "medium" else expert
            episodes = rollout_episodes(
                env, policy_of(ckpt), steps, seed, verbose, desc=f"{spec.name} (SAC {ckpt['timesteps']:,} steps)"
            )
        elif level == "medium_expert":
            half = steps // 2
            episodes = rollout_episodes(env, policy_of(medium), half, seed, verbose, desc=f"{spec.name} (medium half)")
            episodes += rollout_episodes(
                env,
                policy_of(expert),
                steps - half,
                seed + 1,
                verbose,
                desc=f"{spec.name} (expert half)",
                first_episode_id=len(episodes),
            )
        else:
            raise ValueError(f"Unknown SAC dataset level {level!r}: medium, medium_replay, expert or medium_expert.")
    finally:
        env.close()
    return episodes, env.spec, info


# ----------------------------------------------------------------------------------------------------------
# Writing
# ----------------------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _minari_root(path: str) -> Iterator[None]:
    """Point Minari at another datasets root for the duration (Minari reads the variable on every call)."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = path
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def eval_env_spec(spec: TaskSpec) -> Any:
    """
    EnvSpec of the task's evaluation env for Minari's metadata (``recover_environment(eval_env=True)``).

    For mazes the fixed goal is written into the map as a ``"g"`` cell, as Minari's D4RL/pointmaze datasets do,
    so the recovered env evaluates like :func:`~sb3_pnf.envs.registry.make_env` without our wrappers.
    """
    kwargs: dict[str, Any] = {}
    if spec.eval_goal_cell is not None:
        base = make_base_env(spec)
        maze_map = [list(row) for row in base.unwrapped.maze.maze_map]
        base.close()
        row, col = spec.eval_goal_cell
        maze_map[row][col] = "g"
        kwargs["maze_map"] = maze_map
    env = make_base_env(spec, **kwargs)
    env.close()
    return env.spec


def write_minari_dataset(
    dataset_id: str,
    episodes: Sequence[Any],
    spec: TaskSpec,
    collect_env_spec: Any,
    algorithm_name: str,
    description: str,
) -> str:
    """
    Create a Minari dataset atomically: built in a hidden temporary folder of the datasets root, then renamed
    into place (same file system), so a failure or interruption leaves no partial dataset.

    :return: the dataset id.
    """
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id
    from minari.namespace import NAMESPACE_METADATA_FILENAME, namespace_hierarchy

    root = datasets_root()
    final = Path(root, dataset_id)
    if final.exists():
        raise FileExistsError(f"Minari dataset {dataset_id!r} already exists at {final}; delete it to regenerate.")
    if not episodes:
        raise ValueError("No episodes to write.")
    staging = tempfile.mkdtemp(prefix=".sb3_pnf-tmp-", dir=root)
    try:
        evaluation = eval_env_spec(spec)
        with _minari_root(staging), warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*author_email.*")
            minari.create_dataset_from_buffers(
                dataset_id,
                list(episodes),
                env=collect_env_spec,
                eval_env=evaluation,
                algorithm_name=algorithm_name,
                author="sb3_pnf",
                code_permalink="sb3_pnf.data.collect (python -m sb3_pnf.data collect)",
                ref_min_score=spec.ref_min_score,
                ref_max_score=spec.ref_max_score,
                description=description,
            )
        final.parent.mkdir(parents=True, exist_ok=True)
        # Minari marks each level of a namespace with a metadata file: bring those the root lacks.
        namespace = parse_dataset_id(dataset_id)[0]
        for level in namespace_hierarchy(namespace) if namespace else ():
            staged, target = Path(staging, level, NAMESPACE_METADATA_FILENAME), Path(root, level, NAMESPACE_METADATA_FILENAME)
            if staged.exists() and not target.exists():
                shutil.copy(staged, target)
        os.rename(Path(staging, dataset_id), final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dataset_id


def collect(
    task: str | TaskSpec,
    steps: int | None = None,
    seed: int = 0,
    *,
    sac_steps: int | None = None,
    demos: str | os.PathLike | None = None,
    noise: float | None = None,
    dataset_id: str | None = None,
    overwrite: bool = False,
    verbose: int = 1,
    sac_options: dict[str, Any] | None = None,
) -> str:
    """
    Generate a task's dataset with its recipe and store it as a local Minari dataset.

    :param task: task name (or alias).
    :param steps: transitions (default: D4RL's size for the task).
    :param seed: collection seed (and SAC training seed).
    :param sac_steps: SAC training steps for SAC-based datasets (default 1 M).
    :param demos: demonstration file to replay (pen); without one, pen-expert falls back to a SAC expert.
    :param noise: action noise σ of the maze recipe (default 0.5).
    :param dataset_id: Minari id to write (default :func:`~sb3_pnf.envs.registry.dataset_id_for` of the settings).
    :param overwrite: replace an existing dataset with that id.
    :param verbose: 0 silent, 1 messages and progress bars.
    :param sac_options: extra arguments of :func:`train_sac` for SAC-based datasets (``n_checkpoints``, ...).
    :return: the dataset id.
    """
    import minari

    spec = get_task(task)
    steps = int(steps if steps is not None else spec.default_steps)
    if steps < 1:
        raise ValueError(f"steps must be positive, got {steps}.")
    dataset_id = dataset_id or dataset_id_for(spec, None if steps == spec.default_steps else steps, seed, sac_steps)
    if local_dataset_exists(dataset_id):
        if not overwrite:
            if verbose >= 1:
                print(
                    f"sb3_pnf: dataset {dataset_id!r} already exists in {datasets_root()}; "
                    "pass overwrite=True / --force to regenerate it."
                )
            return dataset_id
        minari.delete_dataset(dataset_id)

    recipe = effective_recipe(spec, demos)
    extra: dict[str, Any] = {}
    if recipe.collector == "maze_waypoint":
        sigma = float(noise if noise is not None else recipe.kwargs.get("noise", 0.5))
        episodes, env_spec = collect_maze(spec, steps, seed, sigma, verbose)
        extra["noise"] = sigma
    elif recipe.collector == "random":
        episodes, env_spec = collect_random(spec, steps, seed, verbose)
    elif recipe.collector == "replay":
        episodes, env_spec = collect_replay(spec, recipe.kwargs["demos"], seed, verbose)
        extra["demos"] = os.path.basename(recipe.kwargs["demos"])
    elif recipe.collector == "sac":
        with _torch_threads(1):  # small MLPs: one thread is fastest (see train_sac)
            episodes, env_spec, extra = collect_sac(
                spec, recipe.kwargs["level"], steps, seed, sac_steps, verbose, sac_options=sac_options
            )
    else:  # pragma: no cover - the registry only uses the collectors above
        raise ValueError(f"Unknown collector {recipe.collector!r}.")

    n_steps = sum(len(e) for e in episodes)
    provenance = json.dumps(
        {"task": spec.name, "recipe": recipe.collector, "steps": n_steps, "seed": seed, **extra}, default=str
    )
    description = (
        f"{spec.name}: generated here by sb3_pnf with the D4RL recipe ({recipe.describe()}); {n_steps:,} steps in "
        f"{len(episodes):,} episodes. Provenance: {provenance}"
    )
    write_minari_dataset(dataset_id, episodes, spec, env_spec, recipe.collector, description)
    if verbose >= 1:
        print(
            f"sb3_pnf: wrote {dataset_id!r} ({n_steps:,} steps, {len(episodes):,} episodes) "
            f"to {Path(datasets_root(), dataset_id)}."
        )
    return dataset_id
