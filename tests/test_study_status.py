"""``python -m sb3_pnf.study status``: runs, input jobs, tuning progress and pace, read from a study folder's files; and
the dataset names of folders made by earlier versions."""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import pytest
import yaml
from test_study import TWO_STAGES

from sb3_pnf.study.folder import DATASET_KEYS_BEFORE_EXPERTS, StudyFolder, open_folder, recipe_dataset_key
from sb3_pnf.study.spec import load_study
from sb3_pnf.study.status import status_lines

pytest.importorskip("ray")


def finish(folder: StudyFolder, run, minutes: float, score: float, dataset_q: float) -> None:
    """A run as its job leaves it when it finishes: the done state with its final values, the final evaluation."""
    final = {"score": score, "dataset_q": dataset_q, "timesteps": folder.study.budget.n_timesteps}
    folder.write_state(run, status="done", attempts=1, started=1000.0, finished=1000.0 + 60.0 * minutes, final=final)
    folder.storage.write_text(f"{folder.run_folder_key(run)}/final_evaluation.json", "{}")


def running_input(folder: StudyFolder, state_key: str, beat_age_s: float) -> None:
    now = time.time()
    folder.storage.write_json(state_key, {"status": "running", "started": now - 600, "host": "node-a"})
    beat = {"beat": now - beat_age_s, "beat_every": 10.0, "kind": "fit"}
    folder.storage.write_json(state_key.removesuffix(".json") + ".progress.json", beat)


