"""Dataset cards: what a generated dataset is, written beside it (``card.json`` in its Minari folder).

A card records the recipe, the source policy and its checksum, the size, the behaviour data's normalised return
(mean, standard error, min, max over episodes) against D4RL's published figure for the same dataset, how long the
generation took and on what machine, and the command and code that made it. ``python -m sb3_pnf.data info DATASET``
shows it; ``python -m sb3_pnf.data tasks`` shows each local dataset's behaviour score; a study's report lists the
cards of the datasets it used.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import shlex
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.common.precision import NATIVE_BF16_CPU_FLAGS, cpu_flags
from sb3_pnf.envs.tasks import D4RL_BEHAVIOUR_SCORES, TaskSpec, normalized_score

CARD_FILENAME = "card.json"


def machine_description() -> dict[str, Any]:
    """The machine a dataset was generated on: CPU model, cores, native bf16, Python and platform."""
    model = "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            model = next((line.partition(":")[2].strip() for line in f if line.startswith("model name")), model)
    except OSError:
        pass
    flags = cpu_flags()
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "native_bf16": any(flag in flags for flag in NATIVE_BF16_CPU_FLAGS),
        "avx2": "avx2" in flags,
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
    }


#: Beside a behaviour score taken over windows of a maze's stream (:func:`behaviour_returns`), on every card.
STREAM_WINDOW_NOTE = (
    "a window of the stream is not an evaluation episode: the goal moves on arrival, so a window counts the rewards "
    "of reaching each goal once, where an evaluation episode keeps its goal and rewards every step at it; the score "
    "says how the data was made, not how well its controller does, and can lie below a random policy's"
)


def behaviour_returns(spec: TaskSpec, episode_rewards: Sequence[Sequence[float]]) -> tuple[np.ndarray, str]:
    """
    The returns a dataset's behaviour score is computed over, and how they were cut.

    Episodes of the env for the episodic tasks. A maze dataset is one continuing stream (the goal moves on arrival,
    the ball is never reset) cut into episodes at each arrival, so its "episodes" are segments of any length; its
    returns are taken over consecutive windows of the evaluation horizon instead (the last, shorter window dropped).
    Such a window is not an evaluation episode: in the stream the goal moves on arrival, so a window counts one
    arrival's rewards per goal reached, while an evaluation episode keeps its goal and rewards every step spent at it
    (:data:`STREAM_WINDOW_NOTE`).

    :param episode_rewards: each episode's rewards, in the dataset's order
    :return: (returns, what they are over)
    """
    if spec.family != "maze":
        return np.array([float(np.sum(r)) for r in episode_rewards], dtype=np.float64), "episodes"
    parts = [np.asarray(r, dtype=np.float64) for r in episode_rewards]
    stream = np.concatenate(parts) if parts else np.zeros(0)
    horizon = spec.max_episode_steps
    n = len(stream) // horizon
    if n == 0:
        return np.array([float(stream.sum())]), f"the whole stream ({len(stream)} steps, shorter than {horizon})"
    return stream[: n * horizon].reshape(n, horizon).sum(axis=1), f"{horizon}-step windows of the stream"


def return_summary(returns: Sequence[float]) -> dict[str, float | int]:
    """Mean, standard error (sample s.d. / √n), min and max of episode scores."""
    values = np.asarray(returns, dtype=np.float64)
    n = len(values)
    se = float(values.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    return {"mean": float(values.mean()), "se": se, "min": float(values.min()), "max": float(values.max()), "n": n}


def cpu_description() -> dict[str, Any]:
    """
    The CPU part of :func:`machine_description` (model, cores, native bf16, AVX2): what a job's speed depends on. A
    study records it with each job, since the same host name can be another machine from one sitting to the next.
    """
    described = machine_description()
    return {key: described[key] for key in ("cpu", "cores", "native_bf16", "avx2")}


#: The key of the SAC collector's training summary in a card's ``extra`` (``training_summary`` in
#: :mod:`sb3_pnf.data.collectors.sac`): the card shows it, the dataset's metadata does not (it differs between two runs
#: of the same transitions).
TRAINING_KEY = "behaviour_policy_training"


@dataclass
class DatasetCard:
    """
    The facts of one generated dataset.

    :param dataset_id: its Minari id.
    :param task: the task it was made for.
    :param recipe: the recipe in words.
    :param source: the behaviour policy: kind, file, SHA-256, where it comes from, how actions were drawn.
    :param transitions: number of transitions.
    :param episodes: number of episodes.
    :param score: the behaviour data's normalised episode return with the task's references
        (:func:`return_summary`), and ``references``: ``"measured"`` or ``"d4rl"``.
    :param d4rl_score: the same with D4RL's published references (comparable with :attr:`d4rl_published`).
    :param d4rl_name: D4RL's name of the equivalent dataset.
    :param d4rl_published: D4RL's behaviour-data mean normalised return for it, where known.
    :param generation_seconds: wall time of the generation.
    :param machine: :func:`machine_description`.
    :param command: the command that made it.
    :param code: :func:`sb3_pnf.version.code_version` at generation.
    :param created: UTC time, ISO format.
    :param extra: recipe-specific facts (the SAC checkpoint a medium dataset stops at, the warm-up, the noise).
    :param scored_over: what the behaviour score's returns are over (episodes, or a maze stream's windows).
    """

    dataset_id: str
    task: str
    recipe: str
    source: dict[str, Any]
    transitions: int
    episodes: int
    score: dict[str, Any]
    d4rl_score: dict[str, Any] | None
    d4rl_name: str | None
    d4rl_published: float | None
    generation_seconds: float
    machine: dict[str, Any]
    command: str
    code: dict[str, Any]
    created: str = field(default_factory=lambda: datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"))
    extra: dict[str, Any] = field(default_factory=dict)
    scored_over: str = "episodes"

    @classmethod
    def from_episodes(
        cls,
        dataset_id: str,
        spec: TaskSpec,
        recipe: str,
        source: dict[str, Any],
        episode_returns: Sequence[float],
        transitions: int,
        generation_seconds: float,
        command: str,
        code: dict[str, Any],
        extra: dict[str, Any] | None = None,
        scored_over: str = "episodes",
    ) -> DatasetCard:
        """A card from the returns of :func:`behaviour_returns` (the task's references normalise them)."""
        returns = np.asarray(episode_returns, dtype=np.float64)
        score: dict[str, Any] = {"references": "d4rl" if spec.ref_scores_from_d4rl else "measured"}
        if spec.ref_min_score is not None and spec.ref_max_score is not None:
            score.update(return_summary(spec.normalized_score(returns)))
        d4rl_score = None
        if spec.d4rl_ref_min is not None and spec.d4rl_ref_max is not None:
            d4rl_score = return_summary(normalized_score(returns, spec.d4rl_ref_min, spec.d4rl_ref_max))
        return cls(
            dataset_id=dataset_id,
            task=spec.name,
            recipe=recipe,
            source=source,
            transitions=int(transitions),
            episodes=len(returns),
            score=score,
            d4rl_score=d4rl_score,
            d4rl_name=spec.d4rl_name,
            d4rl_published=D4RL_BEHAVIOUR_SCORES.get(spec.d4rl_name or ""),
            generation_seconds=float(generation_seconds),
            machine=machine_description(),
            command=command,
            code=code,
            extra=dict(extra or {}),
            scored_over=scored_over,
        )

    def rescored(self, spec: TaskSpec, episode_rewards: Sequence[Sequence[float]]) -> DatasetCard:
        """The same card with its behaviour score computed again from the dataset (by the current scoring rule)."""
        returns, over = behaviour_returns(spec, episode_rewards)
        fresh = DatasetCard.from_episodes(
            self.dataset_id, spec, self.recipe, self.source, returns, self.transitions, self.generation_seconds,
            self.command, self.code, self.extra, over,
        )  # fmt: skip
        return dataclasses.replace(fresh, machine=self.machine, created=self.created, episodes=self.episodes)

    def for_commit(self) -> DatasetCard:
        """
        The card as it is committed: absolute paths in the command cut to their file names, so that a committed card
        names no machine's folders (the expert's checksum says which file it was).
        """
        words = [os.path.basename(w) if os.path.isabs(w) else w for w in shlex.split(self.command)]
        return dataclasses.replace(self, command=shlex.join(words))

    def to_json(self) -> str:
        """The card as JSON (what ``card.json`` holds)."""
        return json.dumps(asdict(self), indent=1, default=str)

    def write(self, folder: str | os.PathLike) -> Path:
        """Write ``card.json`` into a dataset folder, atomically."""
        return write_text_atomic(Path(folder, CARD_FILENAME), self.to_json() + "\n")

    @classmethod
    def read(cls, folder: str | os.PathLike) -> DatasetCard | None:
        """The card in a dataset folder, or None where there is none."""
        path = Path(folder, CARD_FILENAME)
        if not path.is_file():
            return None
        return cls(**json.loads(path.read_text()))

    def behaviour_line(self) -> str:
        """``62.3 ± 0.4 (D4RL 62.1)``: the behaviour score, and D4RL's where published."""
        score = self.d4rl_score if self.d4rl_published is not None and self.d4rl_score else self.score
        if "mean" not in score:
            return "-"
        text = f"{score['mean']:.1f} ± {score['se']:.1f}"
        return text + (f" (D4RL {self.d4rl_published:.1f})" if self.d4rl_published is not None else "")

    def render(self) -> str:
        """The card as Markdown."""
        src = self.source
        lines = [
            f"### Dataset card: `{self.dataset_id}`",
            "",
            "| field | value |",
            "| --- | --- |",
            f"| task | `{self.task}` (D4RL: {self.d4rl_name or '-'}) |",
            f"| recipe | {self.recipe} |",
            f"| source policy | {src.get('algorithm', src.get('kind', '-'))}"
            + (f", `{src['file']}` (SHA-256 `{src['sha256'][:16]}…`, {src.get('source', '-')})" if src.get("sha256") else "")
            + (f"; actions {src['actions']}" if src.get("actions") else "")
            + " |",
            f"| transitions / episodes | {self.transitions:,} / {self.episodes:,} |",
        ]
        if "mean" in self.score:
            s = self.score
            lines.append(
                f"| behaviour normalised return ({s['references']} references; over {self.scored_over}, n = {s['n']:,}) | "
                f"{s['mean']:.2f} ± {s['se']:.2f} s.e. (min {s['min']:.1f}, max {s['max']:.1f}) |"
            )
            if "windows of the stream" in self.scored_over:
                lines.append(f"| reading the behaviour score | {STREAM_WINDOW_NOTE} |")
        if self.d4rl_score is not None:
            d = self.d4rl_score
            published = f"{self.d4rl_published:.2f}" if self.d4rl_published is not None else "not published"
            lines.append(
                f"| same, D4RL's references | {d['mean']:.2f} ± {d['se']:.2f} (min {d['min']:.1f}, max {d['max']:.1f}); "
                f"the behaviour score of D4RL's own {self.d4rl_name}: {published} |"
            )
        for key, value in self.extra.items():
            lines.append(f"| {key.replace('_', ' ')} | {_short(value)} |")
        m = self.machine
        # a SAC recipe's generation is the call that wrote the data: a resumed SAC trained in earlier calls as well
        trained = "" if src.get("kind") != "sac" else (
            "; the call that wrote the data, its SAC's training: the row above" if TRAINING_KEY in self.extra
            else "; the call that wrote the data: its SAC's training in earlier calls, if resumed, is not on this card"
        )  # fmt: skip
        lines += [
            f"| generation | {self.generation_seconds / 60:.1f} min on {m.get('cpu')} ({m.get('cores')} cores, native bf16 "
            f"{'yes' if m.get('native_bf16') else 'no'}), {self.created}{trained} |",
            f"| command | `{self.command}` |",
            f"| code | sb3_pnf {self.code.get('version')}, commit {self.code.get('commit') or '-'}"
            + (" (uncommitted edits)" if self.code.get("dirty") else "")
            + " |",
        ]
        return "\n".join(lines)


def _short(value: Any) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{k} {_short(v)}" for k, v in value.items() if k != "path")
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
