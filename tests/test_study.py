"""Studies: a tiny two-stage study end to end on local Ray (tuned offline, the choice evaluated), skipping finished
runs, resuming a killed run, shared dynamics, the report, stopping the driver, and every bad study file refused before
anything runs."""

from __future__ import annotations

import json
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch as th
import yaml
from conftest import collect_random_transitions

from sb3_pnf import EnsembleDynamics
from sb3_pnf.analysis.runs import Run
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report import write_report
from sb3_pnf.study.runner import _check_address, run_study
from sb3_pnf.study.selection import read_selections
from sb3_pnf.study.spec import Study, StudyError, check_tuning_seeds, load_study

pytest.importorskip("ray")
pytest.importorskip("rliable")

TASK = "pointmaze-umaze-v0"
TINY_STUDY = {
    "name": "tiny",
    "description": "Two variants, two seeds, a few hundred steps, tiny networks.",
    "tasks": {TASK: {"dataset_steps": 2000}},
    "variants": {"COMBO": None, "PnF-Qgrad": {"hyperparams": {"delta_max": 0.01}}},
    "seeds": [0, 1],
    "hyperparams": {
        "policy_kwargs": {"net_arch": [32, 32]},
        "dynamics_kwargs": {"hidden_sizes": [32, 32], "weight_decays": [0, 0, 0], "n_members": 3, "n_elites": 2},
        "dynamics_max_epochs": 2,
        "batch_size": 64,
        "cql_n_actions": 2,
        "rollout_batch_size": 500,
        "rollout_freq": 100,
    },
    "budget": {"n_timesteps": 200, "eval_freq": 100, "eval_episodes": 1, "checkpoint_freq": 100},
    "resources": {"cpus_per_run": 1},
}


# The tiny study with the paper's protocol: a 2-point grid tuned on seed 0 (chosen offline), the choice evaluated on
# seed 1 (its seed 0 is the tuning run itself), COMBO on both seeds: 5 runs, the study every test here shares.
TWO_STAGES = {
    **TINY_STUDY,
    "name": "tiny-tuning",
    "tuning": {
        "maze": {
            "tasks": [TASK],
            "transfer_to": [TASK],
            "seeds": [0],
            "variants": {"PnF-Qgrad": {"grid": {"delta_max": [0.01, 0.1]}}},
        }
    },
    "variants": {"COMBO": None, "PnF-Qgrad": {"selected": "PnF-Qgrad"}},
}


