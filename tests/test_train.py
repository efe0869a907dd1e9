"""train.py / sb3_pnf.zoo: the zoo's train() with our algorithms, end to end on a tiny PointMaze dataset (no network)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml
from conftest import TINY_ZOO_PARAMS

from sb3_pnf import COMBO, COMBOPnF
from sb3_pnf.common.errors import ConfigurationError
from sb3_pnf.common.yaml_safe import load_zoo_yaml
from sb3_pnf.zoo.cli import main, prepare_argv, train
from sb3_pnf.zoo.hyperparams import ALGORITHMS, check_hyperparameters, config_dir
from sb3_pnf.zoo.samplers import PNF_DELTA_MAX, PNF_F_AUG, PNF_N_STEPS, sample_combo_pnf_params
from sb3_pnf.zoo.storage import resolve_storage

REPO = Path(__file__).resolve().parent.parent
TASK = "pointmaze-umaze-v0"
PAPER_TASKS = [
    "pointmaze-umaze-v0",
    "pointmaze-medium-v0",
    "pointmaze-large-v0",
    "pen-human-v0",
    "pen-cloned-v0",
    "pen-expert-v0",
    *(
        f"{env}-{level}-v0"
        for env in ("halfcheetah", "hopper", "walker2d")
        for level in ("random", "medium", "medium-replay", "medium-expert")
    ),
]
# Tiny networks and data: the whole file runs in well under a minute on 2 CPU cores.
TINY = [*TINY_ZOO_PARAMS, "rollout_batch_size:500"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("minari")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        yield root


def run_train(log_folder: Path, *extra: str, algo: str = "combo_pnf", n: int = 200, params: list[str] | None = None) -> None:
    argv = ["--algo", algo, "--env", TASK, "-n", str(n), "--eval-freq", "100", "--eval-episodes", "1", "--seed", "0"]
    argv += ["-f", str(log_folder), *extra, "-params", *(TINY if params is None else params)]
    train(argv)


@pytest.fixture(scope="module")
def trained(minari_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    logs = tmp_path_factory.mktemp("logs")
    run_train(logs)
    return logs


def test_end_to_end_log_layout_and_model(trained: Path, capsys: pytest.CaptureFixture) -> None:
    run = trained / "combo_pnf" / f"{TASK}_1"
    for name in ("evaluations.npz", "best_model.zip", f"{TASK}.zip", "normalized_scores.npz", "dataset_q.npz"):
        assert (run / name).is_file(), name
    for name in ("config.yml", "args.yml", "command.txt"):
        assert (run / TASK / name).is_file(), name
    evaluations = np.load(run / "evaluations.npz")
    assert list(evaluations["timesteps"]) == [100, 200]
    assert evaluations["results"].shape == (2, 1)
    scores = np.load(run / "normalized_scores.npz")
    assert list(scores["timesteps"]) == [100, 200] and np.isfinite(scores["mean"]).all()
    final = json.loads((run / "final_evaluation.json").read_text())
    assert final["timesteps"] == 200 and np.isfinite(final["normalized_score_mean"])
    config = load_zoo_yaml((run / TASK / "config.yml").read_text())
    assert config["dataset"] == TASK and config["dataset_steps"] == 2000

    model = COMBOPnF.load(run / f"{TASK}.zip")
    assert model.num_timesteps == 200
    env = gym.make(TASK)
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action.astype(np.float32))
    best = COMBOPnF.load(run / "best_model.zip")
    assert best.predict(obs)[0].shape == env.action_space.shape


def test_final_normalised_score_is_printed(minari_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_train(tmp_path, algo="combo", n=100)
    out = capsys.readouterr().out
    assert "Final normalised score of pointmaze-umaze-v0 after 100 steps:" in out
    assert (tmp_path / "combo" / f"{TASK}_1" / f"{TASK}.zip").is_file()


def test_enjoy_loads_the_saved_model(trained: Path, capsys: pytest.CaptureFixture) -> None:
    main(["enjoy", "--algo", "combo_pnf", "--env", TASK, "-f", str(trained), "--no-render", "-n", "301"])
    assert "Episode Reward" in capsys.readouterr().out


@pytest.mark.slow
def test_record_video(trained: Path, tmp_path: Path) -> None:
    pytest.importorskip("moviepy")
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "sb3_pnf.zoo", "record_video", "--algo", "combo_pnf", "--env", TASK]
    cmd += ["-f", str(trained), "-n", "20", "-o", str(tmp_path)]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    if result.returncode != 0 and ("OpenGL" in result.stderr or "EGL" in result.stderr or "GLFW" in result.stderr):
        pytest.skip(f"no offscreen OpenGL here: {result.stderr.strip().splitlines()[-1]}")
    assert result.returncode == 0, result.stderr[-2000:]
    assert any(p.suffix == ".mp4" and p.stat().st_size > 0 for p in tmp_path.iterdir())


def test_ctrl_c_still_saves_model_and_evaluations(minari_root: Path, tmp_path: Path, monkeypatch, capsys) -> None:
    original = COMBO.train

    def interrupt_after_first_evaluation(self, gradient_steps: int, batch_size: int = 256) -> None:
        if self.num_timesteps >= 150:
            raise KeyboardInterrupt
        original(self, gradient_steps, batch_size)

    monkeypatch.setattr(COMBO, "train", interrupt_after_first_evaluation)
    run_train(tmp_path, n=1000)
    run = tmp_path / "combo_pnf" / f"{TASK}_1"
    model = COMBOPnF.load(run / f"{TASK}.zip")
    assert model.num_timesteps == 150
    assert list(np.load(run / "evaluations.npz")["timesteps"]) == [100]
    assert (run / "dataset_q.npz").is_file()
    assert not (run / "final_evaluation.json").exists()
    printed = capsys.readouterr().out
    assert "Interrupted at step 150" in printed
    # the curves of what was evaluated, and the paths, as after a full run
    assert (run / "learning_curves.png").stat().st_size > 1000 and f"Learning curves: {run / 'learning_curves.png'}" in printed


@pytest.mark.slow
def test_sigterm_saves_like_ctrl_c(trained: Path, tmp_path: Path) -> None:
    """`kill PID` (a scheduler's stop at its time limit) while training: the model and the evaluations so far are
    saved, as after Ctrl-C."""
    import signal
    import time

    command = [sys.executable, str(REPO / "train.py"), "--algo", "combo", "--env", TASK, "-n", "100000"]
    command += ["--eval-freq", "100", "--eval-episodes", "1", "--seed", "0", "-f", str(tmp_path), "--num-threads", "1"]
    command += ["-params", *TINY]
    run, log = tmp_path / "combo" / f"{TASK}_1", tmp_path / "train.log"
    with open(log, "w") as out:  # a file, not a pipe: nobody reads while waiting, and a full pipe would stall it
        child = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=os.environ)
    try:
        # The first evaluation's file: the signal then lands in what follows it (the best model's save, the scores'
        # file), which must wait for the write (sb3_pnf.common.interrupts) rather than break it
        deadline = time.monotonic() + 600  # a slow, busy machine
        while not (run / "evaluations.npz").is_file() and child.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert (run / "evaluations.npz").is_file(), log.read_text()[-3000:]
        child.send_signal(signal.SIGTERM)
        child.wait(timeout=300)
    finally:
        if child.poll() is None:
            child.kill()
    printed = log.read_text()
    assert child.returncode == 0, printed[-3000:]
    assert re.search(r"Interrupted \(SIGTERM\) at step \d+: saving what there is", printed), printed[-3000:]
    model = COMBO.load(run / f"{TASK}.zip")
    assert 100 <= model.num_timesteps < 100_000 and len(np.load(run / "evaluations.npz")["timesteps"]) >= 1
    assert (run / "learning_curves.png").is_file() and not (run / "final_evaluation.json").exists()


@pytest.mark.slow
def test_two_trial_optimisation_with_sqlite(minari_root: Path, tmp_path: Path) -> None:
    storage = tmp_path / "optuna.db"
    run_train(tmp_path, "-optimize", "--n-trials", "2", "--storage", str(storage), "--study-name", "s", "--no-optim-plots")
    study = optuna.load_study(study_name="s", storage=f"sqlite:///{storage}")
    trials = [t for t in study.trials if t.state.is_finished()]
    assert len(trials) == 2
    for t in trials:
        assert t.params["f_aug"] in PNF_F_AUG and t.params["delta_max"] in PNF_DELTA_MAX
    assert list((tmp_path / "combo_pnf").glob("report_*.csv"))
    # --trial-id K trains with trial K's values; K = 0 too (the zoo alone skips Optuna's first trial as falsy)
    for number in (0, 1):
        logs = tmp_path / f"trial{number}"
        run_train(logs, "--storage", str(storage), "--study-name", "s", "--trial-id", str(number))
        trained = load_zoo_yaml((logs / "combo_pnf" / f"{TASK}_1" / TASK / "config.yml").read_text())
        for name in ("f_aug", "delta_max"):
            assert float(trained[name]) == study.trials[number].params[name], (number, name)


def test_offline_objective_needs_no_env_steps(minari_root: Path, tmp_path: Path, monkeypatch) -> None:
    from sb3_pnf.envs.wrappers import NormalizedScore

    def no_env_steps(self, action):
        raise AssertionError("the offline objective must not step the env")

    monkeypatch.setattr(NormalizedScore, "step", no_env_steps)
    run_train(tmp_path, "-optimize", "--n-trials", "1", "--objective", "offline", "--no-optim-plots", n=100)
    study = optuna.load_study(
        study_name=f"combo_pnf-{TASK}",
        storage=optuna.storages.JournalStorage(
            optuna.storages.journal.JournalFileBackend(str(tmp_path / "combo_pnf" / "optuna.log"))
        ),
    )
    (trial,) = study.trials
    assert trial.state == optuna.trial.TrialState.COMPLETE and np.isfinite(trial.value)


# ------------------------------------------------------------------ bad input


def test_task_without_config_entry(minari_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"No hyperparameters for --env pointmaze-umaze-dense-v0 .*Add an entry"):
        train(["--algo", "combo", "--env", "pointmaze-umaze-dense-v0", "-f", str(tmp_path)])


def test_unknown_hyperparameter(minari_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match=r"'cql_wieght' is not a parameter of COMBOPnF \(did you mean 'cql_weight'"):
        run_train(tmp_path, params=[*TINY, "cql_wieght:2.0"])
    with pytest.raises(ConfigurationError, match=r"'seed' is set by the zoo from --seed"):
        run_train(tmp_path, params=[*TINY, "seed:3"])
    with pytest.raises(ConfigurationError, match="normalize"):
        run_train(tmp_path, params=[*TINY, "normalize:True"])


def test_learning_rate_schedules_from_yaml(minari_root: Path, tmp_path: Path) -> None:
    """`cos_` / `lin_` strings for every learning rate: the model anneals them, and a saved model keeps them."""
    params = [*TINY, "actor_learning_rate:'cos_0.0004'", "learning_rate:'lin_0.001'", "ent_coef_learning_rate:'cos_1e-4'"]
    run_train(tmp_path, algo="combo", n=100, params=params)
    model = COMBO.load(tmp_path / "combo" / f"{TASK}_1" / f"{TASK}.zip")
    assert model.actor_lr_schedule(1.0) == pytest.approx(4e-4) and model.actor_lr_schedule(0.5) == pytest.approx(2e-4)
    assert model.actor_lr_schedule(0.0) == 0.0 and model.actor_lr_schedule(0.75) == pytest.approx(2e-4 * (1 + 0.5**0.5))
    assert model.lr_schedule(0.5) == pytest.approx(5e-4) and model.ent_coef_lr_schedule(0.0) == 0.0
    # after the run's last step the actor's optimiser is at the end of the cosine, the critic's on the line
    assert model.actor.optimizer.param_groups[0]["lr"] < 1e-6
    assert model.critic.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 1 / 100, abs=2e-5)
    with pytest.raises(ConfigurationError, match=r"actor_learning_rate: 'exp_0\.001' is not a learning rate.*'cos_0\.0003'"):
        run_train(tmp_path / "bad", algo="combo", params=[*TINY, "actor_learning_rate:'exp_0.001'"])


def test_unreachable_storage(minari_root: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigurationError, match="Cannot reach the Optuna storage"):
        run_train(tmp_path, "-optimize", "--storage", "sqlite:////proc/no/such/dir/optuna.db")
    with pytest.raises(ConfigurationError, match="neither a file nor a URL"):
        resolve_storage("optuna.txt", str(tmp_path), "combo")
    with pytest.raises(ConfigurationError, match=r"(not installed|Cannot reach)"):
        resolve_storage("postgresql://user:secret@127.0.0.1:1/optuna", str(tmp_path), "combo")


@pytest.mark.slow
def test_cli_prints_errors_without_traceback(tmp_path: Path) -> None:
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path)}
    cmd = [
        sys.executable,
        str(REPO / "train.py"),
        "--algo",
        "combo",
        "--env",
        TASK,
        "-f",
        str(tmp_path),
        "-params",
        "cql_wieght:1",
    ]
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "error: Bad hyperparameters" in result.stderr and "Traceback" not in result.stderr


# ------------------------------------------------------------------ registration, configs, sampler


def test_task_names_are_gymnasium_ids() -> None:
    env = gym.make(TASK)
    assert isinstance(env.observation_space, gym.spaces.Box) and env.observation_space.shape == (8,)
    assert env.spec.id == TASK
    env.close()


def test_algorithms_and_samplers_are_registered() -> None:
    from rl_zoo3 import ALGOS
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    for name in ("combo", "combo_pnf"):
        assert ALGOS[name] is ALGORITHMS[name] and name in HYPERPARAMS_SAMPLER and name in HYPERPARAMS_CONVERTER


def test_sampler_covers_the_paper_grid() -> None:
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen: dict[str, set] = {k: set() for k in ("n_steps", "delta_max", "f_aug", "cql_weight", "rollout_length")}
    for _ in range(60):
        trial = study.ask()
        params = sample_combo_pnf_params(trial, 2, 1, {})
        for key, value in params.items():
            seen[key].add(value)
        study.tell(trial, 0.0)
    assert seen["n_steps"] == set(PNF_N_STEPS) and seen["f_aug"] == set(PNF_F_AUG)
    assert seen["delta_max"] <= set(PNF_DELTA_MAX) and len(seen["delta_max"]) >= 8
    assert seen["cql_weight"] == {0.5, 1.0, 5.0} and seen["rollout_length"] == {1, 5}
    trial = study.ask()
    assert set(sample_combo_pnf_params(trial, 2, 1, {"search_space": "pnf", "hyperparams": {"perturbation": "random"}})) == {
        "delta_max",
        "f_aug",
    }


@pytest.mark.parametrize("algo", ["combo", "combo_pnf"])
def test_configs_have_every_paper_task_with_a_dataset(algo: str) -> None:
    entries = yaml.safe_load((config_dir() / f"{algo}.yml").read_text())
    assert set(PAPER_TASKS) <= set(entries)
    zoo_keys = {"n_timesteps", "callback", "policy_kwargs", "env_wrapper", "env_kwargs"}
    for task in PAPER_TASKS:
        params = dict(entries[task])
        assert params["dataset"] == task and params["n_timesteps"] > 0
        check_hyperparameters(algo, {k: v for k, v in params.items() if k not in zoo_keys})
        if algo == "combo_pnf":
            assert {"f_aug", "n_steps", "delta_max"} <= set(params)


def test_quickstart_config_and_defaults() -> None:
    argv = prepare_argv([])
    assert argv[:4] == ["--algo", "combo_pnf", "--env", TASK] and "-P" in argv
    entries = yaml.safe_load(Path(argv[argv.index("-conf") + 1]).read_text())
    params = {k: v for k, v in entries[TASK].items() if k not in ("n_timesteps", "callback", "dataset_steps")}
    check_hyperparameters("combo_pnf", params)
    only_env = prepare_argv(["--env", "hopper-medium-v0"])
    assert only_env[only_env.index("--algo") + 1] == "combo_pnf"
    assert only_env[-2:] == ["-conf", str(config_dir() / "combo_pnf.yml")]
    custom = prepare_argv(["--algo", "combo", "--env", TASK])
    assert custom[-2:] == ["-conf", str(config_dir() / "combo.yml")]
    assert "-conf" not in prepare_argv(["--algo", "sac", "--env", "Pendulum-v1"])


def test_help_lists_our_flags_and_runs_nothing(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(SystemExit) as exit_info:
        train(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--objective", "--search-space", "--continue-run", "--keep-checkpoints"):
        assert flag in out.split("The zoo's flags")[0], flag  # ours, before the zoo's own help
    assert "--eval-freq" in out.split("The zoo's flags")[1]
    assert "running the quick start" not in out


def test_default_storage_is_a_local_journal(tmp_path: Path) -> None:
    assert resolve_storage(None, str(tmp_path), "combo_pnf") == str(tmp_path / "combo_pnf" / "optuna.log")
    assert resolve_storage(str(tmp_path / "s.db"), str(tmp_path), "combo").startswith("sqlite:///")


@pytest.mark.slow
def test_save_freq_checkpoints_resume_with_i(minari_root: Path, tmp_path: Path) -> None:
    """`--save-freq` writes full checkpoints; `-i` on one continues that run up to -n (not n more steps)."""
    from sb3_pnf import COMBO

    run_train(tmp_path / "first", "--save-freq", "50", algo="combo", n=100)
    checkpoint = tmp_path / "first" / "combo" / f"{TASK}_1" / "rl_model_50_steps.zip"
    assert checkpoint.is_file() and (checkpoint.parent / "rl_model_100_steps.zip").is_file()
    run_train(tmp_path / "resumed", "-i", str(checkpoint), algo="combo", n=100)
    resumed = COMBO.load(tmp_path / "resumed" / "combo" / f"{TASK}_1" / f"{TASK}.zip")
    assert resumed.num_timesteps == 100


@pytest.mark.slow
def test_quick_start_pipeline_and_printout(minari_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """`python train.py` without a task runs the quick start (seed 0); scaled down here, the same pipeline and printout.

    The full-size goal (score and wall time) is checked by benchmarks/quickstart.py, not by the suite."""
    argv = ["-f", str(tmp_path), "-n", "200", "--eval-freq", "100", "--eval-episodes", "2", "-params", *TINY]
    zoo_argv = prepare_argv(argv)
    assert zoo_argv[zoo_argv.index("--seed") + 1] == "0" and zoo_argv[zoo_argv.index("-conf") + 1].endswith("quickstart.yml")
    assert prepare_argv(["--seed", "2"])[-2:] == ["--seed", "2"]  # a flag given wins over the quick start's
    train(argv)
    printed = capsys.readouterr().out
    run = tmp_path / "combo_pnf" / f"{TASK}_1"
    assert "running the quick start" in printed
    assert re.search(rf"Final normalised score of {TASK} after 200 steps: -?\d+\.\d ± \d+\.\d \(s\.e\., 2 episodes", printed)
    assert f"Model: {run / f'{TASK}.zip'}" in printed and (run / f"{TASK}.zip").is_file()
    assert f"Learning curves: {run / 'learning_curves.png'}" in printed and (run / "learning_curves.png").stat().st_size > 1000
    assert f"Run folder: {run}" in printed
    assert json.loads((run / "final_evaluation.json").read_text())["n_episodes"] == 2
