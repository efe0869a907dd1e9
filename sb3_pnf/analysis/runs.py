"""Recorded runs: the zoo's run folders (``logs/ALGO/ENV_N/``) and what our callbacks saved in them.

A run folder holds ``evaluations.npz`` (SB3's ``EvalCallback``), ``normalized_scores.npz``, ``dataset_q.npz``,
``dynamics_diagnostics.npz`` (:mod:`sb3_pnf.training.callbacks`), ``final_evaluation.json``, the final model ``ENV.zip``,
``best_model.zip`` and the zoo's ``ENV/config.yml`` (the hyperparameters) and ``ENV/args.yml``.
"""

from __future__ import annotations

import glob
import json
import os
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from sb3_pnf.common.checkpoint import checkpoint_step
from sb3_pnf.common.yaml_safe import load_zoo_yaml


def _load_npz(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@dataclass
class Run:
    """
    One recorded run.

    :param path: the run folder
    """

    path: Path
    label: str = field(default="")

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path} is not a run folder (expected logs/ALGO/ENV_N/).")

    @property
    def algo(self) -> str:
        """The algorithm (the zoo's ``logs/ALGO/`` folder name)."""
        return self.path.parent.name

    @cached_property
    def _params_dir(self) -> Path | None:
        configs = sorted(self.path.glob("*/config.yml"))
        return configs[0].parent if configs else None

    @property
    def env(self) -> str:
        """The env id (``args.yml``, else the folder name without its ``_N``)."""
        args = self.args
        if args.get("env"):
            return str(args["env"])
        return self.path.name.rsplit("_", 1)[0]

    @cached_property
    def hyperparams(self) -> dict[str, Any]:
        """The run's hyperparameters as the zoo saved them (``config.yml``)."""
        return self._read_yaml("config.yml")

    @cached_property
    def args(self) -> dict[str, Any]:
        """The run's command-line arguments (``args.yml``)."""
        return self._read_yaml("args.yml")

    def _read_yaml(self, name: str) -> dict[str, Any]:
        if self._params_dir is None or not (self._params_dir / name).is_file():
            return {}
        with open(self._params_dir / name) as f:
            data = load_zoo_yaml(f)  # safe: only the zoo's OrderedDict / tuple tags are constructed
        return dict(data or {})

    @property
    def evaluations(self) -> dict[str, np.ndarray] | None:
        """SB3's ``evaluations.npz`` (``timesteps``, ``results`` (n_evals, n_episodes), ``ep_lengths``)."""
        return _load_npz(self.path / "evaluations.npz")

    @property
    def normalized_scores(self) -> dict[str, np.ndarray] | None:
        """``normalized_scores.npz`` (``timesteps``, ``scores``, ``mean``, ``stderr``)."""
        return _load_npz(self.path / "normalized_scores.npz")

    @property
    def dataset_q(self) -> dict[str, np.ndarray] | None:
        """``dataset_q.npz`` (``timesteps``, ``dataset_q``, ``dataset_q_min``, ...)."""
        return _load_npz(self.path / "dataset_q.npz")

    @property
    def dynamics_diagnostics(self) -> dict[str, np.ndarray] | None:
        """``dynamics_diagnostics.npz`` (per evaluation: ``u_low``, ``u_high``, ``uncertainty``, ``model_error``, ...)."""
        return _load_npz(self.path / "dynamics_diagnostics.npz")

    @property
    def final_evaluation(self) -> dict[str, Any] | None:
        """``final_evaluation.json`` written by ``train.py`` after training."""
        path = self.path / "final_evaluation.json"
        if not path.is_file():
            return None
        with open(path) as f:
            return json.load(f)

    @property
    def dataset_fraction(self) -> float:
        """The run's ``dataset_fraction`` hyperparameter (1.0 when it set none)."""
        return float(self.hyperparams.get("dataset_fraction", 1.0))

    def model_path(self, best: bool = False) -> Path:
        """
        The final model (``ENV.zip``, else the run's one other model zip) or ``best_model.zip``. A checkpoint
        (``PREFIX_STEP_steps.zip``) is never taken for the final model: it is the policy at its step, which an analysis
        of the final model must not read in its place.
        """
        path = self.path / ("best_model.zip" if best else f"{self.env}.zip")
        if not path.is_file():
            zips = sorted(p for p in self.path.glob("*.zip") if p.name != "best_model.zip" and checkpoint_step(p) is None)
            if best or not zips:
                raise FileNotFoundError(f"No {'best' if best else 'final'} model in {self.path}.")
            path = zips[0]
        return path

    def score_curve(self) -> tuple[np.ndarray, np.ndarray, str]:
        """Evaluation curve: normalised score where recorded, else the mean return. Returns (steps, values, name)."""
        scores = self.normalized_scores
        if scores is not None and len(scores["timesteps"]):
            return scores["timesteps"].astype(float), scores["mean"].astype(float), "normalised score"
        ev = self.evaluations
        if ev is not None and len(ev["timesteps"]):
            return ev["timesteps"].astype(float), np.asarray(ev["results"], dtype=float).mean(axis=1), "return"
        return np.zeros(0), np.zeros(0), "normalised score"

    def q_curve(self) -> tuple[np.ndarray, np.ndarray]:
        """Average dataset Q-value over training (steps, values)."""
        q = self.dataset_q
        if q is None or not len(q["timesteps"]):
            return np.zeros(0), np.zeros(0)
        return q["timesteps"].astype(float), q["dataset_q"].astype(float)

    def final_score(self) -> float | None:
        """The final normalised score (``final_evaluation.json``, else the last evaluation)."""
        final = self.final_evaluation
        if final is not None and final.get("normalized_score_mean") is not None:
            return float(final["normalized_score_mean"])
        _, values, name = self.score_curve()
        return float(values[-1]) if len(values) and name == "normalised score" else None

    def final_dataset_q(self) -> float | None:
        """The last recorded average dataset Q-value."""
        _, values = self.q_curve()
        return float(values[-1]) if len(values) else None

    def q_bounds(self) -> tuple[float, float] | None:
        """The admissible range of the average dataset Q-value on this run's data (``dataset_q.npz``), if recorded."""
        q = self.dataset_q
        if q is None or "q_bounds" not in q:
            return None
        low, high = (float(v) for v in np.asarray(q["q_bounds"]).reshape(-1)[:2])
        return low, high


