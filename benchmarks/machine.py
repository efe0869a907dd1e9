"""The machine a benchmark runs on: its description (CPU, versions, commit, load), memory figures and timing of calls.
"""

from __future__ import annotations

import datetime
import os
import platform
import resource
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

REPO_ROOT = Path(__file__).resolve().parent.parent
MB = 1e6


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
