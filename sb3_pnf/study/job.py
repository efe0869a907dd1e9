"""
The body of every Ray task of a study: fetch the job's inputs from the storage into node-local scratch, run the job
in its own process (:mod:`sb3_pnf.study.worker`), sync what it makes back to the storage while it runs, and record
how it ended.

* **Scratch.** Each node works in ``$SB3_PNF_SCRATCH/NODE_ID/`` (default: the system's temporary folder), never in
  the storage: checkpoints, records and TensorBoard events are written locally and uploaded every ``sync_s`` seconds
  and at the end, so a run on a lost node loses at most what it made since its last sync.
* **Datasets once.** The dataset job alone generates data (on the node it runs on) and stores it with its
  fingerprint (SHA-256); fit and train jobs download it, refuse a copy whose fingerprint differs from the one the
  dataset job recorded, and run with generation forbidden (``SB3_PNF_DATASETS_READ_ONLY``).
* **Resuming.** A train job starts from the run's folder in the storage: a retry on another node (Ray retries tasks
  of a lost node) downloads the newest checkpoint and goes on from it (``train.py -i CHECKPOINT --continue-run``).
* **State.** The job records ``running`` (host, node, attempt, the checkpoint it resumed from), renews a heartbeat
  (``state/NAME.progress.json``) while it runs, and ends with ``done`` (with the run's final values) or ``failed``
  (with the root cause and the tail of its log). An application failure is retried up to ``max_attempts`` times;
  a dataset or fit job that fails raises :class:`JobFailed`, so Ray never starts the jobs that need it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import filelock
import yaml

from sb3_pnf.common.checkpoint import checkpoint_step, latest_checkpoint
from sb3_pnf.data.card import CARD_FILENAME, cpu_description
from sb3_pnf.study.storage import Storage, download_tree, fingerprint, upload_tree
from sb3_pnf.version import code_version

SCRATCH_ENV = "SB3_PNF_SCRATCH"
READ_ONLY_ENV = "SB3_PNF_DATASETS_READ_ONLY"
CHECKPOINT_PREFIX = "rl_model"
#: Lines of a failed job's log kept in its state.
LOG_TAIL_LINES = 40
LAUNCHER = Path(__file__).with_name("launch.py")


class JobFailed(RuntimeError):
    """
    A study job that failed for good (its attempts used up).

    :param kind: ``dataset``, ``fit`` or ``train``
    :param name: the job's name (its state file's stem)
    :param cause: the root cause: the exception its process ended with, or its exit code
    :param log_tail: the last lines of its log
    """

    def __init__(self, kind: str, name: str, cause: str, log_tail: str = "") -> None:
        super().__init__(f"{kind} job {name} failed: {cause}")
        self.kind, self.name, self.cause, self.log_tail = kind, name, cause, log_tail

    def __reduce__(self) -> tuple[Any, ...]:  # Ray pickles it to the driver
        return (JobFailed, (self.kind, self.name, self.cause, self.log_tail))


def node_id() -> str:
    """This node's Ray id (the host name outside Ray)."""
    try:
        import ray

        if ray.is_initialized():
            return ray.get_runtime_context().get_node_id()
    except Exception:
        pass
    return socket.gethostname()


def node_scratch() -> Path:
    """This node's scratch folder: ``$SB3_PNF_SCRATCH/NODE`` (default: under the system's temporary folder)."""
    base = Path(os.environ.get(SCRATCH_ENV) or Path(tempfile.gettempdir()) / "sb3_pnf-scratch")
    path = base / node_id()[:16]
    path.mkdir(parents=True, exist_ok=True)
    return path


def check_storage(location: str) -> dict[str, str]:
    """A node's start-up check of the storage (a Ray task pinned to each node): write, read back, clean up."""
    Storage(location).check(where=f"node {socket.gethostname()} ({node_id()[:12]})")
    return {"node": node_id(), "host": socket.gethostname()}


