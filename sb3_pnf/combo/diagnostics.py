"""
COMBO's training statistics and divergence checks: per-step statistics summed on the device and averaged into the
logger at each dump, and NaN / inf checks of the statistics and the networks. Each read is one host synchronisation,
so that the checks can run before every rollout and every checkpoint.

Kept as a mixin of the algorithm class so that ``dump_logs`` and ``check_finite`` stay COMBO's methods (COMBOPnF adds
its own keys to ``dump_logs``). ``_stat_sums`` / ``_stat_count`` stay attributes of the model (``_stat_count`` is
pickled with it, ``_stat_sums`` goes into the training state).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping

import torch as th

from sb3_pnf.common.errors import DivergenceError

# What to do about a divergence, said by every error below.
ADVICE = "Lower the learning rates, raise cql_weight or set rollout_obs_bound"


def non_finite(tensors: Mapping[str, th.Tensor]) -> list[str]:
    """The names of the tensors holding a NaN or inf, in order (one host sync; none for an empty mapping)."""
    if not tensors:
        return []
    finite = th.stack([th.isfinite(t.detach()).all() for t in tensors.values()])
    if bool(finite.all()):
        return []
    return [name for name, ok in zip(tensors, finite.cpu().tolist()) if not ok]


def check_statistics(stat_sums: Mapping[str, th.Tensor], first_step: int, last_step: int) -> None:
    """
    Raise :class:`DivergenceError` if an accumulated loss or Q-value statistic is NaN or inf.

    :param stat_sums: the sums accumulated since the last log dump, by ``train/`` key
    :param first_step: gradient step of the last log dump
    :param last_step: the current gradient step
    """
    bad = non_finite(stat_sums)
    if bad:
        raise DivergenceError(
            f"train/{bad[0]} became NaN or inf between gradient steps {first_step} and {last_step} (non-finite: {bad}). "
            f"{ADVICE}; resume from the last good checkpoint."
        )


def check_networks(owners: Mapping[str, object], log_ent_coef: th.Tensor | None, step: int) -> None:
    """
    Raise :class:`DivergenceError` if a parameter or floating-point buffer of the given modules, or the learnt
    entropy coefficient, is NaN or inf.

    :param owners: ``{name: module}`` (non-modules are skipped)
    :param log_ent_coef: log α when it is learnt, else None
    :param step: the current gradient step, for the message
    """
    named: dict[str, th.Tensor] = {}
    for owner, module in owners.items():
        if isinstance(module, th.nn.Module):
            named.update((f"{owner}.{n}", t) for n, t in module.named_parameters())
            named.update((f"{owner}.{n}", t) for n, t in module.named_buffers() if t.is_floating_point())
    if isinstance(log_ent_coef, th.Tensor):
        named["log_ent_coef"] = log_ent_coef
    bad = non_finite(named)
    if bad:
        raise DivergenceError(
            f"{bad[0]} contains NaN or inf at gradient step {step} (non-finite: {bad[:5]}"
            f"{' ...' if len(bad) > 5 else ''}). No checkpoint was written; the previous ones are kept. {ADVICE}, "
            "and resume from sb3_pnf.common.checkpoint.latest_checkpoint(folder)."
        )


class DiagnosticsMixin:
    """Device-side training statistics, their log dumps and the divergence checks; mixed into :class:`~sb3_pnf.COMBO`."""

    def _accumulate(self, **stats: th.Tensor) -> None:
        """Sum per-step statistics as device tensors; they are read (one host sync) only when logs are dumped."""
        for key, value in stats.items():
            value = value.detach().float()
            self._stat_sums[key] = self._stat_sums[key] + value if key in self._stat_sums else value.clone()
        self._stat_count += 1

    def dump_logs(self) -> None:
        """Write the averaged training statistics (one host sync) and raise if any diverged."""
        now = time.perf_counter()
        steps = self.num_timesteps - getattr(self, "_last_dump_step", 0)
        elapsed = max(now - getattr(self, "_last_dump_time", now), 1e-9)
        if self._stat_count > 0:
            keys = list(self._stat_sums)
            values = (th.stack([self._stat_sums[k] for k in keys]) / self._stat_count).cpu().tolist()
            for key, value in zip(keys, values):
                if not math.isfinite(value):
                    raise DivergenceError(
                        f"train/{key} became {value} at gradient step {self.num_timesteps}. {ADVICE}; "
                        "resume from the last good checkpoint."
                    )
                self.logger.record(f"train/{key}", value)
        for key, value in self._rollout_stats.items():
            self.logger.record(key, value)
        self.logger.record("train/n_updates", self._n_updates)
        self.logger.record("train/precision", self.precision, exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps)
        self.logger.record("time/steps_per_s", steps / elapsed)
        self.logger.record("time/time_elapsed", int((time.time_ns() - self.start_time) / 1e9))
        self.logger.dump(step=self.num_timesteps)
        self._stat_sums, self._stat_count = {}, 0
        self._last_dump_time, self._last_dump_step = now, self.num_timesteps

    def _check_divergence(self) -> None:
        """Raise :class:`DivergenceError` if an accumulated loss or Q-value statistic is NaN or inf (one host sync)."""
        if self._stat_count > 0:
            check_statistics(self._stat_sums, getattr(self, "_last_dump_step", 0), self.num_timesteps)

    def check_finite(self) -> None:
        """
        Raise :class:`DivergenceError` if an accumulated loss / Q-value statistic, a network parameter or buffer
        (policy, critics, targets, dynamics) or the entropy coefficient is NaN or inf. One host synchronisation;
        called before every checkpoint, so a diverged model is never written.
        """
        self._check_divergence()
        owners = {owner: getattr(self, owner, None) for owner in ("policy", "dynamics")}
        check_networks(owners, getattr(self, "log_ent_coef", None), self.num_timesteps)
