"""
``python -m sb3_pnf.study run``: every run of a study, scheduled on Ray, resumable.

The work is a small graph of jobs, each run in its own process (:mod:`sb3_pnf.study.worker`) inside a Ray task that
asks for the run's CPUs / GPUs:

1. one *dataset* job per distinct dataset (generated with its D4RL recipe when missing);
2. one *fit* job per (dataset, dynamics settings, seed): the ensemble is fitted once and shared by every variant of
   that seed, so the variants are compared on the same model (paired) while each seed keeps its model's variance;
3. one *train* job per run: an ordinary zoo run (``train.py``'s folder layout, callbacks and files) that saves a
   self-verifying checkpoint every ``budget.checkpoint_freq`` steps.

Re-running the same command skips finished runs, continues interrupted ones from their newest checkpoint (in their
own run folder) and re-fits nothing that is on disk. A failing job is reported with the path of its log; the others
go on.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_pnf.analysis.runs import Run
from sb3_pnf.common.io import write_text_atomic
from sb3_pnf.study.folder import CHECKPOINT_PREFIX, StudyFolder
from sb3_pnf.study.selection import record_selection, run_values, select
from sb3_pnf.study.spec import DATASET_KEYS_FOR_GENERATION, RunSpec, Study, StudyError

RAY_CONNECT_TIMEOUT_S = 10.0
PROGRESS_EVERY_S = 30.0


# ---------------------------------------------------------------------------------------------------- jobs
def _die_with_parent() -> None:
    """In the child, before exec: get SIGKILL when the Ray worker that started us dies (Linux), so no run outlives it."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


def run_job(job: dict[str, Any], job_path: str, log_path: str, *after: Any) -> dict[str, Any]:
    """
    Run one job in a fresh ``python -m sb3_pnf.study.worker`` process, its output appended to ``log_path``.

    This is the body of every Ray task. torch threads (and OpenMP's) follow the CPUs the task asked for.

    :param after: results of the jobs this one waits for (Ray passes them once they are done; a failed one fails
        this job before it starts)
    :return: ``{"kind", "returncode", "log", "seconds"}``
    """
    write_text_atomic(job_path, json.dumps(job, indent=1))
    threads = str(job.get("threads", 1))
    env = {**os.environ, "OMP_NUM_THREADS": threads, "MKL_NUM_THREADS": threads, "PYTHONUNBUFFERED": "1"}
    Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    start = time.time()
    with open(log_path, "a") as log:
        log.write(f"\n===== {job['kind']} job started {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()}\n")
        log.flush()
        process = subprocess.run(
            [sys.executable, "-m", "sb3_pnf.study.worker", job_path],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
            check=False,
        )
    return {"kind": job["kind"], "returncode": process.returncode, "log": log_path, "seconds": time.time() - start}


def _format_param(value: Any) -> str:
    """A hyperparameter as the zoo's ``-params key:value`` expects it (a Python literal, evaluated by the zoo)."""
    return repr(value)


def train_argv(folder: StudyFolder, run: RunSpec) -> list[str]:
    """
    The ``train.py`` command line of a run. The worker adds ``-i CHECKPOINT --continue-run`` when the run folder
    holds a checkpoint (an interrupted run, or a Ray retry after a crash), so the run goes on in its own folder.
    """
    study = folder.study
    budget = study.budget
    params = dict(run.overrides)
    params["dynamics"] = str(folder.dynamics_path(run))
    callbacks = list(run.hyperparams.get("callback") or [])
    callbacks.append(
        {
            "sb3_pnf.study.progress.ProgressFileCallback": {
                "path": str(folder.progress_path(run)),
                "total_timesteps": budget.n_timesteps,
            }
        }
    )
    params["callback"] = callbacks
    argv = [
        "--algo", run.algo,
        "--env", run.task,
        "--seed", str(run.seed),
        "-n", str(budget.n_timesteps),
        "--eval-freq", str(budget.eval_freq),
        "--eval-episodes", str(budget.eval_episodes),
        "--save-freq", str(budget.checkpoint_freq),
        "--keep-checkpoints", "2",  # the newest is what a resume needs; one more in case it is being written
        "--log-folder", str(folder.log_folder(run)),
        "--num-threads", str(study.resources.torch_threads),
        "--device", study.resources.device,
        "--log-interval", "1000",
    ]  # fmt: skip
    argv += ["-params", *(f"{k}:{_format_param(v)}" for k, v in params.items())]
    return argv