# ---------------------------------------------------------------------------------------------------- state
def update_state(storage: Storage, key: str, **changes: Any) -> dict[str, Any]:
    """Read-modify-write of a state record in the storage."""
    state = storage.read_json(key)
    state = {**(state if isinstance(state, dict) else {}), **changes, "updated": time.time()}
    storage.write_json(key, state)
    return state


def root_cause(log_text: str, returncode: int) -> str:
    """The exception a failed process ended with (the last line of its last traceback), else its exit code."""
    lines = log_text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("Traceback (most recent call last)")]
    if starts:
        exception = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt|Failed|Warning)\b")
        for line in reversed(lines[starts[-1] + 1 :]):
            if exception.match(line):
                return line.strip()
    if returncode < 0:
        return f"killed by signal {-returncode}"
    return f"exit code {returncode}"


class _Job:
    """One study job on this node: its scratch folder, its log and its heartbeat."""

    def __init__(self, job: dict[str, Any]) -> None:
        self.job = job
        self.kind: str = job["kind"]
        self.name: str = job["name"]
        self.storage = Storage(job["storage"])
        self.sync_s = float(job.get("sync_s", 10.0))
        self.scratch = node_scratch() / "jobs" / self.name
        shutil.rmtree(self.scratch, ignore_errors=True)  # what a previous attempt on this node left is in the storage
        self.scratch.mkdir(parents=True)
        self.log = self.scratch / "log.txt"
        previous = self.storage.read_bytes(job["log_key"])
        self.log.write_bytes(previous or b"")  # the log keeps every attempt

    def say(self, text: str) -> None:
        with open(self.log, "a") as log:
            log.write(text.rstrip("\n") + "\n")

    def state(self, **changes: Any) -> dict[str, Any]:
        return update_state(self.storage, self.job["state_key"], **changes)

    def beat(self, progress_file: Path | None = None) -> None:
        """Upload the log and renew the heartbeat (with the run's step counter when it has one)."""
        self.storage.put_file(self.log, self.job["log_key"])
        record: dict[str, Any] = {}
        if progress_file is not None and progress_file.is_file():
            try:
                record = json.loads(progress_file.read_text())
            except ValueError:
                record = {}
        record.update(beat=time.time(), beat_every=self.sync_s, host=socket.gethostname(), node=node_id(), kind=self.kind)
        self.storage.write_json(self.job["progress_key"], record)

    def launch(self, worker_job: dict[str, Any], env: dict[str, str], on_sync: Any) -> tuple[int, str]:
        """
        Run ``python -m sb3_pnf.study.worker`` on ``worker_job`` through the launcher (killed if this process dies),
        calling ``on_sync()`` every ``sync_s`` seconds and once at the end.

        :return: ``(returncode, this attempt's log text)``
        """
        path = self.scratch / "worker-job.json"
        path.write_text(json.dumps(worker_job, indent=1, default=str))
        threads = str(self.job.get("threads", 1))
        full_env = {
            **os.environ,
            "OMP_NUM_THREADS": threads,
            "MKL_NUM_THREADS": threads,
            "PYTHONUNBUFFERED": "1",
            **env,
        }
        offset = self.log.stat().st_size
        self.say(
            f"===== {self.kind} job started {time.strftime('%Y-%m-%d %H:%M:%S')} on {socket.gethostname()} "
            f"(node {node_id()[:12]})"
        )
        command = [sys.executable, str(LAUNCHER), str(os.getpid()), sys.executable, "-m", "sb3_pnf.study.worker", str(path)]
        with open(self.log, "a") as log:
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=full_env)
            try:
                last = time.time()
                while process.poll() is None:
                    time.sleep(min(0.2, self.sync_s))
                    if time.time() - last >= self.sync_s:
                        on_sync()
                        last = time.time()
            finally:
                if process.poll() is None:  # this task is being cancelled: take the worker along
                    process.kill()
                    process.wait()
        on_sync()
        with open(self.log, "rb") as handle:
            handle.seek(offset)
            text = handle.read().decode(errors="replace")
        return process.returncode, text

    def stage(self, dataset: dict[str, Any]) -> tuple[dict[str, str], str | None]:
        """:func:`stage_dataset`, a refused dataset recorded as this job's failure."""
        try:
            return stage_dataset(self.job, self.storage, dataset)
        except JobFailed as exc:
            raise self.fail(exc.cause, "") from None

    def attempts(self, worker_job: dict[str, Any], env: dict[str, str], on_sync: Any, succeeded: Any) -> None:
        """Launch until ``succeeded()`` after a zero exit, at most ``max_attempts`` times; then fail for good."""
        max_attempts = int(self.job.get("max_attempts", 1))
        for attempt in range(1, max_attempts + 1):
            code, text = self.launch(worker_job, env, on_sync)
            if code == 0 and succeeded():
                return
            if attempt < max_attempts:
                self.say(f"Attempt {attempt} failed ({root_cause(text, code)}); retrying ({attempt + 1} of {max_attempts}).")
        raise self.fail(root_cause(text, code), text)

    def clean(self) -> None:
        """Remove the job's scratch folder once everything it made is in the storage (a failed job's stays, to look at)."""
        shutil.rmtree(self.scratch, ignore_errors=True)

    def fail(self, cause: str, text: str) -> JobFailed:
        """Record the failure (cause and log tail) and the exception to raise."""
        tail = "\n".join(text.splitlines()[-LOG_TAIL_LINES:])
        self.state(status="failed", error=cause, log_tail=tail, finished=time.time(), host=socket.gethostname())
        self.storage.put_file(self.log, self.job["log_key"])
        return JobFailed(self.kind, self.name, cause, tail)


