#!/usr/bin/env python
"""
Benchmarks of sb3_pnf: COMBO / COMBOPnF gradient steps, model rollouts, dynamics fitting and memory.

One command writes a JSON file and prints a table::

    python benchmarks/run.py --out benchmarks.json                 # reference configuration, fp32 and bf16
    python benchmarks/run.py --quick --out /tmp/bench.json         # tiny configuration (CI: proves it works)
    python benchmarks/run.py --out b.json --train-py               # + wall time of the default `python train.py`
    python benchmarks/run.py --out b.json --profile                # + torch.profiler table of a policy step

Reference configuration (issue 6): Walker2d-v5 spaces (obs 17, act 6), actor and two critics 3 x 256, batch 256,
10 + 10 + 10 CQL samples, real_ratio 0.5, dynamics 7 members x 4 x 200, a synthetic 50 000-transition dataset
(random arrays: the timings do not depend on the values; the torso height / angle are kept in Walker2d's healthy
range so that model rollouts run their whole horizon instead of terminating at once) and rollouts of
50 000 starts x horizon 5.

Every figure is measured in this one process (timings: medians of repeated runs after warm-up):

* ``policy_steps_per_s``: ``COMBO.train(n)`` (everything ``_gradient_step`` does: batch sampling, α, critic TD + CQL,
  actor, Polyak update, statistics);
* ``policy_step_gflop``: the step's matmul FLOPs counted analytically from the layer sizes (:func:`step_matmuls`
  documents the formula);
* ``matmul_gflops``: the same list of matmuls (shapes and counts of the step) replayed with ``torch.mm`` /
  ``torch.bmm`` in the step's dtype, so ``flop_bound_steps_per_s = matmul_gflops / policy_step_gflop`` is the rate
  the step would reach if it did nothing but its matmuls, and ``fraction_of_bound`` = measured / bound;
* ``rollout_s`` / ``rollout_pnf_s``: ``COMBO.rollout()`` and ``COMBOPnF.rollout()`` (PnF n_steps = 4, f_aug = 0.5);
* ``pnf_overhead_fraction``: wall time of COMBOPnF over COMBO per ``rollout_freq`` (1000) gradient steps including
  the one rollout, minus 1 (COMBOPnF runs COMBO's ``_gradient_step`` unchanged, checked at run time, so the two
  differ by the rollout only);
* ``dynamics_epoch_s``: ``EnsembleDynamics.fit(..., max_epochs=1)`` on the dataset;
* ``peak_rss_mb``: the peak RSS of this process (``VmHWM``, and ``resource.getrusage`` as
  ``peak_rss_mb_getrusage``; see :func:`peak_rss_mb` for why both); the memory check (1 M transitions + a full rollout
  buffer of 50 000 x 5 x 5) runs in a subprocess of its own (``--memory combo|combo_pnf``) so that its peak is
  measured alone.

MB are 10^6 bytes. The targets of issue 6 are evaluated in the ``targets`` list of the JSON (reference
configuration only; ``--quick`` marks them "not evaluated").
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # `python benchmarks/run.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from torch import nn  # noqa: E402

SCHEMA_VERSION = 1
MB = 1e6

# Peer figures on this 2-core machine (DESIGN.md section 7), used by the targets.
PEER_ROLLOUT_S = 18.0  # OfflineRL-Kit, 50 000 x 5 rollout

# Keys every precision section has (tests/test_benchmark.py checks them).
PRECISION_KEYS = (
    "precision",
    "device",
    "policy_steps_per_s",
    "policy_step_gflop",
    "matmul_gflops",
    "flop_bound_steps_per_s",
    "fraction_of_bound",
    "rollout_s",
    "rollout_pnf_s",
    "rollout_pnf_ratio",
    "pnf_overhead_fraction",
)
TOP_LEVEL_KEYS = ("device", "precision", "torch_version", "cpu", "dynamics_epoch_s", "peak_rss_mb", "memory", "metadata")


# ----------------------------------------------------------------------------------------------------- configuration
@dataclasses.dataclass(frozen=True)
class BenchConfig:
    name: str
    env_id: str = "Walker2d-v5"
    net_arch: tuple[int, ...] = (256, 256, 256)
    n_critics: int = 2
    batch_size: int = 256
    cql_n_actions: int = 10
    real_ratio: float = 0.5
    dynamics_members: int = 7
    dynamics_elites: int = 5
    dynamics_hidden: tuple[int, ...] = (200, 200, 200, 200)
    dynamics_weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
    dataset_size: int = 50_000
    rollout_batch_size: int = 50_000
    rollout_length: int = 5
    model_retain_rollouts: int = 5
    pnf_n_steps: int = 4
    pnf_f_aug: float = 0.5
    # repetitions (medians are taken over the repeats; warm-up runs are not timed)
    step_warmup: int = 5
    step_chunk: int = 10
    step_repeats: int = 5
    rollout_warmup: int = 1
    rollout_repeats: int = 3
    dynamics_repeats: int = 2
    matmul_repeats: int = 7
    profile_steps: int = 3
    # memory check (its own subprocess)
    memory_dataset_size: int = 1_000_000
    memory_rollout_batch_size: int = 50_000
    memory_gradient_steps: int = 3


REFERENCE = BenchConfig(name="reference")
QUICK = BenchConfig(
    name="quick",
    net_arch=(32, 32),
    batch_size=32,
    cql_n_actions=2,
    dynamics_members=3,
    dynamics_elites=2,
    dynamics_hidden=(32, 32),
    dynamics_weight_decays=(2.5e-5, 5e-5, 1e-4),
    dataset_size=2_000,
    rollout_batch_size=500,
    step_warmup=2,
    step_chunk=3,
    step_repeats=3,
    rollout_repeats=2,
    dynamics_repeats=1,
    matmul_repeats=3,
    profile_steps=2,
    memory_dataset_size=20_000,
    memory_rollout_batch_size=500,
    memory_gradient_steps=2,
)


# ----------------------------------------------------------------------------------------------------- small helpers
def log(message: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def _proc_status_mb(field: str) -> float | None:
    """A memory figure of /proc/self/status (Linux), in MB; None elsewhere."""
    try:
        with open("/proc/self/status") as file:
            for line in file:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024 / MB
    except (OSError, ValueError, IndexError):
        pass
    return None


def getrusage_peak_mb() -> float:
    """``resource.getrusage(RUSAGE_SELF).ru_maxrss`` in MB (Linux reports KiB, macOS bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / MB if sys.platform == "darwin" else peak * 1024 / MB


def peak_rss_mb() -> float:
    """
    Peak resident set size of this process.

    Linux's ``ru_maxrss`` survives ``exec``: a subprocess spawned by a 500 MB parent reports at least 500 MB (the
    kernel carries the parent's high-water mark over). ``VmHWM`` of /proc/self/status is the same high-water mark
    of this address space alone, so it is used where it exists; elsewhere ``getrusage``.
    """
    hwm = _proc_status_mb("VmHWM")
    return hwm if hwm is not None else getrusage_peak_mb()


def current_rss_mb() -> float | None:
    return _proc_status_mb("VmRSS")


def synchronize(device: th.device) -> None:
    if device.type == "cuda":
        th.cuda.synchronize(device)


def time_calls(fn: Callable[[], Any], warmup: int, repeats: int, device: th.device) -> list[float]:
    """Wall time of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    synchronize(device)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        synchronize(device)
        samples.append(time.perf_counter() - start)
    return samples


def cpu_model() -> str:
    name = platform.processor() or platform.machine()
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo") as file:
            for line in file:
                key, _, value = line.partition(":")
                info.setdefault(key.strip(), value.strip())
    except OSError:
        return name
    name = info.get("model name", name)
    extras = [f"family {info[k]}" if k == "cpu family" else f"{k} {info[k]}" for k in ("cpu family", "model") if k in info]
    flags = set(info.get("flags", "").split())
    isa = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    return f"{name} ({', '.join(extras)}; {' '.join(isa)})" if extras or isa else name


def git_commit() -> str | None:
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def metadata(device: th.device) -> dict[str, Any]:
    import gymnasium
    import stable_baselines3

    import sb3_pnf

    meta: dict[str, Any] = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "command": " ".join([Path(sys.executable).name, *sys.argv]),
        "python": platform.python_version(),
        "torch_version": th.__version__,
        "sb3_pnf_version": sb3_pnf.__version__,
        "stable_baselines3_version": stable_baselines3.__version__,
        "gymnasium_version": gymnasium.__version__,
        "numpy_version": np.__version__,
        "cpu": cpu_model(),
        "cpu_count": os.cpu_count(),
        "torch_num_threads": th.get_num_threads(),
        "torch_num_interop_threads": th.get_num_interop_threads(),
        "torch_cpu_capability": th.backends.cpu.get_cpu_capability(),
        "mkldnn_bf16": bool(getattr(th.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)()),
        "device": str(device),
    }
    capability = detect_capability(device)
    meta["native_bf16"] = capability.native_bf16
    meta["bf16_capability"] = capability.detail
    if device.type == "cuda":
        meta["gpu"] = th.cuda.get_device_name(device)
    return meta


def detect_capability(device: th.device) -> Any:
    """The device's bf16 capability, as COMBO's ``precision="auto"`` sees it (sb3_pnf.common.precision)."""
    from sb3_pnf.common.precision import detect_capability as detect

    return detect(device)


def split_precisions(precisions: list[str], device: th.device, emulated_bf16: bool) -> tuple[list[str], dict[str, str]]:
    """
    The precisions to measure, and those skipped with the reason: bf16 where the device has no native bf16 (torch
    emulates it there, 8-20 x slower than fp32: minutes of benchmark for a figure nobody should use) unless
    ``emulated_bf16``.
    """
    capability = detect_capability(device)
    measured, skipped = [], {}
    for precision in precisions:
        if precision == "bf16" and not capability.native_bf16 and not emulated_bf16:
            skipped[precision] = f"no native bf16 on this device ({capability.detail}); --emulated-bf16 measures it anyway"
        else:
            measured.append(precision)
    return measured, skipped


def make_env(env_id: str):
    import gymnasium as gym

    return gym.make(env_id)


def synthetic_dataset(n: int, obs_dim: int, act_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    """
    Random D4RL-style arrays of ``n`` transitions (timing only: the values do not matter to the cost).

    Walker2d's termination function reads the torso height obs[0] and angle obs[1]: they are drawn inside the
    healthy range (and next states are close to the states) so that the fitted model's rollouts run their full
    horizon, as they mostly do on real data.
    """
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n, obs_dim), dtype=np.float32)
    if obs_dim >= 2:
        obs[:, 0] = rng.uniform(1.1, 1.5, n)
        obs[:, 1] = rng.uniform(-0.3, 0.3, n)
    next_obs = obs + np.float32(0.01) * rng.standard_normal((n, obs_dim), dtype=np.float32)
    return {
        "observations": obs,
        "actions": rng.uniform(-1.0, 1.0, (n, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(n, dtype=np.float32),
        "next_observations": next_obs,
        "terminals": np.zeros(n, dtype=np.float32),
    }


def build_model(
    cfg: BenchConfig,
    env: Any,
    dataset: Any,
    precision: str,
    device: th.device,
    pnf: bool = False,
    dynamics: Any = None,
    rollout_batch_size: int | None = None,
    seed: int = 0,
):
    """COMBO / COMBOPnF through the public API, with a silent logger so that ``train()`` can be called directly."""
    from stable_baselines3.common.logger import configure

    from sb3_pnf import COMBO, COMBOPnF

    kwargs: dict[str, Any] = {
        "dataset": dataset,
        "batch_size": cfg.batch_size,
        "real_ratio": cfg.real_ratio,
        "cql_n_actions": cfg.cql_n_actions,
        "rollout_batch_size": rollout_batch_size or cfg.rollout_batch_size,
        "rollout_length": cfg.rollout_length,
        "model_retain_rollouts": cfg.model_retain_rollouts,
        "precision": precision,
        "device": device,
        "seed": seed,
        "policy_kwargs": {"net_arch": list(cfg.net_arch), "n_critics": cfg.n_critics},
    }
    if dynamics is not None:
        kwargs["dynamics"] = dynamics
    else:
        kwargs["dynamics_kwargs"] = {
            "n_members": cfg.dynamics_members,
            "n_elites": cfg.dynamics_elites,
            "hidden_sizes": list(cfg.dynamics_hidden),
            "weight_decays": list(cfg.dynamics_weight_decays),
        }
    if pnf:
        kwargs.update(f_aug=cfg.pnf_f_aug, n_steps=cfg.pnf_n_steps)
    model = (COMBOPnF if pnf else COMBO)("MlpPolicy", env, **kwargs)
    model.set_logger(configure(None, []))
    return model


def fit_one_epoch(model: Any) -> dict[str, Any]:
    data = model.dataset
    return model.dynamics.fit(data.observations, data.actions, data.next_observations, data.rewards, max_epochs=1)


# ----------------------------------------------------------------------------------------------------- FLOP model
@dataclasses.dataclass(frozen=True)
class Matmul:
    """``count`` x ``batch`` matrix products (m x k) @ (k x n), part of ``part`` of the gradient step."""

    part: str
    batch: int
    m: int
    k: int
    n: int
    count: int = 1

    @property
    def flops(self) -> int:
        return 2 * self.count * self.batch * self.m * self.k * self.n


def _layer_matmuls(
    part: str,
    layers: list[tuple[int, int]],
    rows: int,
    members: int,
    shared_first: bool,
    weight_grad: bool,
    input_grad: bool,
    first_input_grad: bool,
) -> list[Matmul]:
    """
    Matmuls of one pass of ``rows`` rows through a stack of (in, out) linear layers (``members`` of them side by
    side, one bmm per layer; with ``shared_first`` the first layer's 2-D input is shared by all members and runs as
    one (rows, in) x (in, members * out) mm: the FLOPs of the expanded bmm that ``EnsembleLinear`` runs).

    Forward Y = X W: (rows, in) x (in, out). Backward: weight gradient dW = X^T dY, (in, rows) x (rows, out), when the
    parameters are trained; input gradient dX = dY W^T, (rows, out) x (out, in), for every layer whose input needs a
    gradient (never the first layer's raw input unless ``first_input_grad``).
    """
    out = []
    for i, (n_in, n_out) in enumerate(layers):
        if i == 0 and shared_first:
            b, wide = 1, members * n_out
        else:
            b, wide = members, n_out
        out.append(Matmul(f"{part} fwd", b, rows, n_in, wide))
        if weight_grad:
            out.append(Matmul(f"{part} bwd dW", b, n_in, rows, wide))
        if input_grad and (i > 0 or first_input_grad):
            out.append(Matmul(f"{part} bwd dX", b, rows, wide, n_in))
    return out


def network_layers(model: Any) -> tuple[list[tuple[int, int]], list[tuple[int, int]], int]:
    """
    (in, out) of the actor's linear layers (latent MLP, then the mean and log-std heads), the critic's matmul layers,
    n_critics. The critic's one-output Q head runs as a multiply-and-sum (``EnsembleLinear`` with ``out_features=1``),
    elementwise work like the activations, so it is not a matmul here (n_critics x width FLOPs a row, under 1 %).
    """
    from sb3_pnf.common.layers import EnsembleLinear

    actor = [(m.in_features, m.out_features) for m in model.actor.modules() if isinstance(m, nn.Linear)]
    critic_modules = [m for m in model.critic.modules() if isinstance(m, EnsembleLinear)]
    critic = [(m.in_features, m.out_features) for m in critic_modules if m.out_features > 1]
    return actor, critic, critic_modules[0].n_members


def step_matmuls(model: Any) -> list[Matmul]:
    """
    Every matmul of one ``COMBO._gradient_step``, read off the code (sb3_pnf/combo/combo.py).

    With B = batch_size, n_real = round(B * real_ratio), n_cql = B - n_real (rho_s = "model": the model half of the
    batch) or B (rho_s = "mix"), N = cql_n_actions, K = n_critics, A(rows) / C(rows) the actor's / one critic's
    forward matmuls on ``rows`` rows:

    1. actor on the batch with grad (actions_pi, log_prob_pi): A(B) forward; its backward (from the actor loss)
       computes weight gradients of every layer and input gradients of all but the first: about 2 A(B);
    2. actor without grad on the B next states: a' ~ pi(.|s') for the TD target; the N samples of pi(.|s) and of
       pi(.|s') for CQL reuse the mean and log-std of pass 1 and of this pass (one network pass per distinct state);
    3. target critics, no grad: K C(B);
    4. critics on R = B + 3 N n_cql rows (the batch's (s, a) and the uniform, pi(.|s), pi(.|s') samples at s),
       forward K C(R) and backward (weight gradients + input gradients of all but the first layer) about 2 K C(R);
    5. actor loss: critics frozen, forward K C(B) and input gradients only (every layer: the gradient reaches
       actions_pi), about K C(B).

    Total, in multiply-accumulates (FLOP = 2 MAC), with a / c the MACs per row of the actor / one critic (sum of
    in x out over its linear layers) and a_1 / c_1 those of their first layers:

        MAC = B (3a - a_1) + B a + K B c + K R (3c - c_1) + 2 K B c
              (step 1)     (2)   (3)     (4)               (5)

    with c counting the critic's matmul layers only (its one-output head is a multiply-and-sum, see
    :func:`network_layers`). Reference configuration: a = 17*256 + 2*256^2 + 2*256*6 = 138 496,
    c = 23*256 + 2*256^2 = 136 960, K = 2, B = 256, n_cql = 128, N = 10, R = 4096: 3.67 G MAC = 7.34 GFLOP per step
    (90 % of it in step 4). The α loss, the Polyak update, the CQL logsumexp, the Q heads and the activations are
    elementwise and not counted.
    """
    actor, critic, n_critics = network_layers(model)
    batch = model.batch_size
    n_real = round(batch * model.real_ratio)
    n_cql = batch - n_real if model.rho_s == "model" else batch
    n_samples = model.cql_n_actions
    rows_critic = batch + 3 * n_samples * n_cql
    rows_actor_nograd = batch

    def actor_pass(part: str, rows: int, train: bool) -> list[Matmul]:
        return _layer_matmuls(part, actor, rows, 1, False, weight_grad=train, input_grad=train, first_input_grad=False)

    def critic_pass(part: str, rows: int, weight_grad: bool, input_grad: bool, first_input_grad: bool) -> list[Matmul]:
        return _layer_matmuls(part, critic, rows, n_critics, True, weight_grad, input_grad, first_input_grad)

    return [
        *actor_pass("1 actor pi(s) (grad)", batch, train=True),
        *actor_pass("2 actor samples (no grad)", rows_actor_nograd, train=False),
        *critic_pass("3 target critics", batch, False, False, False),
        *critic_pass("4 critic update", rows_critic, True, True, False),
        *critic_pass("5 actor-loss critics (frozen)", batch, False, True, True),
    ]


def _macs_per_row(layers: list[tuple[int, int]]) -> int:
    return sum(n_in * n_out for n_in, n_out in layers)


def dynamics_layers(dynamics: Any) -> list[tuple[int, int]]:
    return [(layer.in_features, layer.out_features) for layer in dynamics.model.linear_layers()]


def rollout_gflop(model: Any, stats: dict[str, float]) -> float:
    """
    Matmul GFLOP of one ``COMBO.rollout()``: every row of every step goes once through the actor (a MACs) and one
    elite (d MACs, the dynamics member's sum of in x out), so FLOP = 2 (a + d) x rows, rows = the transitions added
    plus the states dropped (``dynamics.step``'s padding to a multiple of n_elites, < n_elites rows per step, is
    left out).
    """
    actor, _, _ = network_layers(model)
    rows = stats["rollout/num_transitions"] + stats["rollout/dropped_states"]
    return 2 * rows * (_macs_per_row(actor) + _macs_per_row(dynamics_layers(model.dynamics))) / 1e9


def pnf_gflop(model: Any, pnf_stats: dict[str, float]) -> float:
    """
    Matmul GFLOP of one ``perturb_and_filter`` call inside ``COMBOPnF.rollout()`` (on top of the plain rollout).

    * uncertainty u(s) of the n seen start states and of every candidate: the actor's deterministic action (a) and
      all M scored members (M d): (n + candidates) (a + M d);
    * PnF-Qgrad, one row per candidate (each iterate is one gradient step): Q(s, pi(s)) forward (a + K c) and the
      input gradient back through critics and actor (K c + a): candidates x 2 (a + K c).
    """
    actor, critic, n_critics = network_layers(model)
    a, c, d = _macs_per_row(actor), _macs_per_row(critic), _macs_per_row(dynamics_layers(model.dynamics))
    members = model.dynamics.n_members if model.uncertainty_members == "all" else model.dynamics.n_elites
    candidates = pnf_stats["pnf/candidates"]
    macs = (model.rollout_batch_size + candidates) * (a + members * d)
    if model.perturbation == "qgrad":
        macs += candidates * 2 * (a + n_critics * c)
    return 2 * macs / 1e9


def dynamics_epoch_gflop(model: Any) -> float:
    """
    Matmul GFLOP of ``EnsembleDynamics.fit(max_epochs=1)``: every training row through all M members forward,
    weight gradients and input gradients of all but the first layer (3 d - d_1 MACs per member), and the holdout
    set evaluated twice (after the epoch and after restoring the best weights): 2 x holdout x M d.
    """
    dynamics = model.dynamics
    layers = dynamics_layers(dynamics)
    d, d_1 = _macs_per_row(layers), layers[0][0] * layers[0][1]
    n = len(model.dataset)
    n_holdout = min(max(int(dynamics.holdout_ratio * n), 1), dynamics.max_holdout, n - 1)
    macs = dynamics.n_members * ((n - n_holdout) * (3 * d - d_1) + 2 * n_holdout * d)
    return 2 * macs / 1e9


def flops_by_part(matmuls: list[Matmul]) -> dict[str, float]:
    parts: dict[str, float] = {}
    for mm in matmuls:
        key = mm.part.rsplit(" ", 1)[0] if mm.part.endswith(("dW", "dX")) else mm.part
        key = key.replace(" bwd", "").replace(" fwd", "")
        parts[key] = parts.get(key, 0.0) + mm.flops / 1e9
    return {k: round(v, 4) for k, v in parts.items()}


def matmul_dtype(precision: str) -> th.dtype:
    return th.bfloat16 if precision == "bf16" else th.float32


def measure_matmuls(matmuls: list[Matmul], precision: str, device: th.device, repeats: int) -> dict[str, Any]:
    """
    Replay the step's matmuls (same shapes, same counts) with torch.mm / torch.bmm in the step's matmul dtype.

    Returns the overall GFLOP/s (total FLOPs / median replay time) and, per distinct shape, its own GFLOP/s.
    """
    dtype = matmul_dtype(precision)
    operands: dict[tuple[int, int, int, int], tuple[th.Tensor, th.Tensor]] = {}
    for mm in matmuls:
        shape = (mm.batch, mm.m, mm.k, mm.n)
        if shape not in operands:
            a = th.randn(mm.batch, mm.m, mm.k, device=device).to(dtype)
            b = th.randn(mm.batch, mm.k, mm.n, device=device).to(dtype)
            operands[shape] = (a[0], b[0]) if mm.batch == 1 else (a, b)

    def product(shape: tuple[int, int, int, int]) -> th.Tensor:
        a, b = operands[shape]
        return th.mm(a, b) if shape[0] == 1 else th.bmm(a, b)

    def replay() -> None:
        for mm in matmuls:
            for _ in range(mm.count):
                product((mm.batch, mm.m, mm.k, mm.n))

    total_flops = sum(mm.flops for mm in matmuls)
    samples = time_calls(replay, 1, repeats, device)
    per_shape: dict[str, dict[str, float]] = {}
    flops_of_shape: dict[tuple[int, int, int, int], int] = {}
    for mm in matmuls:
        shape = (mm.batch, mm.m, mm.k, mm.n)
        flops_of_shape[shape] = flops_of_shape.get(shape, 0) + mm.flops
    # The shapes that carry most of the FLOPs (the step's dominant shapes), each timed on its own.
    for shape, flops in sorted(flops_of_shape.items(), key=lambda kv: -kv[1])[:6]:
        b, m, k, n = shape
        reps = max(3, min(50, int(2e9 / max(2 * b * m * k * n, 1))))
        t = statistics.median(time_calls(lambda s=shape: product(s), 2, reps, device))
        label = f"({m},{k})x({k},{n})" if b == 1 else f"({b},{m},{k})x({b},{k},{n})"
        per_shape[label] = {
            "gflops": round(2 * b * m * k * n / t / 1e9, 2),
            "share_of_step_flops": round(flops / total_flops, 4),
        }
    return {
        "matmul_gflops": total_flops / statistics.median(samples) / 1e9,
        "matmul_replay_s": statistics.median(samples),
        "matmul_dominant_shapes": per_shape,
        "matmul_dtype": str(dtype).replace("torch.", ""),
    }


# ----------------------------------------------------------------------------------------------------- profile
MATMUL_OPS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm", "aten::matmul", "aten::linear")


def profile_steps(model: Any, steps: int) -> dict[str, Any]:
    """torch.profiler over ``steps`` gradient steps: the top operators by self CPU time, per step."""
    from torch.profiler import ProfilerActivity, profile

    model.train(1)
    start = time.perf_counter()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        model.train(steps)
    wall = time.perf_counter() - start
    events = prof.key_averages()
    total_self_us = sum(e.self_cpu_time_total for e in events)
    rows = sorted(events, key=lambda e: -e.self_cpu_time_total)
    matmul_self_us = sum(
        e.self_cpu_time_total for e in events if e.key in MATMUL_OPS or "mkldnn" in e.key or "gemm" in e.key.lower()
    )
    return {
        "steps": steps,
        "wall_ms_per_step_profiled": round(wall / steps * 1e3, 2),
        "self_cpu_ms_per_step": round(total_self_us / steps / 1e3, 2),
        "matmul_share_of_self_cpu": round(matmul_self_us / max(total_self_us, 1), 4),
        "top_ops": [
            {
                "op": e.key,
                "calls_per_step": round(e.count / steps, 2),
                "self_ms_per_step": round(e.self_cpu_time_total / steps / 1e3, 3),
                "share": round(e.self_cpu_time_total / max(total_self_us, 1), 4),
            }
            for e in rows[:20]
        ],
    }


# ----------------------------------------------------------------------------------------------------- measurements
def bench_precision(
    cfg: BenchConfig,
    env: Any,
    dataset: Any,
    dynamics: Any,
    precision: str,
    device: th.device,
    do_profile: bool,
) -> dict[str, Any]:
    from sb3_pnf import COMBO

    log(f"[{precision}] building COMBO and COMBOPnF")
    combo = build_model(cfg, env, dataset, precision, device, dynamics=dynamics)
    pnf = build_model(cfg, env, dataset, precision, device, pnf=True, dynamics=dynamics)
    result: dict[str, Any] = {"precision": precision, "device": str(device)}

    n_rollouts = cfg.rollout_warmup + cfg.rollout_repeats
    log(f"[{precision}] rollout x {n_rollouts} ({cfg.rollout_batch_size} x {cfg.rollout_length})")
    samples = time_calls(combo.rollout, cfg.rollout_warmup, cfg.rollout_repeats, device)
    result["rollout_s"] = statistics.median(samples)
    result["rollout_samples_s"] = samples
    result["rollout_stats"] = {k: v for k, v in combo._rollout_stats.items() if k != "rollout/time_s"}
    result["rollout_gflop"] = rollout_gflop(combo, combo._rollout_stats)
    result["rollout_achieved_gflops"] = result["rollout_gflop"] / result["rollout_s"]

    log(f"[{precision}] policy steps: {cfg.step_warmup} warm-up + {cfg.step_repeats} x {cfg.step_chunk}")
    combo.train(cfg.step_warmup)
    samples = time_calls(lambda: combo.train(cfg.step_chunk), 0, cfg.step_repeats, device)
    result["policy_steps_per_s"] = cfg.step_chunk / statistics.median(samples)
    result["policy_step_samples_s"] = [s / cfg.step_chunk for s in samples]

    matmuls = step_matmuls(combo)
    result["policy_step_gflop"] = sum(mm.flops for mm in matmuls) / 1e9
    result["policy_step_gflop_by_part"] = flops_by_part(matmuls)
    log(f"[{precision}] matmul replay ({len(matmuls)} matmuls, {result['policy_step_gflop']:.2f} GFLOP)")
    result.update(measure_matmuls(matmuls, precision, device, cfg.matmul_repeats))
    result["flop_bound_steps_per_s"] = result["matmul_gflops"] / result["policy_step_gflop"]
    result["fraction_of_bound"] = result["policy_steps_per_s"] / result["flop_bound_steps_per_s"]
    result["achieved_gflops"] = result["policy_steps_per_s"] * result["policy_step_gflop"]

    log(f"[{precision}] PnF rollout x {n_rollouts} (n_steps {cfg.pnf_n_steps}, f_aug {cfg.pnf_f_aug})")
    samples = time_calls(pnf.rollout, cfg.rollout_warmup, cfg.rollout_repeats, device)
    result["rollout_pnf_s"] = statistics.median(samples)
    result["rollout_pnf_samples_s"] = samples
    result["rollout_pnf_ratio"] = result["rollout_pnf_s"] / result["rollout_s"]
    result["pnf_stats"] = dict(pnf._pnf_stats)
    result["pnf_stats"]["rollout/num_transitions"] = pnf._rollout_stats.get("rollout/num_transitions")
    # FLOPs of the PnF rollout (its own plain part + perturb-and-filter): their ratio to the plain rollout's is the
    # PnF / plain time ratio the two would have at equal matmul efficiency.
    result["rollout_pnf_gflop"] = rollout_gflop(pnf, pnf._rollout_stats) + pnf_gflop(pnf, pnf._pnf_stats)
    result["rollout_pnf_achieved_gflops"] = result["rollout_pnf_gflop"] / result["rollout_pnf_s"]
    result["rollout_pnf_flop_ratio"] = result["rollout_pnf_gflop"] / result["rollout_gflop"]

    # Wall time per rollout_freq gradient steps, one rollout included.
    freq = combo.rollout_freq
    same_step = type(pnf)._gradient_step is COMBO._gradient_step and type(pnf).train is COMBO.train
    if same_step:
        pnf_steps_per_s = result["policy_steps_per_s"]
    else:  # COMBOPnF changed the gradient step: time it too
        pnf.train(cfg.step_warmup)
        samples = time_calls(lambda: pnf.train(cfg.step_chunk), 0, cfg.step_repeats, device)
        pnf_steps_per_s = cfg.step_chunk / statistics.median(samples)
    combo_period = result["rollout_s"] + freq / result["policy_steps_per_s"]
    pnf_period = result["rollout_pnf_s"] + freq / pnf_steps_per_s
    result["pnf_overhead_fraction"] = pnf_period / combo_period - 1.0
    result["pnf_overhead_basis"] = {
        "rollout_freq": freq,
        "combo_s_per_period": combo_period,
        "combo_pnf_s_per_period": pnf_period,
        "pnf_gradient_step": "COMBO._gradient_step (same code, timed once)" if same_step else "timed separately",
        "pnf_policy_steps_per_s": pnf_steps_per_s,
    }

    if do_profile:
        log(f"[{precision}] profiling {cfg.profile_steps} steps")
        result["profile"] = profile_steps(combo, cfg.profile_steps)
    return result


def bench_dynamics(cfg: BenchConfig, model: Any, device: th.device) -> dict[str, Any]:
    log(f"dynamics: fit(max_epochs=1) x {1 + cfg.dynamics_repeats} on {len(model.dataset)} transitions")
    start = time.perf_counter()
    fit_one_epoch(model)  # warm-up, and the fitted model the rollouts use
    first = time.perf_counter() - start
    samples = time_calls(lambda: fit_one_epoch(model), 0, cfg.dynamics_repeats, device)
    epoch_s = statistics.median(samples)
    gflop = dynamics_epoch_gflop(model)
    return {
        "dynamics_epoch_s": epoch_s,
        "dynamics_epoch_samples_s": samples,
        "dynamics_first_fit_s": first,
        "dynamics_epoch_gflop": gflop,
        "dynamics_epoch_achieved_gflops": gflop / epoch_s,
    }


# ----------------------------------------------------------------------------------------------------- study configuration
@dataclasses.dataclass(frozen=True)
class StudyShape:
    """An env of the study, for its spaces: the dataset is synthetic random arrays of those shapes."""

    name: str
    env_id: str
    obs_dim: int
    act_dim: int


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """
    ``--config study``: the sizes of ``studies/cpu.yml`` (``tests/test_benchmark.py`` checks that they agree), one torch
    thread per run as the study runs them (``cpus_per_run: 1``), so every rate is a rate per core.
    """

    name: str = "study"
    shapes: tuple[StudyShape, ...] = (
        StudyShape("pointmaze", "pointmaze-umaze-v0", 8, 2),
        StudyShape("walker2d", "walker2d-medium-replay-v0", 17, 6),
    )
    rho_s: tuple[str, ...] = ("model", "mix")
    net_arch: tuple[int, ...] = (128, 128)
    batch_size: int = 128
    learning_rate: float = 1e-3
    actor_learning_rate: float = 3e-4
    cql_weight: float = 0.5
    cql_n_actions: int = 4
    real_ratio: float = 0.5
    rollout_batch_size: int = 5000
    rollout_length: int = 5
    rollout_freq: int = 1000
    dynamics_hidden: tuple[int, ...] = (200, 200, 200)
    dynamics_weight_decays: tuple[float, ...] = (2.5e-5, 5e-5, 7.5e-5, 1e-4)
    pnf_f_aug: float = 0.5
    pnf_n_steps: int = 4
    dataset_size: int = 20_000
    threads: int = 1
    # repetitions: the models of one shape are alternated round by round, the best round of each is reported
    step_warmup: int = 20
    step_chunk: int = 100
    step_rounds: int = 7
    rollout_repeats: int = 3
    matmul_repeats: int = 5
    profile_steps: int = 30


STUDY = StudyConfig()
QUICK_STUDY = StudyConfig(
    name="quick-study",
    dataset_size=2_000,
    rollout_batch_size=500,
    step_warmup=2,
    step_chunk=5,
    step_rounds=2,
    rollout_repeats=1,
    matmul_repeats=2,
    profile_steps=2,
)

#: How ``profile_by_category`` names the operators of torch.profiler's table.
OPTIMIZER_OPS = ("aten::_fused_adam_", "aten::_foreach_add_", "aten::_foreach_lerp_", "aten::lerp_")
CAST_OPS = ("aten::_to_copy", "aten::to", "aten::copy_")


def op_category(name: str) -> str:
    """matmul / optimizer / cast / autograd engine / other op, for one operator name of torch.profiler."""
    if name in MATMUL_OPS or "mkldnn" in name or "gemm" in name.lower():
        return "matmul"
    if name.startswith("Optimizer.") or name in OPTIMIZER_OPS or "adam" in name.lower():
        return "optimizer"
    if name in CAST_OPS:
        return "casts and copies"
    if name.startswith("autograd::") or name.endswith("Backward0") or name.endswith("Backward1") or "Backward" in name:
        return "autograd engine"
    return "other ops (elementwise, reductions, indexing)"


def profile_by_category(model: Any, steps: int) -> dict[str, Any]:
    """
    One ``torch.profiler`` run of ``steps`` gradient steps, the operators' self CPU time per step summed by
    :func:`op_category`, and the rest of the profiled wall time as ``python_and_dispatch`` (time spent in no
    operator: the Python of the step, module calls, argument parsing). The profiler adds a few microseconds to every
    operator, so the profiled step is slower than an unprofiled one; the shares are what to read.
    """
    from torch.profiler import ProfilerActivity, profile

    model.train(1)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        model.train(steps)
        wall = time.perf_counter() - start
    events = prof.key_averages()
    ms: dict[str, float] = {}
    calls = 0
    for event in events:
        category = op_category(event.key)
        ms[category] = ms.get(category, 0.0) + event.self_cpu_time_total / steps / 1e3
        if not event.key.startswith(("Optimizer.", "autograd::")):
            calls += event.count
    wall_ms = wall / steps * 1e3
    ms["python_and_dispatch"] = max(wall_ms - sum(ms.values()), 0.0)
    rows = sorted(events, key=lambda e: -e.self_cpu_time_total)
    return {
        "steps": steps,
        "wall_ms_per_step_profiled": round(wall_ms, 3),
        "ms_per_step": {k: round(v, 3) for k, v in sorted(ms.items(), key=lambda kv: -kv[1])},
        "share": {k: round(v / wall_ms, 4) for k, v in sorted(ms.items(), key=lambda kv: -kv[1])},
        "operator_calls_per_step": round(calls / steps, 1),
        "top_ops": [
            {
                "op": e.key,
                "category": op_category(e.key),
                "calls_per_step": round(e.count / steps, 2),
                "self_ms_per_step": round(e.self_cpu_time_total / steps / 1e3, 3),
            }
            for e in rows[:15]
        ],
    }


def build_study_model(
    cfg: StudyConfig, env: Any, dataset: Any, rho_s: str, precision: str, device: th.device, pnf: bool, dynamics: Any
) -> Any:
    """A COMBO / COMBOPnF of the study's sizes with a silent logger."""
    from stable_baselines3.common.logger import configure

    from sb3_pnf import COMBO, COMBOPnF

    kwargs: dict[str, Any] = {
        "dataset": dataset,
        "batch_size": cfg.batch_size,
        "learning_rate": cfg.learning_rate,
        "actor_learning_rate": cfg.actor_learning_rate,
        "cql_weight": cfg.cql_weight,
        "cql_n_actions": cfg.cql_n_actions,
        "real_ratio": cfg.real_ratio,
        "rho_s": rho_s,
        "rollout_batch_size": cfg.rollout_batch_size,
        "rollout_length": cfg.rollout_length,
        "rollout_freq": cfg.rollout_freq,
        "precision": precision,
        "device": device,
        "seed": 0,
        "policy_kwargs": {"net_arch": list(cfg.net_arch)},
    }
    if dynamics is not None:
        kwargs["dynamics"] = dynamics
    else:
        kwargs["dynamics_kwargs"] = {
            "hidden_sizes": list(cfg.dynamics_hidden),
            "weight_decays": list(cfg.dynamics_weight_decays),
        }
    if pnf:
        kwargs.update(f_aug=cfg.pnf_f_aug, n_steps=cfg.pnf_n_steps)
    model = (COMBOPnF if pnf else COMBO)("MlpPolicy", env, **kwargs)
    model.set_logger(configure(None, []))
    return model


def alternate_step_rates(models: dict[str, Any], cfg: StudyConfig, device: th.device) -> dict[str, dict[str, Any]]:
    """
    Gradient steps per second of each model, measured round by round in turn (A, B, C, A, B, C, ...) so that a
    change in the machine's load hits all of them alike. Wall time and this thread's CPU time: with one torch thread
    ``steps_per_cpu_s`` is the rate of one core while the process has it, the figure to compare when other processes
    share the cores.
    """
    for model in models.values():
        model.train(cfg.step_warmup)
    wall: dict[str, list[float]] = {k: [] for k in models}
    cpu: dict[str, list[float]] = {k: [] for k in models}
    for _ in range(cfg.step_rounds):
        for key, model in models.items():
            synchronize(device)
            start, start_cpu = time.perf_counter(), time.thread_time()
            model.train(cfg.step_chunk)
            synchronize(device)
            wall[key].append(cfg.step_chunk / (time.perf_counter() - start))
            cpu[key].append(cfg.step_chunk / max(time.thread_time() - start_cpu, 1e-9))
    return {
        key: {
            "steps_per_s": max(wall[key]),
            "steps_per_s_median": statistics.median(wall[key]),
            "steps_per_cpu_s": max(cpu[key]),
            "steps_per_s_rounds": [round(r, 2) for r in wall[key]],
        }
        for key in models
    }


def bench_study_shape(
    cfg: StudyConfig, shape: StudyShape, precision: str, device: th.device, do_profile: bool
) -> dict[str, Any]:
    """COMBO and COMBOPnF at the study's sizes on one env's shapes, both ``rho_s``: rates, rollouts, FLOPs, profile."""
    from sb3_pnf import COMBO
    from sb3_pnf.envs.factory import make_env as make_task_env

    env = make_task_env(shape.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    if (obs_dim, act_dim) != (shape.obs_dim, shape.act_dim):
        raise RuntimeError(f"{shape.env_id} has obs {obs_dim} / act {act_dim}, expected {shape.obs_dim} / {shape.act_dim}")
    data = synthetic_dataset(cfg.dataset_size, obs_dim, act_dim)
    log(f"[study {shape.name} {precision}] fitting the dynamics one epoch on {cfg.dataset_size} transitions")
    first = build_study_model(cfg, env, data, cfg.rho_s[0], precision, device, pnf=False, dynamics=None)
    fit_one_epoch(first)
    dynamics = first.dynamics
    combos = {rho: first if rho == cfg.rho_s[0] else None for rho in cfg.rho_s}
    for rho in cfg.rho_s:
        if combos[rho] is None:
            combos[rho] = build_study_model(cfg, env, first.dataset, rho, precision, device, pnf=False, dynamics=dynamics)
    pnf = build_study_model(cfg, env, first.dataset, cfg.rho_s[-1], precision, device, pnf=True, dynamics=dynamics)
    result: dict[str, Any] = {"env_id": shape.env_id, "obs_dim": obs_dim, "act_dim": act_dim, "precision": first.precision}

    log(f"[study {shape.name} {precision}] rollouts ({cfg.rollout_batch_size} x {cfg.rollout_length}), COMBO and COMBOPnF")
    rollout_s = statistics.median(time_calls(first.rollout, 1, cfg.rollout_repeats, device))
    rollout_pnf_s = statistics.median(time_calls(pnf.rollout, 1, cfg.rollout_repeats, device))
    for model in combos.values():
        if len(model.model_buffer) == 0:
            model.rollout()
    result["rollout_s"] = rollout_s
    result["rollout_pnf_s"] = rollout_pnf_s
    result["pnf_stats"] = dict(pnf._pnf_stats)

    log(
        f"[study {shape.name} {precision}] gradient steps: {len(combos)} models alternated, {cfg.step_rounds} rounds x "
        f"{cfg.step_chunk} steps"
    )
    rates = alternate_step_rates({rho: combos[rho] for rho in cfg.rho_s}, cfg, device)
    same_step = type(pnf)._gradient_step is COMBO._gradient_step and type(pnf).train is COMBO.train
    threads = th.get_num_threads()
    result["rho_s"] = {}
    for rho in cfg.rho_s:
        model = combos[rho]
        entry: dict[str, Any] = dict(rates[rho])
        entry["steps_per_s_per_core"] = entry["steps_per_s"] / threads
        # A study run's rate: rollout_freq gradient steps plus one rollout (COMBOPnF's gradient step is COMBO's).
        period = cfg.rollout_freq / entry["steps_per_s"]
        entry["combo_steps_per_s_with_rollouts"] = cfg.rollout_freq / (period + rollout_s)
        entry["combo_pnf_steps_per_s_with_rollouts"] = cfg.rollout_freq / (period + rollout_pnf_s)
        entry["combo_pnf_gradient_step"] = "COMBO._gradient_step (same code)" if same_step else "different: not timed"
        matmuls = step_matmuls(model)
        entry["step_gflop"] = sum(mm.flops for mm in matmuls) / 1e9
        entry["step_gflop_by_part"] = flops_by_part(matmuls)
        replay = measure_matmuls(matmuls, model.precision, device, cfg.matmul_repeats)
        entry["matmul_gflops"] = replay["matmul_gflops"]
        entry["matmul_dominant_shapes"] = replay["matmul_dominant_shapes"]
        entry["flop_bound_steps_per_s"] = replay["matmul_gflops"] / entry["step_gflop"]
        entry["fraction_of_bound"] = entry["steps_per_s"] / entry["flop_bound_steps_per_s"]
        entry["fraction_of_bound_cpu"] = entry["steps_per_cpu_s"] / entry["flop_bound_steps_per_s"]
        if do_profile:
            log(f"[study {shape.name} {precision}] profiling {cfg.profile_steps} steps, rho_s={rho}")
            entry["profile"] = profile_by_category(model, cfg.profile_steps)
        result["rho_s"][rho] = entry
    env.close()
    return result


def bench_study(cfg: StudyConfig, precisions: list[str], device: th.device, do_profile: bool) -> dict[str, Any]:
    """Every shape of the study configuration in every measured precision, with ``cfg.threads`` torch threads."""
    previous = th.get_num_threads()
    th.set_num_threads(cfg.threads)
    try:
        return {
            precision: {shape.name: bench_study_shape(cfg, shape, precision, device, do_profile) for shape in cfg.shapes}
            for precision in precisions
        }
    finally:
        th.set_num_threads(previous)


def format_study_table(results: dict[str, Any]) -> str:
    """The study configuration's figures, one row per (precision, env, rho_s)."""
    lines = [
        "| precision | env | rho_s | steps/s per core | CPU-time steps/s | COMBO steps/s with rollouts | "
        "COMBOPnF steps/s with rollouts | step GFLOP | FLOP-bound steps/s | fraction of bound |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for precision, shapes in results.get("study", {}).items():
        for name, shape in shapes.items():
            for rho, e in shape["rho_s"].items():
                lines.append(
                    f"| {precision} | {name} | {rho} | {_fmt(e['steps_per_s_per_core'])} | {_fmt(e['steps_per_cpu_s'])} | "
                    f"{_fmt(e['combo_steps_per_s_with_rollouts'])} | {_fmt(e['combo_pnf_steps_per_s_with_rollouts'])} | "
                    f"{_fmt(e['step_gflop'])} | {_fmt(e['flop_bound_steps_per_s'])} | {_fmt(e['fraction_of_bound'])} |"
                )
    for precision, shapes in results.get("study", {}).items():
        for name, shape in shapes.items():
            for rho, e in shape["rho_s"].items():
                profile = e.get("profile")
                if profile:
                    parts = ", ".join(f"{k} {v:.2f}" for k, v in profile["ms_per_step"].items())
                    lines.append(f"- profile {precision} {name} rho_s={rho} (ms/step, profiled): {parts}")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------- memory mode
class _StopFit(Exception):
    pass


def run_memory(cfg: BenchConfig, algo: str, device: th.device) -> dict[str, Any]:
    """
    Peak RSS of training at walker2d sizes with a ``memory_dataset_size`` dataset and a full rollout buffer.

    Builds the model (dataset tensors and the buffer of rollout_batch_size x rollout_length x model_retain_rollouts
    transitions are allocated there), sets up the dynamics fit on the whole dataset (stopped after its first
    minibatch: every allocation of ``fit`` happens before its minibatch loop, whose per-batch memory is constant;
    a full epoch on 1 M transitions would take minutes), runs one real rollout (PnF included for combo_pnf: its
    candidate scoring is the largest transient), fills the rest of the buffer to capacity and takes a few
    gradient steps.
    """
    rss: dict[str, tuple[float | None, float]] = {}

    def checkpoint(name: str) -> None:
        rss[name] = (current_rss_mb(), peak_rss_mb())

    checkpoint("after_import")
    env = make_env(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    arrays = synthetic_dataset(cfg.memory_dataset_size, obs_dim, act_dim, seed=1)
    checkpoint("after_arrays")
    model = build_model(
        cfg, env, arrays, "fp32", device, pnf=algo == "combo_pnf", rollout_batch_size=cfg.memory_rollout_batch_size
    )
    del arrays  # the caller's copy (a loader's output would not outlive the constructor either)
    checkpoint("after_build")

    dynamics = model.dynamics
    original_loss = dynamics._loss

    def loss_then_stop(x: th.Tensor, y: th.Tensor) -> th.Tensor:
        loss = original_loss(x, y)
        loss.backward()
        raise _StopFit

    dynamics._loss = loss_then_stop  # instance attribute: only this process's object, only for this check
    with contextlib.suppress(_StopFit):
        fit_one_epoch(model)
    del dynamics._loss
    checkpoint("after_fit_setup")

    model.rollout()
    checkpoint("after_rollout")
    buffer = model.model_buffer
    chunk = max(1, min(buffer.capacity, cfg.memory_rollout_batch_size * cfg.rollout_length))
    while len(buffer) < buffer.capacity:
        n = min(chunk, buffer.capacity - len(buffer))
        buffer.add(
            th.randn(n, obs_dim, device=device),
            th.rand(n, act_dim, device=device) * 2 - 1,
            th.randn(n, 1, device=device),
            th.randn(n, obs_dim, device=device),
            th.zeros(n, 1, device=device),
        )
    model.train(cfg.memory_gradient_steps)
    checkpoint("after_steps")
    return {
        "algo": algo,
        "dataset_transitions": len(model.dataset),
        "buffer_capacity": buffer.capacity,
        "buffer_size": len(buffer),
        # (current RSS, peak RSS so far) after each phase
        "rss_mb_checkpoints": {k: [None if v is None else round(v, 1) for v in pair] for k, pair in rss.items()},
        "peak_rss_mb": peak_rss_mb(),
        "peak_rss_mb_getrusage": getrusage_peak_mb(),
    }


def spawn_memory(cfg: BenchConfig, algo: str, args: argparse.Namespace) -> dict[str, Any]:
    command = [sys.executable, str(Path(__file__).resolve()), "--memory", algo, "--device", args.device]
    if cfg.name == "quick":
        command.append("--quick")
    if args.threads:
        command += ["--threads", str(args.threads)]
    log(f"memory check ({algo}) in a subprocess")
    start = time.perf_counter()
    try:
        proc = subprocess.run(command, capture_output=True, text=True, timeout=args.memory_timeout, cwd=REPO_ROOT)
    except subprocess.TimeoutExpired:
        return {"algo": algo, "status": "timeout", "note": f"no result within {args.memory_timeout} s"}
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if proc.returncode != 0 or not lines:
        return {"algo": algo, "status": "failed", "returncode": proc.returncode, "stderr_tail": proc.stderr[-2000:]}
    result = json.loads(lines[-1])
    result["status"] = "ok"
    result["wall_s"] = time.perf_counter() - start
    return result


# ----------------------------------------------------------------------------------------------------- train.py
def time_train_py(timeout: float) -> dict[str, Any]:
    """Wall time of ``python train.py`` with its defaults (the default task end to end)."""
    script = REPO_ROOT / "train.py"
    command = f"{Path(sys.executable).name} train.py"
    if not script.is_file():
        return {"status": "skipped", "command": command, "note": "train.py does not exist (yet) in this checkout"}
    log(f"timing `{command}` (timeout {timeout:.0f} s)")
    start = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(script)], cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"status": "timeout", "command": command, "note": f"did not finish within {timeout:.0f} s"}
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        return {
            "status": "failed",
            "command": command,
            "returncode": proc.returncode,
            "wall_s": wall,
            "note": "train.py exited with an error; see stderr_tail",
            "stderr_tail": proc.stderr[-2000:],
        }
    return {
        "status": "ok",
        "command": command,
        "wall_s": wall,
        "note": "the default task end to end; a first run on a machine includes generating the task's dataset",
    }


# ----------------------------------------------------------------------------------------------------- targets, table
def _get(results: dict[str, Any], *path: str) -> float | None:
    node: Any = results
    for key in path:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return float(node) if isinstance(node, (int, float)) else None


def evaluate_targets(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Issue 6's targets, each with the measured value and met / missed / not measured."""
    fp32 = results["results"].get("fp32", {})
    bf16 = results["results"].get("bf16", {})

    def ratio(a: float | None, b: float | None) -> float | None:
        return a / b if a is not None and b else None

    memory_peaks = [m.get("peak_rss_mb") for m in results.get("memory", {}).get("runs", {}).values()]
    memory_peaks = [p for p in memory_peaks if isinstance(p, (int, float))]
    specs = [
        ("fp32 policy step: fraction_of_bound >= 0.8", _get(fp32, "fraction_of_bound"), ">=", 0.8),
        (
            f"fp32 rollout_s <= {PEER_ROLLOUT_S / 5:.1f} s (1/5 of OfflineRL-Kit's {PEER_ROLLOUT_S:.0f} s)",
            _get(fp32, "rollout_s"),
            "<=",
            PEER_ROLLOUT_S / 5,
        ),
        ("fp32 PnF rollout <= 1.5 x plain rollout", _get(fp32, "rollout_pnf_ratio"), "<=", 1.5),
        ("fp32 pnf_overhead_fraction <= 0.10", _get(fp32, "pnf_overhead_fraction"), "<=", 0.10),
        (
            "bf16 policy_steps_per_s >= 2 x fp32",
            ratio(_get(bf16, "policy_steps_per_s"), _get(fp32, "policy_steps_per_s")),
            ">=",
            2.0,
        ),
        (
            "peak RSS, 1 M transitions + full rollout buffer <= 1500 MB",
            max(memory_peaks) if memory_peaks else None,
            "<=",
            1500.0,
        ),
    ]
    evaluated = results["config"]["name"] == "reference"
    targets = []
    skipped = results.get("precision_skipped", {})
    for name, value, op, bound in specs:
        if not evaluated:
            status = "not evaluated (quick configuration)"
        elif value is None and name.startswith("bf16") and "bf16" in skipped:
            status = "skipped: no native bf16 on this device"
        elif value is None:
            status = "not measured"
        else:
            status = "met" if (value >= bound if op == ">=" else value <= bound) else "missed"
        targets.append({"target": name, "value": value, "op": op, "bound": bound, "status": status})
    return targets


def _fmt(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if value == 0 or not math.isfinite(value):
            return str(value)
        return f"{value:.3g}" if abs(value) < 1000 else f"{value:.0f}"
    return str(value)


def format_table(results: dict[str, Any]) -> str:
    precisions = list(results["results"])
    rows = [
        ("policy_steps_per_s", "policy steps / s"),
        ("policy_step_gflop", "policy step GFLOP (analytic)"),
        ("achieved_gflops", "achieved GFLOP/s"),
        ("matmul_gflops", "matmul GFLOP/s (step's shapes)"),
        ("flop_bound_steps_per_s", "FLOP-bound steps / s"),
        ("fraction_of_bound", "fraction of bound"),
        ("rollout_s", "rollout s (COMBO)"),
        ("rollout_pnf_s", "rollout s (COMBOPnF)"),
        ("rollout_achieved_gflops", "rollout achieved GFLOP/s"),
        ("rollout_pnf_ratio", "PnF rollout / rollout"),
        ("rollout_pnf_flop_ratio", "PnF rollout / rollout, FLOPs"),
        ("pnf_overhead_fraction", "PnF overhead per 1000 steps"),
    ]
    width = 32
    lines = ["| figure | " + " | ".join(precisions) + " |", "| --- |" + " --- |" * len(precisions)]
    for key, label in rows:
        lines.append(f"| {label:<{width}} | " + " | ".join(_fmt(results["results"][p].get(key)) for p in precisions) + " |")
    pad = " |" * (len(precisions) - 1)

    def single(label: str, value: Any) -> None:
        lines.append(f"| {label:<{width}} | {_fmt(value)} |{pad}")

    single("dynamics epoch s (fp32 fit)", results.get("dynamics_epoch_s"))
    single("dynamics epoch achieved GFLOP/s", results.get("dynamics_epoch_achieved_gflops"))
    single("peak RSS MB (this process)", results.get("peak_rss_mb"))
    for algo, run in results.get("memory", {}).get("runs", {}).items():
        single(f"peak RSS MB, memory check {algo}", run.get("peak_rss_mb", run.get("status")))
    train = results.get("train_py")
    if train:
        single("python train.py wall s", train.get("wall_s") if train.get("status") == "ok" else train.get("status"))
    for precision, reason in results.get("precision_skipped", {}).items():
        lines.append(f"- {precision} skipped: {reason}")
    lines.append("")
    for target in results.get("targets", []):
        lines.append(f"- {target['target']}: {_fmt(target['value'])} -> {target['status']}")
    meta = results["metadata"]
    lines.append("")
    lines.append(
        f"{meta['cpu']}, {meta['cpu_count']} CPUs, torch {meta['torch_version']} ({meta['torch_num_threads']} threads), "
        f"device {meta['device']}, load average {meta.get('load_average_start')} -> {meta.get('load_average_end')}, "
        f"config {results['config']['name']}, {meta['date']}"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------- main
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, help="write the results here (JSON)")
    parser.add_argument("--quick", action="store_true", help="tiny configuration (seconds): proves the benchmark works")
    parser.add_argument(
        "--config",
        choices=("reference", "study"),
        default="reference",
        help="reference: Walker2d sizes of issue 6 (default); study: studies/cpu.yml's sizes, one torch thread",
    )
    parser.add_argument(
        "--precision",
        default="fp32,bf16",
        help="comma-separated: fp32, bf16, auto (default: fp32,bf16; bf16 is skipped where the device has no native bf16)",
    )
    parser.add_argument(
        "--emulated-bf16", action="store_true", help="measure bf16 even where the device emulates it (slow: minutes)"
    )
    parser.add_argument("--device", default="cpu", help="torch device (default cpu; 'auto' picks CUDA when present)")
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    parser.add_argument("--profile", action="store_true", help="add a torch.profiler table of the policy step")
    parser.add_argument("--no-memory", action="store_true", help="skip the memory-check subprocesses")
    parser.add_argument("--memory-timeout", type=float, default=900.0, help="seconds per memory-check subprocess")
    parser.add_argument("--train-py", action="store_true", help="also time `python train.py` (the default task)")
    parser.add_argument("--train-py-timeout", type=float, default=4 * 3600.0, help="seconds before giving up on train.py")
    parser.add_argument(
        "--memory",
        choices=("combo", "combo_pnf"),
        help="(internal) run only the memory check of this algorithm and print its JSON on stdout",
    )
    parser.add_argument("--table", type=Path, metavar="FILE.json", help="print the table of an earlier result and exit")
    args = parser.parse_args(argv)
    if args.memory is None and args.table is None and args.out is None:
        parser.error("--out FILE.json is required")
    precisions = [p.strip() for p in args.precision.split(",") if p.strip()]
    bad = [p for p in precisions if p not in ("fp32", "bf16", "auto")]
    if bad or not precisions:
        parser.error(f"--precision takes fp32, bf16 and/or auto, got {args.precision!r}")
    args.precisions = precisions
    return args


def resolve_device(name: str) -> th.device:
    from stable_baselines3.common.utils import get_device

    return get_device(name)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.table is not None:
        earlier = json.loads(args.table.read_text())
        print(format_study_table(earlier) if "study" in earlier else format_table(earlier))
        return 0
    if args.threads:
        th.set_num_threads(args.threads)
    cfg = QUICK if args.quick else REFERENCE
    device = resolve_device(args.device)

    if args.memory is not None:
        print(json.dumps(run_memory(cfg, args.memory, device)), flush=True)
        return 0
    precisions, skipped = split_precisions(args.precisions, device, args.emulated_bf16)
    for precision, reason in skipped.items():
        log(f"skipping {precision}: {reason}")
    if args.config == "study":
        return main_study(args, QUICK_STUDY if args.quick else STUDY, precisions, skipped, device)

    wall_start = time.perf_counter()
    meta = metadata(device)
    meta["load_average_start"] = load_average()
    if meta["load_average_start"] and os.cpu_count() and meta["load_average_start"][0] > 0.5 * os.cpu_count():
        log(
            f"warning: the machine is busy (load average {meta['load_average_start']} on {os.cpu_count()} CPUs): "
            "timings will be low and noisy"
        )
    results: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "config": dataclasses.asdict(cfg),
        "device": str(device),
        "precision": precisions,
        "precision_skipped": skipped,
        "torch_version": th.__version__,
        "cpu": meta["cpu"],
        "dataset": "synthetic random arrays (timing only), Walker2d-v5 spaces",
        "results": {},
    }

    env = make_env(cfg.env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    log(f"{cfg.name} configuration on {device}: obs {obs_dim}, act {act_dim}, dataset {cfg.dataset_size}")
    base = build_model(cfg, env, synthetic_dataset(cfg.dataset_size, obs_dim, act_dim), "fp32", device)
    results.update(bench_dynamics(cfg, base, device))
    for precision in precisions:
        results["results"][precision] = bench_precision(cfg, env, base.dataset, base.dynamics, precision, device, args.profile)
    results["peak_rss_mb"] = peak_rss_mb()
    results["peak_rss_mb_getrusage"] = getrusage_peak_mb()
    del base

    memory: dict[str, Any] = {
        "dataset_transitions": cfg.memory_dataset_size,
        "rollout_buffer": f"{cfg.memory_rollout_batch_size} x {cfg.rollout_length} x {cfg.model_retain_rollouts}",
        "runs": {},
    }
    if not args.no_memory:
        for algo in ("combo", "combo_pnf"):
            memory["runs"][algo] = spawn_memory(cfg, algo, args)
        peaks = [r["peak_rss_mb"] for r in memory["runs"].values() if "peak_rss_mb" in r]
        memory["peak_rss_mb"] = max(peaks) if peaks else None
    results["memory"] = memory
    if args.train_py:
        results["train_py"] = time_train_py(args.train_py_timeout)

    meta["load_average_end"] = load_average()
    meta["benchmark_wall_s"] = time.perf_counter() - wall_start
    results["metadata"] = meta
    results["targets"] = evaluate_targets(results)

    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(format_table(results))
    log(f"wrote {args.out} ({meta['benchmark_wall_s']:.0f} s)")
    return 0


def main_study(
    args: argparse.Namespace, cfg: StudyConfig, precisions: list[str], skipped: dict[str, str], device: th.device
) -> int:
    """``--config study``: the study's sizes only (no reference figures, memory check or train.py)."""
    wall_start = time.perf_counter()
    meta = metadata(device)
    meta["load_average_start"] = load_average()
    results: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "config": dataclasses.asdict(cfg),
        "device": str(device),
        "precision": precisions,
        "precision_skipped": skipped,
        "torch_version": th.__version__,
        "cpu": meta["cpu"],
        "dataset": "synthetic random arrays (timing only) of the study envs' shapes",
        "study": bench_study(cfg, precisions, device, args.profile),
    }
    meta["load_average_end"] = load_average()
    meta["benchmark_wall_s"] = time.perf_counter() - wall_start
    meta["torch_num_threads"] = cfg.threads
    results["metadata"] = meta
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(format_study_table(results))
    for precision, reason in skipped.items():
        print(f"- {precision} skipped: {reason}")
    print(
        f"\n{meta['cpu']}, {meta['bf16_capability']}, torch {meta['torch_version']} ({cfg.threads} thread), load average "
        f"{meta['load_average_start']} -> {meta['load_average_end']}, {meta['date']}"
    )
    log(f"wrote {args.out} ({meta['benchmark_wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception:  # print the traceback and fail: CI must see a broken benchmark
        traceback.print_exc()
        sys.exit(1)
