"""
Tests of the study v3 protocol: the convergence rule, the tuning / evaluation seed check, the evaluation datasets'
cards, the dry run's inputs.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from sb3_pnf.study.convergence import Curve, flat_false_alarm, plateau_budget, read_curve, window_check, write_verdicts
from sb3_pnf.study.spec import StudyError, check_dataset_cards, check_tuning_seeds, load_study

STEPS = np.arange(10_000, 500_001, 10_000)


def _curve(score: np.ndarray, q: np.ndarray, se: float = 2.0) -> Curve:
    return Curve(steps=STEPS, score=score, score_se=np.full(len(STEPS), se), dataset_q=q)


def _saturating(scale: float, tau: float) -> np.ndarray:
    return scale * (1.0 - np.exp(-STEPS / tau))


def test_a_plateau_gives_the_first_budget_from_which_both_curves_stay_flat():
    curve = _curve(_saturating(60.0, 40_000), _saturating(100.0, 60_000))
    verdict = plateau_budget(curve)
    assert verdict.converged and verdict.budget is not None
    # judged by hand: over [0.8 B, B] the score's exponential tail must move less than 2 s.e. = 4 and Q less than 5 %
    b = verdict.budget
    window = (0.8 * b <= STEPS) & (b >= STEPS)
    assert np.ptp(curve.score[window]) <= 4.0 + 1e-9
    earlier = STEPS[b > STEPS][-1]
    assert not plateau_budget(curve, cap=int(earlier)).converged or plateau_budget(curve, cap=int(earlier)).budget < b
    assert "converged from" in verdict.reason
    # a cap below the plateau: not converged within it, and the message says where
    short = plateau_budget(curve, cap=120_000)
    assert not short.converged and short.budget is None and "(the cap)" in short.reason
    # too few evaluations in the window to judge: said, not guessed
    assert "too short to judge" in plateau_budget(curve, cap=40_000).reason


def test_a_rising_line_is_never_converged():
    rising = _curve(0.02 * STEPS / 100.0, 1.0 + STEPS / 10_000.0)  # +20 score and a Q that grows without end
    verdict = plateau_budget(rising)
    assert not verdict.converged and "the score still moves" in verdict.reason and "dataset Q still moves" in verdict.reason


def test_a_peak_then_fall_is_not_converged_while_it_falls():
    score = np.where(STEPS <= 100_000, STEPS / 2_000.0, 50.0 - (STEPS - 100_000) / 10_000.0)  # peak 50, then -1 per 10 k
    flat_q = np.full(len(STEPS), 10.0)
    verdict = plateau_budget(_curve(score, flat_q))
    assert not verdict.converged and verdict.last.score_change < -4.0
    # a score that is flat but a Q still falling 1-2 % per 10 k steps is not converged either
    falling_q = 100.0 * 0.985 ** (STEPS / 10_000.0)
    assert not plateau_budget(_curve(np.full(len(STEPS), 40.0), falling_q)).converged


def test_flattening_then_moving_again_is_judged_on_the_later_windows():
    score = np.where(STEPS <= 200_000, 40.0, 40.0 + (STEPS - 200_000) / 5_000.0)  # flat, then rising +2 per 10 k
    verdict = plateau_budget(_curve(score, np.full(len(STEPS), 5.0)))
    assert not verdict.converged
    # flat at a cap of 200 000, but the pilot's curve moves after it: the cap bounds the budget chosen, not the curve
    # read, so a final value read at 200 000 steps would still compare learning speeds
    capped = plateau_budget(_curve(score, np.full(len(STEPS), 5.0)), cap=200_000)
    assert not capped.converged and capped.budget is None
    assert capped.reason.startswith("not converged at 200,000 steps (the cap): flat there, but not after it: at 230,000")
    # a pilot that stops where the curve is still flat is judged on what it has
    stopped = Curve(steps=STEPS[:20], score=score[:20], score_se=np.full(20, 2.0), dataset_q=np.full(20, 5.0))
    assert plateau_budget(stopped, cap=200_000).converged


def test_the_rules_false_alarm_on_a_flat_curve_is_what_its_window_gives():
    # three evaluations, threshold 2 s.e.: the line's move is last − first, s.d. √2 s.e.
    assert flat_false_alarm(3, 2.0) == pytest.approx(0.1573, abs=1e-4)
    assert flat_false_alarm(5, 2.0) < flat_false_alarm(3, 2.0)  # more evaluations, a steadier line
    with pytest.raises(ValueError, match="at least 2 evaluations"):
        flat_false_alarm(1)
    # the rule itself on flat curves of pure noise: its window at 100 000 steps holds 80 000, 90 000 and 100 000
    rng = np.random.default_rng(0)
    steps = np.arange(10_000, 100_001, 10_000)
    moved = [
        abs(check.score_change) > check.score_noise
        for check in (
            window_check(Curve(steps, 50.0 + rng.normal(0.0, 2.0, steps.size), np.full(steps.size, 2.0),
                               np.full(steps.size, 5.0)), 100_000)
            for _ in range(4_000)
        )
    ]  # fmt: skip
    assert np.mean(moved) == pytest.approx(flat_false_alarm(3, 2.0), abs=0.02)


def test_each_curve_alone_says_which_claims_a_task_may_enter():
    rising_score = 0.02 * STEPS / 100.0  # +20 over the run: never flat
    flat_q = _saturating(100.0, 20_000)  # settled early
    curve = _curve(rising_score, flat_q)
    assert not plateau_budget(curve).converged  # the budget needs both
    q_only = plateau_budget(curve, metrics=("dataset_q",))
    assert q_only.converged and "dataset Q moves at most" in q_only.reason and "score" not in q_only.reason
    score_only = plateau_budget(curve, metrics=("score",))
    assert not score_only.converged and "score still moves" in score_only.reason and "dataset Q" not in score_only.reason
    with pytest.raises(ValueError, match="metrics"):
        plateau_budget(curve, metrics=("return",))
    with pytest.raises(ValueError, match="metrics"):
        plateau_budget(curve, metrics=())


def test_read_curve_and_verdicts_from_a_pilot_folder(tmp_path):
    run = tmp_path / "runs" / "pointmaze-umaze-v0" / "combo" / "seed300" / "combo" / "pointmaze-umaze-v0_1"
    run.mkdir(parents=True)
    score = _saturating(50.0, 30_000)
    se = np.full(len(STEPS), 1.5)
    np.savez(run / "normalized_scores.npz", timesteps=STEPS, mean=score, stderr=se, scores=score[:, None])
    np.savez(run / "dataset_q.npz", timesteps=STEPS.astype(float), dataset_q=_saturating(30.0, 50_000))
    curve = read_curve(run.parents[1])
    np.testing.assert_array_equal(curve.steps, STEPS)
    path = write_verdicts(tmp_path, cap=500_000, command="python -m sb3_pnf.study convergence X")
    text = path.read_text()
    assert "| pointmaze-umaze-v0 | 500,000 |" in text and "converged from" in text
    assert "* **score claims**: `pointmaze-umaze-v0`" in text and "* **dataset-Q claims**: `pointmaze-umaze-v0`" in text
    assert (tmp_path / "pilot_curves.png").stat().st_size > 0


STUDY = """
name: seeds
tasks: [pointmaze-umaze-v0, pointmaze-medium-v0]
tuning:
  maze:
    tasks: [{tuned}]
    transfer_to: [pointmaze-umaze-v0]
    seeds: {tuning_seeds}
    variants:
      PnF-Qgrad: {{grid: {{delta_max: [0.1, 0.5]}}}}
