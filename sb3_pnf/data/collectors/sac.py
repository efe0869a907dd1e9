"""The ``sac`` recipes (D4RL's locomotion medium / medium-replay / expert / medium-expert) from an SB3 SAC run.

An SB3 SAC is trained online here (:func:`train_sac`), checkpointed and evaluated along the way, and kept under
``<datasets root>/sb3_pnf/.sac/`` so datasets can be extended or regenerated; *expert* is the best checkpoint,
*medium* the checkpoint closest to a third of the expert's return above random, *medium-replay* the replay buffer
up to the medium checkpoint, *medium-expert* half medium, half expert.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from minari.data_collector.episode_buffer import EpisodeBuffer
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_pnf.common.io import atomic_path, write_text_atomic
from sb3_pnf.data.collectors.episodes import EpisodeRecorder, Policy, rollout_episodes
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.envs.factory import make_base_env, make_env, resolve_env_id
from sb3_pnf.envs.tasks import LOCAL_NAMESPACE, TaskSpec, get_task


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
        info = {"total_steps": self.total_steps, "checkpoints": self.checkpoints}
        write_text_atomic(self.info_path, json.dumps(info, indent=1))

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
    :param eval_env: evaluation env (the task's :func:`~sb3_pnf.envs.factory.make_env`, in a ``Monitor``).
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
        with atomic_path(path) as tmp:
            self.model.save(tmp)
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
        with torch_threads_set_to(torch_threads):
            model.learn(remaining, callback=callback, progress_bar=verbose >= 1, reset_num_timesteps=reset)
            if not run.checkpoints or run.checkpoints[-1]["timesteps"] != model.num_timesteps:
                callback.checkpoint()  # the run's last step, when freq does not divide it
        with atomic_path(run.replay_buffer_path) as tmp:
            model.save_replay_buffer(tmp)
        run.total_steps = model.num_timesteps
        run.save()
    finally:
        env.close()
        eval_env.close()
    return run


@contextlib.contextmanager
def torch_threads_set_to(n: int | None) -> Iterator[None]:
    """Temporarily set torch's intra-op thread count (None: leave it)."""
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


def episodes_from_replay_buffer(buffer: Any, n_transitions: int, policy: Any = None) -> list[EpisodeBuffer]:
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
) -> tuple[list[EpisodeBuffer], Any, dict[str, Any]]:
    """
    D4RL's locomotion recipes from the task env's SAC run (trained or extended as needed).

    :param level: ``"medium"``, ``"medium_replay"``, ``"expert"`` or ``"medium_expert"``.
    :param steps: transitions to roll out (medium-expert: half each; medium-replay: ignored, it is the replay
        buffer up to the medium checkpoint).
    :param deterministic: roll out the policies' mean actions (D4RL sampled from the stochastic policy).
    :param sac_options: extra arguments of :func:`train_sac` (``n_checkpoints``, ``n_eval_episodes``, SAC kwargs).
    :return: (episodes, EnvSpec of the collection env, provenance for the dataset description).
    """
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
