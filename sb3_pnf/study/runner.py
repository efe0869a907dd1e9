"""
``python -m sb3_pnf.study run``: every run of a study, scheduled on Ray, resumable, on one machine or a cluster.

The work is a small graph of jobs, each a Ray task (:func:`sb3_pnf.study.job.run_job`) that asks for the run's CPUs /
GPUs and runs the job in its own process:

1. one *dataset* job per distinct dataset: the only job that generates data; it stores the dataset in the storage
   with its fingerprint;
2. one *fit* job per (dataset, dynamics settings, seed): the ensemble is fitted once and shared by every variant of
   that seed, so the variants are compared on the same model (paired) while each seed keeps its model's variance;
3. one *train* job per run: an ordinary zoo run (``train.py``'s folder layout, callbacks and files) that saves a
   self-verifying checkpoint every ``budget.checkpoint_freq`` steps, synced to the storage as it is written.

Everything lives in the storage (``--storage``: a folder every node reaches, or an object-store URI): the driver
reads only the storage, never a node's scratch. Before any job the driver checks the storage from here and from every
node, takes the folder's driver lock (:mod:`sb3_pnf.study.lock`) and compares every run's recorded definition (its
fully merged hyperparameters) with the study's. Re-running the same command skips finished runs, continues
interrupted ones from their newest checkpoint and re-fits nothing that is stored. A failing job is recorded with its
root cause (the runs that need a failed dataset or fit job as skipped, with that cause); the others go on.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from sb3_pnf.analysis.runs import Run
from sb3_pnf.common.interrupts import raise_unless_deferred
from sb3_pnf.study.folder import CHECKPOINT_PREFIX, StudyFolder
from sb3_pnf.study.job import JobFailed, check_storage, run_job
from sb3_pnf.study.lock import DriverLock
from sb3_pnf.study.selection import run_values, select
from sb3_pnf.study.spec import RunSpec, Study, StudyError, Waiting
from sb3_pnf.study.storage import Storage, StorageError, download_tree, fingerprint

RAY_CONNECT_TIMEOUT_S = 10.0
#: Seconds the nodes have to answer the start-up check of the storage (a Ray worker may need to start on each);
#: the environment variable of the same name (SB3_PNF_NODE_CHECK_TIMEOUT_S) gives another value.
NODE_CHECK_TIMEOUT_S = 60.0
NODE_CHECK_TIMEOUT_VARIABLE = "SB3_PNF_NODE_CHECK_TIMEOUT_S"
PROGRESS_EVERY_S = 30.0
#: Ray retries of a job whose worker or node died (system failures; application failures: ``max_attempts``).
SYSTEM_RETRIES = 3
#: Environment variables the driver passes on to the workers (``runtime_env``) when it has them.
FORWARDED_ENV = (
    "MINARI_DATASETS_PATH",
    "SB3_PNF_SCRATCH",
    "SB3_PNF_ZOO_CONFIGS",
    "AWS_ACCESS_KEY_ID",
    "AWS_SECRET_ACCESS_KEY",
    "AWS_SESSION_TOKEN",
    "AWS_DEFAULT_REGION",
    "AWS_REGION",
    "AWS_ENDPOINT_URL",
    "AWS_ENDPOINT_URL_S3",
    "GOOGLE_APPLICATION_CREDENTIALS",
    "MUJOCO_GL",
)


def forwarded_env() -> dict[str, str]:
    """The variables of :data:`FORWARDED_ENV` that are set here."""
    return {name: os.environ[name] for name in FORWARDED_ENV if os.environ.get(name)}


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
def ray_session(
    address: str | None, num_cpus: int | None = None, env_vars: dict[str, str] | None = None
) -> Iterator[Any]:
    """
    ``ray.init`` locally (this machine's cores) or on an existing cluster; shut down afterwards.

    :param env_vars: environment variables every worker gets (``runtime_env``; default :func:`forwarded_env`)
    """
    try:
        import ray  # the [study] extra: only study runs need Ray
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise StudyError('Ray is not installed: pip install -e ".[study]" (or pip install "ray[default]").') from exc
    if address is not None:
        _check_address(address)
    env_vars = forwarded_env() if env_vars is None else env_vars
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if env_vars:
        kwargs["runtime_env"] = {"env_vars": env_vars}
    if address is None:
        # A Ray of its own: without an address, `ray.init` joins a cluster someone started here with `ray start`
        # (and refuses num_cpus), so a study would land on it by chance
        kwargs["address"] = "local"
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
    else:
        kwargs["address"] = address
    before = {signum: signal.getsignal(signum) for signum in (signal.SIGTERM, signal.SIGINT)}
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        _restore_handlers(before)  # ray.init installs its own SIGTERM handler before it fails
        raise StudyError(f"Could not connect to Ray at {address!r}: {exc}. Start it with `ray start --head`.") from exc
    except BaseException:
        _restore_handlers(before)
        raise
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        StudyStopped.received = None
        # Ray's driver meets SIGTERM (`kill`, a scheduler's stop, the only way to stop a driver started with `&`,
        # where Ctrl-C's SIGINT is ignored) with its core worker's stack dump. Stop as on Ctrl-C instead: the
        # `finally` blocks release the driver lock and shut Ray down, and the runs continue on a re-run.
        signal.signal(signal.SIGTERM, _stop_on_signal)
        if before[signal.SIGINT] is signal.default_int_handler:  # left ignored where the shell ignores it (`&`)
            signal.signal(signal.SIGINT, _interrupt_unless_writing)
    try:
        yield ray
    finally:
        ray.shutdown()
        _restore_handlers(before)


def _restore_handlers(before: dict[int, Any]) -> None:
    if threading.current_thread() is threading.main_thread():
        for signum, handler in before.items():
            signal.signal(signum, handler if handler is not None else signal.SIG_DFL)


def _interrupt_unless_writing(signum: int, frame: Any) -> None:
    raise_unless_deferred(KeyboardInterrupt())  # Ctrl-C, once a state record being written is complete


class StudyStopped(KeyboardInterrupt):
    """
    The driver was stopped by a signal (SIGTERM): handled as Ctrl-C (a ``KeyboardInterrupt``) is.

    Ray turns a ``KeyboardInterrupt`` raised inside one of its blocking calls (``ray.wait``) into a plain one, so the
    signal is also kept in :attr:`received`.
    """

    #: The last signal that stopped a driver in this process (None: none did)
    received: int | None = None

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _stop_on_signal(signum: int, frame: Any) -> None:
    StudyStopped.received = signum
    raise_unless_deferred(StudyStopped(signum))  # once a file write in progress (atomic_path) is done


def check_nodes(ray: Any, storage: Storage, timeout_s: float | None = None) -> int:
    """
    Every alive node of the cluster checks the storage (write, read back, clean up) before any job starts.

    :param timeout_s: seconds the nodes have to answer (default: ``$SB3_PNF_NODE_CHECK_TIMEOUT_S``, else
        :data:`NODE_CHECK_TIMEOUT_S`)
    :return: the number of nodes checked
    :raises StorageError: a node cannot use the storage, or does not answer within ``timeout_s``
    """
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    if timeout_s is None:
        timeout_s = _node_check_timeout()
    task = ray.remote(check_storage)
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    refs = {
        task.options(
            num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False), max_retries=0
        ).remote(storage.location): n
        for n in nodes
    }
    ready, waiting = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
    for ref in ready:
        try:
            ray.get(ref)
        except Exception as exc:  # the node's StorageError, wrapped by Ray
            cause = getattr(exc, "cause", None) or exc
            node = refs[ref]
            raise StorageError(
                f"Node {node.get('NodeManagerAddress')} ({node['NodeID'][:12]}) cannot use the storage: {cause}"
            ) from None
    if waiting:
        names = ", ".join(f"{refs[r].get('NodeManagerAddress')} ({refs[r]['NodeID'][:12]})" for r in waiting)
        raise StorageError(
            f"Nodes {names} did not answer the storage check of {storage.location} within {timeout_s:g} s. A node "
            "that answers late is usually busy (Ray starts a low-priority worker process there for the check): retry "
            f"when it is less loaded, or give it longer with {NODE_CHECK_TIMEOUT_VARIABLE}=SECONDS."
        )
    return len(nodes)


def _node_check_timeout() -> float:
    text = os.environ.get(NODE_CHECK_TIMEOUT_VARIABLE)
    if text is None:
        return NODE_CHECK_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise StudyError(f"{NODE_CHECK_TIMEOUT_VARIABLE}={text!r} is not a positive number of seconds.")
    return value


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
            if not progress or "time" not in progress or "num_timesteps" not in progress:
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
        # The evaluation runs that wait for a tuning choice run after it: the ETA is the whole study's.
        return total + self.waiting_runs() * self.folder.study.budget.n_timesteps

    def waiting_runs(self) -> int:
        return sum(len(w.seeds) for w in self.folder.study.waiting)

    def line(self) -> str:
        counts = self.folder.counts(self.runs)
        left = counts["pending"] + counts["lost"]
        waiting = self.waiting_runs()
        eta = self.remaining_steps() / self.rate if self.rate > 0 else float("nan")
        eta_text = "?" if eta != eta else _duration(eta)
        return (
            f"[study {time.strftime('%H:%M:%S')}] runs: {counts['done']} done · {counts['running']} running · "
            f"{counts['failed']} failed · {counts['skipped']} skipped · {left} left"
            + (f" (+ {waiting} waiting for tuning)" if waiting else "")
            + f" | {self.rate:.1f} gradient steps/s | ETA {eta_text}"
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
    storage: str | os.PathLike | Storage | None = None,
    sync_s: float = 10.0,
    accept_new_inputs: bool = False,
) -> dict[str, list[str]]:
    """
    Run (or continue) every run of ``study`` in its study folder.

    :param study: a checked study (:func:`~sb3_pnf.study.spec.load_study`)
    :param out: the study folder (used as the storage when ``storage`` is not given)
    :param address: a Ray cluster (``auto``, ``HOST:PORT``); None starts Ray on this machine
    :param force: reuse a folder made by a different study file, and run again the runs whose definition changed
    :param num_cpus: CPUs of the local Ray (default: this machine's)
    :param poll_s: seconds between checks of the runs' progress
    :param only_tasks: run only the runs of these tasks (the others are left as they are)
    :param only_variants: run only the runs of these variants
    :param storage: where the study folder lives: a path every node reaches or an object-store URI (default: ``out``,
        made absolute)
    :param sync_s: seconds between a job's uploads of what it made (and its heartbeats)
    :param accept_new_inputs: go on when a dataset or dynamics model made again (its stored copy lost, e.g. on a new
        machine) differs from the first one the study made; by default its job fails and the runs that need it are
        skipped, naming both fingerprints
    :return: run ids by outcome: ``done``, ``failed`` (this call), ``dependency_failed`` (not run: their dataset or fit
        job failed), ``skipped`` (finished before), ``waiting`` (for a tuning choice)
    :raises StudyError: bad arguments, an unusable storage, another driver on the folder, changed run definitions
        without ``force``: all before any job starts
    """
    for kind, names, known in (("task", only_tasks, study.tasks), ("variant", only_variants, study.variants)):
        unknown = [name for name in names or () if name not in known]
        if unknown:
            raise StudyError(f"--{kind}s {unknown}: not {kind}s of {study.path} ({', '.join(known)}).")
    store = storage if isinstance(storage, Storage) else Storage(storage if storage is not None else out)
    store.check()
    lock = DriverLock(store)
    message = lock.acquire()
    if message:
        print(message)
    try:
        return _drive(study, store, lock, address, force, num_cpus, poll_s, only_tasks, only_variants, sync_s,
                      accept_new_inputs)  # fmt: skip
    finally:
        lock.release()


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


def check_datasets(folder: StudyFolder, runs: list[RunSpec]) -> None:
    """
    A dataset file the driver can read must be the one the folder's runs were made from (its fingerprint).

    :raises StudyError: the file changed since its dataset job stored it
    """
    checked = set()
    for run in runs:
        key = folder.dataset_key(run)
        source = run.hyperparams.get("dataset")
        if key in checked or not isinstance(source, str) or not os.path.isfile(source):
            continue
        checked.add(key)
        record = folder.storage.read_json(f"{key}/record.json")
        if isinstance(record, dict) and record.get("kind") == "file" and fingerprint(source) != record.get("fingerprint"):
            raise StudyError(
                f"The dataset {source} has changed: its fingerprint is {fingerprint(source)}, but the runs of "
                f"{folder.storage.location} were made from the copy stored in {folder.storage.path(key)} (fingerprint "
                f"{record.get('fingerprint')}, from {record.get('source')}, {record.get('made')}). Restore that file, "
                "or start another study folder (--out / --storage) for the new data."
            )


def _check_definitions(folder: StudyFolder, force: bool, wanted: Any) -> tuple[list[RunSpec], list[RunSpec]]:
    """
    Runs whose recorded definition differs from the study's: refused without ``force`` (before anything is
    written), else returned to be run again.

    :return: ``(unrecorded, changed)``
    """
    unrecorded, changed = folder.changed_definitions()
    unrecorded = [r for r in unrecorded if wanted(r)]
    changed = [(r, diff) for r, diff in changed if wanted(r)]
    if changed and not force:
        lines = "\n".join(f"  {run.name}: {'; '.join(diff[:4])}" for run, diff in changed[:20])
        more = f"\n  ... and {len(changed) - 20} more" if len(changed) > 20 else ""
        raise StudyError(
            f"{len(changed)} runs of {folder.storage.location} were made with another definition than "
            f"{folder.study.path} now gives (the zoo configs, the study file or the budget changed):\n{lines}{more}\n"
            "Pass --force to run exactly these again (their old files are moved to superseded/), or use another folder."
        )
    return unrecorded, [run for run, _ in changed]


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
    dataset_name = "dataset-" + folder.dataset_key(run).split("/", 1)[1]
    dataset = job_description(folder, run, "dataset", dataset_name, sync_s, accept_new_inputs)
    fit = job_description(folder, run, "fit", f"fit-{run.dynamics_key}", sync_s, accept_new_inputs)
    return dataset, {**fit, "dynamics_key": folder.dynamics_file_key(run)}


def _drive(
    study: Study,
    store: Storage,
    lock: DriverLock,
    address: str | None,
    force: bool,
    num_cpus: int | None,
    poll_s: float,
    only_tasks: list[str] | None,
    only_variants: list[str] | None,
    sync_s: float,
    accept_new_inputs: bool = False,
) -> dict[str, list[str]]:
    """:func:`run_study` once the storage is checked and the lock held."""
    folder = StudyFolder(store.location, study, store)
    folder.check_record(force)
    folder.reload()  # with the tuning choices made in earlier calls

    def wanted(run: RunSpec | Waiting) -> bool:
        base = run.base_variant if isinstance(run, RunSpec) else run.variant
        return (not only_tasks or run.task in only_tasks) and (not only_variants or run.variant in only_variants
                                                                or base in only_variants)

    check_datasets(folder, [r for r in folder.study.runs if wanted(r)])
    unrecorded, changed = _check_definitions(folder, force, wanted)
    pending_work = any(wanted(r) and not folder.is_done(r) for r in folder.study.runs)
    work = changed or pending_work or any(map(wanted, folder.study.waiting))
    with contextlib.ExitStack() as stack:
        ray = None
        if work:  # every node checks the storage before anything is written on it
            ray = stack.enter_context(ray_session(address, num_cpus))
            print(f"Storage {store.location}: usable from all {check_nodes(ray, store)} nodes.", flush=True)
        # Checks done: from here on the folder is written.
        folder.prepare(force=force)
        for run in unrecorded:
            folder.write_state(run, definition=folder.definition(run))
        if unrecorded:
            print(
                f"{len(unrecorded)} runs were recorded before run definitions were: their present definition is recorded "
                "now (a change made before this version cannot be detected for them)."
            )
        if changed:
            stamp = time.strftime("%Y%m%d-%H%M%S")
            for run in changed:
                folder.supersede(run, stamp)
            print(
                f"--force: {len(changed)} runs whose definition changed run again (their old files are in "
                f"{store.path(f'superseded/{stamp}')}): " + ", ".join(r.name for r in changed)
            )
        study = folder.study
        outcome: dict[str, list[str]] = {"done": [], "failed": [], "dependency_failed": [], "skipped": [], "busy": [],
                                         "waiting": []}  # fmt: skip
        known: set[str] = set()  # storage ids already skipped or submitted by this call

        def new_runs() -> list[RunSpec]:
            """Runs of the (re-expanded) study this call has not seen yet, finished ones recorded as skipped."""
            todo = []
            for run in folder.study.runs:
                if run.storage_id in known or not wanted(run):
                    continue
                known.add(run.storage_id)
                if folder.is_done(run):
                    outcome["skipped"].append(run.run_id)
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
            f"Study {study.name!r} in {store.location}: {len(folder.study.runs)} runs, {len(outcome['skipped'])} finished "
            f"before, {len(todo)} to run"
            + (f", {waiting} waiting for tuning." if (waiting := _waiting_count(folder, wanted)) else ".")
        )
        if not todo:
            outcome["waiting"] = [f"{w.task}/{w.variant}" for w in folder.study.waiting]
            return outcome
        resources = study.resources
        if ray is None:  # the tuning choices made just now brought new runs
            ray = stack.enter_context(ray_session(address, num_cpus))
            print(f"Storage {store.location}: usable from all {check_nodes(ray, store)} nodes.", flush=True)
        task = ray.remote(run_job)

        def submit(job: dict[str, Any], *after: Any) -> Any:
            # Dependencies are passed as arguments, so Ray starts a job only once those it needs have finished (and
            # fails it without running it when one of them failed).
            options = {
                "num_cpus": resources.cpus_per_run,
                "num_gpus": resources.gpus_per_run,
                "max_retries": SYSTEM_RETRIES,
                "retry_exceptions": False,
            }
            return task.options(**options).remote(job, *after)

        def job_base(run: RunSpec, kind: str, name: str) -> dict[str, Any]:
            return job_description(folder, run, kind, name, sync_s, accept_new_inputs)

        datasets: dict[str, Any] = {}
        fits: dict[str, Any] = {}
        fit_state_keys: dict[str, str] = {}
        run_refs: dict[Any, RunSpec] = {}

        def submit_run(run: RunSpec) -> Any:
            key = folder.dataset_key(run)
            if key not in datasets:
                record = store.read_json(f"{key}/record.json")
                # A stored dataset is passed as it is; a missing one is made by its dataset job.
                datasets[key] = record or submit(input_jobs(folder, run, sync_s, accept_new_inputs)[0])
            dynamics = folder.dynamics_file_key(run)
            if run.dynamics_key not in fits:
                fit = input_jobs(folder, run, sync_s, accept_new_inputs)[1]
                fit_state_keys[run.dynamics_key] = fit["state_key"]
                fits[run.dynamics_key] = None if store.is_file(dynamics) else submit(fit, datasets[key])
            name = folder.state_key(run)[len("state/") : -len(".json")]
            train = {
                **job_base(run, "train", name),
                "dynamics_key": dynamics,
                "fit_state_key": fit_state_keys[run.dynamics_key],
                "log_folder_key": folder.log_folder_key(run),
                "run_folder": f"{run.algo}/{run.task}_1",
                "argv": train_base_argv(study, run),
                "n_timesteps": study.budget.n_timesteps,
                "checkpoint_freq": study.budget.checkpoint_freq,
            }
            folder.write_state(run, status="pending", definition=folder.definition(run), log=folder.log_key(run),
                               error=None)  # fmt: skip
            after = [datasets[key]] + ([fits[run.dynamics_key]] if fits[run.dynamics_key] is not None else [])
            ref = submit(train, *after)
            run_refs[ref] = run
            return ref

        pending = [submit_run(run) for run in todo]
        tracker = _Tracker(folder, folder.study.runs)
        print(tracker.line(), flush=True)
        tracker.printed = time.time()
        while pending:
            ready, pending = ray.wait(pending, num_returns=1, timeout=poll_s)
            for ref in ready:
                _record_outcome(ray, ref, run_refs[ref], folder, outcome)
            lock.renew()
            if ready and folder.study.waiting and advance_tuning(folder, said):
                added = new_runs()
                pending += [submit_run(run) for run in added]
                tracker.runs = folder.study.runs
                if added:
                    print(f"{len(added)} evaluation runs of the chosen configurations submitted.")
            tracker.sample([run_refs[r] for r in pending])
            if time.time() - tracker.printed >= PROGRESS_EVERY_S or ready:
                print(tracker.line(), flush=True)
                tracker.printed = time.time()
        outcome["waiting"] = [f"{w.task}/{w.variant}" for w in folder.study.waiting]
        failed = [r for r in folder.study.runs if r.run_id in outcome["failed"] + outcome["dependency_failed"]]
        if failed:
            print("Runs that did not finish (re-run the same command to retry them; `status` shows why):\n  "
                  + "\n  ".join(f"{r.name}: {store.path(folder.log_key(r))}" for r in failed))  # fmt: skip
        return outcome


def _record_outcome(ray: Any, ref: Any, run: RunSpec, folder: StudyFolder, outcome: dict[str, list[str]]) -> None:
    """What became of a finished train task: done, failed (recorded by its job), or not run because a job it needs
    failed (recorded here, with that job's cause)."""
    try:
        ray.get(ref)
        if folder.is_done(run):
            outcome["done"].append(run.run_id)
            print(f"done: {run.name}")
            return
        error = "its job ended without a final evaluation in the storage"
    except Exception as exc:  # a failed job (its own or one it needs) or a worker that died too often
        failure = _job_failure(exc)
        if failure is not None and failure.kind in ("dataset", "fit"):
            cause = f"skipped: {failure.kind} failed ({failure.name}): {failure.cause}"
            folder.write_state(run, status="skipped", error=cause, finished=time.time())
            outcome["dependency_failed"].append(run.run_id)
            print(f"SKIPPED: {run.name} ({cause})")
            return
        if failure is not None:
            outcome["failed"].append(run.run_id)
            print(f"FAILED: {run.name} ({failure.cause}); log: {folder.storage.path(folder.log_key(run))}")
            return
        error = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
    folder.write_state(run, status="failed", error=error, finished=time.time())
    outcome["failed"].append(run.run_id)
    print(f"FAILED: {run.name} ({error}); log: {folder.storage.path(folder.log_key(run))}")


def _waiting_count(folder: StudyFolder, wanted: Callable[[Waiting], bool]) -> int:
    """The evaluation runs of this call's tasks and variants that wait for a tuning choice."""
    return sum(len(w.seeds) for w in folder.study.waiting if wanted(w))


def final_values(folder: StudyFolder, run: RunSpec) -> tuple[float | None, Any, float | None]:
    """
    A finished run's final average dataset Q-value, admissible range and score, from the storage: what its job
    recorded, else (runs finished by an older version) read from its run folder.
    """
    final = folder.read_state(run).get("final")
    if isinstance(final, dict) and "dataset_q" in final:
        bounds = final.get("q_bounds")
        return final.get("dataset_q"), tuple(bounds) if bounds else None, final.get("score")
    if folder.storage.is_local:
        return run_values(Run(folder.run_folder(run), label=run.variant))
    with tempfile.TemporaryDirectory() as local:
        download_tree(folder.storage, folder.run_folder_key(run), local)
        return run_values(Run(local, label=run.variant))


def advance_tuning(folder: StudyFolder, said: set[str] | None = None) -> bool:
    """
    Make every choice whose tuning runs have all finished (recorded in ``selection.json`` in the storage) and
    re-expand the study. Reads the storage only.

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
            failed = [run.name for run in runs if folder.read_state(run).get("status") in ("failed", "skipped")]
            if failed:
                say(f"Tuning group {group!r} cannot choose for {variant!r} yet: {len(failed)} failed tuning runs "
                    f"(e.g. {failed[0]}); re-run the same command to retry them.")  # fmt: skip
            continue
        values = {run.run_id: final_values(folder, run) for run in runs}
        try:
            selection = select(folder.study, group, variant, values)
        except StudyError as exc:
            say(f"Tuning group {group!r} cannot choose for {variant!r}: {exc}")
            continue
        folder.record_selection(selection)
        print(f"Tuning group {group!r} chose {selection.chosen!r} for {variant!r} ({selection.reason}).")
        made = True
    if made:
        folder.reload()
    return made


__all__ = [
    "CHECKPOINT_PREFIX",
    "advance_tuning",
    "check_datasets",
    "check_nodes",
    "final_values",
    "forwarded_env",
    "ray_session",
    "run_job",
    "run_study",
]