def _job_base(study: Study, run: RunSpec, kind: str) -> dict[str, Any]:
    return {
        "kind": kind,
        "task": run.task,
        "algo": run.algo,
        "seed": run.seed,
        "hyperparams": run.hyperparams,
        "threads": study.resources.torch_threads,
        "device": study.resources.device,
    }


# ---------------------------------------------------------------------------------------------------- Ray
def _check_address(address: str) -> None:
    """Refuse an unreachable ``HOST:PORT`` within :data:`RAY_CONNECT_TIMEOUT_S` instead of letting Ray wait on it."""
    if address in ("auto", "local") or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise StudyError(f"--address {address!r} is not HOST:PORT, 'auto' or ray://HOST:PORT.")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise StudyError(
            f"No Ray cluster answers at {address} ({exc}). Start one with `ray start --head` on that machine (and "
            "`ray start --address HOST:PORT` on the others), or leave --address out to run on this machine."
        ) from None


@contextlib.contextmanager
def ray_session(address: str | None, num_cpus: int | None = None) -> Iterator[Any]:
    """``ray.init`` locally (this machine's cores) or on an existing cluster; shut down afterwards."""
    try:
        import ray  # the [study] extra: only study runs need Ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise StudyError('Ray is not installed: pip install -e ".[study]" (or pip install "ray[default]").') from exc
    if address is not None:
        _check_address(address)
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is None:
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
    else:
        kwargs["address"] = address
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        raise StudyError(f"Could not connect to Ray at {address!r}: {exc}. Start it with `ray start --head`.") from exc
    try:
        yield ray
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------------- driver
@dataclass
class _Tracker:
    """What the driver knows of the runs: progress samples for steps/s and ETA."""

    folder: StudyFolder
    runs: list[RunSpec]
    last: dict[str, tuple[float, int]] = field(default_factory=dict)
    rate: float = 0.0
    printed: float = 0.0

    def sample(self, running: list[RunSpec]) -> None:
        rate = 0.0
        for run in running:
            progress = self.folder.progress(run)
            if not progress:
                continue
            now, steps = float(progress["time"]), int(progress["num_timesteps"])
            before = self.last.get(run.run_id)
            if before is not None and now > before[0] and steps >= before[1]:
                rate += (steps - before[1]) / (now - before[0])
            self.last[run.run_id] = (now, steps)
        if rate > 0:
            self.rate = rate

    def remaining_steps(self) -> int:
        total = 0
        for run in self.runs:
            if self.folder.is_done(run):
                continue
            progress = self.folder.progress(run) or {}
            total += max(self.folder.study.budget.n_timesteps - int(progress.get("num_timesteps", 0)), 0)
        return total

    def line(self) -> str:
        counts = self.folder.counts(self.runs)
        left = counts["pending"]
        eta = self.remaining_steps() / self.rate if self.rate > 0 else float("nan")
        eta_text = "?" if eta != eta else _duration(eta)
        return (
            f"[study {time.strftime('%H:%M:%S')}] runs: {counts['done']} done · {counts['running']} running · "
            f"{counts['failed']} failed · {left} left | {self.rate:.1f} gradient steps/s | ETA {eta_text}"
        )


