"""
The command line: ``train.py`` and ``python -m sb3_pnf.zoo {train,enjoy,record_video} ARGS``.

:func:`train` runs ``rl_zoo3.train.train()`` with :class:`~sb3_pnf.zoo.manager.OfflineExperimentManager`;
:func:`main` also dispatches ``enjoy`` and ``record_video`` to the zoo's scripts. Flags of ours, taken out of the
command line before the zoo parses it:

* ``--objective {online,offline}``: what ``-optimize`` maximises (see
  :class:`~sb3_pnf.training.callbacks.OfflineTrialCallback`).
* ``--search-space {all,pnf,combo}``: which knobs the sampler tunes.
"""

from __future__ import annotations

import argparse
import contextlib
import runpy
import signal
import sys
import types
from collections.abc import Iterator, Sequence
from typing import Any

import rl_zoo3.train as zoo_train

from sb3_pnf.common.errors import ConfigurationError, DatasetError, DivergenceError
from sb3_pnf.common.interrupts import Terminated, keyboard_interrupt, signals_raise
from sb3_pnf.zoo import register
from sb3_pnf.zoo.hyperparams import ALGORITHMS, DEFAULT_ALGO, DEFAULT_TASK, config_dir
from sb3_pnf.zoo.manager import OfflineExperimentManager
from sb3_pnf.zoo.samplers import SEARCH_SPACES

#: Values of ``--objective``: the zoo's evaluation return, or the offline objective (no env interaction).
OBJECTIVES = ("online", "offline")

#: The quick start's seed and evaluation interval (gradient steps).
QUICKSTART_SEED = 0
QUICKSTART_EVAL_FREQ = 10000
#: Flags that pick a configuration: without any of them, `train.py` runs the quick start (with the other flags).
_CONFIG_FLAGS = ("--algo", "--env", "-conf", "--conf-file", "-optimize", "--optimize-hyperparameters", "-i", "--trained-agent")

_OUR_FLAGS = argparse.ArgumentParser(
    prog="train.py",
    add_help=False,
    usage="python train.py [sb3_pnf's flags] [the zoo's flags]",
    description="sb3_pnf's flags, taken out of the command line before the zoo parses the rest (its flags follow). "
    "Without --algo, --env, -conf, -optimize or -i it runs the quick start.",
)
_OUR_FLAGS.add_argument(
    "--objective",
    choices=OBJECTIVES,
    default="online",
    help="what -optimize maximises: the zoo's evaluation return (online) or the offline objective, which touches no "
    "env (default: online)",
)
_OUR_FLAGS.add_argument(
    "--search-space", choices=SEARCH_SPACES, default="all", help="which knobs -optimize samples (default: all)"
)
_OUR_FLAGS.add_argument(
    "--continue-run",
    action="store_true",
    help="with -i CHECKPOINT: continue in the checkpoint's own run folder (its evaluations and records go on) "
    "instead of a new ENV_N+1 folder",
)
_OUR_FLAGS.add_argument(
    "--keep-checkpoints",
    type=int,
    default=None,
    help="with --save-freq: keep only the newest N checkpoints (default: all, as the zoo)",
)


def quickstart_argv() -> list[str]:
    """
    Arguments of the no-argument run: PointMaze UMaze end to end (dataset generation included) in under ten minutes
    on 2 CPU cores, with a fixed seed so that every first run gives the same, documented result.
    """
    return [
        "--algo",
        DEFAULT_ALGO,
        "--env",
        DEFAULT_TASK,
        "-conf",
        str(config_dir() / "quickstart.yml"),
        "--seed",
        str(QUICKSTART_SEED),
        "--eval-freq",
        str(QUICKSTART_EVAL_FREQ),
        "--eval-episodes",
        "10",
        "-P",
    ]


def _has_flag(argv: Sequence[str], *names: str) -> bool:
    return any(arg in names or any(arg.startswith(f"{n}=") for n in names) for arg in argv)


def prepare_argv(argv: Sequence[str]) -> list[str]:
    """
    The zoo's command line with our defaults: without ``--algo``, ``--env``, ``-conf``, ``-optimize`` or ``-i`` it runs
    :func:`quickstart_argv` (plus the flags given, e.g. ``--seed 1``); otherwise ``--algo``
    defaults to ``combo_pnf``, ``--env`` to ``pointmaze-umaze-v0`` and ``-conf`` to ``zoo_configs/ALGO.yml``
    for our algorithms. Everything else is the zoo's.
    """
    argv = list(argv)
    if not _has_flag(argv, *_CONFIG_FLAGS):
        # `python train.py`, `python train.py --seed 1`, ...: the quick start, the given flags winning (argparse
        # keeps the last occurrence of a flag).
        return [*quickstart_argv(), *argv]
    if not _has_flag(argv, "--algo"):
        argv = ["--algo", DEFAULT_ALGO, *argv]
    if not _has_flag(argv, "--env"):
        argv = ["--env", DEFAULT_TASK, *argv]
    algo = (
        argv[argv.index("--algo") + 1]
        if "--algo" in argv
        else next(a.split("=", 1)[1] for a in argv if a.startswith("--algo="))
    )
    if algo in ALGORITHMS and not _has_flag(argv, "-conf", "--conf-file"):
        argv += ["-conf", str(config_dir() / f"{algo}.yml")]
    return argv


