"""Statistics that hold at few seeds (sb3_pnf.common.stats) on hand-made score sets with known answers, the study
report's statistics and tables on hand-made study folders (no training), and the nearest-neighbour state count."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import TINY_KWARGS
from scipy import stats as scipy_stats

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.analysis.studies import unseen_state_distances, visited_states
from sb3_pnf.common.stats import (
    bootstrap_distribution,
    bootstrap_interval,
    correlation_interval,
    is_degenerate,
    paired_comparison,
    paired_differences,
    percentile_interval,
    sign_flip_pvalue,
    t_interval,
)
from sb3_pnf.study.__main__ import main as study_main
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report import COLUMNS, conclusions, profile_thresholds, write_report
from sb3_pnf.study.spec import load_study

T_975_2DF = 4.302652729911275  # Student t, 97.5 % quantile, 2 degrees of freedom (tables: 4.303)


# ---------------------------------------------------------------------------------------------------- intervals
def test_t_interval_uses_n_minus_one_degrees_of_freedom() -> None:
    mean, low, high = t_interval([1.0, 2.0, 3.0])
    half = T_975_2DF * 1.0 / math.sqrt(3)  # s = 1
    assert mean == pytest.approx(2.0)
    assert (low, high) == pytest.approx((2.0 - half, 2.0 + half), rel=1e-9)
    # a normal quantile (1.96) or n degrees of freedom would give a visibly narrower interval
    assert high - low > 2 * 3.18 / math.sqrt(3)
    _, _, high90 = t_interval([1.0, 2.0, 3.0], confidence=0.9)
    assert high90 - 2.0 == pytest.approx(2.919985580355516 / math.sqrt(3), rel=1e-9)
    assert t_interval([5.0, 5.0]) == (5.0, 5.0, 5.0)


def test_correlation_interval_is_taken_on_fisher_z_and_stays_within_minus_one_and_one() -> None:
    runs = [0.6, 0.62, 0.64]
    z = np.arctanh(runs)
    half = T_975_2DF * np.std(z, ddof=1) / math.sqrt(3)
    mean, low, high = correlation_interval(runs)
    assert (mean, low, high) == pytest.approx(tuple(np.tanh([z.mean(), z.mean() - half, z.mean() + half])), rel=1e-9)
    wide = [0.95, 0.2, 0.9]
    assert t_interval(wide)[2] > 1.0  # the plain t interval reaches past 1
    assert -1.0 < correlation_interval(wide)[1] < correlation_interval(wide)[2] < 1.0
    assert correlation_interval([1.0, 1.0])[1:] == pytest.approx((1.0, 1.0))  # ±1 are clipped, not infinite
    with pytest.raises(ValueError, match=r"lie in \[-1, 1\], got \[1.5\]"):
        correlation_interval([0.5, 1.5])


def test_paired_bootstrap_interval_and_degenerate_distributions() -> None:
    low, high = bootstrap_interval([1.0, 2.0, 3.0], reps=4000, seed=0)
    assert 1.0 <= low < 2.0 < high <= 3.0
    assert bootstrap_interval([1.0, 2.0, 3.0], reps=4000, seed=0) == (low, high)  # fixed seed: reproducible
    distribution = bootstrap_distribution([1.0, 2.0, 3.0], reps=4000, seed=0)
    assert distribution.shape == (4000,) and not is_degenerate(distribution)
    constant = bootstrap_distribution([2.0, 2.0, 2.0], reps=100)
    assert is_degenerate(constant) and percentile_interval(constant) == (2.0, 2.0)
    # "P(PnF-Qgrad > COMBO) 0.00 [0.00, 0.00]": an interval of zero width is degenerate, one of any width is not
    assert is_degenerate([0.0, 0.0]) and is_degenerate([1.0, 1.0 + 1e-12])
    assert not is_degenerate([0.0, 0.05]) and not is_degenerate([53.7, 60.6])
    assert is_degenerate([np.nan, np.nan])


# ---------------------------------------------------------------------------------------------------- p-values
def test_exact_sign_flip_pvalues_of_four_positive_differences() -> None:
    diffs = [0.5, 1.0, 2.0, 3.0]
    assert sign_flip_pvalue(diffs, "greater") == pytest.approx(1 / 16)
    assert sign_flip_pvalue(diffs, "two-sided") == pytest.approx(2 / 16)
    assert sign_flip_pvalue(diffs, "less") == pytest.approx(1.0)
    assert sign_flip_pvalue([-d for d in diffs], "less") == pytest.approx(1 / 16)
    # the study's two umaze seeds (PnF-Qgrad − COMBO): the smallest p two seeds can give
    diffs = np.array([50.2, 41.8]) - np.array([53.7, 60.6])
    assert sign_flip_pvalue(diffs, "less") == pytest.approx(0.25) and sign_flip_pvalue(diffs) == pytest.approx(0.5)


def test_exact_sign_flip_agrees_with_scipy_permutation_test() -> None:
    diffs = np.array([1.3, -0.4, 2.2, 0.9, -1.1, 0.7, 1.8])
    for alternative in ("two-sided", "greater", "less"):
        expected = scipy_stats.permutation_test(
            (diffs,),
            lambda x, axis: np.mean(x, axis=axis),
            permutation_type="samples",
            n_resamples=np.inf,
            alternative=alternative,
        ).pvalue
        assert sign_flip_pvalue(diffs, alternative) == pytest.approx(expected), alternative


def test_monte_carlo_sign_flips_above_sixteen_pairs_are_seeded() -> None:
    diffs = np.linspace(0.5, 2.0, 20)  # all positive: no random flip of 1999 reaches the observed mean
    p = sign_flip_pvalue(diffs, "greater", n_resamples=1999, seed=3)
    assert p == pytest.approx(1 / 2000) and sign_flip_pvalue(diffs, "greater", n_resamples=1999, seed=3) == p
    mixed = np.array([1.0, -1.0] * 10) + np.linspace(0, 0.1, 20)
    assert 0.2 < sign_flip_pvalue(mixed, n_resamples=5000) <= 1.0


def test_paired_comparison_from_one_and_from_several_seeds() -> None:
    one = paired_comparison([3.0], [1.0])
    assert one.n == 1 and one.mean == 2.0 and math.isnan(one.t_low) and math.isnan(one.boot_high)
    assert not one.boot_degenerate
    many = paired_comparison([2.0, 3.0, 4.0], [1.0, 1.0, 1.0], reps=2000)
    assert many.n == 3 and many.mean == pytest.approx(2.0) and many.exact
    assert (many.t_low, many.t_high) == pytest.approx((2.0 - T_975_2DF / math.sqrt(3), 2.0 + T_975_2DF / math.sqrt(3)))
    assert many.p_greater == pytest.approx(1 / 8) and many.p_two_sided == pytest.approx(2 / 8)
    same = paired_comparison([3.0, 4.0, 5.0], [1.0, 2.0, 3.0])
    assert same.boot_degenerate and same.boot_low == same.boot_high == 2.0


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: t_interval([1.0]), "at least 2"),
        (lambda: t_interval([]), "at least 2"),
        (lambda: t_interval([1.0, np.nan]), "NaN or inf at positions \\[1\\]"),
        (lambda: t_interval([1.0, 2.0], confidence=95), "strictly between 0 and 1"),
        (lambda: paired_differences([1.0, 2.0], [1.0]), "one value per seed on both sides, got 2 and 1"),
        (lambda: paired_comparison([1.0, np.inf], [1.0, 2.0]), "x contains NaN or inf"),
        (lambda: sign_flip_pvalue([], "greater"), "at least 1"),
        (lambda: sign_flip_pvalue([1.0], "bigger"), "alternative must be one of"),
        (lambda: bootstrap_distribution([[1.0, 2.0]]), "one-dimensional"),
        (lambda: bootstrap_distribution([1.0, 2.0], reps=0), "positive number of resamples"),
        (lambda: is_degenerate([]), "at least one"),
        (lambda: t_interval(["a", "b"]), "sequence of numbers"),
    ],
)
def test_bad_input_is_refused_clearly(call, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()


# ---------------------------------------------------------------------------------------------------- the report
TASK = "pointmaze-umaze-v0"


def make_study_folder(root: Path, scores: dict[str, list[float]], finished: int | None = None) -> Path:
    """
    A study folder as the runner leaves it, without training: every run of variant V and seed i recorded as done
    with final normalised score ``scores[V][i]`` (the first ``finished`` seeds only, when given).
    """
    n_seeds = len(next(iter(scores.values())))
    study_file = root / "hand.yml"
    study_file.write_text(
        yaml.safe_dump(
            {
                "name": "hand",
                "description": "Hand-made scores.",
                "tasks": {TASK: {"dataset_steps": 2000}},
                "variants": {name: None for name in scores},
                "seeds": list(range(n_seeds)),
                "budget": {"n_timesteps": 200, "eval_freq": 100, "eval_episodes": 2},
            },
            sort_keys=False,
        )
    )
    study = load_study(study_file)
    out = root / "out"
    folder = StudyFolder(out, study)
    folder.prepare()
    for spec in study.runs:
        if finished is not None and spec.seed >= finished:
            continue
        score = scores[spec.variant][spec.seed]
        path = folder.run_folder(spec)
        path.mkdir(parents=True)
        steps = np.array([100, 200])
        np.savez(path / "normalized_scores.npz", timesteps=steps, mean=np.array([score / 2, score]), stderr=np.ones(2))
        np.savez(path / "dataset_q.npz", timesteps=steps, dataset_q=np.array([-1.0, -2.0 - score / 100]))
        (path / "final_evaluation.json").write_text(json.dumps({"normalized_score_mean": score, "timesteps": 200}))
        folder.write_state(spec, status="done")
    return out


SCORES = {
    "COMBO": [50.0, 55.0, 60.0, 52.0, 58.0],
    "PnF-Qgrad": [70.0, 80.0, 120.0, 75.0, 130.0],  # above COMBO on every seed; normalised scores can exceed 100
}


def test_a_difference_and_its_interval_share_their_decimals() -> None:
    # three significant digits of the widest of the three, at least one decimal: a walker2d score, a UMaze dataset Q,
    # a pen dataset Q in thousands; the table cell and the quoted verdict read alike
    walker = {"mean": -11.98, "t_low": -36.84, "t_high": 12.88, "n": 3}
    assert conclusions.difference_format(walker) == "+.1f"
    assert conclusions.where_text("w", walker) == "w (3: -12.0 [-36.8, +12.9])"
    assert conclusions.difference_format({"mean": 0.29, "t_low": -1.16, "t_high": 1.74}) == "+.2f"
    assert conclusions.difference_format({"mean": -1981.1, "t_low": -2329.5, "t_high": -1632.8}) == "+.1f"
    assert conclusions.difference_format({"mean": 0.0, "t_low": math.nan, "t_high": math.nan}) == "+.1f"


def test_report_with_two_seeds_shows_per_seed_values_and_no_aggregates(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, {k: v[:2] for k, v in SCORES.items()})
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=200, command="REPORT").read_text()
    assert "No rliable aggregates" in text and "at least 5 finished runs" in text and f"{TASK} × COMBO: 2" in text
    assert "every task × variant (the variants run on every task, COMBO, PnF-Qgrad) has at least 5" in text
    assert "IQM [95 % CI]" not in text and not (tmp_path / "report" / "aggregates.png").exists()
    assert "| pointmaze-umaze-v0 | 0 | 50.0 | 70.0 |" in text and "| pointmaze-umaze-v0 | 1 | 55.0 | 80.0 |" in text
    # paired differences +20, +25: t interval on 1 degree of freedom, exact sign-flip p-values
    # 22.5 ± t(0.975, 1 df) 12.706 · s.e. 2.5 = [-9.3, +54.3]
    assert f"| {TASK} | PnF-Qgrad | 0, 1 | +22.5 | [-9.3, +54.3] |" in text
    assert "| 0.500 | 0.250 | 1.000 |" in text and "too narrow: read the t interval" in text


def test_report_with_five_seeds_aggregates_and_names_degenerate_intervals(tmp_path: Path) -> None:
    pytest.importorskip("rliable")
    out = make_study_folder(tmp_path, SCORES)
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=200, command="REPORT").read_text()
    assert "No rliable aggregates" not in text and "| COMBO | " in text and "IQM [95 % CI]" not in text
    # five seeds per task: the intervals are labelled a descriptive percentile bootstrap, not 95 % CIs
    assert "IQM [95 % percentile bootstrap, descriptive]" in text and "shown for description only" in text
    for figure in ("aggregates.png", "probability_of_improvement.png", "performance_profiles.png", f"curves_{TASK}.png"):
        assert (tmp_path / "report" / figure).stat().st_size > 1000, figure
    # PnF-Qgrad beats COMBO on every seed: P(X > COMBO) is 1 in every resample, and the report says so
    assert "* PnF-Qgrad: 1.00 [1.00, 1.00]" in text
    assert "Degenerate bootstrap distributions (probability of improvement of PnF-Qgrad)" in text
    assert "τ from 0 to 130.0, the highest score observed" in text
    thresholds = profile_thresholds({"a": np.array([[0.2], [1.3]]), "b": np.array([[0.5], [0.9]])})
    assert thresholds[0] == 0.0 and thresholds[-1] == pytest.approx(1.3)
    assert "| 0.062 | 0.031 | 1.000 |" in text  # 5 positive pairs: exact p = 2/32 two-sided, 1/32 one-sided


def test_results_csv_has_one_row_per_run(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, SCORES, finished=3)
    write_report(out, output=tmp_path / "report", nn_distances=False, reps=100, command="REPORT")
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv")
    assert list(frame.columns) == list(COLUMNS) and len(frame) == 10  # 2 variants × 5 seeds, finished or not
    assert frame["finished"].sum() == 6 and frame.loc[~frame["finished"], "final_score"].isna().all()
    done = frame[frame["finished"]].set_index(["variant", "seed"])
    assert done.loc[("PnF-Qgrad", 2), "final_score"] == 120.0 and done.loc[("COMBO", 1), "steps"] == 200
    assert done.loc[("COMBO", 0), "final_dataset_q"] == pytest.approx(-2.5)
    # run folders relative to the study folder: the CSV of a committed folder names no machine's paths
    folders = done["run_folder"].tolist()
    assert all(not f.startswith("/") and (out / f).is_dir() for f in folders), folders
    text = (tmp_path / "report" / "RESULTS.md").read_text()
    assert "## Runs not finished" in text and f"* {TASK} · COMBO · seed 4" in text


def test_pairs_trained_on_different_copies_or_fits_are_left_out(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, {k: v[:3] for k, v in SCORES.items()})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    first, again = "a" * 64, "b" * 64  # the first copy, and one made again on another machine
    for spec in folder.study.runs:
        copy = again if (spec.variant, spec.seed) == ("COMBO", 1) else first
        folder.write_state(spec, inputs={"dataset": copy, "dynamics": spec.dynamics_key})
    write_report(out, output=tmp_path / "report", nn_distances=False, reps=100, command="REPORT")
    text = (tmp_path / "report" / "RESULTS.md").read_text()
    assert f"| {TASK} | PnF-Qgrad | 0, 2, (1†) |" in text
    assert "(seed†) Left out of the pair: the two runs of this seed were trained on different copies" in text
    assert "over 2 paired seeds (seed 1 left out: its two runs were trained on different copies" in text
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv").set_index(["variant", "seed"])
    assert frame.loc[("COMBO", 1), "dataset"] == "b" * 12 and frame.loc[("PnF-Qgrad", 1), "dataset"] == "a" * 12
    # the same data but another fit of the dynamics model for one run: that pair is left out too
    for spec in folder.study.runs:
        fit = "d" * 64 if (spec.variant, spec.seed) == ("PnF-Qgrad", 0) else "c" * 64
        folder.write_state(spec, inputs={"dataset": first, "dynamics": spec.dynamics_key, "dynamics_fingerprint": fit})
    write_report(out, output=tmp_path / "report", nn_distances=False, reps=100, command="REPORT")
    text = (tmp_path / "report" / "RESULTS.md").read_text()
    assert f"| {TASK} | PnF-Qgrad | 1, 2, (0†) |" in text
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv").set_index(["variant", "seed"])
    assert frame.loc[("PnF-Qgrad", 0), "dynamics"] == "d" * 12
    # the same copy everywhere: nothing is marked
    for spec in folder.study.runs:
        folder.write_state(spec, inputs={"dataset": first, "dynamics": spec.dynamics_key, "dynamics_fingerprint": "c" * 64})
    write_report(out, output=tmp_path / "report", nn_distances=False, reps=100, command="REPORT")
    text = (tmp_path / "report" / "RESULTS.md").read_text()
    assert "†" not in text and f"| {TASK} | PnF-Qgrad | 0, 1, 2 |" in text
    # every seed's COMBO run on another copy: no pair at all, and the answer says why rather than "no seed yet"
    for spec in folder.study.runs:
        copy = again if spec.variant == "COMBO" else first
        folder.write_state(spec, inputs={"dataset": copy, "dynamics": spec.dynamics_key})
    write_report(out, output=tmp_path / "report", nn_distances=False, reps=100, command="REPORT")
    text = (tmp_path / "report" / "RESULTS.md").read_text()
    assert "no pair: seed 0, 1, 2 finished both, but its two runs were trained on different copies" in text
    outcome = "no pair: every seed that finished both was trained on different copies of the dataset or fits of the "
    assert f"{outcome}dynamics (PnF-Qgrad on {TASK}: seed 0, 1, 2)" in text  # the Outcome tables say it too
    assert "no seed has finished both yet" not in text.split("## The paper's questions")[1].split("**4.")[0]


def test_report_baseline_option(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, {k: v[:2] for k, v in SCORES.items()})
    with pytest.raises(SystemExit, match=r"--baseline 'SAC' is not a variant .*its variants are: COMBO, PnF-Qgrad"):
        study_main(["report", str(out), "--baseline", "SAC", "--no-nn"])
    assert not (out / "RESULTS.md").exists()  # refused before anything is written
    study_main(["report", str(out), "--baseline", "PnF-Qgrad", "--no-nn", "--reps", "100"])
    text = (out / "RESULTS.md").read_text()
    assert "variant minus PnF-Qgrad on the same seeds" in text and f"| {TASK} | COMBO | 0, 1 | -22.5 |" in text


# ---------------------------------------------------------------------------------------------------- NN counting
@pytest.mark.usefixtures("one_torch_thread")
def test_nearest_neighbour_histograms_count_the_same_states_for_combo_and_pnf(pendulum_data) -> None:
    combo = COMBO("MlpPolicy", "Pendulum-v1", dataset=pendulum_data, seed=0, **TINY_KWARGS)
    combo.fit_dynamics(max_epochs=1, progress_bar=False)
    pnf = COMBOPnF(
        "MlpPolicy", "Pendulum-v1", dataset=pendulum_data, dynamics=combo.dynamics, seed=0, f_aug=1.0, **TINY_KWARGS
    )
    for horizon in (1, 3):
        # Pendulum never terminates and the tiny model stays inside the bound: every start gives H predicted states
        counts = {
            name: visited_states(model, horizon, n_starts=100).shape[0] for name, model in (("COMBO", combo), ("PnF", pnf))
        }
        assert counts == {"COMBO": 100 * horizon, "PnF": 100 * horizon}
    # PnF's perturbed start states are not counted: at horizon 1 there are at most n_starts unseen states (not 2x)
    distances = unseen_state_distances(pnf, horizons=(1,), n_starts=100)
    assert 0 < distances[1].size <= 100


def _question_frame(differences: dict[str, list[float]]) -> pd.DataFrame:
    """An evaluation stage on one task: COMBO at 50 + seed, each other variant COMBO plus its differences."""
    rows = []
    for variant, diffs in {"COMBO": [0.0] * 5, **differences}.items():
        for seed, diff in enumerate(diffs):
            score = 50.0 + seed + diff
            rows.append(
                dict(task="t", variant=variant, config="", stage="evaluate", seed=seed, finished=True,
                     final_score=score, final_dataset_q=-score / 10, steps=1000)
            )  # fmt: skip
    return pd.DataFrame(rows)


def test_question_4_comparisons_count_in_the_multiplicity() -> None:
    from sb3_pnf.study.report import questions_section

    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5]})
    medians = pd.DataFrame(
        [
            dict(task="t", variant=variant, stage="evaluate", seed=seed, finished=True,
                 nn_median_h1=1.0, nn_median_h5=base + seed * 0.1, nn_median_h10=3.0)
            for variant, base in (("COMBO", 1.0), ("PnF-Qgrad", 2.0))
            for seed in range(5)
        ]
    )  # fmt: skip
    without = "\n".join(questions_section(frame, reps=200))
    with_q4 = "\n".join(questions_section(frame, reps=200, nn_medians=medians, horizons={"t": 5}))
    # Q1 on the score and on the dataset Q; then the same two and question 4's distance at horizon 5
    assert "these answers make 2 comparisons" in without and "these answers make 3 comparisons" in with_q4
    assert "PnF-Qgrad − COMBO, median nearest-neighbour distance of the unseen states at horizon 5, t" in with_q4


def test_the_papers_questions_are_answered_with_intervals() -> None:
    from sb3_pnf.study.report import questions_section

    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5], "PnF-Rand": [5.0, -6.0, 4.0, -5.5, 1.0]})
    text = "\n".join(questions_section(frame, reps=200))
    assert "PnF-Qgrad − COMBO, final normalised score, on t: +5.00" in text
    # the t-test's p-value (the one the multiplicity adjustment takes) named beside the sign-flip one
    from scipy import stats as scipy_stats

    t_p = scipy_stats.ttest_1samp([5.0, 6.0, 4.0, 5.5, 4.5], 0.0).pvalue
    assert t_p < 0.0005 and "over 5 paired seeds, t-test p < 0.001, sign-flip p" in text  # not "p = 0.000"
    assert "sign-flip p = 0.062 (two-sided): PnF-Qgrad is higher" in text  # 2/32
    assert "PnF-Qgrad − COMBO, final average dataset Q-value, on t: -0.50" in text and "PnF-Qgrad is lower" in text
    assert "PnF-Qgrad − PnF-Rand, final normalised score" in text
    assert "no difference resolved" not in text.split("**2.")[0]
    # every seed agrees in sign: at 5 seeds that is the sign-flip test's smallest p-value, which cannot reach 0.05
    assert "every seed agrees in sign, which at 5 seeds is the sign-flip test's smallest p-value, 0.0625" in text
    # variants the study does not have are not answered (a question of the paper's only said to be not asked);
    # question 4 points at the histograms
    assert "Filter only" not in text and "**4." in text
    assert "sign of the perturbation matter?**\n\nNot asked by this study: it runs no PnF +ve only / PnF -ve only." in text
    assert "nearest-neighbour histograms below" in text
    # the summary above the sentences: one line per comparison, the verdict per task with its paired seeds and, for a
    # resolved one, whether it holds once adjusted for the section's 4 comparisons (the dataset Q is -score / 10, so
    # each quantity's t-test p is its score's)
    from statsmodels.stats.multitest import multipletests

    qgrad_rand = np.subtract([5.0, 6.0, 4.0, 5.5, 4.5], [5.0, -6.0, 4.0, -5.5, 1.0])
    pvalues = [t_p, t_p, *[scipy_stats.ttest_1samp(qgrad_rand, 0.0).pvalue] * 2]
    holm, bh = (multipletests(pvalues, method=method)[1] for method in ("holm", "fdr_bh"))
    assert holm[0] <= 0.05 and bh[0] < 0.0005 and holm[2] > 0.05
    summary = "* Q1 · PnF-Qgrad vs COMBO, final normalised score: PnF-Qgrad *higher* on t (5: +5.00 [+4.02, +5.98]"
    assert f"{summary}; Holm p = {holm[0]:.3f}, BH q < 0.001: holds under both)." in text
    assert "* Q2 · PnF-Qgrad vs PnF-Rand, final normalised score: not resolved on t (5: +5.3 [-2.0, +12.6])." in text
    # the sentences give every counted comparison's adjusted p-values, resolved or not
    said = f"no difference resolved at this number of seeds; adjusted for the number of comparisons, Holm p = {holm[2]:.3f}"
    assert f"{said}, BH q = {bh[2]:.3f}." in text
    assert text.index("In short") < text.index("**1. Does PnF")
    # a report without the histograms says so; a comparison whose variant waits for tuning says that
    waiting = {("w", "PnF-Qgrad")}
    other_task = pd.concat([frame, frame[frame["variant"] == "COMBO"].assign(task="w")])
    text = "\n".join(questions_section(other_task, reps=200, waiting=waiting, nn_distances=False))
    assert "PnF-Qgrad − COMBO, final normalised score, on w: waits for the tuning choice." in text
    q1 = "* Q1 · PnF-Qgrad vs COMBO, final normalised score: PnF-Qgrad *higher* on t (5: +5.00 [+4.02, +5.98]; Holm p"
    assert re.search(re.escape(q1) + r" = [0-9.]+, BH q < 0\.001: holds under both\); waits for tuning on w\.", text)
    assert "PnF-Qgrad − PnF-Rand, final normalised score, on w" not in text  # PnF-Rand is not planned on w
    assert "Histograms not in this report: it was made with `--no-nn`" in text
    assert "Not answered in this report: no run's median distance from the data is measured or recorded yet" in text
    assert "At the floor" not in text


def test_a_summary_emphasises_only_what_an_adjustment_holds() -> None:
    from scipy import stats as scipy_stats
    from statsmodels.stats.multitest import multipletests

    from sb3_pnf.study.report import questions_section

    # Q1's two comparisons resolve unadjusted (t-test p 0.029), Q2's two do not: adjusted for the 4, neither holds
    qgrad, rand = [1.0, 2.0, 0.0, 1.5, 1.0], [5.0, -6.0, 4.0, -5.5, 1.0]
    p_q1 = scipy_stats.ttest_1samp(qgrad, 0.0).pvalue
    p_q2 = scipy_stats.ttest_1samp(np.subtract(qgrad, rand), 0.0).pvalue
    pvalues = [p_q1, p_q1, p_q2, p_q2]
    holm, bh = (multipletests(pvalues, method=method)[1] for method in ("holm", "fdr_bh"))
    assert p_q1 <= 0.05 and holm[0] > 0.05 and bh[0] > 0.05
    text = "\n".join(questions_section(_question_frame({"PnF-Qgrad": qgrad, "PnF-Rand": rand}), reps=200))
    said = "* Q1 · PnF-Qgrad vs COMBO, final normalised score: PnF-Qgrad higher only unadjusted on t (5: +1.10 ["
    assert said in text and f"Holm p = {holm[0]:.3f}, BH q = {bh[0]:.3f}: holds under neither)." in text
    assert "PnF-Qgrad *higher*" not in text and "PnF-Qgrad *lower*" not in text
    assert "* Q1 · PnF-Qgrad vs COMBO, final average dataset Q-value: PnF-Qgrad lower only unadjusted on t" in text
    # the sentence still says what the interval says, and the adjustment beside it
    assert "PnF-Qgrad is higher (the t interval excludes 0" in text


def test_claim_a_says_where_it_is_counted_and_whether_a_transfer_task_judges_it() -> None:
    from sb3_pnf.study.report import questions_section

    # one task, not tuned on: counted on a transfer task
    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5]})
    text = "\n".join(questions_section(frame, reps=200))
    assert "Claim (a), PnF-Qgrad's final average dataset Q-value below COMBO's: counted on the transfer task t." in text
    # the same task tuned on: counted there only, which no transfer task confirms
    tuning = frame[frame["variant"] == "PnF-Qgrad"].assign(stage="tune", seed=100)
    text = "\n".join(questions_section(pd.concat([tuning, frame], ignore_index=True), reps=200))
    said = "Claim (a), PnF-Qgrad's final average dataset Q-value below COMBO's: counted on t, the task PnF was tuned on"
    assert said in text and text.count("Claim (a)") == 1
    assert "no counted comparison judges claim (a) on a task PnF was not tuned on." in text
    # the sentence on its own: a descriptive transfer task named with its reason
    mixed = conclusions.claim_a_sentence(["walker"], {"pen": True, "maze": "own"}, ["walker"])
    assert "descriptive on pen (the pilot's dataset-Q curve had not settled); maze (a compared variant's own" in mixed
    assert mixed.endswith("no counted comparison judges claim (a) on a task PnF was not tuned on.")
    assert conclusions.claim_a_sentence([], {}, []) == ""


@pytest.mark.parametrize(
    ("adjusted", "expected"),
    [(None, "A *higher*"), ((0.01, 0.004), "A *higher*"), ((0.09, 0.04), "A *higher*"),
     ((0.2, 0.1), "A higher only unadjusted")],
)  # fmt: skip
def test_the_short_verdict_follows_the_adjustment(adjusted: tuple[float, float] | None, expected: str) -> None:
    resolved = {"n": 5, "mean": 2.0, "t_low": 0.5, "t_high": 3.5}
    assert conclusions.verdict(resolved, "A", adjusted=adjusted) == expected
    # an unresolved one is not resolved whatever its adjustment
    assert conclusions.verdict({**resolved, "t_low": -0.5}, "A", adjusted=(0.001, 0.001)) == "not resolved"


def test_the_adjusted_verdict_says_which_adjustment_a_resolved_comparison_survives() -> None:
    assert conclusions.adjusted_words((0.01, 0.004), resolved=True) == "Holm p = 0.010, BH q = 0.004: holds under both"
    assert conclusions.adjusted_words((0.09, 0.04), resolved=True) == "Holm p = 0.090, BH q = 0.040: holds under BH only"
    assert conclusions.adjusted_words((0.2, 0.1), resolved=True) == "Holm p = 0.200, BH q = 0.100: holds under neither"
    assert conclusions.adjusted_words((0.2, 0.1), resolved=False) == "Holm p = 0.200, BH q = 0.100"
    assert conclusions.adjusted_words((0.0002, 0.0001), resolved=True) == "Holm p < 0.001, BH q < 0.001: holds under both"
    resolved = {"n": 5, "mean": 2.0, "t_low": 0.5, "t_high": 3.5}
    where = conclusions.where_text("t", resolved, adjusted=(0.09, 0.04))
    assert where == "t (5: +2.00 [+0.50, +3.50]; Holm p = 0.090, BH q = 0.040: holds under BH only)"
    # an unresolved one needs no adjustment in the summary: it did not hold before it
    assert conclusions.where_text("t", {**resolved, "t_low": -0.5}, adjusted=(0.9, 0.5)) == "t (5: +2.00 [-0.50, +3.50])"


def test_a_task_where_every_variant_scores_near_a_random_policy_is_said_to_be_at_the_floor() -> None:
    from sb3_pnf.study.report import questions_section

    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5]})
    low = frame.assign(task="low", final_score=frame["final_score"] - 50.0)  # COMBO 0..4, PnF-Qgrad 5..10.5: mean 7
    text = "\n".join(questions_section(pd.concat([frame, low]), reps=200))
    assert "At the floor on low: no variant's mean final score reaches 10 (0 is a random policy, 100 an expert; of " \
        "the 2 variants with finished runs the highest is PnF-Qgrad's, 7.0)" in text  # fmt: skip
    assert "At the floor on t" not in text
    # one seed is no floor yet: a single run says nothing about a mean
    assert "At the floor" not in "\n".join(questions_section(low[low["seed"] == 0], reps=200))


def test_an_offline_choice_within_one_standard_error_is_said_to_be_unresolved() -> None:
    from sb3_pnf.study.selection import resolution_lines

    def record(q_chosen: list[float], q_other: list[float]) -> dict:
        table = [
            {"label": "a", "dataset_q": {"t": q_chosen}, "inadmissible": []},
            {"label": "b", "dataset_q": {"t": q_other}, "inadmissible": []},
            {"label": "c", "dataset_q": {"t": [-100.0, 100.0]}, "inadmissible": ["diverged"]},  # never the runner-up
        ]
        return {"rule": "offline", "chosen": "a", "table": table}

    (line,) = resolution_lines(record([-5.0, -7.0], [-5.5, -6.0]))  # means -6.0 vs -5.75, s.e. 1.0 and 0.25
    assert line.startswith("Not resolved at these seeds: the runner-up, b (mean -5.75) lies") and "gap 0.25;" in line
    assert "mean -6.00 (gap 0.25; s.e. 1.00 and 0.25)" in line  # the gap reads as the difference of the means
    assert resolution_lines(record([-6.0, -6.2], [-5.0, -5.1])) == []  # gap 1.05 beyond both s.e.
    assert resolution_lines(record([-6.0], [-5.9])) == []  # one seed: no standard error
    assert resolution_lines({**record([-5.0, -7.0], [-5.5, -6.0]), "rule": "oracle"}) == []
    assert line.endswith("another draw of tuning seeds could choose it.")
    # a third configuration also within one s.e. (its own is wide) is named beside the runner-up
    wide = record([-5.0, -7.0], [-5.5, -6.0])
    wide["table"].append({"label": "d", "dataset_q": {"t": [-9.0, 0.0]}, "inadmissible": []})  # mean -4.5, s.e. 4.5
    (line,) = resolution_lines(wide)
    assert line.startswith("Not resolved at these seeds: the runner-up, b (mean -5.75)")
    assert "; so does d (mean -4.50, gap 1.50, s.e. 4.50): another draw of tuning seeds could choose any of them." in line
    # behind a resolved runner-up, a configuration with a wide standard error is still named
    behind = record([-6.0, -6.2], [-5.0, -5.1])
    behind["table"].append({"label": "d", "dataset_q": {"t": [-9.0, 0.0]}, "inadmissible": []})
    (line,) = resolution_lines(behind)
    assert line.startswith("Not resolved at these seeds: d (mean -4.50) lies within one standard error")