def write_study(path: Path, **changes) -> Path:
    study = {**TINY_STUDY, **changes}
    path.write_text(yaml.safe_dump(study, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("study")
    # Random-action transitions of the real maze env as an .npz: the dataset job only checks the file.
    np.savez(root / "maze.npz", **collect_random_transitions(TASK, 2000))
    study_file = write_study(root / "tiny.yml", **{**TWO_STAGES, "tasks": {TASK: {"dataset": str(root / "maze.npz")}}})
    out = root / "out"
    outcome = run_study(load_study(study_file), out, num_cpus=2, poll_s=1.0)
    return study_file, out, outcome


def chosen_study(study_file: Path, out: Path) -> Study:
    """The tiny study with its tuning choice (what the driver runs once tuning has chosen)."""
    return StudyFolder(out, load_study(study_file)).reload()


@pytest.mark.slow
def test_tiny_study_runs_end_to_end_on_local_ray(tiny_study) -> None:
    study_file, out, outcome = tiny_study
    assert not outcome["failed"], [p.read_text()[-3000:] for p in (out / "logs").glob("*.log")]
    # 2 tuning runs, 2 COMBO, and the chosen configuration's seed 1 (its seed 0 is a tuning run)
    assert len(outcome["done"]) == 5 and not outcome["waiting"]
    study = chosen_study(study_file, out)
    folder = StudyFolder(out, study)
    for run in study.runs:
        run_folder = folder.run_folder(run)
        # An ordinary zoo run: the same layout and files as train.py
        recorded = Run(run_folder)
        assert recorded.algo == run.algo and recorded.env == TASK
        assert (run_folder / f"{TASK}.zip").is_file() and (run_folder / TASK / "config.yml").is_file()
        assert recorded.final_score() is not None and recorded.q_curve()[0].tolist() == [100.0, 200.0]
        assert folder.read_state(run)["status"] == "done"
        # its CPU, and PnF's statistics kept beside a PnF run by its job (the events they come from are not committed)
        assert folder.read_state(run)["machine"]["cpu"]
        summary = folder.log_folder(run) / "pnf_summary.json"
        assert summary.is_file() == (run.algo == "combo_pnf")
        if summary.is_file():
            assert json.loads(summary.read_text())["mean_distance"] > 0
    counts = folder.counts()
    assert counts["done"] == 5 and counts["pending"] == counts["failed"] == counts["waiting for tuning"] == 0


@pytest.mark.slow
def test_tuning_chooses_offline_and_the_evaluation_runs_the_choice(tiny_study) -> None:
    study_file, out, _ = tiny_study
    record = read_selections(out / "selection.json")["maze"]["PnF-Qgrad"]
    assert record["rule"] == "offline" and record["chosen"] in ("delta_max=0.01", "delta_max=0.1")
    finals = {c["label"]: np.mean(c["dataset_q"][TASK]) for c in record["table"]}
    assert record["chosen"] == min(finals, key=finals.get)  # the lowest final dataset Q (both admissible here)
    study = chosen_study(study_file, out)
    folder = StudyFolder(out, study)
    chosen = float(record["chosen"].split("=")[1])
    evaluated = study.runs_of(TASK, "PnF-Qgrad")
    assert [r.seed for r in evaluated] == [0, 1] and evaluated[0].same_as  # seed 0: the tuning run, not run twice
    for run in evaluated:
        assert folder.is_done(run) and run.hyperparams["delta_max"] == chosen
        assert float(Run(folder.run_folder(run)).hyperparams["delta_max"]) == chosen  # what the zoo run trained with


@pytest.mark.slow
def test_all_runs_of_a_seed_share_one_dynamics_file(tiny_study) -> None:
    study_file, out, _ = tiny_study
    study = load_study(study_file)
    folder = StudyFolder(out, study)
    files = sorted((out / "dynamics").glob("*.pt"))
    assert len(files) == len(study.seeds)  # one per (dataset, seed), not one per run
    for run in study.runs:
        path = folder.dynamics_path(run)
        # the job trained with a node-local copy of the stored file, and recorded which one
        inputs = folder.read_state(run)["inputs"]
        assert inputs["dynamics"] == f"dynamics/{path.name}"
        # the fit's fingerprint (of its weights), recorded by the fit job and with every run trained on it
        fit_state = json.loads((out / "state" / f"fit-{run.dynamics_key}.json").read_text())
        assert inputs["dynamics_fingerprint"] == fit_state["fingerprint"] == EnsembleDynamics.load(path).fingerprint()
        shared = EnsembleDynamics.load(path).state_dict()
        trained = _dynamics_weights(folder.run_folder(run) / f"{TASK}.zip")
        assert all(th.equal(shared[k], trained[k]) for k in shared if k in trained)


def _dynamics_weights(model_zip: Path) -> dict:
    import zipfile

    with zipfile.ZipFile(model_zip) as archive, archive.open("dynamics.pth") as entry:
        return th.load(entry, map_location="cpu", weights_only=True)


@pytest.mark.slow
def test_rerun_skips_finished_runs(tiny_study) -> None:
    study_file, out, _ = tiny_study
    start = time.perf_counter()
    outcome = run_study(load_study(study_file), out)
    assert len(outcome["skipped"]) == 5 and not outcome["done"] and not outcome["failed"] and not outcome["waiting"]
    assert time.perf_counter() - start < 10  # nothing ran, not even Ray


@pytest.mark.slow
def test_a_killed_run_resumes_from_its_checkpoint(tiny_study) -> None:
    study_file, out, _ = tiny_study
    study = chosen_study(study_file, out)
    folder = StudyFolder(out, study)
    run = study.runs_of(TASK, "PnF-Qgrad")[1]  # the evaluation run of the chosen configuration
    run_folder = folder.run_folder(run)
    # What a SIGKILL between the checkpoints at steps 100 and 200 leaves: the step-100 checkpoint, records up to then
    # and beyond, no final model, and a state that says "running" for a process that is gone.
    (run_folder / "rl_model_200_steps.zip").unlink()
    for name in ("final_evaluation.json", f"{TASK}.zip"):
        (run_folder / name).unlink()
    folder.write_state(run, status="running", pid=2**22 + 12345, host=folder.read_state(run)["host"])
    outcome = run_study(study, out, num_cpus=2, poll_s=1.0)
    assert outcome["done"] == [run.run_id] and len(outcome["skipped"]) == 4
    log = folder.log_path(run).read_text()
    assert "Loading pretrained agent" in log
    assert folder.read_state(run)["resume_from"].endswith("rl_model_100_steps.zip")
    recorded = Run(run_folder)
    steps, _ = recorded.q_curve()
    assert steps.tolist() == [100.0, 200.0]  # continued in its own folder, no duplicate or lost evaluation
    assert recorded.evaluations["timesteps"].tolist() == [100, 200]
    assert json.loads((run_folder / "final_evaluation.json").read_text())["timesteps"] == 200


@pytest.mark.slow
def test_report_writes_the_table_and_the_figures(tiny_study, tmp_path: Path) -> None:
    _, out, _ = tiny_study
    report = write_report(out, output=tmp_path, n_starts=100, reps=200, command="python -m sb3_pnf.study report OUT")
    text = report.read_text()
    assert f"| {TASK} |" in text and "± " in text and "95 % t interval (n−1 df)" in text
    # two seeds: the bootstrap is shown as descriptive, not as a 95 % CI
    assert "percentile bootstrap (descriptive: n < 10)" in text and "95 % paired bootstrap" not in text
    # the late policies' mean score, paired as the final score is, outside the questions
    assert "Mean normalised score over the last 20% of training, variant minus COMBO on the same seeds" in text
    assert f"| {TASK} | PnF-Qgrad | 0, 1 |" in text.split("Mean normalised score over the last 20% of training")[1]
    # two seeds: per-seed values and the reason, no rliable aggregates (they need 5 runs per task and variant)
    assert "No rliable aggregates" in text and "IQM [95 % CI]" not in text and not (tmp_path / "aggregates.png").exists()
    figures = ("curves", "nn_distances", "uncertainty")
    for figure in (*(f"{name}_{TASK}.png" for name in figures), f"uncertainty_{TASK}_sets.png"):
        assert (tmp_path / figure).stat().st_size > 1000, figure
        assert f"({figure})" in text
    assert "the states the model predicted at rollout steps 1..H" in text
    # each curve's number of runs in its caption; every run here recorded all its sets of states, so no note of older
    assert f"{TASK}, evaluation: mean ± s.e. over each variant's finished runs (COMBO, PnF-Qgrad" in text
    assert "from before the seen and perturbed sets were recorded" not in text
    assert "the ρ drawn is this run's own, the numbers above are over runs" in text
    # the maze's runs trained with 5-step rollouts: horizon 10 is marked as beyond training
    assert "horizon 10 rolls the model out further than training did (question 4 reads horizon 5)" in text
    assert "median distance, horizon 10 (beyond training) (states)" in text and "horizon 5 (beyond" not in text
    assert f"| PnF-Qgrad | {TASK} · PnF-Qgrad · seed 0 | " in text  # the medians, with the run they come from
    # question 4 over seeds: every run's median distance, PnF-Qgrad's paired with COMBO's on seeds 0 and 1
    q4 = next(line for line in text.splitlines() if line.startswith("* PnF-Qgrad − COMBO, median nearest-neighbour"))
    # read at the horizon the runs' rollouts reached (the maze's rollout_length 5), the start states' move beside it
    assert f"distance of the unseen states at horizon 5, on {TASK}: " in q4 and "over 2 paired seeds" in q4
    assert "Move of the start states at the runs' last rollout on the seeds compared (0, 1) (mean ± s.e.): PnF-Qgrad " in q4
    assert "* Q4 · PnF-Qgrad vs COMBO, median nearest-neighbour distance of the unseen states at horizon 5: " in text
    [(setting, medians)] = json.loads((tmp_path / f"nn_medians_{TASK}.json").read_text())["settings"].items()
    assert setting == "n_starts=100, horizons=1,5,10" and len(medians) == 4
    assert all(run["counts"]["10"] > 0 and run["medians"]["10"] > 0 for run in medians.values())
    # each run's median carries the dataset copy and the fit it trained on: question 4 pairs only runs on the same ones
    from sb3_pnf.study.report.analyses import nn_median_table
    from sb3_pnf.study.report.collect import collect_results, results_frame

    folder = StudyFolder(out, load_study(out / "study.yml"))
    folder.reload()
    results = collect_results(folder)
    frame = results_frame(results)
    table = nn_median_table(folder, frame, results, tmp_path, 100, load_models=False)
    merged = table.merge(frame[frame["stage"] == "evaluate"], on=["task", "variant", "seed"], suffixes=("", "_run"))
    assert len(merged) == 4 and (merged["dataset"] != "").all()
    assert (merged["dataset"] == merged["dataset_run"]).all() and (merged["dynamics"] == merged["dynamics_run"]).all()
    # header + one row per planned run: 2 tuning, 2 COMBO, PnF-Qgrad's 2 (its seed 0 is the chosen tuning run's row again)
    assert len((tmp_path / "RESULTS.csv").read_text().splitlines()) == 1 + 6
    assert "## Tuning: the configurations tried and the one chosen" in text and "**← chosen**" in text
    # how far PnF moved its start states, from the runs' TensorBoard events; COMBO logs no PnF statistics
    rows = pd.read_csv(tmp_path / "RESULTS.csv")
    moved = rows.groupby("variant")["pnf_mean_distance"]
    assert moved.count()["PnF-Qgrad"] == 2 and (rows.loc[rows["variant"] == "PnF-Qgrad", "pnf_mean_distance"] > 0).all()
    assert moved.count()["COMBO"] == 0
    assert "## How far PnF moved the start states" in text and f"| {TASK} | PnF-Qgrad |" in text
    assert "seeds 0, 1" in text and "200 gradient steps" in text and "python -m sb3_pnf.study report OUT" in text
    assert "## PnF's filter against the step size" not in text  # opt-in: it loads a model and steps the simulator
    assert "Every finished run was trained on the same copy of its dataset" in text


@pytest.mark.slow
def test_reevaluate_scores_the_final_models_again_and_the_report_compares_them(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.__main__ import main
    from sb3_pnf.study.reevaluation import REEVALUATION_FILE, read_reevaluation, reevaluate_study

    _, out, _ = tiny_study
    copy = tmp_path / "copy"  # the shared study stays as the other tests read it
    shutil.copytree(out, copy)
    said: list[str] = []
    outcome = reevaluate_study(copy, episodes=3, block=1, say=said.append)
    # the evaluation stage: COMBO and PnF-Qgrad on seeds 0 and 1 (PnF-Qgrad's seed 0 is its chosen tuning run)
    assert len(outcome["done"]) == 4 and not outcome["kept"] and not outcome["no_model"]
    folder = StudyFolder(copy, chosen_study(copy / "study.yml", copy))
    for spec in [r for r in folder.study.runs if r.stage == "evaluate"]:
        record = read_reevaluation(folder.run_folder(spec))
        assert record["episodes"] == 3 and len(record["scores"]) == 3 and record["blocks"] == record["scores"]
        # from the run's own evaluation seed: its first episode is the final evaluation's (one episode here)
        assert record["scores"][0] == pytest.approx(Run(folder.run_folder(spec)).final_score())
    assert reevaluate_study(copy, episodes=3)["kept"] == outcome["done"]  # resumes: nothing evaluated twice
    combo = next(r for r in folder.study.runs if r.stage == "evaluate" and r.variant == "COMBO")
    (folder.run_folder(combo) / f"{TASK}.zip").unlink()  # models are not committed: a copy may lack one
    assert list(folder.run_folder(combo).glob("rl_model_*_steps.zip"))  # a checkpoint is not the final model
    again = reevaluate_study(copy, episodes=4, say=said.append)
    assert again["no_model"] == [combo.run_id] and len(again["done"]) == 3
    assert any("no final model here" in line for line in said) and any("replacing its 3-episode one" in line for line in said)
    report = write_report(copy, output=tmp_path / "report", nn_distances=False, reps=200).read_text()
    assert "Final normalised score re-evaluated over 3 to 4 episodes, variant minus COMBO" in report
    assert "each final model re-evaluated over 3 to 4 episodes from its run's own evaluation seed" in report
    rows = pd.read_csv(tmp_path / "report" / "RESULTS.csv")
    evaluated = rows[rows["stage"] == "evaluate"]["reevaluated_episodes"]
    assert sorted(evaluated.dropna().astype(int)) == [3, 4, 4, 4]  # (the chosen tuning run's row is the same model)
    # bad input: refused before any model is loaded, naming what to pass
    with pytest.raises(SystemExit, match="block must split the episodes"):
        main(["reevaluate", str(copy), "--episodes", "10", "--block", "3"])
    with pytest.raises(SystemExit, match="--tasks hopper-medium-v0: not a task of"):
        main(["reevaluate", str(copy), "--episodes", "2", "--tasks", "hopper-medium-v0"])
    assert not list(copy.glob(f"runs/**/{REEVALUATION_FILE}.tmp*"))


@pytest.mark.slow
def test_keep_records_what_the_report_needs_before_the_models_and_events_go(
    tiny_study, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from sb3_pnf.analysis.events import event_files
    from sb3_pnf.study.__main__ import main
    from sb3_pnf.study.report import analyses
    from sb3_pnf.study.report.keep import keep_records

    _, out, _ = tiny_study
    copy = tmp_path / "copy"  # the shared study stays as the other tests read it
    shutil.copytree(out, copy)
    folder = StudyFolder(copy, chosen_study(copy / "study.yml", copy))
    pnf_runs = {r.run_id: r for r in folder.study.runs if r.algo == "combo_pnf"}
    for run in pnf_runs.values():  # as an older job left them: the events, no summary (a chosen tuning run is listed twice)
        (folder.log_folder(run) / "pnf_summary.json").unlink(missing_ok=True)
    combo_seed0 = next(r for r in folder.study.runs if r.variant == "COMBO" and r.seed == 0)
    (folder.run_folder(combo_seed0) / f"{TASK}.zip").unlink()  # its model lost: seed 1 is the one with every model
    outcome = keep_records(copy, n_starts=100, say=lambda line: None)
    assert sorted(outcome["pnf_summaries"]) == sorted(pnf_runs)
    assert all((folder.log_folder(r) / "pnf_summary.json").is_file() for r in pnf_runs.values())
    combo = [r for r in folder.study.runs if r.algo == "combo"]  # logged no PnF statistics: nothing to keep
    assert combo and not any((folder.log_folder(r) / "pnf_summary.json").is_file() for r in combo)
    # question 4's medians of every evaluation run with its model here; the histograms of one seed that has them all
    assert sorted(outcome["nn_medians"][TASK]) == ["COMBO seed 1", "PnF-Qgrad seed 0", "PnF-Qgrad seed 1"]
    assert outcome["histograms"][TASK] == {v: f"{TASK} · {v} · seed 1" for v in ("COMBO", "PnF-Qgrad")}
    assert (copy / f"nn_distances_{TASK}.npz").is_file()
    assert not list(copy.glob("RESULTS.*"))  # records only, no report

    def measured_again(*args, **kwargs):
        raise AssertionError("keep measured a run whose distances it had recorded")

    monkeypatch.setattr(analyses, "unseen_state_distances", measured_again)
    assert keep_records(copy, n_starts=100, say=lambda line: None) == outcome  # kept: nothing measured twice
    # a new machine: no model, no event; the report shows what was kept (the histograms too: it draws the records)
    for run in folder.study.runs:
        for path in [*folder.run_folder(run).glob("*.zip"), *event_files(folder.log_folder(run))]:
            path.unlink()
    text = write_report(copy, n_starts=100, reps=50, command="REPORT").read_text()
    assert "* Q4 · PnF-Qgrad vs COMBO, median nearest-neighbour distance of the unseen states at horizon 5: " in text
    assert f"(nn_distances_{TASK}.png)" in text
    pnf_section = text.split("## How far PnF moved the start states")[1].split("\n## ")[0]
    assert f"| {TASK} | PnF-Qgrad |" in pnf_section and "No PnF statistics" not in pnf_section
    with pytest.raises(SystemExit, match="is not a study folder"):  # bad input: refused before anything is written
        main(["keep", str(tmp_path)])


def test_the_default_baseline_is_combo_else_a_variant_that_runs_every_task(tmp_path: Path) -> None:
    from sb3_pnf.study.report import resolve_baseline

    study = load_study(write_study(tmp_path / "a.yml", variants={"PnF-Rand": None, "COMBO": None}))
    assert resolve_baseline(study, None) == "COMBO"
    other = "pointmaze-large-v0"
    no_combo = {"tasks": {TASK: {}, other: {}}, "variants": {"PnF-Rand": {"tasks": [other]}, "PnF-Qgrad": None}}
    assert resolve_baseline(load_study(write_study(tmp_path / "b.yml", **no_combo)), None) == "PnF-Qgrad"
    # a plain sweep: the runs are the grid's configurations, and a bare variant name is none of them
    sweep = load_study(write_study(tmp_path / "c.yml", variants={"PnF-Qgrad": {"grid": {"delta_max": [0.01, 0.1]}}}))
    assert resolve_baseline(sweep, None) == "PnF-Qgrad [delta_max=0.01]"
    with pytest.raises(StudyError, match=r"--baseline 'PnF-Qgrad' is not a variant .*: PnF-Qgrad \[delta_max=0.01\]"):
        resolve_baseline(sweep, "PnF-Qgrad")


@pytest.mark.slow
def test_a_baseline_that_is_not_a_variant_is_refused_before_anything_is_written(tiny_study, tmp_path: Path) -> None:
    _, out, _ = tiny_study
    refused = r"--baseline 'CQL' is not a variant of the study 'tiny-tuning' .*\], COMBO, PnF-Qgrad\."
    with pytest.raises(StudyError, match=refused):
        write_report(out, output=tmp_path / "report", baseline="CQL")
    assert not (tmp_path / "report").exists()


@pytest.mark.slow
def test_each_run_records_the_code_that_trained_it(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.report import code_section
    from sb3_pnf.version import code_version

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("*.zip", "*.pt", "tb", "datasets"))
    folder = StudyFolder(copy, chosen_study(study_file, out))
    here = code_version()  # the jobs ran this checkout's code (a git checkout in CI: its commit, no edits)
    for run in folder.study.runs:
        assert folder.read_state(run)["code"] == here
    text = "\n".join(code_section(folder))
    assert text.count("Every finished run was trained by sb3_pnf") == 1
    if here["commit"]:
        assert f"at commit `{here['commit'][:7]}`" in text
    # one run resumed under another commit, one from before runs recorded their code
    resumed, old = folder.study.runs_of(TASK, "COMBO")
    other = {**here, "commit": "0" * 40, "dirty": False}
    folder.write_state(resumed, code_history=[other])
    state = folder.read_state(old)
    del state["code"]
    folder.storage.write_json(folder.state_key(old), state)
    # and one resumed under this code after an attempt from before runs recorded it (job.py: {"recorded": False})
    begun_before = folder.study.runs_of(TASK, "PnF-Qgrad")[1]
    folder.write_state(begun_before, code_history=[{"recorded": False}])
    text = "\n".join(code_section(folder))
    assert "at commit `0000000`: 1 runs (" + resumed.name + ")" in text
    assert "* not recorded: 2 runs" in text
    assert f"Resumed under other code than they started with: {resumed.name}, {begun_before.name}." in text


@pytest.mark.slow
def test_deviations_benchmark_measures_a_trained_study_model(tiny_study, tmp_path: Path) -> None:
    """benchmarks/deviations.py on the tiny study's PnF-Qgrad run: its own model, with the stored dataset."""
    from benchmarks import deviations

    study_file, out, _ = tiny_study
    run = chosen_study(study_file, out).runs_of(TASK, "PnF-Qgrad")[1]
    assert deviations.main([str(out), run.run_id, "--n", "300", "--out", str(tmp_path / "d.json")]) == 0
    measured = json.loads((tmp_path / "d.json").read_text())
    gradient, uncertainty = measured["gradient_at_sampled_action"], measured["uncertainty_over_the_state"]
    for key in ("cosine_sampled_vs_deterministic", "cosine_two_samples"):
        assert -1.0 <= gradient[key]["p10"] <= gradient[key]["median"] <= gradient[key]["p90"] <= 1.0 + 1e-6
    assert uncertainty["candidates"] == 300 * measured["settings"]["n_steps"]
    assert uncertainty["movable_dimensions"] == [4, 5, 6, 7]  # PointMaze: position and velocity
    assert 0.0 <= uncertainty["candidates_decided_differently"] <= 1.0 and -1.0 <= uncertainty["spearman_seen"] <= 1.0


@pytest.mark.slow
def test_report_names_the_runs_trained_on_another_copy_of_an_input(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.report import inputs_section

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("*.zip", "*.pt", "tb", "datasets"))
    folder = StudyFolder(copy, chosen_study(study_file, out))
    assert "same copy of its dataset" in "\n".join(inputs_section(folder))
    # one run trained on a dataset made again elsewhere and accepted (--accept-new-inputs)
    run = folder.study.runs_of(TASK, "COMBO")[1]
    state = folder.read_state(run)
    folder.write_state(run, inputs={**state["inputs"], "dataset": "f" * 64})
    text = "\n".join(inputs_section(folder))
    assert "Some runs were trained on another copy of the same input" in text
    dataset = folder.dataset_key(run).split("/", 1)[1]
    assert f"* dataset `{dataset}`: 2 copies:" in text and f"`ffffffffffff` (1: {run.name})" in text
    # Runs from before fits were fingerprinted, and the seed's fit made again (a new machine, by a version that
    # fingerprints it) after they had started: the later run has a fingerprint, the earlier ones none.
    earlier, later = folder.study.runs_of(TASK, "COMBO")[0], folder.study.runs_of(TASK, "PnF-Qgrad")[0]
    for spec in folder.study.runs:
        inputs = folder.read_state(spec)["inputs"]
        if spec.storage_id != later.storage_id:
            folder.write_state(spec, inputs={k: v for k, v in inputs.items() if k != "dynamics_fingerprint"})
    same_fit = {}  # the report names a run shared by two stages (the chosen tuning run) as the study first lists it
    for r in folder.study.runs:
        if r.dynamics_key == earlier.dynamics_key:
            same_fit.setdefault(r.storage_id, r)
    same_fit = same_fit.values()
    refit = max(folder.read_state(r)["started"] for r in same_fit) + 1
    fit_key = f"state/fit-{earlier.dynamics_key}.json"
    folder.storage.write_json(fit_key, {**folder.storage.read_json(fit_key), "started": refit})
    folder.write_state(later, started=refit + 1, first_started=refit + 1)
    text = "\n".join(inputs_section(folder))
    assert "were trained before fits were fingerprinted" in text
    line = next(line for line in text.splitlines() if line.startswith(f"* `{earlier.dynamics_key}`, fitted again "))
    before = ", ".join(sorted(r.name for r in same_fit if r.storage_id != later.storage_id))
    after = next(r.name for r in same_fit if r.storage_id == later.storage_id)
    assert f": before it {before}; after it {after}. Not checked yet: `python -m sb3_pnf.study reproduce DIR " in line
    # a reproduction with the new fit that did not match says the two fits differ
    reproduced = next(r for r in same_fit if r.storage_id != later.storage_id)
    folder.storage.write_json(folder.reproduction_key(reproduced), [{"identical": False, "dynamics_fitted_at": refit}])
    lines = "\n".join(inputs_section(folder)).splitlines()
    line = next(line for line in lines if line.startswith(f"* `{earlier.dynamics_key}`"))
    assert f"**Not confirmed**: {reproduced.name} trained again with the new fit did not reproduce" in line


@pytest.mark.slow
def test_report_probes_the_filter_on_a_pnf_model_when_asked(tiny_study, tmp_path: Path) -> None:
    _, out, _ = tiny_study
    text = write_report(out, output=tmp_path, nn_distances=False, filter_response=True, reps=50).read_text()
    assert "## PnF's filter against the step size" in text
    # the PnF-Qgrad run of the lowest seed is probed (COMBO has no filter); one row per step size plus the seen states
    assert f"### {TASK}: the model of {TASK} · PnF-Qgrad · seed 0" in text and "| seen states | 0 | 0 |" in text
    saved = json.loads((tmp_path / f"filter_response_{TASK}.json").read_text())
    # the raw step, the unit step and the random direction, each at the 7 step sizes
    assert saved["run"] == f"{TASK} · PnF-Qgrad · seed 0" and len(saved["rows"]) == 1 + 3 * 7
    assert [r["perturbation"] for r in saved["rows"][1::7]] == ["qgrad", "qgrad-unit", "random"]
    assert "| unit ∇Q | 0.5 |" in text and "| random | 0.5 |" in text and "set the Q-gradient's direction" in text
    assert (tmp_path / f"filter_response_{TASK}.png").stat().st_size > 1000


@pytest.mark.slow
def test_a_report_without_the_models_shows_what_an_earlier_report_measured_on_them(tiny_study, tmp_path: Path) -> None:
    _, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("tb"))
    first = write_report(copy, n_starts=100, reps=50, filter_response=True).read_text()
    nn, response = copy / f"nn_distances_{TASK}.npz", copy / f"filter_response_{TASK}.json"
    recorded = nn.read_bytes(), response.read_text()
    runs = "; ".join(f"{TASK} · {v} · seed 0" for v in ("COMBO", "PnF-Qgrad"))
    assert f"one run per variant ({runs}:" in first and "Not shown" not in first
    # Another machine: the folder as committed, without models and stored datasets.
    for model in copy.rglob("*.zip"):
        model.unlink()
    shutil.rmtree(copy / "datasets")
    again = write_report(copy, n_starts=100, reps=50, filter_response=True).read_text()
    assert f"one run per variant ({runs}:" in again and (copy / f"nn_distances_{TASK}.png").stat().st_size > 1000
    assert f"### {TASK}: the model of {TASK} · PnF-Qgrad · seed 0" in again and "| seen states | 0 | 0 |" in again
    assert (nn.read_bytes(), response.read_text()) == recorded  # shown from the records, nothing measured again
    # an older record that probed the raw Q-gradient step only is still shown where the model is gone
    older = json.loads(recorded[1])
    older["rows"] = [r for r in older["rows"] if r["perturbation"] in ("seen", "qgrad")]
    response.write_text(json.dumps(older))
    shown = write_report(copy, n_starts=100, reps=50, filter_response=True).read_text()
    assert "| raw ∇Q | 0.5 |" in shown and "| unit ∇Q |" not in shown and "by one Q-gradient step of each" in shown
    response.write_text(recorded[1])
    assert "median nearest-neighbour distance of the unseen states at horizon 5" in again and "over 2 paired" in again
    medians = copy / f"nn_medians_{TASK}.json"
    recorded_medians = medians.read_bytes()
    quick = write_report(copy, n_starts=100, reps=50, nn_distances=False).read_text()  # --no-nn: from the records
    assert "Histograms not in this report" in quick and "horizon 5, on " in quick and "over 2 paired" in quick
    assert "Not answered in this report" not in quick  # the recorded medians answer it
    # measured with other settings, the record is not reused; with no model here there is nothing to show
    again = write_report(copy, n_starts=50, reps=50).read_text()
    assert medians.read_bytes() == recorded_medians  # and the medians of the other settings are kept
    assert "## Distance of unseen rollout states from the data\n\nNo finished run's model is on this machine" in again


@pytest.mark.slow
def test_a_finished_run_reproduces_exactly_and_gives_back_its_model(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.report import inputs_section
    from sb3_pnf.study.reproduce import describe, reproduce_run

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("tb"))
    run = chosen_study(study_file, out).runs_of(TASK, "COMBO")[1]
    model = StudyFolder(copy, load_study(study_file)).run_folder(run) / f"{TASK}.zip"
    model.unlink()  # as on another machine: models are not committed
    # ... where the seed's fit was made again after the run (which recorded no fingerprint of it) had trained
    folder = StudyFolder(copy, chosen_study(study_file, out))
    for spec in folder.study.runs:
        inputs = folder.read_state(spec)["inputs"]
        folder.write_state(spec, inputs={k: v for k, v in inputs.items() if k != "dynamics_fingerprint"})
    fit = folder.storage.read_json(folder.fit_state_key(run))
    refitted = folder.read_state(run)["started"] + 1
    folder.storage.write_json(folder.fit_state_key(run), {**fit, "started": refitted})
    # the seed's other runs started after the fit made again, whatever order (and second) Ray started them in: the
    # report then has runs before and after it (two runs started within a second of each other read both "before")
    for spec in folder.study.runs:
        if spec.dynamics_key == run.dynamics_key and spec.storage_id != run.storage_id and folder.is_done(spec):
            folder.write_state(spec, started=refitted + 10, first_started=refitted + 10)
    result = reproduce_run(copy, run.run_id, work=tmp_path / "work", keep_model=True, quiet=True)
    assert result.identical and result.differences["final_evaluation.json:returns"] == 0.0
    assert set(result.differences) >= {"evaluations.npz:results", "dataset_q.npz:dataset_q"}
    assert result.kept_model == model and model.is_file()
    assert f"Reproduced {run.name} exactly" in describe(result)
    [recorded] = folder.storage.read_json(folder.reproduction_key(run))  # every attempt is kept
    assert recorded["identical"] is True and recorded["dynamics_fitted_at"] == folder.read_state(run)["started"] + 1
    # the report: the fit made again is the same model, as the reproduction showed
    text = "\n".join(inputs_section(folder))
    assert f"Checked: {run.name} trained again with the new fit" in text and "reproduced its training exactly" in text
    # a record that differs is found and named
    curve = result.folder / "dataset_q.npz"
    values = dict(np.load(curve))
    values["dataset_q"] = values["dataset_q"] + 0.5
    np.savez(curve, **values)
    from sb3_pnf.study.reproduce import compare_records

    differences = compare_records(model.parent, result.folder)
    assert differences["dataset_q.npz:dataset_q"] == pytest.approx(0.5) and differences["evaluations.npz:results"] == 0.0


@pytest.mark.slow
def test_a_resumed_run_reproduces_its_training_and_gives_back_its_model(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.reproduce import EVALUATION_KEYS, describe, reproduce_run

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("tb"))
    study = chosen_study(study_file, copy)
    folder = StudyFolder(copy, study)
    run = study.runs_of(TASK, "COMBO")[0]
    run_folder = folder.run_folder(run)
    # killed after its step-100 checkpoint (as in test_a_killed_run_resumes_from_its_checkpoint), then resumed
    for name in ("rl_model_200_steps.zip", "final_evaluation.json", f"{TASK}.zip"):
        (run_folder / name).unlink()
    folder.write_state(run, status="running", pid=2**22 + 12345, host=folder.read_state(run)["host"])
    assert run_study(study, copy, num_cpus=2, poll_s=1.0)["done"] == [run.run_id]
    assert folder.read_state(run)["resume_step"] == 100
    (run_folder / f"{TASK}.zip").unlink()  # as on another machine
    result = reproduce_run(copy, run.run_id, work=tmp_path / "work", keep_model=True, quiet=True)
    assert result.resumed_from == 100 and result.same_training and result.kept_model == run_folder / f"{TASK}.zip"
    assert result.before_resume == {key: 0.0 for key in EVALUATION_KEYS} or result.identical
    differing = {k for k, d in result.differences.items() if d != 0.0}
    assert differing <= set(EVALUATION_KEYS)  # only the evaluations the resumed process made may differ
    assert "training exactly" in describe(result) or "exactly" in describe(result)
    [recorded] = folder.storage.read_json(folder.reproduction_key(run))
    assert recorded["same_training"] is True and recorded["resumed_from"] == 100


def test_a_resumed_run_may_differ_only_in_the_evaluations_made_after_its_resume(tmp_path: Path) -> None:
    from sb3_pnf.study.reproduce import Reproduction, describe

    run = load_study(write_study(tmp_path / "tiny.yml")).runs_of(TASK, "COMBO")[0]
    training = {"dataset_q.npz:dataset_q": 0.0, "final_evaluation.json:returns": 0.0, "evaluations.npz:timesteps": 0.0}
    after = {**training, "evaluations.npz:results": 57.0, "evaluations.npz:ep_lengths": 0.0}
    before = {"evaluations.npz:results": 0.0, "evaluations.npz:ep_lengths": 0.0}
    resumed = Reproduction(run, Path("x"), after, resumed_from=15000, before_resume=before)
    assert resumed.same_training and not resumed.identical
    assert "training exactly" in describe(resumed) and "by up to 57" in describe(resumed)
    assert not Reproduction(run, Path("x"), after).same_training  # trained in one go: every value must match
    changed = {**before, "evaluations.npz:results": 1.0}  # an evaluation before the resume differs
    assert not Reproduction(run, Path("x"), after, resumed_from=15000, before_resume=changed).same_training
    other = {**after, "dataset_q.npz:dataset_q": 0.5}  # the training differs
    assert not Reproduction(run, Path("x"), other, resumed_from=15000, before_resume=before).same_training


@pytest.mark.slow
def test_reproducing_is_refused_before_training_without_its_inputs(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.reproduce import reproduce_run

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("tb", "*.zip"))
    with pytest.raises(StudyError, match=r"'nope' is not a run of study 'tiny-tuning': give a run id as RESULTS.csv"):
        reproduce_run(copy, "nope")
    run = chosen_study(study_file, out).runs_of(TASK, "COMBO")[0]
    for path in (copy / "dynamics").glob("*seed0*.pt"):
        path.unlink()
    with pytest.raises(StudyError, match=rf"The dynamics model of {re.escape(run.name)} is not in .*: `--make-inputs`"):
        reproduce_run(copy, run.run_id, work=tmp_path / "work")
    shutil.rmtree(copy / "datasets")
    with pytest.raises(StudyError, match=rf"The study's stored dataset of {TASK} is not in"):
        reproduce_run(copy, run.name, work=tmp_path / "work")
    assert not (tmp_path / "work").exists()  # refused before anything was made
    folder = StudyFolder(copy, chosen_study(study_file, out))
    other = folder.study.runs_of(TASK, "COMBO")[1]
    folder.write_state(other, status="running")
    with pytest.raises(StudyError, match=rf"{re.escape(other.name)} has not finished: there is nothing to compare"):
        reproduce_run(copy, other.run_id)
    folder.write_state(other, status="done", definition={"hash": "0" * 64})
    with pytest.raises(StudyError, match=rf"{re.escape(other.name)}'s definition changed since it ran"):
        reproduce_run(copy, other.run_id)


def _tree_digest(root: Path) -> dict[str, str]:
    import hashlib

    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}


@pytest.mark.slow
def test_reports_and_reproductions_leave_a_stored_minari_dataset_untouched(tmp_path: Path) -> None:
    """A generated dataset is stored in Minari's format, whose loader caches its arrays beside the data: a report
    loading a model, or a reproduction, must read a staged copy, never the study's stored one (its fingerprint would
    change and every later job would refuse it)."""
    from sb3_pnf.data.card import CARD_FILENAME
    from sb3_pnf.study.reproduce import reproduce_run
    from sb3_pnf.study.storage import fingerprint

    study = {**TINY_STUDY, "name": "tiny-minari", "variants": {"PnF-Qgrad": {"hyperparams": {"delta_max": 0.01}}},
             "seeds": [0], "tasks": {TASK: {"dataset_steps": 1000}}}  # fmt: skip
    out = tmp_path / "out"
    outcome = run_study(load_study(write_study(tmp_path / "minari.yml", **study)), out, num_cpus=2, poll_s=1.0)
    assert outcome["failed"] == [] and len(outcome["done"]) == 1
    [stored] = (out / "datasets").iterdir()
    record = json.loads((stored / "record.json").read_text())
    assert record["kind"] == "minari"
    before = _tree_digest(stored)
    text = write_report(out, output=tmp_path / "report", n_starts=50, reps=20, filter_response=True).read_text()
    assert (tmp_path / "report" / f"nn_distances_{TASK}.npz").is_file()  # the model was loaded, with its dataset
    assert "each variant against PnF-Qgrad" in text  # no COMBO in this study: its only variant is the baseline
    reproduce_run(out, f"{TASK}/pnf-qgrad/seed0", work=tmp_path / "work", quiet=True)
    assert _tree_digest(stored) == before
    # the card beside the data records when and where it was made: a dataset's fingerprint leaves it out
    assert fingerprint(stored / "data" / record["name"], exclude=(CARD_FILENAME,)) == record["fingerprint"]


@pytest.mark.slow
def test_a_finished_run_whose_inputs_are_lost_is_reproduced_after_making_them_again(tiny_study, tmp_path: Path) -> None:
    from sb3_pnf.study.reproduce import make_inputs, reproduce_run

    study_file, out, _ = tiny_study
    copy = tmp_path / "out"
    # another machine: the folder as committed, without its stored datasets, dynamics fits and models
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("tb", "*.zip", "*.pt", "datasets"))
    run = chosen_study(study_file, out).runs_of(TASK, "COMBO")[0]
    folder = StudyFolder(copy, chosen_study(study_file, out))
    fit_state = folder.storage.read_json(folder.fit_state_key(run))
    result = reproduce_run(copy, run.run_id, work=tmp_path / "work", quiet=True, make_missing_inputs=True)
    assert result.identical  # the fit made again is the same model, as its fingerprint said
    assert folder.dynamics_path(run).is_file() and (copy / "datasets").is_dir()
    assert folder.storage.read_json(folder.fit_state_key(run))["fingerprint"] == fit_state["fingerprint"]
    assert make_inputs(folder, run) == []  # both are here now
    # a fit that comes out different from the recorded one is refused, and not stored
    other = folder.study.runs_of(TASK, "COMBO")[1]
    key = folder.fit_state_key(other)
    folder.storage.write_json(key, {**folder.storage.read_json(key), "fingerprint": "0" * 64})
    with pytest.raises(StudyError, match=rf"Making the inputs of {re.escape(other.name)} again failed: .*not 0000"):
        make_inputs(folder, other)
    assert not folder.dynamics_path(other).is_file()
    # a fit a study driver is making right now (its heartbeat is fresh) is not made a second time beside it
    folder.storage.write_json(key, {**folder.storage.read_json(key), "status": "running"})
    progress = key.replace(".json", ".progress.json")
    folder.storage.write_json(progress, {**(folder.storage.read_json(progress) or {}), "beat": time.time()})
    with pytest.raises(StudyError, match=r"The fit job fit-.* is running now .*: a study driver is making it"):
        make_inputs(folder, other)


# ---------------------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "changes, message",
    [
        ({"tasks": {"pointmaze-umaz-v0": {}}}, r"key `tasks.pointmaze-umaz-v0`: unknown task .*pointmaze-umaze-v0"),
        ({"variants": {"PnF-Qgard": None}}, r"key `variants.PnF-Qgard`: unknown variant .*PnF-Qgrad"),
        ({"variants": {"X": {"algo": "cql"}}}, r"key `variants.X.algo`: unknown algorithm"),
        ({"variants": {"PnF-Qgrad": {"hyperparams": {"n_stepz": 2}}}}, r"'n_stepz' is not a parameter of COMBOPnF"),
        ({"hyperparams": {"rollout_lenght": 2}}, r"'rollout_lenght' is not a parameter"),
        ({"budget": {"n_timesteps": 0, "eval_freq": 10, "eval_episodes": 1}}, r"key `budget.n_timesteps` must be a positive"),
        ({"budget": {"n_timesteps": 100, "eval_freq": -5, "eval_episodes": 1}}, r"key `budget.eval_freq` must be a positive"),
        ({"budget": {"n_timesteps": 100, "eval_freq": 10}}, r"key `budget.eval_episodes` is missing"),
        ({"resources": {"cpus_per_run": 0}}, r"key `resources.cpus_per_run` must be a positive"),
        ({"seeds": [0, -1]}, r"key `seeds`"),
        ({"sedes": 3}, r"key `sedes` is unknown .*seeds"),
        # what the typed shape (sb3_pnf/study/schema.py) states: YAML's `true` is no count, 1.5 no integer, a rule a name
        ({"budget": {"n_timesteps": 100, "eval_freq": True, "eval_episodes": 1}}, r"`budget.eval_freq` must be a positive"),
        ({"resources": {"max_attempts": 1.5}}, r"key `resources.max_attempts` must be a positive integer, got 1.5"),
        ({"tuning": {"maze": {"tasks": [TASK], "select": 3, "variants": ["COMBO"]}}}, r"`tuning.maze.select`: unknown .*3"),
        ({"variants": {"COMBO": {"hyperparmas": {}}}}, r"`variants.COMBO.hyperparmas` is unknown .*'hyperparams'.*Allowed: a"),
        # a dataset file is used as it is: a size for it would be ignored
        ({"tasks": {TASK: {"dataset": "/data/maze.hdf5", "dataset_steps": 5000}}},
         r"task pointmaze-umaze-v0\): dataset_steps=5000 only apply to generated datasets.*'/data/maze.hdf5'"),
    ],
)
def test_bad_study_files_are_refused_naming_file_and_key(tmp_path: Path, changes: dict, message: str) -> None:
    path = write_study(tmp_path / "bad.yml", **changes)
    with pytest.raises(StudyError, match=message) as error:
        load_study(path)
    assert str(path) in str(error.value)


