"""
The study driver's scheduler: the runs of one call of :func:`~sb3_pnf.study.runner.run_study` submitted as jobs,
polled until none is left, the tuning stage advanced as its runs finish, and the outcome of each run.

A :class:`StudyScheduler` goes through named phases (:class:`Phase`): ``NEW`` → :meth:`~StudyScheduler.start` →
``READY`` → :meth:`~StudyScheduler.submit` → ``RUNNING`` → :meth:`~StudyScheduler.poll` (until nothing is in flight)
→ ``READY`` → :meth:`~StudyScheduler.finish` → ``FINISHED``. Each run of the call has a :class:`RunState`. The jobs
go to a :class:`JobBackend`: Ray's tasks (:class:`sb3_pnf.study.runner.RayJobs`) in a study, any object with the
same three methods in a test. The scheduler reads and writes the study folder only; the checks before anything is
written (the folder's record, the run definitions, the storage from every node) are
:func:`~sb3_pnf.study.runner.run_study`'s.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any, Protocol

from sb3_pnf.study.expand import RunSpec, Waiting
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.job import JobFailed
from sb3_pnf.study.progress import ProgressLine
from sb3_pnf.study.spec import Study
from sb3_pnf.study.storage import StorageError
from sb3_pnf.study.tuning import advance_tuning

PROGRESS_EVERY_S = 30.0


class Phase(Enum):
    """Where a :class:`StudyScheduler` is."""

    NEW = "new"  #: made: the tuning choices and the runs to do not read yet
    READY = "ready"  #: the runs to do are known and no job is in flight
    RUNNING = "running"  #: jobs are in flight
    FINISHED = "finished"  #: the outcome is given; nothing more is submitted


class RunState(Enum):
    """What became of a run in this call; the values are the keys of :func:`~sb3_pnf.study.runner.run_study`'s outcome."""

    SKIPPED = "skipped"  #: finished before this call
    SUBMITTED = "submitted"  #: its train job is in flight
    DONE = "done"
    FAILED = "failed"  #: its job failed (recorded by the job, or here when the job could not say)
    DEPENDENCY_FAILED = "dependency_failed"  #: not run: its dataset or fit job failed


class JobBackend(Protocol):
    """Where the scheduler's jobs run: Ray's tasks (:class:`sb3_pnf.study.runner.RayJobs`), or a stand-in in a test."""

    def submit(self, job: dict[str, Any], *after: Any) -> Any:
        """Start ``job`` once the jobs ``after`` have finished (their results are its arguments); return its handle."""

    def wait(self, handles: list[Any], timeout: float) -> tuple[list[Any], list[Any]]:
        """``(ended, in_flight)``: at most one handle that ended within ``timeout`` seconds, and the others."""

    def result(self, handle: Any) -> Any:
        """What an ended job returned; raises what it raised (or what a job it needed raised)."""


class PacedJobBackend(JobBackend, Protocol):
    """
    A backend that also says how many jobs run at once and which have ended: the scheduler then submits runs in its
    order as slots free up, instead of all at once.

    Why: a backend starts the jobs whose inputs are ready in the order they *became* ready, not in the order they
    were submitted. Submitted all at once, the fit jobs of later runs (ready from the start) took the cores before the
    tuning runs whose fit ended a moment later, although tuning runs first (its choice unblocks the evaluation runs).
    """

    def capacity(self) -> int:
        """How many jobs can run at once now."""

    def finished(self, handles: list[Any]) -> list[Any]:
        """Those of ``handles`` that have ended (without waiting)."""


@dataclass(frozen=True)
class RunFilter:
    """
    The runs of one call (``--tasks`` / ``--variants``): a variant is named by its name or its base variant's.

    :param tasks: the tasks (empty: all)
    :param variants: the variants (empty: all)
    """

    tasks: tuple[str, ...] = ()
    variants: tuple[str, ...] = ()

    def __call__(self, run: RunSpec | Waiting) -> bool:
        base = run.base_variant if isinstance(run, RunSpec) else run.variant
        return (not self.tasks or run.task in self.tasks) and (
            not self.variants or run.variant in self.variants or base in self.variants
        )