variants:
  COMBO: {{}}
  PnF-Qgrad: {{selected: PnF-Qgrad, tasks: [pointmaze-umaze-v0]}}
seeds: [0, 1, 2]
budget: {{n_timesteps: 100, eval_freq: 50, eval_episodes: 1}}
"""


def _study(tmp_path: Path, tuned: str, tuning_seeds: str) -> Path:
    path = tmp_path / "study.yml"
    path.write_text(STUDY.format(tuned=tuned, tuning_seeds=tuning_seeds))
    return path


def test_tuning_seeds_shared_with_evaluation_runs_are_refused(tmp_path):
    with pytest.raises(StudyError, match=r"key `tuning.maze.seeds`: seeds \[0, 1\] tune on pointmaze-umaze-v0"):
        check_tuning_seeds(load_study(_study(tmp_path, "pointmaze-umaze-v0", "[0, 1]")))
    check_tuning_seeds(load_study(_study(tmp_path, "pointmaze-umaze-v0", "[100, 101]")))  # disjoint: fine
    # a task only tuned on, never evaluated, may use any seeds: no run is reused
    check_tuning_seeds(load_study(_study(tmp_path, "pointmaze-medium-v0", "[0, 1]")))


CARDS_STUDY = """
name: cards
tasks:
  pointmaze-umaze-v0: {umaze}
  pointmaze-medium-v0: {{dataset_steps: 300}}