def test_status_shows_inputs_tuning_pace_and_the_finished_runs(tmp_path: Path) -> None:
    study_file = tmp_path / "s.yml"
    study_file.write_text(yaml.safe_dump(TWO_STAGES, sort_keys=False))
    out = tmp_path / "out"
    folder = StudyFolder(out, load_study(study_file))
    folder.prepare()
    steps = folder.study.budget.n_timesteps
    combo = [r for r in folder.study.runs if r.variant == "COMBO"]
    tuning = [r for r in folder.study.runs if r.stage == "tune"]
    finish(folder, combo[0], 8.0, 55.0, -4.3312)
    finish(folder, tuning[0], 40.0, 61.25, 1234.5)
    now = time.time()
    folder.write_state(combo[1], status="running", attempts=1, started=now - 60, host="node-b")
    folder.storage.write_json(folder.progress_key(combo[1]), {"num_timesteps": steps // 2, "total_timesteps": steps,
                                                              "time": now, "beat": now, "beat_every": 10.0})  # fmt: skip
    folder.storage.write_json(folder.dataset_state_key(combo[0]), {"status": "done"})
    running_input(folder, folder.fit_state_key(combo[0]), beat_age_s=3)
    running_input(folder, folder.fit_state_key(combo[1]), beat_age_s=3600)  # its machine died an hour ago

    lines = status_lines(open_folder(out))
    assert lines[0] == "1 pending, 1 running, 0 lost, 2 done, 0 failed, 0 skipped, 2 waiting for tuning"
    assert lines[1].startswith("driver: none running; `python -m sb3_pnf.study run STUDY.yml --out DIR` continues")
    assert lines[2] == "inputs: datasets: 1 of 1 made; dynamics fits: 0 of 2 made, 1 running, 1 lost"
    fit_lines = [line for line in lines if line.startswith("  dynamics fit")]
    assert [line.split(": ", 1)[1].split(",")[0] for line in fit_lines] == ["running for 10 min", "lost"]
    assert "no heartbeat for 1 h 00 min on node-a (a re-run starts it again)" in fit_lines[1]
    assert "tuning maze · PnF-Qgrad: 1 of 2 tuning runs done; 2 evaluation runs wait for its choice" in lines
    # 8 (COMBO) and 40 min (a PnF-Qgrad tuning run) finished; left: half of COMBO seed 1 at COMBO's 8 min, the other
    # tuning configuration at its base variant's 40, the 2 waiting for tuning at the median 24: 92 min, not 3.5 x 24
    pace = next(line for line in lines if line.startswith("pace:"))
    assert "2 runs finished in one attempt took 8.0–40.0 min (median 24.0)" in pace
    assert ("the 3.5 runs' worth of steps left (with the 2 waiting for tuning) are about 1.5 run-hours at the median "
            "of each run's task and variant (1.4 at the overall median)") in pace  # fmt: skip
    # the fits of seed 0 (running) and seed 1 (lost) are left, and no fit of the task has finished to price them
    assert pace.endswith("; the 2 dynamics fits left: 2 with no finished fit of its task to price it")
    assert any(line.startswith(f"running  {combo[1].name}: step {steps // 2}/{steps}") for line in lines)
    assert not any(line.startswith("done ") for line in lines)  # finished runs only with done=True

    done = [line for line in status_lines(open_folder(out), done=True) if line.startswith("done ")]
    assert done[0] == f"done     {tuning[0].name}: score 61.2, dataset Q 1,234, 40.0 min, finished 1970-01-01 00:56 UTC"
    assert done[1].startswith(f"done     {combo[0].name}: score 55.0, dataset Q -4.33, 8.0 min")

    # the choice recorded: named with its reason, and nothing waits any more
    record = {"chosen": "delta_max=0.01", "reason": "lowest average dataset Q-value", "made": "2026-12-24T05:00:00+0000"}
    (out / "selection.json").write_text(json.dumps({"maze": {"PnF-Qgrad": record}}))
    lines = status_lines(open_folder(out))
    assert lines[0].endswith("0 skipped, 0 waiting for tuning")
    assert ("tuning maze · PnF-Qgrad: 1 of 2 tuning runs done; chosen delta_max=0.01 (lowest average dataset Q-value; "
            "recorded 2026-12-24T05:00:00+0000)") in lines  # fmt: skip
    # PnF-Qgrad's seed 0 is the finished tuning run itself; its seed 1 joins the pending runs
    assert lines[0].startswith("2 pending, 1 running, 0 lost, 2 done")

    # seed 0's fit done in 30 min: it prices seed 1's, the one left (seed 0's runs need nothing more)
    folder.storage.write_json(folder.fit_state_key(combo[0]), {"status": "done", "started": 0.0, "finished": 1800.0})
    pace = next(line for line in status_lines(open_folder(out)) if line.startswith("pace:"))
    assert pace.endswith("; the 1 dynamics fit left about 0.5 h at its task's median fit")
    # with the running driver's slots: half of COMBO seed 1 at COMBO's 8 min, the other tuning configuration at its
    # base variant's 40, PnF-Qgrad seed 1 at the task's median 24, and the fit's 30 min, on 2 slots: 102 / 2 min
    from sb3_pnf.study.status import pace_lines

    (two_slots,) = pace_lines(open_folder(out), 0, slots=2)
    assert two_slots.endswith("; on the running driver's 2 slots, about 0.8 h")
    assert "slots" not in pace  # a driver that did not record them (or none running): run-hours only


