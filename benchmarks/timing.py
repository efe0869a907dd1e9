"""Timed measurements: policy steps, rollouts and the PnF overhead per precision, dynamics epochs, the study's
sizes (models alternated round by round), and torch.profiler tables of the step.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import torch as th

from benchmarks.configs import (
    BenchConfig,
    StudyConfig,
    StudyShape,
    build_model,
    build_study_model,
    fit_one_epoch,
    synthetic_dataset,
)
from benchmarks.flops import dynamics_epoch_gflop, flops_by_part, measure_matmuls, pnf_gflop, rollout_gflop, step_matmuls
from benchmarks.machine import log, synchronize, time_calls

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
    result["rollout_stats"] = {k: v for k, v in combo.rollouts.stats.items() if k != "rollout/time_s"}
    result["rollout_gflop"] = rollout_gflop(combo, combo.rollouts.stats)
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
    result["pnf_stats"]["rollout/num_transitions"] = pnf.rollouts.stats.get("rollout/num_transitions")
    # FLOPs of the PnF rollout (its own plain part + perturb-and-filter): their ratio to the plain rollout's is the
    # PnF / plain time ratio the two would have at equal matmul efficiency.
    result["rollout_pnf_gflop"] = rollout_gflop(pnf, pnf.rollouts.stats) + pnf_gflop(pnf, pnf._pnf_stats)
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
