"""
The fitting loop of :class:`~sb3_pnf.dynamics.ensemble.EnsembleDynamics`, kept apart from the model as mbrl-lib keeps
its ``ModelTrainer`` apart from its models.

The model owns what a fit needs to know about it (its hyperparameters, its loss and its holdout score, its
normalisation buffers and elites); :class:`DynamicsTrainer` owns the loop: the holdout split, the epochs over each
member's bootstrap resample, early stopping on the holdout MSE with each member's best weights kept, the choice of
the elites, the progress bar and the logger.

A fit given a ``checkpoint`` path saves its state there after every epoch (weights, optimizer, early-stopping state,
history and the random generator's state) and, started again with the same path, data, settings and seed, continues
from it: the resumed fit draws what the interrupted one would have drawn and ends with the same weights.
"""

import math
import os
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import torch as th
from stable_baselines3.common.logger import Logger
from tqdm.auto import tqdm

from sb3_pnf.common.io import atomic_path

if TYPE_CHECKING:
    from sb3_pnf.dynamics.ensemble import EnsembleDynamics, TensorLike


def holdout_size(n: int, holdout_ratio: float, max_holdout: int) -> int:
    """
    Size of the holdout set for ``n`` transitions: ``holdout_ratio * n`` (at least 1), capped at ``max_holdout``, and
    at most ``n - 1`` so that one transition is always left to train on.

    :param n: number of transitions (at least 2)
    :param holdout_ratio: fraction held out
    :param max_holdout: cap on the holdout size
    :return: the number of held-out transitions
    """
    return min(max(int(holdout_ratio * n), 1), max_holdout, n - 1)


class HoldoutSplit(NamedTuple):
    """
    The standardised training and holdout sets of one fit.

    :param train_x: standardised inputs ``(s, a)`` of the training split, ``(N_train, obs_dim + act_dim)``
    :param train_y: targets ``(delta_s, r)`` of the training split, ``(N_train, obs_dim + 1)``
    :param holdout_x: standardised inputs of the holdout set
    :param holdout_y: targets of the holdout set
    """

    train_x: th.Tensor
    train_y: th.Tensor
    holdout_x: th.Tensor
    holdout_y: th.Tensor


class EarlyStopping:
    """
    Per-member early stopping on the holdout MSE, with a snapshot of each member's best weights.

    A member improves when its holdout MSE falls by more than ``improvement_threshold`` (relative) below its best so
    far; the fit stops once ``patience`` epochs in a row saw no member improve. Kept on the device: :meth:`update`
    never syncs with the host, so the loop's one sync per epoch stays one.

    :param member_params: the parameters indexed by member on dim 0 (snapshotted per member)
    :param n_members: ensemble size
    :param improvement_threshold: relative holdout-MSE decrease that counts as an improvement
    :param patience: epochs without any improvement after which to stop
    """

    def __init__(
        self, member_params: list[th.nn.Parameter], n_members: int, improvement_threshold: float, patience: int
    ) -> None:
        self.member_params = member_params
        self.best_params = [p.detach().clone() for p in member_params]
        self.best_mse = th.full((n_members,), math.inf, device=member_params[0].device)
        self.improvement_threshold = improvement_threshold
        self.patience = patience
        self.epochs_since_update = 0

    def update(self, mse: th.Tensor) -> th.Tensor:
        """
        Record an epoch's holdout MSE and snapshot the weights of the members that improved.

        :param mse: per-member holdout MSE ``(E,)``
        :return: which members improved ``(E,)`` bool, on the device
        """
        # (best - new) / best > threshold, written without the division (best may be 0); the first finite value
        # always counts as an improvement over the initial inf
        relative_gain = (self.best_mse - mse) > self.improvement_threshold * self.best_mse
        improved = th.where(th.isinf(self.best_mse), th.isfinite(mse), relative_gain)
        self.best_mse = th.where(improved, mse, self.best_mse)
        with th.no_grad():
            for param, best in zip(self.member_params, self.best_params, strict=True):
                best.copy_(th.where(improved.view(-1, 1, 1), param, best))
        return improved

    def should_stop(self, any_improved: bool) -> bool:
        """
        Count the epochs without an improvement.

        :param any_improved: whether some member improved this epoch (host value, from the epoch's sync)
        :return: whether ``patience`` epochs in a row saw no member improve
        """
        self.epochs_since_update = 0 if any_improved else self.epochs_since_update + 1
        return self.epochs_since_update >= self.patience

    def restore_best(self) -> None:
        """Put each member's best weights back into the model."""
        with th.no_grad():
            for param, best in zip(self.member_params, self.best_params, strict=True):
                param.copy_(best)


