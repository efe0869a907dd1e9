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

This file is the command; the work lives in modules by job: ``configs`` (configurations and the models they build),
``machine`` (its description, memory figures, timing of calls), ``flops`` (the analytic FLOP model and the matmul
replay), ``timing`` (the timed measurements and profiles), ``memory`` (the memory check), ``peers`` (peer figures and
the targets) and ``report`` (the tables).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
if str(REPO_ROOT) not in sys.path:  # `python benchmarks/run.py` from a checkout that is not pip-installed
    sys.path.insert(0, str(REPO_ROOT))

import torch as th  # noqa: E402

from benchmarks.configs import (  # noqa: E402
    QUICK,
    QUICK_STUDY,
    REFERENCE,
    STUDY,
    BenchConfig,
    StudyConfig,
    StudyShape,
    build_model,
    fit_one_epoch,
    make_env,
    synthetic_dataset,
)
from benchmarks.flops import (  # noqa: E402
    Matmul,
    dynamics_epoch_gflop,
    measure_matmuls,
    pnf_gflop,
    rollout_gflop,
    step_matmuls,
)
from benchmarks.machine import (  # noqa: E402
    detect_capability,
    getrusage_peak_mb,
    git_commit,
    load_average,
    log,
    metadata,
    peak_rss_mb,
)
from benchmarks.memory import run_memory, spawn_memory  # noqa: E402
from benchmarks.peers import PEER_ROLLOUT_S, evaluate_targets  # noqa: E402
from benchmarks.report import format_study_table, format_table  # noqa: E402
from benchmarks.timing import alternate_step_rates, bench_dynamics, bench_precision, bench_study  # noqa: E402

# What other scripts and the tests use of this module (benchmarks/ab_step.py, tests/test_benchmark.py).
__all__ = [
    "PEER_ROLLOUT_S",
    "PRECISION_KEYS",
    "QUICK",
    "REFERENCE",
    "STUDY",
    "TOP_LEVEL_KEYS",
    "BenchConfig",
    "Matmul",
    "StudyConfig",
    "StudyShape",
    "alternate_step_rates",
    "build_model",
    "dynamics_epoch_gflop",
    "fit_one_epoch",
    "git_commit",
    "load_average",
    "log",
    "main",
    "measure_matmuls",
    "metadata",
    "pnf_gflop",
    "rollout_gflop",
    "split_precisions",
    "step_matmuls",
    "synthetic_dataset",
    "time_train_py",
]

SCHEMA_VERSION = 1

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


# ----------------------------------------------------------------------------------------------------- precisions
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
    dataset = "synthetic random arrays (timing only), Walker2d-v5 spaces"
    results = _result_header(cfg, device, precisions, skipped, meta, dataset)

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


def _result_header(
    cfg: Any, device: th.device, precisions: list[str], skipped: dict[str, str], meta: dict[str, Any], dataset: str
) -> dict[str, Any]:
    """The fields every benchmark JSON starts with (configuration, device, precisions, machine, data)."""
    return {
        "schema_version": SCHEMA_VERSION,
        "config": dataclasses.asdict(cfg),
        "device": str(device),
        "precision": precisions,
        "precision_skipped": skipped,
        "torch_version": th.__version__,
        "cpu": meta["cpu"],
        "dataset": dataset,
        "results": {},
    }


def main_study(
    args: argparse.Namespace, cfg: StudyConfig, precisions: list[str], skipped: dict[str, str], device: th.device
) -> int:
    """``--config study``: the study's sizes only (no reference figures, memory check or train.py)."""
    wall_start = time.perf_counter()
    meta = metadata(device)
    meta["load_average_start"] = load_average()
    dataset = "synthetic random arrays (timing only) of the study envs' shapes"
    results = _result_header(cfg, device, precisions, skipped, meta, dataset)
    del results["results"]
    results["study"] = bench_study(cfg, precisions, device, args.profile)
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