class StudyScheduler:
    """
    Submit a study's runs as jobs, poll them until none is left, advance the tuning stage as its runs finish, and
    record what became of each run.

    :param folder: the study folder, prepared (its record written, changed runs superseded)
    :param wanted: whether a run (or a waiting evaluation run) is one of this call's (default: every run)
    :param renew: called after every poll: the driver lock's renewal
    :param poll_s: seconds a poll waits for a job to end
    :param sync_s: seconds between a job's uploads of what it made (and its heartbeats)
    :param accept_new_inputs: a dataset or fit made again that differs from the recorded one is taken
    """

    def __init__(
        self,
        folder: StudyFolder,
        wanted: Callable[[RunSpec | Waiting], bool] | None = None,
        renew: Callable[[], None] | None = None,
        poll_s: float = 5.0,
        sync_s: float = 10.0,
        accept_new_inputs: bool = False,
    ) -> None:
        self.folder = folder
        self.wanted = wanted if wanted is not None else RunFilter()
        self.renew = renew if renew is not None else (lambda: None)
        self.poll_s = poll_s
        self.sync_s = sync_s
        self.accept_new_inputs = accept_new_inputs
        self.phase = Phase.NEW
        #: run id -> its state, in the order of the last change (so each outcome list is in the order of events)
        self.states: dict[str, RunState] = {}
        self.todo: list[RunSpec] = []  # the runs to do that :meth:`start` found
        self.jobs: JobBackend | None = None
        self.progress: ProgressLine | None = None
        self._in_flight: dict[Any, RunSpec] = {}  # train job handle -> its run, in the order of submission
        self._known: set[str] = set()  # storage ids already skipped or submitted
        self._said: set[str] = set()  # tuning messages already printed
        self._datasets: dict[str, Any] = {}  # dataset key -> its stored record or its job's handle
        self._fits: dict[str, Any] = {}  # dynamics key -> its fit job's handle (None: the model is stored)
        self._fit_state_keys: dict[str, str] = {}
        self._queue: list[RunSpec] = []  # runs to submit as slots free up (a paced backend), in the order of `_order`
        self._input_jobs: dict[str, Any] = {}  # dataset or fit job name -> its handle, for the jobs submitted
        self._input_needs: dict[str, tuple[str, ...]] = {}  # input job name -> the submitted input jobs it waits for
        self._train_needs: dict[Any, tuple[str, ...]] = {}  # train job handle -> the submitted input jobs it waits for
        self._inputs_ended: set[str] = set()

    # ------------------------------------------------------------------ transitions
    def start(self) -> list[RunSpec]:
        """
        ``NEW`` → ``READY``: make the tuning choices that earlier calls left possible, and find the runs to do.

        :return: the runs to do (tuning first, then seed by seed), the finished ones recorded as skipped
        """
        self._expect(Phase.NEW)
        advance_tuning(self.folder, self._said)
        self.todo = self._new_runs()
        self.phase = Phase.READY
        study, waiting = self.folder.study, self.waiting_count()
        print(
            f"Study {study.name!r} in {self.folder.storage.location}: {len(study.runs)} runs, "
            f"{len(self._ids(RunState.SKIPPED))} finished before, {len(self.todo)} to run"
            + (f", {waiting} waiting for tuning." if waiting else ".")
        )
        return list(self.todo)

    def submit(self, run: RunSpec) -> Any:
        """
        ``READY`` / ``RUNNING`` → ``RUNNING``: submit ``run``'s train job, after its dataset and fit jobs (each
        submitted the first time a run needs it, unless the storage holds what it makes).

        :return: the train job's handle
        """
        self._expect(Phase.READY, Phase.RUNNING)
        if self.jobs is None:
            raise RuntimeError("No job backend: give one to run() or set .jobs before submitting.")
        folder, store = self.folder, self.folder.storage
        key = folder.dataset_key(run)
        dataset_job, fit = input_jobs(folder, run, self.sync_s, self.accept_new_inputs)
        if key not in self._datasets:
            record = store.read_json(f"{key}/record.json")
            # A stored dataset is passed as it is; a missing one is made by its dataset job.
            self._datasets[key] = record or self._submit_input(dataset_job, ())
        dynamics = folder.dynamics_file_key(run)
        if run.dynamics_key not in self._fits:
            self._fit_state_keys[run.dynamics_key] = fit["state_key"]
            if store.is_file(dynamics):
                self._fits[run.dynamics_key] = None
            else:
                needs = tuple(name for name in (dataset_job["name"],) if name in self._input_jobs)
                self._fits[run.dynamics_key] = self._submit_input(fit, needs, self._datasets[key])
        name = folder.state_key(run)[len("state/") : -len(".json")]
        train = {
            **job_description(folder, run, "train", name, self.sync_s, self.accept_new_inputs),
            "dynamics_key": dynamics,
            "fit_state_key": self._fit_state_keys[run.dynamics_key],
            "log_folder_key": folder.log_folder_key(run),
            "run_folder": f"{run.algo}/{run.task}_1",
            "argv": train_base_argv(folder.study, run),
            "n_timesteps": folder.study.budget.n_timesteps,
            "checkpoint_freq": folder.study.budget.checkpoint_freq,
        }
        folder.write_state(run, status="pending", definition=folder.definition(run), log=folder.log_key(run), error=None)
        fit_handle = self._fits[run.dynamics_key]
        handle = self.jobs.submit(train, self._datasets[key], *([fit_handle] if fit_handle is not None else []))
        self._train_needs[handle] = tuple(name for name in (dataset_job["name"], fit["name"]) if name in self._input_jobs)
        self._in_flight[handle] = run
        self._set(run, RunState.SUBMITTED)
        self.phase = Phase.RUNNING
        return handle

    def poll(self) -> list[RunSpec]:
        """
        ``RUNNING`` → ``RUNNING`` or ``READY``: wait up to ``poll_s`` for a job to end, record what became of its run,
        renew the lock, advance the tuning stage when a run ended, and print the progress line now and then. The
        phase is ``READY`` once no job is left in flight.

        :return: the runs whose job ended
        """
        self._expect(Phase.RUNNING)
        assert self.jobs is not None  # set before the first submit
        ended, in_flight = self.jobs.wait(list(self._in_flight), self.poll_s)
        runs = [self._in_flight[handle] for handle in ended]
        self._in_flight = {handle: self._in_flight[handle] for handle in in_flight}
        for handle, run in zip(ended, runs):
            self._record(handle, run)
            self._train_needs.pop(handle, None)
        self.renew()
        if ended and self.folder.study.waiting:
            self.advance_tuning()
        self._fill()
        if self.progress is not None:
            self._sample_progress(force_show=bool(ended))
        if not self._in_flight and not self._queue:
            self.phase = Phase.READY
        return runs

    def _sample_progress(self, force_show: bool) -> None:
        """
        Read the runs' progress records and print the progress line every ``PROGRESS_EVERY_S`` (or when a run ended).

        The line is advisory: a storage that does not answer for it this once (an object store's network error) costs
        this poll's line, with a message, and the study goes on; the next poll reads again.
        """
        assert self.progress is not None
        try:
            self.progress.sample(list(self._in_flight.values()))
            if time.time() - self.progress.printed >= PROGRESS_EVERY_S or force_show:
                self.progress.show()
        except (OSError, StorageError) as exc:
            first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            print(f"[study] The progress records could not be read this time ({first}); the runs go on.", flush=True)

    def advance_tuning(self) -> list[RunSpec]:
        """
        Make the tuning choices whose runs have all finished (:func:`~sb3_pnf.study.tuning.advance_tuning`) and take
        the evaluation runs they bring: queued in their place while jobs run (``RUNNING``; submitted as slots free up,
        or at once to a plain backend), else added to the runs to do.

        :return: the runs the choices brought
        """
        self._expect(Phase.READY, Phase.RUNNING)
        if not advance_tuning(self.folder, self._said):
            return []
        added = self._new_runs()
        if self.phase is Phase.RUNNING:
            self._queue = self._order([*self._queue, *added])
            self._fill()
            if added:
                waiting = sum(run in self._queue for run in added)
                print(f"{len(added)} evaluation runs of the chosen configurations "
                      + (f"queued ({len(added) - waiting} submitted now, the rest as slots free up)." if waiting
                         else "submitted."))  # fmt: skip
        else:
            self.todo += added
        if self.progress is not None:
            self.progress.runs = self.folder.study.runs
        return added

    def run(self, jobs: JobBackend) -> None:
        """
        ``READY`` → ``RUNNING`` → ``READY``: submit every run to do to ``jobs``, then poll until no job is left.

        :param jobs: where the jobs run
        """
        self._expect(Phase.READY)
        self.jobs = jobs
        self._queue = list(self.todo)
        self._fill()
        if self.phase is not Phase.RUNNING:
            return
        self.progress = ProgressLine(self.folder, self.folder.study.runs)
        self.progress.show()
        while self.phase is Phase.RUNNING:
            self.poll()

    def finish(self) -> dict[str, list[str]]:
        """
        ``READY`` → ``FINISHED``: the outcome, and the runs that did not finish with their logs (printed).

        :return: run ids by outcome: ``done``, ``failed``, ``dependency_failed``, ``skipped``, ``busy`` (none: kept
            for the outcome's format), and ``waiting`` (``TASK/VARIANT`` of the evaluation runs waiting for tuning)
        """
        self._expect(Phase.READY)
        self.phase = Phase.FINISHED
        states = (RunState.DONE, RunState.FAILED, RunState.DEPENDENCY_FAILED, RunState.SKIPPED)
        outcome = {state.value: self._ids(state) for state in states}
        outcome.update(busy=[], waiting=[f"{w.task}/{w.variant}" for w in self.folder.study.waiting])
        failed = set(outcome["failed"] + outcome["dependency_failed"])
        runs = [r for r in self.folder.study.runs if r.run_id in failed]
        if runs:
            store = self.folder.storage
            print("Runs that did not finish (re-run the same command to retry them; `status` shows why):\n  "
                  + "\n  ".join(f"{r.name}: {store.path(self.folder.log_key(r))}" for r in runs))  # fmt: skip
        return outcome

    # ------------------------------------------------------------------ helpers
    def waiting_count(self) -> int:
        """The evaluation runs of this call's tasks and variants that wait for a tuning choice."""
        return sum(len(w.seeds) for w in self.folder.study.waiting if self.wanted(w))

    def _expect(self, *phases: Phase) -> None:
        if self.phase not in phases:
            expected = " or ".join(p.name for p in phases)
            raise RuntimeError(f"The scheduler is {self.phase.name}; this step needs {expected}.")

    def _set(self, run: RunSpec, state: RunState) -> None:
        self.states.pop(run.run_id, None)
        self.states[run.run_id] = state

    def _ids(self, state: RunState) -> list[str]:
        return [run_id for run_id, s in self.states.items() if s is state]

    def _new_runs(self) -> list[RunSpec]:
        """Runs of the (re-expanded) study not seen yet in this call, the finished ones recorded as skipped."""
        todo = []
        for run in self.folder.study.runs:
            if run.storage_id in self._known or not self.wanted(run):
                continue
            self._known.add(run.storage_id)
            if self.folder.is_done(run):
                self._set(run, RunState.SKIPPED)
            else:
                todo.append(run)
        return self._order(todo)

    def _order(self, runs: list[RunSpec]) -> list[RunSpec]:
        """
        Tuning first (its choices unblock the evaluation runs); within a stage, the runs an earlier call cut off after
        a checkpoint first (they are the nearest to done, and a study that spans sittings then holds at most as many
        half-done runs as it runs at once); then seed by seed: the first runs to finish are every variant of one seed,
        a paired comparison from the start.
        """
        tasks, variants = list(self.folder.study.tasks), list(self.folder.study.variants)
        resumed = {r.storage_id for r in runs if self.folder.has_checkpoint(r)}
        return sorted(
            runs, key=lambda r: (r.stage != "tune", r.storage_id not in resumed, r.seed, tasks.index(r.task),
                                 variants.index(r.variant) if r.variant in variants else -1, r.variant)
        )  # fmt: skip

    def _submit_input(self, job: dict[str, Any], needs: tuple[str, ...], *after: Any) -> Any:
        """Submit a dataset or fit job (after the jobs ``after``), remembering which submitted input jobs it needs."""
        assert self.jobs is not None
        handle = self.jobs.submit(job, *after)
        self._input_jobs[job["name"]], self._input_needs[job["name"]] = handle, needs
        return handle

    def _busy(self) -> int:
        """
        The slots the jobs in flight hold or are about to: every dataset and fit job that has not ended (ready or
        waiting for the dataset: a fit takes a slot the moment its dataset is made, and would start ahead of train
        jobs that became ready later), and every train job whose inputs have all ended (running or ready). A train
        job still waiting for its fit holds none: its fit is counted.
        """
        assert self.jobs is not None
        open_inputs = {name: handle for name, handle in self._input_jobs.items() if name not in self._inputs_ended}
        if open_inputs:
            just_ended = self.jobs.finished(list(open_inputs.values()))  # type: ignore[attr-defined]
            self._inputs_ended |= {name for name, handle in open_inputs.items() if handle in just_ended}
        ended = self._inputs_ended
        inputs = sum(name not in ended for name in self._input_jobs)
        return inputs + sum(all(name in ended for name in self._train_needs.get(handle, ())) for handle in self._in_flight)

    def _fill(self) -> None:
        """
        Submit queued runs: all at once to a plain backend; to a paced one (:class:`PacedJobBackend`) one at a time
        while the jobs in flight hold fewer slots than its capacity (:meth:`_busy`), so that the jobs start in the
        queue's order.
        """
        paced = hasattr(self.jobs, "capacity") and hasattr(self.jobs, "finished")
        slots = max(int(self.jobs.capacity()), 1) if paced else 0  # type: ignore[union-attr]
        while self._queue and (not paced or not self._in_flight or self._busy() < slots):
            self.submit(self._queue.pop(0))

    def _record(self, handle: Any, run: RunSpec) -> None:
        """What became of a run whose train job ended: done, failed (recorded by its job), or not run because a job it
        needs failed (recorded here, with that job's cause)."""
        folder = self.folder
        assert self.jobs is not None
        try:
            self.jobs.result(handle)
            if folder.is_done(run):
                self._set(run, RunState.DONE)
                print(f"done: {run.name}")
                return
            error = "its job ended without a final evaluation in the storage"
        except Exception as exc:  # a failed job (its own or one it needs) or a worker that died too often
            failure = _job_failure(exc)
            if failure is not None and failure.kind in ("dataset", "fit"):
                cause = f"skipped: {failure.kind} failed ({failure.name}): {failure.cause}"
                folder.write_state(run, status="skipped", error=cause, finished=time.time())
                self._set(run, RunState.DEPENDENCY_FAILED)
                print(f"SKIPPED: {run.name} ({cause})")
                return
            if failure is not None:
                self._set(run, RunState.FAILED)
                print(f"FAILED: {run.name} ({failure.cause}); log: {folder.storage.path(folder.log_key(run))}")
                return
            error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
        folder.write_state(run, status="failed", error=error, finished=time.time())
        self._set(run, RunState.FAILED)
        print(f"FAILED: {run.name} ({error}); log: {folder.storage.path(folder.log_key(run))}")