def _duration(seconds: float) -> str:
    seconds = int(seconds)
    hours, rest = divmod(seconds, 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


def run_study(
    study: Study,
    out: str | os.PathLike,
    address: str | None = None,
    force: bool = False,
    num_cpus: int | None = None,
    poll_s: float = 5.0,
    only_tasks: list[str] | None = None,
    only_variants: list[str] | None = None,
) -> dict[str, list[str]]:
    """
    Run (or continue) every run of ``study`` in the folder ``out``.

    :param study: a checked study (:func:`~sb3_pnf.study.spec.load_study`)
    :param out: the study folder
    :param address: a Ray cluster (``auto``, ``HOST:PORT``); None starts Ray on this machine
    :param force: reuse a folder made by a different study file
    :param num_cpus: CPUs of the local Ray (default: this machine's)
    :param poll_s: seconds between checks of the runs' progress
    :param only_tasks: run only the runs of these tasks (the others are left as they are)
    :param only_variants: run only the runs of these variants
    :return: run ids by outcome: ``done``, ``failed`` (this call), ``skipped`` (finished before), ``busy``
    """
    for kind, names, known in (("task", only_tasks, study.tasks), ("variant", only_variants, study.variants)):
        unknown = [name for name in names or () if name not in known]
        if unknown:
            raise StudyError(f"--{kind}s {unknown}: not {kind}s of {study.path} ({', '.join(known)}).")
    folder = StudyFolder(out, study)
    folder.prepare(force=force)
    study = folder.reload()  # with the tuning choices made in earlier calls
    outcome: dict[str, list[str]] = {"done": [], "failed": [], "skipped": [], "busy": [], "waiting": []}

    def wanted(run: RunSpec) -> bool:
        return (not only_tasks or run.task in only_tasks) and (not only_variants or run.variant in only_variants
                                                                or run.base_variant in only_variants)

    known: set[str] = set()  # storage ids already skipped, busy or submitted by this call

    def new_runs() -> list[RunSpec]:
        """Runs of the (re-expanded) study this call has not seen yet, finished ones recorded as skipped."""
        todo = []
        for run in folder.study.runs:
            if run.storage_id in known or not wanted(run):
                continue
            known.add(run.storage_id)
            if folder.is_done(run):
                outcome["skipped"].append(run.run_id)
            elif folder.is_running_elsewhere(run):
                outcome["busy"].append(run.run_id)
                print(f"{run.name}: still running in process {folder.read_state(run).get('pid')} on this host; skipped.")
            else:
                todo.append(run)
        # Tuning first (its choices unblock the evaluation runs), then seed by seed: the first runs to finish are
        # every variant of one seed, a paired comparison from the start.
        tasks, variants = list(study.tasks), list(study.variants)
        todo.sort(
            key=lambda r: (r.stage != "tune", r.seed, tasks.index(r.task), variants.index(r.variant) if r.variant in
                           variants else -1, r.variant)
        )  # fmt: skip
        return todo

    said: set[str] = set()
    advance_tuning(folder, said)
    todo = new_runs()
    print(
        f"Study {study.name!r} in {folder.root}: {len(folder.study.runs)} runs, {len(outcome['skipped'])} finished "
        f"before, {len(todo)} to run" + (f", {_waiting_count(folder)} waiting for tuning." if folder.study.waiting else ".")
    )
    if not todo:
        outcome["waiting"] = [f"{w.task}/{w.variant}" for w in folder.study.waiting]
        return outcome
    resources = study.resources
    with ray_session(address, num_cpus) as ray:
        job = ray.remote(run_job)

        def submit(job_dict: dict[str, Any], name: str, *after: Any) -> Any:
            # Dependencies are passed as arguments, so Ray starts a job only once those it needs have finished.
            options = {"num_cpus": resources.cpus_per_run, "num_gpus": resources.gpus_per_run, "max_retries": 1}
            job_path = str(folder.root / "state" / f"{name}.job.json")
            log_path = str(folder.root / "logs" / f"{name}.log")
            return job.options(**options).remote(job_dict, job_path, log_path, *[a for a in after if a is not None])

        dataset_refs: dict[str, Any] = {}
        fit_refs: dict[str, Any] = {}
        run_refs: dict[Any, RunSpec] = {}

        def submit_run(run: RunSpec) -> Any:
            dataset_key = json.dumps({k: run.hyperparams.get(k) for k in DATASET_KEYS_FOR_GENERATION}, sort_keys=True)
            if dataset_key not in dataset_refs:
                dataset_refs[dataset_key] = submit(_job_base(study, run, "dataset"), f"dataset-{len(dataset_refs)}")
            dynamics = folder.dynamics_path(run)
            if run.dynamics_key not in fit_refs:
                fit_job = {**_job_base(study, run, "fit"), "output": str(dynamics)}
                fitted = dynamics.is_file()
                fit_refs[run.dynamics_key] = (
                    None if fitted else submit(fit_job, f"fit-{run.dynamics_key}", dataset_refs[dataset_key])
                )
            train_job = {
                **_job_base(study, run, "train"),
                "argv": train_argv(folder, run),
                "state_path": str(folder.state_path(run)),
                "run_folder": str(folder.run_folder(run)),
                "log_folder": str(folder.log_folder(run)),
            }
            folder.write_state(run, status="pending", log=str(folder.log_path(run)))
            name = folder.state_path(run).stem
            ref = submit(train_job, name, fit_refs[run.dynamics_key], dataset_refs[dataset_key])
            run_refs[ref] = run
            return ref

        pending = [submit_run(run) for run in todo]
        tracker = _Tracker(folder, folder.study.runs)
        print(tracker.line(), flush=True)
        tracker.printed = time.time()
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=poll_s)
            for ref in ready:
                run = run_refs[ref]
                try:
                    result = ray.get(ref)
                    ok = result["returncode"] == 0 and (folder.run_folder(run) / "final_evaluation.json").is_file()
                    error = None if ok else f"exit code {result['returncode']}"
                except Exception as exc:  # a failed dependency (dataset / fit) or a crashed worker
                    ok, error = False, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                if ok:
                    folder.write_state(run, status="done", finished=time.time())
                    outcome["done"].append(run.run_id)
                    print(f"done: {run.name}")
                else:
                    folder.write_state(run, status="failed", error=error, finished=time.time())
                    outcome["failed"].append(run.run_id)
                    print(f"FAILED: {run.name} ({error}); log: {folder.log_path(run)}")
            if ready and folder.study.waiting and advance_tuning(folder, said):
                added = new_runs()
                pending += [submit_run(run) for run in added]
                tracker.runs = folder.study.runs
                if added:
                    print(f"{len(added)} evaluation runs of the chosen configurations submitted.")
            running = [run for run in folder.study.runs if folder.read_state(run).get("status") == "running"]
            tracker.sample(running)
            if time.time() - tracker.printed >= PROGRESS_EVERY_S or ready:
                print(tracker.line(), flush=True)
                tracker.printed = time.time()
    outcome["waiting"] = [f"{w.task}/{w.variant}" for w in folder.study.waiting]
    study = folder.study
    failed_logs = [str(folder.log_path(r)) for r in study.runs if r.run_id in outcome["failed"]]
    if failed_logs:
        print("Failed runs (re-run the same command to retry them):\n  " + "\n  ".join(failed_logs))
    return outcome


