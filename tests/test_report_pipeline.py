"""The study report's steps one by one (sb3_pnf.study.report: collect → statistics → conclusions, figures), each on a
small hand-made folder, table or set of numbers whose answer is known; no study is run."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report import conclusions
from sb3_pnf.study.report.collect import COLUMNS, collect_results, evaluation_stage, results_frame, write_results_csv
from sb3_pnf.study.report.scale import PAPER_STEPS, study_scale
from sb3_pnf.study.report.statistics import aggregate_gate, floor_tasks, paired_comparisons
from sb3_pnf.study.spec import Study, load_study

T_975_2DF = 4.302652729911275  # Student t, 97.5 % quantile, 2 degrees of freedom


# ---------------------------------------------------------------------------------------------------- collect
def test_collect_gives_the_tidy_columns_one_row_per_planned_run(tmp_path: Path) -> None:
    study_file = tmp_path / "hand.yml"
    study_file.write_text(
        yaml.safe_dump(
            {
                "name": "hand",
                "description": "Hand-made runs.",
                "tasks": {"pointmaze-umaze-v0": {"dataset_steps": 2000}},
                "variants": {"COMBO": None, "PnF-Qgrad": None},
                "seeds": [0, 1],
                "budget": {"n_timesteps": 200, "eval_freq": 100, "eval_episodes": 2},
            }
        )
    )
    study = load_study(study_file)
    folder = StudyFolder(tmp_path / "out", study)
    folder.prepare()
    finished = {("COMBO", 0): 40.0, ("COMBO", 1): 45.0, ("PnF-Qgrad", 0): 60.0}  # PnF-Qgrad seed 1 has not finished
    for spec in study.runs:
        score = finished.get((spec.variant, spec.seed))
        if score is None:
            continue
        path = folder.run_folder(spec)
        path.mkdir(parents=True)
        steps = np.array([100, 200])
        np.savez(path / "normalized_scores.npz", timesteps=steps, mean=np.array([score / 2, score]), stderr=np.ones(2))
        np.savez(path / "dataset_q.npz", timesteps=steps, dataset_q=np.array([-1.0, -score / 10]))
        (path / "final_evaluation.json").write_text(json.dumps({"normalized_score_mean": score, "timesteps": 200}))
        folder.write_state(spec, status="done")

    frame = results_frame(collect_results(folder))
    assert list(frame.columns) == list(COLUMNS) and len(frame) == 4
    assert frame["finished"].tolist() == [True, True, True, False]  # the study's order: COMBO 0, 1, PnF-Qgrad 0, 1
    assert frame["final_score"].tolist()[:3] == [40.0, 45.0, 60.0] and math.isnan(frame["final_score"].iloc[3])
    assert frame["final_dataset_q"].iloc[2] == pytest.approx(-6.0)
    # unfinished runs have no step count (a nullable column), runs without PnF statistics no moves
    assert str(frame["steps"].dtype) == "Int64" and frame["steps"].iloc[0] == 200 and pd.isna(frame["steps"].iloc[3])
    assert frame["pnf_mean_distance"].isna().all()
    # the CSV names the run folders relative to the study folder
    write_results_csv(frame, tmp_path / "RESULTS.csv", root=tmp_path / "out")
    written = pd.read_csv(tmp_path / "RESULTS.csv")
    assert list(written.columns) == list(COLUMNS)
    assert not written["run_folder"].dropna().str.startswith("/").any()
    assert (tmp_path / "out" / written["run_folder"].iloc[0]).is_dir()


def _log_pnf_rollouts(
    folder: Path, shortfalls: list[float], n_aug: float = 100.0, first: int = 1, run: str = "COMBO_1"
) -> None:
    """
    A run's TensorBoard events of PnF's statistics at each rollout (from step ``first`` thousand), written by SB3's own
    logger; a rollout whose filter kept nothing (shortfall ``n_aug``) logs a move of 0, as PnF does.
    """
    from stable_baselines3.common.logger import configure

    logger = configure(str(folder / "tb" / "task" / run), ["tensorboard"])
    for step, shortfall in enumerate(shortfalls, start=first):
        logger.record("pnf/mean_l2_distance", 0.0 if shortfall >= n_aug else 0.1 * step)
        logger.record("pnf/acceptance_rate", 0.5 / step)
        logger.record("pnf/shortfall", shortfall)
        logger.record("pnf/n_aug", n_aug)
        logger.dump(step * 1000)
    logger.close()


def test_pnf_summary_gives_the_share_of_augmented_starts_that_were_perturbed(tmp_path: Path) -> None:
    from sb3_pnf.analysis.pnf_log import PNF_SUMMARY, pnf_summary

    _log_pnf_rollouts(tmp_path, [0.0, 20.0, 90.0])  # the filter keeps fewer candidates as training goes on
    summary = pnf_summary(tmp_path)
    assert summary["final_distance"] == pytest.approx(0.3) and summary["mean_distance"] == pytest.approx(0.2)
    assert summary["perturbed_share"] == pytest.approx((1.0 + 0.8 + 0.1) / 3)
    assert summary["final_perturbed_share"] == pytest.approx(0.1)
    # a summary kept by an older version, without the share, is read again from the events that are still there
    (tmp_path / PNF_SUMMARY).write_text(json.dumps({"mean_distance": 9.0, "final_distance": 9.0}))
    assert pnf_summary(tmp_path)["final_perturbed_share"] == pytest.approx(0.1)
    # without the events (they are not committed) the kept summary is what there is
    for events in (tmp_path / "tb").glob("**/events.out.tfevents.*"):
        events.unlink()
    assert pnf_summary(tmp_path)["final_perturbed_share"] == pytest.approx(0.1)


def test_pnf_summary_leaves_out_rollouts_that_kept_nothing_and_counts_a_replayed_step_once(tmp_path: Path) -> None:
    from sb3_pnf.analysis.pnf_log import pnf_summary

    # rollouts 1–4; the third kept nothing (its logged move is 0); the run was resumed at 2 and replayed 3 and 4, the
    # second time keeping some at 3 and nothing at 4
    _log_pnf_rollouts(tmp_path, [0.0, 50.0, 100.0, 20.0])
    _log_pnf_rollouts(tmp_path, [10.0, 100.0], first=3, run="COMBO_2")
    summary = pnf_summary(tmp_path)
    # steps 1, 2, 3 (replayed: 0.3 kept), 4 (replayed: nothing kept): the moves of 1, 2 and 3 only
    assert summary["mean_distance"] == pytest.approx((0.1 + 0.2 + 0.3) / 3)
    assert summary["final_distance"] == pytest.approx(0.3) and summary["kept_rollouts"] == pytest.approx(0.75)
    assert summary["perturbed_share"] == pytest.approx((1.0 + 0.5 + 0.9 + 0.0) / 4)  # each step once
    assert summary["final_perturbed_share"] == pytest.approx(0.0)


def test_perturbation_section_names_the_variants_that_augment_mostly_with_seen_states() -> None:
    from sb3_pnf.study.report.markdown import perturbation_section

    def frame(final_shares: list[float]) -> pd.DataFrame:
        n = len(final_shares)
        return pd.DataFrame(
            {"task": ["t"] * n, "variant": ["PnF-Qgrad"] * n, "finished": [True] * n, "pnf_mean_distance": [0.4] * n,
             "pnf_final_distance": [0.5] * n, "pnf_acceptance_rate": [0.02] * n, "pnf_perturbed_share": [0.6] * n,
             "pnf_final_perturbed_share": final_shares}
        )  # fmt: skip

    text = "\n".join(perturbation_section(frame([0.1, 0.3])))
    # a move to three significant digits and its s.e. to the same decimal
    row = "| t | PnF-Qgrad | 0.400 ± 0.000 (2) | 0.500 ± 0.000 (2) | 0.02 ± 0.00 (2) | 0.60 ± 0.00 (2) | 0.20 ± 0.10 (2) |"
    assert row in text
    assert "fewer than half of the augmented start states were perturbed states" in text
    assert "PnF-Qgrad on t (0.20, 2 runs)" in text
    assert "fewer than half" not in "\n".join(perturbation_section(frame([0.9, 0.7])))
    assert "PnF-Qgrad on t (0.003, 1 run)" in "\n".join(perturbation_section(frame([0.003])))  # not 0.00, as if none
    # a run from before the share was recorded: shown as not recorded, no sentence
    assert "| — |" in "\n".join(perturbation_section(frame([math.nan]).assign(pnf_perturbed_share=math.nan)))
    # the controls: what one lacks by construction reads n/a, not the 1.00 its logs hold
    from types import SimpleNamespace

    study = SimpleNamespace(runs=[SimpleNamespace(task="t", variant="Filter only", hyperparams={"perturbation": "none"}),
                                  SimpleNamespace(task="t", variant="Perturb only",
                                                  hyperparams={"use_filter": False, "f_aug": 0.5})])  # fmt: skip
    controls = pd.concat([frame([1.0]).assign(variant="Filter only", pnf_mean_distance=0.0, pnf_final_distance=0.0),
                          frame([1.0]).assign(variant="Perturb only", pnf_acceptance_rate=1.0)])  # fmt: skip
    text = "\n".join(perturbation_section(controls, study))
    assert "| t | Filter only | 0 (1) | 0 (1) | 0.02 (1) | n/a (perturbs nothing) | n/a (perturbs nothing) |" in text
    assert "| t | Perturb only | 0.400 (1) | 0.500 (1) | n/a (no filter) | 0.60 (1) | 1.00 (1) | 0.5 |" in text
    # Filter only augments too (its filter re-selects among seen states), at the default f_aug it does not set
    assert "| t | Filter only | 0 (1) | 0 (1) | 0.02 (1) | n/a (perturbs nothing) | n/a (perturbs nothing) | 0.5 |" in text


def test_the_controls_are_told_apart_by_their_hyperparameters_alone() -> None:
    from sb3_pnf.pnf.augment import PERTURBATIONS
    from sb3_pnf.study.report.collect import lacks_filter, lacks_perturbation

    assert "none" in PERTURBATIONS  # the vocabulary the helper reads is COMBOPnF's own
    for hyperparams in (None, {}, {"perturbation": "qgrad"}, {"perturbation": "random", "use_filter": True}):
        assert not lacks_perturbation(hyperparams) and not lacks_filter(hyperparams)
    assert lacks_perturbation({"perturbation": "none"}) and not lacks_filter({"perturbation": "none"})
    assert lacks_filter({"use_filter": False}) and not lacks_perturbation({"use_filter": False})
    # the study's own variants, read from its file: only Filter only lacks the perturbation, only Perturb only the
    # filter (its runs wait for the tuning's choice, so its own keys are read from the variant)
    study = load_study(Path(__file__).parents[1] / "studies" / "cpu.yml")
    lacking = {(v.name, lacks_perturbation(v.hyperparams), lacks_filter(v.hyperparams)) for v in study.variants.values()}
    assert {row for row in lacking if row[1] or row[2]} == {("Filter only", True, False), ("Perturb only", False, True)}
    assert all(lacks_perturbation(spec.hyperparams) for spec in study.runs if spec.variant == "Filter only")


def test_reevaluated_section_compares_the_scores_re_evaluated_on_more_episodes() -> None:
    from sb3_pnf.study.report.markdown import reevaluated_section

    frame = pd.DataFrame(
        {"task": ["t"] * 6, "variant": ["COMBO"] * 3 + ["PnF-Qgrad"] * 3, "stage": ["evaluate"] * 6,
         "seed": [0, 1, 2] * 2, "finished": [True] * 6, "final_score": [10.0, 50.0, 20.0, 30.0, 10.0, 40.0],
         "reevaluated_score": [20.0, 22.0, 21.0, 25.0, 26.0, 28.0], "reevaluated_episodes": [200] * 6,
         "dataset": ["d"] * 6, "dynamics": ["f"] * 6}
    )  # fmt: skip
    text = "\n".join(reevaluated_section(frame, "COMBO", reps=200))
    assert "each final model re-evaluated over 200 episodes from its run's own evaluation seed" in text
    # PnF-Qgrad − COMBO on the re-evaluated scores: +5, +4, +7 (on the 20-episode finals: +20, -40, +20)
    assert "| t | PnF-Qgrad | 0, 1, 2 | +5.33 |" in text
    assert reevaluated_section(frame.assign(reevaluated_score=math.nan), "COMBO", reps=200) == []
    assert reevaluated_section(frame.drop(columns=["reevaluated_score"]), "COMBO", reps=200) == []


def test_the_final_evaluations_draw_is_set_against_the_rest_of_the_re_evaluation() -> None:
    from scipy import stats as scipy_stats

    from sb3_pnf.study.report.collect import final_episodes_gap
    from sb3_pnf.study.report.markdown import reevaluated_section
    from sb3_pnf.study.report.statistics import FinalDraw, final_draw

    # the first 20 of 200 episodes are the final evaluation's: 1.0 against 0.0
    assert final_episodes_gap({"scores": [1.0] * 20 + [0.0] * 180}, 20) == pytest.approx(1.0)
    assert math.isnan(final_episodes_gap({"scores": [1.0] * 20}, 20)) and math.isnan(final_episodes_gap({}, 20))
    # two runs per seed, one draw per seed: groups +2, +0.5, +1, all above, from 4 of 6 runs above
    frame = pd.DataFrame(
        {"task": ["t"] * 6, "variant": ["COMBO", "PnF-Qgrad"] * 3, "stage": ["evaluate"] * 6, "seed": [0, 0, 1, 1, 2, 2],
         "finished": [True] * 6, "final_score": [10.0] * 6, "reevaluated_score": [9.0] * 6,
         "reevaluated_episodes": [200] * 6, "final_episodes_gap": [3.0, 1.0, -1.0, 2.0, 4.0, -2.0]}
    )  # fmt: skip
    draw = final_draw(frame)
    p = scipy_stats.binomtest(3, 3, 0.5).pvalue
    assert draw == FinalDraw(runs=6, runs_above=4, mean_gap=pytest.approx(7 / 6), groups=3, groups_above=3, p=p)
    text = "\n".join(reevaluated_section(frame, "COMBO", reps=200))
    assert "the final ones score higher in 4 of 6 runs (mean difference +1.2 normalised)" in text
    assert f"higher in 3 of 3 task-seed groups, two-sided sign test p = {p:.2f}: no sign that the final" in text
    # a sign test that rejects: the final scores are said to lean high
    leaning = conclusions.final_draw_sentence(FinalDraw(20, 18, 3.0, 10, 10, 0.002))
    assert leaning.endswith("the final evaluations drew easier episodes more often than chance gives, so the final "
                            "scores lean high: read them beside these.")  # fmt: skip
    assert final_draw(frame.drop(columns=["final_episodes_gap"])) is None
    assert final_draw(frame.assign(final_episodes_gap=math.nan)) is None


# ---------------------------------------------------------------------------------------------------- statistics
def _frame(scores: dict[str, list[float]], task: str = "t") -> pd.DataFrame:
    """A one-stage tidy table: variant -> its final score per seed (seed = position)."""
    rows = [
        dict(task=task, variant=variant, config="", stage="evaluate", seed=seed, finished=True, final_score=score,
             final_dataset_q=-score, steps=100, dataset="", run_id=f"{task}/{variant}/seed{seed}")
        for variant, values in scores.items()
        for seed, score in enumerate(values)
    ]  # fmt: skip
    return pd.DataFrame(rows)


def test_paired_comparison_of_known_differences() -> None:
    # differences +1, +2, +3 on seeds 0, 1, 2: mean 2, s = 1, t interval 2 ± t(0.975, 2 df) / sqrt(3)
    frame = _frame({"COMBO": [10.0, 20.0, 30.0], "PnF-Qgrad": [11.0, 22.0, 33.0]})
    row = paired_comparisons(frame, "COMBO", reps=500).iloc[0]
    half = T_975_2DF / math.sqrt(3)
    assert (row["variant"], row["seeds"], row["n"]) == ("PnF-Qgrad", [0, 1, 2], 3)
    assert row["mean"] == pytest.approx(2.0)
    assert (row["t_low"], row["t_high"]) == pytest.approx((2.0 - half, 2.0 + half), rel=1e-9)
    # exact sign flips: of the 8, only "all +" and "all −" reach |mean| 2; only "all +" reaches +2
    assert row["p_two_sided"] == pytest.approx(2 / 8) and row["p_greater"] == pytest.approx(1 / 8)
    # the baseline is not compared with itself, and dataset Q is compared the same way (differences −1, −2, −3)
    q = paired_comparisons(frame, "COMBO", key="final_dataset_q", reps=500)
    assert q["variant"].tolist() == ["PnF-Qgrad"] and q["mean"].iloc[0] == pytest.approx(-2.0)


def test_the_comparisons_of_a_task_share_their_decimals() -> None:
    from sb3_pnf.study.report import markdown

    # on t a small difference (+0.3) beside a large one (+30): one precision for the task's rows, that of the widest;
    # task u has only the small one, so keeps its own
    t = _frame({"COMBO": [0.0, 0.0, 0.0], "PnF-Qgrad": [0.2, 0.3, 0.4], "PnF-Rand": [20.0, 30.0, 40.0]})
    u = _frame({"COMBO": [0.0, 0.0, 0.0], "PnF-Qgrad": [0.2, 0.3, 0.4]}, task="u")
    table = paired_comparisons(pd.concat([t, u], ignore_index=True), "COMBO", reps=200)
    assert dict(zip(zip(table["task"], table["variant"]), table["decimals"])) == {
        ("t", "PnF-Qgrad"): 1, ("t", "PnF-Rand"): 1, ("u", "PnF-Qgrad"): 3
    }  # fmt: skip
    text = "\n".join(markdown.paired_section(table, "COMBO", "Final normalised score"))
    assert "| t | PnF-Qgrad | 0, 1, 2 | +0.3 |" in text and "| t | PnF-Rand | 0, 1, 2 | +30.0 |" in text
    assert "| u | PnF-Qgrad | 0, 1, 2 | +0.300 |" in text
    # the questions' sentences write a difference as its row does
    row = table[(table["task"] == "t") & (table["variant"] == "PnF-Qgrad")].iloc[0]
    assert conclusions.paired_answer(row, "PnF-Qgrad", "COMBO", "q", "t").startswith("* PnF-Qgrad − COMBO, q, on t: +0.3, ")


def test_aggregate_gate_and_floor_on_hand_made_tables() -> None:
    two = aggregate_gate(_frame({"COMBO": [1.0, 2.0], "PnF-Qgrad": [3.0, 4.0]}))
    assert not two.open and two.seeds == [] and two.short == {("t", "COMBO"): 2, ("t", "PnF-Qgrad"): 2}
    five = aggregate_gate(_frame({"COMBO": [1.0] * 5, "PnF-Qgrad": [3.0] * 5}))
    assert five.open and five.seeds == [0, 1, 2, 3, 4] and five.variants == ["COMBO", "PnF-Qgrad"]
    # a task where both variants' means stay below 10 is at the floor; one where a mean reaches it is not
    low = _frame({"COMBO": [2.0, 4.0], "PnF-Qgrad": [6.0, 8.0]}, task="low")
    high = _frame({"COMBO": [2.0, 4.0], "PnF-Qgrad": [9.0, 11.0]}, task="high")
    found = floor_tasks(evaluation_stage(pd.concat([low, high], ignore_index=True)))
    assert found == [{"task": "low", "variants": 2, "best": "PnF-Qgrad", "best_mean": 7.0}]


# ---------------------------------------------------------------------------------------------------- conclusions
def _comparison(mean: float, half: float, p: float, n: int = 5) -> dict[str, float]:
    return {"n": n, "mean": mean, "t_low": mean - half, "t_high": mean + half, "p_two_sided": p, "confidence": 0.95}


RESOLVED_HIGHER = _comparison(5.0, 2.0, 0.0625)  # interval [3, 7]: every seed above, p at its 5-seed minimum
RESOLVED_LOWER = _comparison(-5.0, 2.0, 0.0625)  # [-7, -3]
UNRESOLVED = _comparison(1.0, 4.0, 0.5)  # [-3, 5]


@pytest.mark.parametrize(
    ("comparison", "expected"),
    [(RESOLVED_HIGHER, "PnF-Qgrad *higher*"), (RESOLVED_LOWER, "PnF-Qgrad *lower*"), (UNRESOLVED, "not resolved"),
     (None, "no paired seed yet"), (_comparison(5.0, 0.0, 1.0, n=1), "one seed only")],
)  # fmt: skip
def test_verdict(comparison: dict[str, float] | None, expected: str) -> None:
    assert conclusions.verdict(comparison, "PnF-Qgrad") == expected


@pytest.mark.parametrize(
    ("comparison", "said", "not_said"),
    [
        (RESOLVED_HIGHER, "PnF-Qgrad is higher (the t interval excludes 0; every seed agrees in sign", "lower"),
        (RESOLVED_LOWER, "PnF-Qgrad is lower (the t interval excludes 0", "higher"),
        (UNRESOLVED, "no difference resolved at this number of seeds", "excludes 0"),
    ],
)
def test_paired_answer(comparison: dict[str, float], said: str, not_said: str) -> None:
    text = conclusions.paired_answer(comparison, "PnF-Qgrad", "COMBO", "final normalised score", "t")
    assert text.startswith(f"* PnF-Qgrad − COMBO, final normalised score, on t: {comparison['mean']:+.2f}, 95 % t interval")
    assert said in text and not_said not in text and "over 5 paired seeds" in text


def test_a_descriptive_comparison_gives_a_direction_not_a_verdict() -> None:
    marked = "descriptive: the pilot's curve had not settled"
    text = conclusions.paired_answer(RESOLVED_LOWER, "PnF-Qgrad", "COMBO", "q", "t", descriptive=marked)
    assert f"on t — {marked}: " in text
    assert "PnF-Qgrad ended lower, a direction read before the curves settled, not a verdict" in text
    assert "PnF-Qgrad is lower" not in text


def test_paired_answer_says_what_the_sign_flip_test_adds() -> None:
    confirmed = conclusions.paired_answer(_comparison(5.0, 2.0, 0.002, n=10), "A", "B", "q", "t")
    assert "; so does the sign-flip test)" in confirmed
    disagree = conclusions.paired_answer(_comparison(5.0, 2.0, 0.3), "A", "B", "q", "t")
    assert "not every seed's difference has its sign, and the sign-flip test does not confirm it" in disagree
    one = conclusions.paired_answer(_comparison(5.0, 0.0, 1.0, n=1), "A", "B", "q", "t")
    assert one == "* A − B, q, on t: +5.00 from one seed: no interval, no conclusion."
    crossed = conclusions.paired_answer({**UNRESOLVED, "other_copy_seeds": [2]}, "A", "B", "q", "t")
    assert "(seed 2 left out: its two runs were trained on different copies of the dataset or fits of the dynamics)" in crossed


@pytest.mark.parametrize(
    ("comparison", "said"),
    [(RESOLVED_HIGHER, "PnF-Rand is higher"), (RESOLVED_LOWER, "PnF-Rand is lower"),
     (UNRESOLVED, "no difference resolved")],
)  # fmt: skip
def test_distance_answer(comparison: dict[str, float], said: str) -> None:
    text = conclusions.distance_answer(comparison, "PnF-Rand", "COMBO", "median distance", "t")
    low, high = comparison["t_low"], comparison["t_high"]
    assert said in text and f"{comparison['mean']:+.2f}, 95 % t interval [{low:+.2f}, {high:+.2f}]" in text


def test_distance_difference_and_interval_share_their_decimals() -> None:
    """Three significant digits of the widest of the three, for all three: not +0.287 beside +1.4."""
    small = {"n": 2, "mean": 0.287, "t_low": -0.826, "t_high": 1.4, "p_two_sided": 0.3, "confidence": 0.95}
    assert "+0.29, 95 % t interval [-0.83, +1.40]" in conclusions.distance_answer(small, "A", "B", "d", "t")
    assert conclusions.where_text("t", small, conclusions.interval_format(small)) == "t (2: +0.29 [-0.83, +1.40])"
    tiny = {**small, "mean": -0.00767, "t_low": -0.789, "t_high": 0.773}
    assert "-0.008, 95 % t interval [-0.789, +0.773]" in conclusions.distance_answer(tiny, "A", "B", "d", "t")


def test_summary_waiting_and_missing_distance_sentences() -> None:
    verdicts = {conclusions.verdict(RESOLVED_HIGHER, "A"): ["t (5)"], conclusions.WAITS: ["w"]}
    summary = conclusions.summary_line("Q1", "A", "B", "q", verdicts)
    assert summary == "* Q1 · A vs B, q: A *higher* on t (5); waits for tuning on w."
    assert conclusions.waiting_answer("A", "B", "q", "w") == "* A − B, q, on w: waits for the tuning choice."
    absent = conclusions.missing_distances_answer("A", "COMBO", "q", "t", ["COMBO"])
    assert "(COMBO: no model of a finished run on this machine, none recorded)" in absent
    apart = conclusions.missing_distances_answer("A", "COMBO", "q", "t", [])
    assert "(they are known for different seeds)" in apart


def test_scale_sentence_says_reduced_only_of_what_the_study_reduced(tmp_path: Path) -> None:
    def study(hyperparams: str, task_settings: str = "{}") -> Study:
        path = tmp_path / "s.yml"
        path.write_text(
            f"name: s\ntasks:\n  pointmaze-umaze-v0: {task_settings}\nvariants:\n  COMBO: {{}}\nseeds: [0]\n"
            f"hyperparams: {hyperparams}\nbudget: {{n_timesteps: 1000, eval_freq: 500, eval_episodes: 2}}\n"
        )
        return load_study(path)

    full = conclusions.scale_sentence(1_000_000, PAPER_STEPS, *study_scale(study("{}")))
    assert full == (
        "Scale: these runs are 1,000,000 gradient steps per run, at this package's COMBO defaults, "
        "on datasets of their recipes' full size."
    )
    reduced = study("{policy_kwargs: {net_arch: [64, 64]}, batch_size: 256}", "{dataset_steps: 200000}")
    small = conclusions.scale_sentence(100_000, PAPER_STEPS, *study_scale(reduced))
    assert small.startswith("Scale: these runs are 100,000 gradient steps per run against the paper's 500 epochs (read as "
                            "500,000 at 1,000 steps an epoch)")  # fmt: skip
    # only what differs is named: the batch is COMBO's default here
    assert "(each as the study set it, against this package's default, not the paper's: actor and critic 64 × 64 against " \
        "256 × 256 × 256)" in small and "batch" not in small
    # the optimiser's settings too (study v3's critic learns at 1e-3, COMBO's default is 3e-4)
    faster = conclusions.scale_sentence(100_000, PAPER_STEPS, *study_scale(study("{learning_rate: 0.001}")))
    assert ": critic learning rate 0.001 against 0.0003)" in faster and "actor learning rate" not in faster
    # how conservative the critic is, and a capped dynamics fit (study v3: 0.5 and 30 epochs)
    v3 = conclusions.scale_sentence(100_000, PAPER_STEPS, *study_scale(study("{cql_weight: 0.5, dynamics_max_epochs: 30}")))
    assert ": CQL weight 0.5 against 1; dynamics fit epochs at most 30 against early stopping only)" in v3
    assert "on reduced datasets (pointmaze-umaze-v0 200,000 of its recipe's 1,000,000 transitions)" in small
    assert small.endswith("an answer holds at that scale, not at the paper's.")
    unknown = conclusions.scale_sentence(40_000, PAPER_STEPS)  # without the study: the budget alone
    assert unknown.startswith("Scale: these runs are 40,000 gradient steps per run against the paper's")
    assert "COMBO" not in unknown


def test_floor_scale_and_aggregate_notes() -> None:
    floor = conclusions.floor_sentence("low", 2, "PnF-Qgrad", 7.04, 10.0)
    assert floor.startswith("At the floor on low: no variant's mean final score reaches 10 (") and "PnF-Qgrad's, 7.0)" in floor
    assert floor.endswith("its dataset Q-value comparisons still say what PnF did to the critic.")
    unsettled = conclusions.floor_sentence("low", 2, "PnF-Qgrad", 7.04, 10.0, q_unsettled=True)
    assert unsettled.endswith("dataset Q-value comparisons are descriptive too (the pilot's dataset-Q curve had not settled).")
    few = aggregate_gate(_frame({"COMBO": [1.0, 2.0], "PnF-Qgrad": [3.0, 4.0]}))
    note = conclusions.no_aggregates_note(few)
    assert "at least 5 finished runs" in note and "t × COMBO: 2; t × PnF-Qgrad: 2" in note
    nowhere = aggregate_gate(pd.concat([_frame({"COMBO": [1.0]}), _frame({"PnF-Qgrad": [1.0]}, task="u")]))
    assert conclusions.no_aggregates_note(nowhere) == "No rliable aggregates: no variant runs on every task."
    assert "below 10 paired seeds it is narrower than the t interval" in conclusions.narrow_bootstrap_note(10)


def test_only_conclusions_writes_judgements() -> None:
    """The verdicts' wording lives in one module: the other steps of the report place its sentences, never write them."""
    package = Path(conclusions.__file__).parent
    judgements = ("no difference resolved", "the t interval excludes 0", "At the floor on", "not certainty",
                  "an answer holds at that scale", "No rliable aggregates", "too narrow: read the t interval")  # fmt: skip
    for module in package.glob("*.py"):
        text = module.read_text()
        for phrase in judgements:
            assert (phrase in text) == (module.name == "conclusions.py"), (module.name, phrase)