def _job_failure(exc: BaseException) -> JobFailed | None:
    """The :class:`JobFailed` behind what ``ray.get`` raised (Ray wraps it), if that is what it is."""
    for _ in range(5):  # RayTaskError(JobFailed) keeps the original in `.cause`
        cause = getattr(exc, "cause", None)
        if isinstance(cause, JobFailed):
            return cause
        if isinstance(exc, JobFailed):
            return JobFailed(exc.kind, exc.name, exc.cause, exc.log_tail)
        exc = cause or exc.__cause__
        if exc is None:
            break
    return None


# ---------------------------------------------------------------------------------------------------- job descriptions
def train_base_argv(study: Study, run: RunSpec) -> list[str]:
    """The node-independent part of a run's ``train.py`` command line (the job adds its paths)."""
    budget = study.budget
    return [
        "--algo", run.algo,
        "--env", run.task,
        "--seed", str(run.seed),
        "-n", str(budget.n_timesteps),
        "--eval-freq", str(budget.eval_freq),
        "--eval-episodes", str(budget.eval_episodes),
        "--save-freq", str(budget.checkpoint_freq),
        "--keep-checkpoints", "2",  # the newest is what a resume needs; one more in case it is being written
        "--num-threads", str(study.resources.torch_threads),
        "--device", study.resources.device,
        "--log-interval", "1000",
    ]  # fmt: skip