def _waiting_count(folder: StudyFolder) -> int:
    return sum(len(w.seeds) for w in folder.study.waiting)


def advance_tuning(folder: StudyFolder, said: set[str] | None = None) -> bool:
    """
    Make every choice whose tuning runs have all finished (recorded in ``selection.json``) and re-expand the study.

    A choice that cannot be made (a failed tuning run, no admissible configuration) is printed; its evaluation runs
    keep waiting.

    :param said: messages already printed (each is printed once per call of the driver)
    :return: True when a choice was made
    """
    said = set() if said is None else said

    def say(message: str) -> None:
        if message not in said:
            said.add(message)
            print(message)

    made = False
    for group, variant in dict.fromkeys((w.group, w.tuned_variant) for w in folder.study.waiting):
        runs = folder.study.tuning_runs(group, variant)
        if not runs or not all(folder.is_done(run) for run in runs):
            failed = [run.name for run in runs if folder.read_state(run).get("status") == "failed"]
            if failed:
                say(f"Tuning group {group!r} cannot choose for {variant!r} yet: {len(failed)} failed tuning runs "
                    f"(e.g. {failed[0]}); re-run the same command to retry them.")  # fmt: skip
            continue
        values = {run.run_id: run_values(Run(folder.run_folder(run), label=run.variant)) for run in runs}
        try:
            selection = select(folder.study, group, variant, values)
        except StudyError as exc:
            say(f"Tuning group {group!r} cannot choose for {variant!r}: {exc}")
            continue
        record_selection(folder.selection_path, selection)
        print(f"Tuning group {group!r} chose {selection.chosen!r} for {variant!r} ({selection.reason}).")
        made = True
    if made:
        folder.reload()
    return made


__all__ = ["CHECKPOINT_PREFIX", "advance_tuning", "ray_session", "run_job", "run_study", "train_argv"]