def test_folder_of_another_study_is_refused_unless_forced(tmp_path: Path) -> None:
    first = load_study(write_study(tmp_path / "a.yml"))
    StudyFolder(tmp_path / "out", first).prepare()
    other = load_study(write_study(tmp_path / "b.yml", seeds=[0, 1, 2]))
    with pytest.raises(StudyError, match="--force"):
        StudyFolder(tmp_path / "out", other).prepare()
    StudyFolder(tmp_path / "out", other).prepare(force=True)
    assert json.loads((tmp_path / "out" / "study.json").read_text())["fingerprint"] == other.fingerprint


def test_unreachable_ray_address_fails_fast(tmp_path: Path) -> None:
    start = time.perf_counter()
    with pytest.raises(StudyError, match=r"No Ray cluster answers at 127\.0\.0\.1:9"):
        _check_address("127.0.0.1:9")
    with pytest.raises(StudyError, match="not HOST:PORT"):
        _check_address("somewhere")
    assert time.perf_counter() - start < 15


def test_shipped_study_files_are_valid() -> None:
    root = Path(__file__).resolve().parent.parent / "studies"
    paper, cpu = load_study(root / "paper.yml"), load_study(root / "cpu.yml")
    assert len(paper.seeds) == 6 and paper.budget.n_timesteps == 1_000_000 and len(paper.evaluation_tasks) == 18
    # the paper tunes per domain on Maze2D-Medium, Pen-Human and walker2d-medium-replay
    assert {g.tasks for g in paper.tuning.values()} == {
        ("pointmaze-medium-v0",),
        ("pen-human-v0",),
        ("walker2d-medium-replay-v0",),
    }
    check_tuning_seeds(paper)  # `run` and `--dry-run` refuse a study whose choice would be judged on its tuning runs
    assert len(paper.runs) + sum(len(w.seeds) for w in paper.waiting) == 1104  # the count docs/study.md gives
    # v3: the paper's Table 1 protocol, tuned once on walker2d medium-replay with seeds no evaluation run uses
    assert cpu.evaluation_tasks == ["walker2d-medium-replay-v0", "pen-expert-v0", "pointmaze-umaze-v0"]
    assert {"COMBO", "PnF-Qgrad", "PnF-Rand", "Filter only", "Perturb only"} <= set(cpu.variants) and len(cpu.seeds) == 5
    (group,) = cpu.tuning.values()
    assert group.tasks == ("walker2d-medium-replay-v0",) and set(group.transfer_to) == set(cpu.evaluation_tasks)
    assert not set(group.seeds) & set(cpu.seeds)
    check_tuning_seeds(cpu)
    grid = dict(group.variants["PnF-Qgrad"].grid)
    assert set(grid["delta_max"]) == {0.01, 0.1, 0.5} and set(grid["n_steps"]) == {1, 4}
    assert dict(group.variants["PnF-Rand"].grid) == {"delta_max": (0.1, 0.5)}
    assert cpu.max_wall_hours == 24
    # v2 stays readable from its folder, though its tuning seeds were evaluation seeds on walker2d
    v2 = load_study(root.parent / "results" / "cpu-v2" / "study.yml")
    with pytest.raises(StudyError, match=r"tuning\.mujoco\.seeds"):
        check_tuning_seeds(v2)


