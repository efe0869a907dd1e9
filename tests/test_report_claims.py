"""The study report's claims on hand-made folders and tables (no training): claim (b) on model-rollout transitions, on
seen and on perturbed states, with the paired perturbed − seen difference; and the convergence gate of
``report --pilot``, which shows a comparison the pilot's curves do not back as descriptive, outside the verdicts and the
multiplicity count."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from test_statistics import TASK, _question_frame, make_study_folder

from sb3_pnf.study.__main__ import main as study_main
from sb3_pnf.study.folder import StudyFolder
from sb3_pnf.study.report import conclusions, questions_section, read_pilots, write_report
from sb3_pnf.study.report.collect import COLUMNS
from sb3_pnf.study.report.statistics import claim_b_table, perturbed_seen_differences
from sb3_pnf.study.spec import StudyError, load_study

T_975_2DF = 4.302652729911275  # Student t, 97.5 % quantile, 2 degrees of freedom


# ---------------------------------------------------------------------------------------------------- claim (b)
def _diagnostics(path: Path, rollout: float, seen: float | None, perturbed: float | None) -> None:
    """
    A run's ``dynamics_diagnostics.npz`` with two evaluations, the last one's Spearman correlations as given (the first
    one's differ, so a report reading the wrong evaluation is caught); ``seen`` None: a run from before the seen and
    perturbed sets were recorded (no such keys); ``perturbed`` None: a variant that perturbs nothing (NaN).
    """
    records = {
        "timesteps": np.array([100, 200]),
        "u_low": np.zeros(2),
        "u_high": np.ones(2),
        "uncertainty": np.zeros((2, 4)),
        "model_error": np.full((2, 4), np.nan),  # no figure: the sentences are what is tested
        "error_uncertainty_spearman": np.array([-0.9, rollout]),
    }
    if seen is not None:
        records["error_uncertainty_spearman_seen"] = np.array([-0.9, seen])
        records["error_uncertainty_spearman_perturbed"] = np.array([-0.9, np.nan if perturbed is None else perturbed])
    np.savez(path / "dynamics_diagnostics.npz", **records)


#: (variant, seed) -> (rollout, seen, perturbed): COMBO perturbs nothing and its seed 2 is from before the seen and
#: perturbed sets; PnF-Qgrad's perturbed states rank the error less well than its seen ones, by 0.3, 0.2, 0.3.
DIAGNOSTICS = {
    ("COMBO", 0): (0.20, 0.50, None),
    ("COMBO", 1): (0.30, 0.40, None),
    ("COMBO", 2): (0.10, None, None),
    ("PnF-Qgrad", 0): (0.40, 0.60, 0.30),
    ("PnF-Qgrad", 1): (0.50, 0.70, 0.50),
    ("PnF-Qgrad", 2): (0.45, 0.80, 0.50),
}


def _claim_b_folder(root: Path) -> Path:
    out = make_study_folder(root, {"COMBO": [50.0, 55.0, 60.0], "PnF-Qgrad": [70.0, 80.0, 90.0]})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    for spec in folder.study.runs:
        _diagnostics(folder.run_folder(spec), *DIAGNOSTICS[(spec.variant, spec.seed)])
    return out


def test_claim_b_on_rollout_seen_and_perturbed_states_with_the_paired_difference(tmp_path: Path) -> None:
    out = _claim_b_folder(tmp_path)
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=50, command="REPORT").read_text()
    # RESULTS.csv: each run's last seen and perturbed Spearman, NaN where a run recorded none
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv")
    assert list(frame.columns) == list(COLUMNS)
    runs = frame.set_index(["variant", "seed"])
    for (variant, seed), (rollout, seen, perturbed) in DIAGNOSTICS.items():
        row = runs.loc[(variant, seed)]
        assert row["uncertainty_error_spearman"] == pytest.approx(rollout)
        for column, value in (("uncertainty_error_spearman_seen", seen), ("uncertainty_error_spearman_perturbed", perturbed)):
            assert math.isnan(row[column]) if value is None else row[column] == pytest.approx(value), (variant, seed)
    # per set, the mean over runs with its t interval; the older run counts for the rollout set only
    table = claim_b_table(frame).set_index(["variant", "states"])
    assert table.loc[("COMBO", "rollout"), "n"] == 3 and table.loc[("COMBO", "seen"), "n"] == 2
    assert ("COMBO", "perturbed") not in table.index
    # averaged on Fisher's z scale: tanh of the mean arctanh (0.71, not the plain mean 0.70)
    assert table.loc[("PnF-Qgrad", "seen"), "mean"] == pytest.approx(np.tanh(np.arctanh([0.6, 0.7, 0.8]).mean()))
    # the paired difference, perturbed − seen on each run: -0.3, -0.2, -0.3 (s = 0.0577), from PnF-Qgrad only
    differences = perturbed_seen_differences(frame)
    (pair,) = differences.itertuples()
    half = T_975_2DF * np.std([-0.3, -0.2, -0.3], ddof=1) / math.sqrt(3)
    assert (pair.variant, pair.n, pair.seeds) == ("PnF-Qgrad", 3, [0, 1, 2])
    assert (pair.mean, pair.t_low, pair.t_high) == pytest.approx((-0.8 / 3, -0.8 / 3 - half, -0.8 / 3 + half))
    # the report's sentences, from those numbers; the buffer's measure named for what it is
    fisher = "95 % t interval (taken on Fisher's z, transformed back)"
    assert f"* {TASK}, PnF-Qgrad, on model-rollout transitions: Spearman +0.45, {fisher}" in text
    # on the correlations themselves the interval was [-0.19, +1.09]: past 1; on the z scale it stays inside
    seen = f"* {TASK}, COMBO, on seen states: Spearman +0.45, {fisher} [-0.30, +0.86] over 2"
    assert seen in text
    # so few runs: each run's own value beside the interval, in seed order
    assert f"{seen} runs (per run: +0.50, +0.40): " in text
    assert f"* {TASK}, PnF-Qgrad, on perturbed states: Spearman +0.44, {fisher}" in text
    assert f"{TASK}, COMBO, on perturbed states" not in text and f"{TASK}, COMBO, perturbed − seen" not in text
    # each interval over two or more runs is a comparison with 0, adjusted for their number (6 here): the t-tests of
    # the mean z of each set, and of the mean paired difference
    from scipy import stats as scipy_stats
    from statsmodels.stats.multitest import multipletests

    def p_of(values: list[float], fisher: bool = True) -> float:
        return scipy_stats.ttest_1samp(np.arctanh(values) if fisher else values, 0.0).pvalue

    pvalues = [p_of([0.2, 0.3, 0.1]), p_of([0.5, 0.4]), p_of([0.4, 0.5, 0.45]), p_of([0.6, 0.7, 0.8]),
               p_of([0.3, 0.5, 0.5]), p_of([-0.3, -0.2, -0.3], fisher=False)]  # fmt: skip
    holm, bh = (multipletests(pvalues, method=method)[1] for method in ("holm", "fdr_bh"))
    holds = "both" if holm[5] <= 0.05 else "BH only" if bh[5] <= 0.05 else "neither"
    said = (
        f"* {TASK}, PnF-Qgrad, perturbed − seen states (paired: each run's own two sets): Spearman difference -0.27, "
        "95 % t interval [-0.41, -0.12] over 3 runs: lower off the data than on it: the interval excludes 0 below; but "
        "a rank correlation shrinks with the spread of the set it is taken over, and the two sets' spreads are not "
        "compared here, so this is not by itself a worse ranking; "
        f"t-test p = {pvalues[5]:.3f}; adjusted for the number of intervals, "
        f"Holm p = {holm[5]:.3f}, BH q = {bh[5]:.3f}: holds under {holds}."
    )
    assert said in text
    resolved = sum(p <= 0.05 for p in pvalues)
    assert (
        f"Multiplicity: claim (b) gives 6 intervals over two or more runs; {resolved} exclude 0 unadjusted (t-test p ≤ "
        f"0.05), {sum(holm <= 0.05)} once adjusted for their number under Holm's step-down and {sum(bh <= 0.05)} under "
        "Benjamini–Hochberg. The runs of one seed share one dynamics fit"
    ) in text
    assert "over the seen states the diagnostics sample" not in text  # the rollout buffer's measure, once misnamed


def test_a_task_without_true_model_errors_is_named_in_claim_b(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0], "PnF-Qgrad": [70.0, 80.0]})  # no diagnostics recorded
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=50, command="REPORT").read_text()
    assert f"* {TASK}: claim (b) not measured: its runs' diagnostics recorded none." in text
    # a task whose observations do not set the simulator's state (the Adroit pen) says why
    pen = conclusions.no_true_error_sentence("pen-expert-v0", supported=False)
    assert pen.startswith("* pen-expert-v0: claim (b) not measured: its observations do not determine the simulator's state")


def test_claim_b_sentences_follow_the_sign_of_the_interval() -> None:
    better = conclusions.perturbed_seen_sentence("t", "PnF-Qgrad", 4, 0.2, 0.1, 0.3)
    assert "higher off the data than on it: the interval excludes 0; but a rank correlation grows with the spread" in better
    assert better.endswith("so this is not by itself a better ranking.")
    # the other sign has the same caveat: a set of narrower spread lowers a rank correlation by itself
    worse = conclusions.perturbed_seen_sentence("t", "PnF-Qgrad", 4, -0.2, -0.3, -0.1)
    assert "lower off the data than on it: the interval excludes 0 below; but a rank correlation shrinks" in worse
    assert worse.endswith("so this is not by itself a worse ranking.")
    assert ": Spearman difference +0.00, 95 % t interval [-0.20, +0.20]" in conclusions.perturbed_seen_sentence(
        "t", "PnF-Qgrad", 4, -0.001, -0.2, 0.2
    )  # a mean that rounds to 0 has no sign
    unresolved = conclusions.perturbed_seen_sentence("t", "PnF-Qgrad", 4, 0.1, -0.1, 0.3)
    assert unresolved.endswith("no difference between the two sets resolved at this number of runs.")
    one = conclusions.perturbed_seen_sentence("t", "PnF-Qgrad", 1, 0.1, math.nan, math.nan)
    assert one.endswith("Spearman difference +0.10 from one run: no interval.")
    seen = conclusions.uncertainty_error_sentence("t", "COMBO", 1, 0.4, math.nan, math.nan, states="seen")
    assert seen == "* t, COMBO, on seen states: Spearman +0.40 from one run: no interval."
    from sb3_pnf.study.report.statistics import multiplicity

    alone = conclusions.claim_b_multiplicity_sentence(multiplicity([0.01, 0.2]), shared_fits=False)
    assert alone == (
        "Multiplicity: claim (b) gives 2 intervals over two or more runs; 1 exclude 0 unadjusted (t-test p ≤ 0.05), "
        "1 once adjusted for their number under Holm's step-down and 1 under Benjamini–Hochberg."
    )


# ---------------------------------------------------------------------------------------------------- the pilot's gate
def _verdict(converged: bool, reason: str, budget: int | None = None) -> dict:
    return {"budget": budget, "converged": converged, "reason": reason, "last": None, "rule": {}}


def _pilot(folder: Path, tasks: dict[str, tuple[dict, dict]]) -> Path:
    """A pilot folder with a hand-made ``convergence.json``: task -> (score verdict, dataset-Q verdict)."""
    folder.mkdir(parents=True, exist_ok=True)
    verdicts = {
        task: {"run": f"runs/{task}/COMBO/seed300", "steps": 2000, "verdict": score,
               "by_metric": {"score": score, "dataset_q": q}}
        for task, (score, q) in tasks.items()
    }  # fmt: skip
    (folder / "convergence.json").write_text(json.dumps(verdicts))
    return folder


MOVING = "not converged at 2,000 steps (the cap): the score still moves +9.0 over the last 20% (noise 2.0)."
FLAT = "converged from 1,000 steps: over each later window the dataset Q moves at most 1.0%."


def _three_tasks() -> pd.DataFrame:
    """PnF-Qgrad above COMBO on every seed, on t, u and w alike (steps 1000)."""
    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5]})
    return pd.concat([frame, frame.assign(task="u"), frame.assign(task="w")], ignore_index=True)


def test_the_pilot_gate_marks_unsettled_comparisons_descriptive_and_out_of_the_counts(tmp_path: Path) -> None:
    frame = _three_tasks()
    ungated = "\n".join(questions_section(frame, reps=100))
    assert "make 6 comparisons" in ungated and "descriptive" not in ungated  # without --pilot: as before
    # the paper's questions this study does not ask are said to be not asked (no gap in the numbering)
    assert "**2. Does the Q-gradient direction matter (against random directions)?**\n\nNot asked by this study: it " \
        "runs no PnF-Rand." in ungated
    assert "Not asked by this study: it runs no PnF +ve only / PnF -ve only." in ungated and "**Controls" not in ungated
    # the first pilot: t's score still moves (its dataset Q is flat), u's score too; the second ran u again, flat
    first = _pilot(tmp_path / "p1", {"t": (_verdict(False, MOVING), _verdict(True, FLAT, 1000)),
                                     "u": (_verdict(False, MOVING), _verdict(True, FLAT, 1000))})  # fmt: skip
    second = _pilot(tmp_path / "p2", {"u": (_verdict(True, FLAT, 1000), _verdict(True, FLAT, 1000))})
    gate = read_pilots([first, second])
    text = "\n".join(questions_section(frame, reps=100, pilot=gate))
    # t's score comparison is still shown, marked; its dataset-Q comparison counts; w is in no pilot
    assert (
        "* PnF-Qgrad − COMBO, final normalised score, on t — descriptive: the pilot's curve had not settled (not "
        "converged at 2,000 steps (the cap): the score still moves +9.0 over the last 20% (noise 2.0)): +5.00, 95 % t"
    ) in text
    assert "* PnF-Qgrad − COMBO, final average dataset Q-value, on t: -0.50" in text
    assert "* PnF-Qgrad − COMBO, final normalised score, on u: +5.00" in text  # the later pilot's verdict
    assert "* PnF-Qgrad − COMBO, final normalised score, on w — descriptive: no pilot verdict: +5.00" in text
    assert "* PnF-Qgrad − COMBO, final average dataset Q-value, on w — descriptive: no pilot verdict:" in text
    # out of the short verdicts, which name what was left out and why
    assert "* Q1 · PnF-Qgrad vs COMBO, final normalised score: PnF-Qgrad *higher* on u (5: +5.00 [" in text
    assert "* Q1 · PnF-Qgrad vs COMBO, final average dataset Q-value: PnF-Qgrad *lower* on t (5: -0.500 [" in text
    assert ("Left out of these verdicts and of the multiplicity count, shown below as descriptive only (3 comparisons, "
            "of any number of paired seeds; ") in text
    assert (
        "The pilot's curve had not settled: PnF-Qgrad − COMBO, final normalised score, on t. No pilot verdict: "
        "PnF-Qgrad − COMBO, final normalised score, on w; PnF-Qgrad − COMBO, final average dataset Q-value, on w."
    ) in text
    # the multiplicity count drops by the three gated comparisons
    assert ("make 3 comparisons with at least two paired seeds, leaving out 3 descriptive comparisons with two or more "
            "paired seeds;") in text
    # the Outcome tables say the same of each row
    from sb3_pnf.study.report.markdown import tables_section

    tables = "\n".join(tables_section(frame, "COMBO", 100, pilot=gate))
    assert "| in the questions |" in tables and "| counted |" in tables
    assert "descriptive: the pilot's curve had not settled (not converged at 2,000 steps" in tables
    assert "descriptive: no pilot verdict" in tables
    # without a pilot every question's comparison counts; PnF-Rand − COMBO is none of them
    with_rand = pd.concat([frame, frame[frame["variant"] == "PnF-Qgrad"].assign(variant="PnF-Rand")], ignore_index=True)
    ungated = "\n".join(tables_section(with_rand, "COMBO", 100))
    assert "| PnF-Rand |" in ungated and "| not a question's comparison |" in ungated and "| counted |" in ungated
    assert "the questions below judge the 3 rows marked counted by it" in ungated  # PnF-Qgrad on t, u, w


def test_the_aggregates_name_the_tasks_whose_score_the_pilot_had_not_seen_settle(tmp_path: Path) -> None:
    pytest.importorskip("rliable")
    from sb3_pnf.study.report.markdown import aggregates_section

    frame = _three_tasks()
    frame["run_id"] = [f"{r.task}/{r.variant}/seed{r.seed}" for r in frame.itertuples()]  # what rliable's matrices key on
    first = _pilot(tmp_path / "p1", {"t": (_verdict(False, MOVING), _verdict(True, FLAT, 1000)),
                                     "u": (_verdict(True, FLAT, 1000), _verdict(True, FLAT, 1000))})  # fmt: skip
    lines, _ = aggregates_section(frame, "COMBO", tmp_path, 50, 2000, "machine", pilot=read_pilots([first]))
    text = "\n".join(lines)
    assert "The aggregates pool every task's final scores, t, w included, whose score curve had not settled" in text
    plain, _ = aggregates_section(frame, "COMBO", tmp_path, 50, 2000, "machine")
    assert "The aggregates pool" not in "\n".join(plain)


def test_a_pilot_budget_beyond_the_runs_steps_has_not_settled_where_they_stopped() -> None:
    late = _verdict(True, "converged from 5,000 steps: over each later window the score moves at most 1.0.", 5000)
    mark = conclusions.unsettled(late, steps=1000)
    assert mark is not None and mark.startswith("descriptive: the pilot's curve had not settled (at these runs' 1,000")
    assert conclusions.unsettled(late, steps=5000) is None and conclusions.unsettled(None) == conclusions.NO_PILOT


def test_report_pilot_section_provenance_and_missing_or_unreadable_verdicts(tmp_path: Path) -> None:
    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0, 60.0], "PnF-Qgrad": [70.0, 80.0, 90.0]})
    # a missing convergence.json: refused before any work, naming the file and the command that writes it
    missing = tmp_path / "no-pilot"
    with pytest.raises(SystemExit, match=r"no-pilot/convergence\.json does not exist.*python -m sb3_pnf\.study convergence"):
        study_main(["report", str(out), "--no-nn", "--pilot", str(missing)])
    assert not (out / "RESULTS.md").exists() and not (out / "RESULTS.csv").exists()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "convergence.json").write_text("{not json")
    with pytest.raises(StudyError, match=r"broken/convergence\.json cannot be read"):
        read_pilots([broken])
    (broken / "convergence.json").write_text(json.dumps({TASK: {"verdict": _verdict(True, FLAT, 100)}}))
    with pytest.raises(StudyError, match=r"has no verdict on the score curve of 'pointmaze-umaze-v0'"):
        read_pilots([broken])
    # a pilot whose score curve moved at the runs' 200 steps and whose dataset Q settled by 100
    pilot = _pilot(tmp_path / "pilot", {TASK: (_verdict(False, MOVING), _verdict(True, FLAT, 100))})
    study_main(["report", str(out), "--no-nn", "--reps", "50", "--pilot", str(pilot)])
    text = (out / "RESULTS.md").read_text()
    section = text.split("## Convergence gate: what the pilot says of each curve")[1].split("\n## ")[0]
    assert f"`{pilot}` (convergence.json `" in section
    assert f"| {TASK} | `{pilot}/runs/{TASK}/COMBO/seed300` | descriptive: {MOVING[:-1]} | counted: {FLAT[:-1]} |" in section
    assert f"Convergence gate: `{pilot}` (convergence.json `" in text.split("## ")[0]  # the provenance under the tables
    assert f"PnF-Qgrad − COMBO, final normalised score, on {TASK} — descriptive: the pilot's curve had not" in text
    # the commands that reproduce it name the pilot's verdict before the study (and the report's command last)
    reproduce = text.split("## Reproduce")[1]
    assert reproduce.index(f"python -m sb3_pnf.study convergence {pilot}") < reproduce.index(f"--out {out}   # the study")


# ---------------------------------------------------------------------------------------------------- own curves
def _curve_run(folder: Path, score: list[float], q: list[float], steps: list[int]) -> Path:
    """A run folder with the two files the convergence rule reads (what the evaluation callbacks write)."""
    folder.mkdir(parents=True)
    n = len(steps)
    np.savez(folder / "normalized_scores.npz", timesteps=np.array(steps), mean=np.array(score),
             stderr=np.full(n, 1.0), scores=np.array(score)[:, None])  # fmt: skip
    np.savez(folder / "dataset_q.npz", timesteps=np.array(steps), dataset_q=np.array(q))
    return folder


def test_the_mean_curve_averages_the_runs_on_their_common_steps() -> None:
    from sb3_pnf.study.convergence import Curve
    from sb3_pnf.study.report.pilot import mean_curve

    a = Curve(np.array([1, 2, 3]), np.array([1.0, 2.0, 3.0]), np.array([3.0, 3.0, 3.0]), np.array([-1.0, -2.0, -3.0]))
    b = Curve(np.array([2, 3]), np.array([4.0, 5.0]), np.array([4.0, 4.0]), np.array([-4.0, -5.0]))
    mean = mean_curve([a, b])
    assert mean.steps.tolist() == [2, 3] and mean.score.tolist() == [3.0, 4.0] and mean.dataset_q.tolist() == [-3.0, -4.0]
    assert mean.score_se.tolist() == pytest.approx([2.5, 2.5])  # sqrt(3² + 4²) / 2: the s.e. of a mean of two


def test_a_variant_whose_own_curve_still_moves_is_descriptive_though_the_pilot_settled(tmp_path: Path) -> None:
    from types import SimpleNamespace

    from sb3_pnf.study.report.markdown import tables_section
    from sb3_pnf.study.report.pilot import own_curve_checks, pilot_section

    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0, 5.5, 4.5]})
    steps = [600, 800, 900, 1000]  # the window of the last 20 %: 800, 900, 1000
    flat_q, falling_q = [-5.0, -5.0, -5.0, -5.0], [-4.0, -4.5, -5.0, -5.5]  # the second moves -20 % of its magnitude
    results = []
    for variant, q in (("COMBO", flat_q), ("PnF-Qgrad", falling_q)):
        for seed in range(2):
            run = _curve_run(tmp_path / variant / str(seed), [50.0] * 4, q, steps)
            spec = SimpleNamespace(task="t", variant=variant, stage="evaluate")
            results.append(SimpleNamespace(spec=spec, finished=True, run=SimpleNamespace(path=run)))
    settled = _verdict(True, "converged from 1,000 steps: over each later window the score moves at most 1.0.", 1000)
    pilot = read_pilots([_pilot(tmp_path / "pilot", {"t": (settled, _verdict(True, FLAT, 1000))})])
    own = own_curve_checks(results, pilot)
    assert own[("t", "COMBO")].flat == {"score": True, "dataset_q": True} and own[("t", "COMBO")].runs == 2
    assert own[("t", "PnF-Qgrad")].flat == {"score": True, "dataset_q": False}
    gate = pilot.with_own(own)
    text = "\n".join(questions_section(frame, reps=100, pilot=gate))
    # the score comparison counts (both curves flat); the dataset-Q one is descriptive, out of the verdicts and counts
    assert "* PnF-Qgrad − COMBO, final normalised score, on t: +5.00" in text
    q_move = (-5.5 - -4.5) / 5.0  # the least-squares line through 800..1000 over the window's mean magnitude
    assert (
        "* PnF-Qgrad − COMBO, final average dataset Q-value, on t — descriptive: a compared variant's own curve had not "
        f"settled in this study (PnF-Qgrad's moved {q_move:+.1%} over the last 20%, against a tolerance of 5%)"
    ) in text
    assert "A variant's own curve had not settled: PnF-Qgrad − COMBO, final average dataset Q-value, on t." in text
    assert ("make 1 comparison with at least two paired seeds, leaving out 1 descriptive comparison with two or more "
            "paired seeds;") in text
    # the pilot section lays out each variant's own curves; the tables mark the same row
    section = "\n".join(pilot_section(gate, frame))
    settled = "settled: +0.0 over the last 20%, against a threshold of 1.4 (2 × an evaluation's s.e.)"
    assert f"| t | PnF-Qgrad | 2 | {settled} | still moving: " in section
    tables = "\n".join(tables_section(frame, "COMBO", 100, pilot=gate))
    assert "descriptive: a compared variant's own curve had not settled in this study (PnF-Qgrad's" in tables
    # a curve that cannot be judged is named, and leaves its comparisons to the pilot's verdict: a run whose curves
    # are not here, a mean curve that ends before the steps the final values were read at, a NaN in the window
    (tmp_path / "PnF-Qgrad" / "1" / "dataset_q.npz").unlink()
    broken = own_curve_checks(results, pilot)
    assert broken[("t", "PnF-Qgrad")].why == "the curves of 1 of its runs are not readable here"
    assert own_curve_checks(results, pilot, {"t": 2000})[("t", "COMBO")].why == (
        "its mean curve ends at 1,000 steps, before 2,000"
    )
    _curve_run(tmp_path / "nan", [50.0] * 4, [-5.0, float("nan"), -5.0, -5.0], steps)
    results[0] = SimpleNamespace(spec=results[0].spec, finished=True, run=SimpleNamespace(path=tmp_path / "nan"))
    assert own_curve_checks(results, pilot)[("t", "COMBO")].why == "non-finite values in its last window"
    gate = pilot.with_own(broken)
    text = "\n".join(questions_section(frame, reps=100, pilot=gate))
    assert "* PnF-Qgrad − COMBO, final average dataset Q-value, on t: -0.50" in text  # counted, as the pilot says
    section = "\n".join(pilot_section(gate, frame))
    not_judged = "not judged: the curves of 1 of its runs are not readable here"
    assert f"| t | PnF-Qgrad | 2 | {not_judged} | {not_judged} |" in section


def test_runs_whose_dataset_q_leaves_the_range_of_returns_are_named() -> None:
    from sb3_pnf.study.report.markdown import q_range_lines

    # study v3's bounds: pen-expert's rewards -6.26 to 60.99 at γ 0.99 give returns in [-626, 6,099], admitted widened
    # by 10 % of 6,725 a side to [-1,298, 6,772]; UMaze's rewards in [0, 1] give [0, 100], admitted [-10, 110]
    frame = pd.DataFrame(
        {
            "task": ["pen", "pen", "pen", "maze", "maze", "maze"],
            "variant": ["COMBO", "COMBO", "PnF-Qgrad", "COMBO", "COMBO", "PnF-Qgrad"],
            "finished": [True] * 6,
            "final_dataset_q": [14_000.0, 6_500.0, 15_000.0, -3.9, 5.0, -4.6],
            "q_bound_low": [-1_298.3] * 3 + [-10.0] * 3,
            "q_bound_high": [6_772.0] * 3 + [110.0] * 3,
        }
    )
    pen, maze = (line for line in q_range_lines(frame) if line.startswith("* "))
    assert pen.startswith("* pen: 3 of 3 finished runs end above the range of returns (above 6,099;")
    # 6,500 / 6,099.5 = 1.07, 15,000 / 6,099.5 = 2.46
    assert ("values 6,500 to 15,000, 1.1–2.5 times the largest return; 2 of them beyond the admitted 6,772 too, where "
            "the tuning rule's test would count their critics as diverged): COMBO 2 of 2, PnF-Qgrad 1 of 1.") in pen
    assert "Their critics overestimate every return the data allows" in pen
    # below 0 with rewards that are never negative: the critic underestimates, inside what the tuning rule admits
    assert maze.startswith("* maze: 2 of 3 finished runs end below the range of returns (below 0;")
    assert "-4.6 to -3.9; inside the admitted -10, which the tuning rule allows): COMBO 1 of 2, PnF-Qgrad 1 of 1." in maze
    assert "underestimate every return the data allows, so a lower value there is more underestimation" in maze
    inside = frame.assign(final_dataset_q=[1.0, 2.0, 3.0, 5.0, 6.0, 7.0])
    assert q_range_lines(inside) == [] and q_range_lines(frame.drop(columns=["q_bound_high"])) == []


def test_the_papers_results_stand_beside_the_studys_table1() -> None:
    from sb3_pnf.study.report.markdown import paper_lines
    from sb3_pnf.study.report.paper import PAPER_RESULTS

    frame = pd.DataFrame(
        {
            "stage": "evaluate",
            "task": ["walker2d-medium-replay-v0"] * 3 + ["pen-expert-v0", "pen-expert-v0", "my-own-task"],
            "variant": ["COMBO", "COMBO", "PnF-Qgrad", "COMBO", "PnF-Qgrad", "COMBO"],
            "finished": [True, True, True, True, False, True],
            "final_score": [10.0, 20.0, 30.0, 24.0, np.nan, 50.0],
        }
    )
    text = "\n".join(paper_lines(frame, "COMBO"))
    # Table 1's row of walker2d-medium-replay-v2, beside this study's mean ± s.e. (seeds) of the same variants, put on
    # D4RL's references (random 1.63, expert 4592.3) from the measured ones (1.93, 4461.0): 10 -> 9.72, 20 -> 19.43,
    # 30 -> 29.15
    assert ("| walker2d-medium-replay-v0 | Walker2D-v2 Medium-Replay | 56.0 ± 8.6 | 32.1 ± 25.7 | 70.9 ± 4.3 | "
            "14.6 ± 4.9 (2) | 29.1 (1) |") in text  # fmt: skip
    # pen-expert is a figure in the paper: its words, and a variant with no finished run says so (pen's references
    # differ more: measured -127.4 / 3310.5, D4RL's 96.3 / 3076.8, so 24 reads 20.2)
    assert ('* pen-expert-v0 (Pen-v1 Expert, a figure in the paper, no numbers; the paper tuned PnF for it on Pen-v1 '
            'Human): "we find that all methods including '
            "baselines perform poorly\"; this study on D4RL's references: COMBO 20.2 (1) | PnF-Qgrad none finished "
            "yet.") in text  # fmt: skip
    assert "my-own-task" not in text  # a task the registry does not know has no line, and no error
    assert paper_lines(frame[frame["task"] == "my-own-task"], "COMBO") == []
    # beside Table 1, the paper's own caveat on transferring its tuned configuration
    assert "we don't see a complete replication of this trend when transferring" in text
    # re-evaluated on more episodes: the same policies' scores beside the final ones (24 -> 20.2, 12 -> 6.3)
    again = frame.assign(reevaluated_score=[np.nan, np.nan, np.nan, 12.0, np.nan, np.nan],
                         reevaluated_episodes=[np.nan, np.nan, np.nan, 200, np.nan, np.nan])  # fmt: skip
    assert "COMBO 20.2 (1); re-evaluated on 200 episodes: 6.3 (1) | PnF-Qgrad none" in "\n".join(paper_lines(again, "COMBO"))
    # every Table 1 row has its three columns, every other entry its words
    assert all((r.scores is None) != (r.words is None) for r in PAPER_RESULTS.values())
    assert all(len(r.scores) == 3 for r in PAPER_RESULTS.values() if r.scores is not None)


def test_a_comparison_with_a_perturbing_variant_gives_its_move_and_perturbed_share() -> None:
    from sb3_pnf.study.report.questions import step_note

    # study v3's walker2d seed 0 at the last rollout
    frame = pd.DataFrame(
        {
            "task": "w",
            "variant": ["COMBO", "PnF-Qgrad", "PnF-Rand", "Perturb only", "Filter only"],
            "finished": True,
            "pnf_final_distance": [np.nan, 0.481, 0.246, 51.6, 0.0],
            "pnf_final_perturbed_share": [np.nan, 0.23, 1.0, 1.0, 1.0],
        }
    )
    rand = step_note(frame, "w", "PnF-Qgrad", "PnF-Rand")
    assert rand.startswith(" Mean move of the kept perturbed start states at the runs' last rollout: PnF-Qgrad 0.481, "
                           "23% of its augmented starts perturbed at the last rollout (1 run); "
                           "PnF-Rand 0.246, 100%")  # fmt: skip
    # 2.0-fold: a difference that may be the step's, flagged (Q2 asks about the direction)
    assert "the steps differ 2.0-fold, so a difference between them may be the step size's" in rand
    assert "most augmented starts at the last rollout were seen states (PnF-Qgrad 77%; beside the f_aug share" in rand
    assert "close to COMBO" not in rand  # a share of seen starts is not a measured closeness
    assert "the steps differ 107.3-fold" in step_note(frame, "w", "PnF-Qgrad", "Perturb only")
    alike = frame.assign(pnf_final_distance=[np.nan, 0.30, 0.246, 51.6, 0.0])
    assert "1.2-fold;" in step_note(alike, "w", "PnF-Qgrad", "PnF-Rand")  # stated, not flagged
    # a handful of perturbed states does not read 0 %
    few = frame.assign(pnf_final_perturbed_share=[np.nan, 0.0024, 1.0, 1.0, 1.0])
    text = step_note(few, "w", "PnF-Qgrad", "COMBO")
    assert "0.2% of its augmented starts perturbed" in text
    assert "(PnF-Qgrad 99.8%;" in text  # the seen states beside them do not read 100 %
    combo = step_note(frame, "w", "PnF-Qgrad", "COMBO")  # Q1: one side perturbs
    assert "PnF-Qgrad 0.481" in combo and "COMBO" in combo.split("; ", 1)[1]
    assert step_note(frame, "w", "Filter only", "COMBO") == ""  # neither moves a state
    # the same step settings (Perturb only is PnF-Qgrad without its filter): the gap is the filter's, not flagged
    same = {("w", "PnF-Qgrad"): ("qgrad", 0.5, 4), ("w", "Perturb only"): ("qgrad", 0.5, 4),
            ("w", "PnF-Rand"): ("random", 0.5, 1)}  # fmt: skip
    unfiltered = step_note(frame, "w", "PnF-Qgrad", "Perturb only", same)
    assert "the kept moves differ 107.3-fold at the same step settings (δmax, n_steps, direction): the filter's" in unfiltered
    assert "may be the step size's" not in unfiltered
    assert "may be the step size's" in step_note(frame, "w", "PnF-Qgrad", "PnF-Rand", same)
    # pen-expert's PnF-Qgrad: 2 % perturbed over training, 0.3 % at the end: hardly the perturbation's
    pen = frame.assign(pnf_final_perturbed_share=[np.nan, 0.003, 1.0, 1.0, 1.0],
                       pnf_perturbed_share=[np.nan, 0.024, 1.0, 1.0, 1.0])  # fmt: skip
    text = step_note(pen, "w", "PnF-Qgrad", "COMBO")
    assert "0.3% of its augmented starts perturbed at the last rollout, 2% over training (1 run)" in text
    assert "almost none of the augmented starts were perturbed states over training (PnF-Qgrad 2% perturbed)" in text
    assert "hardly the perturbation's" in text and "most augmented starts at the last rollout" not in text
    # the study's own settings: PnF-Qgrad's chosen configuration, Perturb only its own
    from sb3_pnf.study.report.questions import step_settings

    study = load_study(Path(__file__).parents[1] / "studies" / "cpu.yml")
    assert step_settings(None) == {}
    assert all(len(v) == 6 for v in step_settings(study).values())


def test_a_pilot_on_another_copy_of_the_dataset_is_named(tmp_path: Path) -> None:
    from sb3_pnf.study.report.pilot import Pilot, PilotGate, copy_lines

    (tmp_path / "state").mkdir()
    state = {"inputs": {"dataset": "a" * 64}}
    (tmp_path / "state" / "t__combo__seed300.json").write_text(json.dumps(state))
    (tmp_path / "state" / "u__combo__seed300.json").write_text(json.dumps({"inputs": {"dataset": "b" * 64}}))
    verdicts = {task: {"run": f"runs/{task}/combo/seed300"} for task in ("t", "u")}
    gate = PilotGate([Pilot(tmp_path, "digest", verdicts)])
    frame = pd.DataFrame({"task": ["t", "t", "u"], "variant": "COMBO", "stage": "evaluate", "finished": True,
                          "dataset": ["c" * 12, "c" * 12, "b" * 12]})  # fmt: skip
    (line,) = [line for line in copy_lines(gate, frame) if line]
    assert line.startswith(f"* t: the pilot's run trained on copy `{'a' * 12}` of the dataset, this study's runs on "
                           f"`{'c' * 12}`")  # fmt: skip
    assert copy_lines(gate, frame[frame["task"] == "u"]) == []  # the same copy: nothing to say


def test_the_baseline_is_set_beside_its_datas_own_behaviour() -> None:
    from sb3_pnf.study.report.markdown import behaviour_lines

    frame = pd.DataFrame({"task": ["w", "w", "p", "u"], "variant": "COMBO", "stage": "evaluate", "finished": True,
                          "final_score": [10.0, 13.0, 120.0, 50.0]})  # fmt: skip
    (line, _) = behaviour_lines(frame, "COMBO", {"w": (12.3, 0.4), "p": (93.4, 0.7)})
    assert line.startswith("The data's own behaviour on the same references (its dataset card, mean ± s.e. over its "
                           "episodes): w 12.3 ± 0.4; p 93.4 ± 0.7.")  # fmt: skip
    # COMBO's 11.5 on w is at or below its data's 12.3; on p it is above; u has no card scored over episodes
    assert "COMBO ends at or below its data's behaviour on w (COMBO 11.5 over 2 seeds): " in line and "p (" not in line
    assert behaviour_lines(frame, "COMBO", {}) == []


# ---------------------------------------------------------------------------------------------------- kept states
def _in_band_diagnostics(path: Path, inside: int, rank: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    A PnF run's diagnostics whose last evaluation has ``inside`` perturbation candidates strictly inside the band
    (0.25, 0.75) with true error ``2 u`` (``rank="up"``) or ``1 - u`` (``"down"``), 10 above the band, one exactly on
    its lower edge (the filter's test is strict: not kept) and one without a true error. All but 5 seen states lie in
    the band, with errors spread from 0.1 to 0.9; the 5 outside it err by 100, which a reference taken over every seen
    state would carry. The first evaluation's band holds every state, so a report reading it is caught. Returns the
    kept candidates' uncertainty and error, and the in-band seen states' error.
    """
    kept = np.linspace(0.3, 0.7, inside)
    u = np.concatenate([kept, np.full(10, 0.9), [0.25, 0.5]])
    kept_error = 2 * kept if rank == "up" else 1 - kept
    error = np.concatenate([kept_error, np.full(10, 3.0), [0.1, np.nan]])
    width = len(u)
    seen_error = np.linspace(0.1, 0.9, width - 5)
    u_seen = np.concatenate([np.full(width - 5, 0.5), np.full(5, 0.9)])
    np.savez(
        path / "dynamics_diagnostics.npz",
        timesteps=np.array([100, 200]),
        u_low=np.array([0.0, 0.25]),
        u_high=np.array([10.0, 0.75]),
        uncertainty=np.zeros((2, width)),
        model_error=np.full((2, width), np.nan),
        error_uncertainty_spearman=np.array([0.1, 0.2]),
        error_uncertainty_spearman_seen=np.array([0.1, 0.2]),
        error_uncertainty_spearman_perturbed=np.array([0.1, 0.2]),
        uncertainty_seen=np.stack([u_seen, u_seen]),
        model_error_seen=np.stack([np.concatenate([seen_error, np.full(5, 100.0)])] * 2),
        uncertainty_perturbed=np.stack([u, u]),
        model_error_perturbed=np.stack([error, error]),
    )
    return kept, kept_error, seen_error


def test_claim_b_on_the_perturbed_states_the_filter_keeps(tmp_path: Path) -> None:
    from sb3_pnf.study.report.collect import MIN_IN_BAND, TAIL_QUANTILE

    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0, 60.0], "PnF-Qgrad": [70.0, 80.0, 90.0]})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    # seeds 0 and 2 keep enough for a ratio and a correlation (rising, then falling), seed 1 too few
    plan = {0: (30, "up"), 1: (MIN_IN_BAND - 15, "up"), 2: (25, "down")}
    made = {}
    for spec in folder.study.runs:
        if spec.variant == "PnF-Qgrad":
            made[spec.seed] = _in_band_diagnostics(folder.run_folder(spec), *plan[spec.seed])
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=50, command="REPORT").read_text()
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv").set_index(["variant", "seed"])
    # the share among the candidates with a true error (the one without is left out; the edge state is not kept)
    for seed, (inside, _) in plan.items():
        assert frame.at[("PnF-Qgrad", seed), "perturbed_in_band_share"] == pytest.approx(inside / (inside + 11))
    # medians against the in-band seen states only (the five outside err by 100 and would double a mean)
    ratios, tails = [], []
    for seed in (0, 2):
        _, kept_error, seen_error = made[seed]
        ratios.append(np.median(kept_error) / np.median(seen_error))
        tails.append(np.mean(kept_error > np.quantile(seen_error, TAIL_QUANTILE)))
        assert frame.at[("PnF-Qgrad", seed), "in_band_error_ratio"] == pytest.approx(ratios[-1])
        assert frame.at[("PnF-Qgrad", seed), "in_band_error_tail_share"] == pytest.approx(tails[-1])
    assert tails[0] > tails[1] == 0.0  # 2u reaches above the seen states' 0.82 for u > 0.41, 1 - u nowhere
    assert frame.at[("PnF-Qgrad", 0), "uncertainty_error_spearman_in_band"] == pytest.approx(1.0)
    assert frame.at[("PnF-Qgrad", 2), "uncertainty_error_spearman_in_band"] == pytest.approx(-1.0)
    for column in ("in_band_error_ratio", "in_band_error_tail_share", "uncertainty_error_spearman_in_band"):
        assert math.isnan(frame.at[("PnF-Qgrad", 1), column])  # 5 kept: too few
    assert frame[["perturbed_in_band_share"]].loc["COMBO"].isna().all().all()  # COMBO perturbs nothing
    # the sentence: the share over the three runs, the geometric mean ratio over the two that kept enough
    line = next(x for x in text.splitlines() if x.startswith(f"* {TASK}, PnF-Qgrad: ") and "inside the band" in x)
    shares = np.mean([inside / (inside + 11) for inside, _ in plan.values()])
    assert f"{shares:.0%} of the perturbation candidates lie inside the band (mean over 3 runs; per run 73%, 31%, 69%)" in line
    geometric = math.exp(np.mean(np.log(ratios)))
    assert f"Over the 2 of 3 runs with {MIN_IN_BAND} or more: their median true one-step error is {geometric:.2f}×" in line
    assert f"(geometric mean; per run {ratios[0]:.2f}×, {ratios[1]:.2f}×; 95 % t interval on the log ratio [" in line
    tail = f"{np.mean(tails):.0%} of them err above the 90% quantile of those seen states' errors (10% where the two err"
    assert tail in line
    assert "per run +1.00, -1.00" in line
    assert "descriptive and outside the count above" in text and "lowers a rank correlation" in text
    assert "less well" not in line and "better than" not in line  # descriptive: no verdict


