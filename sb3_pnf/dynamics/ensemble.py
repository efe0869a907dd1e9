"""Probabilistic dynamics ensemble (PETS / MBPO / MOPO / COMBO style) with holdout early stopping and elites."""

import hashlib
import importlib
import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn

from sb3_pnf.common.io import atomic_path
from sb3_pnf.dynamics.model import EnsembleGaussianMLP
from sb3_pnf.dynamics.termination import TerminationFn, get_termination_fn
from sb3_pnf.dynamics.trainer import DynamicsTrainer

UNCERTAINTY_ESTIMATORS = ("max_deviation", "max_aleatoric", "ensemble_std")
_MEMBER_SETS = ("all", "elites")
_SAVE_FORMAT = "sb3_pnf.EnsembleDynamics"
_SAVE_VERSION = 1
# Rows per forward pass when scoring the holdout set: bounds memory when users raise max_holdout
_EVAL_CHUNK = 16_384
_LOG_2PI = math.log(2.0 * math.pi)

TensorLike = th.Tensor | np.ndarray


class EnsembleDynamics(nn.Module):
    """
    Ensemble of Gaussian MLPs modelling ``p(s' - s, r | s, a)``, trained as in OfflineRL-Kit's COMBO / MOPO.

    Inputs ``(s, a)`` are standardised with statistics of the training split; targets are the raw
    ``(delta_s, r)``. Each member trains on its own bootstrap sample of the training split (drawn with
    replacement, as the public COMBO / MOPO code does; ``bootstrap=False``: its own shuffle of the whole split),
    so that the members' disagreement reflects what the data leaves undetermined; early stopping tracks each member's
    holdout MSE, keeps a snapshot of each member's best weights, and the ``n_elites`` members with the
    lowest holdout MSE are used for rollouts (:meth:`step`).

    :param obs_dim: observation size
    :param act_dim: action size
    :param n_members: ensemble size
    :param n_elites: members used by :meth:`step`
    :param hidden_sizes: hidden widths (SiLU activations)
    :param weight_decays: L2 coefficient per linear layer, output layer included
    :param learning_rate: Adam learning rate
    :param batch_size: minibatch size (per member)
    :param holdout_ratio: fraction of transitions held out for early stopping ...
    :param max_holdout: ... capped at this many transitions
    :param max_epochs_since_update: stop after this many epochs in which no member improved
    :param improvement_threshold: relative holdout-MSE decrease that counts as an improvement
    :param max_epochs: hard cap on epochs (``None``: early stopping only)
    :param logvar_loss_coef: weight of ``sum(max_logvar) - sum(min_logvar)`` in the loss
    :param bootstrap: train each member on its own bootstrap resample of the training split (default True)
    :param termination_fn: env / dataset name (e.g. ``"hopper"``, ``"Walker2d-v5"``), callable
        ``fn(obs, act, next_obs) -> (N, 1) bool`` or ``None`` (never terminates), see
        :func:`sb3_pnf.dynamics.termination.get_termination_fn`
    :param device: torch device (``"auto"``: CUDA when available)
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        n_members: int = 7,
        n_elites: int = 5,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        weight_decays: Sequence[float] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4),
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 1000,
        max_epochs_since_update: int = 5,
        improvement_threshold: float = 0.01,
        max_epochs: int | None = None,
        logvar_loss_coef: float = 0.01,
        termination_fn: str | TerminationFn | None = None,
        device: str | th.device = "auto",
        bootstrap: bool = True,
    ) -> None:
        super().__init__()
        hidden_sizes = tuple(int(h) for h in hidden_sizes)
        weight_decays = tuple(float(w) for w in weight_decays)
        self._check_hyperparameters(
            obs_dim,
            act_dim,
            n_members,
            n_elites,
            hidden_sizes,
            weight_decays,
            learning_rate,
            batch_size,
            holdout_ratio,
            max_holdout,
            max_epochs_since_update,
            improvement_threshold,
            max_epochs,
        )
        self.obs_dim = int(obs_dim)
        self.act_dim = int(act_dim)
        self.n_members = int(n_members)
        self.n_elites = int(n_elites)
        self.hidden_sizes = hidden_sizes
        self.weight_decays = weight_decays
        self.learning_rate = float(learning_rate)
        self.batch_size = int(batch_size)
        self.holdout_ratio = float(holdout_ratio)
        self.max_holdout = int(max_holdout)
        self.max_epochs_since_update = int(max_epochs_since_update)
        self.improvement_threshold = float(improvement_threshold)
        self.max_epochs = None if max_epochs is None else int(max_epochs)
        self.logvar_loss_coef = float(logvar_loss_coef)
        self.bootstrap = bool(bootstrap)
        # Keep what the user passed (a name stays a name, so `config` stays JSON-friendly)
        self.termination_fn_spec = termination_fn
        self.termination_fn = get_termination_fn(termination_fn)

        in_dim, out_dim = self.obs_dim + self.act_dim, self.obs_dim + 1
        self.model = EnsembleGaussianMLP(in_dim, out_dim, self.n_members, hidden_sizes, weight_decays)
        # Buffers, so that a state_dict round trip restores a usable model
        self.register_buffer("input_mean", th.zeros(in_dim))
        self.register_buffer("input_std", th.ones(in_dim))
        self.register_buffer("elites", th.arange(self.n_elites, dtype=th.long))
        self.register_buffer("_fitted", th.zeros((), dtype=th.bool))
        self.to(get_device(device))

    @staticmethod
    def _check_hyperparameters(
        obs_dim: int,
        act_dim: int,
        n_members: int,
        n_elites: int,
        hidden_sizes: tuple[int, ...],
        weight_decays: tuple[float, ...],
        learning_rate: float,
        batch_size: int,
        holdout_ratio: float,
        max_holdout: int,
        max_epochs_since_update: int,
        improvement_threshold: float,
        max_epochs: int | None,
    ) -> None:
        if obs_dim < 1 or act_dim < 1:
            raise ValueError(f"obs_dim and act_dim must be positive, got obs_dim={obs_dim}, act_dim={act_dim}")
        if n_members < 1:
            raise ValueError(f"n_members must be a positive integer, got {n_members}")
        if not 1 <= n_elites <= n_members:
            raise ValueError(
                f"n_elites must be between 1 and n_members={n_members}, got n_elites={n_elites}: "
                "lower n_elites or raise n_members"
            )
        if any(h < 1 for h in hidden_sizes):
            raise ValueError(f"hidden_sizes must be positive, got {hidden_sizes}")
        if len(weight_decays) != len(hidden_sizes) + 1:
            raise ValueError(
                f"weight_decays needs one value per linear layer including the output layer "
                f"({len(hidden_sizes) + 1} for hidden_sizes={hidden_sizes}), got {len(weight_decays)}: {weight_decays}"
            )
        if learning_rate <= 0:
            raise ValueError(f"learning_rate must be positive, got {learning_rate}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size}")
        if not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in (0, 1) (a holdout set drives early stopping), got {holdout_ratio}")
        if max_holdout < 1:
            raise ValueError(f"max_holdout must be a positive integer, got {max_holdout}")
        if max_epochs_since_update < 1:
            raise ValueError(f"max_epochs_since_update must be a positive integer, got {max_epochs_since_update}")
        if improvement_threshold < 0:
            raise ValueError(f"improvement_threshold must be non-negative, got {improvement_threshold}")
        if max_epochs is not None and max_epochs < 1:
            raise ValueError(f"max_epochs must be None or a positive integer, got {max_epochs}")

    # ------------------------------------------------------------------ properties

    @property
    def device(self) -> th.device:
        """Device of the parameters (follows ``.to()``)."""
        return self.input_mean.device

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has completed (stored in a buffer, so it survives ``state_dict`` round trips)."""
        return bool(self._fitted)

    @property
    def config(self) -> dict[str, Any]:
        """Constructor kwargs: ``EnsembleDynamics(**dynamics.config)`` builds an identical (unfitted) model."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "n_members": self.n_members,
            "n_elites": self.n_elites,
            "hidden_sizes": list(self.hidden_sizes),
            "weight_decays": list(self.weight_decays),
            "learning_rate": self.learning_rate,
            "batch_size": self.batch_size,
            "holdout_ratio": self.holdout_ratio,
            "max_holdout": self.max_holdout,
            "max_epochs_since_update": self.max_epochs_since_update,
            "improvement_threshold": self.improvement_threshold,
            "max_epochs": self.max_epochs,
            "logvar_loss_coef": self.logvar_loss_coef,
            "bootstrap": self.bootstrap,
            "termination_fn": self.termination_fn_spec,
            "device": str(self.device),
        }

    # ------------------------------------------------------------------ helpers

    def _as_tensor(self, x: TensorLike, name: str) -> th.Tensor:
        if not isinstance(x, (th.Tensor, np.ndarray)):
            raise TypeError(f"{name} must be a torch tensor or numpy array, got {type(x).__name__}")
        return th.as_tensor(x).to(device=self.device, dtype=th.float32)

    def _check_inputs(self, observations: TensorLike, actions: TensorLike) -> tuple[th.Tensor, th.Tensor]:
        obs, act = self._as_tensor(observations, "observations"), self._as_tensor(actions, "actions")
        if obs.dim() != 2 or obs.shape[1] != self.obs_dim:
            raise ValueError(f"observations must have shape (N, {self.obs_dim}), got {tuple(obs.shape)}")
        if act.dim() != 2 or act.shape[1] != self.act_dim:
            raise ValueError(f"actions must have shape (N, {self.act_dim}), got {tuple(act.shape)}")
        if obs.shape[0] != act.shape[0]:
            raise ValueError(f"observations and actions have different lengths: {obs.shape[0]} vs {act.shape[0]}")
        return obs, act

    def _normalize(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return (th.cat([observations, actions], dim=-1) - self.input_mean) / self.input_std

    def _random(self, kind: str, shape: tuple[int, ...], generator: th.Generator | None) -> th.Tensor:
        # Draw on the generator's device (a CPU generator cannot fill a CUDA tensor), then move
        device = generator.device if generator is not None else self.device
        if kind == "rand":
            out = th.rand(shape, generator=generator, device=device)
        elif kind == "randn":
            out = th.randn(shape, generator=generator, device=device)
        else:  # randperm
            out = th.randperm(shape[0], generator=generator, device=device)
        return out.to(self.device)

    def bootstrap_indices(self, n: int, generator: th.Generator | None = None) -> th.Tensor:
        """Each member's bootstrap resample of ``n`` training rows (drawn with replacement, once per fit): (E, n)."""
        uniform = self._random("rand", (self.n_members, n), generator)
        return th.floor(uniform * n).long().clamp_max(n - 1)

    def _elite_forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.model(x, self.elites)

    # ------------------------------------------------------------------ training

    def fit(
        self,
        observations: TensorLike,
        actions: TensorLike,
        next_observations: TensorLike,
        rewards: TensorLike,
        *,
        max_epochs: int | None = None,
        progress_bar: bool = False,
        logger: Logger | None = None,
        generator: th.Generator | None = None,
        checkpoint: str | os.PathLike | None = None,
    ) -> dict[str, Any]:
        """
        Fit the ensemble on transitions, with holdout early stopping, then select the elites.

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :param next_observations: ``(N, obs_dim)``
        :param rewards: ``(N,)`` or ``(N, 1)``
        :param max_epochs: hard cap on epochs, overrides the constructor's
        :param progress_bar: show a tqdm bar over epochs
        :param logger: SB3 logger; records ``dynamics/{holdout_mse,holdout_nll,train_loss,epoch}`` and dumps each epoch
        :param generator: torch generator for the holdout split and the shuffles (reproducible fits)
        :param checkpoint: a file to keep the fit's state in after every epoch; a fit started again with the same
            file, data, settings and seed continues from it and ends with the same weights (the file is removed
            once the fit is done). ``None``: no checkpoint
        :return: training summary: ``epochs``, ``train_loss``, ``holdout_mse``, ``holdout_nll`` (per epoch, mean over
            members), ``holdout_mse_per_member`` (per epoch), ``final_holdout_mse`` (per member, after restoring the
            best weights), ``elites``, ``stopped_early``, ``n_train``, ``n_holdout``, ``fit_time_s`` (earlier attempts
            included), ``resumed_from_epoch`` (0: not resumed)
        """
        return DynamicsTrainer(self, progress_bar=progress_bar, logger=logger, generator=generator).fit(
            observations, actions, next_observations, rewards, max_epochs=max_epochs, checkpoint=checkpoint
        )

    def _loss(self, x: th.Tensor, y: th.Tensor) -> th.Tensor:
        """OfflineRL-Kit's loss: per-member Gaussian NLL (up to constants) summed over members, + L2 + logvar bounds."""
        mean, logvar = self.model(x)
        inv_var = th.exp(-logvar)
        mse_inv = ((mean - y).pow(2) * inv_var).mean(dim=(1, 2))
        var_loss = logvar.mean(dim=(1, 2))
        loss = (mse_inv + var_loss).sum() + self.model.decay_loss()
        return loss + self.logvar_loss_coef * (self.model.max_logvar.sum() - self.model.min_logvar.sum())

    @th.no_grad()
    def _evaluate(self, x: th.Tensor, y: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """:return: per-member holdout MSE and Gaussian NLL (per target dimension, nats), each ``(E,)``"""
        self.model.eval()
        sq_err = th.zeros(self.n_members, device=self.device)
        nll = th.zeros(self.n_members, device=self.device)
        for start in range(0, x.shape[0], _EVAL_CHUNK):
            mean, logvar = self.model(x[start : start + _EVAL_CHUNK])
            err = (mean - y[start : start + _EVAL_CHUNK]).pow(2)
            sq_err += err.sum(dim=(1, 2))
            nll += 0.5 * (err * th.exp(-logvar) + logvar + _LOG_2PI).sum(dim=(1, 2))
        count = x.shape[0] * y.shape[1]
        return sq_err / count, nll / count

    # ------------------------------------------------------------------ inference

    def predict(self, observations: TensorLike, actions: TensorLike) -> tuple[th.Tensor, th.Tensor]:
        """
        Gaussian prediction of every member. Differentiable: wrap in ``th.no_grad()`` for plain inference.

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :return: ``mean, logvar`` of ``(delta_s, r)`` in raw target units, each ``(E, N, obs_dim + 1)``
        """
        obs, act = self._check_inputs(observations, actions)
        return self.model(self._normalize(obs, act))

    @th.no_grad()
    def step(
        self, observations: TensorLike, actions: TensorLike, generator: th.Generator | None = None
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Sample one model transition per row, each from one elite drawn uniformly at random.

        Only the elites are evaluated: rows are randomly permuted, padded to a multiple of ``n_elites`` and split
        into ``n_elites`` equal chunks, chunk ``k`` goes through elite ``k`` (one bmm per layer), then the permutation
        is undone. Each row thus gets a uniformly random elite (with balanced counts per elite).

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :param generator: torch generator for the elite assignment and the Gaussian noise
        :return: ``next_obs (N, obs_dim)``, ``reward (N, 1)``, ``terminated (N, 1)`` bool
        """
        obs, act = self._check_inputs(observations, actions)
        n, k = obs.shape[0], self.n_elites
        x = self._normalize(obs, act)
        perm = self._random("randperm", (n,), generator)
        rows_per_elite = math.ceil(n / k)
        x = x[perm]
        pad = rows_per_elite * k - n
        if pad:
            x = th.cat([x, x.new_zeros(pad, x.shape[1])])
        mean, logvar = self._elite_forward(x.view(k, rows_per_elite, -1))
        mean = mean.reshape(k * rows_per_elite, -1)[:n]
        std = th.exp(0.5 * logvar.reshape(k * rows_per_elite, -1)[:n])
        sample_perm = mean + std * self._random("randn", tuple(mean.shape), generator)
        sample = th.empty_like(sample_perm)
        sample[perm] = sample_perm
        next_obs = obs + sample[:, : self.obs_dim]
        reward = sample[:, self.obs_dim :]
        terminated = self.termination_fn(obs, act, next_obs).reshape(n, 1).bool()
        return next_obs, reward, terminated

    def uncertainty(
        self, observations: TensorLike, actions: TensorLike, kind: str = "max_deviation", members: str = "all"
    ) -> th.Tensor:
        """
        Uncertainty of the next-state prediction at ``(s, a)`` (the ``delta_s`` part; the reward is excluded).

        * ``"max_deviation"`` (epistemic): ``max_i ||mu_i - mean_j mu_j||_2``
        * ``"max_aleatoric"``: ``max_i ||sigma_i||_2``
        * ``"ensemble_std"`` (epistemic): ``||std_i(mu_i)||_2`` (population std over members)

        Differentiable w.r.t. the inputs (PnF needs no gradient here, but analyses may): wrap in ``th.no_grad()``
        when you do not need gradients.

        :param observations: ``(N, obs_dim)``
        :param actions: ``(N, act_dim)``
        :param kind: one of ``UNCERTAINTY_ESTIMATORS``
        :param members: ``"all"`` or ``"elites"``
        :return: ``(N,)``
        """
        if kind not in UNCERTAINTY_ESTIMATORS:
            raise ValueError(f"Unknown uncertainty kind {kind!r}, valid names: {UNCERTAINTY_ESTIMATORS}")
        if members not in _MEMBER_SETS:
            raise ValueError(f"Unknown members {members!r}, valid names: {_MEMBER_SETS}")
        obs, act = self._check_inputs(observations, actions)
        x = self._normalize(obs, act)
        mean, logvar = self._elite_forward(x) if members == "elites" else self.model(x)
        mu = mean[..., : self.obs_dim]
        if kind == "max_deviation":
            return (mu - mu.mean(dim=0, keepdim=True)).norm(dim=-1).amax(dim=0)
        if kind == "max_aleatoric":
            return th.exp(0.5 * logvar[..., : self.obs_dim]).norm(dim=-1).amax(dim=0)
        return mu.std(dim=0, correction=0).norm(dim=-1)

    # ------------------------------------------------------------------ persistence

    def save(self, path: str | os.PathLike) -> None:
        """
        Save config and weights atomically (:func:`sb3_pnf.common.io.atomic_path`), so a crash mid-write never leaves a
        truncated model behind.

        :param path: destination file
        """
        path = Path(path)
        config = self.config
        termination = config["termination_fn"]
        if callable(termination):
            # Store an import reference rather than a pickled function: files then load with weights_only=True
            ref = f"{termination.__module__}:{termination.__qualname__}"
            if "<" in ref:
                raise ValueError(
                    f"Cannot save a model whose termination_fn is a lambda or local function ({ref}): "
                    "use a module-level function or a known name such as 'hopper'"
                )
            config["termination_fn"] = {"callable": ref}
        payload = {
            "format": _SAVE_FORMAT,
            "version": _SAVE_VERSION,
            "config": config,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        with atomic_path(path) as tmp:
            th.save(payload, tmp)

    def fingerprint(self) -> str:
        """
        SHA-256 of the model's settings and state (weights, normalisation, elites): equal for equal models.

        The saved file's bytes cannot tell (``torch.save`` names the archive after the file and gives every save its own
        id), so two fits are compared with this. The device is left out: a model is the same model on any device.

        :return: a 64-character hex digest
        """

        def plain(value: Any) -> Any:  # a termination function by its import reference, as :meth:`save` stores it
            return f"{getattr(value, '__module__', '')}:{getattr(value, '__qualname__', type(value).__name__)}"

        config = {k: v for k, v in self.config.items() if k != "device"}
        digest = hashlib.sha256(json.dumps(config, sort_keys=True, default=plain).encode())
        for name, tensor in sorted(self.state_dict().items()):
            digest.update(name.encode() + b"\0" + str(tensor.dtype).encode() + str(tuple(tensor.shape)).encode())
            digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(th.uint8).numpy().tobytes())
        return digest.hexdigest()

    @classmethod
    def load(cls, path: str | os.PathLike, device: str | th.device = "auto") -> "EnsembleDynamics":
        """
        Load a model written by :meth:`save`.

        :param path: file written by :meth:`save`
        :param device: device to load onto
        :return: the model, fitted state and elites included
        """
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"No saved dynamics model at {path}")
        try:
            payload = th.load(path, map_location="cpu", weights_only=True)
        except Exception as error:
            raise ValueError(
                f"{path} is not a saved EnsembleDynamics model (could not be read by torch.load: {error}). "
                "Pass a file written by EnsembleDynamics.save()."
            ) from error
        if not isinstance(payload, dict) or payload.get("format") != _SAVE_FORMAT:
            raise ValueError(
                f"{path} is not a saved EnsembleDynamics model (missing the {_SAVE_FORMAT!r} marker). "
                "Pass a file written by EnsembleDynamics.save()."
            )
        if payload.get("version", 0) > _SAVE_VERSION:
            raise ValueError(f"{path} was saved by a newer sb3_pnf (format version {payload['version']}): upgrade sb3_pnf")
        config = dict(payload["config"])
        termination = config.get("termination_fn")
        if isinstance(termination, dict):
            module_name, _, qualname = termination["callable"].partition(":")
            obj: Any = importlib.import_module(module_name)
            for attr in qualname.split("."):
                obj = getattr(obj, attr)
            config["termination_fn"] = obj
        config["device"] = device
        model = cls(**config)
        model.load_state_dict(payload["state_dict"])
        return model