def test_dry_run_lists_runs_and_estimates_time(tmp_path: Path, capsys) -> None:
    from sb3_pnf.study.__main__ import main

    main(["run", str(write_study(tmp_path / "tiny.yml")), "--dry-run"])
    printed = capsys.readouterr().out
    assert "4 runs of 200 gradient steps" in printed and "PnF-Qgrad" in printed and "Estimated:" in printed
    assert re.search(r"Estimated: \d+(h\d+)?m\d*s? of run time", printed)
    # one progress line per measured configuration (COMBO and PnF-Qgrad: two)
    assert re.findall(r"\[(\d)/(\d)\] \S+ · (\S+): [\d.]+ ms per gradient step", printed) == [
        ("1", "2", "COMBO"),
        ("2", "2", "PnF-Qgrad"),
    ]


def test_node_check_timeout_comes_from_the_environment(monkeypatch) -> None:
    from sb3_pnf.study.runner import NODE_CHECK_TIMEOUT_S, _node_check_timeout

    monkeypatch.delenv("SB3_PNF_NODE_CHECK_TIMEOUT_S", raising=False)
    assert _node_check_timeout() == NODE_CHECK_TIMEOUT_S
    monkeypatch.setenv("SB3_PNF_NODE_CHECK_TIMEOUT_S", "240")
    assert _node_check_timeout() == 240.0
    for bad in ("0", "-5", "soon", "nan"):
        monkeypatch.setenv("SB3_PNF_NODE_CHECK_TIMEOUT_S", bad)
        with pytest.raises(StudyError, match=rf"SB3_PNF_NODE_CHECK_TIMEOUT_S='{bad}' is not a positive number"):
            _node_check_timeout()