def test_in_band_sentences_without_kept_states() -> None:
    row = pd.Series({"n": 2, "shares": (0.0, 0.0), "share": 0.0, "n_kept": 0})
    assert "none of the perturbation candidates lies inside the band, in any of 2 runs" in conclusions.in_band_sentence(
        "t", "PnF-Qgrad", row, 20, 0.9
    )
    few = row.copy()
    few["shares"], few["share"] = (0.002, 0.003), 0.0025
    text = conclusions.in_band_sentence("t", "PnF-Qgrad", few, 20, 0.9)
    assert "0.2% of the perturbation candidates lie inside the band (mean over 2 runs; per run 0.2%, 0.3%)" in text
    assert "no run has 20 or more of them, too few to compare their errors" in text
    # one run: no interval; a bound just above 1 keeps a third decimal
    kept = pd.Series({"n": 1, "shares": (0.5,), "share": 0.5, "n_kept": 1, "ratio": 1.2, "ratio_low": float("nan"),
                      "ratio_high": float("nan"), "ratios": (1.2,), "tail_share": 0.12, "tail_shares": (0.12,), "rho": 0.3,
                      "rho_low": float("nan"), "rho_high": float("nan"), "rhos": (0.3,)})  # fmt: skip
    text = conclusions.in_band_sentence("t", "PnF-Rand", kept, 20, 0.9)
    assert "is 1.20× that of the seen states inside the same band (geometric mean; one run: no interval)" in text
    two = kept.copy()
    two["n"], two["n_kept"], two["ratios"], two["ratio_low"], two["ratio_high"] = 2, 2, (1.1, 1.3), 1.004, 1.43
    two["shares"], two["tail_shares"], two["rhos"] = (0.5, 0.5), (0.1, 0.14), (0.2, 0.4)
    assert "[1.004×, 1.43×])" in conclusions.in_band_sentence("t", "PnF-Rand", two, 20, 0.9)