tuning:
  maze:
    tasks: [pointmaze-medium-v0]
    transfer_to: [pointmaze-umaze-v0]
    seeds: [100]
    variants:
      PnF-Qgrad: {{grid: {{delta_max: [0.1, 0.5]}}}}
variants:
{variants}
seeds: [0]
budget: {{n_timesteps: 100, eval_freq: 50, eval_episodes: 1}}
"""
UMAZE_300 = "sb3_pnf/pointmaze-umaze-n300-v0"


@pytest.fixture(scope="module")
def carded_maze(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 300-step umaze dataset made by the project's generator, with its card (made once: a few seconds)."""
    from sb3_pnf.data.store import collect

    root = tmp_path_factory.mktemp("carded")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(root))
        collect("pointmaze-umaze-v0", steps=300, verbose=0)
    return root / UMAZE_300


def _cards_study(tmp_path: Path, umaze: str = "{dataset_steps: 300}", variants: str = "  COMBO: {}\n") -> Path:
    path = tmp_path / "study.yml"
    path.write_text(CARDS_STUDY.format(umaze=umaze, variants=variants))
    return path


def _put(carded: Path, root: Path, dataset_id: str, card: bool = True, **metadata: object) -> Path:
    """A copy of ``carded`` as ``dataset_id`` in ``root``, with or without its card, its Minari metadata changed."""
    folder = root / dataset_id
    shutil.copytree(carded, folder)
    if not card:
        (folder / "card.json").unlink()
    meta = folder / "data" / "metadata.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), **metadata}))
    return folder


def test_an_evaluation_dataset_without_its_card_is_refused_before_anything_runs(
    tmp_path, monkeypatch, carded_maze, capsys
):
    from sb3_pnf.study.__main__ import main

    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    path = _cards_study(tmp_path)
    folder = _put(carded_maze, root, UMAZE_300)
    check_dataset_cards(load_study(path))  # with its card: fine
    (folder / "card.json").unlink()
    refused = (
        rf"{path}: key `tasks.pointmaze-umaze-v0`: its dataset '{UMAZE_300}' \({folder}\) has no dataset card "
        rf"\(card.json\).*`python -m sb3_pnf.data --root {root} collect pointmaze-umaze-v0 --steps 300 --force`"
    )
    with pytest.raises(StudyError, match=refused):
        check_dataset_cards(load_study(path))
    out = tmp_path / "out"
    with pytest.raises(SystemExit, match=refused):
        main(["run", str(path), "--out", str(out), "--force"])  # --force skips the cap, not this
    assert not out.exists()  # refused before anything was written
    with pytest.raises(SystemExit, match=refused):
        main(["run", str(path), "--dry-run"])
    assert "Measuring" not in capsys.readouterr().out  # refused before the estimate
    # a card that cannot be read is no card
    (folder / "card.json").write_text("{not json")
    with pytest.raises(StudyError, match=r"tasks.pointmaze-umaze-v0`: .* has a dataset card that cannot be read"):
        check_dataset_cards(load_study(path))
    # the runs of a `selected:` variant that wait for their tuning group are checked too
    waiting = load_study(_cards_study(tmp_path, variants="  PnF-Qgrad: {selected: PnF-Qgrad}\n"))
    assert not [r for r in waiting.runs if r.stage == "evaluate"] and waiting.waiting
    with pytest.raises(StudyError, match=r"key `tasks.pointmaze-umaze-v0`"):
        check_dataset_cards(waiting)