@pytest.mark.slow
def test_sigterm_stops_the_driver_as_ctrl_c_does(tmp_path: Path) -> None:
    """`kill PID` (the way to stop a driver started with `&`): the lock released, the resume command printed, no Ray
    stack dump, exit status 128 + SIGTERM, and the folder continues where it was."""
    import os
    import signal
    import subprocess
    import sys
    import threading

    np.savez(tmp_path / "maze.npz", **collect_random_transitions(TASK, 2000))
    study_file = write_study(
        tmp_path / "long.yml",
        tasks={TASK: {"dataset": str(tmp_path / "maze.npz")}},
        variants={"COMBO": None},
        seeds=[0],
        budget={"n_timesteps": 100_000, "eval_freq": 50_000, "eval_episodes": 1, "checkpoint_freq": 100},
    )
    out = tmp_path / "out"
    command = [sys.executable, "-m", "sb3_pnf.study", "run", str(study_file), "--out", str(out), "--num-cpus", "1"]
    driver = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ)
    printed = []
    watchdog = threading.Timer(600, driver.kill)  # a driver that never prints would hang the loop below
    watchdog.start()
    try:
        for line in driver.stdout:  # the first progress line comes once the jobs are submitted
            printed.append(line)
            if line.startswith("[study"):
                break
        time.sleep(2)  # inside `ray.wait`, which turns the handler's exception into a plain KeyboardInterrupt
        driver.send_signal(signal.SIGTERM)
        rest, _ = driver.communicate(timeout=180)  # ray.shutdown is slow on a busy machine
    finally:
        watchdog.cancel()
        if driver.poll() is None:
            driver.kill()
    printed = "".join(printed) + rest
    assert driver.returncode == 128 + signal.SIGTERM, printed
    assert "Stopped (SIGTERM)" in printed and f"run {study_file} --out {out} --num-cpus 1" in printed
    assert "SIGTERM received" not in printed and "Traceback" not in printed
    assert not (out / "driver.json").exists()  # the lock's holder record: released
    study = load_study(study_file)
    assert not StudyFolder(out, study).is_done(study.runs[0])