def test_the_dataset_q_over_training_is_compared_descriptively(tmp_path: Path) -> None:
    from sb3_pnf.analysis.runs import Run
    from sb3_pnf.study.report.collect import training_dataset_q

    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0, 60.0], "PnF-Qgrad": [70.0, 80.0, 90.0]})
    folder = StudyFolder(out, load_study(out / "study.yml"))
    resumed = next(r for r in folder.study.runs if r.variant == "COMBO" and r.seed == 1)
    folder.write_state(resumed, attempts=3)  # resumed twice from a checkpoint
    text = write_report(out, output=tmp_path / "report", nn_distances=False, reps=50, command="REPORT").read_text()
    frame = pd.read_csv(tmp_path / "report" / "RESULTS.csv").set_index(["variant", "seed"])
    assert frame.at[("COMBO", 1), "attempts"] == 3
    # the hand-made curves are -1 then -2 - score / 100: their mean, -1.5 - score / 200
    assert frame.at[("PnF-Qgrad", 2), "training_dataset_q"] == pytest.approx(-1.5 - 90 / 200)
    section = text.split("Average dataset Q-value over training, variant minus COMBO")[1].split("\n\n")[1]
    assert f"| {TASK} | PnF-Qgrad | 0, 1, 2 | -0.125 |" in section  # -(20, 25, 30) / 200, at three significant digits
    # evaluation by evaluation: equal at the first (a tie is not below), below at the second, on every seed
    said = f"* PnF-Qgrad on {TASK}: below at 3 of 6 evaluations (50%; seed 0: 1 of 2, seed 1: 1 of 2, seed 2: 1 of 2)."
    assert said in text.split("Average dataset Q-value over training, variant minus COMBO")[1]
    # ... and beside the short verdicts, as the paper words its claim
    short = text.split("In short")[1].split("**1. ")[0]
    # with the paired difference of the means over training, -(20, 25, 30) / 200, and its t interval
    from scipy import stats as scipy_stats

    half = scipy_stats.t.ppf(0.975, 2) * 0.025 / math.sqrt(3)
    gap = f"mean over training -0.125 [{-0.125 - half:+.3f}, {-0.125 + half:+.3f}]"
    assert (f"* Q1 over training (descriptive, outside the verdicts and the multiplicity count) · PnF-Qgrad vs COMBO, "
            "average dataset Q-value below COMBO's at each evaluation of the same seed (and the paired difference of the "
            f"mean over training, PnF-Qgrad − COMBO, with its 95 % t interval): 3 of 6 on {TASK} (3 seeds; {gap}).") in short
    assert 'The paper words its dataset-Q claim over training ("throughout the 500 epochs' in short
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "0.monitor.csv").write_text("")
    assert math.isnan(training_dataset_q(Run(empty)))


