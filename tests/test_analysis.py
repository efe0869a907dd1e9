"""sb3_pnf.analysis: every plot command writes a non-empty PNG from runs recorded by train.py (tiny PointMaze runs)."""

from __future__ import annotations

import json
import shlex
from pathlib import Path

import numpy as np
import pytest
import torch as th
from conftest import TINY_ZOO_PARAMS

from sb3_pnf.analysis import (
    Run,
    aggregate_curves,
    categorize,
    expand_runs,
    filter_response,
    load_run_model,
    nearest_neighbor_distances,
    parse_groups,
    plot_filter_response,
    uncertainty_vs_error,
    unseen_state_distances,
)
from sb3_pnf.analysis.__main__ import main as analysis_main
from sb3_pnf.analysis.studies import perturb_states, perturbation_space
from sb3_pnf.zoo.cli import train

TASK = "pointmaze-umaze-v0"
TINY = [*TINY_ZOO_PARAMS, "rollout_batch_size:300"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Recorded runs: COMBO (2 seeds, the second on half the dataset), COMBO PnF-Qgrad, PnF-Rand (own log folder)."""
    root = tmp_path_factory.mktemp("logs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari")))

        def run(algo: str, folder: Path, seed: int, *params: str) -> None:
            argv = ["--algo", algo, "--env", TASK, "-n", "100", "--eval-freq", "50", "--eval-episodes", "1"]
            train([*argv, "--seed", str(seed), "-f", str(folder), "-params", *TINY, *params])

        run("combo", root, 0)
        run("combo", root, 1, "dataset_fraction:0.5")
        run("combo_pnf", root, 0)
        run("combo_pnf", root / "pnf_rand", 0, "perturbation:'random'", "n_steps:1", "delta_max:0.1")
        yield root


def assert_png(path: Path) -> None:
    assert path.is_file() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_runs_are_read(logs: Path) -> None:
    runs = expand_runs(str(logs / "combo" / f"{TASK}_*"))
    assert [r.path.name for r in runs] == [f"{TASK}_1", f"{TASK}_2"]
    run = runs[0]
    assert run.algo == "combo" and run.env == TASK and run.hyperparams["dataset"] == TASK
    steps, values, name = run.score_curve()
    assert list(steps) == [50, 100] and name == "normalised score" and np.isfinite(values).all()
    assert list(run.q_curve()[0]) == [50, 100]
    assert run.final_score() is not None and run.model_path().name == f"{TASK}.zip"
    groups = parse_groups([f"COMBO={logs}/combo/{TASK}_*", str(logs / "combo_pnf")])
    assert {k: len(v) for k, v in groups.items()} == {"COMBO": 2, "combo_pnf": 1}
    with pytest.raises(FileNotFoundError, match="No run folder matches"):
        expand_runs(str(logs / "nothing_*"))


@pytest.mark.slow
def test_curves_command(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "curves.png"
    analysis_main(
        ["curves", "--runs", f"COMBO={logs}/combo/{TASK}_*", "--runs", f"PnF-Qgrad={logs}/combo_pnf/{TASK}_1", "-o", str(out)]
    )
    assert_png(out)


@pytest.mark.slow
def test_a_curve_of_one_evaluation_is_drawn_as_a_point(logs: Path, tmp_path: Path, monkeypatch) -> None:
    from matplotlib.axes import Axes

    from sb3_pnf.analysis.plots import plot_learning_curves
    from sb3_pnf.analysis.runs import Run

    markers = []
    plot = Axes.plot

    def recording_plot(self, *args, **kwargs):
        markers.append((len(args[0]), kwargs.get("marker")))
        return plot(self, *args, **kwargs)

    monkeypatch.setattr(Axes, "plot", recording_plot)
    two = Run(logs / "combo" / f"{TASK}_1")  # evaluated at steps 50 and 100: a line
    one = Run(logs / "combo_pnf" / f"{TASK}_1")
    monkeypatch.setattr(one, "score_curve", lambda: tuple(x[:1] if i < 2 else x for i, x in enumerate(two.score_curve())))
    monkeypatch.setattr(one, "q_curve", lambda: tuple(x[:1] for x in two.q_curve()))
    assert_png(plot_learning_curves({"COMBO": [two], "PnF": [one]}, tmp_path / "curves.png"))
    assert sorted(markers) == [(1, "o"), (1, "o"), (2, None), (2, None)]  # score and Q panels


@pytest.mark.slow
def test_uncertainty_command_from_recording_and_from_model(logs: Path, tmp_path: Path) -> None:
    run = logs / "combo_pnf" / f"{TASK}_1"
    analysis_main(["uncertainty", "--run", str(run), "-o", str(tmp_path / "recorded.png")])
    assert_png(tmp_path / "recorded.png")
    analysis_main(["uncertainty", "--run", str(run), "--compute", "--n-states", "300", "-o", str(tmp_path / "computed.png")])
    assert_png(tmp_path / "computed.png")


@pytest.mark.slow
def test_nn_distance_command(logs: Path, tmp_path: Path, monkeypatch) -> None:
    import sb3_pnf.analysis.__main__ as cli

    out, npz = tmp_path / "nn.png", tmp_path / "nn.npz"
    drawn = []
    plot = cli.plot_nn_distances
    monkeypatch.setattr(cli, "plot_nn_distances", lambda *a, **kw: drawn.append(kw) or plot(*a, **kw))
    analysis_main(
        [
            "nn-distance",
            "--runs",
            f"COMBO={logs}/combo/{TASK}_1",
            "--runs",
            f"PnF-Qgrad={logs}/combo_pnf/{TASK}_1",
            "--runs",
            f"PnF-Rand={logs}/pnf_rand/combo_pnf/{TASK}_1",
            "--n-starts",
            "200",
            "--save-npz",
            str(npz),
            "-o",
            str(out),
        ]
    )
    assert_png(out)
    saved = np.load(npz)
    assert {f"{label}_h{h}" for label in ("COMBO", "PnF-Qgrad", "PnF-Rand") for h in (1, 5, 10)} == set(saved.files)
    lengths = {load_run_model(Run(logs / "combo" / f"{TASK}_1")).rollout_length}
    assert drawn[0]["trained_horizon"] == lengths.pop()  # the runs' own rollout length marks the panels beyond it
    assert all((saved[k] > 0).all() for k in saved.files)


@pytest.mark.slow
def test_dataset_fraction_command(logs: Path, tmp_path: Path) -> None:
    out = tmp_path / "fraction.png"
    analysis_main(["dataset-fraction", "--runs", f"COMBO={logs}/combo", "--runs", f"PnF={logs}/combo_pnf", "-o", str(out)])
    assert_png(out)
    fractions = sorted(r.dataset_fraction for r in expand_runs(str(logs / "combo")))
    assert fractions == [0.5, 1.0]


@pytest.mark.slow
def test_missing_recordings_say_what_to_do(logs: Path, tmp_path: Path) -> None:
    empty = tmp_path / "combo" / f"{TASK}_1" / TASK
    empty.mkdir(parents=True)
    (empty / "config.yml").write_text("dataset: pointmaze-umaze-v0\n")
    with pytest.raises(SystemExit, match=r"no dynamics_diagnostics\.npz"):
        analysis_main(["uncertainty", "--run", str(empty.parent), "-o", str(tmp_path / "x.png")])
    with pytest.raises(SystemExit, match="None of the runs"):
        analysis_main(["curves", "--runs", str(empty.parent), "-o", str(tmp_path / "x.png")])


@pytest.mark.slow
def test_evaluate_command_reproduces_the_final_evaluation_and_gives_each_block(logs: Path, tmp_path: Path, capsys) -> None:
    run = logs / "combo" / f"{TASK}_1"
    final = json.loads((run / "final_evaluation.json").read_text())  # the run's one final episode (--eval-episodes 1)
    # from the run's own seed the first episodes are its final evaluation's: the same score, exactly
    out = tmp_path / "again.json"
    analysis_main(["evaluate", "--run", str(run), "--episodes", "4", "--block", "2", "--save-json", str(out)])
    again = json.loads(out.read_text())
    assert again["seed"] == 0 and again["n_episodes"] == 4
    assert again["returns"][0] == pytest.approx(final["returns"][0])
    assert again["normalized_scores"][0] == pytest.approx(final["normalized_scores"][0])
    scores = again["normalized_scores"]
    assert again["blocks"] == pytest.approx([np.mean(scores[:2]), np.mean(scores[2:])])
    assert again["block_sd"] == pytest.approx(np.std(again["blocks"], ddof=1))
    said = capsys.readouterr().out
    assert f"normalised score {np.mean(scores):.1f} ± " in said and "over 4 episodes from evaluation seed 0" in said
    assert "Blocks of 2 episodes, in order: " in said
    # one block has no spread to give
    analysis_main(["evaluate", "--run", str(run), "--episodes", "2", "--block", "2"])
    assert "Blocks of" not in capsys.readouterr().out
    # a run whose config normalises its envs is refused: its evaluation env is not the plain one
    import shutil

    copy = tmp_path / "combo" / f"{TASK}_1"
    shutil.copytree(run, copy)
    config = copy / TASK / "config.yml"
    config.write_text(config.read_text() + "  - - normalize\n    - true\n")  # one more pair of the zoo's OrderedDict
    with pytest.raises(SystemExit, match="was trained with normalize in its config"):
        analysis_main(["evaluate", "--run", str(copy), "--episodes", "2"])


def test_evaluate_command_refuses_blocks_that_do_not_divide_the_episodes(tmp_path: Path) -> None:
    # refused before any run folder or model is read (this one does not exist)
    with pytest.raises(SystemExit, match=r"block must split the episodes into whole blocks, got episodes 50 and block 20"):
        analysis_main(["evaluate", "--run", str(tmp_path / "nowhere"), "--episodes", "50", "--block", "20"])
    with pytest.raises(SystemExit, match="episodes must be at least 1, got 0"):
        analysis_main(["evaluate", "--run", str(tmp_path / "nowhere"), "--episodes", "0"])
    with pytest.raises(SystemExit, match="is not a run folder"):
        analysis_main(["evaluate", "--run", str(tmp_path / "nowhere"), "--episodes", "10"])


@pytest.mark.slow
def test_studies(logs: Path) -> None:
    model = load_run_model(Run(logs / "combo_pnf" / f"{TASK}_1"))
    data = uncertainty_vs_error(model, TASK, n_states=200, horizon=2)
    assert data["uncertainty"].shape == data["model_error"].shape == (200,)
    assert np.isfinite(data["model_error"]).all() and float(data["u_low"]) < float(data["u_high"])
    assert set(np.unique(data["category"])) <= {0, 1, 2}
    distances = unseen_state_distances(model, horizons=(1, 3), n_starts=100)
    assert set(distances) == {1, 3} and all((d > 0).all() for d in distances.values())
    assert model.f_aug == 0.5  # the study's f_aug=1.0 override is undone


@pytest.mark.slow
def test_filter_response(logs: Path, tmp_path: Path) -> None:
    model = load_run_model(Run(logs / "combo_pnf" / f"{TASK}_1"))
    deltas = (0.01, 1.0, 1000.0)
    response = filter_response(model, TASK, delta_maxes=deltas, n_steps=2, n_states=100, n_reference=500)
    rows = response["rows"]
    assert [(r["perturbation"], r["delta_max"]) for r in rows] == [
        ("seen", 0.0),
        *(("qgrad", d) for d in deltas),
        *(("random", d) for d in deltas),
    ]
    seen, qgrad, rand = rows[0], rows[1:4], rows[4:]
    assert [r["n_candidates"] for r in rows] == [100, 200, 200, 200, 100, 100, 100]  # every Q-gradient iterate
    # seen states: nothing moved, none in a wall, their uncertainty spread over the band as the band was made
    assert seen["mean_move"] == 0 and seen["median_nn_distance"] == 0 and seen["wall_share"] == 0
    assert 0.3 < seen["share_mid"] < 0.7 and response["band"]["u_low"] < response["band"]["u_high"]
    for part in (qgrad, rand):
        moves = [r["mean_move"] for r in part]
        assert moves == sorted(moves) and moves[0] > 0
        # hundreds of units off the maze: outside it, and the ensemble disagrees there
        assert part[-1]["wall_share"] > 0.8 and part[-1]["share_high"] > 0.8  # (|eta| ~ U(0, 1000): a few stay near)
        for r in part:
            assert abs(r["share_low"] + r["share_mid"] + r["share_high"] - 1) < 1e-9 and np.isfinite(r["mean_error"])
    assert rand[0]["mean_move"] == pytest.approx(0.005, rel=0.05)  # one step of |eta| ~ U(0, 0.01) on the unit sphere
    # the unit-direction Q-gradient step: |eta| after one step, at most 2 |eta| after two, whatever the Q scale
    unit = filter_response(model, TASK, delta_maxes=(0.01, 1.0), perturbations=("qgrad-unit",), n_steps=2,
                           n_states=100, n_reference=500)["rows"][1:]  # fmt: skip
    assert [r["perturbation"] for r in unit] == ["qgrad-unit"] * 2 and [r["n_candidates"] for r in unit] == [200, 200]
    for r in unit:
        assert 0.5 * r["delta_max"] / 2 < r["mean_move"] <= 1.5 * r["delta_max"] / 2 * 1.1
    with pytest.raises(ValueError, match="perturbations must be"):
        filter_response(model, TASK, perturbations=("gradient",))
    with pytest.raises(ValueError, match="delta_max must be > 0"):
        filter_response(model, TASK, delta_maxes=(0.0,))
    with pytest.raises(ValueError, match="n_steps must be >= 1"):
        filter_response(model, TASK, n_steps=0)
    # a task without a simulator: no true errors, and the figure says so instead of failing on a log axis
    no_errors = {**response, "rows": [{**r, "mean_error": float("nan"), "mean_error_kept": float("nan")} for r in rows]}
    assert_png(plot_filter_response(no_errors, tmp_path / "no_errors.png"))
    # a COMBO baseline is measured as PnF would move its states on the task: the goal stays, over all members
    combo = load_run_model(Run(logs / "combo" / f"{TASK}_1"))
    starts = combo.dataset.sample_observations(20)
    space = perturbation_space(combo, TASK)
    moved = perturb_states(combo, starts, delta_max=1.0, space=space)
    goal = ~space.movable
    goal[[dependent for dependent, _ in space.ties]] = False  # achieved_goal follows the position
    assert goal.any() and th.equal(moved[:, goal], starts[:, goal]) and not th.equal(moved, starts)
    combo_response = filter_response(combo, TASK, delta_maxes=(1.0,), perturbations=("random",), n_states=50)
    assert combo_response["band"]["members"] == "all" and combo_response["rows"][1]["mean_move"] > 0
    out, saved = tmp_path / "filter.png", tmp_path / "filter.json"
    run = logs / "combo_pnf" / f"{TASK}_1"
    args = ["filter-response", "--run", str(run), "--deltas", "0.1", "--n-states", "50", "--save-json", str(saved)]
    analysis_main([*args, "-o", str(out)])
    assert_png(out)
    saved_response = json.loads(saved.read_text())
    assert len(saved_response["rows"]) == 3  # strict JSON: a NaN would not parse as a number here
    assert saved_response["command"] == "python -m sb3_pnf.analysis " + shlex.join([*args, "-o", str(out)])


@pytest.mark.parametrize("dim", [2, 6, 12])  # by k-d tree up to 8 dimensions, by matrix product above
def test_nearest_neighbor_distances_are_exact(dim: int) -> None:
    rng = np.random.default_rng(0)
    reference = rng.normal(size=(500, dim)).astype(np.float32) * 100.0
    queries = np.concatenate([reference[:10], reference[10:20] + 0.01, rng.normal(size=(30, dim)).astype(np.float32)])
    d = nearest_neighbor_distances(queries, reference, chunk=7)
    brute = np.sqrt(((queries[:, None, :].astype(np.float64) - reference[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(d, brute, rtol=1e-4, atol=1e-4)
    assert d.dtype == np.float32 and (d[:10] == 0).all() and (d[10:] > 0).all()
    assert nearest_neighbor_distances(queries[:0], reference).shape == (0,)
    # a memory bound of three queries' distances per block: more blocks, the same distances
    small = nearest_neighbor_distances(queries, reference, max_block_bytes=3 * 4 * len(reference))
    np.testing.assert_allclose(small, brute, rtol=1e-4, atol=1e-4)


def test_a_checkpoint_is_never_taken_for_the_final_model(tmp_path: Path) -> None:
    from sb3_pnf.analysis.runs import Run

    folder = tmp_path / f"{TASK}_1"
    folder.mkdir()
    for name in ("rl_model_100_steps.zip", "rl_model_200_steps.zip", "best_model.zip"):
        (folder / name).write_bytes(b"")
    run = Run(folder)
    with pytest.raises(FileNotFoundError, match="No final model"):  # the policy at step 100 is not the final one
        run.model_path()
    assert run.model_path(best=True).name == "best_model.zip"
    (folder / "renamed.zip").write_bytes(b"")  # a final model saved under another name is still found
    assert run.model_path().name == "renamed.zip"
    (folder / f"{TASK}.zip").write_bytes(b"")
    assert run.model_path().name == f"{TASK}.zip"


def test_helpers() -> None:
    assert list(categorize([0.1, 0.5, 0.9, 0.25, 0.75], 0.25, 0.75)) == [0, 1, 2, 0, 2]
    steps, mean, se, n = aggregate_curves(
        [(np.array([1, 2, 3]), np.array([1.0, 2.0, 3.0])), (np.array([1, 2, 3]), np.array([3.0, 4.0, 5.0]))]
    )
    assert n == 2 and list(steps) == [1, 2, 3] and list(mean) == [2.0, 3.0, 4.0] and np.allclose(se, 1.0)
    steps, mean, _, _ = aggregate_curves(
        [(np.array([0, 10]), np.array([0.0, 10.0])), (np.array([5, 20]), np.array([5.0, 20.0]))]
    )
    assert list(steps) == [5, 10] and list(mean) == [5.0, 10.0]


def test_the_uncertainty_figure_shows_every_error_and_explains_its_lines(monkeypatch) -> None:
    """
    Errors spread over orders of magnitude (a maze's near 0, a few far off) are drawn on a log scale with the box
    plot's outliers, the title gives the rank correlation, and the legend names the band and the median lines.
    """
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append(fig) or Path(path))
    rng = np.random.default_rng(0)
    u = rng.random(300)
    err = 1e-3 * (1.0 + u) * np.where(rng.random(300) < 0.05, 300.0, 1.0)  # a few errors 300x the rest
    plots.plot_uncertainty_vs_error(u, err, 0.25, 0.75, "u.png")
    (fig,) = drawn
    scatter, boxes = fig.axes
    assert scatter.get_yscale() == "log" and boxes.get_yscale() == "log"
    assert "Spearman ρ = +" in scatter.get_title()
    labels = [t.get_text() for t in scatter.get_legend().get_texts()]
    assert "filter band (u_low, u_high)" in labels and "category median error" in labels
    outliers = [line for line in boxes.get_lines() if line.get_marker() not in ("", "None", None)]
    assert sum(len(line.get_ydata()) for line in outliers) > 0  # the far errors are drawn, not hidden
    # errors within two orders of magnitude keep a linear axis
    drawn.clear()
    plots.plot_uncertainty_vs_error(u, 0.1 + u, 0.25, 0.75, "u.png")
    assert drawn[0].axes[0].get_yscale() == "linear"


def test_the_seen_and_perturbed_sets_are_drawn_side_by_side_on_shared_axes(monkeypatch) -> None:
    """Claim (b)'s two sets of one run: a panel each, with its own ρ, on shared axes (log where they span decades)."""
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append(fig) or Path(path))
    rng = np.random.default_rng(0)
    u_seen = rng.random(200) + 0.1
    u_perturbed = 100 * (rng.random(200) + 0.1)  # far above the seen states, as a large step puts them
    sets = {"seen states": (u_seen, 0.01 * u_seen), "perturbed states": (u_perturbed, -0.01 * u_perturbed + 5)}
    plots.plot_uncertainty_sets(sets, 0.3, 0.8, "sets.png")
    (fig,) = drawn
    seen, perturbed = fig.axes
    assert seen.get_title() == "seen states (200): Spearman ρ = +1.00"
    assert perturbed.get_title() == "perturbed states (200): Spearman ρ = -1.00"
    assert seen.get_shared_x_axes().joined(seen, perturbed) and seen.get_xscale() == perturbed.get_xscale() == "log"
    assert all(len(ax.get_lines()) <= plots.MAX_LINES_PER_PANEL for ax in fig.axes)
    # a set without a finite pair is left out; none at all is an error that says why
    drawn.clear()
    plots.plot_uncertainty_sets({**sets, "perturbed states": (u_perturbed, np.full(200, np.nan))}, 0.3, 0.8, "s.png")
    assert len(drawn[0].axes) == 1
    with pytest.raises(ValueError, match="No finite"):
        plots.plot_uncertainty_sets({"seen states": (u_seen, np.full(200, np.nan))}, 0.3, 0.8, "s.png")


def test_panel_legends_sit_below_their_axes_not_over_the_data(monkeypatch) -> None:
    """
    The scatter, filter and histogram figures place each legend under its panel: it can cover no data, and it hangs
    below the x label and the tick labels, not over them (on the filter figure's short panels it once did).
    """
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append((fig, kw)) or Path(path))
    rng = np.random.default_rng(0)
    plots.plot_uncertainty_vs_error(rng.random(200), rng.random(200), 0.25, 0.75, "u.png")
    plots.plot_nn_distances({"COMBO": {1: rng.random(50)}, "PnF-Qgrad": {1: rng.random(50) * 2}}, "nn.png")
    row = dict(share_mid=0.5, share_high=0.25, mean_error=0.3, mean_error_kept=0.25)
    rows = [{**row, "perturbation": "seen", "mean_move": 0.0}] + [
        {**row, "perturbation": kind, "mean_move": move * scale, "share_mid": 0.5 / (1 + move)}
        for kind, scale in (("qgrad", 100.0), ("qgrad-unit", 1.0), ("random", 0.5))
        for move in (0.01, 0.1, 1.0)
    ]
    plots.plot_filter_response({"rows": rows}, "filter.png", title="filter")
    assert len(drawn) == 3
    for fig, kwargs in drawn:
        assert kwargs.get("bbox_inches") == "tight"  # the legends outside the axes stay in the image
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        legends = [(ax, ax.get_legend()) for ax in fig.axes if ax.get_legend() is not None]
        assert legends
        for ax, legend in legends:
            box = legend.get_window_extent(renderer)
            assert box.y1 <= ax.get_window_extent(renderer).y0  # wholly below the panel
            texts = [ax.xaxis.label] if ax.get_xlabel() else []
            texts += [tick for tick in ax.get_xticklabels() if tick.get_text()]
            for text in texts:
                assert not box.overlaps(text.get_window_extent(renderer)), (fig.texts, text.get_text())


