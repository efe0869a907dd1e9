"""Peer figures and the targets of issue 6 they set, evaluated on a benchmark's results.
"""

from __future__ import annotations

from typing import Any

# Peer figures measured on this 2-core machine with the peers' own code (the team's design notes), used by the targets.
PEER_ROLLOUT_S = 18.0  # OfflineRL-Kit, 50 000 x 5 rollout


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
