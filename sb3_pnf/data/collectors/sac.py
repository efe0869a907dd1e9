"""The ``sac`` recipes (D4RL's locomotion medium / medium-replay) from an SB3 SAC trained here to D4RL's medium level.

D4RL's *medium* data comes from a SAC "stopped early" and its *medium-replay* from that SAC's replay buffer up to
the stop. The stop is set here by **D4RL's own medium level of the same task**: the behaviour data's mean normalised
return of D4RL's ``<env>-medium-v2`` (:data:`sb3_pnf.envs.tasks.D4RL_BEHAVIOUR_SCORES`), turned into a return with
D4RL's reference scores. The SAC (:func:`train_sac`) trains in periods of ``eval_freq`` steps; after each it judges
the policy on stochastic episodes (the policy D4RL rolled out samples its actions): a *screen* of ``screen_episodes``;
where the screen's mean is within two standard errors of the level, a *confirmation* on ``confirm_episodes`` more.
Then it saves its model, its replay buffer, the random generators and the env's state mid-episode
(:mod:`sb3_pnf.envs.snapshot`), and last ``run.json``, the commit point: a run killed at any moment resumes from its
last complete checkpoint, and a resumed run is the run that was not interrupted, transition for transition. The run
stops at the first checkpoint whose confirmed mean reaches the level (:func:`first_at_level`); until then it goes on,
up to ``max_steps``, and :meth:`SACRun.progress` says how far it is.

The *expert* and *medium-expert* recipes need a converged policy; D4RL's was a SAC trained to completion, and the
experts that match it here are rl-baselines3-zoo's TQC agents (:mod:`sb3_pnf.data.experts`, ``--expert PATH``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import pickle
import time
from collections.abc import Iterator, Sequence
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
from sb3_pnf.common.rng import get_rng_states, set_rng_states
from sb3_pnf.data.card import TRAINING_KEY
from sb3_pnf.data.collectors.episodes import EpisodeRecorder, Policy, rollout_episodes
from sb3_pnf.data.collectors.minari_writer import datasets_root
from sb3_pnf.envs.factory import make_base_env, make_env, resolve_env_id
from sb3_pnf.envs.snapshot import restore_snapshot, supports_snapshot, take_snapshot
from sb3_pnf.envs.tasks import LOCAL_NAMESPACE, TaskSpec, get_task, medium_level_return

#: Replay-buffer arrays saved with each checkpoint (SB3's ``ReplayBuffer`` field names).
_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


class LevelNotReachedError(RuntimeError):
    """The SAC run has not reached the medium level yet; the message says how far it is and how to go on."""


@dataclass
class SACRun:
    """
    A SAC training run kept on disk: checkpoints with their stochastic evaluations, and the replay buffer.

    :param run_dir: the run's folder (``<datasets root>/sb3_pnf/.sac/<env id>-s<seed>``).
    :param total_steps: environment steps trained so far (the last complete checkpoint).
    :param checkpoints: ``{"timesteps", "transitions", "path", "resume", "mean_return", "std_return", "n_episodes",
        "screen_mean"}`` in training order; ``transitions`` is what the saved replay buffer held then, ``resume`` the
        file of the generators' and the env's states (absent in checkpoints written before it was saved: those
        resume with the episode under way cut), ``n_episodes`` counts the screen and, where one ran, the confirmation.
    :param level_return: the return the run stops at (D4RL's medium level of the task).
    :param warmup_steps: SB3's ``learning_starts``: the first steps take uniformly random actions.
    :param stopped_at: timesteps of the checkpoint that reached the level, None while it has not.
    """

    run_dir: Path
    total_steps: int = 0
    checkpoints: list[dict[str, Any]] = field(default_factory=list)
    level_return: float | None = None
    warmup_steps: int | None = None
    stopped_at: int | None = None

    @property
    def replay_buffer_path(self) -> Path:
        return self.run_dir / "replay_buffer.npz"

    @property
    def info_path(self) -> Path:
        return self.run_dir / "run.json"

    def save(self) -> None:
        """Write ``run.json`` atomically (the run's commit point)."""
        info = {
            "total_steps": self.total_steps,
            "level_return": self.level_return,
            "warmup_steps": self.warmup_steps,
            "stopped_at": self.stopped_at,
            "checkpoints": self.checkpoints,
        }
        write_text_atomic(self.info_path, json.dumps(info, indent=1))

    @classmethod
    def load(cls, run_dir: Path) -> SACRun:
        """The run in ``run_dir`` (empty if none was started)."""
        info = run_dir / "run.json"
        if not info.is_file():
            return cls(run_dir)
        data = json.loads(info.read_text())
        return cls(
            run_dir,
            data["total_steps"],
            data["checkpoints"],
            data.get("level_return"),
            data.get("warmup_steps"),
            data.get("stopped_at"),
        )

    @property
    def medium(self) -> dict[str, Any]:
        """The checkpoint that reached the level (:class:`LevelNotReachedError` while none has)."""
        if self.stopped_at is None:
            raise LevelNotReachedError(self.progress())
        return next(c for c in self.checkpoints if c["timesteps"] == self.stopped_at)

    def progress(self) -> str:
        """One paragraph: where the run stands against its level."""
        if not self.checkpoints:
            return f"The SAC run in {self.run_dir} has no checkpoint yet."
        best = max(self.checkpoints, key=lambda c: c["mean_return"])
        last = self.checkpoints[-1]
        head = (
            f"The SAC run in {self.run_dir} stopped at {self.stopped_at:,} steps, where it reached the level"
            if self.stopped_at is not None
            else f"The SAC run in {self.run_dir} has trained {self.total_steps:,} steps and has not reached the level yet"
        )
        return (
            f"{head} (return {self.level_return:.1f}): last checkpoint {last['mean_return']:.1f} ± "
            f"{_standard_error(last):.1f} (s.e., {last['n_episodes']} stochastic episodes), best "
            f"{best['mean_return']:.1f} at {best['timesteps']:,} steps."
            + (
                ""
                if self.stopped_at is not None
                else " Run `python -m sb3_pnf.data collect TASK` again (with a larger --sac-steps if it hit the cap) to "
                "resume it from that checkpoint."
            )
        )


def _standard_error(ckpt: dict[str, Any]) -> float:
    return float(ckpt["std_return"]) / math.sqrt(max(int(ckpt["n_episodes"]) - 1, 1))


def first_at_level(checkpoints: Sequence[dict[str, Any]], level_return: float, min_episodes: int) -> dict[str, Any] | None:
    """
    The stopping rule: the first checkpoint whose mean stochastic return over at least ``min_episodes`` episodes
    reaches ``level_return``, or None. A checkpoint judged on its screen alone never stops the run.
    """
    for ckpt in checkpoints:
        if ckpt["n_episodes"] >= min_episodes and ckpt["mean_return"] >= level_return:
            return ckpt
    return None


def needs_confirmation(screen_returns: np.ndarray, level_return: float) -> bool:
    """Whether a screen's mean is within two standard errors of the level (or above it): worth confirming."""
    se = float(np.std(screen_returns)) / math.sqrt(max(len(screen_returns) - 1, 1))
    return float(np.mean(screen_returns)) >= level_return - 2.0 * se


def sac_run_dir(spec: TaskSpec, seed: int = 0) -> Path:
    """Where the SAC run of a task's env lives; hidden, so Minari does not list it as a dataset."""
    return Path(datasets_root(), LOCAL_NAMESPACE, ".sac", f"{resolve_env_id(spec)}-s{seed}")


def save_replay_buffer(buffer: Any, n: int, path: Path) -> None:
    """The first ``n`` transitions of an SB3 replay buffer (uncompressed ``.npz``: fast to write), written atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **{name: getattr(buffer, name)[:n] for name in _BUFFER_FIELDS})


def load_replay_buffer(buffer: Any, path: Path, n: int, cut_last_episode: bool = False) -> None:
    """
    Fill an empty SB3 replay buffer with the first ``n`` saved transitions.

    :param cut_last_episode: mark the last one a truncation (a resume that cannot restore the env's state mid-episode
        starts a new episode there).
    """
    with np.load(path) as saved:
        if len(saved["rewards"]) < n:
            raise RuntimeError(f"{path} holds {len(saved['rewards'])} transitions, the checkpoint needs {n}.")
        for name in _BUFFER_FIELDS:
            getattr(buffer, name)[:n] = saved[name][:n]
    if n and cut_last_episode:
        buffer.dones[n - 1] = 1.0
        buffer.timeouts[n - 1] = 1.0
    buffer.pos, buffer.full = n, False


def save_resume_state(model: SAC, eval_env: Monitor, path: Path) -> None:
    """
    What a checkpoint needs besides the model and the buffer to go on as if never stopped: the global random
    generators (the policy's action noise, the buffer's sampling), the action space's and the evaluation env's
    generators, the training env's state mid-episode and its ``Monitor``'s rewards of the episode under way.
    """
    monitor = model.get_env().envs[0]  # type: ignore[union-attr]
    state = {
        "rng": get_rng_states(),
        "action_space": model.action_space.np_random.bit_generator.state,
        "env": take_snapshot(monitor),
        "monitor_rewards": list(monitor.rewards),
        "eval_env_np_random": eval_env.unwrapped.np_random.bit_generator.state,
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        pickle.dump(state, f)


def restore_resume_state(model: SAC, eval_env: Monitor, path: Path) -> None:
    """
    Put a model loaded with its env (reset once, ``force_reset=False``) and the evaluation env (reset once) in the
    state :func:`save_resume_state` saved. Call it after ``SAC.load``, which seeds every generator with the run's seed.
    """
    with open(path, "rb") as f:
        state = pickle.load(f)  # the run's own file, written by save_resume_state
    monitor = model.get_env().envs[0]  # type: ignore[union-attr]
    restore_snapshot(monitor, state["env"])
    monitor.rewards = list(state["monitor_rewards"])
    eval_env.unwrapped.np_random.bit_generator.state = state["eval_env_np_random"]
    model.action_space.np_random.bit_generator.state = state["action_space"]
    set_rng_states(state["rng"])


class LevelCheckpointCallback(BaseCallback):
    """
    Every ``freq`` steps: judge the policy on stochastic episodes (screen, then confirmation where the screen is near
    the level), save the replay buffer, the model and the resume state, record it in the run (saved last) and stop
    the training once the level is reached.

    The checkpoint is taken when a rollout starts: there every transition so far is in the buffer and every gradient
    step of it is done, so the saved state is a point the run can go on from exactly. (At ``on_step`` SB3 has
    stepped the env but neither stored the transition nor trained on it.)

    :param run: the run to record into.
    :param eval_env: evaluation env (the task's :func:`~sb3_pnf.envs.factory.make_env`, in a ``Monitor``).
    :param freq: checkpoint period in environment steps.
    :param screen_episodes: stochastic episodes of every checkpoint.
    :param confirm_episodes: episodes of the confirmation (the screen's included) where the screen is near the level.
    :param verbose: 1 prints each checkpoint's evaluation.
    """

    def __init__(
        self, run: SACRun, eval_env: Any, freq: int, screen_episodes: int, confirm_episodes: int, verbose: int = 0
    ) -> None:
        super().__init__(verbose)
        self.run, self.eval_env, self.freq = run, eval_env, freq
        self.screen_episodes, self.confirm_episodes = screen_episodes, confirm_episodes
        self.reached = False
        # The run's wall time so far, carried from checkpoint to checkpoint across attempts (a resumed run's card
        # then says what the whole training took, not its last attempt); unknown after a checkpoint that lacks it.
        last = run.checkpoints[-1] if run.checkpoints else None
        self._seconds_before = 0.0 if last is None else float(last.get("train_seconds", math.nan))
        self._attempt = 1 if last is None else int(last["attempt"]) + 1 if "attempt" in last else None
        self._attempt_started = time.perf_counter()

    def _episode_returns(self, n: int) -> np.ndarray:
        returns, _ = evaluate_policy(
            self.model, self.eval_env, n, deterministic=False, warn=False, return_episode_rewards=True
        )
        return np.asarray(returns, dtype=np.float64)

    def checkpoint(self) -> bool:
        """Judge, save and record the current model; True once the level is reached."""
        timesteps = self.model.num_timesteps
        level = float(self.run.level_return)
        # Judged first, so that the saved generators are those the training goes on with.
        returns = self._episode_returns(self.screen_episodes)
        screen_mean = float(returns.mean())
        if needs_confirmation(returns, level) and self.confirm_episodes > self.screen_episodes:
            returns = np.concatenate([returns, self._episode_returns(self.confirm_episodes - self.screen_episodes)])
        stored = int(self.model.replay_buffer.pos)
        save_replay_buffer(self.model.replay_buffer, stored, self.run.replay_buffer_path)
        path = self.run.run_dir / "checkpoints" / f"sac_{timesteps}_steps.zip"
        with atomic_path(path) as tmp:
            self.model.save(tmp)
        ckpt: dict[str, Any] = {
            "timesteps": timesteps,
            "transitions": stored,
            "path": str(path.relative_to(self.run.run_dir)),
        }
        if supports_snapshot(self.model.get_env().envs[0]):  # type: ignore[union-attr]
            resume = path.with_suffix(".resume.pkl")
            save_resume_state(self.model, self.eval_env, resume)
            ckpt["resume"] = str(resume.relative_to(self.run.run_dir))
        ckpt.update(
            {
                "mean_return": float(returns.mean()),
                "std_return": float(returns.std()),
                "n_episodes": len(returns),
                "screen_mean": screen_mean,
            }
        )
        seconds = self._seconds_before + (time.perf_counter() - self._attempt_started)
        if math.isfinite(seconds):
            ckpt["train_seconds"] = seconds
        if self._attempt is not None:
            ckpt["attempt"] = self._attempt
        self.run.checkpoints.append(ckpt)
        self.run.total_steps = timesteps
        reached = first_at_level([ckpt], level, self.confirm_episodes) is not None
        if reached:
            self.run.stopped_at = timesteps
        self.run.save()
        if self.verbose >= 1:
            print(
                f"SAC {timesteps:,} steps: stochastic return {ckpt['mean_return']:.1f} ± {_standard_error(ckpt):.1f} "
                f"(s.e., {len(returns)} episodes; level {level:.1f}){' - level reached' if reached else ''}",
                flush=True,
            )
        return reached

    def _on_rollout_start(self) -> None:
        timesteps = self.model.num_timesteps
        if timesteps % self.freq == 0 and timesteps > self.run.total_steps:
            self.reached = self.checkpoint()

    def _on_step(self) -> bool:
        return not self.reached


def train_sac(
    task: str | TaskSpec,
    max_steps: int | None = None,
    seed: int = 0,
    *,
    level_return: float | None = None,
    eval_freq: int = 10_000,
    screen_episodes: int = 20,
    confirm_episodes: int = 100,
    verbose: int = 1,
    torch_threads: int | None = 1,
    **sac_kwargs: Any,
) -> SACRun:
    """
    Train (or resume) the SB3 SAC run of a task's env until its policy reaches D4RL's medium level.

    A run that reached its level is returned as it is. Otherwise it resumes from its last checkpoint (model and
    replay buffer) and trains on, checkpointing every ``eval_freq`` steps, until the level or ``max_steps``. The
    replay buffer holds every transition, which is what *medium-replay* is cut from.

    :param task: task name or spec (tasks of one env share the run).
    :param max_steps: cap on environment steps (default: the task's ``sac_steps``).
    :param seed: training seed.
    :param level_return: the return to stop at (default: :func:`~sb3_pnf.envs.tasks.medium_level_return`).
    :param eval_freq: checkpoint period in environment steps.
    :param screen_episodes: stochastic evaluation episodes of every checkpoint.
    :param confirm_episodes: episodes a checkpoint must be judged on to stop the run.
    :param verbose: 0 silent, 1 progress bar and checkpoint evaluations.
    :param torch_threads: torch CPU threads while training (None: leave torch's setting). SAC's 256-unit MLPs at
        batch 256 gain nothing from intra-op threads; on the 2-core machines here 2 threads ran about 4x slower.
    :param sac_kwargs: passed to ``stable_baselines3.SAC`` (defaults: SB3's, which are rl-baselines3-zoo's for the
        MuJoCo tasks, with ``learning_starts`` 10 000 or a tenth of a short cap).
    :return: the run.
    """
    spec = get_task(task)
    max_steps = int(max_steps or spec.sac_steps)
    level = float(level_return if level_return is not None else medium_level_return(spec))
    run = SACRun.load(sac_run_dir(spec, seed))
    if run.level_return is not None and not math.isclose(run.level_return, level):
        raise ValueError(
            f"The SAC run in {run.run_dir} stops at return {run.level_return:.1f}, not {level:.1f}; "
            "delete the folder to train a new run for the other level."
        )
    run.level_return = level
    if run.stopped_at is not None or run.total_steps >= max_steps:
        return run
    (run.run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    env = Monitor(make_base_env(spec, collect=True))
    eval_env = Monitor(make_env(spec))
    eval_env.reset(seed=seed + 10_000)
    try:
        if run.checkpoints and run.replay_buffer_path.is_file():
            last = run.checkpoints[-1]
            # A checkpoint without its resume state (written before it was saved, or its file since removed) still
            # resumes, the old way: the episode under way is cut.
            exact = "resume" in last and (run.run_dir / last["resume"]).is_file()
            if verbose >= 1:
                print(
                    f"sb3_pnf: resuming the SAC run in {run.run_dir} at {last['timesteps']:,} steps"
                    + (
                        "."
                        if exact
                        else " (a checkpoint without its env and random state: the episode under way is cut there and "
                        "the run goes on as another run would)."
                    ),
                    flush=True,
                )
            env.reset(seed=seed)  # gymnasium steps only a reset env; the resume state then overwrites this one
            model = SAC.load(
                run.run_dir / last["path"], env=env, device="cpu", buffer_size=max_steps + 1, force_reset=not exact
            )
            load_replay_buffer(model.replay_buffer, run.replay_buffer_path, last["transitions"], cut_last_episode=not exact)
            if exact:
                restore_resume_state(model, eval_env, run.run_dir / last["resume"])
            remaining, reset = max_steps - model.num_timesteps, False
        else:
            if verbose >= 1:
                print(
                    f"sb3_pnf: training SAC on {resolve_env_id(spec)} to return {level:.1f} (at most {max_steps:,} steps; "
                    f"checkpoints in {run.run_dir}).",
                    flush=True,
                )
            kwargs = {
                "learning_starts": min(10_000, max(max_steps // 10, 1)),
                "buffer_size": max_steps + 1,
                "seed": seed,
                "device": "cpu",
            }
            kwargs.update(sac_kwargs)
            model = SAC("MlpPolicy", env, verbose=0, **kwargs)
            run.checkpoints, run.warmup_steps, remaining, reset = [], int(kwargs["learning_starts"]), max_steps, True
            run.save()
        callback = LevelCheckpointCallback(run, eval_env, eval_freq, screen_episodes, confirm_episodes, verbose=verbose)
        with torch_threads_set_to(torch_threads):
            model.learn(remaining, callback=callback, progress_bar=verbose >= 1, reset_num_timesteps=reset)
            if run.stopped_at is None and run.total_steps != model.num_timesteps:
                callback.checkpoint()  # the cap, when eval_freq does not divide it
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


def episodes_from_replay_buffer(arrays: dict[str, np.ndarray], n_transitions: int, policy: Any = None) -> list[EpisodeBuffer]:
    """
    The first ``n_transitions`` of saved SB3 replay-buffer arrays (:func:`save_replay_buffer`) as Minari episodes
    (episode ends from SB3's ``dones`` / ``timeouts``; the cut at ``n_transitions`` is a truncation).
    """
    n = min(n_transitions, len(arrays["rewards"]))
    obs = arrays["observations"][:n, 0]
    next_obs = arrays["next_observations"][:n, 0]
    actions = arrays["actions"][:n, 0]
    if policy is not None:  # SB3 stores squashed actions in [-1, 1]: back to the env's units
        actions = policy.unscale_action(actions)
    rewards = arrays["rewards"][:n, 0]
    dones = arrays["dones"][:n, 0].astype(bool)
    timeouts = arrays["timeouts"][:n, 0].astype(bool)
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


#: A checkpoint's record of the run's wall time so far and of the attempt that wrote it (not part of the data).
TIMING_KEYS = ("train_seconds", "attempt")


def training_summary(checkpoints: list[dict[str, Any]]) -> str:
    """
    What training the SAC run up to a checkpoint took, from its checkpoints' records: ``"133.2 min in 3 attempts
    (resumed at 30,000 and 350,000 steps)"``; empty where the checkpoints predate the record.
    """
    if not checkpoints or "train_seconds" not in checkpoints[-1]:
        return ""
    text = f"{checkpoints[-1]['train_seconds'] / 60:.1f} min"
    if all("attempt" in c for c in checkpoints):
        resumed = [f"{before['timesteps']:,}" for before, after in itertools.pairwise(checkpoints)
                   if after["attempt"] != before["attempt"]]  # fmt: skip
        attempts = checkpoints[-1]["attempt"]
        text += f" in {attempts} attempt{'s' if attempts > 1 else ''}"
        if resumed:
            listed = resumed[0] if len(resumed) == 1 else f"{', '.join(resumed[:-1])} and {resumed[-1]}"
            text += f" (resumed at {listed} steps)"
    return text + " of SAC"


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
    D4RL's medium recipes from the task env's SAC run, trained or resumed to the medium level as needed.

    :param level: ``"medium"`` (``steps`` transitions of the medium policy) or ``"medium_replay"`` (the replay
        buffer up to the medium checkpoint; ``steps`` is ignored).
    :param deterministic: roll out the policy's mean actions (D4RL sampled from the stochastic policy).
    :param sac_options: extra arguments of :func:`train_sac` (``eval_freq``, ``screen_episodes``, SAC kwargs).
    :return: (episodes, EnvSpec of the collection env, provenance for the dataset card).
    :raises LevelNotReachedError: the run hit ``sac_steps`` before the level; the message says how far it is.
    """
    run = train_sac(spec, sac_steps, seed=seed, verbose=verbose, **(sac_options or {}))
    medium = run.medium
    env = make_base_env(spec, collect=True)
    info = {
        "sac_run": str(run.run_dir),
        "level_return": run.level_return,
        # without its timing, which differs between two runs of the same transitions: the provenance goes into the
        # dataset's metadata, whose fingerprint says whether a dataset made again is the same data
        "medium_checkpoint": {k: v for k, v in medium.items() if k not in TIMING_KEYS},
        "warmup_steps": run.warmup_steps,
    }
    # for the card only; said as unknown rather than left out, so the card's generation time is not read as the cost
    info[TRAINING_KEY] = training_summary(run.checkpoints[: run.checkpoints.index(medium) + 1]) or (
        "not recorded (the SAC run's checkpoints predate the record): the generation time below is the last call's only"
    )
    model = SAC.load(run.run_dir / medium["path"], device="cpu")
    try:
        if level == "medium_replay":
            with np.load(run.replay_buffer_path) as saved:
                arrays = {name: saved[name] for name in _BUFFER_FIELDS}
            episodes = episodes_from_replay_buffer(arrays, medium["transitions"], model.policy)
        elif level == "medium":
            policy: Policy = lambda obs: model.predict(obs, deterministic=deterministic)[0]
            episodes = rollout_episodes(
                env, policy, steps, seed, verbose, desc=f"{spec.name} (SAC {medium['timesteps']:,} steps)"
            )
        else:
            raise ValueError(f"Unknown SAC dataset level {level!r}: medium or medium_replay.")
    finally:
        env.close()
    return episodes, env.spec, info