# ---------------------------------------------------------------------------------------------------- figures
def test_performance_profile_figure_draws_one_line_per_variant() -> None:
    pytest.importorskip("rliable")
    from sb3_pnf.analysis.plots import pyplot
    from sb3_pnf.study.report.figures import improvement_figure, profiles_figure
    from sb3_pnf.study.report.statistics import rliable_aggregates

    rng = np.random.default_rng(0)
    matrices = {name: rng.uniform(0.0, 1.0, size=(5, 2)) for name in ("COMBO", "PnF-Qgrad", "PnF-Rand")}
    agg = rliable_aggregates(matrices, "COMBO", reps=50)
    fig = profiles_figure(agg, "caption")
    try:
        (ax,) = fig.axes
        assert len(ax.lines) == 3  # one profile per variant (the CI bands are patches, not lines)
        legend = ax.get_legend()
        assert [t.get_text() for t in legend.get_texts()] == ["COMBO", "PnF-Qgrad", "PnF-Rand"]
        # each legend entry is the line of its variant, not a CI band (same colour as the line it names)
        assert [h.get_color() for h in legend.legend_handles] == [line.get_color() for line in ax.lines]
        # the thresholds reach the highest score observed, drawn as normalised scores
        assert ax.lines[0].get_xdata()[-1] == pytest.approx(100 * max(m.max() for m in matrices.values()))
    finally:
        pyplot().close(fig)
    # each probability-of-improvement bar has its variant's colour in the aggregates figure (rliable's own colours
    # follow the pairs' order, which gave PnF-Rand PnF-Qgrad's colour there)
    from matplotlib.colors import to_rgb

    from sb3_pnf.study.report.figures import aggregates_figure, sns_palette

    figures = [aggregates_figure(agg, "c"), improvement_figure(agg, "c")]
    try:
        bars = {patch.get_y(): to_rgb(patch.get_facecolor()) for patch in figures[1].axes[0].patches}
        colours = [bars[y] for y in sorted(bars)]  # rliable draws pair i at y = i - height / 2
        pairs = list(agg["poi"])
        x_variants = [pair.split(",")[0] for pair in pairs]
        aggregate_colours = {to_rgb(patch.get_facecolor()) for patch in figures[0].axes[0].patches}
        assert len(colours) == len(pairs) == 2 and colours[0] != colours[1]
        assert set(colours) <= aggregate_colours
        names = list(agg["points"])
        palette = [to_rgb(c) for c in sns_palette()]
        assert colours == [palette[names.index(x)] for x in x_variants]
    finally:
        for fig in figures:
            pyplot().close(fig)
    # without the baseline among the variants nothing is compared with it: no probability-of-improvement figure
    assert improvement_figure(rliable_aggregates({"PnF-Qgrad": matrices["PnF-Qgrad"]}, "COMBO", reps=50), "c") is None


