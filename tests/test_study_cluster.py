"""Studies on a real multi-node Ray cluster (``ray.cluster_utils.Cluster``): storage distinct from every node's scratch
(a local folder, and an S3 bucket on a local S3-compatible server), a node lost mid-run, failures that propagate,
one driver per folder, run definitions that change, and bad storage refused before anything starts."""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import socket
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from conftest import collect_random_transitions
from test_study import TASK, TINY_STUDY

from sb3_pnf.analysis.runs import Run
from sb3_pnf.study.folder import StudyFolder, open_folder
from sb3_pnf.study.lock import DriverLock, LockHeld
from sb3_pnf.study.runner import forwarded_env, run_study
from sb3_pnf.study.spec import StudyError, load_study
from sb3_pnf.study.status import status_lines
from sb3_pnf.study.storage import Storage, StorageError, download_tree

ray = pytest.importorskip("ray")
pytest.importorskip("pyarrow.fs")
ROOT = Path(__file__).resolve().parent.parent


def write(path: Path, **changes) -> Path:
    path.write_text(yaml.safe_dump({**TINY_STUDY, **changes}, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def maze_npz(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "maze.npz"
    np.savez(path, **collect_random_transitions(TASK, 2000))
    return path


def _submit_when_ready(client: Any, entrypoint: str, timeout_s: float = 120.0) -> str:
    """``submit_job`` once the head's job agent is up: on a loaded machine it starts seconds after the dashboard."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return client.submit_job(entrypoint=entrypoint)
        except RuntimeError as exc:
            if "No available agent" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(2.0)


# ---------------------------------------------------------------------------------------------------- a real cluster
@pytest.mark.slow
def test_study_on_a_cluster_survives_losing_the_node_of_a_run(tmp_path: Path, maze_npz: Path, monkeypatch) -> None:
    """
    Head (no CPUs: it only hosts the driver, submitted with the Jobs API as `ray job submit` does) and two worker
    nodes with one CPU each, every node with its own scratch folder, the storage elsewhere. The node training the run
    is removed after its second checkpoint reached the storage: Ray retries the task on the other node, which
    downloads the newest checkpoint and finishes the run from it.
    """
    pytest.importorskip("aiohttp", reason="the Jobs API needs Ray's dashboard: pip install 'ray[default]'")
    from ray.cluster_utils import Cluster
    from ray.job_submission import JobStatus, JobSubmissionClient

    scratch, storage = tmp_path / "scratch", tmp_path / "storage"
    monkeypatch.setenv("SB3_PNF_SCRATCH", str(scratch))
    study_file = write(
        tmp_path / "one.yml",
        tasks={TASK: {"dataset": str(maze_npz)}},
        variants={"COMBO": None},
        seeds=[0],
        budget={"n_timesteps": 500, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 100},
        resources={"cpus_per_run": 1, "max_attempts": 1},
    )
    port = _free_port()
    system = {"health_check_period_ms": 500, "health_check_failure_threshold": 4, "health_check_initial_delay_ms": 0}
    cluster = Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": 0,
            "include_dashboard": True,
            "dashboard_port": port,
            # Its own agent ports: another Ray on this machine (a study in the background) holds the default one, and
            # a job agent that cannot bind never registers ("No available agent to submit job").
            "dashboard_agent_listen_port": _free_port(),
            "_system_config": system,
        },
    )
    try:
        workers = [cluster.add_node(num_cpus=1, dashboard_agent_listen_port=_free_port()) for _ in range(2)]
        cluster.wait_for_nodes()
        client = JobSubmissionClient(f"http://127.0.0.1:{port}")
        entrypoint = (
            f"{sys.executable} -m sb3_pnf.study run {study_file} --storage {storage} --address auto --sync-every 0.5"
        )
        job = _submit_when_ready(client, entrypoint)
        store = Storage(storage)
        folder = StudyFolder(storage, load_study(study_file))
        run = folder.study.runs[0]
        removed, seen_step = None, 0
        deadline = time.monotonic() + 600  # a busy 2-core machine: a node lost, a retry started
        while time.monotonic() < deadline and client.get_job_status(job) in (JobStatus.PENDING, JobStatus.RUNNING):
            if removed is None:
                steps = _checkpoint_steps(store, folder.run_folder_key(run))
                state = folder.read_state(run)
                if state.get("status") == "running" and steps and max(steps) >= 200:
                    node = next(n for n in workers if n.node_id == state["node"])
                    seen_step = max(steps)
                    cluster.remove_node(node, allow_graceful=False)
                    removed = node
            time.sleep(0.2)
        logs = client.get_job_logs(job)
        assert client.get_job_status(job) == JobStatus.SUCCEEDED, logs[-4000:]
        assert removed is not None, "the run finished before its node could be removed"
    finally:
        cluster.shutdown()

    state = folder.read_state(run)
    assert state["status"] == "done" and state["node"] != removed.node_id
    # resumed from the newest checkpoint the lost node had synced, not from step 0
    assert state["resume_step"] >= seen_step >= 200
    assert state["resume_from"].endswith(f"rl_model_{state['resume_step']}_steps.zip")
    assert f"Continuing from rl_model_{state['resume_step']}_steps.zip" in store.read_text(folder.log_key(run))
    # the driver read the storage only: with every node's scratch gone, the study folder is complete
    assert len([p for p in scratch.iterdir() if p.is_dir()]) >= 2  # worked on two nodes
    shutil.rmtree(scratch)
    assert open_folder(storage).counts()["done"] == 1
    final = json.loads((folder.run_folder(run) / "final_evaluation.json").read_text())
    assert final["timesteps"] == 500 and state["final"]["timesteps"] == 500
    evaluations = np.load(folder.run_folder(run) / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [100, 200, 300, 400, 500]  # continued, nothing lost or repeated
    assert any("tfevents" in key for key in store.list_files(folder.log_folder_key(run)))  # TensorBoard in storage
    assert store.read_json(f"{folder.dataset_key(run)}/record.json")["kind"] == "file"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _checkpoint_steps(store: Storage, run_folder_key: str) -> list[int]:
    steps = []
    for name in store.list_files(run_folder_key):
        if name.startswith("rl_model_") and name.endswith("_steps.zip"):
            steps.append(int(name[len("rl_model_") : -len("_steps.zip")]))
    return steps


# ---------------------------------------------------------------------------------------------------- S3 storage
@pytest.fixture
def s3_storage(monkeypatch) -> str:
    """A bucket on moto's S3-compatible server on 127.0.0.1, as a pyarrow URI."""
    pytest.importorskip("moto.server")
    boto3 = pytest.importorskip("boto3")
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    for name, value in (("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"),
                        ("AWS_DEFAULT_REGION", "us-east-1")):  # fmt: skip
        monkeypatch.setenv(name, value)
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    _, port = server.get_host_and_port()
    boto3.client("s3", endpoint_url=f"http://127.0.0.1:{port}", region_name="us-east-1").create_bucket(Bucket="studies")
    yield f"s3://studies/tiny?endpoint_override=127.0.0.1:{port}&scheme=http&region=us-east-1"
    server.stop()


@pytest.mark.slow
def test_study_in_s3_detects_an_edited_zoo_config_and_force_reruns_only_that_run(
    tmp_path: Path, maze_npz: Path, s3_storage: str, monkeypatch
) -> None:
    study_file = write(tmp_path / "two.yml", tasks={TASK: {"dataset": str(maze_npz)}}, seeds=[0],
                       budget={"n_timesteps": 100, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 100})  # fmt: skip
    outcome = run_study(load_study(study_file), tmp_path / "unused", storage=s3_storage, num_cpus=2, poll_s=0.5, sync_s=5)
    assert sorted(outcome["done"]) == [f"{TASK}/combo/seed0", f"{TASK}/pnf-qgrad/seed0"], outcome
    assert not (tmp_path / "unused").exists()  # everything went to the bucket
    store = Storage(s3_storage)
    folder = open_folder(s3_storage)  # status from any machine that reaches the storage
    assert folder.counts()["done"] == 2 and store.is_file("selection.json") is False
    combo = folder.study.runs_of(TASK, "COMBO")[0]
    assert store.is_file(f"{folder.run_folder_key(combo)}/final_evaluation.json")
    assert folder.read_state(combo)["final"]["timesteps"] == 100
    # the report from the storage URI: copied to a local folder and written there
    from sb3_pnf.study.__main__ import main

    main(["report", s3_storage, "--local", str(tmp_path / "report"), "--no-nn", "--reps", "50"])
    assert "COMBO" in (tmp_path / "report" / "RESULTS.md").read_text()
    with pytest.raises(SystemExit, match="--local"):
        main(["report", s3_storage])

    # the S3 lock: a fresh holder record refuses a second driver, an abandoned one is taken over
    store.write_json("driver.json", {"host": "elsewhere", "pid": 1, "started": time.time(), "updated": time.time()})
    with pytest.raises(LockHeld, match="host elsewhere, pid 1"):
        run_study(load_study(study_file), tmp_path / "unused", storage=s3_storage)
    store.write_json("driver.json", {"host": "elsewhere", "pid": 1, "started": 0, "updated": time.time() - 3600})
    lock = DriverLock(store)
    assert "Took over the stale driver lock" in lock.acquire()
    lock.release()

    # an edit of zoo_configs/combo.yml changes COMBO's runs only
    zoo = tmp_path / "zoo"
    shutil.copytree(ROOT / "zoo_configs", zoo)
    entries = yaml.safe_load((zoo / "combo.yml").read_text())
    entries[TASK]["tau"] = 0.01
    (zoo / "combo.yml").write_text(yaml.safe_dump(entries))
    monkeypatch.setenv("SB3_PNF_ZOO_CONFIGS", str(zoo))
    with pytest.raises(StudyError, match=r"1 runs .* another definition[\s\S]*COMBO · seed 0: tau: \(unset\) -> 0\.01"):
        run_study(load_study(study_file), tmp_path / "unused", storage=s3_storage)
    again = run_study(load_study(study_file), tmp_path / "unused", storage=s3_storage, force=True, num_cpus=2,
                      poll_s=0.5, sync_s=5)  # fmt: skip
    assert again["done"] == [combo.run_id] and again["skipped"] == [f"{TASK}/pnf-qgrad/seed0"], again
    assert any(key.startswith("superseded/") and key.endswith("final_evaluation.json") for key in store.list_files(""))
    download_tree(store, folder.run_folder_key(combo), tmp_path / "combo")
    assert float(Run(tmp_path / "combo").hyperparams["tau"]) == 0.01  # what the rerun trained with


@pytest.mark.parametrize("read", ["read_bytes", "get_file"])
def test_an_object_rewritten_while_it_is_read_is_never_read_cut_short(s3_storage: str, tmp_path: Path, read: str) -> None:
    """pyarrow reads an S3 object as a size lookup and ranged gets: a rewrite in between once cut a progress record."""
    import threading

    store = Storage(s3_storage)
    if read == "get_file":
        def reader(key: str) -> bytes:
            return store.get_file(key, tmp_path / "copy").read_bytes()
    else:
        reader = store.read_bytes
    def version(count: int) -> bytes:  # every write a new record, short and long in turn, as a run's progress is
        record = {"beat": count} if count % 2 == 0 else {"beat": count, "note": "\u00b7" * 200}
        return json.dumps(record).encode()

    written = [version(0)]
    store.write_bytes("state/progress.json", written[0])
    stop = threading.Event()

    def rewrite() -> None:
        while not stop.is_set():
            written.append(version(len(written)))
            store.write_bytes("state/progress.json", written[-1])

    writer = threading.Thread(target=rewrite)
    writer.start()
    seen: list[bytes] = []
    try:  # read on until the writer has rewritten the key often, however a busy machine shares its time
        while len(seen) < 200 or (len(written) < 100 and len(seen) < 5000):
            seen.append(reader("state/progress.json"))
    finally:
        stop.set()
        writer.join()
    versions = set(written)
    cut = [data[:60] for data in seen if data not in versions]
    assert not cut and len(written) >= 100, (cut[:3], len(cut), len(seen), len(written))
    assert len({json.loads(data)["beat"] for data in seen}) > 10  # the reads saw many versions
    with pytest.raises(FileNotFoundError):  # a missing key, as on a local folder
        store.get_file("state/missing.json", tmp_path / "missing")


def test_an_object_version_is_named_by_its_version_metadata_only() -> None:
    from sb3_pnf.study.storage import _version

    s3 = {"Content-Length": b"5", "Content-Type": b"text/plain", "ETag": b'"e1"', "Last-Modified": b"2026-12-25T11:43:37Z"}
    assert _version(s3) == _version({**s3, "x-amz-request-id": b"another"})  # a field of the request, not the version
    assert _version(s3) != _version({**s3, "ETag": b'"e2"'})
    gcs = {"generation": "1", "size": "5", "updated": "2026-12-25T11:43:37Z", "Content-Type": "text/plain"}
    assert _version(gcs) != _version({**gcs, "generation": "2"})


def test_a_file_gone_between_listing_and_download_is_skipped_by_a_pull(tmp_path: Path, monkeypatch) -> None:
    """upload_tree removes what a job deleted (old checkpoints): a pull beside a running study must not stop on one."""
    store = Storage(tmp_path / "store")
    store.write_bytes("runs/a/kept.json", b"{}")
    store.write_bytes("runs/a/rl_model_100_steps.zip", b"zip")
    listed = store.list_files("runs/a")
    store.delete("runs/a/rl_model_100_steps.zip")  # the job's next sync, after the listing
    monkeypatch.setattr(store, "list_files", lambda prefix: listed)
    seen = download_tree(store, "runs/a", tmp_path / "copy")
    assert sorted(seen) == ["kept.json"] and sorted(p.name for p in (tmp_path / "copy").iterdir()) == ["kept.json"]


def test_a_key_that_is_not_utf8_json_reads_as_missing(tmp_path: Path) -> None:
    store = Storage(tmp_path)
    store.write_bytes("state/cut.json", '{"note": "\u00b7"}'.encode()[:-3])  # cut inside a two-byte character
    assert store.read_json("state/cut.json") is None
    assert store.read_bytes("state/cut.json") is not None


# ---------------------------------------------------------------------------------------------------- failures
@pytest.mark.slow
def test_a_failing_dataset_job_skips_its_dependants_with_the_cause(tmp_path: Path) -> None:
    missing = tmp_path / "missing.npz"
    study_file = write(tmp_path / "bad.yml", tasks={TASK: {"dataset": str(missing)}},
                       resources={"cpus_per_run": 1, "max_attempts": 1})  # fmt: skip
    out = tmp_path / "out"
    outcome = run_study(load_study(study_file), out, num_cpus=2, poll_s=0.5, sync_s=1)
    assert not outcome["done"] and len(outcome["dependency_failed"]) == 4, outcome
    folder = StudyFolder(out, load_study(study_file))
    for run in folder.study.runs:
        state = folder.read_state(run)
        assert state["status"] == "skipped" and "skipped: dataset failed" in state["error"], state
        assert f"The dataset file {missing} does not exist" in state["error"]
    dataset_state = next(json.loads(p.read_text()) for p in (out / "state").glob("dataset-*.json") if "progress" not in p.name)
    assert dataset_state["status"] == "failed" and "FileNotFoundError" in dataset_state["error"]
    assert "Traceback" in dataset_state["log_tail"]
    lines = status_lines(open_folder(out))
    assert lines[0].startswith("0 pending, 0 running, 0 lost, 0 done, 0 failed, 4 skipped")
    assert sum("dataset failed" in line for line in lines) == 4


def test_workers_get_the_datasets_and_experts_folders_of_the_driver(monkeypatch) -> None:
    # a study file names its expert as $SB3_PNF_EXPERTS/pen-v0.pickle: a worker without the variable cannot expand it
    monkeypatch.setenv("SB3_PNF_EXPERTS", "/experts")
    monkeypatch.setenv("MINARI_DATASETS_PATH", "/datasets")
    monkeypatch.delenv("SB3_PNF_SCRATCH", raising=False)
    env = forwarded_env()
    assert env["SB3_PNF_EXPERTS"] == "/experts" and env["MINARI_DATASETS_PATH"] == "/datasets"
    assert "SB3_PNF_SCRATCH" not in env  # only what is set here


def test_one_driver_per_folder_and_a_stale_lock_is_taken_over(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / "s.yml"))
    out = tmp_path / "out"
    holder = DriverLock(Storage(out))
    holder.acquire()
    with pytest.raises(LockHeld, match=rf"host {socket.gethostname()}, pid {os.getpid()}, started"):
        run_study(study, out)
    assert not (out / "study.json").exists()  # refused before anything was written
    holder.release()
    # a driver that died without giving the lock back (its process is gone)
    Storage(out).write_json("driver.json", {"host": socket.gethostname(), "pid": 2**22 + 12345, "started": 0})
    lock = DriverLock(Storage(out), scope={"tasks": [TASK], "variants": []})  # what run_study records: its filters
    assert f"pid {2**22 + 12345}" in lock.acquire()
    record = json.loads((out / "driver.json").read_text())
    assert record["pid"] == os.getpid() and record["tasks"] == [TASK] and record["variants"] == []
    lock.release()
    assert not (out / "driver.json").exists()


@pytest.mark.parametrize(
    "location, message",
    [
        ("foo://bucket/study", "Unrecognized filesystem type"),
        ("s3://studies/x?endpoint_override=127.0.0.1:9&scheme=http&region=us-east-1", "cannot be used"),
        ("FILE/below-a-file", "cannot be used"),
    ],
)
def test_unusable_storage_is_refused_within_seconds_before_anything(tmp_path: Path, location: str, message: str) -> None:
    (tmp_path / "FILE").write_text("not a folder")
    location = location.replace("FILE", str(tmp_path / "FILE"))
    study = load_study(write(tmp_path / "s.yml"))
    before = sorted(tmp_path.rglob("*"))
    start = time.perf_counter()
    with pytest.raises(StorageError, match=message) as error:
        run_study(study, tmp_path / "out", storage=location)
    assert time.perf_counter() - start < 20 and location.split("?")[0] in str(error.value)
    assert sorted(tmp_path.rglob("*")) == before  # nothing made, nothing changed


def test_a_folder_made_by_the_previous_version_is_read_and_migrates(tmp_path: Path) -> None:
    """The committed results/cpu (made before storage, heartbeats and definitions): read as it is."""
    legacy = ROOT / "results" / "cpu"
    if not (legacy / "study.yml").is_file():
        pytest.skip("results/cpu is not in this checkout")
    copy = tmp_path / "cpu"
    shutil.copytree(legacy, copy, ignore=shutil.ignore_patterns("*.png", "*.md"))
    folder = open_folder(copy)
    counts = folder.counts()
    done = [r for r in folder.distinct_runs() if folder.read_state(r).get("status") == "done"]
    assert counts["done"] == len(done) >= 8 and counts["running"] == 0
    # runs recorded as running by a driver that is long gone are lost, not running
    assert counts["lost"] == sum(folder.read_state(r).get("status") == "running" for r in folder.distinct_runs())
    unrecorded, changed = folder.changed_definitions()
    assert not changed and {r.storage_id for r in done} <= {r.storage_id for r in unrecorded}


def test_a_dataset_that_changed_is_refused_before_any_job(tmp_path: Path, maze_npz: Path, monkeypatch) -> None:
    from sb3_pnf.study.job import JobFailed, stage_dataset

    data = tmp_path / "maze.npz"
    shutil.copy(maze_npz, data)
    study = load_study(write(tmp_path / "s.yml", tasks={TASK: {"dataset": str(data)}}))
    out = tmp_path / "out"
    folder = StudyFolder(out, study)
    key = folder.dataset_key(study.runs[0])
    # what the dataset job stored when the runs were made: the file as it was then
    record = {"kind": "file", "name": "maze.npz", "fingerprint": "0" * 64, "source": "host:/old/maze.npz", "made": "then"}
    folder.storage.write_json(f"{key}/record.json", record)
    before = sorted(out.rglob("*"))
    changed = rf"The dataset {re.escape(str(data))} has changed: its fingerprint is \w{{64}}, .* 0{{64}}"
    with pytest.raises(StudyError, match=changed):
        run_study(study, out)
    assert [p for p in sorted(out.rglob("*")) if p.name != "driver.lock"] == before  # the lock's (empty) file stays
    # a job refuses a stored dataset that is not the one its dataset job recorded
    monkeypatch.setenv("SB3_PNF_SCRATCH", str(tmp_path / "scratch"))
    job = {"kind": "train", "name": "x", "dataset_key": key}
    with pytest.raises(JobFailed, match=r"not the .* its dataset job recorded"):
        stage_dataset(job, folder.storage, {**record, "fingerprint": "1" * 64})


# ---------------------------------------------------------------------------------------------------- inputs made again
def _job(out: Path, kind: str, name: str, **fields: Any) -> dict[str, Any]:
    """A study job as the driver builds it (``job_base`` in sb3_pnf/study/runner.py)."""
    return {"kind": kind, "name": name, "storage": str(out), "dataset_key": "datasets/maze", "state_key": f"state/{name}.json",
            "log_key": f"logs/{name}.log", "progress_key": f"state/{name}.progress.json", "max_attempts": 1,
            **fields}  # fmt: skip


def test_a_dataset_made_again_differently_is_refused_unless_accepted(tmp_path: Path, maze_npz: Path, monkeypatch) -> None:
    from sb3_pnf.study.job import JobFailed, dataset_job

    monkeypatch.setenv("SB3_PNF_SCRATCH", str(tmp_path / "scratch"))
    data, out = tmp_path / "maze.npz", tmp_path / "out"
    shutil.copy(maze_npz, data)
    job = _job(out, "dataset", "dataset-maze", hyperparams={"dataset": str(data)})
    first = dataset_job(job)
    store = Storage(out)
    made_on = store.read_json(job["state_key"])["made_on"]
    # A new machine: the stored copy (not committed) is gone and the same recipe is made again.
    shutil.rmtree(out / "datasets")
    assert dataset_job(job)["fingerprint"] == first["fingerprint"]  # the same data: taken, its first provenance kept
    assert store.read_json(job["state_key"])["made_on"] == made_on
    shutil.rmtree(out / "datasets")
    # the first copy came from another machine (a state record as the study's first call left it, without made_on)
    state = store.read_json(job["state_key"])
    del state["made_on"], state["made_at"]
    store.write_json(job["state_key"], {**state, "host": "first-machine"})
    arrays = dict(np.load(maze_npz))
    arrays["rewards"] = arrays["rewards"] + 1.0  # made again, it came out otherwise
    np.savez(data, **arrays)
    with pytest.raises(JobFailed, match=r"made again on .* the dataset has fingerprint \w{16}…, not \w{16}… as when it was "
                       r"first made .* --accept-new-inputs") as refused:  # fmt: skip
        dataset_job(job)
    assert first["fingerprint"][:16] in refused.value.cause and str(out / "datasets" / "maze") in refused.value.cause
    assert "(on first-machine, " in refused.value.cause
    assert not store.is_file("datasets/maze/record.json")  # nothing stored, nothing trains on it
    state = store.read_json(job["state_key"])
    assert state["status"] == "failed" and state["fingerprint"] == first["fingerprint"]  # the first copy is still known
    assert state["made_on"] == "first-machine" and state["host"] == socket.gethostname()  # which machine refused
    accepted = dataset_job({**job, "accept_new_inputs": True})
    assert accepted["fingerprint"] != first["fingerprint"] and store.is_file("datasets/maze/record.json")
    state = store.read_json(job["state_key"])
    assert state["status"] == "done" and state["fingerprint"] == accepted["fingerprint"]
    assert [r["fingerprint"] for r in state["replaced"]] == [first["fingerprint"]]


def _fit_inputs(tmp_path: Path, maze_npz: Path, monkeypatch) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """A study folder with the maze dataset stored, and the fit job of its first run: (folder, dataset, fit job)."""
    from sb3_pnf.study.job import dataset_job

    monkeypatch.setenv("SB3_PNF_SCRATCH", str(tmp_path / "scratch"))
    out = tmp_path / "out"
    run = load_study(write(tmp_path / "s.yml", tasks={TASK: {"dataset": str(maze_npz)}})).runs[0]
    dataset = dataset_job(_job(out, "dataset", "dataset-maze", hyperparams=run.hyperparams))
    job = _job(out, "fit", "fit-maze", task=TASK, algo=run.algo, seed=run.seed, hyperparams=run.hyperparams, threads=1,
               device="cpu", dynamics_key="dynamics/maze.pt")  # fmt: skip
    return out, dataset, job


@pytest.mark.slow
def test_a_dynamics_fit_made_again_is_compared_with_the_first(tmp_path: Path, maze_npz: Path, monkeypatch) -> None:
    from sb3_pnf import EnsembleDynamics
    from sb3_pnf.study.job import JobFailed, fit_job

    out, dataset, job = _fit_inputs(tmp_path, maze_npz, monkeypatch)
    store = Storage(out)
    fit_job(job, dataset)
    first = store.read_json(job["state_key"])["fingerprint"]
    assert first == EnsembleDynamics.load(out / "dynamics" / "maze.pt").fingerprint()  # the weights, not the file's bytes
    # the epochs the fit ran, for `check-estimate` (at most the cap the run's settings give)
    epochs = store.read_json(job["state_key"])["epochs"]
    assert 1 <= epochs <= int(job["hyperparams"].get("dynamics_max_epochs") or 10**6)
    # what another machine's fit of the same seed would record: other numbers
    store.write_json(job["state_key"], {**store.read_json(job["state_key"]), "fingerprint": "0" * 64})
    (out / "dynamics" / "maze.pt").unlink()
    with pytest.raises(JobFailed, match=r"the dynamics model has fingerprint \w{16}…, not 0{16}…"):
        fit_job(job, dataset)
    assert not (out / "dynamics" / "maze.pt").exists()
    fit_job({**job, "accept_new_inputs": True}, dataset)
    state = store.read_json(job["state_key"])
    # the same seed fitted again on this machine: the same model as the first fit
    assert state["fingerprint"] == first and [r["fingerprint"] for r in state["replaced"]] == ["0" * 64]


@pytest.mark.slow
def test_a_fit_cut_off_continues_from_its_last_epoch_to_the_same_model(tmp_path: Path, maze_npz: Path, monkeypatch) -> None:
    import torch as th

    from sb3_pnf.dynamics.trainer import DynamicsTrainer
    from sb3_pnf.study import worker
    from sb3_pnf.study.job import fit_checkpoint_key, fit_job

    out, dataset, job = _fit_inputs(tmp_path, maze_npz, monkeypatch)
    store = Storage(out)
    fit_job(job, dataset)  # uninterrupted: the model a cut-off fit must end with
    whole = store.read_json(job["state_key"])
    assert whole["epochs"] == 2 and whole["resumed_from_epoch"] == 0
    (out / "dynamics" / "maze.pt").unlink()  # another sitting, the fit not stored: made again, compared with the first
    # An attempt cut off during its second epoch, as the fit worker runs it (one thread, like the job's worker):
    # its first epoch's checkpoint is what its job uploaded.
    cut = tmp_path / "cut"

    def cut_off(self: DynamicsTrainer, epoch: int, *_: Any) -> None:
        if epoch == 2:
            raise KeyboardInterrupt

    threads = th.get_num_threads()
    with monkeypatch.context() as patch:
        patch.setattr(DynamicsTrainer, "log_epoch", cut_off)
        th.set_num_threads(1)
        try:
            with pytest.raises(KeyboardInterrupt):
                worker.fit_dynamics({**job, "output": str(cut / "fit.pt"), "checkpoint": str(cut / "checkpoint.pt")})
        finally:
            th.set_num_threads(threads)
    store.put_file(cut / "checkpoint.pt", fit_checkpoint_key(job))
    store.write_json(job["state_key"], {**whole, "status": "running"})  # as the lost attempt left it
    fit_job(job, dataset)  # refused if the model differed from the first fit's (check_made_again)
    state = store.read_json(job["state_key"])
    assert state["status"] == "done" and state["fingerprint"] == whole["fingerprint"]
    assert state["resumed_from_epoch"] == 1 and state["attempts"] == 2 and state["epochs"] == 2
    assert "Continuing the fit from the checkpoint" in store.read_text(job["log_key"])
    assert not store.is_file(fit_checkpoint_key(job))  # the fit is stored: its checkpoint is gone