def test_distance_panels_beyond_the_trained_rollout_length_say_so(monkeypatch) -> None:
    """Runs trained with 1-step rollouts: the horizon-5 panel rolls the model out further than training did."""
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append(fig) or Path(path))
    rng = np.random.default_rng(0)
    distances = {"COMBO": {1: rng.random(50), 5: rng.random(50)}, "PnF-Qgrad": {1: rng.random(50), 5: rng.random(50)}}
    plots.plot_nn_distances(distances, "nn.png", trained_horizon=1)
    plots.plot_nn_distances(distances, "nn.png")  # the length not known: nothing said
    titles = [[ax.get_title() for ax in fig.axes] for fig in drawn]
    assert titles[0] == ["horizon 1", "horizon 5\n(beyond the 1-step rollouts trained with)"]
    assert titles[1] == ["horizon 1", "horizon 5"]


def test_filter_figure_without_true_errors_draws_no_empty_error_axes(monkeypatch) -> None:
    """Pen's simulator cannot be set to a state: the error panel says so, without ticks or a legend of undrawn lines."""
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append(fig) or Path(path))
    base = dict(share_mid=0.5, share_high=0.25, mean_error=float("nan"), mean_error_kept=float("nan"))
    rows = [{**base, "perturbation": "seen", "mean_move": 0.0}] + [
        {**base, "perturbation": "qgrad", "mean_move": d} for d in (0.1, 1.0)
    ]
    plots.plot_filter_response({"rows": rows}, "filter.png")
    ax_share, ax_error = drawn[0].axes
    assert not ax_error.axison and not ax_error.lines and ax_error.get_legend() is None
    assert "no true model error for this task" in ax_error.texts[0].get_text()
    assert ax_share.get_legend() is not None and len(ax_share.lines) == 3  # kept, above the band, the seen states