def test_pnf_runs_without_kept_statistics_are_named_not_dropped(tmp_path: Path) -> None:
    from sb3_pnf.analysis.pnf_log import PNF_SUMMARY

    out = make_study_folder(tmp_path, {"COMBO": [50.0, 55.0, 60.0], "PnF-Qgrad": [70.0, 80.0, 90.0]})
    # hand-made runs have no TensorBoard events: as a folder continued on a machine that lost them
    text = write_report(out, output=tmp_path / "r1", nn_distances=False, reps=50, command="REPORT").read_text()
    section = text.split("## How far PnF moved the start states")[1].split("\n## ")[0]
    assert "No PnF statistics for 3 finished PnF runs: their TensorBoard events are not in this folder" in section
    assert section.rstrip().endswith(f"so they are not in this section: PnF-Qgrad on {TASK}: seeds 0, 1, 2.")
    # one run's summary kept beside it: in the table, the other two named, the statistics over that seed only
    folder = StudyFolder(out, load_study(out / "study.yml"))
    kept = next(r for r in folder.study.runs if r.variant == "PnF-Qgrad" and r.seed == 1)
    (folder.log_folder(kept) / PNF_SUMMARY).write_text(json.dumps({"mean_distance": 0.25, "final_distance": 0.5}))
    text = write_report(out, output=tmp_path / "r2", nn_distances=False, reps=50, command="REPORT").read_text()
    section = text.split("## How far PnF moved the start states")[1].split("\n## ")[0]
    assert f"| {TASK} | PnF-Qgrad | " in section and "| 0.250 (1) |" in section
    assert "No PnF statistics for 2 finished PnF runs" in section
    assert "(each statistic above is over the other seeds)" in section
    assert section.rstrip().endswith(f": PnF-Qgrad on {TASK}: seeds 0, 2.")