class DynamicsTrainer:
    """
    Fits an :class:`~sb3_pnf.dynamics.ensemble.EnsembleDynamics` with holdout early stopping, then selects the elites.

    The training hyperparameters (learning rate, batch size, holdout rule, patience, threshold, bootstrap) are the
    model's, so that a saved model says how it was fitted; the trainer adds what belongs to one fit (the logger, the
    progress bar and the random generator). :meth:`EnsembleDynamics.fit <sb3_pnf.dynamics.ensemble.EnsembleDynamics.fit>`
    is a call to :meth:`fit`.

    :param dynamics: the model to fit (fitted in place)
    :param progress_bar: show a tqdm bar over epochs
    :param logger: SB3 logger; records ``dynamics/{holdout_mse,holdout_nll,train_loss,epoch}`` and dumps each epoch
    :param generator: torch generator for the holdout split, the bootstrap resamples and the shuffles (reproducible
        fits)
    """

    def __init__(
        self,
        dynamics: "EnsembleDynamics",
        progress_bar: bool = False,
        logger: Logger | None = None,
        generator: th.Generator | None = None,
    ) -> None:
        self.dynamics = dynamics
        self.progress_bar = progress_bar
        self.logger = logger
        self.generator = generator

    def fit(
        self,
        observations: "TensorLike",
        actions: "TensorLike",
        next_observations: "TensorLike",
        rewards: "TensorLike",
        max_epochs: int | None = None,
        checkpoint: str | os.PathLike | None = None,
    ) -> dict[str, Any]:
        """
        Fit the model on transitions; the summary is the one :meth:`EnsembleDynamics.fit
        <sb3_pnf.dynamics.ensemble.EnsembleDynamics.fit>` documents.

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :param next_observations: ``(N, obs_dim)``
        :param rewards: ``(N,)`` or ``(N, 1)``
        :param max_epochs: hard cap on epochs (``None``: the model's ``max_epochs``)
        :param checkpoint: where to keep the fit's state after every epoch, and to continue from if a fit of the same
            data, settings and random state left one there (removed once the fit is done); ``None``: no checkpoint
        :return: training summary (per-epoch history, final holdout MSE per member, elites, sizes, time)
        """
        start_time = time.perf_counter()
        dynamics = self.dynamics
        max_epochs = dynamics.max_epochs if max_epochs is None else max_epochs
        if max_epochs is not None and max_epochs < 1:
            raise ValueError(f"max_epochs must be None or a positive integer, got {max_epochs}")
        inputs, targets = self.prepare_data(observations, actions, next_observations, rewards)
        split = self.split_holdout(inputs, targets)
        del inputs, targets  # the split holds what is still needed; see split_holdout for the memory this saves
        n_train = split.train_x.shape[0]

        optimizer = th.optim.Adam(dynamics.model.parameters(), lr=dynamics.learning_rate)
        stopping = EarlyStopping(
            dynamics.model.member_parameters(),
            dynamics.n_members,
            dynamics.improvement_threshold,
            dynamics.max_epochs_since_update,
        )
        history: dict[str, list] = {"train_loss": [], "holdout_mse": [], "holdout_nll": [], "holdout_mse_per_member": []}
        epoch, stopped_early = 0, False
        # Drawn before the first epoch's shuffle: the generator's draws stay in the order reproducible fits rely on
        bootstrap_idx = dynamics.bootstrap_indices(n_train, self.generator) if dynamics.bootstrap else None
        # The split and the resamples are drawn again on a resume (the same draws from the same start); what the
        # epochs changed comes from the checkpoint, made by a fit whose split this one must match.
        signature = self._split_signature(split, bootstrap_idx)
        earlier_s, resumed_from = 0.0, 0
        if checkpoint is not None:
            state = self._read_checkpoint(Path(checkpoint), signature)
            if state is not None:
                epoch = resumed_from = self._restore(state, optimizer, stopping, history)
                earlier_s = float(state["elapsed_s"])

        pbar = tqdm(total=max_epochs, initial=epoch, desc="dynamics", unit="epoch", disable=not self.progress_bar)
        try:
            while max_epochs is None or epoch < max_epochs:
                train_loss_t = self.train_epoch(optimizer, split, bootstrap_idx)
                mse, nll = dynamics._evaluate(split.holdout_x, split.holdout_y)
                improved = stopping.update(mse)
                # The one host sync of the epoch
                summary = th.cat([th.stack([train_loss_t, mse.mean(), nll.mean(), improved.any().float()]), mse])
                train_loss, mse_mean, nll_mean, any_improved, *mse_members = summary.tolist()
                epoch += 1
                history["train_loss"].append(train_loss)
                history["holdout_mse"].append(mse_mean)
                history["holdout_nll"].append(nll_mean)
                history["holdout_mse_per_member"].append(mse_members)
                self.log_epoch(epoch, train_loss, mse_mean, nll_mean)
                pbar.update(1)
                pbar.set_postfix(holdout_mse=f"{mse_mean:.4g}", holdout_nll=f"{nll_mean:.4g}")
                if stopping.should_stop(bool(any_improved)):
                    stopped_early = True
                    break
                if checkpoint is not None:
                    elapsed = earlier_s + time.perf_counter() - start_time
                    self._save_checkpoint(Path(checkpoint), signature, epoch, optimizer, stopping, history, elapsed)
        finally:
            pbar.close()

        stopping.restore_best()
        final_mse, elites = self.select_elites(split)
        if checkpoint is not None:  # done: a later fit with the same path starts afresh
            Path(checkpoint).unlink(missing_ok=True)
        return {
            "epochs": epoch,
            "stopped_early": stopped_early,
            **history,
            "final_holdout_mse": final_mse.tolist(),
            "elites": elites.tolist(),
            "n_train": n_train,
            "n_holdout": split.holdout_x.shape[0],
            "fit_time_s": earlier_s + time.perf_counter() - start_time,
            "resumed_from_epoch": resumed_from,
        }

    # ------------------------------------------------------------------------------------------------ checkpoints
    #: the checkpoint's layout; a file of another layout is not resumed from
    CHECKPOINT_FORMAT = 1

    def _split_signature(self, split: HoldoutSplit, bootstrap_idx: th.Tensor | None) -> list[float]:
        """What identifies a fit's start: its sizes and sums of its drawn split and resamples (one host sync)."""
        sums = [split.holdout_y.double().sum(), split.train_y[: self.dynamics.batch_size].double().sum()]
        if bootstrap_idx is not None:
            sums.append(bootstrap_idx[:, : self.dynamics.batch_size].double().sum())
        return [float(split.train_x.shape[0]), float(split.holdout_x.shape[0]), *th.stack(sums).tolist()]

    def _rng_state(self) -> dict[str, th.Tensor]:
        """The state of the random source the fit draws from: its generator, else the device's global one."""
        if self.generator is not None:
            return {"generator": self.generator.get_state()}
        state = {"cpu": th.get_rng_state()}
        device = th.device(self.dynamics.device)
        if device.type == "cuda":
            state["cuda"] = th.cuda.get_rng_state(device)
        return state

    def _set_rng_state(self, state: dict[str, th.Tensor]) -> None:
        if self.generator is not None:
            self.generator.set_state(state["generator"])
            return
        th.set_rng_state(state["cpu"])
        if "cuda" in state:
            th.cuda.set_rng_state(state["cuda"], th.device(self.dynamics.device))

    def _save_checkpoint(
        self,
        path: Path,
        signature: list[float],
        epoch: int,
        optimizer: th.optim.Optimizer,
        stopping: EarlyStopping,
        history: dict[str, list],
        elapsed_s: float,
    ) -> None:
        """Everything the next epoch depends on, written atomically (a fit killed mid-write keeps the last one)."""
        state = {
            "format": self.CHECKPOINT_FORMAT,
            "signature": signature,
            "source": "generator" if self.generator is not None else "global",
            "epoch": epoch,
            "model": self.dynamics.model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "best_params": stopping.best_params,
            "best_mse": stopping.best_mse,
            "epochs_since_update": stopping.epochs_since_update,
            "history": history,
            "rng": self._rng_state(),
            "elapsed_s": elapsed_s,
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            th.save(state, tmp)

    def _read_checkpoint(self, path: Path, signature: list[float]) -> dict[str, Any] | None:
        """A checkpoint this fit can continue from, or None (none there, or another fit's: said, then replaced)."""
        if not path.is_file():
            return None
        try:
            state = th.load(path, map_location=self.dynamics.device, weights_only=True)
        except Exception as exc:  # a truncated or foreign file: the fit starts afresh and overwrites it
            warnings.warn(f"Dynamics checkpoint {path} cannot be read ({type(exc).__name__}: {exc}): fitting from the start.")
            return None
        source = "generator" if self.generator is not None else "global"
        if state.get("format") != self.CHECKPOINT_FORMAT or state.get("source") != source:
            warnings.warn(f"Dynamics checkpoint {path} was written by another kind of fit: fitting from the start.")
            return None
        if [round(v, 6) for v in state.get("signature", [])] != [round(v, 6) for v in signature]:
            warnings.warn(
                f"Dynamics checkpoint {path} is of another fit (its data, settings or seed differ: another holdout "
                "split): fitting from the start."
            )
            return None
        return state

    def _restore(
        self, state: dict[str, Any], optimizer: th.optim.Optimizer, stopping: EarlyStopping, history: dict[str, list]
    ) -> int:
        """Put the checkpoint's state back; the epochs it had done."""
        self.dynamics.model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        with th.no_grad():
            for best, saved in zip(stopping.best_params, state["best_params"], strict=True):
                best.copy_(saved)
        stopping.best_mse = state["best_mse"].to(stopping.best_mse.device)
        stopping.epochs_since_update = int(state["epochs_since_update"])
        for key, values in state["history"].items():
            history[key] = list(values)
        self._set_rng_state(state["rng"])
        return int(state["epoch"])

    def prepare_data(
        self,
        observations: "TensorLike",
        actions: "TensorLike",
        next_observations: "TensorLike",
        rewards: "TensorLike",
    ) -> tuple[th.Tensor, th.Tensor]:
        """
        Check the transitions and turn them into the model's inputs and targets.

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :param next_observations: ``(N, obs_dim)``
        :param rewards: ``(N,)`` or ``(N, 1)``
        :return: inputs ``(s, a)`` ``(N, obs_dim + act_dim)`` and targets ``(delta_s, r)`` ``(N, obs_dim + 1)``, on the
            model's device
        """
        dynamics = self.dynamics
        obs, act = dynamics._check_inputs(observations, actions)
        next_obs = dynamics._as_tensor(next_observations, "next_observations")
        rew = dynamics._as_tensor(rewards, "rewards")
        n = obs.shape[0]
        if next_obs.shape != obs.shape:
            raise ValueError(
                f"next_observations must have shape {tuple(obs.shape)} like observations, got {tuple(next_obs.shape)}"
            )
        if rew.dim() == 2 and rew.shape[1] == 1:
            rew = rew.squeeze(1)
        if rew.dim() != 1 or rew.shape[0] != n:
            raise ValueError(f"rewards must have shape ({n},) or ({n}, 1) to match observations, got {tuple(rew.shape)}")
        if n < 2:
            raise ValueError(f"need at least 2 transitions (one for training, one for the holdout set), got {n}")
        # One host sync for the whole dataset (not per minibatch)
        finite = th.stack([th.isfinite(t).all() for t in (obs, act, next_obs, rew)]).tolist()
        names = ("observations", "actions", "next_observations", "rewards")
        bad = [name for name, ok in zip(names, finite, strict=True) if not ok]
        if bad:
            raise ValueError(f"{', '.join(bad)} contain NaN or inf values: remove or fix those transitions before fitting")
        return th.cat([obs, act], dim=-1), th.cat([next_obs - obs, rew.unsqueeze(-1)], dim=-1)

    def split_holdout(self, inputs: th.Tensor, targets: th.Tensor) -> HoldoutSplit:
        """
        Hold out a random :func:`holdout_size` of the transitions, set the model's input normalisation from the
        training split, and standardise both sets with it.

        :param inputs: ``(N, obs_dim + act_dim)``
        :param targets: ``(N, obs_dim + 1)``
        :return: the standardised split
        """
        dynamics = self.dynamics
        n = inputs.shape[0]
        n_holdout = holdout_size(n, dynamics.holdout_ratio, dynamics.max_holdout)
        perm = dynamics._random("randperm", (n,), self.generator)
        holdout_idx, train_idx = perm[:n_holdout], perm[n_holdout:]
        train_inputs = inputs[train_idx]
        mean = train_inputs.mean(dim=0)
        std = train_inputs.std(dim=0, correction=0)
        # A constant feature gets std 1 rather than a tiny epsilon: perturbed or unseen states (PnF) must not be
        # blown up by 1 / eps in a direction the data never varied in.
        std = th.where(std < 1e-6, th.ones_like(std), std)
        dynamics.input_mean.copy_(mean)
        dynamics.input_std.copy_(std)
        holdout_x = (inputs[holdout_idx] - mean) / std
        # In place: at 1 M transitions a standardised copy would be another ~300 MB of peak memory, and the caller
        # drops the full-size inputs and targets as soon as this returns.
        train_x = train_inputs.sub_(mean).div_(std)
        return HoldoutSplit(train_x, targets[train_idx], holdout_x, targets[holdout_idx])

    def train_epoch(self, optimizer: th.optim.Optimizer, split: HoldoutSplit, bootstrap_idx: th.Tensor | None) -> th.Tensor:
        """
        One pass of every member over its own shuffle of its training rows, one minibatch per member per step.

        :param optimizer: the fit's optimizer (over all the model's parameters)
        :param split: the standardised split
        :param bootstrap_idx: each member's bootstrap resample ``(E, N_train)``, or ``None`` for the whole split
        :return: the mean minibatch loss of the epoch, a device scalar (no host sync)
        """
        dynamics = self.dynamics
        n_train, batch_size = split.train_x.shape[0], dynamics.batch_size
        dynamics.model.train()
        # Each member gets its own shuffle: argsort of uniform noise, one (E, N_train) op on device
        order = th.argsort(dynamics._random("rand", (dynamics.n_members, n_train), self.generator), dim=1)
        if bootstrap_idx is not None:
            order = bootstrap_idx.gather(1, order)  # a shuffle of each member's own resample
        loss_sum = th.zeros((), device=dynamics.device)
        for batch_start in range(0, n_train, batch_size):
            batch_idx = order[:, batch_start : batch_start + batch_size]
            loss = dynamics._loss(split.train_x[batch_idx], split.train_y[batch_idx])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            loss_sum += loss.detach()
        return loss_sum / math.ceil(n_train / batch_size)

    def select_elites(self, split: HoldoutSplit) -> tuple[th.Tensor, th.Tensor]:
        """
        Score the (restored) members on the holdout set and make the ``n_elites`` best the model's elites; marks the
        model fitted.

        :param split: the standardised split
        :return: each member's final holdout MSE ``(E,)`` and the elites' indices ``(n_elites,)``, best first
        """
        dynamics = self.dynamics
        final_mse, _ = dynamics._evaluate(split.holdout_x, split.holdout_y)
        if not th.isfinite(final_mse).all():
            warnings.warn(
                "Some dynamics members have a non-finite holdout MSE after fitting (diverged training): "
                "lower learning_rate or check the data scale"
            )
        # NaN sorts last, so diverged members are never elites unless too few members are left
        elites = th.argsort(th.nan_to_num(final_mse, nan=math.inf))[: dynamics.n_elites]
        dynamics.elites.copy_(elites)
        dynamics._fitted.fill_(True)
        dynamics.model.eval()
        return final_mse, elites

    def log_epoch(self, epoch: int, train_loss: float, holdout_mse: float, holdout_nll: float) -> None:
        """
        Record an epoch's means (over members) on the logger, if any, and dump them at step ``epoch``.

        :param epoch: epochs done so far
        :param train_loss: mean minibatch loss
        :param holdout_mse: holdout MSE
        :param holdout_nll: holdout Gaussian NLL (nats per target dimension)
        """
        if self.logger is None:
            return
        self.logger.record("dynamics/epoch", epoch)
        self.logger.record("dynamics/train_loss", train_loss)
        self.logger.record("dynamics/holdout_mse", holdout_mse)
        self.logger.record("dynamics/holdout_nll", holdout_nll)
        self.logger.dump(step=epoch)
