"""Tuning stages: grids expanded into named configurations, the offline choice, transfer to the evaluation stage,
and every bad tuning entry refused before anything runs."""

from __future__ import annotations

import json
import math
import re
import time
from pathlib import Path

import pytest
import yaml
from stable_baselines3.common.logger import configure
from test_study import TASK, TWO_STAGES

from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.selection import choose, configuration_results, select, tuning_lines
from sb3_pnf.study.spec import StudyError, load_study

pytest.importorskip("ray")

def write(path: Path, study: dict) -> Path:
    path.write_text(yaml.safe_dump(study, sort_keys=False))
    return path


def test_grid_expands_into_named_configurations_and_waits_for_the_choice(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    tuning = [r for r in study.runs if r.stage == "tune"]
    assert [r.variant for r in tuning] == ["PnF-Qgrad [delta_max=0.01]", "PnF-Qgrad [delta_max=0.1]"]
    assert [r.hyperparams["delta_max"] for r in tuning] == [0.01, 0.1]
    assert {r.dynamics_key for r in tuning} == {r.dynamics_key for r in study.runs_of(TASK, "COMBO") if r.seed == 0}
    # PnF-Qgrad of the evaluation stage waits for the tuning group; COMBO does not
    assert [r.variant for r in study.runs if r.stage == "evaluate"] == ["COMBO", "COMBO"]
    assert [(w.variant, w.group) for w in study.waiting] == [("PnF-Qgrad", "maze")]
    chosen = load_study(tmp_path / "s.yml", selections={"maze": {"PnF-Qgrad": "delta_max=0.1"}})
    evaluated = chosen.runs_of(TASK, "PnF-Qgrad")
    assert [r.hyperparams["delta_max"] for r in evaluated] == [0.1, 0.1] and not chosen.waiting
    # seed 0 of the chosen configuration is the tuning run itself: not run twice
    assert evaluated[0].same_as == tuning[1].run_id and evaluated[1].same_as is None
    assert chosen.fingerprint == study.fingerprint  # a choice does not change what the folder holds


def _values(qs: dict[str, list[float]], scores: dict[str, list[float]], study) -> dict:
    values = {}
    for run in study.runs:
        if run.stage == "tune":
            i = run.seed
            values[run.run_id] = (qs[run.config][i], (-10.0, 10.0), scores[run.config][i])
    return values


def test_tuning_table_before_the_choice_shows_only_the_finished_runs(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    first = next(r for r in study.runs if r.stage == "tune")
    text = "\n".join(tuning_lines(study, {}, {first.run_id}, {first.run_id: (-4.5, (-10.0, 10.0), 22.0)}))
    assert "No choice yet" in text and "1 of 2 tuning runs finished" in text
    assert f"| delta_max=0.01 | {TASK}: -4.50 | {TASK}: 22.0 | yes |" in text  # three significant digits
    # the unfinished configuration is neither listed nor called inadmissible, and nothing is marked chosen
    assert "delta_max=0.1 |" not in text and "no finite" not in text and "chosen" not in text.replace("No choice", "")
    assert "finished so far" not in "\n".join(tuning_lines(study, {}, set(), {}))
    # dataset Q-values that the choice tells apart print apart (255.09 and 255.13 once read "255" and "255")
    both = {run.run_id: (q, (-1e3, 1e3), 20.0) for run, q in zip([r for r in study.runs if r.stage == "tune"],
                                                                   (255.09, 255.13), strict=True)}  # fmt: skip
    text = "\n".join(tuning_lines(study, {}, set(both), both))
    assert f"| delta_max=0.01 | {TASK}: 255.09 |" in text and f"| delta_max=0.1 | {TASK}: 255.13 |" in text
    # ... with the same decimals throughout: 253.40 beside 253.45, not 253.4
    both = {run_id: (q, bounds, score) for (run_id, (_, bounds, score)), q in zip(both.items(), (253.4, 253.45), strict=True)}
    text = "\n".join(tuning_lines(study, {}, set(both), both))
    assert f"| delta_max=0.01 | {TASK}: 253.40 |" in text and f"| delta_max=0.1 | {TASK}: 253.45 |" in text


def test_recorded_tuning_tables_share_their_decimals(tmp_path: Path) -> None:
    """PnF-Rand's table (268.76, 242.50: apart at 0 decimals) prints with the 2 decimals PnF-Qgrad's needs."""
    from dataclasses import asdict

    spec = {**TWO_STAGES, "tuning": {"maze": {**TWO_STAGES["tuning"]["maze"], "variants": {
        "PnF-Qgrad": {"grid": {"delta_max": [0.01, 0.1]}}, "PnF-Rand": {"grid": {"delta_max": [0.1, 0.5]}}}}},
        "variants": {"COMBO": None, "PnF-Qgrad": {"selected": "PnF-Qgrad"}, "PnF-Rand": {"selected": "PnF-Rand"}}}  # fmt: skip
    study = load_study(write(tmp_path / "s.yml", spec))
    qs = {"PnF-Qgrad": (255.09, 255.13), "PnF-Rand": (268.76, 242.5)}
    records = {"maze": {}}
    for variant, values in qs.items():
        runs = study.tuning_runs("maze", variant)
        given = {run.run_id: (q, (-1e3, 1e3), 20.0) for run, q in zip(runs, values, strict=True)}
        records["maze"][variant] = json.loads(json.dumps(asdict(select(study, "maze", variant, given))))
    text = "\n".join(tuning_lines(study, records, {r.storage_id for r in study.runs if r.stage == "tune"}))
    assert f"| delta_max=0.5 **← chosen** | {TASK}: 242.50 |" in text
    assert f"| delta_max=0.1 (oracle) | {TASK}: 268.76 |" in text
    assert f"{TASK}: 255.09 |" in text and f"{TASK}: 255.13 |" in text


def test_tuning_section_quotes_the_paper_and_sets_the_baseline_beside_the_table(tmp_path: Path) -> None:
    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    first = next(r for r in study.runs if r.stage == "tune")
    finished = {first.run_id: (-4.5, (-10.0, 10.0), 22.0)}
    text = "\n".join(tuning_lines(study, {}, {first.run_id}, finished, "COMBO", {TASK: {0: -3.0, 1: -5.0}}))
    # the rule is named as this project's reading, in the paper's own words, once per group
    assert text.count('"according to the offline tuning guidelines from" COMBO and Kumar et al. (2021)') == 1
    assert '"advocates for lower average dataset Q-values' in text and "this project's reading" in text
    assert "judged on the evaluation seeds only" in text
    # and on the tuning task's fresh seeds the choice still carries its selection (2 configurations tried there)
    carried = f"Even on the evaluation seeds of {TASK} the configuration taken is the one, among those tried (2 for PnF-Qgrad)"
    assert carried in text and "with the lowest dataset Q on the same task, while COMBO was not tuned" in text
    # a tuning task without evaluation runs (not among those it transfers to) has no fresh seeds to carry it to
    import dataclasses

    from sb3_pnf.study.selection import offline_rule_lines

    (group,) = study.tuning.values()
    elsewhere = " ".join(offline_rule_lines(dataclasses.replace(group, transfer_to=("pointmaze-large-v0",))))
    assert "Even on the evaluation seeds" not in elsewhere and "judged on the evaluation seeds only." in elsewhere
    # COMBO's level on the tuning task from its evaluation seeds, said not to be a pair
    level = f"COMBO on {TASK}, beside it: final average dataset Q-value -4.00 ± 1.00 s.e. over its evaluation seeds 0, 1"
    assert level in text
    assert "not a paired comparison" in text
    waiting = "\n".join(tuning_lines(study, {}, {first.run_id}, finished, "COMBO", {}))
    assert f"COMBO on {TASK}, beside it: no evaluation run finished yet." in waiting


def test_progress_line_counts_the_runs_waiting_for_tuning_in_its_eta(tmp_path: Path) -> None:
    from sb3_pnf.study.progress import ProgressLine

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    tracker = ProgressLine(StudyFolder(tmp_path / "out", study), study.runs, rate=10.0)
    steps = study.budget.n_timesteps
    # 2 tuning runs + 2 COMBO runs to run, and PnF-Qgrad's 2 seeds waiting: 6 runs of `steps` at 10 steps/s
    assert tracker.remaining_steps() == 6 * steps
    line = tracker.line()
    assert "4 left (+ 2 waiting for tuning)" in line and f"ETA {6 * steps // 10 // 60}m{6 * steps // 10 % 60:02d}s" in line
    assert "(1 at a time, inputs not counted)" in line


def test_progress_line_eta_runs_one_runs_rate_in_every_busy_slot(tmp_path: Path) -> None:
    from sb3_pnf.study.progress import ProgressLine, duration_text

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    folder = StudyFolder(tmp_path / "out", study)
    steps = study.budget.n_timesteps
    run = study.runs[0]
    now = time.time()
    folder.write_state(run, status="running", started=now, attempts=1)
    folder.storage.write_json(folder.progress_key(run), {"num_timesteps": 0, "time": now, "beat": now, "beat_every": 10.0})
    folder.storage.write_json(folder.dataset_state_key(run), {"status": "running", "started": now})
    folder.storage.write_json(
        folder.dataset_state_key(run).removesuffix(".json") + ".progress.json", {"beat": now, "beat_every": 10.0}
    )
    # one run measured at 10 steps/s beside a dataset job: two slots busy, each worth a run at 10 steps/s
    tracker = ProgressLine(folder, study.runs, rate=10.0, rate_runs=1)
    eta = 6 * steps / 20
    assert f"ETA {duration_text(eta)} (2 at a time, inputs not counted)" in tracker.line()
    # two runs measured at 20 steps/s together: the same rate per run
    tracker = ProgressLine(folder, study.runs, rate=20.0, rate_runs=2)
    assert f"ETA {duration_text(eta)} (2 at a time" in tracker.line()


def test_progress_line_rate_spans_a_window_of_evaluations(tmp_path: Path) -> None:
    from sb3_pnf.study.progress import ProgressLine

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    folder = StudyFolder(tmp_path / "out", study)
    run = study.runs[0]
    tracker = ProgressLine(folder, [run], window_s=600.0)

    def progress_at(time_s: float, steps: int) -> None:
        folder.storage.write_json(folder.progress_key(run), {"num_timesteps": steps, "time": time_s})
        tracker.sample([run])

    # 100 steps/s for 90 s, then a 60 s evaluation that writes nothing: 9 000 steps in 150 s, 60 steps/s with it
    time_s, steps, rates = 0.0, 0, []
    for _ in range(20):
        for _ in range(3):
            progress_at(time_s, steps)
            time_s, steps = time_s + 30.0, steps + 3_000
        progress_at(time_s, steps)  # the evaluation: the file's time stays where it was
        time_s += 60.0
        rates.append(tracker.rate)
    # between two samples the rate read 100 steps/s, then 3000/90 = 33 just after each evaluation; over ten minutes
    # it is the run's rate with its evaluations, within one evaluation's share of the window
    assert all(abs(rate - 60.0) < 60.0 * 60.0 / 600.0 for rate in rates[5:]), rates
    assert tracker.rate_runs == 1
    progress_at(time_s, 1_000)  # the run started again from an earlier checkpoint: its old samples are not used
    progress_at(time_s + 10.0, 2_000)
    assert tracker.rate == 100.0
    tracker.sample([])  # it finished: forgotten, the last rate kept for the line
    assert tracker.history == {} and tracker.rate == 100.0


def test_rate_estimate_prices_the_evaluations() -> None:
    from sb3_pnf.study.estimate import RateEstimate

    rate = RateEstimate(step_s=0.01, rollout_s=1.0, rollout_freq=1000, eval_step_s=0.001, horizon=300)
    assert math.isclose(rate.run_seconds(10_000), 10_000 * 0.01 + 10 * 1.0)  # no evaluations asked: none priced
    # an evaluation every 2 500 steps of 20 episodes: 4 x 20 x 300 steps at 1 ms
    assert math.isclose(rate.eval_seconds(10_000, 2_500, 20), 24.0)
    assert math.isclose(rate.run_seconds(10_000, 2_500, 20), 100.0 + 10.0 + 24.0)
    assert rate.eval_seconds(10_000, 0, 20) == 0.0  # eval_freq 0: evaluation off


def test_check_estimate_sets_the_measured_times_beside_the_estimate(tmp_path: Path) -> None:
    from sb3_pnf.study.estimate_check import check_estimate, check_table, save_estimate, timing_rows

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    folder = StudyFolder(tmp_path / "out", study)
    done, running, resumed = list({r.storage_id: r for r in study.runs}.values())[:3]  # three distinct runs
    steps = study.budget.n_timesteps
    estimate = {
        "n_timesteps": steps,
        "per_run_s": {r.run_id: 100.0 for r in study.runs},
        "per_run_rollout_s": {r.run_id: 6.0 for r in study.runs},
        "fit_s": {r.dynamics_key: 50.0 for r in study.runs},
        "load": {"load1": 0.3, "busy": False},
    }
    estimate["fit_epochs"] = {r.dynamics_key: 30 for r in study.runs}
    path = save_estimate(tmp_path / "estimate.json", estimate, study.name, steps)
    # the fit stopped early after 15 of its 30 priced epochs: compared with half its price
    state = {"status": "done", "started": 0.0, "finished": 30.0, "epochs": 15}
    folder.storage.write_json(folder.fit_state_key(done), state)
    folder.write_state(done, status="done", started=1000.0, finished=1080.0, attempts=1)  # 80 s against 100: -20 %
    folder.write_state(running, status="running", started=1000.0, attempts=1)
    # half the budget in 40 s: the estimate's rate (steps / 100 s) against steps / 80 s measured
    folder.storage.write_json(folder.progress_key(running), {"num_timesteps": steps // 2, "time": 1040.0})
    folder.write_state(resumed, status="done", started=5000.0, finished=5010.0, attempts=2)
    # the finished run's rollouts, as SB3's logger writes them at each one: 3 s, then 12 s, then 33 s
    logger = configure(str(folder.log_folder(done) / "tb" / done.task / "COMBO_1"), ["tensorboard"])
    for step, seconds in enumerate((3.0, 12.0, 33.0), start=1):
        logger.record("rollout/time_s", seconds)
        logger.dump(step * 1000)
    logger.close()
    rows = {(row.kind, row.key): row for row in timing_rows(folder, json.loads(path.read_text()))}
    assert rows["run", done.run_id].measured_rollout_s == pytest.approx(48.0)
    assert rows["run", done.run_id].estimated_rollout_s == 6.0
    assert rows["run", resumed.run_id].measured_rollout_s is None  # not compared: two attempts
    assert math.isclose(rows["fit", done.dynamics_key].error, 30.0 / 25.0 - 1.0)
    assert rows["fit", done.dynamics_key].epochs == "15 / 30"
    assert math.isclose(rows["run", done.run_id].error, -0.2)
    assert math.isclose(rows["run", running.run_id].measured_rate, steps / 80.0)
    assert math.isclose(rows["run", running.run_id].error, 80.0 / 100.0 - 1.0)
    assert rows["run", resumed.run_id].error is None  # its state's start is its last attempt's: not compared
    table = check_table(list(rows.values()), estimate)
    assert "not compared (2 attempts)" in table and "on a quiet machine" in table
    assert "* runs: median error -20% over 2 compared (range -20% to -20%)" in table
    # summed: the fit's 30 s against its 25 s price, the finished run's 80 s against 100 (the running one is left out)
    assert (
        "* in total, the compared finished jobs' wall times summed against their prices summed: fits 0.0 h against "
        "0.0 h priced (+20%, 1); runs 0.0 h against 0.0 h priced (-20%, 1); together 0.0 h against 0.0 h priced (-12%, 2)."
    ) in table
    assert "| 0.1 / 0.8 | -20% |" in table  # of which rollouts: 6 s priced, 48 s measured
    assert "* rollouts: 0.8 min measured over 1 finished run; the estimate priced those of 1 of them at 0.1 min" in table
    assert "the largest share of a run's wall time: 60% (0.8 of 1.3 min" in table
    with pytest.raises(FileNotFoundError, match="--dry-run --save-estimate"):
        check_estimate(tmp_path / "out", tmp_path / "missing.json")
    folder.prepare()  # the folder's record, as `run` writes it
    assert "| run |" in check_estimate(tmp_path / "out", path)
    other = save_estimate(tmp_path / "other.json", estimate, "another-study", steps)
    with pytest.raises(ConfigurationError, match="an estimate of the study 'another-study'"):
        check_estimate(tmp_path / "out", other)


def test_check_estimate_names_the_cpu_each_job_ran_on_where_it_is_not_the_estimates(tmp_path: Path) -> None:
    from sb3_pnf.data.card import cpu_description
    from sb3_pnf.study.estimate_check import check_table, machine_label, save_estimate, timing_rows

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    folder = StudyFolder(tmp_path / "out", study)
    first, second, third = list({r.storage_id: r for r in study.runs}.values())[:3]
    steps = study.budget.n_timesteps
    estimate = {"n_timesteps": steps, "per_run_s": {r.run_id: 100.0 for r in study.runs}}
    saved = json.loads(save_estimate(tmp_path / "estimate.json", estimate, study.name, steps).read_text())
    assert saved["machine"] == cpu_description()  # the CPU the prices were measured on
    here = machine_label(saved["machine"])
    assert here.startswith(f"{saved['machine']['cpu']}, {saved['machine']['cores']} cores, ")
    faster = {"cpu": "Another CPU", "cores": 2, "native_bf16": True, "avx2": True}
    folder.write_state(first, status="done", started=0.0, finished=120.0, machine=saved["machine"])  # +20 %
    folder.write_state(second, status="done", started=0.0, finished=50.0, machine=faster)  # -50 %: the machine's speed
    folder.write_state(third, status="done", started=0.0, finished=90.0)  # a state from before jobs kept their CPU
    table = check_table(timing_rows(folder, saved), saved)
    assert "| -50% | Another CPU, 2 cores, native bf16 |" in table and f"| +20% | {here} |" in table
    assert "| -10% | — |" in table
    assert f"* The estimate was measured on {here}; the compared jobs ran on 3 CPUs (per CPU, the median error):" in table
    assert "  * Another CPU, 2 cores, native bf16: runs -50% over 1" in table
    assert "  * not recorded (jobs from before states kept their CPU): runs -10% over 1" in table
    # every job on the estimate's CPU: nothing to say, and no column where no job recorded one
    assert "per CPU" not in check_table([r for r in timing_rows(folder, saved) if r.machine == here], saved)
    assert " machine |" not in check_table([r for r in timing_rows(folder, saved) if not r.machine], saved)


def test_progress_line_names_the_dataset_and_fit_jobs_in_progress(tmp_path: Path) -> None:
    from sb3_pnf.study.progress import ProgressLine

    study = load_study(write(tmp_path / "s.yml", TWO_STAGES))
    folder = StudyFolder(tmp_path / "out", study)
    tracker = ProgressLine(folder, study.runs, rate=10.0)
    assert "inputs in progress" not in tracker.line()  # nothing started: nothing said
    seeds = sorted({r.seed for r in study.runs})
    first, second = (next(r for r in study.runs if r.seed == s) for s in seeds[:2])

    def running(state_key: str, beat_age_s: float) -> None:  # a job's state and heartbeat as the job writes them
        now = time.time()
        folder.storage.write_json(state_key, {"status": "running", "started": now - 3600})
        beat = {"beat": now - beat_age_s, "beat_every": 10.0, "kind": "fit"}
        folder.storage.write_json(state_key.removesuffix(".json") + ".progress.json", beat)

    running(folder.dataset_state_key(first), 5)
    running(folder.fit_state_key(first), 5)
    running(folder.fit_state_key(second), 5)
    assert tracker.line().endswith("| inputs in progress: 1 dataset, 2 dynamics fits")
    folder.storage.write_json(folder.fit_state_key(second), {"status": "done"})  # a finished fit is not counted
    folder.storage.write_json(folder.dataset_state_key(first), {"status": "done"})
    assert tracker.line().endswith("| inputs in progress: 1 dynamics fit")
    # A state left "running" by a driver or machine that died: its heartbeat stopped ten minutes ago, not counted
    running(folder.fit_state_key(second), 600)
    assert tracker.line().endswith("| inputs in progress: 1 dynamics fit")
    folder.storage.write_json(folder.fit_state_key(first), {"status": "running"})
    folder.storage.write_json(folder.fit_state_key(first).removesuffix(".json") + ".progress.json", {})  # never beat
    assert "inputs in progress" not in tracker.line()


def test_offline_rule_takes_the_lowest_admissible_dataset_q(tmp_path: Path) -> None:
    grid = {"delta_max": [0.001, 0.01, 0.1]}
    spec = {**TWO_STAGES, "tuning": {"maze": {**TWO_STAGES["tuning"]["maze"], "seeds": [0, 1], "variants": {
        "PnF-Qgrad": {"grid": grid}}}}}  # fmt: skip
    study = load_study(write(tmp_path / "s.yml", spec))
    qs = {"delta_max=0.001": [2.0, 3.0], "delta_max=0.01": [-1.0, 0.0], "delta_max=0.1": [-20.0, -30.0]}
    scores = {"delta_max=0.001": [90.0, 80.0], "delta_max=0.01": [10.0, 20.0], "delta_max=0.1": [0.0, 0.0]}
    selection = select(study, "maze", "PnF-Qgrad", _values(qs, scores, study))
    # 0.1 has the lowest Q but left the admissible range [-10, 10]: its critic collapsed
    assert selection.chosen == "delta_max=0.01" and "admissible" in selection.reason
    assert selection.oracle == "delta_max=0.001"  # the best online score: reported, not used
    table = {c.label: c for c in selection.table}
    assert not table["delta_max=0.1"].admissible and math.isclose(table["delta_max=0.01"].mean_q(TASK), -0.5)
    assert choose(selection.table, "oracle", (TASK,))[0] == "delta_max=0.001"
    # a configuration with a missing run is not admissible; with none admissible there is no offline choice
    partial = _values(qs, scores, study)
    partial.pop(next(r.run_id for r in study.runs if r.config == "delta_max=0.01" and r.seed == 1))
    assert select(study, "maze", "PnF-Qgrad", partial).chosen == "delta_max=0.001"
    with pytest.raises(StudyError, match="No configuration is admissible"):
        choose(configuration_results(study, study.tuning["maze"], "PnF-Qgrad", {}), "offline", (TASK,))


def test_score_table_says_which_runs_wait_for_tuning() -> None:
    import pandas as pd

    from sb3_pnf.study.report import score_table

    frame = pd.DataFrame(
        {
            "task": ["a", "a", "b"],
            "variant": ["COMBO", "PnF-Qgrad", "COMBO"],
            "finished": [True, False, False],
            "final_score": [40.0, None, None],
        }
    )
    table = score_table(frame, waiting={("b", "PnF-Qgrad")})
    assert table.at["a", "COMBO"] == "40.0 (1)" and table.at["a", "PnF-Qgrad"] == "—" and table.at["b", "COMBO"] == "—"
    assert table.at["b", "PnF-Qgrad"] == "waits for tuning"  # planned, once the tuning group has chosen
    assert score_table(frame).at["b", "PnF-Qgrad"] == "n/a"  # without the waiting list: not planned on b
    # each task's row at three significant digits of its largest value: a maze's dataset Q near -4, whose variants
    # differ by tenths, beside walker2d's 250
    q = pd.DataFrame(
        {"task": ["u", "u", "u", "u", "w", "w"], "variant": ["COMBO", "COMBO", "PnF-Qgrad", "PnF-Qgrad", "COMBO", "COMBO"],
         "finished": True, "final_dataset_q": [-4.30, -4.10, -3.92, -3.94, 266.5, 253.6]}
    )  # fmt: skip
    table = score_table(q, key="final_dataset_q")
    assert table.at["u", "COMBO"] == "-4.20 ± 0.10 (2)" and table.at["u", "PnF-Qgrad"] == "-3.93 ± 0.01 (2)"
    assert table.at["w", "COMBO"] == "260.1 ± 6.5 (2)"  # at least one decimal


def test_a_choice_at_the_edge_of_a_grid_axis_is_said(tmp_path: Path) -> None:
    from sb3_pnf.study.selection import grid_edge_lines

    grid = {"delta_max": [0.001, 0.01, 0.1], "n_steps": [1, 4]}
    # tuning seed 5, which no evaluation run uses (a shared seed is refused before anything is measured)
    tuning = {**TWO_STAGES["tuning"]["maze"], "seeds": [5], "variants": {"PnF-Qgrad": {"grid": grid}}}
    spec = {**TWO_STAGES, "tuning": {"maze": tuning}}
    variant = load_study(write(tmp_path / "s.yml", spec)).tuning["maze"].variants["PnF-Qgrad"]
    line, two = grid_edge_lines(variant, "delta_max=0.1, n_steps=4")
    assert line.startswith("At the edge of the grid: delta_max=0.1 is the largest value tried (0.001, 0.01, 0.1)")
    # n_steps has two values: any choice is an end, said as such
    assert two.startswith("At the edge of a two-value axis: n_steps=4 is the largest of the two values tried (1, 4)")
    assert "smallest" in grid_edge_lines(variant, "delta_max=0.001, n_steps=1")[0]
    (inside,) = grid_edge_lines(variant, "delta_max=0.01, n_steps=4")
    assert inside.startswith("At the edge of a two-value axis: n_steps=4") and grid_edge_lines(variant, None) == []


def test_dry_run_times_the_waiting_evaluation_runs_with_the_slowest_configuration(tmp_path: Path, monkeypatch, capsys):
    from sb3_pnf.study import estimate
    from sb3_pnf.study.__main__ import main

    # A measurement that costs what PnF's Q-gradient steps cost: n_steps 4 is slower than n_steps 1 (no timing here).
    def fake_measure(run, threads, device="auto"):
        return estimate.RateEstimate(0.1 * (1 + run.hyperparams.get("n_steps", 0)), 0.0, 100)

    monkeypatch.setattr(estimate, "measure", fake_measure)
    grid = {"n_steps": [1, 4], "delta_max": [0.01]}
    # tuning seed 5, which no evaluation run uses (a shared seed is refused before anything is measured)
    tuning = {**TWO_STAGES["tuning"]["maze"], "seeds": [5], "variants": {"PnF-Qgrad": {"grid": grid}}}
    spec = {**TWO_STAGES, "tuning": {"maze": tuning}}
    main(["run", str(write(tmp_path / "s.yml", spec)), "--dry-run"])
    printed = capsys.readouterr().out
    assert re.search(r"evaluate .*PnF-Qgrad \(chosen config: TBD\).* timed as n_steps=4, delta_max=0.01", printed)
    assert "timed with its slowest configuration (n_steps=4, delta_max=0.01): the estimate is an upper bound" in printed
    # 200 steps each: tuning runs 40 s (n_steps 1) and 100 s (n_steps 4), COMBO 2 x 20 s, PnF-Qgrad seeds 0 and 1
    # timed at n_steps 4: 2 x 100 s (at the first configuration, n_steps 1, they were 40 s each)
    assert "Estimated: 6m20s of run time" in printed, printed


@pytest.mark.parametrize(
    "tuning, variants, message",
    [
        (
            {"variants": {"PnF-Qgrad": {"grid": {"delta_maxx": [0.1]}}}},
            None,
            r"tuning.maze.variants.PnF-Qgrad.grid.delta_maxx`: 'delta_maxx' is not a hyperparameter.*delta_max",
        ),
        ({"variants": {"PnF-Qgrad": {"grid": {"delta_max": []}}}}, None, r"grid.delta_max` must be a non-empty list"),
        ({"select": "best"}, None, r"tuning.maze.select`: unknown selection rule 'best'"),
        ({"tasks": ["pointmaze-large-v0"]}, None, r"tuning.maze.tasks`: 'pointmaze-large-v0' is not one of the study's tasks"),
        ({}, {"PnF-Rand": {"selected": "PnF-Rand"}}, r"variants.PnF-Rand.selected`: no tuning group tunes 'PnF-Rand'"),
        ({"sedes": [0]}, None, r"tuning.maze.sedes` is unknown"),
    ],
)  # fmt: skip
def test_bad_tuning_entries_are_refused_naming_file_and_key(tmp_path: Path, tuning, variants, message) -> None:
    spec = {**TWO_STAGES, "tuning": {"maze": {**TWO_STAGES["tuning"]["maze"], **tuning}}}
    if variants is not None:
        spec["variants"] = variants
    path = write(tmp_path / "bad.yml", spec)
    with pytest.raises(StudyError, match=message) as error:
        load_study(path)
    assert str(path) in str(error.value)


def test_the_documented_own_variant_adds_its_tuning_runs_to_the_cpu_study(tmp_path: Path) -> None:
    """docs/study.md's example of a variant of one's own, merged into studies/cpu.yml, loads and tunes as it says."""
    repo = Path(__file__).resolve().parents[1]
    docs = (repo / "docs" / "study.md").read_text()
    start = docs.index("```yaml", docs.index("**A variant of your own**")) + len("```yaml")
    block = yaml.safe_load(docs[start : docs.index("```", start)])
    spec = yaml.safe_load((repo / "studies" / "cpu.yml").read_text())
    for group, entry in block["tuning"].items():
        spec["tuning"][group]["variants"].update(entry["variants"])
    spec["variants"].update(block["variants"])
    study = load_study(write(tmp_path / "cpu-own.yml", spec))
    own = [r for r in study.runs if r.stage == "tune" and r.variant.startswith("PnF-Qgrad unit [")]
    assert len(own) == 3 * 2 * 2  # delta_max x n_steps x the group's two tuning seeds
    assert all(r.hyperparams["normalize_gradient"] is True and r.hyperparams["perturbation"] == "qgrad" for r in own)
    assert {r.hyperparams["delta_max"] for r in own} == {0.1, 0.5, 1.0} and {r.seed for r in own} == {100, 101}
    assert ("PnF-Qgrad unit", "table1") in {(w.variant, w.group) for w in study.waiting}  # its evaluation waits


def test_the_tuning_grid_is_set_beside_the_papers() -> None:
    from sb3_pnf.study.selection import paper_grid_lines

    group = load_study(Path(__file__).parents[1] / "studies" / "cpu.yml").tuning["table1"]
    (qgrad,) = paper_grid_lines(group.variants["PnF-Qgrad"], "delta_max=0.5, n_steps=4")
    assert qgrad.startswith("Beside the paper's ranges (its Section 5.1, one per hyperparameter: 4 × 10 × 3 values;")
    assert "against 6 configurations here" in qgrad
    assert "n_steps: 2 of the paper's 4 values (1, 2, 4, 8), the chosen 4 lies inside the paper's range" in qgrad
    assert "delta_max: 3 of the paper's 10 values" in qgrad and "the chosen 0.5 is the largest of the paper's range" in qgrad
    assert 'f_aug: held at 0.5, which the paper says "works well in practice" (the paper\'s range 0.5, 0.9, 1)' in qgrad
    assert qgrad.endswith("The paper's tuned values (its Section 5.3, on Pen-v1 Human): delta_max 0.001, n_steps 4; "
                          "not in this grid: delta_max 0.001.")
    (rand,) = paper_grid_lines(group.variants["PnF-Rand"], "delta_max=0.1")
    assert "one per hyperparameter: 10 × 3 values" in rand and "against 2 configurations here" in rand
    assert "the chosen 0.1 lies inside the paper's range" in rand and "n_steps 1, as the paper sets it for PnF-Rand" in rand
    assert rand.endswith("The paper's tuned values (its Section 5.3, on Pen-v1 Human): delta_max 0.1, n_steps 1.")
    # no choice yet: the axes without a position
    (waiting,) = paper_grid_lines(group.variants["PnF-Qgrad"], None)
    assert "chosen" not in waiting


def test_a_choice_that_augments_mostly_with_seen_states_is_said() -> None:
    from sb3_pnf.study.selection import _tuning_table, perturbed_share_lines

    shares = {"delta_max=0.01": [1.0, 1.0], "delta_max=0.5": [0.369, 0.356]}
    (line,) = perturbed_share_lines("delta_max=0.5", shares)
    assert line.startswith("At the chosen configuration 36.2% of the augmented start states were perturbed states")
    assert "the configuration that perturbed most, delta_max=0.01, reached 100.0%." in line
    tied = perturbed_share_lines("delta_max=0.5", {**shares, "delta_max=0.1": [1.0, 1.0]})[0]
    assert "the configurations that perturbed most, delta_max=0.01 and delta_max=0.1, reached 100.0%." in tied
    assert perturbed_share_lines("delta_max=0.01", shares) == []  # it perturbs: nothing to say
    assert perturbed_share_lines(None, shares) == [] and perturbed_share_lines("delta_max=0.5", None) == []
    table = [{"label": label, "dataset_q": {"t": [1.0]}, "scores": {"t": [2.0]}, "inadmissible": []} for label in shares]
    header, _, first, second = _tuning_table(table, "delta_max=0.5", None, shares=shares)
    assert header.endswith("| perturbed share of the augmented starts per seed (mean over training) |")
    assert first.endswith("| yes | 100.0%, 100.0% |") and second.endswith("| yes | 36.9%, 35.6% |")
    assert "perturbed share" not in _tuning_table(table, None, None)[0]  # not given: no column