def job_description(
    folder: StudyFolder, run: RunSpec, kind: str, name: str, sync_s: float = 10.0, accept_new_inputs: bool = False
) -> dict[str, Any]:
    """
    What a job of ``run`` is told (:func:`~sb3_pnf.study.job.run_job` reads it): its storage, state, log and progress
    keys, the run's task, seed and hyperparameters, and the study's resources.

    :param kind: ``dataset``, ``fit`` or ``train``
    :param name: the job's name (its state is ``state/NAME.json``)
    :param sync_s: seconds between a job's uploads of what it made (and its heartbeats)
    :param accept_new_inputs: a dataset or fit made again that differs from the recorded one is taken
    """
    resources = folder.study.resources
    return {
        "kind": kind,
        "name": name,
        "storage": folder.storage.location,
        "sync_s": sync_s,
        "max_attempts": resources.max_attempts,
        "task": run.task,
        "algo": run.algo,
        "seed": run.seed,
        "hyperparams": run.hyperparams,
        "threads": resources.torch_threads,
        "device": resources.device,
        "dataset_key": folder.dataset_key(run),
        "state_key": f"state/{name}.json",
        "log_key": f"logs/{name}.log",
        "progress_key": f"state/{name}.progress.json",
        "accept_new_inputs": accept_new_inputs,
    }


def input_jobs(
    folder: StudyFolder, run: RunSpec, sync_s: float = 10.0, accept_new_inputs: bool = False
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The dataset job and the fit job that make ``run``'s inputs (shared by every run of its task / seed)."""
    dataset_name = folder.dataset_state_key(run)[len("state/") : -len(".json")]
    dataset = job_description(folder, run, "dataset", dataset_name, sync_s, accept_new_inputs)
    fit = job_description(folder, run, "fit", f"fit-{run.dynamics_key}", sync_s, accept_new_inputs)
    return dataset, {**fit, "dynamics_key": folder.dynamics_file_key(run)}