# ---------------------------------------------------------------------------------------------------- inputs
def dataset_record_key(job: dict[str, Any]) -> str:
    return f"{job['dataset_key']}/record.json"


def check_made_again(run: _Job, what: str, earlier: dict[str, Any], made: str, restore: str) -> dict[str, Any]:
    """
    Refuse an input (dataset or dynamics model) made again that is not the one the study made first.

    A study folder that moves to another machine without its datasets and dynamics (they are not committed) makes them
    again; the generators and fits are seeded, but another CPU or library version can change their numbers, and runs
    trained on the new copy would be compared with runs trained on the old one as if they shared their inputs.

    :param what: the input, for the message ("dataset", "dynamics model")
    :param earlier: the job's state record from before this attempt (its ``fingerprint``: the first copy's)
    :param made: the fingerprint of what was made now
    :param restore: where the first copy belongs in the storage (what to bring back)
    :return: the state fields to record with the new fingerprint (the ones it replaced, when accepted)
    :raises JobFailed: the fingerprints differ and the job does not accept new inputs
    """
    known = earlier.get("fingerprint")
    first = {
        "made_on": earlier.get("made_on") or earlier.get("host"),
        "made_at": earlier.get("made_at") or earlier.get("finished"),
    }
    if not known:  # made before inputs were fingerprinted (or never): nothing to compare with
        unknown = {"fingerprint": None, **first}
        return {"replaced": [*earlier.get("replaced", []), unknown]} if earlier.get("status") == "done" else {}
    if known == made:  # the same input: it keeps the first copy's provenance
        return {k: v for k, v in first.items() if v}
    when = time.strftime("%Y-%m-%d %H:%M", time.localtime(first["made_at"])) if first["made_at"] else "an earlier call"
    if run.job.get("accept_new_inputs"):
        run.say(f"The {what} made again differs from the first one ({known[:16]}…, {when}): accepted (--accept-new-inputs).")
        return {"replaced": [*earlier.get("replaced", []), {"fingerprint": known, **first}]}
    run.state(**{k: v for k, v in first.items() if v})  # the first copy's provenance stays named after a refusal
    raise run.fail(
        f"made again on {socket.gethostname()}, the {what} has fingerprint {made[:16]}…, not {known[:16]}… as when it "
        f"was first made (on {first['made_on']}, {when}), which the study's earlier runs used: it did not come out the "
        "same here (another CPU or library version can change the numbers), and runs on it would not be comparable "
        f"with those. Bring back {restore} from the machine that made it, or run again with --accept-new-inputs to go "
        "on with the new one (the report then names the runs made on each copy).",
        "",
    )