def test_rliable_aggregates_are_the_same_on_every_call() -> None:
    """The same scores give the same intervals: a report made again from the same folder writes the same numbers."""
    pytest.importorskip("rliable")
    from sb3_pnf.study.report.statistics import rliable_aggregates

    rng = np.random.default_rng(0)
    matrices = {name: rng.uniform(0.0, 1.0, size=(5, 3)) for name in ("COMBO", "PnF-Qgrad", "PnF-Rand")}
    np.random.seed(1)
    before = np.random.get_state()[1].copy()
    first = rliable_aggregates(matrices, "COMBO", reps=200)
    assert (np.random.get_state()[1] == before).all()  # the caller's global generator is left as it was
    np.random.random(10)  # whatever else drew from it in between
    second = rliable_aggregates(matrices, "COMBO", reps=200)
    for key in ("intervals", "poi_ci", "profile_cis"):
        for name in first[key]:
            np.testing.assert_array_equal(np.asarray(first[key][name]), np.asarray(second[key][name]), err_msg=key)
    third = rliable_aggregates(matrices, "COMBO", reps=200, seed=1)
    assert not np.array_equal(np.asarray(third["intervals"]["COMBO"]), np.asarray(first["intervals"]["COMBO"]))


def test_the_aggregates_figure_keeps_its_axis_labels_off_the_tick_labels() -> None:
    pytest.importorskip("rliable")
    from sb3_pnf.analysis.plots import pyplot
    from sb3_pnf.study.report.figures import aggregates_figure, improvement_figure
    from sb3_pnf.study.report.statistics import rliable_aggregates

    rng = np.random.default_rng(0)
    matrices = {name: rng.uniform(0.4, 0.6, size=(5, 3)) for name in ("COMBO", "PnF-Qgrad", "PnF-Rand")}
    agg = rliable_aggregates(matrices, "COMBO", reps=50)
    for fig in (aggregates_figure(agg, "c"), improvement_figure(agg, "c")):
        try:
            renderer = fig.canvas.get_renderer()
            fig.canvas.draw()
            shown = [ax for ax in fig.axes if ax.xaxis.get_visible()]  # not the twin axes of the improvement figure
            texts = [t for t in fig.texts if t.get_text()]  # labels drawn on the figure, not on an axes
            labels = [ax.xaxis.label for ax in shown if ax.get_xlabel()] + texts
            assert labels, "no x label drawn"
            for label in labels:
                box = label.get_window_extent(renderer)
                for ax in shown:
                    for tick in ax.get_xticklabels():
                        if tick.get_text():
                            assert not box.overlaps(tick.get_window_extent(renderer)), (label.get_text(), tick.get_text())
        finally:
            pyplot().close(fig)


