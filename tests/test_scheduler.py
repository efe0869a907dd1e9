"""The study scheduler's state machine, driven by a stand-in job backend (no Ray): runs submitted after the jobs they
need, polled to done, failed or skipped for a failed fit, the tuning stage advanced when its runs finish, and a call
with nothing to do."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.job import JobFailed
from sb3_pnf.study.scheduler import Phase, RunFilter, RunState, StudyScheduler
from sb3_pnf.study.spec import RunSpec, load_study

TASK = "pointmaze-umaze-v0"
STUDY = {
    "name": "scheduled",
    "tasks": {TASK: {"dataset_steps": 2000}},
    "variants": {"COMBO": None, "PnF-Qgrad": {"hyperparams": {"delta_max": 0.01}}},
    "seeds": [0, 1],
    "budget": {"n_timesteps": 200, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 100},
}
# A 2-point grid tuned on seed 0, the choice evaluated on seeds 0 and 1 (its seed 0 is the tuning run itself).
TUNED = {
    **STUDY,
    "tuning": {"maze": {"tasks": [TASK], "transfer_to": [TASK], "seeds": [0],
                        "variants": {"PnF-Qgrad": {"grid": {"delta_max": [0.01, 0.1]}}}}},
    "variants": {"COMBO": None, "PnF-Qgrad": {"selected": "PnF-Qgrad"}},
}  # fmt: skip


class FakeJobs:
    """
    Jobs that end when the test says, and end as :func:`sb3_pnf.study.job.run_job` would: a train job that succeeds
    records its run as done with its final values, a job named in ``failing`` raises :class:`JobFailed`, and a job
    whose dependency failed raises that failure without running (as Ray does).
    """

    def __init__(self, folder: StudyFolder) -> None:
        self.storage = folder.storage
        self.jobs: dict[str, dict[str, Any]] = {}
        self.after: dict[str, tuple[Any, ...]] = {}
        self.ready: list[str] = []  # handles allowed to end, in the order they end
        self.failing: set[str] = set()  # job names that fail
        self.silent: set[str] = set()  # train jobs that end without their final evaluation
        self.finals: dict[str, dict[str, Any]] = {}  # state key -> the final values its train job records
        self.idle = 0  # waits in a row that ended nothing

    def submit(self, job: dict[str, Any], *after: Any) -> str:
        handle = f"{job['kind']}:{job['name']}"
        assert handle not in self.jobs, f"{handle} submitted twice"
        self.jobs[handle], self.after[handle] = job, after
        return handle

    def wait(self, handles: list[str], timeout: float) -> tuple[list[str], list[str]]:
        ended = next((h for h in self.ready if h in handles), None)
        if ended is None:
            self.idle += 1
            assert self.idle < 5, f"polled with nothing left to end: {handles}"  # a scheduler that waits forever
            return [], list(handles)
        self.idle = 0
        self.ready.remove(ended)
        return [ended], [h for h in handles if h != ended]

    def result(self, handle: str) -> Any:
        for dependency in self.after[handle]:
            if isinstance(dependency, str) and self.jobs[dependency]["name"] in self.failing:
                job = self.jobs[dependency]
                raise JobFailed(job["kind"], job["name"], "RuntimeError: no data")
        job = self.jobs[handle]
        if job["name"] in self.failing:
            raise JobFailed(job["kind"], job["name"], "ValueError: diverged")
        if job["kind"] == "train" and job["name"] not in self.silent:
            final = self.finals.get(job["state_key"], {"dataset_q": 1.0, "q_bounds": [-10.0, 10.0], "score": 5.0})
            self.storage.write_json(job["state_key"], {**self.storage.read_json(job["state_key"]), "status": "done",
                                                       "final": final})  # fmt: skip
            self.storage.write_text(f"{job['log_folder_key']}/{job['run_folder']}/final_evaluation.json", "{}")
        return {"kind": job["kind"]}

    def train_handle(self, folder: StudyFolder, run: RunSpec) -> str:
        return f"train:{folder.state_key(run)[len('state/') : -len('.json')]}"

    def of_kind(self, kind: str) -> list[dict[str, Any]]:
        return [job for job in self.jobs.values() if job["kind"] == kind]


def make_folder(tmp_path: Path, spec: dict) -> StudyFolder:
    path = tmp_path / "study.yml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    folder = StudyFolder(tmp_path / "out", load_study(path))
    folder.prepare()
    return folder


def scheduler_for(folder: StudyFolder, **kwargs: Any) -> tuple[StudyScheduler, FakeJobs, list[int]]:
    renewals: list[int] = []
    scheduler = StudyScheduler(folder, renew=lambda: renewals.append(1), poll_s=0.0, **kwargs)
    jobs = FakeJobs(folder)
    scheduler.jobs = jobs
    return scheduler, jobs, renewals


def drain(scheduler: StudyScheduler, polls: int = 20) -> None:
    """Poll until no job is in flight (a bounded number of times: a scheduler that never gets there fails)."""
    for _ in range(polls):
        if scheduler.phase is not Phase.RUNNING:
            break
        scheduler.poll()
    assert scheduler.phase is Phase.READY


def test_runs_are_submitted_after_their_inputs_and_end_done_failed_or_skipped(tmp_path: Path, capsys) -> None:
    folder = make_folder(tmp_path, STUDY)
    scheduler, jobs, renewals = scheduler_for(folder)
    assert scheduler.phase is Phase.NEW
    todo = scheduler.start()
    assert scheduler.phase is Phase.READY and "4 runs, 0 finished before, 4 to run." in capsys.readouterr().out
    # seed by seed: every variant of seed 0 first, a paired comparison from the start
    assert [(r.seed, r.variant) for r in todo] == [(0, "COMBO"), (0, "PnF-Qgrad"), (1, "COMBO"), (1, "PnF-Qgrad")]
    for run in todo:
        scheduler.submit(run)
    assert scheduler.phase is Phase.RUNNING and set(scheduler.states.values()) == {RunState.SUBMITTED}
    # one dataset job, one fit per seed (shared by its variants), one train job per run after both
    (dataset,), fits = jobs.of_kind("dataset"), jobs.of_kind("fit")
    assert sorted(f["seed"] for f in fits) == [0, 1] and len(jobs.of_kind("train")) == 4
    for run in todo:
        handle = jobs.train_handle(folder, run)
        assert jobs.after[handle] == (f"dataset:{dataset['name']}", f"fit:fit-{run.dynamics_key}")
        assert folder.read_state(run)["status"] == "pending" and folder.read_state(run)["definition"]

    assert scheduler.poll() == [] and scheduler.phase is Phase.RUNNING  # nothing ended yet; the lock is renewed
    assert len(renewals) == 1
    seed1_fit = next(f["name"] for f in fits if f["seed"] == 1)
    jobs.failing |= {jobs.jobs[jobs.train_handle(folder, todo[1])]["name"], seed1_fit}
    for run in (todo[1], todo[0], todo[3], todo[2]):  # not in the order of submission
        jobs.ready.append(jobs.train_handle(folder, run))
    assert scheduler.poll() == [todo[1]] and scheduler.states[todo[1].run_id] is RunState.FAILED
    assert scheduler.poll() == [todo[0]] and scheduler.states[todo[0].run_id] is RunState.DONE
    scheduler.poll()
    assert scheduler.phase is Phase.RUNNING
    with pytest.raises(RuntimeError, match="RUNNING"):
        scheduler.finish()  # not while a job is in flight
    scheduler.poll()
    assert scheduler.phase is Phase.READY and len(renewals) == 5
    for run in todo[2:]:  # not run: their fit failed; recorded as skipped with the fit's cause
        assert scheduler.states[run.run_id] is RunState.DEPENDENCY_FAILED
        state = folder.read_state(run)
        assert state["status"] == "skipped" and state["error"] == f"skipped: fit failed ({seed1_fit}): RuntimeError: no data"
    out = capsys.readouterr().out
    assert f"done: {todo[0].name}" in out and f"FAILED: {todo[1].name} (ValueError: diverged)" in out

    outcome = scheduler.finish()
    assert scheduler.phase is Phase.FINISHED
    ids = [r.run_id for r in todo]
    assert outcome == {"done": [ids[0]], "failed": [ids[1]], "dependency_failed": [ids[3], ids[2]], "skipped": [],
                       "busy": [], "waiting": []}  # fmt: skip
    assert "Runs that did not finish" in capsys.readouterr().out
    with pytest.raises(RuntimeError, match="FINISHED"):
        scheduler.submit(todo[0])


def test_a_job_that_ends_without_its_final_evaluation_is_recorded_as_failed(tmp_path: Path) -> None:
    folder = make_folder(tmp_path, STUDY)
    scheduler, jobs, _ = scheduler_for(folder, wanted=RunFilter(variants=("COMBO",)))
    todo = scheduler.start()
    assert [r.variant for r in todo] == ["COMBO", "COMBO"]  # the filter's runs only
    handles = [jobs.train_handle(folder, run) for run in todo]
    jobs.silent.add(handles[0].split(":", 1)[1])
    jobs.ready += handles
    scheduler.run(jobs)  # submits the runs to do, then polls until none is in flight
    assert scheduler.phase is Phase.READY and len(jobs.of_kind("train")) == 2 and scheduler.progress is not None
    assert [scheduler.states[r.run_id] for r in todo] == [RunState.FAILED, RunState.DONE]
    assert folder.read_state(todo[0])["error"] == "its job ended without a final evaluation in the storage"
    assert folder.is_done(todo[1]) and not folder.is_done(todo[0])


def test_tuning_advances_when_its_last_run_ends_and_the_chosen_evaluation_runs_follow(tmp_path: Path, capsys) -> None:
    folder = make_folder(tmp_path, TUNED)
    scheduler, jobs, _ = scheduler_for(folder)
    todo = scheduler.start()
    assert "4 to run, 2 waiting for tuning." in capsys.readouterr().out
    assert [r.stage for r in todo] == ["tune", "tune", "evaluate", "evaluate"]  # tuning first: it unblocks the others
    tuning = todo[:2]
    # the lower admissible dataset Q is the offline rule's choice: delta_max=0.1
    for run, q in zip(tuning, (-1.0, -5.0)):
        jobs.finals[folder.state_key(run)] = {"dataset_q": q, "q_bounds": [-10.0, 10.0], "score": 1.0}
    for run in todo:
        scheduler.submit(run)
    jobs.ready.append(jobs.train_handle(folder, tuning[0]))
    scheduler.poll()
    assert folder.study.waiting and len(scheduler.states) == 4  # one tuning run left: no choice yet
    jobs.ready.append(jobs.train_handle(folder, tuning[1]))
    scheduler.poll()
    out = capsys.readouterr().out
    assert "Tuning group 'maze' chose 'delta_max=0.1' for 'PnF-Qgrad'" in out
    assert "1 evaluation runs of the chosen configurations submitted." in out
    assert not folder.study.waiting and json.loads((folder.root / "selection.json").read_text())["maze"]
    # seed 0 of the choice is the tuning run itself (not run twice); seed 1 runs with the chosen delta_max
    (added,) = [r for r in folder.study.runs if r.run_id in scheduler.states and r.run_id not in {t.run_id for t in todo}]
    assert (added.variant, added.seed, added.hyperparams["delta_max"]) == ("PnF-Qgrad", 1, 0.1)
    assert scheduler.states[added.run_id] is RunState.SUBMITTED
    assert jobs.jobs[jobs.train_handle(folder, added)]["hyperparams"]["delta_max"] == 0.1
    jobs.ready += [jobs.train_handle(folder, r) for r in (*todo[2:], added)]
    drain(scheduler)
    outcome = scheduler.finish()
    assert outcome["done"] == [r.run_id for r in (*todo, added)] and outcome["waiting"] == []


def test_a_call_with_nothing_left_finishes_at_once_and_refuses_steps_out_of_order(tmp_path: Path) -> None:
    folder = make_folder(tmp_path, STUDY)
    for run in folder.study.runs:  # every run finished by an earlier call
        folder.write_state(run, status="done")
        folder.storage.write_text(f"{folder.run_folder_key(run)}/final_evaluation.json", "{}")
    scheduler, jobs, _ = scheduler_for(folder)
    with pytest.raises(RuntimeError, match="NEW"):
        scheduler.poll()
    assert scheduler.start() == []
    assert set(scheduler.states.values()) == {RunState.SKIPPED}
    scheduler.run(jobs)  # nothing to submit: no job, still READY
    assert scheduler.phase is Phase.READY and not jobs.jobs
    with pytest.raises(RuntimeError, match="READY"):
        scheduler.start()
    outcome = scheduler.finish()
    assert outcome["skipped"] == [r.run_id for r in folder.study.runs] and outcome["done"] == []


class Machine(FakeJobs):
    """
    A machine with ``slots`` slots that runs the submitted jobs itself: at each wait it starts, in free slots, the jobs
    whose dependencies have ended, the one that became ready first first, as Ray does (ties in the order of
    submission), then ends the job that started first.
    """

    def __init__(self, folder: StudyFolder, slots: int = 1) -> None:
        super().__init__(folder)
        self.slots = slots
        self.ready_since: dict[str, int] = {}
        self.running: list[str] = []
        self.started: list[str] = []  # every job, in the order it started
        self.ended: list[str] = []

    def wait(self, handles: list[str], timeout: float) -> tuple[list[str], list[str]]:
        for handle, after in self.after.items():
            if handle not in self.ready_since and all(dep in self.ended for dep in after if isinstance(dep, str)):
                self.ready_since[handle] = len(self.ended)
        order = list(self.jobs)
        while len(self.running) < self.slots:
            waiting = [h for h in self.ready_since if h not in self.started]
            if not waiting:
                break
            job = min(waiting, key=lambda h: (self.ready_since[h], order.index(h)))
            self.running.append(job)
            self.started.append(job)
        assert self.running, f"polled with nothing left to run: {handles}"
        job = self.running.pop(0)
        self.ended.append(job)
        return ([job], [h for h in handles if h != job]) if job in handles else ([], list(handles))


class PacedMachine(Machine):
    """The same machine, saying how many jobs it runs at once and which have ended."""

    def capacity(self) -> int:
        return self.slots

    def finished(self, handles: list[str]) -> list[str]:
        return [h for h in handles if h in self.ended]


@pytest.mark.parametrize("slots", [1, 2])
@pytest.mark.parametrize("paced", [False, True])
def test_a_paced_backend_runs_the_jobs_in_the_schedulers_order(tmp_path: Path, capsys, paced: bool, slots: int) -> None:
    folder = make_folder(tmp_path, {**TUNED, "seeds": [0, 1, 2]})  # no dataset stored: a dataset job first
    scheduler = StudyScheduler(folder, poll_s=0.0)
    todo = scheduler.start()
    machine = (PacedMachine if paced else Machine)(folder, slots)
    scheduler.run(machine)
    outcome = scheduler.finish()
    chosen = [r for r in folder.study.runs if r.variant == "PnF-Qgrad" and r.same_as is None]
    assert sorted(outcome["done"]) == sorted(r.run_id for r in (*todo, *chosen))  # every run, the chosen ones' too
    assert len(machine.jobs) == len(set(machine.jobs)) == 1 + 3 + len(todo) + len(chosen)  # each job once
    fit_of_seed = {machine.jobs[h]["seed"]: h for h in machine.jobs if h.startswith("fit:")}
    first_tuning_run = machine.started.index(machine.train_handle(folder, todo[0]))
    # the fit no tuning run needs, beyond what the slots could run beside the tuning runs' own fit
    later_fit = machine.started.index(fit_of_seed[slots])
    if not paced:
        # submitted all at once, that fit (ready once the dataset was) started before the tuning runs, whose fit
        # ended a moment later: what the scheduler's order meant to prevent
        assert later_fit < first_tuning_run
        return
    assert first_tuning_run < later_fit
    if slots == 1:  # one job at a time: exactly the queue's order
        trains = [machine.jobs[h]["name"] for h in machine.started if h.startswith("train:")]
        assert trains == [folder.state_key(r)[len("state/") : -len(".json")] for r in scheduler._order([*todo, *chosen])]
        assert "2 evaluation runs of the chosen configurations queued (0 submitted now" in capsys.readouterr().out


def test_a_run_cut_off_after_a_checkpoint_comes_first(tmp_path: Path, capsys) -> None:
    """Seed 1's COMBO left a checkpoint in an earlier call: it is queued before seed 0's runs; a file that is not a
    checkpoint (a run cut off before its first) does not move a run."""
    folder = make_folder(tmp_path, STUDY)
    runs = {(r.seed, r.variant): r for r in folder.study.runs}
    folder.storage.write_bytes(f"{folder.log_folder_key(runs[1, 'COMBO'])}/combo/{TASK}_1/rl_model_100_steps.zip", b"zip")
    folder.storage.write_bytes(f"{folder.log_folder_key(runs[1, 'PnF-Qgrad'])}/combo_pnf/{TASK}_1/0.monitor.csv", b"")
    assert folder.has_checkpoint(runs[1, "COMBO"]) and not folder.has_checkpoint(runs[1, "PnF-Qgrad"])
    scheduler, _, _ = scheduler_for(folder)
    todo = scheduler.start()
    assert [(r.seed, r.variant) for r in todo] == [(1, "COMBO"), (0, "COMBO"), (0, "PnF-Qgrad"), (1, "PnF-Qgrad")]


def test_a_progress_record_the_storage_fails_to_read_costs_a_line_not_the_study(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    folder = make_folder(tmp_path, STUDY)
    scheduler, jobs, _ = scheduler_for(folder, wanted=RunFilter(variants=("COMBO",)))
    todo = scheduler.start()
    real, calls = folder.progress, []

    def flaky(run: RunSpec) -> Any:  # the first read fails as an object store's network error does
        calls.append(run.run_id)
        if len(calls) == 1:
            raise OSError("AWS Error NETWORK_CONNECTION during GetObject operation: connection reset")
        return real(run)

    monkeypatch.setattr(folder, "progress", flaky)
    jobs.ready += [jobs.train_handle(folder, run) for run in todo]
    scheduler.run(jobs)
    assert [scheduler.states[r.run_id] for r in todo] == [RunState.DONE, RunState.DONE] and calls
    assert "progress records could not be read this time (AWS Error NETWORK_CONNECTION" in capsys.readouterr().out
