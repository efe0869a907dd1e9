"""Tests of the expert loaders (sb3_pnf.data.experts), the expert and concatenation recipes and the dataset card.

The experts are small stand-ins made here: a tiny SB3 SAC saved as a zip, and a pickle in the DAPG layout built from
stand-in classes under mjrl's names. No file of the real experts is read.
"""

from __future__ import annotations

import dataclasses
import json
import pickle
import sys
import types
from pathlib import Path

import minari
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_pnf.data.__main__ import main as cli
from sb3_pnf.data.card import DatasetCard, return_summary
from sb3_pnf.data.experts import ExpertError, file_sha256, load_expert
from sb3_pnf.data.store import DatasetNotAvailableError, collect
from sb3_pnf.envs.factory import make_base_env
from sb3_pnf.envs.tasks import get_task

TINY_SAC = {"batch_size": 16, "learning_starts": 0, "buffer_size": 100, "policy_kwargs": {"net_arch": [16, 16]}}


@pytest.fixture
def root(tmp_path, monkeypatch) -> Path:
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


@pytest.fixture(scope="module")
def hopper_zip(tmp_path_factory) -> Path:
    """A tiny SB3 SAC on the hopper's env, trained a few steps and saved as the zoo saves its agents."""
    env = make_base_env("hopper-expert-v0", collect=True)
    model = SAC("MlpPolicy", env, seed=0, device="cpu", **TINY_SAC)
    model.learn(50)
    path = tmp_path_factory.mktemp("experts") / "hopper-sac.zip"
    model.save(path)
    env.close()
    return path


# ---------------------------------------------------------------------------------------------------------
# SB3 zips
# ---------------------------------------------------------------------------------------------------------


def test_sb3_zip_loads_without_unpickling_and_acts_like_the_saved_model(hopper_zip):
    env = make_base_env("hopper-expert-v0", collect=True)
    expert = load_expert(hopper_zip, env)
    assert (expert.kind, expert.algorithm, expert.sha256) == ("sb3", "SAC", file_sha256(hopper_zip))
    assert expert.source == "not a known public file"
    saved = SAC.load(hopper_zip, device="cpu")
    obs, _ = env.reset(seed=3)
    np.testing.assert_allclose(expert.act(obs, False), saved.predict(obs, deterministic=True)[0], rtol=1e-6, atol=1e-6)
    # Stochastic actions are seeded and stay in the action box.
    expert.seed(5)
    first = expert.act(obs, True)
    expert.seed(5)
    np.testing.assert_array_equal(first, expert.act(obs, True))
    assert not np.allclose(first, expert.act(obs, False))
    assert env.action_space.contains(first.astype(env.action_space.dtype))
    env.close()


def test_sb3_zip_of_another_env_or_checksum_is_refused(hopper_zip):
    walker = make_base_env("walker2d-expert-v0", collect=True)
    with pytest.raises(ExpertError, match=r"observation space has shape \(11,\), the task's env \(17,\)"):
        load_expert(hopper_zip, walker)
    hopper = make_base_env("hopper-expert-v0", collect=True)
    with pytest.raises(ExpertError, match=r"not the recorded 0+: it is not the file"):
        load_expert(hopper_zip, hopper, sha256="0" * 64)
    with pytest.raises(ExpertError, match="does not exist"):
        load_expert(hopper_zip.with_name("missing.zip"), hopper)


# ---------------------------------------------------------------------------------------------------------
# DAPG pickles
# ---------------------------------------------------------------------------------------------------------