def test_status_names_the_running_driver_and_what_it_has_queued_again(tmp_path: Path) -> None:
    import os
    import socket
    import subprocess
    import sys

    study_file = tmp_path / "s.yml"
    study_file.write_text(yaml.safe_dump(TWO_STAGES, sort_keys=False))
    out = tmp_path / "out"
    folder = StudyFolder(out, load_study(study_file))
    folder.prepare()
    combo = [r for r in folder.study.runs if r.variant == "COMBO"]
    running_input(folder, folder.fit_state_key(combo[1]), beat_age_s=3600)  # silent for an hour
    now = time.time()
    folder.write_state(combo[0], status="running", attempts=1, started=now - 7200, host="node-b")
    beat = {"num_timesteps": 50, "total_timesteps": 100, "time": now - 3000, "beat": now - 3000, "beat_every": 10.0}
    folder.storage.write_json(folder.progress_key(combo[0]), beat)
    # a driver of this host, alive (this process), started 10 minutes ago: after both went silent
    holder = {"host": socket.gethostname(), "pid": os.getpid(), "started": now - 600, "updated": now,
              "tasks": [], "variants": []}  # fmt: skip
    (out / "driver.json").write_text(json.dumps(holder))
    lines = status_lines(open_folder(out))
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(now - 600))
    assert lines[1] == f"driver: running on {socket.gethostname()} (pid {os.getpid()}) since {started}"
    fit = "no heartbeat for 1 h 00 min on node-a (the running driver has queued it again)"
    assert any(line.endswith(fit) for line in lines)
    run = "(its job died; the running driver has queued it again)"
    assert any(line.startswith(f"lost     {combo[0].name}: ") and line.endswith(run) for line in lines)
    # one that runs only other tasks leaves them out; one from before drivers recorded their scope is said as such
    (out / "driver.json").write_text(json.dumps({**holder, "tasks": ["pointmaze-large-v0"]}))
    lines = status_lines(open_folder(out))
    assert any(line.endswith("(the running driver leaves it out (its --tasks / --variants); a re-run starts it again)")
               for line in lines)  # fmt: skip
    (out / "driver.json").write_text(json.dumps({k: v for k, v in holder.items() if k not in ("tasks", "variants")}))
    lines = status_lines(open_folder(out))
    assert any(line.endswith("started after it went silent, queues it again unless its --tasks / --variants leave it "
                             "out)") for line in lines)  # fmt: skip
    # a driver that started before they went silent has not: a re-run is what starts them again
    (out / "driver.json").write_text(json.dumps({**holder, "started": now - 9000}))
    lines = status_lines(open_folder(out))
    assert any(line.endswith("(a re-run starts it again)") for line in lines)
    assert any(line.endswith("(its job died; a re-run continues it)") for line in lines)
    # a record left by a driver whose process is gone: no driver is running
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    (out / "driver.json").write_text(json.dumps({**holder, "pid": int(gone.stdout)}))
    assert status_lines(open_folder(out))[1].startswith("driver: none running")
    # one from another host counts while it renews its record, and not once it has stopped
    (out / "driver.json").write_text(json.dumps({**holder, "host": "elsewhere"}))
    assert status_lines(open_folder(out))[1].startswith("driver: running on elsewhere")
    (out / "driver.json").write_text(json.dumps({**holder, "host": "elsewhere", "updated": now - 3600}))
    assert status_lines(open_folder(out))[1].startswith("driver: none running")


def test_a_dataset_stored_under_the_name_before_the_expert_keys_is_found(tmp_path: Path) -> None:
    # study v2's folder named each recipe without dataset_expert / dataset_expert_sha256: its stored datasets (the
    # committed walker2d copy) must be found, or `reproduce --make-inputs` would make another copy
    study_file = tmp_path / "s.yml"
    study_file.write_text(yaml.safe_dump(TWO_STAGES, sort_keys=False))
    run = load_study(study_file).runs[0]
    older = recipe_dataset_key(run, DATASET_KEYS_BEFORE_EXPERTS)
    present = StudyFolder(tmp_path / "new", load_study(study_file)).dataset_key(run)
    assert older != present  # the names differ: the test means something
    folder = StudyFolder(tmp_path / "old", load_study(study_file))
    folder.storage.write_json(f"{older}/record.json", {"fingerprint": "abc"})
    assert folder.dataset_key(run) == older and folder.dataset_state_key(run) == f"state/dataset-{older.split('/')[1]}.json"
    # a folder that holds both, or a run that sets an expert, uses the present name
    both = StudyFolder(tmp_path / "old", load_study(study_file))
    both.storage.write_json(f"{present}/record.json", {"fingerprint": "def"})
    assert both.dataset_key(run) == present
    expert = dataclasses.replace(run, hyperparams={**run.hyperparams, "dataset_expert": "pen-v0.pickle"})
    assert StudyFolder(tmp_path / "old", load_study(study_file)).dataset_key(expert) != older