@pytest.mark.slow  # three worker processes
def test_a_dataset_made_again_the_same_keeps_the_card_of_its_first_making(tmp_path, monkeypatch, carded_maze):
    from sb3_pnf.data.card import cpu_description
    from sb3_pnf.study.job import dataset_job
    from sb3_pnf.study.storage import Storage

    root, out = tmp_path / "minari", tmp_path / "out"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    monkeypatch.setenv("SB3_PNF_SCRATCH", str(tmp_path / "scratch"))
    local = _put(carded_maze, root, UMAZE_300)
    job = {"kind": "dataset", "name": "dataset-maze", "storage": str(out), "dataset_key": "datasets/maze",
           "state_key": "state/dataset-maze.json", "log_key": "logs/dataset-maze.log",
           "progress_key": "state/dataset-maze.progress.json", "max_attempts": 1,
           "hyperparams": {"dataset": UMAZE_300}}  # fmt: skip
    first = dataset_job(job)
    store = Storage(out)
    assert store.read_json(job["state_key"])["machine"] == cpu_description()  # the CPU its job ran on
    first_card = store.read_json("datasets/maze/card.json")
    assert first_card == json.loads((local / "card.json").read_text())

    def new_machine(**metadata: object) -> None:
        """Another machine: the stored data and record gone (not committed), the card kept; the data made again."""
        shutil.rmtree(out / "datasets" / "maze" / "data")
        (out / "datasets" / "maze" / "record.json").unlink()
        shutil.rmtree(local)
        made = _put(carded_maze, root, UMAZE_300, **metadata)
        card = json.loads((made / "card.json").read_text())
        card.update(created="2030-01-01T00:00:00+00:00", generation_seconds=1.0)  # made at another time, elsewhere
        (made / "card.json").write_text(json.dumps(card))

    new_machine()
    assert dataset_job(job)["fingerprint"] == first["fingerprint"]
    assert store.read_json("datasets/maze/card.json") == first_card  # the same bytes: the first making's card stays
    new_machine(description="made otherwise")  # other bytes, accepted: the card is the new copy's
    accepted = dataset_job({**job, "accept_new_inputs": True})
    assert accepted["fingerprint"] != first["fingerprint"]
    assert store.read_json("datasets/maze/card.json")["created"] == "2030-01-01T00:00:00+00:00"


def test_a_dataset_not_made_yet_or_only_tuned_on_needs_no_card(tmp_path, monkeypatch, carded_maze):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    study = load_study(_cards_study(tmp_path))
    check_dataset_cards(study)  # neither dataset exists: the study's dataset job makes them, with their cards
    _put(carded_maze, root, UMAZE_300)
    _put(carded_maze, root, "sb3_pnf/pointmaze-medium-n300-v0", card=False)  # tuned on only: not checked
    check_dataset_cards(study)


def test_a_minari_dataset_is_accepted_when_its_metadata_names_its_origin(tmp_path, monkeypatch, carded_maze):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    remote = "D4RL/pointmaze/umaze-v2"
    path = _cards_study(tmp_path, umaze=f"{{dataset: {remote}}}")
    origin = {"author": ["Minari's authors"], "code_permalink": "https://github.com/Farama-Foundation/minari-dataset"}
    folder = _put(carded_maze, root, remote, card=False, **origin)
    check_dataset_cards(load_study(path))  # Minari's metadata says where it came from
    shutil.rmtree(folder)
    _put(carded_maze, root, remote, card=False, author=[], code_permalink="")
    with pytest.raises(StudyError, match=rf"key `tasks.pointmaze-umaze-v0`: its dataset '{remote}' .* names no origin"):
        check_dataset_cards(load_study(path))
    shutil.rmtree(root / remote)
    _put(carded_maze, root, remote, card=False)  # the project's metadata: a dataset of ours, so it needs its card
    with pytest.raises(StudyError, match=r"has no dataset card.*collect pointmaze-umaze-v0 --out D4RL/pointmaze/umaze-v2"):
        check_dataset_cards(load_study(path))