def _dapg_stand_in(obs_dim: int = 45, act_dim: int = 24, hidden: int = 8) -> bytes:
    """A pickle in the DAPG layout: mjrl's MLP holding an FCNetwork, made from stand-in classes under mjrl's names."""
    modules = {}
    for name in ("mjrl", "mjrl.policies", "mjrl.policies.gaussian_mlp", "mjrl.utils", "mjrl.utils.fc_network"):
        modules[name] = types.ModuleType(name)

    class MLP:
        pass

    class FCNetwork(th.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc_layers = th.nn.ModuleList([th.nn.Linear(obs_dim, hidden), th.nn.Linear(hidden, act_dim)])
            gen = th.Generator().manual_seed(1)
            self.in_shift, self.in_scale = th.randn(obs_dim, generator=gen), th.rand(obs_dim, generator=gen) + 0.5
            self.out_shift, self.out_scale = th.zeros(act_dim), th.full((act_dim,), 0.5)

    MLP.__module__, MLP.__qualname__ = "mjrl.policies.gaussian_mlp", "MLP"
    FCNetwork.__module__, FCNetwork.__qualname__ = "mjrl.utils.fc_network", "FCNetwork"
    modules["mjrl.policies.gaussian_mlp"].MLP = MLP
    modules["mjrl.utils.fc_network"].FCNetwork = FCNetwork
    old = {k: sys.modules.get(k) for k in modules}
    sys.modules.update(modules)
    try:
        th.manual_seed(0)
        policy = MLP()
        policy.model = FCNetwork()
        policy.log_std = np.full(act_dim, -1.0, dtype=np.float32)
        policy.m, policy.n = obs_dim, act_dim
        return pickle.dumps(policy)
    finally:
        for k, v in old.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def test_dapg_pickle_loads_without_mjrl_and_computes_mjrl_forward(tmp_path):
    path = tmp_path / "pen-v0.pickle"
    path.write_bytes(_dapg_stand_in())
    assert "mjrl" not in sys.modules
    env = make_base_env("pen-expert-v0", collect=True)
    expert = load_expert(path, env)
    assert (expert.kind, expert.algorithm) == ("dapg", "DAPG MLP")
    obs, _ = env.reset(seed=0)
    # mjrl's FCNetwork.forward, written out: standardise, tanh on the hidden layer, rescale (the stand-in's weights
    # come from the same seeds)
    gen = th.Generator().manual_seed(1)
    in_shift, in_scale = th.randn(45, generator=gen), th.rand(45, generator=gen) + 0.5
    th.manual_seed(0)
    first, last = th.nn.Linear(45, 8), th.nn.Linear(8, 24)
    with th.no_grad():
        x = (th.as_tensor(obs, dtype=th.float32) - in_shift) / (in_scale + 1e-8)
        mean = (last(th.tanh(first(x))) * 0.5).numpy()
    low, high = env.action_space.low, env.action_space.high
    np.testing.assert_allclose(expert.act(obs, False), np.clip(mean, low, high), rtol=1e-5, atol=1e-6)
    # Stochastic: mean + exp(log_std)·N(0, 1), clipped to the box; seeded.
    expert.seed(0)
    noisy = np.stack([expert.act(obs, True) for _ in range(400)])
    assert np.all(noisy >= low - 1e-6) and np.all(noisy <= high + 1e-6)
    inside = (mean > low + 0.5) & (mean < high - 0.5)
    assert inside.any()
    np.testing.assert_allclose(noisy[:, inside].std(axis=0), np.exp(-1.0), rtol=0.15)
    env.close()


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned",))


def test_pickle_naming_an_unknown_class_is_refused(tmp_path):
    env = make_base_env("pen-expert-v0", collect=True)
    evil = tmp_path / "evil.pickle"
    evil.write_bytes(pickle.dumps(_Evil()))
    with pytest.raises(ExpertError, match=r"(posix|os)\.system is not a class a DAPG policy pickle needs"):
        load_expert(evil, env)
    not_a_policy = tmp_path / "dict.pickle"
    not_a_policy.write_bytes(pickle.dumps({"weights": [1, 2]}))
    with pytest.raises(ExpertError, match="not a DAPG policy"):
        load_expert(not_a_policy, env)
    small = tmp_path / "small.pickle"
    small.write_bytes(_dapg_stand_in(obs_dim=10, act_dim=3))
    with pytest.raises(ExpertError, match="maps 10 observations to 3 actions"):
        load_expert(small, env)
    garbage = tmp_path / "garbage.pickle"
    garbage.write_bytes(b"not a pickle at all")
    with pytest.raises(ExpertError, match="neither an SB3 zip nor a readable DAPG pickle"):
        load_expert(garbage, env)


# ---------------------------------------------------------------------------------------------------------
# Recipes and cards
# ---------------------------------------------------------------------------------------------------------


def test_pen_expert_from_a_dapg_pickle_with_its_card(root, tmp_path, capsys):
    path = tmp_path / "pen-v0.pickle"
    path.write_bytes(_dapg_stand_in())
    dataset_id = collect("pen-expert-v0", steps=250, expert=path, verbose=0, command="test")
    episodes = list(minari.load_dataset(dataset_id).iterate_episodes())
    assert [len(e.actions) for e in episodes] == [100, 100, 50]  # D4RL's 100-step pen episodes
    card = DatasetCard.read(root / dataset_id)
    assert card.source["sha256"] == file_sha256(path) and card.source["kind"] == "dapg"
    assert "exp(log_std)" in card.source["actions"]
    assert (card.transitions, card.episodes, card.command) == (250, 3, "test")
    spec = get_task("pen-expert-v0")
    expected = return_summary(spec.normalized_score([float(np.sum(e.rewards)) for e in episodes]))
    for key in ("mean", "se", "min", "max"):
        assert card.score[key] == pytest.approx(expected[key])
    assert card.machine["cores"] and card.generation_seconds > 0
    assert cli(["info", dataset_id, "--export", str(tmp_path / "cards")]) == 0
    shown = capsys.readouterr().out
    assert "DAPG MLP" in shown and f"{card.score['mean']:.2f}" in shown
    exported = tmp_path / "cards" / "sb3_pnf__pen-expert-n250-v0.json"
    assert DatasetCard(**json.loads(exported.read_text())) == card
    assert (tmp_path / "cards" / "sb3_pnf__pen-expert-n250-v0.md").read_text().startswith("### Dataset card")


def test_expert_recipe_without_expert_or_with_the_wrong_checksum(root, hopper_zip):
    with pytest.raises(DatasetNotAvailableError, match=r"rl_zoo3.load_from_hub --algo tqc --env Hopper-v3"):
        collect("hopper-expert-v0", steps=10, verbose=0)
    from sb3_pnf.common.errors import ConfigurationError

    with pytest.raises(ConfigurationError, match="takes no expert"):
        collect("hopper-medium-replay-v0", expert=hopper_zip, verbose=0)
    with pytest.raises(ExpertError, match="not the recorded"):
        collect("hopper-expert-v0", steps=10, expert=hopper_zip, expert_sha256="ab" * 32, verbose=0)
    assert not (root / "sb3_pnf").exists() or not any(p.name.endswith("-v0") for p in (root / "sb3_pnf").iterdir())


@pytest.mark.slow
def test_medium_expert_is_the_medium_and_expert_datasets_concatenated(root, hopper_zip):
    sac = {"eval_freq": 50, "screen_episodes": 1, "confirm_episodes": 2, "level_return": -1e9, **TINY_SAC}
    sac["learning_starts"], sac["buffer_size"] = 20, 1_000_000
    dataset_id = collect("hopper-medium-expert-v0", steps=300, expert=hopper_zip, sac_steps=100, verbose=0, sac_options=sac)
    parts = DatasetCard.read(root / dataset_id).extra["parts"]
    assert parts == ["sb3_pnf/hopper-medium-n150-sac100-v0", "sb3_pnf/hopper-expert-n150-v0"]
    whole = list(minari.load_dataset(dataset_id).iterate_episodes())
    pieces = [e for part in parts for e in minari.load_dataset(part).iterate_episodes()]
    assert len(whole) == len(pieces) and sum(len(e.actions) for e in whole) == 300
    for a, b in zip(whole, pieces, strict=True):
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.terminations, b.terminations)
    assert [e.id for e in whole] == list(range(len(whole)))
    assert DatasetCard.read(root / parts[1]).source["algorithm"] == "SAC"


