"""The FLOP model: the matmuls of a gradient step, a rollout, a PnF call and a dynamics epoch counted analytically,
and the step's matmuls replayed alone to measure the machine's matmul rate.
"""

from __future__ import annotations

import dataclasses
import statistics
from typing import Any

import torch as th
from torch import nn

from benchmarks.machine import time_calls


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
    * PnF-Qgrad, one row per iterate made (each iterate is one gradient step; with n_steps > 1 every seen state is
      perturbed, more iterates than the filter is given): Q(s, pi(s)) forward (a + K c) and the input gradient back
      through critics and actor (K c + a): iterates x 2 (a + K c).
    """
    actor, critic, n_critics = network_layers(model)
    a, c, d = _macs_per_row(actor), _macs_per_row(critic), _macs_per_row(dynamics_layers(model.dynamics))
    members = model.dynamics.n_members if model.uncertainty_members == "all" else model.dynamics.n_elites
    candidates = pnf_stats["pnf/candidates"]
    filtered = candidates if getattr(model, "use_filter", True) else 0  # Perturb only: no candidate's uncertainty
    macs = (model.rollout_batch_size + filtered) * (a + members * d)
    if model.perturbation == "qgrad":
        macs += pnf_stats.get("pnf/iterates", candidates) * 2 * (a + n_critics * c)  # older results: no iterates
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