def test_multiplicity_adjustment_on_hand_made_p_values() -> None:
    from sb3_pnf.study.report.statistics import multiplicity

    # Holm: sorted p x (m - rank), running max; BH: p x m / rank, running min from the top (known values)
    p = [0.01, 0.04, 0.03, 0.005, float("nan")]
    counts = multiplicity(p)
    holm = [h for _, h, _ in counts.adjusted]
    bh = [b for _, _, b in counts.adjusted]
    np.testing.assert_allclose(holm[:4], [0.03, 0.06, 0.06, 0.02])
    np.testing.assert_allclose(bh[:4], [0.02, 0.04, 0.04, 0.02])
    assert np.isnan(holm[4]) and counts.n == 4 and (counts.unadjusted, counts.holm, counts.bh) == (4, 2, 4)
    text = conclusions.multiplicity_sentences(counts, ["a", "b", "c", "d", "e"])[0]
    assert "make 4 comparisons" in text and "4 resolve unadjusted" in text and "2 hold under Holm's" in text
    assert "where chance alone would give about 0.20 (4 × 0.05)" in text  # not rounded to one decimal
    assert ": a; d; under Benjamini–Hochberg only: b; c." in text
    # none with two seeds: the count is said, not left out (issue: "the number of comparisons stated")
    assert conclusions.multiplicity_sentences(multiplicity([float("nan")]), ["x"], descriptive=2) == [
        "Multiplicity: none of the comparisons these answers count has two paired seeds yet; the 2 descriptive ones "
        "with two or more are left out; nothing to adjust."
    ]


