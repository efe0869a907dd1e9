"""The Markdown tables a benchmark prints: the reference configuration's figures and the study configuration's.
"""

from __future__ import annotations

import math
from typing import Any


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
