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

This module holds Ray (the session, the check of every node, :class:`RayJobs`) and the checks made before anything
is written; :class:`~sb3_pnf.study.scheduler.StudyScheduler` submits the jobs, polls them and advances the tuning
stage.
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

from sb3_pnf.common.interrupts import raise_unless_deferred
from sb3_pnf.study.folder import CHECKPOINT_PREFIX, StudyFolder
from sb3_pnf.study.job import check_storage, run_job
from sb3_pnf.study.lock import DriverLock
from sb3_pnf.study.scheduler import RunFilter, StudyScheduler, input_jobs, job_description, train_base_argv
from sb3_pnf.study.spec import Resources, RunSpec, Study, StudyError
from sb3_pnf.study.storage import Storage, StorageError, fingerprint
from sb3_pnf.study.tuning import advance_tuning, final_values

RAY_CONNECT_TIMEOUT_S = 10.0
#: Seconds the nodes have to answer the start-up check of the storage (a Ray worker may need to start on each);
#: the environment variable of the same name (SB3_PNF_NODE_CHECK_TIMEOUT_S) gives another value.
NODE_CHECK_TIMEOUT_S = 60.0
NODE_CHECK_TIMEOUT_VARIABLE = "SB3_PNF_NODE_CHECK_TIMEOUT_S"
#: Ray retries of a job whose worker or node died (system failures; application failures: ``max_attempts``).
SYSTEM_RETRIES = 3
#: Environment variables the driver passes on to the workers (``runtime_env``) when it has them.
FORWARDED_ENV = (
    "MINARI_DATASETS_PATH",
    "SB3_PNF_EXPERTS",  # a study file names experts as $SB3_PNF_EXPERTS/FILE; the dataset job expands it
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


class RayJobs:
    """
    The jobs as Ray tasks of :func:`~sb3_pnf.study.job.run_job`, each asking for the run's CPUs and GPUs.

    :param ray: the ``ray`` module, initialised (:func:`ray_session`)
    :param resources: the study's resources
    """

    def __init__(self, ray: Any, resources: Resources) -> None:
        self.ray = ray
        self.task = ray.remote(run_job)
        self.options = {
            "num_cpus": resources.cpus_per_run,
            "num_gpus": resources.gpus_per_run,
            "max_retries": SYSTEM_RETRIES,
            "retry_exceptions": False,
        }

    def submit(self, job: dict[str, Any], *after: Any) -> Any:
        """A Ray task of ``job`` that starts once the tasks ``after`` have finished."""
        # Dependencies are passed as arguments, so Ray starts a job only once those it needs have finished (and
        # fails it without running it when one of them failed).
        return self.task.options(**self.options).remote(job, *after)

    def wait(self, handles: list[Any], timeout: float) -> tuple[list[Any], list[Any]]:
        """``ray.wait`` for one task."""
        return self.ray.wait(handles, num_returns=1, timeout=timeout)

    def result(self, handle: Any) -> Any:
        """``ray.get``."""
        return self.ray.get(handle)

    def capacity(self) -> int:
        """How many jobs the cluster runs at once now: its CPUs (and GPUs) over a job's (nodes that join count)."""
        resources = self.ray.cluster_resources()
        needs = {"CPU": self.options["num_cpus"], "GPU": self.options["num_gpus"]}
        slots = [resources.get(kind, 0.0) / need for kind, need in needs.items() if need > 0]
        return max(int(min(slots)), 1) if slots else 1

    def finished(self, handles: list[Any]) -> list[Any]:
        """Those of ``handles`` that have ended, without waiting (``ray.wait`` with a zero timeout)."""
        return self.ray.wait(handles, num_returns=len(handles), timeout=0, fetch_local=False)[0] if handles else []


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
    lock = DriverLock(store, scope={"tasks": list(only_tasks or ()), "variants": list(only_variants or ())})
    message = lock.acquire()
    if message:
        print(message)
    try:
        return _drive(study, store, lock, address, force, num_cpus, poll_s, only_tasks, only_variants, sync_s,
                      accept_new_inputs)  # fmt: skip
    finally:
        lock.release()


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
    """:func:`run_study` once the storage is checked and the lock held: the checks, then the scheduler."""
    folder = StudyFolder(store.location, study, store)
    folder.check_record(force)
    folder.reload()  # with the tuning choices made in earlier calls
    wanted = RunFilter(tuple(only_tasks or ()), tuple(only_variants or ()))
    check_datasets(folder, [r for r in folder.study.runs if wanted(r)])
    unrecorded, changed = _check_definitions(folder, force, wanted)
    pending_work = any(wanted(r) and not folder.is_done(r) for r in folder.study.runs)
    work = changed or pending_work or any(map(wanted, folder.study.waiting))
    with contextlib.ExitStack() as stack:
        ray = _start_ray(stack, address, num_cpus, store) if work else None
        # Checks done: from here on the folder is written.
        _prepare(folder, force, unrecorded, changed)
        jobs: RayJobs | None = None

        def renew() -> None:
            # the driver's record says how many jobs run at once, for `status` to turn run-hours into hours
            if jobs is not None:
                lock.holder["slots"] = jobs.capacity()
            lock.renew()

        scheduler = StudyScheduler(folder, wanted, renew, poll_s, sync_s, accept_new_inputs)
        if scheduler.start():
            if ray is None:  # the tuning choices made just now brought new runs
                ray = _start_ray(stack, address, num_cpus, store)
            jobs = RayJobs(ray, folder.study.resources)
            scheduler.run(jobs)
        return scheduler.finish()


def _start_ray(stack: contextlib.ExitStack, address: str | None, num_cpus: int | None, store: Storage) -> Any:
    """Ray for the rest of ``stack``, once every node has checked the storage (before anything is written on it)."""
    ray = stack.enter_context(ray_session(address, num_cpus))
    print(f"Storage {store.location}: usable from all {check_nodes(ray, store)} nodes.", flush=True)
    return ray


def _prepare(folder: StudyFolder, force: bool, unrecorded: list[RunSpec], changed: list[RunSpec]) -> None:
    """Record the study in its folder, the definitions of runs recorded without one, and move changed runs aside."""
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
            f"{folder.storage.path(f'superseded/{stamp}')}): " + ", ".join(r.name for r in changed)
        )


__all__ = [
    "CHECKPOINT_PREFIX",
    "RayJobs",
    "advance_tuning",
    "check_datasets",
    "check_nodes",
    "final_values",
    "forwarded_env",
    "input_jobs",
    "job_description",
    "ray_session",
    "run_job",
    "run_study",
    "train_base_argv",
]