def test_t_pvalue_matches_scipy_ttest() -> None:
    from scipy import stats as scipy_stats

    from sb3_pnf.common.stats import paired_comparison
    from sb3_pnf.study.report.statistics import t_pvalue

    a, b = np.array([3.0, 5.0, 4.5, 6.0, 2.5]), np.array([2.0, 4.0, 4.0, 3.0, 2.0])
    row = asdict(paired_comparison(pd.Series(a), pd.Series(b), reps=100, seed=0))
    assert t_pvalue(row) == pytest.approx(scipy_stats.ttest_rel(a, b).pvalue, rel=1e-6)
    assert np.isnan(t_pvalue({**row, "n": 1}))


class _CurveRun:
    """A stand-in run with the two curves the figure reads (steps, values, what the score is)."""

    def __init__(self, offset: float) -> None:
        self.steps = np.arange(1, 6) * 1000
        self.offset = offset
        self.env = "stand-in"

    def score_curve(self):
        return self.steps, self.offset + np.arange(5.0), "normalised score"

    def q_curve(self):
        return self.steps, -self.offset - np.arange(5.0)


def test_curves_figures_hold_at_most_six_lines_per_panel_and_keep_the_legend_off_the_data() -> None:
    from sb3_pnf.analysis.plots import MAX_LINES_PER_PANEL, chunks, learning_curves_figure, pyplot

    groups = {f"config {i}": [_CurveRun(i), _CurveRun(i + 0.5)] for i in range(13)}
    parts = chunks(groups)
    assert [len(p) for p in parts] == [6, 6, 1] and MAX_LINES_PER_PANEL == 6
    for part in parts:
        fig = learning_curves_figure(part, title="t")
        try:
            assert all(len(ax.get_lines()) == len(part) <= MAX_LINES_PER_PANEL for ax in fig.axes)
            colours = [line.get_color() for line in fig.axes[0].get_lines()]
            assert len(set(colours)) == len(colours)  # no colour repeats within a panel
            assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1  # one legend, beside
        finally:
            pyplot().close(fig)
    with pytest.raises(ValueError, match="at most 6"):
        learning_curves_figure(groups)


