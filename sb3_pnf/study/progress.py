"""
How far a study is: a callback that tells the study driver how far a run is (the step counter and the time, in a
small JSON file), and the driver's progress line built from those files (runs per status, steps/s, ETA).
"""

from __future__ import annotations

import json
import time
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from stable_baselines3.common.callbacks import BaseCallback

from sb3_pnf.common.io import write_text_atomic

if TYPE_CHECKING:  # the training side (the callback) imports nothing of the driver's
    from sb3_pnf.study.expand import RunSpec
    from sb3_pnf.study.folder import StudyFolder


class ProgressFileCallback(BaseCallback):
    """
    Write ``{"num_timesteps", "total_timesteps", "time"}`` to ``path`` every ``every`` gradient steps and at the end.

    The driver of ``python -m sb3_pnf.study run`` reads these files for its progress line (steps per second, ETA).

    :param path: the JSON file (written atomically)
    :param total_timesteps: the run's budget, for the ETA
    :param every: gradient steps between writes
    """

    def __init__(self, path: str, total_timesteps: int, every: int = 250) -> None:
        super().__init__(verbose=0)
        self.path = path
        self.total_timesteps = int(total_timesteps)
        self.every = max(int(every), 1)

    def write(self) -> None:
        record = {"num_timesteps": int(self.model.num_timesteps), "total_timesteps": self.total_timesteps, "time": time.time()}
        write_text_atomic(self.path, json.dumps(record))

    def _on_training_start(self) -> None:
        self.write()

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.every == 0:
            self.write()
        return True

    def _on_training_end(self) -> None:
        self.write()


@dataclass
class ProgressLine:
    """
    The driver's progress line: runs per status, and the gradient steps/s and ETA from the runs' progress files.

    :param folder: the study folder
    :param runs: the runs counted (the study's, again after a tuning choice)
    :param rate: the measured gradient steps/s of the runs in flight, summed
    :param rate_runs: how many runs that rate is the sum of (0: the rate of one run)
    :param window_s: the span each run's rate is measured over. A run writes no progress while it evaluates, so a rate
        between two neighbouring samples swings from its training speed to a tenth of it after each evaluation; over
        a window of several evaluations it is the run's speed with its evaluations, the one its remaining steps go at.
    :param printed: when the line was last printed (the driver prints it every so often)
    """

    folder: StudyFolder
    runs: list[RunSpec]
    history: dict[str, deque[tuple[float, int]]] = field(default_factory=dict)
    rate: float = 0.0
    rate_runs: int = 0
    window_s: float = 600.0
    printed: float = 0.0

    def sample(self, running: list[RunSpec]) -> None:
        """Take the progress files of the runs in flight: each one's gradient steps/s over the window, summed."""
        rate, measured = 0.0, 0
        for run in running:
            progress = self.folder.progress(run)
            if not progress or "time" not in progress or "num_timesteps" not in progress:
                continue
            now, steps = float(progress["time"]), int(progress["num_timesteps"])
            samples = self.history.setdefault(run.run_id, deque())
            if samples and steps < samples[-1][1]:
                samples.clear()  # the run started again (a retry, or a resume from an earlier checkpoint)
            if not samples or now > samples[-1][0]:
                samples.append((now, steps))
            # the first sample kept is the newest one at least `window_s` old: the rate spans the whole window
            while len(samples) > 2 and samples[1][0] <= now - self.window_s:
                samples.popleft()
            (first_time, first_steps), (last_time, last_steps) = samples[0], samples[-1]
            if last_time > first_time:
                rate += (last_steps - first_steps) / (last_time - first_time)
                measured += 1
        for run_id in set(self.history) - {run.run_id for run in running}:
            del self.history[run_id]  # a finished run's samples would only grow the dict
        if rate > 0:
            self.rate, self.rate_runs = rate, measured

    def remaining_steps(self) -> int:
        """Gradient steps the study has left: its unfinished runs', then those of the runs waiting for tuning."""
        total = 0
        for run in self.runs:
            if self.folder.is_done(run):
                continue
            progress = self.folder.progress(run) or {}
            total += max(self.folder.study.budget.n_timesteps - int(progress.get("num_timesteps", 0)), 0)
        # The evaluation runs that wait for a tuning choice run after it: the ETA is the whole study's.
        return total + self.waiting_runs() * self.folder.study.budget.n_timesteps

    def waiting_runs(self) -> int:
        """The evaluation runs that wait for a tuning choice."""
        return sum(len(w.seeds) for w in self.folder.study.waiting)

    def line(self) -> str:
        """The line: runs per status, gradient steps/s, ETA, and the dataset and fit jobs in progress."""
        counts = self.folder.counts(self.runs)
        left = counts["pending"] + counts["lost"]
        waiting = self.waiting_runs()
        # A dataset generation or a dynamics fit can take longer than a run: say they are under way, not idle
        inputs = self.folder.inputs_running(self.runs)
        # The runs go on at one run's rate in every slot busy now (an input job's slot takes a run once it ends), but
        # never more at a time than there are runs left; the inputs' own time is not in it.
        per_run = self.rate / max(self.rate_runs, 1)
        parallel = max(1, min(counts["running"] + sum(inputs.values()), left + counts["running"] + waiting))
        eta = self.remaining_steps() / (per_run * parallel) if per_run > 0 else float("nan")
        eta_text = "?" if eta != eta else f"{duration_text(eta)} ({parallel} at a time, inputs not counted)"
        inputs_text = ", ".join(
            f"{n} {'dataset' if kind == 'dataset' else 'dynamics fit'}{'s' if n > 1 else ''}"
            for kind, n in inputs.items()
            if n
        )
        return (
            f"[study {time.strftime('%H:%M:%S')}] runs: {counts['done']} done · {counts['running']} running · "
            f"{counts['failed']} failed · {counts['skipped']} skipped · {left} left"
            + (f" (+ {waiting} waiting for tuning)" if waiting else "")
            + f" | {self.rate:.1f} gradient steps/s | ETA {eta_text}"
            + (f" | inputs in progress: {inputs_text}" if inputs_text else "")
        )

    def show(self) -> None:
        """Print the line now (and remember when)."""
        print(self.line(), flush=True)
        self.printed = time.time()


def duration_text(seconds: float) -> str:
    """``1h05m`` or ``4m07s``."""
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"