def stage_dataset(job: dict[str, Any], storage: Storage, expected: dict[str, Any]) -> tuple[dict[str, str], str | None]:
    """
    Download the job's dataset into this node's cache (once per node) and check its fingerprint.

    :param expected: the record the dataset job made (its fingerprint is the one accepted)
    :return: ``(environment, dataset path)``: ``MINARI_DATASETS_PATH`` and generation forbidden for a Minari
        dataset, plus the local file for a file dataset (else None)
    :raises JobFailed: the stored dataset's fingerprint is not the recorded one
    """
    stored = storage.read_json(dataset_record_key(job)) or {}
    if stored.get("fingerprint") != expected.get("fingerprint"):
        raise JobFailed(
            job["kind"], job["name"],
            f"the dataset in {storage.path(job['dataset_key'])} has fingerprint {stored.get('fingerprint')}, not the "
            f"{expected.get('fingerprint')} its dataset job recorded: it was replaced; refusing to train on other data",
        )  # fmt: skip
    cache = node_scratch() / "datasets" / expected["fingerprint"][:16]
    cache.parent.mkdir(parents=True, exist_ok=True)
    with filelock.FileLock(str(cache) + ".lock"):  # jobs of one node share one download
        if not (cache / ".complete").is_file():
            shutil.rmtree(cache, ignore_errors=True)
            download_tree(storage, f"{job['dataset_key']}/data", cache / "data")
            got = fingerprint(cache / "data" / expected["name"], exclude=(CARD_FILENAME,))
            if got != expected["fingerprint"]:
                raise JobFailed(
                    job["kind"], job["name"],
                    f"the dataset downloaded from {storage.path(job['dataset_key'])} has fingerprint {got}, not the "
                    f"recorded {expected['fingerprint']}: refusing it",
                )  # fmt: skip
            (cache / ".complete").write_text(expected["fingerprint"])
    env = {READ_ONLY_ENV: "1"}
    if expected["kind"] == "minari":
        env["MINARI_DATASETS_PATH"] = str(cache / "data")
        return env, None
    return env, str(cache / "data" / expected["name"])