def test_tuning_figures_cut_each_tuned_variant_evenly_beside_the_baselines_reference() -> None:
    from sb3_pnf.analysis.plots import learning_curves_figure, pyplot
    from sb3_pnf.study.report.figures import _by_tuned_variant, even_chunks

    groups = {f"PnF-Qgrad [delta_max={d}]": [_CurveRun(d)] for d in range(6)}
    groups |= {f"PnF-Rand [delta_max={d}]": [_CurveRun(d)] for d in range(2)}
    qgrad, rand = _by_tuned_variant(groups)
    assert len(qgrad) == 6 and len(rand) == 2 and all(label.startswith("PnF-Rand") for label in rand)
    assert [len(p) for p in even_chunks(qgrad, 5)] == [3, 3] and [len(p) for p in even_chunks(rand, 5)] == [2]
    assert [len(p) for p in even_chunks(dict.fromkeys(range(11)), 5)] == [4, 4, 3] and even_chunks({}, 5) == []
    reference = ("COMBO, evaluation seeds 0, 1", [_CurveRun(9.0), _CurveRun(10.0)])
    fig = learning_curves_figure(even_chunks(qgrad, 5)[0], title="t", reference=reference)
    try:
        assert all(len(ax.get_lines()) == 4 for ax in fig.axes)  # three configurations and the reference
        dashed = [line for line in fig.axes[1].get_lines() if line.get_linestyle() == "--"]
        assert len(dashed) == 1 and dashed[0].get_ydata()[0] == pytest.approx(-9.5)  # the reference's mean
        assert fig.legends[0].get_texts()[-1].get_text() == "COMBO, evaluation seeds 0, 1 (n=2)"
    finally:
        pyplot().close(fig)
    with pytest.raises(ValueError, match="7 lines in one panel: at most 6"):
        learning_curves_figure(qgrad, reference=reference)


