"""The memory check: peak RSS of training with a large dataset and a full rollout buffer, in a subprocess of its own.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch as th

from benchmarks.configs import BenchConfig, build_model, fit_one_epoch, make_env, synthetic_dataset
from benchmarks.machine import REPO_ROOT, current_rss_mb, getrusage_peak_mb, log, peak_rss_mb

# The command that runs one check in a subprocess (``--memory combo|combo_pnf``).
RUN_SCRIPT = Path(__file__).resolve().parent / "run.py"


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
    command = [sys.executable, str(RUN_SCRIPT), "--memory", algo, "--device", args.device]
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