# ---------------------------------------------------------------------------------------------------- jobs
def dataset_job(job: dict[str, Any]) -> dict[str, Any]:
    """Make the dataset once (on this node) and store it with its fingerprint; returns its record."""
    storage = Storage(job["storage"])
    record = storage.read_json(dataset_record_key(job))
    if isinstance(record, dict):
        return record
    earlier = storage.read_json(job["state_key"]) or {}
    run = _Job(job)
    run.state(status="running", host=socket.gethostname(), node=node_id(), started=time.time(), machine=cpu_description())
    given = job["hyperparams"].get("dataset")
    if isinstance(given, str) and given.lower().endswith((".npz", ".hdf5", ".h5")) and os.path.isfile(given):
        made = {"kind": "file", "path": os.path.abspath(given)}  # a file on this node: nothing to make
    else:
        result_path = run.scratch / "result.json"
        worker_job = {**_worker_base(job), "kind": "dataset", "result": str(result_path)}
        run.attempts(worker_job, {}, run.beat, result_path.is_file)
        made = json.loads(result_path.read_text())
    source = Path(made["path"]) if made["kind"] == "file" else Path(made["root"]) / made["id"]
    name = source.name if made["kind"] == "file" else made["id"]
    digest = fingerprint(source, exclude=(CARD_FILENAME,))
    first = check_made_again(run, "dataset", earlier, digest, storage.path(job["dataset_key"]))
    card = source / CARD_FILENAME if source.is_dir() else None
    card_key = f"{job['dataset_key']}/card.json"
    # The same bytes made again (a machine without the stored copy) keep the card of their first making: its date,
    # machine and generation time are those of the copy the earlier runs trained on, and a committed card stays put.
    same_copy = earlier.get("fingerprint") == digest and isinstance(storage.read_json(card_key), dict)
    if card is not None and card.is_file() and not same_copy:  # the report lists the cards of the datasets a study used
        storage.write_json(card_key, json.loads(card.read_text()))
    if made["kind"] == "file":
        storage.put_file(source, f"{job['dataset_key']}/data/{name}")
    else:
        upload_tree(storage, source, f"{job['dataset_key']}/data/{name}", {})
    record = {
        "kind": made["kind"],
        "name": name,
        "fingerprint": digest,
        "source": f"{socket.gethostname()}:{source}",
        "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    storage.write_json(dataset_record_key(job), record)  # last: its presence says the data is complete
    now = time.time()
    run.state(status="done", finished=now, fingerprint=digest, **{"made_on": socket.gethostname(), "made_at": now, **first})
    run.beat()
    run.clean()
    return record


def fit_job(job: dict[str, Any], dataset: dict[str, Any]) -> dict[str, Any]:
    """Fit the shared dynamics ensemble of one (dataset, dynamics settings, seed) and store it."""
    storage = Storage(job["storage"])
    if storage.is_file(job["dynamics_key"]):
        return {"dynamics": job["dynamics_key"]}
    earlier = storage.read_json(job["state_key"]) or {}
    run = _Job(job)
    # An attempt cut off before (a lost node, the end of a sitting) left its last epoch's checkpoint in the storage:
    # this one continues from it (the fit itself checks that the checkpoint is of the same data, settings and seed).
    checkpoint, checkpoint_key = run.scratch / "fit-checkpoint.pt", fit_checkpoint_key(job)
    if storage.is_file(checkpoint_key):
        storage.get_file(checkpoint_key, checkpoint)
        run.say(f"Continuing the fit from the checkpoint {storage.path(checkpoint_key)}.")
    attempts = int(earlier.get("attempts", 1 if earlier else 0)) + 1
    run.state(
        status="running", host=socket.gethostname(), node=node_id(), started=time.time(), attempts=attempts,
        machine=cpu_description(),
    )  # fmt: skip
    env, local = run.stage(dataset)
    output, result = run.scratch / "dynamics.pt", run.scratch / "result.json"
    hyperparams = {**job["hyperparams"], **({"dataset": local} if local else {})}
    worker_job = {**_worker_base(job), "kind": "fit", "hyperparams": hyperparams, "output": str(output),
                  "result": str(result), "checkpoint": str(checkpoint)}  # fmt: skip
    uploaded: list[float] = []

    def sync() -> None:  # the newest epoch's checkpoint up, with the heartbeat
        stamp = checkpoint.stat().st_mtime if checkpoint.is_file() else None
        if stamp is not None and stamp not in uploaded:
            storage.put_file(checkpoint, checkpoint_key)
            uploaded[:] = [stamp]
        run.beat()

    run.attempts(worker_job, env, sync, lambda: output.is_file() and result.is_file())
    made = json.loads(result.read_text())
    digest = made["fingerprint"]
    first = check_made_again(run, "dynamics model", earlier, digest, storage.path(job["dynamics_key"]))
    storage.put_file(output, job["dynamics_key"])
    now = time.time()
    # the epochs it took (early stopping may end before the cap): what `check-estimate` compares the price with
    epochs = {"epochs": made["epochs"]} if "epochs" in made else {}
    resumed = int(made.get("resumed_from_epoch", 0))
    run.state(status="done", finished=now, fingerprint=digest, **epochs, resumed_from_epoch=resumed,
              **{"made_on": socket.gethostname(), "made_at": now, **first})  # fmt: skip
    if storage.is_file(checkpoint_key):  # the fit is stored: its checkpoint is not needed any more
        storage.delete(checkpoint_key)
    run.clean()
    return {"dynamics": job["dynamics_key"]}


def fit_checkpoint_key(job: dict[str, Any]) -> str:
    """Where a fit job keeps its last epoch's checkpoint in the storage while it runs (beside the fit it makes)."""
    return f"{job['dynamics_key']}.checkpoint"


def _worker_base(job: dict[str, Any]) -> dict[str, Any]:
    keys = ("task", "algo", "seed", "hyperparams", "threads", "device")
    return {k: job[k] for k in keys if k in job}


def _tensorboard_available() -> bool:
    try:
        import tensorboard  # noqa: F401 - SB3 writes events only when it is installed
    except ImportError:
        return False
    return True


def train_argv(job: dict[str, Any], log_folder: Path, dynamics: Path, conf: Path, dataset: str | None) -> list[str]:
    """
    The ``train.py`` command line of a run on this node: the driver's flags, this node's paths, the run's fully merged
    hyperparameters as the zoo config (so the run is exactly the definition the driver recorded).
    """
    progress = log_folder.parent / f"{log_folder.name}.progress.json"
    callbacks = list(job["hyperparams"].get("callback") or [])
    callbacks.append(
        {
            "sb3_pnf.study.progress.ProgressFileCallback": {
                "path": str(progress),
                "total_timesteps": job["n_timesteps"],
                # often enough that a checkpoint is uploaded soon after the step it was saved at (see sync)
                "every": max(1, min(250, int(job.get("checkpoint_freq", 250)) // 2)),
            }
        }
    )
    params: dict[str, Any] = {"dynamics": str(dynamics), "callback": callbacks}
    if dataset is not None:
        params["dataset"] = dataset
    argv = [*job["argv"], "--log-folder", str(log_folder), "-conf", str(conf)]
    if _tensorboard_available():
        argv += ["-tb", str(log_folder / "tb")]
    return [*argv, "-params", *(f"{k}:{v!r}" for k, v in params.items())]


def _progress_step(path: Path) -> int | None:
    """The step counter of the run's progress file (None before its first record)."""
    try:
        return int(json.loads(path.read_text())["num_timesteps"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def train_job(job: dict[str, Any], dataset: dict[str, Any], *fitted: Any) -> dict[str, Any]:
    """One zoo run: resumed from the newest checkpoint in the storage, synced back while it trains."""
    run = _Job(job)
    storage = run.storage
    env, local_dataset = run.stage(dataset)
    # recorded by the fit job (None for a fit made before fits were fingerprinted)
    fitted = (storage.read_json(job["fit_state_key"]) or {}).get("fingerprint") if job.get("fit_state_key") else None
    # The node's copy is named after the fit it is, so a fit made again (or brought back) is downloaded again.
    name = Path(job["dynamics_key"])
    dynamics = node_scratch() / "dynamics" / (f"{name.stem}-{fitted[:16]}{name.suffix}" if fitted else name.name)
    if not dynamics.is_file():
        storage.get_file(job["dynamics_key"], dynamics)
    conf = run.scratch / f"{job['algo']}.yml"
    conf.write_text(yaml.safe_dump({job["task"]: job["hyperparams"]}, sort_keys=False))
    log_folder = run.scratch / "run"
    seen = download_tree(storage, job["log_folder_key"], log_folder)
    progress = log_folder.parent / f"{log_folder.name}.progress.json"
    attempts_here = 0
    max_attempts = int(job.get("max_attempts", 1))
    while True:
        attempts_here += 1
        run_folder = log_folder / job["run_folder"]
        checkpoint = latest_checkpoint(run_folder, CHECKPOINT_PREFIX) if run_folder.is_dir() else None
        argv = train_argv(job, log_folder, dynamics, conf, local_dataset)
        if checkpoint is not None:
            at = argv.index("-params")  # -params takes every argument after it
            argv[at:at] = ["-i", str(checkpoint), "--continue-run"]
            run.say(f"Continuing from {checkpoint.name} (step {checkpoint_step(checkpoint, CHECKPOINT_PREFIX)}).")
        elif seen:  # stopped before its first checkpoint: start afresh, the partial files kept aside
            aside = f"superseded/interrupted-{int(time.time())}/{job['log_folder_key']}"
            storage.move_tree(job["log_folder_key"], aside)
            shutil.rmtree(log_folder, ignore_errors=True)
            seen = {}
            run.say(f"No checkpoint yet: starting afresh (the partial files are in {storage.path(aside)}).")
        previous = storage.read_json(job["state_key"]) or {}
        now = time.time()
        inputs = {"dataset": dataset.get("fingerprint"), "dynamics": job["dynamics_key"], "dynamics_fingerprint": fitted}
        running_code = code_version()
        resumed = {}
        if checkpoint:  # the part before the checkpoint was trained with the earlier attempts' inputs and code
            earlier = [*previous.get("inputs_history", []), previous["inputs"]] if previous.get("inputs") else []
            # an attempt from before runs recorded their code is kept as not recorded, not credited to this code
            earlier_code = [*previous.get("code_history", []), previous.get("code") or {"recorded": False}]
            resumed = {"first_started": previous.get("first_started") or previous.get("started") or now,
                       "inputs_history": [i for i in earlier if i != inputs],
                       "code_history": [c for c in earlier_code if c != running_code]}  # fmt: skip
        run.state(
            status="running",
            attempts=int(previous.get("attempts", 0)) + 1,
            host=socket.gethostname(),
            node=node_id(),
            machine=cpu_description(),
            pid=os.getpid(),
            started=now,
            resume_from=f"{job['log_folder_key']}/{checkpoint.relative_to(log_folder).as_posix()}" if checkpoint else "",
            resume_step=checkpoint_step(checkpoint, CHECKPOINT_PREFIX) if checkpoint else 0,
            error=None,
            inputs=inputs,
            code=running_code,  # the commit that trains it (docs/study.md, "Which code made a run")
            **({"first_started": now, "inputs_history": [], "code_history": []} if not checkpoint else resumed),
        )

        def sync(seen: dict[str, tuple[int, int]] = seen, final: bool = False) -> None:
            # A checkpoint goes up only once training is past its step: then every record of that step (the
            # evaluation runs after the checkpoint) is on disk and goes up with it or before it, so a resume on
            # another node finds records and checkpoint consistent.
            step = _progress_step(progress)

            def hold(relative: str) -> bool:
                saved = checkpoint_step(relative, CHECKPOINT_PREFIX) if relative.endswith("_steps.zip") else None
                return not final and saved is not None and (step is None or saved >= step)

            upload_tree(storage, log_folder, job["log_folder_key"], seen, hold)
            run.beat(progress)

        code, text = run.launch({**_worker_base(job), "kind": "train", "argv": argv}, env, sync)
        sync(final=True)  # the process has ended: nothing is being written any more
        final = run_folder / "final_evaluation.json"
        if code == 0 and final.is_file():
            break
        if attempts_here >= max_attempts:
            raise run.fail(root_cause(text, code), text)
        run.say(f"Attempt failed ({root_cause(text, code)}); retrying ({attempts_here + 1} of {max_attempts}).")
    from sb3_pnf.analysis.pnf_log import PNF_SUMMARY, pnf_summary  # imported here: needed only at the end
    from sb3_pnf.analysis.runs import Run
    from sb3_pnf.study.selection import run_values

    # PnF's statistics, summarised while the events are here: they are not committed, and a folder continued on
    # another machine has lost them (the report reads the summary then)
    if pnf_summary(log_folder):
        storage.put_file(log_folder / PNF_SUMMARY, f"{job['log_folder_key']}/{PNF_SUMMARY}")
    q, bounds, score = run_values(Run(run_folder))
    timesteps = json.loads(final.read_text()).get("timesteps")
    values = {"dataset_q": q, "q_bounds": list(bounds) if bounds else None, "score": score, "timesteps": timesteps}
    run.state(status="done", final=values, finished=time.time())
    run.clean()
    return {"kind": "train", "final": values}


def run_job(job: dict[str, Any], *after: Any) -> dict[str, Any]:
    """
    The body of every Ray task of a study.

    :param job: what the driver says (kind, name, storage, keys, hyperparameters, ...)
    :param after: the results of the jobs this one needs: the dataset's record (then the fit's); Ray passes them
        once those jobs are done, and fails this one without running it when one of them failed
    """
    if job["kind"] == "dataset":
        return dataset_job(job)
    if job["kind"] == "fit":
        return fit_job(job, after[0])
    return train_job(job, *after)