def test_table1_rows_over_different_seeds_are_named() -> None:
    from sb3_pnf.study.report.markdown import seed_set_lines

    frame = _question_frame({"PnF-Qgrad": [5.0, 6.0, 4.0]})  # COMBO has seeds 0–4, PnF-Qgrad 0–2
    (intro, _, line, _) = seed_set_lines(frame)
    assert intro.startswith("Cells over different seeds (the study is not finished)")
    assert line == "* t: COMBO 0, 1, 2, 3, 4; PnF-Qgrad 0, 1, 2."
    assert seed_set_lines(_question_frame({"PnF-Qgrad": [5.0] * 5})) == []  # the same seeds: nothing to say


def test_table1_rows_over_the_shared_seeds() -> None:
    from sb3_pnf.study.report.markdown import shared_seed_lines

    # COMBO at 50 + seed on seeds 0–4, PnF-Qgrad 5 above it on 0–2: over every seed COMBO's mean is 52.0 and its cell
    # is not comparable with PnF-Qgrad's; over the shared seeds 0–2 COMBO's is 51.0 ± 0.6 and PnF-Qgrad's 56.0 ± 0.6
    frame = _question_frame({"PnF-Qgrad": [5.0, 5.0, 5.0]})
    (intro, _, table, _) = shared_seed_lines(frame)
    assert intro.startswith("The same rows over the seeds every variant of the task has finished")
    assert "| t | 0, 1, 2 | 51.0 ± 0.6 (3) | 56.0 ± 0.6 (3) |" in table and "52.0" not in table
    (_, _, q_table, _) = shared_seed_lines(frame, key="final_dataset_q")  # the dataset Q is -score / 10
    assert "| t | 0, 1, 2 | -5.10 ± 0.06 (3) | -5.60 ± 0.06 (3) |" in q_table
    assert shared_seed_lines(_question_frame({"PnF-Qgrad": [5.0] * 5})) == []  # the same seeds: the table above