def test_filter_figure_caps_its_error_axis_where_far_candidates_explode(monkeypatch) -> None:
    """Errors of 1e11 far off the data would flatten every other curve: the axis stops at 100x the kept errors."""
    from sb3_pnf.analysis import plots

    drawn = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, path, **kw: drawn.append(fig) or Path(path))
    base = dict(share_mid=0.5, share_high=0.25, mean_error_kept=0.3)
    rows = [{**base, "perturbation": "seen", "delta_max": 0.0, "mean_move": 0.0, "mean_error": 0.3}] + [
        {**base, "perturbation": "qgrad", "delta_max": d, "mean_move": d, "mean_error": e}
        for d, e in ((0.1, 0.5), (1.0, 5.0), (10.0, 1e11))
    ]
    plots.plot_filter_response({"rows": rows}, "filter.png")
    ax = drawn[0].axes[1]
    assert ax.get_ylim()[1] == pytest.approx(30.0)  # 100 x the largest kept error
    assert any(t.get_text() == "off the axis: errors up to 1e+11" for t in ax.texts)
    drawn.clear()
    plots.plot_filter_response({"rows": rows[:3]}, "filter.png")  # nothing far: the axis is matplotlib's own
    assert drawn[0].axes[1].get_ylim()[1] < 30.0 and not drawn[0].axes[1].texts