def test_card_round_trip_and_rendering(tmp_path):
    spec = get_task("walker2d-medium-replay-v0")
    card = DatasetCard.from_episodes(
        "sb3_pnf/x-v0", spec, "recipe", {"kind": "sac"}, [100.0, 700.0, 1300.0], 3000, 12.0, "cmd", {"version": "0"}
    )
    assert card.d4rl_published == pytest.approx(14.84)
    normalised = spec.normalized_score(np.array([100.0, 700.0, 1300.0]), d4rl=True)
    assert card.d4rl_score["mean"] == pytest.approx(float(np.mean(normalised)))
    assert card.d4rl_score["se"] == pytest.approx(float(np.std(normalised, ddof=1)) / np.sqrt(3))
    assert (card.d4rl_score["min"], card.d4rl_score["max"]) == pytest.approx((normalised.min(), normalised.max()))
    card.write(tmp_path)
    assert DatasetCard.read(tmp_path) == card
    text = card.render()
    assert "the behaviour score of D4RL's own walker2d-medium-replay-v2: 14.84" in text and "3,000 / 3" in text
    # a SAC card's generation time is the call that wrote the data: where the SAC's training is not recorded, it says so
    assert "; the call that wrote the data: its SAC's training in earlier calls, if resumed, is not on this card |" in text
    trained = dataclasses.replace(card, extra={"behaviour_policy_training": "133.2 min in 3 attempts of SAC"})
    assert "| behaviour policy training | 133.2 min in 3 attempts of SAC |" in trained.render()
    assert "; the call that wrote the data, its SAC's training: the row above |" in trained.render()
    assert "the call that wrote" not in dataclasses.replace(card, source={"kind": "controller"}).render()
    assert DatasetCard.read(tmp_path / "nowhere") is None


