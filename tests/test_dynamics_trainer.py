"""Tests of :class:`sb3_pnf.dynamics.trainer.DynamicsTrainer`: the holdout rule, early stopping and the elites (tiny
networks, CPU, a few seconds)."""

import math

import numpy as np
import pytest
import torch as th

from sb3_pnf.dynamics import DynamicsTrainer, EnsembleDynamics
from sb3_pnf.dynamics.trainer import EarlyStopping, HoldoutSplit, holdout_size

TINY = {"hidden_sizes": (16, 16), "weight_decays": (1e-5, 1e-5, 1e-5), "device": "cpu"}


def synthetic(n: int, seed: int, noise: float = 0.02) -> tuple[th.Tensor, ...]:
    """A smooth 2-d system with Gaussian noise: learnable in a few epochs by a 16-unit network."""
    gen = th.Generator().manual_seed(seed)
    obs = th.randn(n, 2, generator=gen)
    act = th.rand(n, 1, generator=gen) * 2 - 1
    next_obs = obs + 0.2 * th.tanh(obs) * act + noise * th.randn(n, 2, generator=gen)
    reward = obs[:, 0] - 0.1 * act[:, 0] ** 2
    return obs, act, next_obs, reward


def expected_stop(per_member: np.ndarray, threshold: float, patience: int) -> int | None:
    """The epoch (1-based) at which the rule stops, replayed on a recorded (epochs, E) history in float32 as on the
    device: a member improves when its MSE falls more than ``threshold`` (relative) below its best so far."""
    per_member = per_member.astype(np.float32)
    best = np.full(per_member.shape[1], np.inf, dtype=np.float32)
    since = 0
    for epoch, mse in enumerate(per_member, start=1):
        improved = np.where(np.isinf(best), np.isfinite(mse), (best - mse) > np.float32(threshold) * best)
        best = np.where(improved, mse, best)
        since = 0 if improved.any() else since + 1
        if since >= patience:
            return epoch
    return None


@pytest.mark.parametrize(
    ("n", "expected"),
    [(2, 1), (4, 1), (10, 2), (100, 20), (4999, 999), (5000, 1000), (6000, 1000), (1_000_000, 1000)],
)
def test_holdout_size_is_20_percent_capped_at_1000(n, expected):
    assert holdout_size(n, 0.2, 1000) == expected


def test_fit_holds_out_min_of_20_percent_and_1000():
    for n, n_holdout in ((150, 30), (6000, 1000)):
        dynamics = EnsembleDynamics(2, 1, n_members=2, n_elites=1, batch_size=512, **TINY)
        info = dynamics.fit(*synthetic(n, seed=0), max_epochs=1, generator=th.Generator().manual_seed(0))
        assert (info["n_holdout"], info["n_train"]) == (n_holdout, n - n_holdout)


def test_early_stopping_rule_on_scripted_holdout_errors():
    param = th.nn.Parameter(th.zeros(2, 1, 1))
    stopping = EarlyStopping([param], n_members=2, improvement_threshold=0.01, patience=3)
    # (member 0, member 1) per epoch; the 1 % rule compares with each member's best so far, not the last epoch
    script = [
        ((1.0, 2.0), True),  # first finite value: both improve
        ((0.995, 2.0), False),  # 0.5 %: not an improvement
        ((0.991, 1.999), False),  # 0.9 % below the best of 1.0: still not
        ((0.989, 2.1), True),  # 1.1 % below 1.0: member 0 improves, the count restarts
        ((0.985, 2.0), False),
        ((0.98, 1.99), False),
        ((0.9795, 1.985), False),  # third epoch in a row without an improvement: stop
    ]
    for epoch, (mse, improves) in enumerate(script, start=1):
        with th.no_grad():
            param.add_(1.0)  # the weights of this epoch are epoch * 1
        improved = stopping.update(th.tensor(mse))
        assert bool(improved.any()) == improves, epoch
        stop = stopping.should_stop(bool(improved.any()))
        assert stop == (epoch == len(script)), epoch
    assert stopping.best_mse.tolist() == pytest.approx([0.989, 2.0])
    stopping.restore_best()
    # Each member's weights from its own best epoch: member 0 epoch 4, member 1 epoch 1
    assert param.detach().view(-1).tolist() == [4.0, 1.0]


def test_fit_stops_when_no_member_improves_by_1_percent_for_patience_epochs():
    threshold, patience = 0.01, 3
    dynamics = EnsembleDynamics(
        2, 1, n_members=3, n_elites=2, batch_size=64, learning_rate=1e-2,
        improvement_threshold=threshold, max_epochs_since_update=patience, **TINY,
    )  # fmt: skip
    th.manual_seed(0)
    # Noisy targets: the holdout MSE soon reaches the noise floor, so the rule (not the cap) ends the fit
    info = dynamics.fit(*synthetic(200, seed=1, noise=0.3), max_epochs=200, generator=th.Generator().manual_seed(1))
    per_member = np.array(info["holdout_mse_per_member"])
    assert info["stopped_early"] and info["epochs"] < 200
    assert info["epochs"] > patience + 1  # a real fit, with improvements after the first epoch
    assert info["epochs"] == expected_stop(per_member, threshold, patience)
    # The last `patience` epochs improved no member by 1 % over its best before them
    best_before = per_member[: -patience].min(axis=0)
    assert np.all(per_member[-patience:] >= (1 - threshold) * best_before - 1e-7)