class _BoundedRun(_CurveRun):
    """A stand-in run whose data admit the discounted returns [0, 10], recorded widened by 10 % a side."""

    def q_bounds(self):
        return (-1.0, 11.0)


def test_the_range_of_returns_is_drawn_where_the_dataset_q_curves_cross_it() -> None:
    from sb3_pnf.analysis.plots import learning_curves_figure, pyplot
    from sb3_pnf.study.report.figures import return_levels

    least, most = "min(0, r_min) / (1 − γ)", "max(0, r_max) / (1 − γ)"
    # curves from -2 down to -6 and from -10 down to -14: the least return, 0, lies above every curve: not drawn, said
    levels, text = return_levels([_BoundedRun(2.0), _BoundedRun(10.0)])
    assert levels == {}
    assert text == f"Every dataset-Q curve lies below {least} = 0: these critics underestimate every return the data allows."
    # a curve from +3 down to -1 crosses 0 (the most, 10, lies above it): only 0 is drawn, and named as a bound
    levels, text = return_levels([_BoundedRun(-3.0), _BoundedRun(2.0)])
    assert levels == pytest.approx({least: 0.0})
    assert text.startswith(f"Grey on the dataset-Q panel: the least a discounted return can be on the data, {least} = 0")
    # curves above the most a return can be: overestimation, said
    assert return_levels([_BoundedRun(-20.0)])[1].startswith(f"Every dataset-Q curve lies above {most} = 10")
    unrecorded = _BoundedRun(-3.0)
    unrecorded.q_bounds = lambda: None  # a run from before its range was recorded
    assert return_levels([unrecorded]) == ({}, "")
    fig = learning_curves_figure({"COMBO": [_CurveRun(-3.0)], "PnF": [_CurveRun(2.0)]}, q_lines=levels)
    try:
        score_panel, q_panel = fig.axes
        assert len(score_panel.get_lines()) == 2 and len(q_panel.get_lines()) == 3  # the level on the Q panel only
        legend = [text.get_text() for text in fig.legends[0].get_texts()]
        assert legend == ["COMBO (n=1)", "PnF (n=1)", least]
    finally:
        pyplot().close(fig)


def test_claim_b_in_numbers_on_a_hand_made_table() -> None:
    from sb3_pnf.study.report.statistics import uncertainty_error_table

    tuning = {"task": "t", "variant": "COMBO", "stage": "tune", "seed": 9, "finished": True}
    rows = [{**tuning, "uncertainty_error_spearman": 0.9}]  # the study's first stage: not an evaluation run
    for variant, values in (("PnF-Qgrad", [0.70, 0.75, 0.72]), ("COMBO", [0.1, -0.1, 0.05]), ("PnF-Rand", [0.4])):
        for seed, value in enumerate(values):
            rows.append({"task": "t", "variant": variant, "stage": "evaluate", "seed": seed, "finished": True,
                         "uncertainty_error_spearman": value})  # fmt: skip
    table = uncertainty_error_table(pd.DataFrame(rows)).set_index("variant")
    fisher_mean = np.tanh(np.arctanh([0.70, 0.75, 0.72]).mean())  # correlations averaged on Fisher's z scale
    assert table.loc["PnF-Qgrad", "n"] == 3 and table.loc["PnF-Qgrad", "mean"] == pytest.approx(fisher_mean)
    assert table.loc["COMBO", "n"] == 3  # the tuning run is not an evaluation run
    assert table.loc["PnF-Qgrad", "t_low"] > 0 and table.loc["COMBO", "t_low"] < 0 < table.loc["COMBO", "t_high"]
    said = {
        r.variant: conclusions.uncertainty_error_sentence("t", r.variant, int(r.n), r.mean, r.t_low, r.t_high)
        for r in table.reset_index().itertuples()
    }
    assert "the uncertainty ranks the true error: the interval excludes 0" in said["PnF-Qgrad"]
    assert "its interval includes 0, so even its sign is not resolved" in said["COMBO"]
    assert said["PnF-Rand"] == "* t, PnF-Rand: Spearman +0.40 from one run: no interval."


def test_question_4_reads_the_horizon_the_rollouts_reached_with_the_moves_beside() -> None:
    from sb3_pnf.study.report.analyses import horizon_for
    from sb3_pnf.study.report.questions import mean_moves

    assert horizon_for("walker", {"walker": 1}) == 1 and horizon_for("maze", {"maze": 5}) == 5
    assert horizon_for("long", {"long": 8}) == 5 and horizon_for("unknown", {}) == 10
    frame = pd.DataFrame(
        {"task": ["t"] * 5, "variant": ["PnF-Qgrad", "PnF-Qgrad", "PnF-Rand", "COMBO", "Perturb only"],
         "finished": [True] * 5, "pnf_mean_distance": [0.1, 0.2, 0.25, math.nan, 40.0],
         "pnf_final_distance": [0.7, 0.76, 0.25, math.nan, 44.3]}
    )  # fmt: skip
    # the move at the last rollout (the final model's, whose rollouts are measured), not the mean over training
    moves = mean_moves(frame, "t", ["PnF-Qgrad", "PnF-Rand"])  # question 4's variants: a control's move is not theirs
    assert moves["PnF-Qgrad"] == pytest.approx((0.73, 0.03, 2)) and moves["PnF-Rand"] == pytest.approx((0.25, 0.0, 1))
    assert "Perturb only" not in moves and "Perturb only" in mean_moves(frame, "t")
    note = conclusions.move_note("PnF-Qgrad", moves)
    # three significant digits of the mean, its s.e. at the same decimals
    assert "PnF-Qgrad 0.730 ± 0.030 (2 runs), PnF-Rand 0.25 (1 run, no s.e.)" in note
    assert "PnF-Qgrad 1.02 ± 0.10 (2 runs)" in conclusions.move_note("PnF-Qgrad", {"PnF-Qgrad": (1.02, 0.1, 2)})
    # on a comparison's seeds only, named: PnF-Rand's one seed is seed 2 (the third row), PnF-Qgrad has none there
    frame["seed"] = [0, 1, 2, 2, 3]
    assert mean_moves(frame, "t", ["PnF-Qgrad", "PnF-Rand"], seeds=[2]) == {"PnF-Rand": pytest.approx((0.25, 0.0, 1))}
    on_one = conclusions.move_note("PnF-Rand", {"PnF-Rand": (0.25, 0.0, 1)}, seeds=[2])
    assert on_one.startswith(" Move of the start states at the runs' last rollout on the seed compared (2) (mean ± s.e.)")
    assert "the step's, not the direction's" in note


