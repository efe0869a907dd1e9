"""A callback that tells the study driver how far a run is: the step counter and the time, in a small JSON file."""

from __future__ import annotations

import json
import time

from stable_baselines3.common.callbacks import BaseCallback

from sb3_pnf.common.io import write_text_atomic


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