def test_maze_behaviour_score_is_over_evaluation_windows_and_committed_cards_name_no_folders(root, tmp_path):
    from sb3_pnf.data.card import behaviour_returns

    maze = get_task("pointmaze-umaze-v0")  # horizon 300
    returns, over = behaviour_returns(maze, [[1.0] * 250, [0.0] * 200, [1.0] * 260])  # a 710-step stream
    # steps 0-299: 250 ones then 50 zeros; 300-599: 150 zeros then 150 ones; 600-709, shorter, dropped
    np.testing.assert_array_equal(returns, [250.0, 150.0])
    assert over == "300-step windows of the stream"
    hopper, _ = behaviour_returns(get_task("hopper-random-v0"), [[1.0, 2.0], [3.0]])
    np.testing.assert_array_equal(hopper, [3.0, 3.0])
    dataset_id = collect("pointmaze-umaze-v0", steps=900, verbose=0, command=f"python -m x --expert {tmp_path}/e.zip")
    card = DatasetCard.read(root / dataset_id)
    assert card.scored_over == "300-step windows of the stream" and card.score["n"] == 3
    # the card says how to read a score over windows of the stream: not an evaluation of the controller
    assert "| reading the behaviour score | a window of the stream is not an evaluation episode" in card.render()
    assert "reading the behaviour score" not in DatasetCard.read(root / collect("hopper-random-v0", steps=200,
                                                                                verbose=0)).render()  # fmt: skip
    assert card.for_commit().command == "python -m x --expert e.zip"
    assert cli(["info", dataset_id, "--rescore", "--export", str(tmp_path / "cards")]) == 0
    exported = json.loads((tmp_path / "cards" / "sb3_pnf__pointmaze-umaze-n900-v0.json").read_text())
    assert str(tmp_path) not in exported["command"] and exported["score"] == card.score