def test_estimate_prices_fits_and_generation_and_names_what_it_cannot(tmp_path, monkeypatch):
    from sb3_pnf.data.store import collect
    from sb3_pnf.study.estimate import RateEstimate, _config_key, input_estimates, machine_load

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    collect("pointmaze-umaze-v0", steps=300, verbose=0)
    study = load_study(_study(tmp_path, "pointmaze-umaze-v0", "[100, 101]"))
    runs = [r for r in study.runs if r.stage == "tune"][:1]
    on_disk = {**runs[0].hyperparams, "dataset_steps": 300, "dynamics_max_epochs": 10}
    walker = {"dataset": "walker2d-medium-replay-v0", "dynamics_max_epochs": None}
    fake = [
        dataclasses.replace(runs[0], hyperparams=on_disk, dynamics_key="a"),
        dataclasses.replace(runs[0], task="walker2d-medium-replay-v0", hyperparams=walker, dynamics_key="b"),
    ]
    rate = RateEstimate(step_s=0.01, rollout_s=0.1, rollout_freq=1000, fit_s_per_transition=1e-4, env_step_s=1e-4)
    rates = {_config_key(r): rate for r in fake}
    out = input_estimates(fake, rates)
    assert out["fit_s"]["a"] == pytest.approx(10 * 300 * 1e-4)  # epochs x the dataset's transitions x the rate
    assert out["fit_s"]["b"] == pytest.approx(100 * 302_000 * 1e-4)  # no cap: 100 epochs assumed, D4RL's size
    generation = list(out["generation_s"].values())
    assert generation[0] == 0.0 and generation[1] is None  # on disk; a SAC that has not reached its level
    assert any("has not reached the medium level" in n for n in out["notes"])
    assert any("100 epochs assumed" in n for n in out["notes"])
    load = machine_load()
    assert load["cpus"] >= 1 and load["busy"] == (load["load1"] > 0.5 * load["cpus"])


def test_estimate_says_pnf_qgrad_rollouts_are_priced_on_an_untrained_model() -> None:
    from sb3_pnf.study.estimate import _augmentation_notes
    from sb3_pnf.study.expand import RunSpec

    def run(algo: str, **hyperparams) -> RunSpec:
        return RunSpec("pointmaze-umaze-v0", "v", "v", 0, algo, hyperparams, overrides={}, dynamics_key="d")

    assert any("priced as measured on an untrained model" in n for n in _augmentation_notes([run("combo_pnf")]))
    # COMBO, PnF-Rand, Filter only and Perturb only run one filter round (or none) throughout: nothing to say
    others = [run("combo"), run("combo_pnf", perturbation="random"), run("combo_pnf", perturbation="none"),
              run("combo_pnf", use_filter=False)]  # fmt: skip
    assert _augmentation_notes(others) == []


@pytest.mark.slow
def test_a_study_over_its_wall_time_cap_does_not_start_without_force(tmp_path, monkeypatch, capsys):
    from sb3_pnf.study.__main__ import main

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    path = tmp_path / "capped.yml"
    path.write_text(
        "name: capped\ntasks: [pointmaze-umaze-v0]\nvariants: [COMBO]\nseeds: [0]\n"
        "hyperparams: {dataset_steps: 300, policy_kwargs: {net_arch: [16]}, batch_size: 16, rollout_batch_size: 50,\n"
        "  dynamics_kwargs: {hidden_sizes: [16], weight_decays: [1.0e-5, 1.0e-5]}, dynamics_max_epochs: 1}\n"
        "budget: {n_timesteps: 1000000, eval_freq: 1000000, eval_episodes: 1, max_wall_hours: 0.001}\n"
    )
    with pytest.raises(SystemExit, match=r"key `budget.max_wall_hours`: the estimated wall time is [\d.]+ h, over the cap"):
        main(["run", str(path), "--out", str(tmp_path / "out")])
    assert not (tmp_path / "out" / "runs").exists()  # refused before anything ran
    main(["run", str(path), "--dry-run"])
    assert "budget.max_wall_hours: 0.001 h; the estimate is OVER it." in capsys.readouterr().out