def test_elites_are_the_members_best_on_the_holdout_set():
    """Members that predict a constant: member k is off by c_k everywhere, so its holdout MSE orders the members."""
    dynamics = EnsembleDynamics(2, 1, n_members=5, n_elites=2, **TINY)
    offsets = th.tensor([0.5, 0.1, float("nan"), 0.3, 0.05])
    with th.no_grad():
        for param in dynamics.model.member_parameters():
            param.zero_()
        dynamics.model.output_layer.bias[:, 0, :3] = offsets.view(-1, 1)  # the mean half of the output
    y = th.zeros(40, 3)
    split = HoldoutSplit(th.randn(60, 3), th.zeros(60, 3), th.randn(40, 3), y)
    with pytest.warns(UserWarning, match="non-finite holdout MSE"):
        final_mse, elites = DynamicsTrainer(dynamics).select_elites(split)
    assert elites.tolist() == [4, 1]  # the two smallest errors, best first; the diverged member never
    assert final_mse[[0, 1, 3, 4]].tolist() == pytest.approx((offsets[[0, 1, 3, 4]] ** 2).tolist())
    assert math.isnan(final_mse[2])
    assert dynamics.elites.tolist() == [4, 1] and dynamics.is_fitted


def test_fit_elites_have_the_lowest_final_holdout_mse():
    dynamics = EnsembleDynamics(2, 1, n_members=4, n_elites=2, **TINY)
    info = dynamics.fit(*synthetic(400, seed=2), max_epochs=5, generator=th.Generator().manual_seed(2))
    assert info["elites"] == np.argsort(info["final_holdout_mse"])[:2].tolist()
    assert dynamics.elites.tolist() == info["elites"]


def test_trainer_is_what_fit_runs():
    data = synthetic(300, seed=3)
    results = []
    for direct in (False, True):
        th.manual_seed(3)
        dynamics = EnsembleDynamics(2, 1, n_members=3, n_elites=2, **TINY)
        generator = th.Generator().manual_seed(4)
        if direct:
            info = DynamicsTrainer(dynamics, generator=generator).fit(*data, max_epochs=3)
        else:
            info = dynamics.fit(*data, max_epochs=3, generator=generator)
        info.pop("fit_time_s")
        results.append((info, dynamics.fingerprint()))
    assert results[0] == results[1]


class _StopAt:
    """A logger that interrupts the fit after ``epoch`` epochs, as a killed process would (after its checkpoint)."""

    def __init__(self, epoch: int) -> None:
        self.epoch = epoch

    def record(self, key: str, value: float) -> None:
        pass

    def dump(self, step: int) -> None:
        if step == self.epoch + 1:  # epoch `epoch` is checkpointed: the next one is cut off before its own
            raise KeyboardInterrupt


@pytest.mark.parametrize("with_generator", [True, False])
def test_an_interrupted_fit_continues_from_its_checkpoint_to_the_same_weights(tmp_path, with_generator):
    data = synthetic(300, seed=1)
    settings = {"n_members": 3, "n_elites": 2, "batch_size": 32, "bootstrap": True, **TINY}

    def fit(checkpoint=None, logger=None):
        th.manual_seed(7)  # the global source (no generator): what SB3's seeding does before a fit
        dynamics = EnsembleDynamics(2, 1, **settings)
        generator = th.Generator().manual_seed(3) if with_generator else None
        info = dynamics.fit(*data, max_epochs=6, generator=generator, checkpoint=checkpoint, logger=logger)
        return dynamics, info

    straight, straight_info = fit()
    path = tmp_path / "fit.ckpt"
    with pytest.raises(KeyboardInterrupt):
        fit(path, logger=_StopAt(3))
    assert path.is_file()
    resumed, info = fit(path)
    assert info["resumed_from_epoch"] == 3 and info["epochs"] == straight_info["epochs"] == 6
    assert info["holdout_mse"] == straight_info["holdout_mse"] and info["elites"] == straight_info["elites"]
    assert resumed.fingerprint() == straight.fingerprint()  # the same weights, bit for bit
    assert not path.exists()  # done: a later fit with the path starts afresh


def test_a_checkpoint_of_another_fit_is_not_continued_from(tmp_path):
    settings = {"n_members": 2, "n_elites": 1, "batch_size": 32, **TINY}
    path = tmp_path / "fit.ckpt"
    with pytest.raises(KeyboardInterrupt):
        EnsembleDynamics(2, 1, **settings).fit(*synthetic(200, seed=1), max_epochs=4, logger=_StopAt(2),
                                               generator=th.Generator().manual_seed(0), checkpoint=path)  # fmt: skip
    other = synthetic(200, seed=2)  # other data: another holdout split
    th.manual_seed(0)  # the initial weights, for the comparison below
    with pytest.warns(UserWarning, match="is of another fit"):
        info = EnsembleDynamics(2, 1, **settings).fit(*other, max_epochs=2, generator=th.Generator().manual_seed(0),
                                                      checkpoint=path)  # fmt: skip
    assert info["resumed_from_epoch"] == 0
    th.manual_seed(0)
    fresh = EnsembleDynamics(2, 1, **settings)
    fresh_info = fresh.fit(*other, max_epochs=2, generator=th.Generator().manual_seed(0))
    assert info["holdout_mse"] == fresh_info["holdout_mse"]
    path.write_bytes(b"not a checkpoint")  # a cut-off file: said, and the fit starts afresh
    with pytest.warns(UserWarning, match="cannot be read"):
        assert EnsembleDynamics(2, 1, **settings).fit(*other, max_epochs=1, checkpoint=path)["resumed_from_epoch"] == 0