def test_tail_score_is_the_mean_of_the_late_evaluations(tmp_path: Path) -> None:
    from sb3_pnf.analysis.runs import Run
    from sb3_pnf.study.report.collect import tail_score

    steps = np.arange(10_000, 100_001, 10_000)
    scores = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 30.0, 40.0, -1.0])  # the last one a collapse
    np.savez(tmp_path / "normalized_scores.npz", timesteps=steps, mean=scores, stderr=np.zeros(10), scores=scores[:, None])
    assert tail_score(Run(tmp_path)) == pytest.approx((30.0 + 40.0 - 1.0) / 3)  # 80 000, 90 000, 100 000
    assert tail_score(Run(tmp_path), fraction=0.0) == pytest.approx(-1.0)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "0.monitor.csv").write_text("")
    assert np.isnan(tail_score(Run(empty)))  # no evaluation recorded yet


def test_the_report_opens_with_links_to_its_sections(tmp_path: Path) -> None:
    from test_statistics import make_study_folder

    from sb3_pnf.study.report import github_anchor, write_report

    assert github_anchor("The paper's questions, answered by this study") == "the-papers-questions-answered-by-this-study"
    assert github_anchor("Final normalised score (mean ± s.e. over seeds)") == "final-normalised-score-mean--se-over-seeds"
    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0], "PnF-Qgrad": [70.0, 80.0]})
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=50, command="REPORT").read_text()
    lines = text.splitlines()
    contents = next(line for line in lines if line.startswith("Contents: "))
    assert lines[lines.index(contents) - 1] == "" and lines[lines.index(contents) + 1] == ""  # a paragraph of its own
    headings = [line[3:] for line in lines if line.startswith("## ")]
    assert len(headings) > 3 and contents.count("](#") == len(headings)
    assert all(f"(#{github_anchor(h)})" in contents for h in headings)
    assert "[The paper's questions, answered by this study](#the-papers-questions-answered-by-this-study)" in contents


def test_reproduce_pins_the_training_code_and_the_new_inputs_the_study_accepted(tmp_path: Path) -> None:
    from test_statistics import make_study_folder

    from sb3_pnf.study.report import write_report

    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0], "PnF-Qgrad": [70.0, 80.0]})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    commit = "0123456789abcdef0123456789abcdef01234567"
    for spec in folder.study.runs:
        folder.write_state(spec, code={"version": "0.1.0", "commit": commit, "dirty": False})
    text = write_report(out, output=tmp_path / "r1", nn_distances=False, reps=50, command="REPORT").read_text()
    block = text.split("## Reproduce")[1]
    assert f"git worktree add ../at-0123456 {commit} && cd ../at-0123456" in block
    assert "This report was written by sb3_pnf " in text.split("## Code")[1]  # its own code, beside the runs'
    assert "export MINARI_DATASETS_PATH=DIR" in block and "SB3_PNF_EXPERTS" not in block  # no pen task here
    assert "--accept-new-inputs" not in block  # no input was replaced
    # a dataset made again and accepted: the flag, and where the copies the runs trained on are
    spec = folder.study.runs[0]
    folder.storage.write_json(folder.dataset_state_key(spec), {"status": "done", "replaced": [{"fingerprint": "x"}]})
    text = write_report(out, output=tmp_path / "r2", nn_distances=False, reps=50, command="REPORT").read_text()
    block = text.split("## Reproduce")[1]
    assert "--accept-new-inputs   # the study" in block and f"new copies of {spec.task}" in block
    made_again = ("made again from their recipes, their fingerprints checked against the first copies' "
                  f"(`state/dataset-*.json`): {spec.task}.")  # fmt: skip
    assert made_again in block and "stored in the folder" not in block  # no record.json: a new machine makes it again
    folder.storage.write_json(f"{folder.dataset_key(spec)}/record.json", {"fingerprint": "x"})
    text = write_report(out, output=tmp_path / "r2b", nn_distances=False, reps=50, command="REPORT").read_text()
    assert f"the copies these runs trained on: stored in the folder's `datasets/`: {spec.task}." in text
    # two commits: named, no worktree line
    folder.write_state(folder.study.runs[1], code={"version": "0.1.0", "commit": "f" * 40, "dirty": False})
    text = write_report(out, output=tmp_path / "r3", nn_distances=False, reps=50, command="REPORT").read_text()
    block = text.split("## Reproduce")[1]
    assert "git worktree" not in block and "trained by 2 commits (0123456, fffffff;" in block


def test_inputs_name_each_datasets_copy_the_copies_it_replaced_and_the_fits(tmp_path: Path) -> None:
    from test_statistics import make_study_folder

    from sb3_pnf.study.report import inputs_section

    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0], "PnF-Qgrad": [70.0, 80.0]})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    copy, old = "a" * 64, "b" * 64
    for spec in folder.study.runs:
        folder.write_state(spec, inputs={"dataset": copy, "dynamics_fingerprint": f"{spec.seed}" * 64})
    first = folder.study.runs[0]
    folder.storage.write_json(
        folder.dataset_state_key(first),
        {"status": "done", "fingerprint": copy, "made_on": "vm", "made_at": 86_400.0,
         "replaced": [{"fingerprint": old, "made_on": "old-vm", "made_at": 0.0}]},
    )  # fmt: skip
    text = "\n".join(inputs_section(folder))
    assert (f"trained on `{'a' * 12}` (4 runs, first made 1970-01-02 00:00 UTC on vm); it replaced `{'b' * 12}` (first "
            "made 1970-01-01 00:00 UTC on old-vm), which no finished run trained on.") in text  # fmt: skip
    assert f"* dynamics: 2 fingerprinted fits, one per task and seed ({first.task} 2;" in text
    # the stored card: the first making's (written before its job recorded the copy), or a later one's of the same bytes
    from sb3_pnf.data.card import DatasetCard
    from sb3_pnf.envs.tasks import get_task

    card = DatasetCard.from_episodes("sb3_pnf/x-v0", get_task(first.task), "recipe", {"kind": "controller"}, [1.0, 2.0],
                                     600, 12.0, "cmd", {"version": "0"})  # fmt: skip
    key = f"{folder.dataset_key(first)}/card.json"
    folder.storage.write_json(key, json.loads(dataclasses.replace(card, created="1970-01-01T23:59:00+00:00").to_json()))
    assert "a later making" not in "\n".join(inputs_section(folder))
    folder.storage.write_json(key, json.loads(dataclasses.replace(card, created="1970-01-03T00:00:00+00:00").to_json()))
    assert ("This card was written by a later making of the same data (1970-01-03T00:00:00+00:00): the copy the runs "
            "trained on was first made 1970-01-02 00:00 UTC") in "\n".join(inputs_section(folder))  # fmt: skip