@contextlib.contextmanager
def _patched_argv(argv: Sequence[str]) -> Iterator[None]:
    saved = sys.argv
    sys.argv = [saved[0] if saved else "train.py", *argv]
    try:
        yield
    finally:
        sys.argv = saved


@contextlib.contextmanager
def _zoo_manager(manager: type) -> Iterator[None]:
    saved = zoo_train.ExperimentManager
    zoo_train.ExperimentManager = manager
    try:
        yield
    finally:
        zoo_train.ExperimentManager = saved


def train(argv: Sequence[str] | None = None) -> None:
    """
    ``rl_zoo3.train.train()`` with our algorithms, task envs and :class:`OfflineExperimentManager`.

    :param argv: the command line without the program name (default ``sys.argv[1:]``); see :func:`prepare_argv`
    """
    raw = list(sys.argv[1:] if argv is None else argv)
    ours, rest = _OUR_FLAGS.parse_known_args(raw)
    zoo_argv = prepare_argv(rest)
    if _has_flag(rest, "-h", "--help"):  # ours first: the zoo's parser prints its own help and exits
        print(_OUR_FLAGS.format_help() + "\nThe zoo's flags (rl_zoo3.train, with this project's algorithms and tasks):\n")
    elif not _has_flag(rest, *_CONFIG_FLAGS):
        print("No task given: running the quick start, i.e.\n  python train.py " + " ".join(zoo_argv))
    register()
    manager = type(
        "OfflineExperimentManager",
        (OfflineExperimentManager,),
        {
            "objective_kind": ours.objective,
            "search_space": ours.search_space,
            "continue_in_place": ours.continue_run,
            "keep_checkpoints": ours.keep_checkpoints,
        },
    )
    with _patched_argv(zoo_argv), _zoo_manager(manager):
        zoo_train.train()


def _import_enjoy() -> Any:
    """``rl_zoo3.enjoy.enjoy``; without ``requests`` (only the Hugging Face download needs it) a stub stands in."""
    # Imported here: rl_zoo3.enjoy needs `requests` (an optional dependency) at import time, see below.
    try:
        from rl_zoo3.enjoy import enjoy
    except ModuleNotFoundError as e:
        if e.name != "requests":
            raise
        stub = types.ModuleType("rl_zoo3.load_from_hub")

        def download_from_hub(*args: Any, **kwargs: Any) -> None:
            raise RuntimeError(
                "Downloading pretrained agents needs the `requests` package and network access; pass -f LOG_FOLDER "
                "with your own runs instead."
            )

        stub.download_from_hub = download_from_hub  # type: ignore[attr-defined]
        sys.modules["rl_zoo3.load_from_hub"] = stub
        from rl_zoo3.enjoy import enjoy
    return enjoy


def _run_zoo_script(module: str, argv: Sequence[str]) -> None:
    register()
    with _patched_argv(argv):
        if module == "rl_zoo3.enjoy":
            _import_enjoy()()
        else:
            runpy.run_module(module, run_name="__main__", alter_sys=True)


@contextlib.contextmanager
def _sigterm_as_ctrl_c() -> Iterator[None]:
    """
    SIGTERM (``kill``; a batch scheduler's stop before its SIGKILL, e.g. Slurm at the time limit) interrupts training
    as Ctrl-C does, so the model, the evaluations so far and the curves are saved instead of lost. Both wait for a
    file write in progress to finish (:mod:`sb3_pnf.common.interrupts`).
    """
    with signals_raise({signal.SIGTERM: Terminated, signal.SIGINT: keyboard_interrupt}):
        yield


def cli(argv: Sequence[str] | None = None) -> None:
    """
    :func:`train` for the command line: configuration, dataset and divergence errors are printed without a
    traceback; SIGTERM stops training as Ctrl-C does (the model and the evaluations so far are saved).
    """
    try:
        with _sigterm_as_ctrl_c():
            train(argv)
    except KeyboardInterrupt as e:  # before or after training (the manager saves a run interrupted while training)
        signum = signal.Signals.__members__.get(str(e), signal.SIGINT)  # Terminated carries its signal's name
        print(f"Interrupted ({signum.name}) outside training: nothing more to save.", file=sys.stderr)
        raise SystemExit(128 + signum) from None
    except (ConfigurationError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except DivergenceError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(1) from None


def main(argv: Sequence[str] | None = None) -> None:
    """
    ``python -m sb3_pnf.zoo {train,enjoy,record_video} ARGS``: the zoo's scripts with our algorithms registered.

    :param argv: the command line without the program name
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    scripts = {"train": None, "enjoy": "rl_zoo3.enjoy", "record_video": "rl_zoo3.record_video"}
    if not argv or argv[0] not in scripts:
        raise SystemExit(f"usage: python -m sb3_pnf.zoo {{{','.join(scripts)}}} [zoo arguments]")
    script, rest = argv[0], argv[1:]
    if script == "train":
        cli(rest)
    else:
        _run_zoo_script(scripts[script], rest)  # type: ignore[arg-type]


__all__ = ["OBJECTIVES", "Terminated", "cli", "main", "prepare_argv", "quickstart_argv", "train"]