def expand_runs(patterns: str | list[str]) -> list[Run]:
    """
    Run folders matching glob patterns (comma-separated in one string, or a list). A folder ``logs/ALGO`` expands
    to all its runs.

    :raises FileNotFoundError: when a pattern matches no run folder
    """
    if isinstance(patterns, str):
        patterns = [p for p in patterns.split(",") if p]
    runs: list[Run] = []
    for pattern in patterns:
        matches = sorted(glob.glob(os.path.expanduser(pattern))) or []
        found = []
        for match in matches:
            path = Path(match)
            if path.is_file() and path.suffix == ".zip":
                path = path.parent
            if not path.is_dir():
                continue
            if any(path.glob("*/config.yml")) or (path / "evaluations.npz").exists():
                found.append(Run(path))
            else:  # logs/ALGO: every run inside
                found += [Run(p) for p in sorted(path.iterdir()) if p.is_dir() and any(p.glob("*/config.yml"))]
        if not found:
            raise FileNotFoundError(f"No run folder matches {pattern!r} (expected logs/ALGO/ENV_N/ folders).")
        runs += found
    return runs


def parse_groups(specs: list[str]) -> dict[str, list[Run]]:
    """
    ``LABEL=PATTERN[,PATTERN]`` (or just ``PATTERN``: labelled by the runs' algorithm) -> runs per label.

    :param specs: e.g. ``["COMBO=logs/combo/walker2d-medium-replay-v0_*", "PnF=logs/combo_pnf/walker2d-*"]``
    """
    groups: dict[str, list[Run]] = {}
    for spec in specs:
        label, sep, patterns = spec.partition("=")
        if not sep or os.path.exists(spec):
            label, patterns = "", spec
        runs = expand_runs(patterns)
        label = label or runs[0].algo
        for run in runs:
            run.label = label
        groups.setdefault(label, []).extend(runs)
    return groups


def aggregate_curves(curves: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """
    Mean ± standard error across runs of curves recorded at (possibly different) steps.

    Steps recorded by every run are used as they are; otherwise the curves are linearly interpolated onto the union
    of steps inside the range all runs cover.

    :return: steps, mean, standard error (0 for one run), number of runs
    """
    curves = [(np.asarray(t, float), np.asarray(v, float)) for t, v in curves if len(t)]
    if not curves:
        return np.zeros(0), np.zeros(0), np.zeros(0), 0
    common = set(curves[0][0].tolist())
    for t, _ in curves[1:]:
        common &= set(t.tolist())
    if common:
        grid = np.array(sorted(common))
        values = np.stack([v[np.searchsorted(t, grid)] for t, v in curves])
    else:
        lo, hi = max(t.min() for t, _ in curves), min(t.max() for t, _ in curves)
        grid = np.unique(np.concatenate([t for t, _ in curves]))
        grid = grid[(grid >= lo) & (grid <= hi)]
        values = np.stack([np.interp(grid, t, v) for t, v in curves])
    n = values.shape[0]
    mean = values.mean(axis=0)
    se = values.std(axis=0, ddof=1) / np.sqrt(n) if n > 1 else np.zeros_like(mean)
    return grid, mean, se, n
